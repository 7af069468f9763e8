# pi0 on wb50-sim: Multi-task (Table 3): one language-conditioned critic and policy over all five tasks.
# CPU scale on the simulated WB-50.
policy: pi0
dataset: wb50-sim-small-rgb
method: hvd
hierarchy: r1_21dof
tasks: null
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
