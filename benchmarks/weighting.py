"""The weighting sweep (issue: "HVD must tell good data from bad"): on the cached advantages of
trained critics, what each weighting setting makes of them, with no policy training.

    python benchmarks/weighting.py RUN [RUN ...] [--out benchmarks/results/weighting.json]

RUN: HVD run folders (phase 1 finished) trained on WB-Sim data. For every setting in SETTINGS,
per hierarchy level: the mean weight of expert, imperfect-teleop and rollout chunks, the
expert / rollout ratio, the effective sample size (ESS / N), the clipped share and, from
WB-Sim's ground truth (credit.mistake_chunks), the mean weight of imperfect chunks that hold an
uncorrected mistake of the level's own part divided by that of clean imperfect chunks
("err/clean"; a corrected mistake's chunk is neither). The targets: expert /
rollout >= 1.5 and err/clean <= 0.5 on every level. The critic never reads `source`: the
weights separate sources only as far as its advantages do.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from common import write_results
from credit import mistake_chunks, read_run

from hvd_adapters.weights import effective_sample_size, level_weights

SETTINGS: dict[str, dict] = {
    "paper (Eq. 7, alpha 1)": {"weighting": "paper"},
    "paper, std switch": {"weighting": "paper", "advantage_normalization": "std"},
    "Eq. 7, weight_temperature 10": {"weighting": "paper", "weight_temperature": 10.0},
    "Eq. 7, standardized, ESS 0.5": {"weighting": "normalized", "weight_function": "eq7",
                                     "state_value_share": 1.0},
    "normalized, ESS 0.7": {"weighting": "normalized", "target_ess": 0.7, "state_value_share": 1.0},
    "normalized, ESS 0.5": {"weighting": "normalized", "target_ess": 0.5, "state_value_share": 1.0},
    "normalized, ESS 0.3": {"weighting": "normalized", "target_ess": 0.3, "state_value_share": 1.0},
    "normalized, baseline 0.5, ESS 0.7": {"weighting": "normalized", "target_ess": 0.7,
                                          "state_value_share": 0.5},
    "normalized, baseline 0.5, ESS 0.5": {"weighting": "normalized", "target_ess": 0.5,
                                          "state_value_share": 0.5},
    "normalized, baseline 0.5, ESS 0.3": {"weighting": "normalized", "target_ess": 0.3,
                                          "state_value_share": 0.5},
    "normalized, baseline 0, ESS 0.5": {"weighting": "normalized", "target_ess": 0.5,
                                        "state_value_share": 0.0},
    "normalized, baseline 0.5, ESS 0.5, increment": {
        "weighting": "normalized", "target_ess": 0.5, "state_value_share": 0.5,
        "level_credit": "increment"},
    "normalized, ESS 0.5, increment": {"weighting": "normalized", "target_ess": 0.5,
                                       "state_value_share": 1.0, "level_credit": "increment"},
    "paper, increment": {"weighting": "paper", "level_credit": "increment"},
    "filtered BC (u > 0)": {"method": "filtered_bc"},
    "filtered BC, baseline 0.5": {"method": "filtered_bc", "state_value_share": 0.5},
}
# The two rows that say whether V(s) in the baseline is still needed (report.weighting_finding):
# the default weighting (config.WEIGHTING_PRESETS["normalized"]) and the same on the advantage
# alone.
DEFAULT_ROW = "normalized, baseline 0.5, ESS 0.5, increment"
ADVANTAGE_ALONE_ROW = "normalized, ESS 0.5, increment"
# Which part a level answers for, by name (WB-Sim's error_part: 0 base, 1 torso, 2 arms).
LEVEL_PART = {"base": 0, "torso": 1, "arms": 2}


def sweep(run_dir: Path) -> dict:
    policy, data = read_run(run_dir)
    errors, _, clean = mistake_chunks(data, policy.config.critic_chunk_size)
    source = data.source.numpy()
    imperfect = source == 1
    clean = imperfect & clean
    levels = list(policy.hierarchy.names)
    rows = []
    for label, overrides in SETTINGS.items():
        # a row without level_credit reads the paper's u_i, whatever the run used
        config = policy.config.reweighted(**{"level_credit": "paper", **overrides})
        weights, stats = level_weights(policy.advantages, config, policy.values)
        w = weights.numpy()
        ess = effective_sample_size(weights).tolist()
        row = {"setting": label, "overrides": overrides, "levels": {}}
        for i, name in enumerate(levels):
            by = {s: float(w[source == k, i].mean()) for k, s in
                  ((0, "expert"), (1, "imperfect"), (2, "rollout")) if (source == k).any()}
            level = {"by_source": by, "ess": ess[i],
                     "clipped": stats["fraction_clipped_by_level"][i],
                     "expert_over_rollout": by["expert"] / max(by["rollout"], 1e-12)
                     if "expert" in by and "rollout" in by else None}
            part = LEVEL_PART.get(name)
            if part is not None and clean.any() and (imperfect & errors[:, part]).any():
                level["err_over_clean"] = float(w[imperfect & errors[:, part], i].mean()
                                                / max(w[clean, i].mean(), 1e-12))
            row["levels"][name] = level
        rows.append(row)
    return {"run": str(run_dir), "dataset": json.loads((run_dir / "config.json").read_text())[
        "dataset"], "frames": int(data.num_frames), "composition": data.composition(),
        "levels": levels, "rows": rows}


def table(result: dict) -> str:
    levels = result["levels"]
    head = ("| setting | " + " | ".join(
        f"{n}: exp/imp/roll (exp/roll), err/clean, ESS" for n in levels) + " |")
    lines = [f"{result['run']} ({result['frames']} frames)", "", head,
             "|" + "---|" * (len(levels) + 1)]
    for row in result["rows"]:
        cells = []
        for n in levels:
            lv = row["levels"][n]
            b = lv["by_source"]
            ratio = lv["expert_over_rollout"]
            err = lv.get("err_over_clean")  # None: no imperfect chunk holds such a mistake
            cells.append(f"{b.get('expert', np.nan):.2f}/{b.get('imperfect', np.nan):.2f}/"
                         f"{b.get('rollout', np.nan):.2f} ({ratio:.2f}), "
                         f"{'-' if err is None else f'{err:.2f}'}, {lv['ess']:.2f}")
        lines.append(f"| {row['setting']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", default="benchmarks/results/weighting.json")
    args = p.parse_args()
    torch.set_num_threads(1)
    results = [sweep(Path(r)) for r in args.runs]
    write_results(args.out, {"runs": results})
    text = "\n\n".join(table(r) for r in results)
    Path(args.out).with_suffix(".md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
