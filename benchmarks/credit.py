"""Credit assignment on WB-Sim (the paper's Figure 5): does a level's advantage flag the chunks
in which *its* body part made the mistake?

    python benchmarks/credit.py RUN [RUN ...] [--out benchmarks/results/credit.json]

WB-Sim's imperfect teleoperation records, frame by frame, which part is erring (`error_part`:
0 base, 1 torso, 2 arms, -1 none). For each HVD run (hierarchical or flat), on the run's own
training frames and its cached advantages u_i = Q_i(s, a_<=i) - V(s) (Eq. 7's input), this
reports per level:
- the mean advantage (in units of the level's standard deviation) of chunks by data source and,
  for imperfect teleoperation, by the part erring anywhere in the chunk;
- AUC(level, part): the probability that a clean imperfect-teleop chunk has a higher advantage
  than a chunk where `part` errs (0.5: the level cannot tell; 1.0: it always ranks the mistake
  lower). With Q_i reading a_<=i, a base mistake should lower every level and an arm mistake
  only the arm level: ideal hierarchical credit assignment is high AUC on and below the
  diagonal, 0.5 above it;
- by episode outcome (WB-Sim's `meta/wbsim_episodes.json`), for imperfect teleoperation and
  rollouts: the mean weight of chunks from episodes that succeeded and from those that failed,
  and the AUC of a successful episode's chunks over a failed one's, by advantage u_i and by the
  weight phase 2 uses (which, with value_baseline < 1, also reads V(s)). The rollouts
  (source 2) have no `error_part`: their episode's outcome is the only ground truth of how
  good their chunks are.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from common import write_run_report

from hvd_adapters.data.offline import DatasetError
from hvd_adapters.explain import run_frames
from hvd_adapters.sim.dataset import EPISODES_FILE
from hvd_adapters.train import advantage_weights

PARTS = {0: "base", 1: "torso", 2: "arms"}
SOURCES = {0: "expert", 1: "imperfect", 2: "rollout"}


def chunk_errors(error_part: np.ndarray, data, chunk: int) -> np.ndarray:
    """[N, 3] bool: part p errs in some frame of the chunk that starts at each frame."""
    out = np.zeros((len(error_part), 3), bool)
    for e in range(data.num_episodes):
        start, end = int(data.episode_start[e]), int(data.episode_end[e])
        for p in PARTS:
            hit = np.r_[0, np.cumsum(error_part[start:end] == p)]
            idx = np.arange(end - start)
            stop = np.minimum(idx + chunk, end - start)
            out[start:end, p] = hit[stop] - hit[idx] > 0
    return out


def episode_success(data) -> np.ndarray | None:
    """[N] bool: the frame's episode succeeded (WB-Sim's meta/wbsim_episodes.json), or None
    where the dataset has no such record (not WB-Sim data, or a merged dataset)."""
    path = Path(data.root) / EPISODES_FILE
    if not data.root or not path.exists() or data.episode_index is None:
        return None
    success = {int(e["episode_index"]): bool(e["success"])
               for e in json.loads(path.read_text())["episodes"]}
    try:
        per_episode = np.array([success[int(i)] for i in data.episode_index])
    except KeyError:
        return None
    return per_episode[data.episode.numpy()]


def auc(clean: np.ndarray, flagged: np.ndarray) -> float | None:
    """P(a clean chunk's advantage > a flagged chunk's), ties counting half (Mann-Whitney U)."""
    if len(clean) == 0 or len(flagged) == 0:
        return None
    ranked = np.sort(clean)
    below = np.searchsorted(ranked, flagged, side="left")
    not_above = np.searchsorted(ranked, flagged, side="right")
    greater = len(ranked) - not_above
    return float((greater + 0.5 * (not_above - below)).sum() / (len(clean) * len(flagged)))


def analyse(run_dir: Path) -> dict:
    try:
        policy, data = run_frames(run_dir, columns=("error_part",))
    except DatasetError as err:
        raise SystemExit(str(err)) from err
    adv = policy.advantages.numpy()
    errors = chunk_errors(data.columns["error_part"].numpy(), data, policy.config.chunk_size)
    source = data.source.numpy()
    z = adv / adv.std(0, keepdims=True).clip(min=1e-8)
    imperfect = source == 1
    clean = imperfect & ~errors.any(1)
    levels = list(policy.hierarchy.names)
    out = {"run": str(run_dir), "levels": levels, "hierarchy": policy.config.hierarchy,
           "residual": bool(policy.config.critic.get("residual")),
           "frames": int(data.num_frames), "chunks_clean_imperfect": int(clean.sum()),
           "chunks_with_error": {PARTS[p]: int((imperfect & errors[:, p]).sum()) for p in PARTS},
           "mean_advantage_z": {}, "auc": {}}
    # the weights phase 2 uses (the run's own settings), and those of weighting=normalized
    own, _ = advantage_weights(policy.advantages, policy.config, policy.values)
    normalized_config = policy.config.reweighted(weighting="normalized")
    normalized, _ = advantage_weights(policy.advantages, normalized_config, policy.values)
    out["mean_weight"], out["mean_weight_normalized"] = {}, {}
    masks = {SOURCES[s]: source == s for s in SOURCES}
    masks["imperfect, clean chunk"] = clean
    masks.update({f"imperfect, {PARTS[p]} errs": imperfect & errors[:, p] for p in PARTS})
    for i, name in enumerate(levels):
        out["mean_advantage_z"][name] = _means(z[:, i], masks)
        out["mean_weight"][name] = _means(own[:, i].numpy(), masks)
        out["mean_weight_normalized"][name] = _means(normalized[:, i].numpy(), masks)
        out["auc"][name] = {PARTS[p]: auc(z[clean, i], z[imperfect & errors[:, p], i])
                            for p in PARTS}
    succeeded = episode_success(data)
    if succeeded is not None:
        out["outcome"] = {}
        episode = data.episode.numpy()
        for s in (1, 2):
            won, lost = (source == s) & succeeded, (source == s) & ~succeeded
            outcome = {"succeeded": won, "failed": lost}
            out["outcome"][SOURCES[s]] = {
                "episodes": {k: len(np.unique(episode[m])) for k, m in outcome.items()},
                "chunks": {k: int(m.sum()) for k, m in outcome.items()},
                "mean_weight": {name: _means(own[:, i].numpy(), outcome)
                                for i, name in enumerate(levels)},
                "auc_success_over_failure": {name: auc(z[won, i], z[lost, i])
                                             for i, name in enumerate(levels)},
                "auc_weight_success_over_failure": {
                    name: auc(own[won, i].numpy(), own[lost, i].numpy())
                    for i, name in enumerate(levels)}}
    return out


def _means(values: np.ndarray, masks: dict) -> dict:
    return {g: (round(float(values[m].mean()), 3) if m.any() else None) for g, m in masks.items()}


def table(results: list[dict]) -> str:
    lines = []
    for r in results:
        lines.append(f"{r['run']} (hierarchy {r['hierarchy']}, residual {r['residual']}; clean "
                     f"imperfect chunks {r['chunks_clean_imperfect']}, with an error "
                     f"{r['chunks_with_error']})")
        lines.append("  AUC: does the level rank a chunk where <part> errs below a clean one?")
        groups = ["expert", "imperfect, clean chunk", *(f"imperfect, {p} errs" for p in
                                                         PARTS.values()), "rollout"]
        lines.append("  level    " + "".join(f"{PARTS[p]:>8}" for p in PARTS)
                     + "   mean weight (run's / weighting=normalized): " + ", ".join(groups))
        for name in r["levels"]:
            a = r["auc"][name]
            cells = "".join(f"{a[PARTS[p]]:8.2f}" if a[PARTS[p]] is not None else f"{'-':>8}"
                            for p in PARTS)
            w, ws = r["mean_weight"][name], r["mean_weight_normalized"][name]
            weights = " ".join(f"{_fmt(w[g])}/{_fmt(ws[g])}" for g in groups)
            lines.append(f"  {name:9}{cells}   {weights}")
        for src, o in r.get("outcome", {}).items():
            lines.append(f"  {src} by episode outcome ({o['episodes']['succeeded']} succeeded, "
                         f"{o['episodes']['failed']} failed): mean weight succeeded / failed, "
                         "AUC(succeeded over failed) by advantage, by weight")
            for name in r["levels"]:
                w = o["mean_weight"][name]
                lines.append(f"    {name:9}{_fmt(w['succeeded'])} / {_fmt(w['failed'])}   "
                             f"{_fmt(o['auc_success_over_failure'][name])}, "
                             f"{_fmt(o['auc_weight_success_over_failure'][name])}")
    return "\n".join(lines)


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="HVD run folders (trained on a WB-Sim dataset)")
    p.add_argument("--out", default="benchmarks/results/credit.json")
    args = p.parse_args()
    torch.set_num_threads(1)
    results = [analyse(Path(r)) for r in args.runs]
    write_run_report(args.out, results)
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
