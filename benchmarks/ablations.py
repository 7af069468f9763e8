"""Tables 3, 15 and 16 on WB-Sim, and the advantage-normalisation switch.

    python benchmarks/ablations.py --preset cpu [--jobs 2] [--budget-min 90]

DP, HVD, one task, same budget: single-task (the default: base > torso > arms, product Q) vs
multi-task (trained on two tasks, Table 3), the order arms > torso > base (Table 15), the
residual decomposition Q_i = Q_{i-1} + delta_i (Table 16), and advantages divided by their
standard deviation before Eq. 7 (the switch `advantage_normalization`). Evaluated on the
first task.
Writes benchmarks/results/ablations_<preset>.{json,md,png}.
cpu preset: 5 runs (one shared with Table 1), about 25 minutes with two at a time on this 2-core
machine (measured: 7-9 minutes a run).
"""

import sys

from tables import main

if __name__ == "__main__":
    sys.exit(main(["ablations"], __doc__))
