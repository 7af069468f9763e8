"""Table 14 on WB-Sim: a fixed 100 episodes of one task at 20 / 50 / 80 % expert.

    python benchmarks/table14.py --preset cpu [--jobs 2] [--budget-min 90]

The rest of each dataset is imperfect teleoperation and policy rollouts in WB-50's ratio
(`common.expert_fraction_mix`); the episode seeds are shared, so the 20 % dataset's expert
episodes are the first of the 50 % one's. IL trains on the expert part, HVD on all 100 episodes;
same budget. Writes benchmarks/results/table14_<preset>.{json,md,png}.
cpu preset: 6 runs (DP; 3 more with std-normalised advantages), about 35 minutes (50 with
them) with two at a time on this 2-core machine (measured: 6-8 minutes a run).
"""

import sys

from tables import main

if __name__ == "__main__":
    sys.exit(main(["table14"], __doc__))
