# pi0 on wb50: Multi-task (Table 3): one language-conditioned critic and policy over all five tasks.
# full scale, the paper's settings (Table 9, Table 10).
policy: pi0
dataset: wb50
method: hvd
hierarchy: r1_21dof
tasks: null
critic_preset: paper
critic_steps: 30000
critic_batch_size: 32
chunk_size: 20
policy_options:
  preset: full
  pi0: {chunk_size: 20, n_action_steps: 20}
policy_steps: 50000
policy_batch_size: 32
