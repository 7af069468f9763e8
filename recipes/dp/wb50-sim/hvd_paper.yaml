# dp on wb50-sim: HVD with the paper's weighting exactly (Eq. 6/7, alpha = 1; the product's default is weighting: normalized, hvd.yaml).
# CPU scale on the simulated WB-50.
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: dp
dataset: wb50-sim
method: hvd
weighting: paper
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
