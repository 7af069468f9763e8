"""Critic-guided action selection at inference (hvd_adapters/guided.py): the guided
choice is the highest-Q candidate under argmax, N = 1 is the backbone's own inference, guided
inference is deterministic under a fixed seed, the hierarchical rule picks per part, and a run
without critics is refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hvd_adapters.config import ConfigError
from hvd_adapters.engine import batch_maker
from hvd_adapters.guided import (
    CriticScorer,
    GuidedPolicy,
    choose_chunk,
    fit_chunk,
    repeat_batch,
)
from hvd_adapters.wrap import HVDPolicy, wrap_policy

STATE = "observation.state"
# dp tiny: n_action_steps 4; the critic's chunk k = 6 > 4, so candidates are padded to k
FAST = dict(critic="tiny", critic_steps=6, policy_steps=2, critic_chunk_size=6, log_freq=2,
            critic_batch_size=16, policy_batch_size=8, policy_options={"preset": "tiny"},
            progress=False)


@pytest.fixture(scope="module")
def hvd_run(toy_data, tmp_path_factory):
    run = tmp_path_factory.mktemp("guided") / "hvd"
    wrap_policy("dp", **FAST).fit(toy_data, run_dir=run)
    return run


def _obs(toy_data, frame: int = 5) -> dict:
    return {STATE: toy_data.state[frame].numpy(), "task": toy_data.tasks[0]}


def _record_candidates(policy: HVDPolicy) -> list:
    """Wrap the adapter's sample_actions: every call's batch size and output."""
    calls = []
    original = policy.adapter.sample_actions

    def recording(batch):
        out = original(batch)
        calls.append((batch[STATE].shape[0], out.clone()))
        return out
    policy.adapter.sample_actions = recording
    return calls


def _q_by_forward(policy: HVDPolicy, obs: dict, chunks: torch.Tensor) -> torch.Tensor:
    """Q of candidate chunks through the critic's ordinary forward, the observation repeated."""
    scorer = policy.guidance_scorer()
    critic_obs = repeat_batch(scorer.env_observation(obs), chunks.shape[0])
    with torch.no_grad():
        return policy.state.q_target(critic_obs, fit_chunk(chunks, policy.config.critic_chunk_size))


def test_fit_chunk_pads_with_the_last_action_and_cuts_to_k():
    chunks = torch.arange(2 * 3 * 2, dtype=torch.float32).reshape(2, 3, 2)
    padded = fit_chunk(chunks, 5)
    assert padded.shape == (2, 5, 2)
    assert torch.equal(padded[:, :3], chunks)
    assert torch.equal(padded[:, 3], chunks[:, 2]) and torch.equal(padded[:, 4], chunks[:, 2])
    assert torch.equal(fit_chunk(chunks, 2), chunks[:, :2])


def test_argmax_executes_the_highest_q_candidate(hvd_run, toy_data):
    policy = HVDPolicy.from_pretrained(hvd_run).configure_guidance(samples=8)
    calls = _record_candidates(policy)
    obs = _obs(toy_data)
    policy.reset()
    first = policy.select_action(obs)
    assert [n for n, _ in calls] == [8]  # ONE batched call for the N candidates
    chunks = calls[0][1]  # [8, n_action_steps, D], normalised
    q = _q_by_forward(policy, obs, chunks)
    best = int(torch.argmax(q[:, -1]))
    choice = policy.last_guidance
    assert choice.indices == [best]
    assert torch.allclose(choice.q, q, atol=1e-5)  # the shared-observation path = forward
    expected = policy.normalizer.unnormalize("action", chunks[best]).numpy()
    rest = [policy.select_action(obs) for _ in range(chunks.shape[1] - 1)]
    assert np.allclose(np.stack([first, *rest]), expected, atol=1e-6)
    assert len(calls) == 1  # the chunk is executed before the next replan


def test_one_sample_is_the_unguided_inference_exactly(hvd_run, toy_data):
    plain = HVDPolicy.from_pretrained(hvd_run)
    one = HVDPolicy.from_pretrained(hvd_run).configure_guidance(samples=1)
    calls = _record_candidates(one)
    obs = _obs(toy_data, 7)
    out = []
    for policy in (plain, one):
        policy.reset()
        torch.manual_seed(3)
        out.append(np.stack([policy.select_action(obs) for _ in range(6)]))
    assert np.array_equal(out[0], out[1])
    assert all(n == 1 for n, _ in calls) and one.last_guidance is None


def test_guided_inference_is_deterministic_under_a_fixed_seed(hvd_run, toy_data):
    def actions(seed: int) -> np.ndarray:
        policy = HVDPolicy.from_pretrained(hvd_run).configure_guidance(
            samples=6, rule="softmax", temperature=0.5)
        policy.config.seed = seed
        policy.configure_guidance()  # the guidance RNG restarts from the seed set
        policy.reset()
        state = torch.get_rng_state()
        out = np.stack([policy.select_action(_obs(toy_data, 3 + t)) for t in range(9)])
        assert torch.equal(torch.get_rng_state(), state)  # the global RNG is left as it was
        return out

    torch.manual_seed(0)
    a = actions(0)
    torch.manual_seed(123)  # another global RNG state changes nothing
    b = actions(0)
    assert np.array_equal(a, b)
    assert not np.allclose(a, actions(1))


def test_an_episode_seed_makes_the_episode_independent_of_the_episodes_before(hvd_run,
                                                                              toy_data):
    """The evaluator resets with each episode's seed: a worker that rolled out other episodes
    first must act in episode s as a worker that starts with s, guided (softmax) or not."""
    for samples in (1, 6):
        policy = HVDPolicy.from_pretrained(hvd_run).configure_guidance(
            samples=samples, rule="softmax", temperature=0.5)

        def episode(seed: int, steps: int = 9, policy=policy) -> np.ndarray:
            policy.reset(seed=seed)
            return np.stack([policy.select_action(_obs(toy_data, 3 + t)) for t in range(steps)])

        fresh = episode(7)
        episode(3, steps=5)  # another episode first, cut short mid-chunk
        assert np.array_equal(episode(7), fresh), samples
        assert not np.allclose(episode(8), fresh), samples


def test_the_evaluator_resets_each_episode_with_its_seed():
    import importlib

    ev = importlib.import_module("hvd_adapters.sim.evaluate")  # the package exports a function

    class Recorder:
        seeds: list = []

        def reset(self, seed=None):
            self.seeds.append(seed)

        def select_action(self, obs):
            return np.zeros(21, np.float32)

    class Scripted:  # a policy whose reset takes no seed is reset without one
        def reset(self):
            self.called = True

    ev._run_chunk(Recorder, "CupUpright", [11, 12], (), max_steps=2)
    assert Recorder.seeds == [11, 12]
    scripted = Scripted()
    ev._reset_policy(scripted, 5)
    assert scripted.called


def test_hierarchical_rule_picks_each_part_given_the_parts_before(hvd_run, toy_data):
    policy = HVDPolicy.from_pretrained(hvd_run)
    q = policy.state.q_target
    scorer = policy.guidance_scorer()
    obs = _obs(toy_data, 11)
    critic_obs = scorer.env_observation(obs)
    gen = torch.Generator().manual_seed(0)
    chunks = torch.rand(10, 4, 21, generator=gen) * 2 - 1
    choice = choose_chunk(q, critic_obs, chunks, level="hierarchical")
    levels = q.level_dims
    assert len(choice.indices) == len(levels) == 3  # base, torso, arms
    fixed = fit_chunk(chunks, q.chunk_size)[0].clone()  # overwritten level by level
    done: list[int] = []
    for li, dims in enumerate(levels):
        composite = fit_chunk(chunks, q.chunk_size).clone()
        composite[:, :, done] = fixed[:, done]
        qs = _q_by_forward(policy, obs, composite)[:, li]
        assert choice.indices[li] == int(torch.argmax(qs))
        fixed[:, dims] = composite[choice.indices[li]][:, dims]
        done += dims
    for j, dims in zip(choice.indices, levels, strict=True):
        assert torch.equal(choice.chunk[:, dims], chunks[j][:, dims])
    # through select_action: the executed chunk is the per-part composition
    policy.configure_guidance(samples=8, level="hierarchical")
    calls = _record_candidates(policy)
    policy.reset()
    action = policy.select_action(obs)
    picked = policy.last_guidance.indices
    expected = torch.cat([calls[0][1][picked[li]][0, dims] for li, dims in enumerate(levels)])
    assert np.allclose(action, policy.normalizer.unnormalize("action", expected).numpy(),
                       atol=1e-6)


def test_a_run_without_critics_is_refused_with_a_clear_message(toy_data, tmp_path, capsys):
    with pytest.raises(ConfigError, match="needs critics.*il_expert.*guidance_critics"):
        wrap_policy("dp", **{**FAST, "method": "il_expert", "guidance_samples": 4})
    run = tmp_path / "il"
    wrap_policy("dp", **{**FAST, "method": "il_expert"}).fit(toy_data, run_dir=run)
    policy = HVDPolicy.from_pretrained(run)
    with pytest.raises(ConfigError, match="needs critics"):
        policy.configure_guidance(samples=4)
    from hvd_adapters.cli import main

    assert main(["eval", "--policy-checkpoint", str(run), "--guidance-samples", "4",
                 "--episodes", "1", "--workers", "1"]) == 2
    assert "needs critics" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="guidance_rule"):
        HVDPolicy.from_pretrained(run).configure_guidance(rule="best")
    with pytest.raises(ConfigError, match="guidance_temperature"):
        wrap_policy("dp", **{**FAST, "guidance_temperature": 0.0})


def test_a_run_without_critics_is_guided_by_another_runs_critics(hvd_run, toy_data, tmp_path):
    run = tmp_path / "il_all"
    wrap_policy("dp", **{**FAST, "method": "il_all"}).fit(toy_data, run_dir=run)
    policy = HVDPolicy.from_pretrained(run).configure_guidance(samples=4, critics=str(hvd_run))
    calls = _record_candidates(policy)
    obs = _obs(toy_data, 4)
    policy.reset()
    action = policy.select_action(obs)
    critic = HVDPolicy.from_pretrained(hvd_run)
    raw = policy.normalizer.unnormalize("action", calls[0][1])
    q = _q_by_forward(critic, obs, critic.normalizer.normalize("action", raw))
    best = int(torch.argmax(q[:, -1]))
    assert policy.last_guidance.indices == [best]
    assert np.allclose(action, raw[best, 0].numpy(), atol=1e-6)


def test_guided_lerobot_export_picks_the_highest_q_chunk(hvd_run, toy_data, tmp_path):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from hvd_adapters.export import export_lerobot

    pretrained = export_lerobot(hvd_run, tmp_path / "export")
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(pretrained))
    state = torch.from_numpy(toy_data.state[6].numpy())

    def actions(policy, steps: int):
        policy.reset()
        torch.manual_seed(0)
        return [post(policy.select_action(pre({STATE: state})))[0]
                for _ in range(steps)]

    plain = get_policy_class(cfg.type).from_pretrained(pretrained)
    one = GuidedPolicy(get_policy_class(cfg.type).from_pretrained(pretrained), tmp_path / "export",
                       samples=1)
    assert torch.equal(torch.stack(actions(plain, 3)), torch.stack(actions(one, 3)))
    guided = GuidedPolicy(get_policy_class(cfg.type).from_pretrained(pretrained),
                          tmp_path / "export", samples=5)
    planned = []
    plan = guided._plan
    guided._plan = lambda batch, **kw: planned.append(plan(batch, **kw)) or planned[-1]
    first = actions(guided, 1)[0]
    chunks = planned[0][:, :4]  # [5, n_action_steps, D]: one batched call
    choice = guided.last_choice
    best = int(torch.argmax(choice.q[:, -1]))
    assert choice.indices == [best]
    # the critic saw the state HVD normalises: Q as the HVD policy's own scorer computes it
    scorer = CriticScorer.from_checkpoint(hvd_run)
    obs = repeat_batch(scorer.env_observation({STATE: state.numpy()}), 5)
    with torch.no_grad():
        q = scorer.q(obs, fit_chunk(chunks, 6))
    assert torch.allclose(choice.q, q, atol=1e-4)
    expected = HVDPolicy.from_pretrained(hvd_run).normalizer.unnormalize("action", chunks[best, 0])
    assert torch.allclose(first, expected, atol=1e-4)


def test_the_critic_reads_the_cameras_and_point_cloud_a_state_only_policy_does_not(
        toy_root_rgb_pcd, tmp_path):
    from hvd_adapters.data.offline import load_lerobot_dataset

    data = load_lerobot_dataset(toy_root_rgb_pcd)
    options = {"preset": "tiny", "image_keys": []}  # dp reads the state only
    run = tmp_path / "rgb"
    wrap_policy("dp", **{**FAST, "policy_options": options, "critic_steps": 2}).fit(
        data, run_dir=run)
    policy = HVDPolicy.from_pretrained(run)
    assert policy.observation_requirements()["cameras"] is False
    policy.configure_guidance(samples=3)
    needs = policy.observation_requirements()
    assert needs["cameras"] and needs["point_cloud"]  # what the guidance critic reads
    obs = {STATE: data.state[2].numpy(),
           "observation.images.head": data.images["observation.images.head"][2]
           .permute(1, 2, 0).numpy(),  # HxWx3 uint8, as a camera gives it
           "observation.point_cloud": data.point_cloud[2].numpy()}
    policy.reset()
    with pytest.raises(KeyError, match="guidance critic reads"):
        policy.select_action({STATE: obs[STATE]})
    calls = _record_candidates(policy)
    policy.reset()
    policy.select_action(obs)
    # the critic saw frame 2 as training's BatchMaker.observation builds it
    batches = batch_maker(policy.state, data)
    critic_obs = repeat_batch(batches.observation(torch.tensor([2])), 3)
    with torch.no_grad():
        q = policy.state.q_target(critic_obs,
                                  fit_chunk(calls[0][1], policy.config.critic_chunk_size))
    assert torch.allclose(policy.last_guidance.q, q, atol=1e-5)


def test_guided_lerobot_pi0_plans_once_and_executes_the_highest_q_chunk(toy_root_rgb_pcd,
                                                                        tmp_path):
    """GuidedPolicy on pi0 (tiny), a flow policy with a camera and a language task: the run's
    own LeRobot checkpoint, loaded by LeRobot; N = 1 is LeRobot's action exactly; N = 4 draws
    its candidates in one batched call and executes the highest-Q one."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from hvd_adapters.data.offline import load_lerobot_dataset
    from hvd_policies.pi0.model import char_tokenizer

    head = "observation.images.head"
    data = load_lerobot_dataset(toy_root_rgb_pcd, load_images=True)
    run = tmp_path / "pi0"
    options = {"preset": "tiny", "pi0": {"max_state_dim": data.features().state_dim}}
    wrap_policy("pi0", **{**FAST, "critic_chunk_size": 4, "policy_options": options}).fit(
        data, run_dir=run)
    pretrained = run / "checkpoints" / "last" / "pretrained_model"
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(pretrained),
                                         preprocessor_overrides={"tokenizer_processor": {
                                             "tokenizer": char_tokenizer()}})
    image = torch.rand(*data.features().image_shapes[head])
    obs = {STATE: data.state[3], head: image, "task": data.features().tasks[0],
           "observation.point_cloud": data.point_cloud[3]}  # pi0 reads none; the critic does

    def act(policy):
        policy.reset()
        torch.manual_seed(0)
        return post(policy.select_action(pre(dict(obs))))[0]

    def load():
        return get_policy_class(cfg.type).from_pretrained(pretrained)

    assert torch.equal(act(load()), act(GuidedPolicy(load(), run, samples=1)))
    guided = GuidedPolicy(load(), run, samples=4)
    planned = []
    plan = guided._plan
    guided._plan = lambda batch, **kw: planned.append(plan(batch, **kw)) or planned[-1]
    first = act(guided)
    assert len(planned) == 1 and planned[0].shape[0] == 4  # one batched call of 4 candidates
    choice = guided.last_choice
    best = int(torch.argmax(choice.q[:, -1]))
    assert choice.indices == [best] and choice.q.shape[0] == 4
    assert torch.allclose(choice.chunk, planned[0][best, :choice.chunk.shape[0]].float())
    assert torch.isfinite(first).all() and first.shape == (data.features().action_dim,)
    guided.reset()
    without = {k: v for k, v in obs.items() if k != "observation.point_cloud"}
    with pytest.raises(KeyError, match="point_cloud.*put them in the observation"):
        guided.select_action(pre(without))
