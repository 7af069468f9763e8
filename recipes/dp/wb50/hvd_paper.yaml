# dp on wb50: HVD with the paper's weighting exactly (Eq. 6/7, alpha = 1; the product's default is weighting: normalized, hvd.yaml).
base: hvd.yaml
weighting: paper
