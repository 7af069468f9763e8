# dp on wb50: HVD with the paper's weighting exactly (Eq. 6/7, alpha = 1; the product's default is weighting: normalized, hvd.yaml).
# full scale, the paper's settings (Table 8, Table 10).
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: dp
dataset: wb50
method: hvd
weighting: paper
hierarchy: r1_21dof
tasks: [0]
critic_preset: paper
critic_steps: 30000
critic_batch_size: 32
chunk_size: 20
policy_options: {preset: full}
policy_steps: 100000
policy_batch_size: 32
