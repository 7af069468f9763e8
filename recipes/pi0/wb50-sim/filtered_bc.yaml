# pi0 on wb50-sim: advantage-filtered BC: the same critics as HVD, then imitation of the chunks whose level advantage is > 0, per level (weights 1/0, no L_BC term).
# CPU scale on the simulated WB-50.
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: pi0
dataset: wb50-sim-small-rgb
method: filtered_bc
hierarchy: r1_21dof
tasks: [0]
critic_preset: cpu
critic_steps: 2000
critic_batch_size: 64
chunk_size: 16
critic_lr: 0.0003
policy_options:
  preset: tiny
  pi0: {max_state_dim: 64}
policy_steps: 2000
policy_batch_size: 32
policy_lr: 0.001
