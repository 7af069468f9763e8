"""HVDPolicy's batched inference (reset_batch / select_actions / end_episodes): one backbone
call per replan for every live episode, a batch of one acting as the one-env path, guided
episodes acting as their one-env rollouts, reproducible batches, and a batch it does not hold
refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_guidance import FAST, STATE  # dp tiny: n_action_steps 4, replans on 0, 4, 8, ...

from hvd_adapters.wrap import HVDPolicy, wrap_policy


@pytest.fixture(scope="module")
def hvd_run(toy_data, tmp_path_factory):
    run = tmp_path_factory.mktemp("batched") / "hvd"
    wrap_policy("dp", **FAST).fit(toy_data, run_dir=run)
    return run


def _obs(toy_data, slot: int, t: int) -> dict:
    """Slot `slot`'s observation at step t: a frame of the toy data, other per slot."""
    return {STATE: toy_data.state[3 + t + 5 * slot].numpy(), "task": toy_data.tasks[0]}


def _one_env(policy: HVDPolicy, toy_data, seed: int, slot: int, steps: int) -> np.ndarray:
    policy.reset(seed=seed)
    return np.stack([policy.select_action(_obs(toy_data, slot, t)) for t in range(steps)])


def _batched(policy: HVDPolicy, toy_data, seeds: list[int], steps: int) -> np.ndarray:
    """[steps, B, D]: every slot stepped each step (none ends)."""
    policy.reset_batch(seeds)
    return np.stack([policy.select_actions([_obs(toy_data, k, t) for k in range(len(seeds))])
                     for t in range(steps)])


def _sample_batch_sizes(policy: HVDPolicy) -> list[int]:
    """Wrap the adapter's sample_actions: every call's batch size."""
    sizes = []
    original = policy.adapter.sample_actions

    def recording(batch):
        sizes.append(batch[STATE].shape[0])
        return original(batch)
    policy.adapter.sample_actions = recording
    return sizes


def test_a_batch_of_one_acts_as_the_one_env_path(hvd_run, toy_data):
    policy = HVDPolicy.from_pretrained(hvd_run)
    one = _one_env(policy, toy_data, seed=7, slot=0, steps=9)
    batched = _batched(policy, toy_data, [7], steps=9)
    assert batched.shape == (9, 1, one.shape[1]) and batched.dtype == np.float32
    assert np.array_equal(batched[:, 0], one)


def test_guided_episodes_of_a_batch_act_as_their_one_env_rollouts(hvd_run, toy_data):
    """Guided inference replans episode by episode, each with its own seeded generator."""
    policy = HVDPolicy.from_pretrained(hvd_run).configure_guidance(
        samples=6, rule="softmax", temperature=0.5)
    batched = _batched(policy, toy_data, [7, 8], steps=9)
    for slot, seed in enumerate([7, 8]):
        assert np.array_equal(batched[:, slot], _one_env(policy, toy_data, seed, slot, 9)), slot
    assert not np.allclose(batched[:, 0], batched[:, 1])


def test_a_replan_samples_every_live_episode_in_one_call(hvd_run, toy_data):
    policy = HVDPolicy.from_pretrained(hvd_run)
    sizes = _sample_batch_sizes(policy)
    policy.reset_batch([11, 12, 13])
    for t in range(9):
        if t == 6:  # slot 1's episode ends mid-chunk: the others run on in step
            policy.end_episodes([1])
        live = policy.live_slots
        actions = policy.select_actions([_obs(toy_data, k, t) for k in live])
        assert actions.shape == (len(live), policy.adapter.spec.action_dim)
    assert policy.live_slots == [0, 2]
    assert sizes == [3, 3, 2]  # steps 0, 4 and 8


def test_a_batched_rollout_is_reproducible_and_leaves_other_batches_apart(hvd_run, toy_data):
    policy = HVDPolicy.from_pretrained(hvd_run)
    first = _batched(policy, toy_data, [7, 8, 9], steps=9)
    torch.manual_seed(123)  # the global RNG's state before reset_batch changes nothing
    assert np.array_equal(_batched(policy, toy_data, [7, 8, 9], steps=9), first)
    assert not np.allclose(_batched(policy, toy_data, [17, 8, 9], steps=9), first)
    policy.reset_batch([7, 8])  # the same observation twice: each episode draws its own noise
    same = policy.select_actions([_obs(toy_data, 0, 0)] * 2)
    assert not np.allclose(same[0], same[1])


def test_a_batch_the_policy_does_not_hold_is_refused(hvd_run, toy_data):
    policy = HVDPolicy.from_pretrained(hvd_run)
    with pytest.raises(RuntimeError, match=r"call reset_batch\(seeds\) first"):
        policy.select_actions([_obs(toy_data, 0, 0)])
    with pytest.raises(ValueError, match="at least one episode seed"):
        policy.reset_batch([])
    policy.reset_batch([1, 2])
    with pytest.raises(ValueError, match=r"got 1 observations for 2 live episodes \(slots"):
        policy.select_actions([_obs(toy_data, 0, 0)])
    with pytest.raises(ValueError, match=r"slots \[5\] are not live episodes"):
        policy.end_episodes([5])
    policy.end_episodes([0])
    with pytest.raises(ValueError, match=r"slots \[0\] are not live episodes"):
        policy.end_episodes([0])
    policy.reset(seed=1)  # the one-env path forgets the batch
    assert policy.live_slots == []
