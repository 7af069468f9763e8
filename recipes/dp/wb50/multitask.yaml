# dp on wb50: Multi-task (Table 3): one language-conditioned critic and policy over all five tasks.
# full scale, the paper's settings (Table 8, Table 10).
policy: dp
dataset: wb50
method: hvd
hierarchy: r1_21dof
tasks: null
critic_preset: paper
critic_steps: 30000
critic_batch_size: 32
chunk_size: 20
policy_options: {preset: full}
policy_steps: 100000
policy_batch_size: 32
