# dp on wb50: Residual decomposition (Table 16): Q_i = Q_{i-1} + delta_i.
base: hvd.yaml
critic: {residual: true}
