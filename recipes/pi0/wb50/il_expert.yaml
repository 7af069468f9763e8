# pi0 on wb50: Imitation on the expert subset only: the paper's IL baseline (Table 1).
base: hvd.yaml
method: il_expert
