# pi0 on wb50-sim: Imitation on the expert subset only: the paper's IL baseline (Table 1).
# CPU scale on the simulated WB-50.
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: pi0
dataset: wb50-sim-small-rgb
method: il_expert
hierarchy: r1_21dof
tasks: [0]
chunk_size: 16
policy_options:
  preset: tiny
  pi0: {max_state_dim: 64}
policy_steps: 2000
policy_batch_size: 32
policy_lr: 0.001
