"""Tables 1 and 2 on WB-Sim: IL vs HVD per backbone, and HVD without hierarchy.

    python benchmarks/table1.py --preset cpu [--only table1|table2] [--jobs 2] [--budget-min 90]

Table 1: for dp, wbvima and pi0 (tiny), on one task of a generated WB-50-composition dataset
(40 expert episodes + WB-50's share of imperfect teleoperation and rollouts): IL on the expert
part, HVD on all data, and IL on all data unweighted (the row the paper lacks: what more data
gives without reweighting). Table 2: HVD with a flat critic (one level), same data and budget.
Every run is then rolled out in WB-Sim with the paper's perturbations (pose, object, distractor).
Writes benchmarks/results/table{1,2}_<preset>.{json,md,png}, rewritten as each run finishes.
cpu preset: 11 runs, about 60 minutes with two at a time on this 2-core machine (measured:
6-16 minutes a run; wbvima's HVD run the longest).
"""

import sys

from tables import main

if __name__ == "__main__":
    sys.exit(main(["table1", "table2"], __doc__))
