# dp on wb50: advantage-filtered BC: the same critics as HVD, then imitation of the chunks whose level advantage is > 0, per level (weights 1/0, no L_BC term).
base: hvd.yaml
method: filtered_bc
