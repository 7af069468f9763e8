# pi0 on wb50: HVD (Table 1) with the product's default weighting (weighting: normalized; hvd_paper.yaml: Eq. 7 exactly): hierarchical critic base -> torso -> arms, AWR + BC.
# full scale, the paper's settings (Table 9, Table 10).
base: ../../base/wb50.yaml
policy: pi0
policy_options:
  preset: full
  pi0: {chunk_size: 20, n_action_steps: 20}
policy_steps: 50000
