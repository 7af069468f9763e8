# wbvima on wb50: Imitation on the expert subset only: the paper's IL baseline (Table 1).
# full scale, the paper's settings (Tables 6-7, Table 10).
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: wbvima
dataset: wb50
method: il_expert
hierarchy: r1_21dof
tasks: [0]
chunk_size: 20
policy_options: {preset: full}
policy_steps: 300000
policy_batch_size: 32
