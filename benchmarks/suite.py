"""All of issue 7's simulated tables in one pool, sharing runs (Table 1's HVD run is also Table 2's
and the ablations' default row).

    python benchmarks/suite.py --preset cpu [--jobs 2] [--budget-min 90] [--only table1,table14]

Runs in priority order: Table 1 (dp, wbvima, pi0), Table 2, Table 14, the ablations; with
--budget-min (cpu preset: 90) a run that would end after the budget is skipped and marked so.
The cost ratios are a separate script: `python benchmarks/cost.py --preset cpu`.
"""

import sys

from tables import main

if __name__ == "__main__":
    sys.exit(main(["table1", "table2", "table14", "ablations"], __doc__))
