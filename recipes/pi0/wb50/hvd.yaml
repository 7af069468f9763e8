# pi0 on wb50: HVD (Table 1) with the product's default weighting (weighting: normalized; hvd_paper.yaml: Eq. 7 exactly): hierarchical critic base -> torso -> arms, AWR + BC.
# full scale, the paper's settings (Table 9, Table 10).
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: pi0
dataset: wb50
method: hvd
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
