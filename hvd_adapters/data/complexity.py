"""Task-complexity metrics (paper App. B.6) and dataset composition (paper Fig. 20).

Per expert trajectory of 21-DoF joint states q_t (t = 1..T):
  C_time      = T * dt                                   (Eq. 11)
  C_kinematic = sum_t ||q_{t+1} - q_t||_1                (Eq. 12)
  C_control   = sum_t ||q_{t+2} - 3 q_{t+1} + 3 q_t - q_{t-1}||_2   (Eq. 13, jerk)
  C_coord     = #{j : Var_t(q_j) > eps}                  (Eq. 14)
each averaged over a task's expert trajectories, min-max normalised across tasks, and averaged
into C_final.

``dataset_stats(root)`` reads a LeRobotDataset v3 folder (parquet under ``data/``) — the joint
states are ``observation.state[:, :21]`` (wb50-sim: base odometry, torso, arms, grippers) —
and also reports frames and episodes by source and by success/failure when the dataset carries
the wb50-sim episode summary (``meta/wbsim_episodes.json``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

METRICS = ("C_time", "C_kinematic", "C_control", "C_coord")
SOURCE_NAMES = {0: "expert", 1: "imperfect_teleop", 2: "policy_rollout"}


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
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    names = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"], strict=True)}
    return df.sort_values(["episode_index", "frame_index"]), names


def dataset_stats(
    root: str | Path, dt: float | None = None, n_joints: int = 21, eps: float = 1e-4
) -> dict[str, Any]:
    """Complexity table (expert episodes only, as the paper) and composition of a dataset."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    dt = dt or 1.0 / float(info.get("fps", 10))
    df, task_names = _read_frames(root)
    summary_path = root / "meta" / "wbsim_episodes.json"
    summaries = {}
    if summary_path.exists():
        meta = json.loads(summary_path.read_text())
        summaries = {e["episode_index"]: e for e in meta["episodes"]}
    episodes = []
    for ep, g in df.groupby("episode_index", sort=True):
        q = np.stack(g["observation.state"].to_numpy())[:, :n_joints]
        src = int(g["source"].iloc[0]) if "source" in g else 0
        s = summaries.get(int(ep), {})
        task = s.get("task") or task_names.get(int(g["task_index"].iloc[0]), "?")
        episodes.append(
            {
                "episode": int(ep),
                "task": task,
                "source": src,
                "q": q,
                "frames": len(g),
                "success": s.get("success"),
            }
        )
    expert = [(e["task"], e["q"]) for e in episodes if e["source"] == 0]
    complexity = task_complexity(expert, dt, eps)
    total = sum(e["frames"] for e in episodes)
    comp: dict[str, Any] = {
        "frames": total,
        "episodes": len(episodes),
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
            row[SOURCE_NAMES.get(src, str(src))] = {
                "success_frames": sum(e["frames"] for e in es if e["success"]),
                "failure_frames": sum(e["frames"] for e in es if e["success"] is False),
                "unknown_frames": sum(e["frames"] for e in es if e["success"] is None),
                "episodes": len(es),
            }
        comp["by_task"][task] = row
    return {"root": str(root), "dt": dt, "complexity": complexity, "composition": comp}


def format_stats(stats: Mapping[str, Any]) -> str:
    lines = [
        "Task complexity (expert episodes; min-max normalised across tasks, paper Table 5)",
        f"{'task':<14}" + "".join(f"{m:>13}" for m in METRICS) + f"{'C_final':>10}",
    ]
    for task, r in stats["complexity"].items():
        lines.append(
            f"{task:<14}"
            + "".join(f"{r[m + '_norm']:>13.2f}" for m in METRICS)
            + f"{r['C_final']:>10.2f}"
        )
    lines.append(
        "raw: "
        + "; ".join(
            f"{t}: " + ", ".join(f"{m}={r[m]:.2f}" for m in METRICS)
            for t, r in stats["complexity"].items()
        )
    )
    c = stats["composition"]
    lines.append(f"\nComposition: {c['frames']} frames, {c['episodes']} episodes")
    for src, r in c["by_source"].items():
        lines.append(
            f"  {src:<18}{r['frames']:>8} frames ({100 * r['frame_fraction']:.1f}%), "
            f"{r['episodes']} episodes"
        )
    for task, row in c["by_task"].items():
        parts = [
            f"{src}: {v['success_frames']} ok / {v['failure_frames']} failed"
            for src, v in row.items()
        ]
        lines.append(f"  {task:<14} " + "; ".join(parts))
    return "\n".join(lines)


def plot_stats(stats: Mapping[str, Any], path: str | Path) -> Path:
    """Two panels: frames per task by source and success/failure (Fig. 20), and the normalised
    complexity metrics per task (Table 5). Writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    comp = stats["composition"]["by_task"]
    tasks = list(comp)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    bottom = np.zeros(len(tasks))
    colors = {
        "expert": ("#2b7a0b", "#9bd17f"),
        "imperfect_teleop": ("#b36b00", "#ffc870"),
        "policy_rollout": ("#1f4e9c", "#8fb3ee"),
    }
    for src in ("expert", "imperfect_teleop", "policy_rollout"):
        for k, kind in enumerate(("success_frames", "failure_frames")):
            vals = np.array([comp[t].get(src, {}).get(kind, 0) for t in tasks], float)
            ax1.bar(
                tasks,
                vals,
                bottom=bottom,
                color=colors[src][k],
                label=f"{src} {'success' if k == 0 else 'failure'}",
            )
            bottom += vals
    ax1.set_ylabel("frames")
    ax1.set_title("composition by source and outcome")
    ax1.legend(fontsize=7)
    ax1.tick_params(axis="x", rotation=20)
    cx = stats["complexity"]
    ctasks = list(cx)
    width = 0.16
    for k, m in enumerate([*METRICS, "C_final"]):
        key = m if m == "C_final" else f"{m}_norm"
        ax2.bar(
            np.arange(len(ctasks)) + (k - 2) * width, [cx[t][key] for t in ctasks], width, label=m
        )
    ax2.set_xticks(np.arange(len(ctasks)), ctasks, rotation=20)
    ax2.set_title("task complexity (normalised)")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
