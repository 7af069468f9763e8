# dp on wb50-sim: Imitation on the expert subset only: the paper's IL baseline (Table 1).
# CPU scale on the simulated WB-50.
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: dp
dataset: wb50-sim
method: il_expert
hierarchy: r1_21dof
tasks: [0]
chunk_size: 16
policy_options: {preset: cpu}
policy_steps: 3000
policy_batch_size: 64
policy_lr: 0.001
