# dp on wb50: %BC (return-filtered BC, Chen et al. 2021): imitation on each task's top 25 % of episodes by return; the baseline HVD must beat.
# full scale, the paper's settings (Table 8, Table 10).
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: dp
dataset: wb50
method: pct_bc
pct_bc_fraction: 0.25
hierarchy: r1_21dof
tasks: [0]
chunk_size: 20
policy_options: {preset: full}
policy_steps: 100000
policy_batch_size: 32
