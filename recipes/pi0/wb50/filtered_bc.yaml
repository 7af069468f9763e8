# pi0 on wb50: advantage-filtered BC: the same critics as HVD, then imitation of the chunks whose level advantage is > 0, per level (weights 1/0, no L_BC term).
# full scale, the paper's settings (Table 9, Table 10).
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: pi0
dataset: wb50
method: filtered_bc
hierarchy: r1_21dof
tasks: [0]
critic_preset: paper
critic_steps: 30000
critic_batch_size: 32
chunk_size: 20
policy_options:
  preset: full
  pi0: {chunk_size: 20, n_action_steps: 20}
policy_steps: 50000
policy_batch_size: 32
