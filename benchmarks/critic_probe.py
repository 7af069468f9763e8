"""Does a run's critic rank actions *within* a state? The question behind both of HVD's uses of
Q: Eq. 7's advantage u_i = Q_i(s, a_<=i) - V(s) compares one chunk with the state's value, and
critic-guided inference picks among candidate chunks at one state, where V(s) plays no part.

    python benchmarks/critic_probe.py RUN [RUN ...] [--states 256] [--policy-samples 4]
                                      [--seed 0] [--out benchmarks/results/critic_probe.json]

For states drawn from the run's own training frames (per data source, frames with a TD target),
the run's target critic (the one advantages and guidance use) scores the dataset's chunk a and
alternatives a' at the same state:
- noise sigma: a + sigma * N(0, 1) in every step and dimension (normalised action units);
- offset sigma: a + one N(0, sigma^2) vector for the whole chunk (a steady error, like the
  imperfect teleoperation's drifts);
- <level> only: noise 0.5 on that level's dimensions alone (hierarchical credit: Q_j of a level
  j before it reads none of them, so its win rate must be exactly 0.5);
- later chunk: the same episode's chunk two chunks later (a plausible action at the wrong time);
- other episode: a chunk from a random frame of another episode of the same task;
- policy sample (--policy-samples K): K chunks the run's own policy samples at that state (what
  guidance chooses among).

Per alternative and level: win = P(Q_i(s, a) > Q_i(s, a')), ties counting half (0.5: the
critic cannot tell them apart), and gap = mean of Q_i(s, a) - Q_i(s, a') in units of the spread
of Q_i(s, a) across states (how large within-state differences are next to between-state ones).
On expert frames the dataset's chunk is a scripted expert's, so every alternative is presumably
worse; on rollout frames it need not be.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from common import write_run_report

from hvd_adapters.data.offline import DatasetError
from hvd_adapters.engine import batch_maker
from hvd_adapters.explain import run_frames
from hvd_adapters.guided import CriticScorer, fit_chunk

SOURCES = {0: "expert", 1: "imperfect", 2: "rollout"}
NOISE = (0.1, 0.3, 1.0)
PART_NOISE = 0.5


def alternatives(a: torch.Tensor, rows: torch.Tensor, batches, level_dims, names,
                 generator: torch.Generator) -> dict[str, torch.Tensor]:
    """The alternative chunks [B, k, D] at the states of `rows` (dataset chunks `a`)."""
    data = batches.data
    out = {}
    for sigma in NOISE:
        out[f"noise {sigma}"] = a + sigma * torch.randn(a.shape, generator=generator)
    for sigma in NOISE:
        out[f"offset {sigma}"] = a + sigma * torch.randn((a.shape[0], 1, a.shape[2]),
                                                         generator=generator)
    for name, dims in zip(names, level_dims, strict=True):
        part = a.clone()
        part[:, :, dims] += PART_NOISE * torch.randn(part[:, :, dims].shape, generator=generator)
        out[f"{name} only"] = part
    episode = data.episode[rows]
    last = data.episode_end[episode] - 1
    out["later chunk"] = batches.chunk_actions(torch.minimum(rows + 2 * a.shape[1], last))
    out["other episode"] = batches.chunk_actions(_other_episode_rows(rows, data, generator))
    return out


def _other_episode_rows(rows: torch.Tensor, data, generator: torch.Generator) -> torch.Tensor:
    """A random frame of another episode of the same task, per row (the row itself where its
    task has one episode)."""
    out = rows.clone()
    for j, r in enumerate(rows.tolist()):
        same_task = data.task_index == data.task_index[r]
        candidates = torch.nonzero(same_task & (data.episode != data.episode[r])).flatten()
        if len(candidates):
            out[j] = candidates[torch.randint(len(candidates), (1,), generator=generator)]
    return out


def win_rate(q_data: torch.Tensor, q_alt: torch.Tensor) -> list[float]:
    """Per level, P(q_data > q_alt) over paired rows, ties counting half."""
    wins = (q_data > q_alt).double() + 0.5 * (q_data == q_alt).double()
    return [round(float(x), 3) for x in wins.mean(0)]


@torch.no_grad()
def probe(run_dir: Path, states: int = 256, policy_samples: int = 0, seed: int = 0) -> dict:
    try:
        policy, data = run_frames(run_dir)
    except DatasetError as err:
        raise SystemExit(str(err)) from err
    scorer = CriticScorer.from_checkpoint(run_dir)
    q = scorer.q
    names = list(policy.hierarchy.names)
    batches = batch_maker(policy, data)
    generator = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    out = {"run": str(run_dir), "hierarchy": policy.config.hierarchy, "levels": names,
           "seed": seed, "sources": {}}
    has_target = batches.windows.has_target.numpy()
    for s, source in SOURCES.items():
        pool = np.flatnonzero((data.source.numpy() == s) & has_target)
        if len(pool) == 0:
            continue
        rows = torch.as_tensor(np.sort(rng.choice(pool, min(states, len(pool)), replace=False)))
        obs = batches.observation(rows)
        tokens = q.encoder(obs)
        a = batches.chunk_actions(rows)
        q_data = q.q_from_tokens(tokens, a)  # [B, L]
        between = q_data.std(0).clamp(min=1e-8)  # the spread of Q across states
        alts = alternatives(a, rows, batches, q.level_dims, names, generator)
        if policy_samples:
            alts["policy sample"] = _policy_samples(policy, batches, rows, policy_samples,
                                                    q.chunk_size, seed)
        result = {"states": len(rows), "q_std_across_states": [round(float(x), 4)
                                                              for x in between],
                  "win": {}, "gap": {}}
        for name, alt in alts.items():
            if alt.shape[0] != len(rows):  # K samples per state: each paired with its state
                reps = alt.shape[0] // len(rows)
                q_alt = q.q_from_tokens(tokens.repeat_interleave(reps, 0), alt)
                q_ref = q_data.repeat_interleave(reps, 0)
            else:
                q_alt, q_ref = q.q_from_tokens(tokens, alt), q_data
            result["win"][name] = dict(zip(names, win_rate(q_ref, q_alt), strict=True))
            gap = ((q_ref - q_alt).mean(0) / between).tolist()
            result["gap"][name] = {n: round(g, 3) for n, g in zip(names, gap, strict=True)}
        out["sources"][source] = result
    return out


def _policy_samples(policy, batches, rows: torch.Tensor, k: int, chunk_size: int, seed: int
                    ) -> torch.Tensor:
    """k chunks of the run's policy per state, state-major: [B * k, chunk, D] (normalised)."""
    policy.adapter.eval()
    torch.manual_seed(seed)
    samples = []
    for start in range(0, len(rows), 32):
        batch = batches.policy_batch(rows[start:start + 32], with_actions=False)
        batch = _repeat_each(batch, k)
        samples.append(fit_chunk(policy.adapter.sample_actions(batch).float(), chunk_size))
    return torch.cat(samples)


def _repeat_each(batch: dict, k: int) -> dict:
    """Each row k times in a row (tensors and lists along dim 0)."""
    out = {}
    for key, value in batch.items():
        if isinstance(value, torch.Tensor) and value.ndim > 0:
            out[key] = value.repeat_interleave(k, 0)
        elif isinstance(value, list):
            out[key] = [v for v in value for _ in range(k)]
        else:
            out[key] = value
    return out


def table(results: list[dict]) -> str:
    lines = []
    for r in results:
        lines.append(f"{r['run']} (hierarchy {r['hierarchy']})")
        for source, res in r["sources"].items():
            lines.append(f"  {source} frames ({res['states']} states): win P(Q(s, a) > Q(s, a'))"
                         " per level, gap in Q's across-state std")
            lines.append("    alternative     " + "".join(f"{n:>14}" for n in r["levels"]))
            for name in res["win"]:
                cells = "".join(f"{res['win'][name][n]:>7.2f} {res['gap'][name][n]:>+6.2f}"
                                for n in r["levels"])
                lines.append(f"    {name:16}{cells}")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="HVD run folders")
    p.add_argument("--states", type=int, default=256, help="states per data source")
    p.add_argument("--policy-samples", type=int, default=0,
                   help="also score this many of the run's own policy samples per state")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/critic_probe.json")
    args = p.parse_args()
    torch.set_num_threads(1)
    results = [probe(Path(r), args.states, args.policy_samples, args.seed) for r in args.runs]
    write_run_report(args.out, results)
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
