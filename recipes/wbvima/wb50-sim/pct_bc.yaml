# wbvima on wb50-sim: %BC (return-filtered BC, Chen et al. 2021): imitation on each task's top 25 % of episodes by return; the baseline HVD must beat.
base: hvd.yaml
method: pct_bc
pct_bc_fraction: 0.25
