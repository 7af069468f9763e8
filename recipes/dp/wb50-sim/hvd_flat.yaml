# dp on wb50-sim: HVD without hierarchy (Table 2): one critic level holding all 21 dims.
# CPU scale on the simulated WB-50.
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: dp
dataset: wb50-sim
method: hvd
hierarchy: flat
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
