# wbvima on wb50-sim: Imitation on all data, unweighted: separates what HVD gains from more data from what it gains from reweighting.
# CPU scale on the simulated WB-50.
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: wbvima
dataset: wb50-sim-small-pcd
method: il_all
hierarchy: r1_21dof
tasks: [0]
chunk_size: 16
policy_options: {preset: cpu}
policy_steps: 3000
policy_batch_size: 64
policy_lr: 0.001
