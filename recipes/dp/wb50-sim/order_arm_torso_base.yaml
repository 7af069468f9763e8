# dp on wb50-sim: Decomposition order arm -> torso -> base (Table 15).
base: hvd.yaml
level_order: [arms, torso, base]
