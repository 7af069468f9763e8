# wbvima on wb50-sim: HVD (Table 1) with the product's default weighting (weighting: normalized; hvd_paper.yaml: Eq. 7 exactly): hierarchical critic base -> torso -> arms, AWR + BC.
# CPU scale on the simulated WB-50.
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
policy: wbvima
dataset: wb50-sim-small-pcd
method: hvd
hierarchy: r1_21dof
tasks: [0]
critic_preset: cpu
critic_steps: 2000
critic_batch_size: 64
chunk_size: 16
critic_lr: 0.0003
policy_options: {preset: cpu}
policy_steps: 3000
policy_batch_size: 64
policy_lr: 0.001
