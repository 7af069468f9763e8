# dp on wb50-sim: advantage-filtered BC: the same critics as HVD, then imitation of the chunks whose level advantage is > 0, per level (weights 1/0, no L_BC term).
# CPU scale on the simulated WB-50.
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: dp
dataset: wb50-sim
method: filtered_bc
hierarchy: r1_21dof
tasks: [0]
critic_preset: cpu
critic_steps: 2000
critic_batch_size: 64
chunk_size: 16
critic_lr: 0.0003
policy_options: {preset: cpu}
policy_steps: 3000
policy_batch_size: 64
policy_lr: 0.001
