# wbvima on wb50: HVD (Table 1) with the product's default weighting (weighting: normalized; hvd_paper.yaml: Eq. 7 exactly): hierarchical critic base -> torso -> arms, AWR + BC.
# full scale, the paper's settings (Tables 6-7, Table 10).
base: ../../base/wb50.yaml
policy: wbvima
policy_options: {preset: full}
policy_steps: 300000
