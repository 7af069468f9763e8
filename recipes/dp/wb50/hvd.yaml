# dp on wb50: HVD (Table 1) with the product's default weighting (weighting: normalized; hvd_paper.yaml: Eq. 7 exactly): hierarchical critic base -> torso -> arms, AWR + BC.
# full scale, the paper's settings (Table 8, Table 10).
base: ../../base/wb50.yaml
policy: dp
policy_options: {preset: full}
policy_steps: 100000
