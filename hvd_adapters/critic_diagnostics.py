"""Is the critic right, and does it generalise? Phase 1's diagnostics, in every run's summary.

Phase 1 holds a share of the episodes out (HVDConfig.critic_holdout, per task and source, drawn
from the run's seed). After phase 1 the frozen critics' cached values answer, on the episodes it
trained on and on those it never saw:
- the TD loss of the target Q against Eq. 4's chunk target (the same target, V(s^{h+n}) from the
  cached values); a held-out loss far above the train loss means the critic memorised episodes;
- V's success AUC on each episode's first chunk of frames: do the values of states near the start
  already tell episodes that end well from those that do not (foresight, if it holds out of
  sample; memory, if only in sample);
- V on the last frame of episodes that end done against that frame's reward (what a time-out's
  partial score anchors: V(s_e) should be r_e);
- per level, the mean and spread of the level credits (u_i = Q_i - V and the increments
  Q_i - Q_{i-1}) by data source.

An episode "ends on a full score" where it ends done and its last reward is the largest reward in
the data (the completed task's last stage under the paper's rubric, 1): the success that needs no
simulator record.
"""

from __future__ import annotations

import numpy as np
import torch

from hvd_adapters import objectives
from hvd_adapters.data.offline import SOURCE_NAMES, OfflineData
from hvd_adapters.data.windows import ChunkWindows

# Above this ratio of held-out to train TD loss the summary says the critic overfits.
OVERFIT_RATIO = 1.5


def holdout_episodes(data: OfflineData, share: float, seed: int) -> torch.Tensor:
    """bool [E]: the episodes phase 1 leaves out, `share` of each (task, source) group (rounded,
    at least one where the group has two or more episodes and share > 0), drawn from `seed`."""
    held = np.zeros(data.num_episodes, bool)
    if share <= 0:
        return torch.from_numpy(held)
    rng = np.random.default_rng([seed, 0x401D])
    first = data.episode_start
    task, source = data.task_index[first].numpy(), data.source[first].numpy()
    for key in sorted(set(zip(task.tolist(), source.tolist(), strict=True))):
        members = np.flatnonzero((task == key[0]) & (source == key[1]))
        if len(members) < 2:
            continue
        count = min(max(1, round(share * len(members))), len(members) - 1)
        held[rng.choice(members, count, replace=False)] = True
    return torch.from_numpy(held)


def ends_on_full_score(data: OfflineData) -> torch.Tensor:
    """bool [E]: the episode ends done on the largest reward in the data (see the module doc)."""
    last = data.episode_end - 1
    top = data.reward.max()
    return data.done[last].bool() & (data.reward[last] >= top - 1e-6)


def auc(positive: np.ndarray, negative: np.ndarray) -> float | None:
    """P(a positive's score > a negative's), ties counting half (Mann-Whitney U); None where a
    side is empty."""
    if len(positive) == 0 or len(negative) == 0:
        return None
    ranked = np.sort(positive)
    below = np.searchsorted(ranked, negative, side="left")
    not_above = np.searchsorted(ranked, negative, side="right")
    greater = len(ranked) - not_above
    return float((greater + 0.5 * (not_above - below)).sum() / (len(positive) * len(negative)))


def critic_diagnostics(advantages: torch.Tensor, values: torch.Tensor, windows: ChunkWindows,
                       data: OfflineData, held_out: torch.Tensor, level_names: tuple[str, ...],
                       first_frames: int) -> dict:
    """The diagnostics of the module doc from the cached u [N, L] and V [N]; `held_out` [E] the
    episodes phase 1 left out; `first_frames`: how many frames of an episode's start V's success
    AUC reads (the critic's chunk)."""
    q = advantages + values.unsqueeze(1)  # the target Q the advantages were computed from
    target = objectives.chunk_td_target(windows.chunk_return, values[windows.next_row],
                                        windows.terminal, windows.discount_to_next)
    frame_held = held_out[data.episode]
    fitted = windows.has_target
    success = ends_on_full_score(data)
    frame_success = success[data.episode]
    start = data.episode_start[data.episode]
    early = torch.arange(data.num_frames) - start < first_frames
    last = data.episode_end - 1
    ends_done = data.done[last].bool()
    increments = objectives.level_credit(advantages, "increment")
    out: dict = {"held_out_episodes": int(held_out.sum()), "episodes": data.num_episodes,
                 "episodes_ending_on_full_score": int(success.sum()), "splits": {}}
    for split, in_split in (("train", ~frame_held), ("held_out", frame_held)):
        rows = in_split & fitted
        if not rows.any():
            continue
        td = (target[rows].unsqueeze(1) - q[rows]).pow(2)
        ep_split = held_out if split == "held_out" else ~held_out
        failed_end = last[ep_split & ends_done & ~success]
        v_end_error = (values[failed_end] - data.reward[failed_end]).abs()
        early_rows = rows & early
        entry = {
            "frames": int(rows.sum()),
            "td_loss": round(float(td.sum(1).mean()), 6),
            "td_loss_by_level": {n: round(float(td[:, i].mean()), 6)
                                 for i, n in enumerate(level_names)},
            "v_success_auc_first_frames": _round(auc(
                values[early_rows & frame_success].numpy(),
                values[early_rows & ~frame_success].numpy())),
            "v_mean_first_frames": {"full score": _mean(values[early_rows & frame_success]),
                                    "other": _mean(values[early_rows & ~frame_success])},
            "failed_last_frame": {"episodes": int(len(failed_end)),
                                  "v_minus_reward_abs_mean": _mean(v_end_error),
                                  "v_minus_reward_abs_max": (round(float(v_end_error.max()), 4)
                                                             if len(failed_end) else None)},
            "credit_by_source": {},
        }
        for sid, sname in SOURCE_NAMES.items():
            mask = rows & (data.source == sid)
            if not mask.any():
                continue
            entry["credit_by_source"][sname] = {
                n: {"u_mean": _mean(advantages[mask, i]), "u_std": _std(advantages[mask, i]),
                    "delta_mean": _mean(increments[mask, i]),
                    "delta_std": _std(increments[mask, i])}
                for i, n in enumerate(level_names)}
        out["splits"][split] = entry
    splits = out["splits"]
    if "train" in splits and "held_out" in splits:
        ratio = splits["held_out"]["td_loss"] / max(splits["train"]["td_loss"], 1e-12)
        out["held_out_over_train_td_loss"] = round(ratio, 3)
        out["overfits"] = bool(ratio > OVERFIT_RATIO)
    return out


def diagnostic_lines(d: dict) -> list[str]:
    """The run summary's lines for critic_diagnostics' output."""
    splits = d.get("splits", {})
    if not splits:
        return []
    lines = [f"- critic diagnostics ({d['held_out_episodes']} of {d['episodes']} episodes held "
             f"out of phase 1; {d['episodes_ending_on_full_score']} end on a full score):"]
    for split, e in splits.items():
        f = e["failed_last_frame"]
        lines.append(
            f"  - {split.replace('_', '-')}: TD loss {e['td_loss']:.4g} over {e['frames']} "
            f"frames; V's full-score AUC on first frames {_text(e['v_success_auc_first_frames'])}"
            f"; |V - r| on {f['episodes']} other done episodes' last frames mean "
            f"{_text(f['v_minus_reward_abs_mean'])}, max {_text(f['v_minus_reward_abs_max'])}")
    if d.get("overfits"):
        lines.append(f"  - the critic overfits: the held-out TD loss is "
                     f"{d['held_out_over_train_td_loss']:.2f}x the train loss (above "
                     f"{OVERFIT_RATIO}); try fewer critic_steps, a smaller critic_preset or "
                     "more critic_weight_decay")
    elif "held_out_over_train_td_loss" in d:
        lines.append(f"  - held-out / train TD loss {d['held_out_over_train_td_loss']:.2f}")
    return lines


def _mean(x: torch.Tensor) -> float | None:
    return round(float(x.float().mean()), 4) if len(x) else None


def _std(x: torch.Tensor) -> float | None:
    return round(float(x.float().std()), 4) if len(x) > 1 else None


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 4)


def _text(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"
