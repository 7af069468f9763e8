"""Evaluation harness: roll a policy out N episodes per task under the perturbations, in parallel
processes, and report success rate and normalised stage score per task, on average and per stage.

And the statistics every comparison of rollouts reads (benchmarks/evidence.py, `hvd-wrap demo`):
a row's success and stage score with 95 % hierarchical bootstrap intervals (training seeds, then
scenes within each: row_statistics), and two rows' differences paired by training seed and
scene (paired_differences); the older per-seed success counts' bootstrap (bootstrap_rates,
difference_draws) for the results files written before episodes were kept.
"""

from __future__ import annotations

import inspect
import json
import math
import multiprocessing as mp
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

EVAL_SEED_OFFSET = 7_000_000  # evaluation seeds never coincide with dataset seeds


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % at z = 1.96): unlike the normal
    approximation it stays inside [0, 1] and is not zero-width at 0 or n successes."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def bootstrap_rates(per_seed: Sequence[tuple[int, int]], rng: np.random.Generator,
                    reps: int = 4000) -> np.ndarray:
    """[reps] pooled success rates from (successes, rollouts) per training seed: resample the
    seeds, then each drawn seed's rollouts (a binomial draw at its own rate), so the spread
    between training seeds counts, which the pooled Wilson interval ignores."""
    successes = np.array([s for s, _ in per_seed])
    rollouts = np.array([n for _, n in per_seed])
    pick = rng.integers(0, len(per_seed), (reps, len(per_seed)))
    drawn = rng.binomial(rollouts[pick], successes[pick] / rollouts[pick])
    return drawn.sum(axis=1) / rollouts[pick].sum(axis=1)


def difference_draws(pairs: Sequence[tuple[Sequence[tuple[int, int]], Sequence[tuple[int, int]]]],
                     reps: int = 4000, seed: int = 0) -> np.ndarray:
    """[reps] draws of the mean over `pairs` (one per task) of success rate a - rate b, each
    (successes, rollouts) per training seed and bootstrapped independently (bootstrap_rates).
    One generator runs on across the pairs, so the tasks' draws are independent (a generator
    restarted per task would correlate them)."""
    rng = np.random.default_rng(seed)
    return np.mean([bootstrap_rates(a, rng, reps) - bootstrap_rates(b, rng, reps)
                    for a, b in pairs], axis=0)


def quantile_interval(draws: np.ndarray) -> tuple[float, float]:
    """The 95 % interval of bootstrap draws."""
    return float(np.quantile(draws, 0.025)), float(np.quantile(draws, 0.975))


# ---- paired statistics over (training seed, scene) -----------------------------------------
# An evaluation report's episodes, grouped by the training seed of the checkpoint rolled out:
# {training seed: [episode record (_episode_record), ...]}. Two rows of one task rolled out
# with the same evaluation seed (evidence_cell.eval_seed of the training seed) met the same
# scenes: their episodes pair by (training seed, episode seed).
EpisodesBySeed = Mapping[int, Sequence[Mapping[str, Any]]]
MEASURES = ("success", "score")  # an episode's success (0 / 1) and normalised stage score


def hierarchical_means(per_seed: Sequence[np.ndarray], rng: np.random.Generator,
                       reps: int = 4000) -> np.ndarray:
    """[reps, M] bootstrap draws of the mean over scenes of per_seed's values ([scenes, M]
    per training seed): each draw resamples the training seeds with replacement, then the
    scenes of each drawn seed with replacement, and weighs every drawn scene alike. The
    spread between training seeds and between scenes both count."""
    per_seed = [np.asarray(v, float) for v in per_seed if len(v)]
    if not per_seed:
        raise ValueError("hierarchical_means needs at least one training seed with scenes")
    n_seeds, width = len(per_seed), per_seed[0].shape[1]
    pick = rng.integers(0, n_seeds, (reps, n_seeds))
    total, count = np.zeros((reps, width)), np.zeros(reps)
    for slot in range(n_seeds):  # each draw's slot-th seed, resampled scene by scene
        for s, values in enumerate(per_seed):
            drawn = pick[:, slot] == s
            if drawn.any():
                scenes = rng.integers(0, len(values), (int(drawn.sum()), len(values)))
                total[drawn] += values[scenes].sum(axis=1)
                count[drawn] += len(values)
    return total / count[:, None]


def _values(episodes: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """[episodes, 2]: each episode's MEASURES."""
    return np.array([[float(e[m]) for m in MEASURES] for e in episodes]).reshape(-1, len(MEASURES))


def _summary(per_task: Sequence[Sequence[np.ndarray]], reps: int, seed: int,
             names: tuple[str, str]) -> dict:
    """Point estimates (the mean over tasks of each task's mean over every scene) and 95 %
    intervals (each task bootstrapped by hierarchical_means, one generator running on across
    the tasks so that their draws are independent, the draws averaged over tasks)."""
    rng = np.random.default_rng(seed)
    point = np.mean([np.concatenate(task).mean(axis=0) for task in per_task], axis=0)
    draws = np.mean([hierarchical_means(task, rng, reps) for task in per_task], axis=0)
    out: dict[str, Any] = {}
    for k, name in enumerate(names):
        out[name] = float(point[k])
        out[f"{name}_ci95"] = list(quantile_interval(draws[:, k]))
    return out


def row_statistics(per_task: Sequence[EpisodesBySeed], reps: int = 4000, seed: int = 0
                   ) -> dict | None:
    """A row's success rate and mean stage score, each with a 95 % hierarchical bootstrap
    interval (training seeds, then scenes within each), over `per_task` (one
    {training seed: episodes} per task; several tasks: the mean over them, the tasks
    bootstrapped independently). None where no task has an episode.

    Returns {"success_rate", "success_rate_ci95", "stage_score", "stage_score_ci95",
    "seeds": [per task], "scenes": [per task], and, for one task, "success_ci95_wilson"
    (the pooled Wilson interval, which stays wide of 0 at 0 successes where the bootstrap
    cannot)}."""
    tasks = [{s: eps for s, eps in by_seed.items() if eps} for by_seed in per_task]
    if not tasks or not all(tasks):
        return None
    out = _summary([[_values(eps) for eps in by_seed.values()] for by_seed in tasks], reps,
                   seed, ("success_rate", "stage_score"))
    out["seeds"] = [sorted(by_seed) for by_seed in tasks]
    out["scenes"] = [sum(len(eps) for eps in by_seed.values()) for by_seed in tasks]
    if len(tasks) == 1:
        won = sum(bool(e["success"]) for eps in tasks[0].values() for e in eps)
        out["success_ci95_wilson"] = list(wilson_interval(won, out["scenes"][0]))
    return out


def paired_scenes(a: EpisodesBySeed, b: EpisodesBySeed) -> dict[int, np.ndarray]:
    """{training seed: [scenes, 2] differences a - b of success and stage score}, over the
    training seeds both rows ran and, within each, the scenes (episode seeds) both met;
    a training seed they share no scene of is left out."""
    out = {}
    for s in sorted(set(a) & set(b)):
        theirs = {int(e["seed"]): e for e in b[s]}
        pairs = [(e, theirs[int(e["seed"])]) for e in a[s] if int(e["seed"]) in theirs]
        if pairs:
            out[s] = _values([x for x, _ in pairs]) - _values([y for _, y in pairs])
    return out


def paired_differences(pairs: Sequence[tuple[EpisodesBySeed, EpisodesBySeed]],
                       reps: int = 4000, seed: int = 0) -> dict | None:
    """Row a minus row b, paired: per task of `pairs` ((a's, b's) {training seed: episodes}),
    the differences of the scenes both met with the same training seed (paired_scenes), their
    mean with a 95 % hierarchical bootstrap interval (training seeds, then scenes within each,
    of the per-scene differences); several tasks: the mean over them, bootstrapped
    independently. None where some task has no pair.

    Returns {"success_difference", "success_difference_ci95", "stage_score_difference",
    "stage_score_difference_ci95", "seeds": [per task], "pairs": [scenes paired, per task]}."""
    per_task = [paired_scenes(a, b) for a, b in pairs]
    if not per_task or not all(per_task):
        return None
    out = _summary([list(task.values()) for task in per_task], reps, seed,
                   ("success_difference", "stage_score_difference"))
    out["seeds"] = [sorted(task) for task in per_task]
    out["pairs"] = [sum(len(v) for v in task.values()) for task in per_task]
    return out


class ScriptedPolicyFactory:
    """Picklable zero-arg factory for the scripted sources: "expert", "teleop", "stand-in"."""

    KINDS = {"expert": 0, "teleop": 1, "imperfect": 1, "stand-in": 2, "standin": 2}

    def __init__(self, kind: str = "expert", seed: int = 0):
        if kind not in self.KINDS:
            raise ValueError(f"unknown scripted policy {kind!r}; choose from {sorted(self.KINDS)}")
        self.kind, self.seed, self._n = kind, seed, 0

    def __call__(self):
        from hvd_adapters.sim.expert import SOURCES

        self._n += 1
        return SOURCES[self.KINDS[self.kind]](self.seed * 7919 + self._n)


def _run_chunk(
    policy_factory: Callable[[], Any],
    task: str,
    seeds: Sequence[int],
    perturbations: Sequence[str],
    max_steps: int | None,
    batch_size: int = 1,
) -> list[dict]:
    """Roll out one episode per seed; with batch_size > 1 and a policy of the batched API
    (`steps_in_batches`), batch_size episodes at a time in lockstep."""
    from hvd_adapters.sim.env import WBSimEnv

    policy = policy_factory()
    # a policy that reads cameras or a point cloud says so; scripted sources read the state
    needs = policy.observation_requirements() if hasattr(policy, "observation_requirements") else {}
    batched = batch_size > 1 and steps_in_batches(policy)
    envs = [WBSimEnv(task, perturbations=tuple(perturbations), max_steps=max_steps, **needs)
            for _ in range(min(batch_size, len(seeds)) if batched else 1)]
    out = []
    if batched:
        for start in range(0, len(seeds), batch_size):
            out += _run_batch(policy, envs, task, [int(s) for s in seeds[start:start + batch_size]])
    else:
        env = envs[0]
        for seed in seeds:
            if hasattr(policy, "bind"):
                policy.bind(env)
            obs, info = env.reset(seed=int(seed))
            _reset_policy(policy, int(seed))
            for _ in range(env.max_steps + env.task.n_stages + 1):
                obs, _, term, trunc, info = env.step(policy.select_action(obs))
                if term or trunc:
                    break
            out.append(_episode_record(task, int(seed), env, info))
    for env in envs:
        env.close()
    return out


def steps_in_batches(policy) -> bool:
    """Whether `policy` rolls out several environments in lockstep: reset_batch(seeds),
    select_actions(observations) -> [B, D], end_episodes(slots) (HVDPolicy's batched API)."""
    return all(callable(getattr(policy, name, None))
               for name in ("reset_batch", "select_actions", "end_episodes"))


def _run_batch(policy, envs: Sequence[Any], task: str, seeds: list[int]) -> list[dict]:
    """The episodes of `seeds` at once, seed k in envs[k], stepped in lockstep: each stops at
    its own termination or truncation (and is dropped from the policy's batch), within the
    one-env path's step limit. Records in seed order."""
    obs, info = {}, {}
    for k, seed in enumerate(seeds):
        obs[k], info[k] = envs[k].reset(seed=seed)
    policy.reset_batch(seeds)
    live = list(range(len(seeds)))
    env = envs[0]  # one task and max_steps: the same limit for every env
    for _ in range(env.max_steps + env.task.n_stages + 1):
        actions = policy.select_actions([obs[k] for k in live])
        ended = []
        for k, action in zip(live, actions, strict=True):
            obs[k], _, term, trunc, info[k] = envs[k].step(action)
            if term or trunc:
                ended.append(k)
        if ended:
            policy.end_episodes(ended)
            live = [k for k in live if k not in ended]
        if not live:
            break
    return [_episode_record(task, seed, envs[k], info[k]) for k, seed in enumerate(seeds)]


def _episode_record(task: str, seed: int, env, info: dict) -> dict:
    """One episode: `seed` is its scene's (env.reset's), so two policies' records of one task
    rolled out with the same evaluation seed pair by it (paired_scenes)."""
    return {
        "task": task,
        "seed": seed,
        "success": bool(info["success"]),
        "score": float(info["score"]),
        "stage_scores": info["stage_scores"],
        "length": int(env.t),
        "failure": info["failure"],
    }


def _reset_policy(policy, seed: int) -> None:
    """policy.reset(seed=...) where the policy takes the episode's seed (HVDPolicy: its
    sampling then depends on the episode alone, not the worker split); reset() otherwise."""
    if "seed" in inspect.signature(policy.reset).parameters:
        policy.reset(seed=seed)
    else:
        policy.reset()


def evaluate(
    policy_factory: Callable[[], Any],
    tasks: Sequence[str] | None = None,
    episodes_per_task: int = 50,
    perturbations: Sequence[str] = ("pose", "object", "distractor"),
    num_workers: int = 2,
    seed: int = 0,
    max_steps: int | None = None,
    batch_size: int = 1,
) -> dict:
    """Roll out ``policy_factory()`` (a picklable zero-arg callable returning an object with
    ``reset()`` / ``select_action(obs)``) and aggregate the paper's measures.

    ``batch_size`` > 1: a policy of the batched API (`steps_in_batches`: HVDPolicy) rolls out
    each worker's seeds batch_size episodes at a time, one environment per episode, in
    lockstep, so a replan samples every live episode in one backbone call. The episodes,
    seeds and records are the one-env path's; a batched policy's sampling noise is drawn per
    batch (HVDPolicy.reset_batch), so its actions differ draw by draw from the one-env
    path's. Other policies (the scripted sources) step one env.

    Returns {"tasks": {task: {"success_rate", "stage_score", "stage_means", "episodes"}},
             "average": {"success_rate", "stage_score"}, "config": {...}}.
    """
    from hvd_adapters.sim.tasks import TASKS

    tasks = list(tasks or TASKS)
    # refused here, before a worker starts: a count of 0 reports NaN, an unknown task fails
    # inside a worker process
    for name, value in (("episodes_per_task", episodes_per_task), ("num_workers", num_workers),
                        ("max_steps", max_steps), ("batch_size", batch_size)):
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ValueError(f"tasks {unknown} are not WB-Sim tasks; known: {', '.join(TASKS)}")
    jobs = []
    for ti, task in enumerate(tasks):
        seeds = [EVAL_SEED_OFFSET + seed * 10_000 + ti * 1000 + k for k in range(episodes_per_task)]
        n_chunks = max(1, min(num_workers, len(seeds)))
        for c in range(n_chunks):
            jobs.append((task, seeds[c::n_chunks]))
    results: list[dict] = []
    if num_workers <= 1:
        for task, seeds in jobs:
            results += _run_chunk(policy_factory, task, seeds, perturbations, max_steps,
                                  batch_size)
    else:
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=num_workers, mp_context=ctx) as pool:
            futs = [
                pool.submit(_run_chunk, policy_factory, t, s, perturbations, max_steps,
                            batch_size)
                for t, s in jobs
            ]
            for f in futs:
                results += f.result()
    report: dict[str, Any] = {
        "tasks": {},
        "config": {
            "episodes_per_task": episodes_per_task,
            "perturbations": list(perturbations),
            "seed": seed,
            "num_workers": num_workers,
            "batch_size": batch_size,
        },
    }
    for task in tasks:
        eps = sorted((r for r in results if r["task"] == task), key=lambda r: r["seed"])
        stage_scores = np.array([r["stage_scores"] for r in eps], float)
        successes = sum(r["success"] for r in eps)
        report["tasks"][task] = {
            "success_rate": float(np.mean([r["success"] for r in eps])),
            "success_ci95": list(wilson_interval(successes, len(eps))),
            "stage_score": float(np.mean([r["score"] for r in eps])),
            "stage_means": stage_scores.mean(0).tolist(),
            "stage_names": list(TASKS[task].stage_names),
            "episodes": eps,
        }
    per = report["tasks"].values()
    report["average"] = {
        "success_rate": float(np.mean([t["success_rate"] for t in per])),
        "stage_score": float(np.mean([t["stage_score"] for t in per])),
    }
    return report


def format_report(report: dict) -> str:
    """A plain-text table: success rate and normalised stage score per task, per-stage means."""
    lines = [f"{'task':<14}{'SR':>7}{'95 % CI':>14}{'score':>8}   per-stage mean score",
             "-" * 74]
    for task, r in report["tasks"].items():
        stages = "  ".join(f"S{k + 1}={v:.2f}" for k, v in enumerate(r["stage_means"]))
        lo, hi = r.get("success_ci95") or (float("nan"), float("nan"))
        lines.append(f"{task:<14}{r['success_rate']:>7.2f}  [{lo:.2f}, {hi:.2f}]"
                     f"{r['stage_score']:>8.2f}   {stages}")
    a = report["average"]
    lines += ["-" * 74, f"{'average':<14}{a['success_rate']:>7.2f}{'':>14}"
              f"{a['stage_score']:>8.2f}"]
    return "\n".join(lines)


def write_report(report: dict, path: str | Path, print_table: bool = True) -> Path:
    """Write the report as JSON (and print the table)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1))
    if print_table:
        print(format_report(report))
    return path
