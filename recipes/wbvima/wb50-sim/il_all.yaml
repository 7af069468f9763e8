# wbvima on wb50-sim: Imitation on all data, unweighted: separates what HVD gains from more data from what it gains from reweighting.
base: hvd.yaml
method: il_all
