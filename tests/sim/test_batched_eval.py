"""Batched evaluation (evaluate(batch_size=N), hvd-wrap eval --batch-size N): the same
per-episode records as the one-env path for a deterministic policy, episodes of different
lengths in one batch, more slots than episodes, a trained checkpoint's batched rollout
reproducible, bad batch sizes refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hvd_adapters.sim.env import WBSimEnv
from hvd_adapters.sim.evaluate import ScriptedPolicyFactory, evaluate, steps_in_batches
from hvd_adapters.sim.expert import SOURCES

TASK = "CupUpright"
PERTURBATIONS = ("pose", "object", "distractor")


class ReplayPolicy:
    """A deterministic policy of the batched API: in the episode of seed s it replays the
    scripted expert's actions of seed s (recorded once in an env of its own), then holds the
    last one. The expert's episodes succeed after different numbers of steps."""

    traces: dict[tuple[int, int | None], list[np.ndarray]] = {}
    max_steps: int | None = None
    batch_sizes: list[int] = []  # of every select_actions call, in order

    @classmethod
    def trace(cls, seed: int) -> list[np.ndarray]:
        key = (seed, cls.max_steps)
        if key not in cls.traces:
            env = WBSimEnv(TASK, perturbations=PERTURBATIONS, max_steps=cls.max_steps)
            expert = SOURCES[0](0)
            expert.bind(env)
            obs, _ = env.reset(seed=seed)
            expert.reset()
            actions, done = [], False
            while not done:
                actions.append(expert.select_action(obs))
                obs, _, term, trunc, _ = env.step(actions[-1])
                done = term or trunc
            env.close()
            cls.traces[key] = actions
        return cls.traces[key]

    def reset(self, seed: int) -> None:
        self.episode = (self.trace(seed), [0])

    def select_action(self, obs: dict) -> np.ndarray:
        return self._next(self.episode)

    def reset_batch(self, seeds) -> None:
        self.live = {k: (self.trace(int(s)), [0]) for k, s in enumerate(seeds)}

    def select_actions(self, observations) -> np.ndarray:
        assert len(observations) == len(self.live)
        self.batch_sizes.append(len(observations))
        return np.stack([self._next(episode) for episode in self.live.values()])

    def end_episodes(self, slots) -> None:
        for k in slots:
            del self.live[k]

    @staticmethod
    def _next(episode) -> np.ndarray:
        actions, t = episode
        t[0] += 1
        return actions[min(t[0], len(actions)) - 1]


def _records(report: dict) -> list[dict]:
    return report["tasks"][TASK]["episodes"]


@pytest.mark.parametrize("max_steps", [None, 85])  # 85: some succeed first, others time out
def test_batched_records_equal_the_one_env_path_for_a_deterministic_policy(max_steps):
    ReplayPolicy.max_steps = max_steps
    kwargs = dict(tasks=[TASK], episodes_per_task=5, perturbations=PERTURBATIONS,
                  num_workers=1, max_steps=max_steps)
    one = evaluate(ReplayPolicy, **kwargs)
    ReplayPolicy.batch_sizes = []
    batched = evaluate(ReplayPolicy, batch_size=3, **kwargs)
    assert _records(batched) == _records(one)
    assert [r["seed"] for r in _records(batched)] == sorted(r["seed"] for r in _records(one))
    assert batched["config"]["batch_size"] == 3 and one["config"]["batch_size"] == 1
    lengths = [r["length"] for r in _records(one)]
    assert len(set(lengths[:3])) > 1  # the first batch's episodes end on different steps
    # the batches of 3 and 2 shrink as their episodes end, to the last one's end
    first = ReplayPolicy.batch_sizes[:max(lengths[:3])]
    assert first[0] == 3 and first == sorted(first, reverse=True)
    assert first[-1] == lengths[:3].count(max(lengths[:3]))
    assert len(ReplayPolicy.batch_sizes) == max(lengths[:3]) + max(lengths[3:])
    if max_steps is not None:
        assert {r["success"] for r in _records(one)} == {True, False}
        assert max(lengths) == max_steps


def test_more_slots_than_episodes_rolls_out_one_batch_of_them_all():
    ReplayPolicy.max_steps = None
    kwargs = dict(tasks=[TASK], episodes_per_task=3, perturbations=PERTURBATIONS,
                  num_workers=1)
    one = evaluate(ReplayPolicy, **kwargs)
    ReplayPolicy.batch_sizes = []
    batched = evaluate(ReplayPolicy, batch_size=8, **kwargs)
    assert _records(batched) == _records(one) and len(_records(batched)) == 3
    assert ReplayPolicy.batch_sizes[0] == 3
    assert len(ReplayPolicy.batch_sizes) == max(r["length"] for r in _records(one))


def test_a_scripted_source_steps_one_env_at_any_batch_size():
    factory = ScriptedPolicyFactory("expert")
    assert not steps_in_batches(factory()) and steps_in_batches(ReplayPolicy())
    kwargs = dict(tasks=[TASK], episodes_per_task=2, num_workers=1)
    assert _records(evaluate(factory, batch_size=4, **kwargs)) == _records(evaluate(factory,
                                                                                    **kwargs))


def test_evaluate_refuses_a_batch_size_under_one():
    with pytest.raises(ValueError, match="batch_size must be >= 1, got 0"):
        evaluate(ReplayPolicy, tasks=[TASK], episodes_per_task=1, num_workers=1, batch_size=0)


def test_a_trained_checkpoint_rolls_out_in_batches_reproducibly(tiny, tmp_path):
    """hvd-wrap eval --batch-size on a tiny DP: a batch of 3 then one of 1, twice alike."""
    from hvd_adapters.cli import main

    run = tmp_path / "run"
    assert main(["--policy", "dp", "--dataset", str(tiny), "--out", str(run),
                 "--set", "critic_preset=tiny", "--set", "critic_steps=2", "--set",
                 "policy_steps=2", "--set", "critic_chunk_size=4",
                 "--set", "policy_options={preset: tiny}", "--set", "progress=false"]) == 0
    reports = []
    for name in ("a.json", "b.json"):
        assert main(["eval", "--policy-checkpoint", str(run), "--tasks", TASK, "--episodes", "4",
                     "--workers", "1", "--max-steps", "12", "--batch-size", "3",
                     "--out", str(tmp_path / name)]) == 0
        reports.append(json.loads((tmp_path / name).read_text()))
    assert reports[0]["config"]["batch_size"] == 3
    assert _records(reports[0]) == _records(reports[1])
    assert [r["length"] for r in _records(reports[0])] == [12] * 4
    assert [r["seed"] for r in _records(reports[0])] == sorted(r["seed"]
                                                               for r in _records(reports[0]))
