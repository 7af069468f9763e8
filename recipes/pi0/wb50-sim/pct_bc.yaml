# pi0 on wb50-sim: %BC (return-filtered BC, Chen et al. 2021): imitation on each task's top 25 % of episodes by return; the baseline HVD must beat.
# CPU scale on the simulated WB-50.
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: pi0
dataset: wb50-sim-small-rgb
method: pct_bc
pct_bc_fraction: 0.25
hierarchy: r1_21dof
tasks: [0]
chunk_size: 16
policy_options:
  preset: tiny
  pi0: {max_state_dim: 64}
policy_steps: 2000
policy_batch_size: 32
policy_lr: 0.001
