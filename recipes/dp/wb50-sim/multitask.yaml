# dp on wb50-sim: Multi-task (Table 3): one language-conditioned critic and policy over all five tasks.
# CPU scale on the simulated WB-50.
policy: dp
dataset: wb50-sim
method: hvd
hierarchy: r1_21dof
tasks: null
critic_preset: cpu
critic_steps: 2000
critic_batch_size: 64
chunk_size: 16
critic_lr: 0.0003
policy_options: {preset: cpu}
policy_steps: 3000
policy_batch_size: 64
policy_lr: 0.001
