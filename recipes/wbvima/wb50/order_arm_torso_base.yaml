# wbvima on wb50: Decomposition order arm -> torso -> base (Table 15).
base: hvd.yaml
level_order: [arms, torso, base]
