# wbvima on wb50: Decomposition order base -> torso -> arm (Table 15; the default).
base: hvd.yaml
level_order: [base, torso, arms]
