"""wrap_policy(...) -> HVDPolicy: an IL policy plus HVD's critics and reweighter.

    policy = wrap_policy("dp", hierarchy="r1_21dof", critic="cpu", critic_steps=2000)
    data = load_lerobot_dataset("path/to/lerobot_v3_root")
    policy.fit(data, run_dir="runs/dp-hvd")       # phase 1 then phase 2
    action = policy.select_action(obs)            # the backbone's own inference, unchanged
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.adapter import AdapterError, BackboneAdapter
from hvd_adapters.config import HVDConfig
from hvd_adapters.data.offline import OfflineData
from hvd_adapters.guided import CriticScorer, choose_chunk, compose, repeat_batch, seeded_rng
from hvd_adapters.policy_state import PolicyState
from hvd_adapters.training import PHASES, train


class ObservationError(ValueError):
    """An observation select_action cannot act on: a value of another shape, not numeric, NaN
    or inf; the message names the key."""


class MissingObservationError(ObservationError, KeyError):
    """An observation without a key the policy reads (a KeyError too, as a dict lookup's)."""

    def __str__(self) -> str:  # the message, not KeyError's quoted repr of it
        return str(self.args[0]) if self.args else ""


@dataclass
class BatchEpisode:
    """One episode of a batched rollout (HVDPolicy.reset_batch): its slot (the index of its
    seed in reset_batch's seeds), observation history, queued actions and guidance RNG."""

    slot: int
    generator: torch.Generator  # guided inference's draws, seeded from the episode's seed
    history: deque | None = None
    queue: deque = field(default_factory=deque)


class HVDPolicy:
    """A backbone adapter with HVD's hierarchical critics: trained in two phases
    (`fit`: training.train), saved and loaded through checkpoint.py, acting as the backbone
    acts. What training made is its `state` (policy_state.PolicyState); the policy itself
    holds only what acting needs (the observation histories, queued actions, guidance)."""

    def __init__(self, adapter: BackboneAdapter | str, config: HVDConfig):
        self._start(PolicyState.new(adapter, config))

    @classmethod
    def from_state(cls, state: PolicyState) -> HVDPolicy:
        """The policy of a trained (or loaded) state."""
        policy = cls.__new__(cls)
        policy._start(state)
        return policy

    def _start(self, state: PolicyState) -> None:
        self.state = state
        self._obs_history: deque | None = None
        self._action_queue: deque = deque()
        self._guidance_generator: torch.Generator | None = None  # seeded from config.seed
        self._guidance_scorer = None  # guided.CriticScorer, built on the first guided step
        self.last_guidance = None  # guided.GuidedChoice of the latest guided replan
        self._batch: list[BatchEpisode] | None = None  # the live episodes of reset_batch

    # what acting reads of the state
    config = property(lambda self: self.state.config, doc="the run's settings (HVDConfig)")
    adapter_name = property(lambda self: self.state.adapter_name)
    adapter = property(lambda self: self.state.adapter, doc="the backbone (BackboneAdapter)")
    hierarchy = property(lambda self: self.state.hierarchy)
    normalizer = property(lambda self: self.state.normalizer)

    def prepare(self, data: OfflineData) -> None:
        """Build what the dataset decides before training (PolicyState.prepare: the adapter
        when given by name, the hierarchy, the normaliser); nothing is written."""
        self.state.prepare(data)

    # ---- training: training.train, the one path of the command line and Python ------------
    def fit(self, data: OfflineData | str | Path, run_dir: str | Path | None = None,
            resume: dict | None = None, phases: tuple[str, ...] = PHASES) -> None:
        """Both phases (`training.train` with this policy's config, `data` as its dataset and
        `run_dir` as its output_dir); `phases=("critics",)` stops after phase 1 (a later
        `--resume` of the run folder continues with phase 2). `resume`: the training state of
        a checkpoint (`HVDPolicy.resume`). `run_dir` is locked while training (one writer); a
        run folder holding another run is refused unless `resume` continues it."""
        in_memory = data if isinstance(data, OfflineData) else None
        dataset = self.config.dataset
        cfg = dataclasses.replace(
            self.config, output_dir=str(run_dir) if run_dir is not None else None,
            dataset=dataset if in_memory else dataclasses.replace(dataset, root=str(data)))
        self.state = train(cfg, self.state, in_memory, resume=resume, phases=phases).state
        self._guidance_scorer = None  # the critics it scored with may have trained on

    def fit_critics(self, data: OfflineData | str | Path, run_dir: str | Path | None = None,
                    resume: dict | None = None) -> None:
        """Phase 1 alone (the critics, then every sample's advantages, cached)."""
        self.fit(data, run_dir, resume, phases=("critics",))

    def fit_policy(self, data: OfflineData | str | Path, run_dir: str | Path | None = None,
                   resume: dict | None = None) -> None:
        """Phase 2 alone (after fit_critics for the methods with critics)."""
        self.fit(data, run_dir, resume, phases=("policy",))

    # ---- inference: the backbone's own -------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Start an episode. With `seed` (the evaluator passes each episode's own), the
        episode's random draws (the backbone's sampling, guidance's candidates and softmax
        draw) restart from it and the run's seed: an episode's actions then do not depend on
        which episodes the same process rolled out before it, so a rollout does not change
        with the evaluation's worker split."""
        self._obs_history = None
        self._action_queue.clear()
        self._batch = None
        if self.adapter is not None:
            self.adapter.reset()
        if seed is not None:
            episode_seed = self._episode_seed(seed)
            self._guidance_generator = torch.Generator().manual_seed(episode_seed)
            torch.manual_seed(episode_seed)  # the backbones sample from the global RNG

    def _episode_seed(self, seed: int) -> int:
        return (self.config.seed * 1_000_003 + int(seed)) % 2**63

    @torch.no_grad()
    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        """One environment step: obs holds "observation.state" [S] (and images HxWx3 uint8,
        a point cloud [P, 6], "task" str where used); returns the action [D] (float32)."""
        self._obs_history = self._remember(self._obs_history, self._frame(obs))
        if not self._action_queue:
            self._action_queue.extend(self._plan([self._obs_history], [obs], [None])[0])
        return self._action_queue.popleft()

    def _remember(self, history: deque | None, frame: dict[str, Any]) -> deque:
        """`history` with `frame` appended; an episode's first frame fills a new history of
        n_obs_steps copies (nothing was observed before it)."""
        if history is None:
            n = self.adapter.spec.n_obs_steps
            history = deque([frame] * n, maxlen=n)
        history.append(frame)
        return history

    def _plan(self, histories: list[deque], observations: Sequence[dict[str, Any]],
              generators: Sequence[torch.Generator | None]) -> np.ndarray:
        """The next chunk of each history, unnormalised: float32 [B, n_action_steps, D]. One
        adapter.sample_actions call for all B; guided, one guided call per history (with its
        episode's generator; None: the policy's own)."""
        self.adapter.eval()
        if self.config.guidance_samples > 1:
            actions = torch.stack([self._guided_actions(self._history_batch([history]), obs, gen)
                                   for history, obs, gen in zip(histories, observations,
                                                                generators, strict=True)])
        else:
            actions = self._sample(self._history_batch(histories))
        actions = self.normalizer.unnormalize("action", actions.float().cpu())
        return actions.numpy().astype(np.float32)

    def _sample(self, batch: dict[str, Any]) -> torch.Tensor:
        """The backbone's own sample of `batch`; a policy conditioned on advantage indicators
        is given every indicator positive, with classifier-free guidance where
        condition_guidance is not 1 (hvd_adapters/extraction/conditioned.py)."""
        width = self.adapter.features.condition_dim
        if not width:
            return self.adapter.sample_actions(batch)
        rows = len(batch["task"])
        batch = {**batch, "condition": torch.ones(rows, width, device=self.config.policy.device)}
        return self.adapter.guided_sample_actions(batch, self.config.condition_guidance)

    def _history_batch(self, histories: list[deque] | None = None) -> dict[str, Any]:
        """Observation histories (default: the one-env path's) as the adapter's batch, one row
        per history (adapter.py's convention)."""
        histories = [self._obs_history] if histories is None else histories
        rows = [list(history) for history in histories]
        batch: dict[str, Any] = {
            k: torch.stack([torch.stack([f[k] for f in frames]) for frames in rows])
            for k in rows[0][-1] if k not in ("task", "task_index")}
        tasks = self.adapter.features.tasks
        batch["task"] = [frames[-1]["task"] for frames in rows]
        batch["task_index"] = torch.tensor([tasks.index(task) if task in tasks else 0
                                            for task in batch["task"]])
        return batch

    # ---- inference: several environments in lockstep ------------------------------------
    def reset_batch(self, seeds: Sequence[int]) -> None:
        """Start len(seeds) episodes together, one per environment, for `select_actions`;
        slot k is the episode of seeds[k]. Started together, they replan on the same steps,
        and a replan is one adapter.sample_actions call for every live episode.

        Seeding: the global torch RNG (the backbones' sampling) is seeded once, from seeds[0]
        and the run's seed as `reset(seeds[0])` seeds it. A batch of one then acts as the
        one-env path; in a larger batch every replan draws the noise of all live episodes
        together, so an episode's draws depend on the batch's composition (its size, its seeds,
        which episodes are still live) and differ draw by draw from its one-env rollout's. A
        given (batch size, seeds) is reproducible. Guided inference (guidance_samples > 1)
        replans episode by episode, each with its own generator seeded as `reset(seed)` seeds
        one: its actions are the one-env path's, at one guided call per episode
        (`last_guidance`: the choice of the last episode replanned)."""
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError("reset_batch needs at least one episode seed, got none")
        self.reset(seed=seeds[0])
        self._batch = [BatchEpisode(k, torch.Generator().manual_seed(self._episode_seed(s)))
                       for k, s in enumerate(seeds)]

    @property
    def live_slots(self) -> list[int]:
        """The slots (indices into reset_batch's seeds) of the batch's episodes still running."""
        return [episode.slot for episode in self._batch or ()]

    def end_episodes(self, slots: Sequence[int]) -> None:
        """Drop the episodes of `slots` (their environments ended): their histories and queues
        are discarded; the others run on in step."""
        ended = {int(s) for s in slots}
        unknown = ended - set(self.live_slots)
        if unknown:
            raise ValueError(f"end_episodes: slots {sorted(unknown)} are not live episodes of "
                             f"the batch (live: {self.live_slots})")
        self._batch = [episode for episode in self._batch if episode.slot not in ended]

    @torch.no_grad()
    def select_actions(self, observations: Sequence[dict[str, Any]]) -> np.ndarray:
        """One step of every live episode (`reset_batch`): observations[i] is the observation
        of slot live_slots[i]'s environment, as select_action takes one; returns the actions
        float32 [B, D], B = len(live_slots). The episodes whose queue ran out replan together
        (`_plan`)."""
        if self._batch is None:
            raise RuntimeError("select_actions steps a batch of episodes: call "
                               "reset_batch(seeds) first (select_action steps one)")
        episodes = self._batch
        if len(observations) != len(episodes):
            raise ValueError(
                f"select_actions got {len(observations)} observations for {len(episodes)} live "
                f"episodes (slots {self.live_slots}); pass one per live slot, in that order, "
                "and drop ended episodes with end_episodes(slots)")
        for episode, obs in zip(episodes, observations, strict=True):
            episode.history = self._remember(episode.history, self._frame(obs))
        replan = [i for i, episode in enumerate(episodes) if not episode.queue]
        if replan:
            chunks = self._plan([episodes[i].history for i in replan],
                                [observations[i] for i in replan],
                                [episodes[i].generator for i in replan])
            for i, chunk in zip(replan, chunks, strict=True):
                episodes[i].queue.extend(chunk)
        return np.stack([episode.queue.popleft() for episode in episodes])

    # ---- inference: critic-guided (hvd_adapters/guided.py) -----------------------------
    def configure_guidance(self, samples: int | None = None, rule: str | None = None,
                           temperature: float | None = None, level: str | None = None,
                           critics: str | None = None) -> HVDPolicy:
        """Override the run's guidance settings (None keeps one); validated like a run's
        settings (a run without critics and no `critics` folder is refused: ConfigError).
        The guidance RNG restarts from config.seed."""
        changes = {"guidance_samples": samples, "guidance_rule": rule,
                   "guidance_temperature": temperature, "guidance_level": level,
                   "guidance_critics": critics}
        changes = {k: v for k, v in changes.items() if v is not None}
        self.state.config = HVDConfig.from_dict({**self.config.to_dict(), **changes},
                                                where="guidance settings")
        self._guidance_generator = None
        self._guidance_scorer = None
        return self

    def guidance_scorer(self):
        """The critic that scores candidates: guidance_critics' target Q, or this run's."""
        if self._guidance_scorer is None:
            cfg = self.config
            if cfg.guidance_critics is not None:
                scorer = CriticScorer.from_checkpoint(cfg.guidance_critics, cfg.policy.device)
                dims = (scorer.q.encoder.state.mlp[0].in_features,
                        sum(len(d) for d in scorer.q.level_dims))
                spec = self.adapter.spec
                if dims[0] != spec.state_dim or dims[1] > spec.action_dim:
                    raise AdapterError(
                        f"guidance_critics {cfg.guidance_critics}: its critic reads a state of "
                        f"{dims[0]} dims and {dims[1]} action dims, this policy "
                        f"{spec.state_dim} and {spec.action_dim}; name critics trained on this "
                        "policy's dataset")
            elif self.state.q_target is not None:
                scorer = CriticScorer(self.state.q_target, self.normalizer,
                                      self.adapter.features.tasks, cfg.policy.device)
            else:
                raise RuntimeError(
                    f"guidance_samples={cfg.guidance_samples} but this policy has no critics "
                    "(phase 1 has not run); train them first or set guidance_samples=1")
            self._guidance_scorer = scorer
        return self._guidance_scorer

    def _guided_actions(self, batch: dict[str, Any], obs: dict[str, Any],
                        generator: torch.Generator | None = None) -> torch.Tensor:
        """N candidates in one batched backbone call, the critic's pick: [n_action_steps, D].
        `generator`: the draws' RNG (a batched episode's); None: the policy's own."""
        cfg = self.config
        scorer = self.guidance_scorer()
        if generator is None:
            if self._guidance_generator is None:
                self._guidance_generator = torch.Generator().manual_seed(cfg.seed)
            generator = self._guidance_generator
        critic_obs = scorer.env_observation(obs)  # a missing camera is named before sampling
        with seeded_rng(generator, cfg.policy.device):
            chunks = self._sample(repeat_batch(batch, cfg.guidance_samples))
        choice = choose_chunk(scorer.q, critic_obs,
                              scorer.actions_from(chunks.float(), self.normalizer),
                              cfg.guidance_rule, cfg.guidance_temperature, cfg.guidance_level,
                              generator)
        choice.chunk = compose(chunks, choice.indices, scorer.q.level_dims)  # policy's space
        self.last_guidance = choice
        return choice.chunk

    def observation_requirements(self) -> dict[str, Any]:
        """What the policy reads besides the state, as an environment is asked for it: cameras
        (image size), a point cloud (its size). A simulator builds its env from this. With
        guidance on, what the guidance critic reads too."""
        features, spec = self.adapter.features, self.adapter.spec
        image_keys = list(spec.image_keys)
        point_cloud = bool(spec.use_point_cloud)
        if self.config.guidance_samples > 1:
            scorer = self.guidance_scorer()
            image_keys += [k for k in scorer.image_keys if k not in image_keys]
            point_cloud = point_cloud or scorer.reads_point_cloud
        shapes = [features.image_shapes[k] for k in image_keys if k in features.image_shapes]
        out: dict[str, Any] = {"cameras": bool(image_keys), "point_cloud": point_cloud}
        if shapes:
            out["image_size"] = tuple(shapes[0][1:])
        if point_cloud and features.point_cloud_shape is not None:
            out["n_points"] = int(features.point_cloud_shape[0])
        return out

    def _frame(self, obs: dict[str, Any]) -> dict[str, Any]:
        device = self.config.policy.device
        state = self._observed(obs, "observation.state", (self.adapter.spec.state_dim,))
        frame: dict[str, Any] = {
            "observation.state": self.normalizer.normalize("observation.state", state).to(device),
            "task": str(obs.get("task", self.adapter.features.tasks[0]
                                if self.adapter.features.tasks else "")),
        }
        spec = self.adapter.spec
        read = (*spec.image_keys, *(("observation.point_cloud",) if spec.use_point_cloud else ()))
        missing = [k for k in read if k not in obs]
        if missing:
            raise MissingObservationError(
                f"the {self.adapter_name!r} policy reads {missing}, which the observation lacks "
                f"(it has {sorted(obs)}); create the environment with the policy's "
                f"observation_requirements() {self.observation_requirements()}")
        features = self.adapter.features
        for key in self.adapter.spec.image_keys:
            chw = features.image_shapes.get(key)
            image = self._observed(obs, key, None)
            if image.ndim == 3 and image.shape[-1] == 3:  # HWC from a camera -> CHW
                image = image.permute(2, 0, 1)
            if chw is not None and tuple(image.shape) != tuple(chw):
                raise ObservationError(
                    f"observation {key!r} has shape {tuple(np.shape(obs[key]))}, the policy "
                    f"reads images of {tuple(chw[1:])} (height, width) with {chw[0]} channels "
                    "(HxWx3 uint8 or 3xHxW)")
            raw = np.asarray(obs[key])
            frame[key] = (image / 255.0 if raw.dtype == np.uint8 else image).to(device)
        if self.adapter.spec.use_point_cloud:
            shape = features.point_cloud_shape
            frame["observation.point_cloud"] = self._observed(
                obs, "observation.point_cloud", None if shape is None else tuple(shape)).to(device)
        return frame

    def _observed(self, obs: dict[str, Any], key: str, shape: tuple[int, ...] | None
                  ) -> torch.Tensor:
        """obs[key] as float32, refused (ValueError naming the key) when it is missing, not
        numeric, of another shape than `shape` (None: any) or holds NaN / inf: the policy would
        turn it into NaN actions or a torch error deep in the network."""
        if key not in obs:
            raise MissingObservationError(f"the observation lacks {key!r} (it has "
                                          f"{sorted(obs)}); the {self.adapter_name!r} policy "
                                          "reads it")
        try:
            value = torch.as_tensor(np.asarray(obs[key], dtype=np.float32))
        except (TypeError, ValueError) as err:
            raise ObservationError(f"observation {key!r} is not an array of numbers "
                                   f"({err})") from err
        if shape is not None and tuple(value.shape) != shape:
            raise ObservationError(f"observation {key!r} has shape {tuple(value.shape)}, the "
                                   f"{self.adapter_name!r} policy reads {shape} (as trained)")
        bad = ~torch.isfinite(value)
        if bad.any():
            where = bad.nonzero()[0].tolist()
            raise ObservationError(f"observation {key!r} holds {int(bad.sum())} non-finite "
                                   f"value(s) (NaN or inf; the first at index {where}): the "
                                   "policy's actions would be NaN; check the sensor or the "
                                   "environment's state")
        return value

    # ---- checkpoints: checkpoint.py's --------------------------------------------------
    def save_pretrained(self, directory: str | Path) -> Path:
        """A checkpoint folder of this policy, without training state (checkpoint.save_policy)."""
        return ckpt.save_policy(self.state, directory)

    @classmethod
    def from_pretrained(cls, directory: str | Path, expect_adapter: str | None = None,
                        verify: bool = True, device: str | None = None) -> HVDPolicy:
        """Load a run folder (its `last` checkpoint) or a checkpoint folder
        (checkpoint.load_policy): only JSON and safetensors are read, after checking every
        file against the checkpoint's checksums (`verify`). `expect_adapter`: refuse a
        checkpoint of another backbone. `device`: where it runs (None: the one it was trained
        on where this machine has it, else the CPU)."""
        return cls.from_state(ckpt.load_policy(directory, expect_adapter, verify, device))

    @classmethod
    def resume(cls, run_dir: str | Path, expect_adapter: str | None = None
               ) -> tuple[HVDPolicy, dict]:
        """The policy and training state of a run folder's newest intact checkpoint
        (checkpoint.resume_run), for `policy.fit(data, run_dir, resume=state)`: the run
        continues bit-identically; `state["damaged"]` lists the damaged ones passed over."""
        state, resume = ckpt.resume_run(run_dir, expect_adapter)
        return cls.from_state(state), resume


def wrap_policy(policy_or_adapter: BackboneAdapter | str, hierarchy: Any = "r1_21dof",
                critic: str | dict | None = None, **hvd: Any) -> HVDPolicy:
    """Wrap a backbone (an adapter instance or a registered name) with HVD.

    `hierarchy`: a preset, "flat", {level: indices} or an ActionHierarchy; `critic`: a critic
    preset name ("paper", "cpu", "tiny"), or CriticConfig overrides ({"width": 64}, with
    "preset" to start from another than critic_preset's); any other HVDConfig field as a
    keyword (critic_steps=..., alpha=..., method="il_expert", ...).
    """
    return HVDPolicy(policy_or_adapter, HVDConfig.for_wrap_policy(hierarchy, critic, hvd))


def load_policy_for_rollout(path: str | Path) -> HVDPolicy:
    """A trained policy from a run folder or checkpoint, ready for reset()/select_action()."""
    policy = HVDPolicy.from_pretrained(path)
    policy.reset()
    return policy
