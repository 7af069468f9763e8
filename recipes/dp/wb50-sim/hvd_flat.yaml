# dp on wb50-sim: HVD without hierarchy (Table 2): one critic level holding all 21 dims.
base: hvd.yaml
hierarchy: flat
