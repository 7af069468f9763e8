"""Credit assignment on WB-Sim (the paper's Figure 5): does a level's credit flag the chunks in
which *its* body part made the mistake, and does the advantage alone rank a successful
episode's chunks over a failed one's?

    python benchmarks/credit.py RUN [RUN ...] [--out benchmarks/results/credit.json]

WB-Sim records, frame by frame, which part is erring (`error_part`: 0 base, 1 torso, 2 arms,
-1 none) and whether that mistake is later corrected (`error_corrected`: 1, 0, -1 none;
docs/SIM.md). A chunk (the critic's k frames from h) "holds an uncorrected <part> mistake" when
one of its frames is in such a mistake; it is clean when none of its frames errs. A corrected
mistake costs a few steps' penalty, so its true advantage is about 0: it counts as neither.
A chunk holds a mistake's *onset* when the mistake's first frame is among its k frames (its
first state is still the expert episode's, so the data holds the expert's chunk at the same
state: the one place where an advantage is identified from the data itself, not from how the
critic generalises across states). Later chunks of an uncorrected mistake start from states
the mistake made, where the data has only that one behaviour.

For each HVD run (hierarchical or flat), on the run's own training frames and its cached
advantages u_i = Q_i(s, a_<=i) - V(s), for both level credits (objectives.level_credit:
`paper` u_i, `increment` Q_i - Q_{i-1}):
- the credit matrix: AUC(level, part), the probability that a clean chunk's credit is above that
  of a chunk holding an uncorrected <part> mistake (0.5: the level cannot tell; 1.0: it always
  ranks the mistake lower), over every such chunk ("any") and over the onset chunks ("onset").
  Ideal per-part credit is a high diagonal and 0.5 elsewhere;
- paired at the branch state: WB-Sim's imperfect and rollout episodes repeat an expert episode
  frame for frame up to their first mistake (`branch_of`, `branch_frame`), so each chunk that
  starts at or before the branch frame and reaches into the mistake has a twin, the expert
  episode's chunk from the same frame, at the same state. Per level and erring part: the share
  of pairs in which the expert's chunk gets the higher credit (ties half). A level that does
  not see the erring part's actions gets identical inputs from both twins under `increment`
  only where its own and earlier levels' actions agree: 0.5 is no credit, 1.0 full credit;
- err/clean weight per level: the mean phase-2 weight (the run's weighting with that level
  credit) of chunks holding the level's own part's uncorrected mistake over that of clean
  chunks (ideal: far below 1);
- by episode outcome (`meta/wbsim_episodes.json`), for the non-expert sources: the AUC of a
  successful episode's chunks over a failed one's, by the whole-body advantage u_L = Q_L - V
  (the increments' sum) and by the weights with state_value_share 1 (the advantage alone) and the
  run's own;
- V on failed episodes' last frames against their last reward (the time-out's partial score),
  and the run's held-out critic diagnostics (critic_diagnostics.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch
from common import write_run_report

from hvd_adapters.critic_diagnostics import auc
from hvd_adapters.data.offline import DatasetError
from hvd_adapters.explain import run_frames
from hvd_adapters.objectives import level_credit
from hvd_adapters.sim.dataset import EPISODES_FILE
from hvd_adapters.weights import level_weights

PARTS = {0: "base", 1: "torso", 2: "arms"}
SOURCES = {0: "expert", 1: "imperfect", 2: "rollout"}
MODES = ("paper", "increment")
GROUND_TRUTH = ("error_part", "error_corrected")


def chunk_holds(frame_flags: np.ndarray, data, chunk: int) -> np.ndarray:
    """[N, P] bool: column p of `frame_flags` [N, P] is set in some frame of the chunk that
    starts at each frame (the chunk is cut at its episode's end)."""
    out = np.zeros(frame_flags.shape, bool)
    for e in range(data.num_episodes):
        start, end = int(data.episode_start[e]), int(data.episode_end[e])
        hits = np.vstack([np.zeros((1, frame_flags.shape[1]), int),
                          np.cumsum(frame_flags[start:end], axis=0)])
        idx = np.arange(end - start)
        stop = np.minimum(idx + chunk, end - start)
        out[start:end] = hits[stop] - hits[idx] > 0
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


def read_run(run_dir: Path):
    """The run and its frames, with whichever ground-truth columns the dataset has (data
    without `error_corrected` has `error_part` alone)."""
    try:
        return run_frames(run_dir, columns=GROUND_TRUTH)
    except DatasetError as err:
        if "has no column" not in str(err):
            raise SystemExit(str(err)) from err
    try:
        return run_frames(run_dir, columns=GROUND_TRUTH[:1])
    except DatasetError as err:
        raise SystemExit(str(err)) from err


def _previous_frame(flags: np.ndarray, data) -> np.ndarray:
    """flags [N, P] shifted one frame later within each episode (False at an episode's
    start): where the frame before was flagged."""
    out = np.zeros_like(flags)
    out[1:] = flags[:-1]
    out[np.asarray(data.episode_start)] = False
    return out


def mistake_chunks(data, chunk: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From WB-Sim's ground truth (read_run's columns), per chunk: `holds` [N, P], a frame of
    the chunk is in an uncorrected mistake of part p; `onset` [N, P], such a mistake's first
    frame is in the chunk; `clean` [N], no frame of the chunk errs (a corrected mistake makes a
    chunk neither clean nor erring: its true advantage is about 0)."""
    error_part = data.columns["error_part"].numpy()
    corrected = data.columns.get("error_corrected")
    per_part = np.stack([error_part == p for p in PARTS], axis=1)
    uncorrected = per_part & ((corrected.numpy() == 0)[:, None] if corrected is not None
                              else True)
    holds = chunk_holds(uncorrected, data, chunk)
    onset = chunk_holds(uncorrected & ~_previous_frame(uncorrected, data), data, chunk)
    clean = ~chunk_holds(per_part, data, chunk).any(1)
    return holds, onset, clean


def own_parts(level: str, parts_in_level: list[int]) -> list[int]:
    """The parts a level is credited for: the part it is named after, else every part whose
    dims it holds (a flat critic: all three)."""
    named = [p for p, name in PARTS.items() if name == level]
    return named or parts_in_level


def analyse(run_dir: Path) -> dict:
    policy, data = read_run(run_dir)
    cfg, chunk = policy.config, policy.config.critic_chunk_size
    holds, onset, clean = mistake_chunks(data, chunk)
    source = data.source.numpy()
    levels = list(policy.hierarchy.names)
    level_parts = _parts_of_levels(policy.hierarchy)
    out = {"run": str(run_dir), "levels": levels, "hierarchy": cfg.hierarchy,
           "level_credit": cfg.weighting_settings()["level_credit"],
           "residual": bool(cfg.critic.get("residual")), "frames": int(data.num_frames),
           "ground_truth": "error_part + error_corrected" if "error_corrected" in data.columns
           else "error_part only (every mistake counted as uncorrected)",
           "chunks_clean": int(clean.sum()),
           "chunks_with_uncorrected_error": {PARTS[p]: int(holds[:, p].sum()) for p in PARTS},
           "onset_chunks": {PARTS[p]: int(onset[:, p].sum()) for p in PARTS},
           "credit": {}}
    for mode in MODES:
        credit = level_credit(policy.advantages, mode).numpy()
        run_weights, _ = level_weights(
            policy.advantages, dataclasses.replace(cfg, level_credit=mode), policy.values)
        run_weights = run_weights.numpy()
        entry = {"auc": {}, "auc_onset": {}, "err_over_clean_weight": {},
                 "err_over_clean_weight_onset": {}, "mean_weight": {}}
        for i, name in enumerate(levels):
            entry["auc"][name] = {PARTS[p]: _round(auc(credit[clean, i], credit[holds[:, p], i]))
                                  for p in PARTS}
            entry["auc_onset"][name] = {
                PARTS[p]: _round(auc(credit[clean, i], credit[onset[:, p], i])) for p in PARTS}
            own_onset = onset[:, own_parts(name, level_parts[i])].any(1)
            own = holds[:, own_parts(name, level_parts[i])].any(1)
            clean_w = run_weights[clean, i].mean() if clean.any() else np.nan
            entry["err_over_clean_weight"][name] = (
                _round(float(run_weights[own, i].mean() / clean_w)) if own.any() else None)
            entry["err_over_clean_weight_onset"][name] = (
                _round(float(run_weights[own_onset, i].mean() / clean_w))
                if own_onset.any() else None)
            entry["mean_weight"][name] = {
                "clean": _mean(run_weights[clean, i]),
                **{f"{PARTS[p]} errs": _mean(run_weights[holds[:, p], i]) for p in PARTS}}
        out["credit"][mode] = entry
    out["paired"] = _paired(policy, data, chunk, levels)
    out["outcome"] = _outcome(policy, data, source, holds, onset)
    out["critic_diagnostics"] = policy.critic_stats
    return out


def branch_pairs(data, chunk: int) -> dict[int, tuple[np.ndarray, np.ndarray]] | None:
    """Per erring part, the rows (mistake chunk, expert twin) of every chunk of an episode whose
    first mistake is uncorrected that starts at frame h <= branch frame b with h + chunk > b,
    twinned with the chunk from frame h of the expert episode it branches from (same state).
    None where the dataset has no branching record."""
    path = Path(data.root) / EPISODES_FILE
    if not data.root or not path.exists() or data.episode_index is None:
        return None
    ours = {int(e): i for i, e in enumerate(data.episode_index.tolist())}
    start = data.episode_start.numpy()
    length = (data.episode_end - data.episode_start).numpy()
    pairs: dict[int, tuple[list, list]] = {p: ([], []) for p in PARTS}
    for record in json.loads(path.read_text())["episodes"]:
        mistakes = record.get("mistakes") or []
        twin = record.get("branch_of")
        if not mistakes or twin is None or mistakes[0]["corrected"]:
            continue
        if int(record["episode_index"]) not in ours or int(twin) not in ours:
            continue
        e, x = ours[int(record["episode_index"])], ours[int(twin)]
        b = int(record["branch_frame"])
        part = int(mistakes[0]["part"])
        for h in range(max(0, b - chunk + 1), b + 1):
            if h < length[e] and h < length[x]:
                pairs[part][0].append(start[e] + h)
                pairs[part][1].append(start[x] + h)
    return {p: (np.array(m, int), np.array(t, int)) for p, (m, t) in pairs.items()}


def _paired(policy, data, chunk: int, levels: list[str]) -> dict | None:
    pairs = branch_pairs(data, chunk)
    if pairs is None:
        return None
    out = {"pairs": {PARTS[p]: int(len(m)) for p, (m, _) in pairs.items()}}
    for mode in MODES:
        credit = level_credit(policy.advantages, mode).numpy()
        out[mode] = {}
        for i, name in enumerate(levels):
            row = {}
            for p, (mistake, twin) in pairs.items():
                if len(mistake) == 0:
                    row[PARTS[p]] = None
                    continue
                a, b = credit[twin, i], credit[mistake, i]
                row[PARTS[p]] = _round(float(np.mean((a > b) + 0.5 * (a == b))))
            out[mode][name] = row
    return out


def _outcome(policy, data, source: np.ndarray, holds: np.ndarray,
             onset: np.ndarray) -> dict | None:
    """By episode outcome over the non-expert sources: success-over-failure AUCs, and V on the
    failed episodes' last frames against their last reward.

    `auc_ground_truth` is what a credit that knew WB-Sim's ground truth would reach: -1 on the
    chunks that hold an uncorrected mistake (`holds`, mistake_chunks), 0 elsewhere; and the same
    on the onset chunks alone, the only ones whose first state the data also holds the expert's
    chunk from. Most later chunks of a mistake start at states only that mistake reached, where
    the data has no other action to compare with."""
    succeeded = episode_success(data)
    if succeeded is None:
        return None
    cfg, levels = policy.config, list(policy.hierarchy.names)
    whole = policy.advantages[:, -1].numpy()
    alone, _ = level_weights(policy.advantages, dataclasses.replace(cfg, state_value_share=1.0),
                                 policy.values)
    own, _ = level_weights(policy.advantages, cfg, policy.values)
    rows = source != 0
    won, lost = rows & succeeded, rows & ~succeeded
    episode = data.episode.numpy()
    last = (data.episode_end - 1).numpy()
    failed_last = last[~succeeded[last] & (source[last] != 0)]
    gap = np.abs(policy.values.numpy()[failed_last] - data.reward.numpy()[failed_last])
    return {
        "episodes": {"succeeded": len(np.unique(episode[won])),
                     "failed": len(np.unique(episode[lost]))},
        "auc_whole_body_advantage": _round(auc(whole[won], whole[lost])),
        "auc_weight_advantage_alone": {n: _round(auc(alone[won, i].numpy(),
                                                     alone[lost, i].numpy()))
                                       for i, n in enumerate(levels)},
        "auc_weight_run": {n: _round(auc(own[won, i].numpy(), own[lost, i].numpy()))
                           for i, n in enumerate(levels)},
        "auc_ground_truth": {
            name: _round(auc(-marked[won].any(1).astype(float), -marked[lost].any(1).astype(float)))
            for name, marked in (("every_mistake_chunk", holds), ("onset_chunks", onset))},
        "failed_last_frame": {"episodes": int(len(failed_last)),
                              "v_minus_reward_abs_mean": _mean(gap),
                              "share_within_0.1": _mean((gap <= 0.1).astype(float))},
    }


def _parts_of_levels(hierarchy) -> list[list[int]]:
    """Per level, the parts (R1 base 0:3, torso 3:7, arms 7:21) whose dims it holds."""
    spans = {0: range(0, 3), 1: range(3, 7), 2: range(7, 21)}
    return [[p for p, dims in spans.items() if set(dims) & set(level.dims)]
            for level in hierarchy.levels]


def _mean(values: np.ndarray) -> float | None:
    return round(float(np.mean(values)), 3) if len(values) else None


def _round(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), 3)


def table(results: list[dict]) -> str:
    lines = []
    for r in results:
        lines.append(f"{r['run']} (hierarchy {r['hierarchy']}; clean chunks {r['chunks_clean']}, "
                     f"with an uncorrected mistake {r['chunks_with_uncorrected_error']}; "
                     f"ground truth: {r['ground_truth']})")
        for which, suffix in (("every chunk holding it", ""), ("its onset chunks", "_onset")):
            lines.append(f"  credit matrix AUC(clean over <part>'s uncorrected mistake), "
                         f"{which}; err/clean weight of the level's own part")
            lines += _matrix_lines(r["levels"], {m: r["credit"][m]["auc" + suffix]
                                                 for m in MODES},
                                   {m: r["credit"][m]["err_over_clean_weight" + suffix]
                                    for m in MODES})
        pr = r.get("paired")
        if pr:
            lines.append(f"  paired at the branch state: P(expert twin's credit > the mistake "
                         f"chunk's), pairs {pr['pairs']}")
            lines += _matrix_lines(r["levels"], {m: pr[m] for m in MODES})
        o = r.get("outcome")
        if o:
            lines.append(f"  by outcome ({o['episodes']['succeeded']} succeeded, "
                         f"{o['episodes']['failed']} failed non-expert episodes): AUC(succeeded "
                         f"over failed) by Q_L - V {_fmt(o['auc_whole_body_advantage'])}; by "
                         "weight with the advantage alone " + ", ".join(
                             f"{n} {_fmt(v)}" for n, v in o["auc_weight_advantage_alone"].items())
                         + "; by the run's weight " + ", ".join(
                             f"{n} {_fmt(v)}" for n, v in o["auc_weight_run"].items()))
            if "auc_ground_truth" in o:
                g = o["auc_ground_truth"]
                lines.append(f"  a ground-truth credit (-1 on chunks holding an uncorrected "
                             f"mistake) would reach {_fmt(g['every_mistake_chunk'])}; on the "
                             f"onset chunks alone {_fmt(g['onset_chunks'])}")
            f = o["failed_last_frame"]
            lines.append(f"  failed episodes' last frame: |V - r| mean "
                         f"{_fmt(f['v_minus_reward_abs_mean'])} over {f['episodes']} episodes, "
                         f"{_fmt(f['share_within_0.1'])} within 0.1")
        d = r.get("critic_diagnostics") or {}
        if d.get("splits"):
            td = {k: v["td_loss"] for k, v in d["splits"].items()}
            auc_first = {k: v["v_success_auc_first_frames"] for k, v in d["splits"].items()}
            lines.append(f"  held-out critic: TD loss {td}, V's full-score AUC on first frames "
                         f"{auc_first}, held-out/train {d.get('held_out_over_train_td_loss')}")
    return "\n".join(lines)


def _matrix_lines(levels: list[str], matrices: dict[str, dict],
                  ratios: dict[str, dict] | None = None) -> list[str]:
    """One row per level: each mode's matrix row over the parts, and its err/clean ratio."""
    header = "".join(f"{PARTS[p]:>7}" for p in PARTS)
    tail = "  err/clean" if ratios else ""
    lines = [f"  {'level':9}" + "".join(f"  {m + ':':<10}{header}{tail}" for m in matrices)]
    for name in levels:
        cells = ""
        for mode, matrix in matrices.items():
            cells += f"  {'':10}" + "".join(f"{_fmt(matrix[name][PARTS[p]]):>7}" for p in PARTS)
            cells += f"  {_fmt(ratios[mode][name]):>9}" if ratios else ""
        lines.append(f"  {name:9}{cells}")
    return lines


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
