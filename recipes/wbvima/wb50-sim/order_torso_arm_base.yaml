# wbvima on wb50-sim: Decomposition order torso -> arm -> base (Table 15).
base: hvd.yaml
level_order: [torso, arms, base]
