"""All of the paper's simulated tables in one pool, sharing runs (Table 1's HVD run is also
Table 2's and the ablations' default row).

    python benchmarks/suite.py --preset cpu [--jobs 2] [--budget-min 90] [--only table1,table14]

Runs in priority order: Tables 1-2 on dp (with the std-normalised HVD row), Table 1 on wbvima
and pi0, Table 14, the ablations, Table 14's std-normalised rows; with --budget-min (cpu preset:
90) a run that would end after the budget is skipped and marked so, and calling it again runs
what is missing (finished runs with the same settings are reused, never retrained).
Measured here (cpu preset, two runs at a time): a run takes 6-16 minutes (training 5-16, 10
rollouts 1-2.5), so the 23 runs need about two hours (measured over three calls); by those
run times 90 minutes cover Tables 1, 2 and 14 (17 runs, an estimate: not timed in one call).
The cost ratios are a separate script: `python benchmarks/cost.py --preset cpu`.
"""

import sys

from tables import main

if __name__ == "__main__":
    sys.exit(main(["table1", "table2", "table14", "ablations"], __doc__))
