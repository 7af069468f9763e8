"""Task-complexity metrics (paper App. B.6) and dataset composition (paper Fig. 20).

Per expert trajectory of 21-DoF joint states q_t (t = 1..T):
  C_time      = T * dt                                   (Eq. 11)
  C_kinematic = sum_t ||q_{t+1} - q_t||_1                (Eq. 12)
  C_control   = sum_t ||q_{t+2} - 3 q_{t+1} + 3 q_t - q_{t-1}||_2   (Eq. 13, jerk)
  C_coord     = #{j : Var_t(q_j) > eps}                  (Eq. 14)
each averaged over a task's expert trajectories, min-max normalised across tasks, and averaged
into C_final.

``dataset_stats(root)`` reads a LeRobotDataset v3 folder (parquet under ``data/``) — the joint
states are ``observation.state[:, :21]`` (wb50-sim: base odometry, torso, arms, grippers; a
smaller state is used whole) — and also reports frames and episodes by source (the ``source``
column, or ``expert_episodes`` for a dataset without one, as training reads them), each source's
mean return and terminal episodes, and success/failure where the dataset carries the wb50-sim
episode summary (``meta/wbsim_episodes.json``; no other dataset records success).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

METRICS = ("C_time", "C_kinematic", "C_control", "C_coord")
UNLABELLED = -1  # no `source` column and no --expert-episodes: the source is not known
SOURCE_NAMES = {0: "expert", 1: "imperfect_teleop", 2: "policy_rollout", UNLABELLED: "unlabelled"}
REWARD, DONE = "next.reward", "next.done"


def trajectory_metrics(q: np.ndarray, dt: float = 0.1, eps: float = 1e-4) -> dict[str, float]:
    """The four raw metrics of one trajectory ``q`` [T, J]."""
    q = np.asarray(q, dtype=np.float64)
    T = len(q)
    kin = float(np.abs(np.diff(q, axis=0)).sum()) if T > 1 else 0.0
    if T >= 4:
        jerk = q[3:] - 3 * q[2:-1] + 3 * q[1:-2] - q[:-3]
        ctrl = float(np.linalg.norm(jerk, axis=1).sum())
    else:
        ctrl = 0.0
    coord = float((q.var(axis=0) > eps).sum()) if T > 1 else 0.0
    return {"C_time": T * dt, "C_kinematic": kin, "C_control": ctrl, "C_coord": coord}


def task_complexity(
    trajectories: Iterable[tuple[str, np.ndarray]], dt: float = 0.1, eps: float = 1e-4
) -> dict[str, dict[str, float]]:
    """Raw metrics averaged per task, their min-max normalisation across tasks, and C_final.

    Returns {task: {"C_time": ..., ..., "C_time_norm": ..., ..., "C_final": ..., "n": ...}}.
    """
    per: dict[str, list[dict[str, float]]] = {}
    for task, q in trajectories:
        per.setdefault(task, []).append(trajectory_metrics(q, dt, eps))
    out: dict[str, dict[str, float]] = {}
    for task, rows in per.items():
        out[task] = {m: float(np.mean([r[m] for r in rows])) for m in METRICS}
        out[task]["n"] = len(rows)
    for m in METRICS:
        vals = np.array([out[t][m] for t in out])
        lo, hi = (vals.min(), vals.max()) if len(vals) else (0.0, 0.0)
        for t in out:
            out[t][f"{m}_norm"] = float((out[t][m] - lo) / (hi - lo)) if hi > lo else 0.0
    for t in out:
        out[t]["C_final"] = float(np.mean([out[t][f"{m}_norm"] for m in METRICS]))
    return out


def _read_frames(root: Path):
    import pandas as pd

    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        raise FileNotFoundError(
            f"no parquet files under {root / 'data'}: not a LeRobotDataset v3 root"
        )
    cols = ["observation.state", "episode_index", "task_index", "frame_index"]
    df = pd.concat([pd.read_parquet(f, columns=None) for f in files], ignore_index=True)
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise KeyError(f"{root}: dataset lacks columns {missing}")
    for column in ("observation.state", "action", REWARD):  # what training refuses, refused
        if column in df.columns:
            values = np.stack(df[column].to_numpy()).astype(np.float64).reshape(len(df), -1)
            bad = ~np.isfinite(values).all(axis=1)
            if bad.any():
                first = df[bad].iloc[0]
                raise ValueError(
                    f"{root}: {column} holds NaN or inf in {int(bad.sum())} frame(s), first in "
                    f"episode {int(first['episode_index'])} frame {int(first['frame_index'])}; "
                    "training refuses such data: fix or drop those episodes")
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    names = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"], strict=True)}
    return df.sort_values(["episode_index", "frame_index"]), names


def _episode_outcomes(g, summary: Mapping[str, Any]) -> dict[str, Any]:
    """What a dataset records of one episode's outcome: WB-Sim's success flag where its episode
    summary has one, and for every dataset the return and whether the last frame is terminal."""
    rewards = np.asarray(np.stack(g[REWARD].to_numpy()), np.float64).reshape(-1) \
        if REWARD in g else None
    done = np.asarray(np.stack(g[DONE].to_numpy())).reshape(-1) if DONE in g else None
    return {
        "success": summary.get("success"),
        "return": float(rewards.sum()) if rewards is not None else None,
        "terminal": bool(done[-1]) if done is not None else None,
    }


def dataset_stats(
    root: str | Path, dt: float | None = None, n_joints: int = 21, eps: float = 1e-4,
    expert_episodes: Iterable[int] | None = None,
) -> dict[str, Any]:
    """Complexity table (expert episodes only, as the paper) and composition of a dataset.

    Which episodes are expert: the `source` column, else `expert_episodes` (the others count as
    imperfect, as training counts them), else none is known: every episode is "unlabelled" and
    the complexity table is over all of them (`complexity_over` says which)."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    dt = dt or 1.0 / float(info.get("fps", 10))
    df, task_names = _read_frames(root)
    has_source = "source" in df.columns
    experts = None if expert_episodes is None else {int(e) for e in expert_episodes}
    if has_source and experts is not None:
        raise ValueError(f"{root}: the dataset has a 'source' column, which already says which "
                         "episodes are expert; drop --expert-episodes")
    if experts is not None:
        unknown = sorted(experts - set(df["episode_index"].astype(int).unique().tolist()))
        if unknown:
            raise ValueError(f"{root}: --expert-episodes names episode(s) {unknown[:20]}, which "
                             f"the dataset does not have")
    summary_path = root / "meta" / "wbsim_episodes.json"
    summaries = {}
    if summary_path.exists():
        meta = json.loads(summary_path.read_text())
        summaries = {e["episode_index"]: e for e in meta["episodes"]}
    episodes = []
    for ep, g in df.groupby("episode_index", sort=True):
        q = np.stack(g["observation.state"].to_numpy())[:, :n_joints]
        if has_source:
            src = int(np.asarray(g["source"].iloc[0]).reshape(-1)[0])
        elif experts is not None:
            src = 0 if int(ep) in experts else 1  # as load_lerobot_dataset(expert_episodes=...)
        else:
            src = UNLABELLED
        s = summaries.get(int(ep), {})
        task = s.get("task") or task_names.get(int(g["task_index"].iloc[0]), "?")
        episodes.append({"episode": int(ep), "task": task, "source": src, "q": q,
                         "frames": len(g), **_episode_outcomes(g, s)})
    labelled = has_source or experts is not None
    expert = [(e["task"], e["q"]) for e in episodes if e["source"] == 0 or not labelled]
    complexity = task_complexity(expert, dt, eps)
    total = sum(e["frames"] for e in episodes)
    comp: dict[str, Any] = {
        "frames": total,
        "episodes": len(episodes),
        "expert_from": ("source column" if has_source else
                        "--expert-episodes" if experts is not None else None),
        "by_source": {},
        "by_task": {},
    }
    for src in sorted({e["source"] for e in episodes}):
        es = [e for e in episodes if e["source"] == src]
        fr = sum(e["frames"] for e in es)
        comp["by_source"][SOURCE_NAMES.get(src, str(src))] = {
            "episodes": len(es),
            "frames": fr,
            "frame_fraction": fr / max(total, 1),
        }
    for task in sorted({e["task"] for e in episodes}):
        row: dict[str, Any] = {}
        for src in sorted({e["source"] for e in episodes}):
            es = [e for e in episodes if e["task"] == task and e["source"] == src]
            returns = [e["return"] for e in es if e["return"] is not None]
            row[SOURCE_NAMES.get(src, str(src))] = {
                "success_frames": sum(e["frames"] for e in es if e["success"]),
                "failure_frames": sum(e["frames"] for e in es if e["success"] is False),
                "unknown_frames": sum(e["frames"] for e in es if e["success"] is None),
                "episodes": len(es),
                "success_known": any(e["success"] is not None for e in es),
                "mean_return": float(np.mean(returns)) if returns else None,
                "terminal_episodes": sum(1 for e in es if e["terminal"]),
            }
        comp["by_task"][task] = row
    return {"root": str(root), "dt": dt, "complexity": complexity,
            "complexity_over": "expert episodes" if labelled else "all episodes",
            "composition": comp}


def format_stats(stats: Mapping[str, Any]) -> str:
    cx = stats["complexity"]
    over = stats.get("complexity_over", "expert episodes")
    # min-max normalisation across tasks (Table 5) needs two tasks; one task shows raw values
    normalised = len(cx) > 1
    how = ("min-max normalised across tasks" if normalised else
           "raw values: normalisation across tasks needs two or more")
    lines = [
        f"Task complexity ({over}; {how}; paper Table 5)",
        f"{'task':<14}" + "".join(f"{m:>13}" for m in METRICS) + f"{'C_final':>10}",
    ]
    for task, r in cx.items():
        if normalised:
            cells = "".join(f"{r[m + '_norm']:>13.2f}" for m in METRICS) + f"{r['C_final']:>10.2f}"
        else:
            cells = "".join(f"{r[m]:>13.2f}" for m in METRICS) + f"{'n/a':>10}"
        lines.append(f"{task:<14}" + cells)
    if normalised:
        lines.append("raw: " + "; ".join(
            f"{t}: " + ", ".join(f"{m}={r[m]:.2f}" for m in METRICS) for t, r in cx.items()))
    c = stats["composition"]
    lines.append(f"\nComposition: {c['frames']} frames, {c['episodes']} episodes")
    if c.get("expert_from") is None:
        lines.append("  no 'source' column: which episodes are expert is not known here; pass "
                     "--expert-episodes 0,1,... (the episode_index values, as for training)")
    elif c["expert_from"] == "--expert-episodes":
        lines.append("  expert: the episodes --expert-episodes names; the others count as "
                     "imperfect, as training counts them")
    for src, r in c["by_source"].items():
        lines.append(
            f"  {src:<18}{r['frames']:>8} frames ({100 * r['frame_fraction']:.1f}%), "
            f"{r['episodes']} episodes"
        )
    for task, row in c["by_task"].items():
        parts = []
        for src, v in row.items():
            if v.get("success_known", True):
                text = f"{v['success_frames']} ok / {v['failure_frames']} failed frames"
            else:  # only WB-Sim datasets record success (meta/wbsim_episodes.json)
                text = f"{v['episodes']} episodes"
            if v.get("mean_return") is not None:
                text += (f", mean return {v['mean_return']:.3f}, "
                         f"{v['terminal_episodes']} end terminal (next.done)")
            parts.append(f"{src}: {text}")
        lines.append(f"  {task:<14} " + "; ".join(parts))
    return "\n".join(lines)


def plot_stats(stats: Mapping[str, Any], path: str | Path) -> Path:
    """`stats_figure` written as a PNG."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = stats_figure(stats)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def stats_figure(stats: Mapping[str, Any]):
    """Two panels: frames per task by source and success/failure (Fig. 20; frames whose outcome
    the dataset does not record are drawn as "outcome unknown"), and the complexity metrics per
    task (Table 5: normalised across tasks; one task: its raw values)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    comp = stats["composition"]["by_task"]
    tasks = list(comp)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    bottom = np.zeros(len(tasks))
    colors = {
        "expert": ("#2b7a0b", "#9bd17f", "#5fa83e"),
        "imperfect_teleop": ("#b36b00", "#ffc870", "#e09a35"),
        "policy_rollout": ("#1f4e9c", "#8fb3ee", "#5580c8"),
        SOURCE_NAMES[UNLABELLED]: ("#555555", "#bbbbbb", "#888888"),
    }
    sources = [s for s in colors if any(s in comp[t] for t in tasks)]
    kinds = (("success_frames", "success"), ("failure_frames", "failure"),
             ("unknown_frames", "outcome unknown"))
    for src in sources:
        for k, (kind, label) in enumerate(kinds):
            vals = np.array([comp[t].get(src, {}).get(kind, 0) for t in tasks], float)
            if not vals.any():
                continue
            ax1.bar(tasks, vals, bottom=bottom, color=colors[src][k], label=f"{src} {label}")
            bottom += vals
    ax1.set_ylabel("frames")
    ax1.set_title("composition by source and outcome")
    ax1.legend(fontsize=7)
    ax1.tick_params(axis="x", rotation=20)
    cx = stats["complexity"]
    ctasks = list(cx)
    if len(ctasks) > 1:
        width = 0.16
        for k, m in enumerate([*METRICS, "C_final"]):
            key = m if m == "C_final" else f"{m}_norm"
            ax2.bar(np.arange(len(ctasks)) + (k - 2) * width, [cx[t][key] for t in ctasks],
                    width, label=m)
        ax2.set_xticks(np.arange(len(ctasks)), ctasks, rotation=20)
        ax2.set_title(f"task complexity, normalised ({stats.get('complexity_over', 'experts')})")
        ax2.legend(fontsize=7)
    elif ctasks:  # one task: nothing to normalise against; its raw metrics (log scale)
        raw = [cx[ctasks[0]][m] for m in METRICS]
        bars = ax2.bar(METRICS, raw, color="#5580c8")
        ax2.bar_label(bars, fmt="%.2f", fontsize=7)
        ax2.set_yscale("log")
        ax2.set_title(f"task complexity of {ctasks[0]!r}, raw (one task: nothing to normalise "
                      "against)", fontsize=9)
    fig.tight_layout()
    return fig
