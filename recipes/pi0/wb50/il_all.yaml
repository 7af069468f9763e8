# pi0 on wb50: Imitation on all data, unweighted: separates what HVD gains from more data from what it gains from reweighting.
# full scale, the paper's settings (Table 9, Table 10).
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: pi0
dataset: wb50
method: il_all
hierarchy: r1_21dof
tasks: [0]
chunk_size: 20
policy_options:
  preset: full
  pi0: {chunk_size: 20, n_action_steps: 20}
policy_steps: 50000
policy_batch_size: 32
