"""Credit-assignment views of a trained run (paper Fig. 5 / 22 and Table 11).

`hvd-wrap explain RUN --episode N [--compare FLAT_RUN]` writes:
- `explain/episode_<N>.png`: the per-level advantage weights (Eq. 7) over the frames of episode N,
  stage boundaries shaded, the flat critic's single weight beside them when a flat run is given;
- `explain/episode_<N>.csv`: those weights, one row per frame, beside both level credits the
  weights can read (objectives.level_credit): `u_<level>` = Q_i - V (Eq. 7's input) and
  `delta_<level>` = Q_i - Q_{i-1} (the level's own share; the run's `level_credit` says which
  its weights use);
- `explain/stage_weights.csv` (Table 11): the mean weight per task, stage and level over the
  whole dataset, one row per (task, stage, level).
"""

from __future__ import annotations

import csv
from pathlib import Path

import torch

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.data.offline import DatasetError, OfflineData
from hvd_adapters.extraction import run_level_weights, trains_critics
from hvd_adapters.folders import check_out_folder
from hvd_adapters.frames import training_frames
from hvd_adapters.objectives import level_credit


def run_frames(run_dir: Path, columns: tuple[str, ...] = ()):
    """A trained HVD run and its training frames, in the rows of its cached advantages:
    (PolicyState, OfflineData) (hvd_adapters.frames.training_frames). `columns`: extra per-frame
    dataset columns to read along."""
    run_dir = Path(run_dir)
    policy = ckpt.load_policy(run_dir)
    if policy.advantages is None and trains_critics(policy.config.method):
        raise DatasetError(
            f"{run_dir}: phase 1 is unfinished (its newest checkpoint is "
            f"{ckpt.resolve(run_dir).name}, before the critics' advantages are cached); "
            f"continue it with `hvd-wrap --out {run_dir} --resume`, then explain it")
    if policy.advantages is None:
        raise DatasetError(f"{run_dir} trains no critics (method {policy.config.method!r}); "
                           "explain needs a run whose method does (hvd, filtered_bc, ...)")
    frames = training_frames(run_dir, policy.config.tasks, policy.config.critic_chunk_size,
                             num_frames=policy.advantages.shape[0], columns=columns,
                             fingerprint=(policy.data_report or {}).get("fingerprint"))
    return policy, frames.data


def run_weights(run_dir: Path) -> tuple[OfflineData, torch.Tensor, tuple[str, ...]]:
    """The run's training data and its cached per-sample weights [N, L]."""
    data, weights, names, _ = run_credit(run_dir)
    return data, weights, names


def run_credit(run_dir: Path
               ) -> tuple[OfflineData, torch.Tensor, tuple[str, ...], dict[str, torch.Tensor]]:
    """run_weights, and both level credits [N, L] by name ("paper": u_i = Q_i - V,
    "increment": Q_i - Q_{i-1})."""
    policy, data = run_frames(run_dir)
    try:
        weights, _ = run_level_weights(policy.config, policy.advantages, policy.values,
                                       policy.adapter.factorises_by_part)
    except ValueError as err:  # a method whose policy is trained without critic weights
        raise DatasetError(f"{run_dir}: {err} (its policy is conditioned on advantage "
                           "indicators; the run summary reports them)") from err
    credit = {mode: level_credit(policy.advantages, mode) for mode in ("paper", "increment")}
    return data, weights, policy.hierarchy.names, credit


def stage_table(data: OfflineData, weights: torch.Tensor, names: tuple[str, ...]) -> list[dict]:
    """Table 11: mean weight per (task, stage, level)."""
    stage = data.stage if data.stage is not None else torch.zeros_like(data.task_index)
    rows = []
    for t in sorted(set(data.task_index.tolist())):
        for s in sorted(set(stage[data.task_index == t].tolist())):
            mask = (data.task_index == t) & (stage == s)
            for i, name in enumerate(names):
                rows.append({"task": data.tasks[t], "stage": s, "level": name,
                             "mean_weight": round(weights[mask, i].mean().item(), 6),
                             "frames": int(mask.sum())})
    return rows


def explain(run_dir: str | Path, episode: int, compare: str | Path | None = None,
            out: str | Path | None = None) -> Path:
    """Per frame of `episode`: its weights and credits per level (a CSV and a plot), and the
    mean weight per (task, stage, level), into `out` (default RUN/explain)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / "explain"
    check_out_folder(out, "explain's --out")  # a read-only run folder: before any work
    data, weights, names, credit = run_credit(run_dir)
    if not 0 <= episode < data.num_episodes:
        raise DatasetError(
            f"episode {episode} does not exist; the run has 0..{data.num_episodes - 1}"
        )
    start, end = int(data.episode_start[episode]), int(data.episode_end[episode])
    flat = None
    if compare is not None:
        flat_data, flat_weights, _ = run_weights(Path(compare))
        if flat_data.num_frames != data.num_frames:
            raise DatasetError(f"{compare} was trained on other data than {run_dir}")
        flat = flat_weights[start:end, 0]
    out.mkdir(parents=True, exist_ok=True)

    frames = range(end - start)
    with open(out / f"episode_{episode}.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["frame", "stage", *names, *(["flat"] if flat is not None else []),
                         *(f"u_{n}" for n in names), *(f"delta_{n}" for n in names)])
        for t in frames:
            stage = int(data.stage[start + t]) if data.stage is not None else 0
            row = [t, stage, *(round(weights[start + t, i].item(), 6) for i in range(len(names)))]
            row += [round(flat[t].item(), 6)] if flat is not None else []
            for mode in ("paper", "increment"):
                row += [round(credit[mode][start + t, i].item(), 6) for i in range(len(names))]
            writer.writerow(row)

    fig, ax = plt.subplots(figsize=(8, 3.2))
    for i, name in enumerate(names):
        ax.plot(list(frames), weights[start:end, i].numpy(), label=f"HVD {name}")
    if flat is not None:
        ax.plot(list(frames), flat.numpy(), "k--", label="w/o hierarchy")
    if data.stage is not None:
        stages = data.stage[start:end]
        for t in range(1, len(stages)):
            if stages[t] != stages[t - 1]:
                ax.axvline(t, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("frame")
    ax.set_ylabel("advantage weight (Eq. 7)")
    ax.set_title(f"episode {episode}: {data.tasks[int(data.task_index[start])]}"[:80])
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(out / f"episode_{episode}.png", dpi=110)
    plt.close(fig)

    table = stage_table(data, weights, names)
    with open(out / "stage_weights.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(table[0]))
        writer.writeheader()
        writer.writerows(table)
    return out
