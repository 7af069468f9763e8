# wbvima on wb50-sim: HVD (Table 1) with the product's default weighting (weighting: normalized; hvd_paper.yaml: Eq. 7 exactly): hierarchical critic base -> torso -> arms, AWR + BC.
# CPU scale on the simulated WB-50.
base: ../../base/wb50-sim.yaml
policy: wbvima
dataset: wb50-sim-small-pcd
policy_options: {preset: cpu}
policy_steps: 3000
policy_batch_size: 64
