# wbvima on wb50: Multi-task (Table 3): one language-conditioned critic and policy over all five tasks.
# full scale, the paper's settings (Tables 6-7, Table 10).
policy: wbvima
dataset: wb50
method: hvd
hierarchy: r1_21dof
tasks: null
critic_preset: paper
critic_steps: 30000
critic_batch_size: 32
chunk_size: 20
policy_options: {preset: full}
policy_steps: 300000
policy_batch_size: 32
