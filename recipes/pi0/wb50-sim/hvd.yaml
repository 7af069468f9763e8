# pi0 on wb50-sim: HVD (Table 1) with the product's default weighting (weighting: normalized; hvd_paper.yaml: Eq. 7 exactly): hierarchical critic base -> torso -> arms, AWR + BC.
# CPU scale on the simulated WB-50.
base: ../../base/wb50-sim.yaml
policy: pi0
dataset: wb50-sim-small-rgb
policy_options:
  preset: tiny
  pi0: {max_state_dim: 64}
policy_steps: 2000
policy_batch_size: 32
