# pi0 on wb50-sim: Multi-task (Table 3): one language-conditioned critic and policy over all five tasks.
base: hvd.yaml
tasks: null
