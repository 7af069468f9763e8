"""wrap_policy(...) -> HVDPolicy: an IL policy plus HVD's critics and reweighter.

    policy = wrap_policy("dp", hierarchy="r1_21dof", critic="cpu", critic_steps=2000)
    data = load_lerobot_dataset("path/to/lerobot_v3_root")
    policy.fit(data, run_dir="runs/dp-hvd")       # phase 1 then phase 2
    action = policy.select_action(obs)            # the backbone's own inference, unchanged
"""

from __future__ import annotations

import copy
import warnings
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hvd_adapters import checkpoint as ckpt
from hvd_adapters import engine, objectives
from hvd_adapters.adapter import AdapterError, BackboneAdapter, build_adapter, get_adapter_class
from hvd_adapters.config import CRITIC_METHODS, HVDConfig
from hvd_adapters.critics.networks import HierarchicalQNetwork, ValueNetwork, critic_config
from hvd_adapters.data.normalize import Normalizer
from hvd_adapters.data.offline import (
    DatasetError,
    OfflineData,
    no_expert_frames_message,
)
from hvd_adapters.distributed import is_main_process
from hvd_adapters.folders import holds_files, mark_folder, run_lock
from hvd_adapters.hierarchy import ActionHierarchy, resolve_hierarchy

CHECKPOINT_FORMAT = 1
PRETRAINED = "pretrained_model"


class UntrainedWarning(UserWarning):
    """A phase asked to run with 0 steps: its model stays as initialised."""


class ObservationError(ValueError):
    """An observation select_action cannot act on: a value of another shape, not numeric, NaN
    or inf; the message names the key."""


class MissingObservationError(ObservationError, KeyError):
    """An observation without a key the policy reads (a KeyError too, as a dict lookup's)."""

    def __str__(self) -> str:  # the message, not KeyError's quoted repr of it
        return str(self.args[0]) if self.args else ""


class HVDPolicy:
    """A backbone adapter with HVD's hierarchical critics, trained in two phases."""

    def __init__(self, adapter: BackboneAdapter | str, config: HVDConfig):
        self.config = config.validate()
        self.adapter_name = adapter if isinstance(adapter, str) else adapter.name
        self.adapter: BackboneAdapter | None = None if isinstance(adapter, str) else adapter
        if isinstance(adapter, str):
            get_adapter_class(adapter)  # fail now on an unknown name, not after loading data
        self.hierarchy: ActionHierarchy | None = None
        self.normalizer: Normalizer | None = None
        self.q: HierarchicalQNetwork | None = None
        self.q_target: HierarchicalQNetwork | None = None
        self.v: ValueNetwork | None = None
        self.advantages: torch.Tensor | None = None  # [N, L], cached for phase 2
        self.values: torch.Tensor | None = None  # [N]: V(s), cached beside them
        self.weight_stats: dict = {}
        self.critic_stats: dict = {}  # phase 1's diagnostics (critic_diagnostics.py)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.data_report: dict | None = None  # what loading skipped (short episodes ...)
        self._obs_history: deque | None = None
        self._action_queue: deque = deque()
        self._guidance_generator: torch.Generator | None = None  # seeded from config.seed
        self._guidance_scorer = None  # guided.CriticScorer, built on the first guided step
        self.last_guidance = None  # guided.GuidedChoice of the latest guided replan
        self._runs: set[Path] = set()  # run folders this policy trains into (started, resumed)

    # ---- set-up from data --------------------------------------------------------------
    def prepare(self, data: OfflineData) -> None:
        """Build what the dataset decides before training: the adapter (when given by name),
        the hierarchy, the normaliser; refuse a dataset whose dims the policy does not fit.
        Idempotent; nothing is written."""
        features = data.features()
        cfg = self.config
        if self.adapter is None:
            torch.manual_seed(cfg.seed)
            self.adapter = build_adapter(self.adapter_name, features, cfg.policy_options)
        spec = self.adapter.spec
        if spec.action_dim != features.action_dim or spec.state_dim != features.state_dim:
            raise AdapterError(
                f"the {self.adapter_name!r} policy expects action dim {spec.action_dim} and state "
                f"dim {spec.state_dim}, but the dataset {data.root or ''} has "
                f"{features.action_dim} (feature 'action') and {features.state_dim} (feature "
                "'observation.state'); use a policy built for this robot, or a checkpoint "
                "trained on this dataset"
            )
        if self.hierarchy is None:
            hierarchy = resolve_hierarchy(cfg.hierarchy, features.action_dim)
            if cfg.level_order:
                hierarchy = hierarchy.reordered(cfg.level_order)
            self.hierarchy = hierarchy
        if self.normalizer is None:
            rows = data.is_expert if cfg.stats_from == "expert" else torch.ones_like(data.is_expert)
            if not rows.any():
                raise DatasetError(no_expert_frames_message(data, cfg.chunk_size))
            self.normalizer = Normalizer.fit(
                {"observation.state": data.state[rows], "action": data.action[rows]},
                spec.normalization,
                fallback={"observation.state": data.state, "action": data.action})
        self.adapter.to(cfg.device)

    # ---- training: the engine's (engine.Trainer), started from here -------------------
    def fit(self, data: OfflineData | str | Path, run_dir: str | Path | None = None,
            resume: dict | None = None, phases: tuple[str, ...] = ("critics", "policy")) -> None:
        """Both phases; `phases=("critics",)` stops after phase 1 (a later `--resume` of the
        run folder continues with phase 2). `resume`: the training state of a checkpoint
        (`HVDPolicy.resume`). `run_dir` is locked while training (one writer); a run folder
        holding another run is refused unless `resume` continues it."""
        self._note_untrained(phases)
        with self._writing(run_dir, resume):
            engine.Trainer(self, data, run_dir).fit(resume, phases)

    def fit_critics(self, data: OfflineData | str | Path, run_dir: str | Path | None = None,
                    resume: dict | None = None) -> None:
        """Phase 1 alone (the critics, then every sample's advantages, cached)."""
        self._note_untrained(("critics",))
        with self._writing(run_dir, resume):
            engine.Trainer(self, data, run_dir).fit_critics(resume)

    def fit_policy(self, data: OfflineData | str | Path, run_dir: str | Path | None = None,
                   resume: dict | None = None) -> None:
        """Phase 2 alone (after fit_critics for the methods with critics)."""
        self._note_untrained(("policy",))
        with self._writing(run_dir, resume):
            engine.Trainer(self, data, run_dir).fit_policy(resume)

    def _note_untrained(self, phases: tuple[str, ...]) -> None:
        """Say so when a phase asked for has 0 steps: its model stays as initialised (the CLI
        refuses this; from Python it measures costs or checks the plumbing)."""
        cfg = self.config
        zero = [name for name, phase, needed in (
            ("critic_steps", "critics", cfg.method in CRITIC_METHODS),
            ("policy_steps", "policy", True)) if phase in phases and needed
            and getattr(cfg, name) == 0]
        if zero:
            warnings.warn(f"{' and '.join(zero)} = 0: that phase trains nothing and its model is "
                          "saved as initialised", UntrainedWarning, stacklevel=3)

    @contextmanager
    def _writing(self, run_dir: str | Path | None, resume: dict | None) -> Iterator[None]:
        """Hold `run_dir`'s lock, and refuse a folder that holds a run this policy neither
        started nor resumes: its checkpoints and logs would mix with the new run's and `last`
        would name a model of other settings."""
        if run_dir is None or not is_main_process():  # rank 0 writes the run folder
            yield
            return
        run = Path(run_dir)
        with run_lock(run):
            if resume is None and run.absolute() not in self._runs and _holds_run(run):
                raise FileExistsError(
                    f"run_dir {run} holds a run already (checkpoints/ or logs/); pass a new "
                    "run_dir, or continue that run: policy, state = HVDPolicy.resume(run_dir); "
                    "policy.fit(data, run_dir, resume=state)")
            if not holds_files(run):
                mark_folder(run, "run", "HVDPolicy.fit")
            self._runs.add(run.absolute())
            yield

    # ---- inference: the backbone's own -------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Start an episode. With `seed` (the evaluator passes each episode's own), the
        episode's random draws (the backbone's sampling, guidance's candidates and softmax
        draw) restart from it and the run's seed: an episode's actions then do not depend on
        which episodes the same process rolled out before it, so a rollout does not change
        with the evaluation's worker split."""
        self._obs_history = None
        self._action_queue.clear()
        if self.adapter is not None:
            self.adapter.reset()
        if seed is not None:
            episode_seed = (self.config.seed * 1_000_003 + int(seed)) % 2**63
            self._guidance_generator = torch.Generator().manual_seed(episode_seed)
            torch.manual_seed(episode_seed)  # the backbones sample from the global RNG

    @torch.no_grad()
    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        """One environment step: obs holds "observation.state" [S] (and images HxWx3 uint8,
        a point cloud [P, 6], "task" str where used); returns the action [D] (float32)."""
        if not self._action_queue:
            frame = self._frame(obs)
            spec = self.adapter.spec
            if self._obs_history is None:
                self._obs_history = deque([frame] * spec.n_obs_steps, maxlen=spec.n_obs_steps)
            self._obs_history.append(frame)
            batch = self._history_batch()
            self.adapter.eval()
            if self.config.guidance_samples > 1:
                actions = self._guided_actions(batch, obs)
            else:
                actions = self.adapter.sample_actions(batch)[0]  # [n_action_steps, D]
            actions = self.normalizer.unnormalize("action", actions.float().cpu())
            self._action_queue.extend(actions.numpy().astype(np.float32))
        else:
            # Keep the observation history current between replanning steps.
            if self._obs_history is not None:
                self._obs_history.append(self._frame(obs))
        return self._action_queue.popleft()

    def _history_batch(self) -> dict[str, Any]:
        """The observation history as the adapter's batch of one (adapter.py's convention)."""
        frames = list(self._obs_history)
        batch: dict[str, Any] = {k: torch.stack([f[k] for f in frames]).unsqueeze(0)
                                 for k in frames[-1] if k not in ("task", "task_index")}
        task = frames[-1]["task"]
        batch["task"] = [task]
        tasks = self.adapter.features.tasks
        batch["task_index"] = torch.tensor([tasks.index(task) if task in tasks else 0])
        return batch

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
        self.config = HVDConfig.from_dict({**self.config.to_dict(), **changes},
                                          where="guidance settings")
        self._guidance_generator = None
        self._guidance_scorer = None
        return self

    def guidance_scorer(self):
        """The critic that scores candidates: guidance_critics' target Q, or this run's."""
        from hvd_adapters.guided import CriticScorer

        if self._guidance_scorer is None:
            cfg = self.config
            if cfg.guidance_critics is not None:
                scorer = CriticScorer.from_checkpoint(cfg.guidance_critics, cfg.device)
                dims = (scorer.q.encoder.state.mlp[0].in_features,
                        sum(len(d) for d in scorer.q.level_dims))
                spec = self.adapter.spec
                if dims[0] != spec.state_dim or dims[1] > spec.action_dim:
                    raise AdapterError(
                        f"guidance_critics {cfg.guidance_critics}: its critic reads a state of "
                        f"{dims[0]} dims and {dims[1]} action dims, this policy "
                        f"{spec.state_dim} and {spec.action_dim}; name critics trained on this "
                        "policy's dataset")
            elif self.q_target is not None:
                scorer = CriticScorer(self.q_target, self.normalizer, self.adapter.features.tasks,
                                      cfg.device)
            else:
                raise RuntimeError(
                    f"guidance_samples={cfg.guidance_samples} but this policy has no critics "
                    "(phase 1 has not run); train them first or set guidance_samples=1")
            self._guidance_scorer = scorer
        return self._guidance_scorer

    def _guided_actions(self, batch: dict[str, Any], obs: dict[str, Any]) -> torch.Tensor:
        """N candidates in one batched backbone call, the critic's pick: [n_action_steps, D]."""
        from hvd_adapters.guided import choose_chunk, compose, repeat_batch, seeded_rng

        cfg = self.config
        scorer = self.guidance_scorer()
        if self._guidance_generator is None:
            self._guidance_generator = torch.Generator().manual_seed(cfg.seed)
        critic_obs = scorer.env_observation(obs)  # a missing camera is named before sampling
        with seeded_rng(self._guidance_generator, cfg.device):
            chunks = self.adapter.sample_actions(repeat_batch(batch, cfg.guidance_samples))
        choice = choose_chunk(scorer.q, critic_obs,
                              scorer.actions_from(chunks.float(), self.normalizer),
                              cfg.guidance_rule, cfg.guidance_temperature, cfg.guidance_level,
                              self._guidance_generator)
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
        device = self.config.device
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

    # ---- persistence -------------------------------------------------------------------
    def save_checkpoint(self, run_dir: Path, phase: str, step: int, complete: bool = False,
                        training: engine.TrainingState | None = None) -> Path | None:
        """Write checkpoints/<phase>-<step>/ (atomically), then point `checkpoints/last` at it (a
        relative symlink) and prune to `keep_last`; only rank 0 writes (others return None).
        Returns the folder.

        `complete`: the phase has finished (for phase 1: the advantages are cached). `training`:
        the phase's optimiser and LR schedule, written to training_state/ so that the run resumes
        mid-phase (ignored once the phase is complete); None writes none."""
        if not is_main_process():
            return None
        checkpoints = Path(run_dir) / "checkpoints"
        name = f"{phase}-{step:06d}"
        where = {"phase": phase, "step": step, "complete": complete}
        path = ckpt.atomic_dir(checkpoints / name,
                               lambda directory: self._write(directory, where, training))
        ckpt.point_last(checkpoints, name)
        ckpt.prune(Path(run_dir), self.config.keep_last)
        return path

    def save_pretrained(self, directory: str | Path) -> Path:
        return ckpt.atomic_dir(Path(directory), self._write)

    def _write(self, directory: Path, where: dict | None = None,
               training: engine.TrainingState | None = None) -> None:
        self._write_files(directory, where, training)
        ckpt.write_checksums(directory)  # last: it covers every file written above

    def _write_files(self, directory: Path, where: dict | None = None,
                     training: engine.TrainingState | None = None) -> None:
        """pretrained_model/ (the adapter's folder: for a LeRobot-based backbone a LeRobot
        checkpoint, with LeRobot's processors carrying this run's statistics), algorithm/,
        training_state/ (the RNG; with `where`, the checkpoint's phase, step and completeness,
        state.json and `training`'s optimiser and schedule; None: a save_pretrained folder)."""
        self.adapter.save_pretrained(directory / PRETRAINED)
        ckpt.save_lerobot_processors(self.adapter, self.normalizer, directory / PRETRAINED)
        algo = directory / "algorithm"
        algo.mkdir()
        ckpt.write_json(algo / "hvd.json", {
            "format_version": CHECKPOINT_FORMAT,
            "adapter": self.adapter_name,
            "config": self.config.to_dict(),
            "hierarchy": self.hierarchy.to_dict(),
            "normalizer": self.normalizer.to_dict(),
            "weight_stats": self.weight_stats,
            "critic_stats": self.critic_stats,
            "has_critics": self.q is not None,
            "data_report": getattr(self, "data_report", None),
        })
        if self.q is not None:
            ckpt.save_tensors(algo / "q.safetensors", self.q.state_dict())
            ckpt.save_tensors(algo / "q_target.safetensors", self.q_target.state_dict())
            ckpt.save_tensors(algo / "v.safetensors", self.v.state_dict())
            if self.advantages is not None:
                # both level credits (objectives.level_credit): u_i = Q_i - V and the increments
                # Q_i - Q_{i-1}, whichever the run's weights read
                cached = {"advantages": self.advantages,
                          "increments": objectives.level_credit(self.advantages, "increment")}
                if self.values is not None:
                    cached["values"] = self.values
                ckpt.save_tensors(algo / "advantages.safetensors", cached)
        state_dir = directory / "training_state"
        state_dir.mkdir()
        ckpt.save_tensors(state_dir / "rng.safetensors", {
            "torch": torch.get_rng_state(), "generator": self.generator.get_state()})
        if where is None:
            return
        state = {"format_version": CHECKPOINT_FORMAT, **where, "optimizer": None,
                 "scheduler": None}
        if not where["complete"] and training is not None:
            meta, tensors = ckpt.optimizer_to_files(training.optimizer)
            ckpt.save_tensors(state_dir / "optimizer.safetensors", tensors)
            state["optimizer"], state["scheduler"] = meta, training.scheduler.state_dict()
        ckpt.write_json(state_dir / "state.json", state)

    @classmethod
    def from_pretrained(cls, directory: str | Path, expect_adapter: str | None = None,
                        verify: bool = True) -> HVDPolicy:
        """Load a run folder (its `last` checkpoint) or a checkpoint folder. Only JSON and
        safetensors are read, after checking every file against the checkpoint's checksums
        (`verify`). `expect_adapter`: refuse a checkpoint of another backbone."""
        directory = ckpt.resolve(Path(directory)) if verify else Path(directory)
        try:
            return cls._load(directory, expect_adapter)
        except ckpt.DamagedFileError as err:  # a checkpoint without checksums, damaged
            raise ckpt.DamagedFileError(f"{err}; {ckpt.damage_fix(directory)}") from err

    @classmethod
    def _load(cls, directory: Path, expect_adapter: str | None) -> HVDPolicy:
        meta = ckpt.read_json(directory / "algorithm" / "hvd.json")
        if meta.get("format_version") != CHECKPOINT_FORMAT:
            raise ckpt.CheckpointError(
                f"{directory / 'algorithm' / 'hvd.json'}: format_version "
                f"{meta.get('format_version')!r}, but this version of hvd-adapters reads format "
                f"{CHECKPOINT_FORMAT}; load it with the hvd-adapters version that wrote it")
        name = meta.get("adapter")
        if expect_adapter is not None and name != expect_adapter:
            raise ckpt.CheckpointError(
                f"{directory / 'algorithm' / 'hvd.json'}: adapter is {name!r}, not "
                f"{expect_adapter!r}; this checkpoint is from another backbone (use --policy "
                f"{name}, or another run folder)")
        try:
            adapter_cls = get_adapter_class(name)
        except AdapterError as err:
            raise ckpt.CheckpointError(
                f"{directory / 'algorithm' / 'hvd.json'}: adapter {name!r} is not installed "
                f"({err})") from err
        adapter = ckpt.load_adapter(adapter_cls, directory / PRETRAINED)
        policy = cls(adapter, HVDConfig.from_checkpoint(meta["config"], where=str(directory)))
        policy.hierarchy = ActionHierarchy.from_dict(meta["hierarchy"])
        policy.normalizer = Normalizer.from_dict(meta["normalizer"])
        policy.weight_stats = meta.get("weight_stats", {})
        policy.critic_stats = meta.get("critic_stats", {})
        if meta.get("data_report") is not None:
            policy.data_report = meta["data_report"]
        if meta["has_critics"]:
            algo = directory / "algorithm"
            ccfg = critic_config(policy.config.critic_preset, **policy.config.critic)
            features = adapter.features
            policy.q = HierarchicalQNetwork(features, policy.hierarchy, policy.config.chunk_size,
                                            ccfg)
            _load_state(policy.q, algo / "q.safetensors")
            policy.q_target = copy.deepcopy(policy.q).requires_grad_(False)
            _load_state(policy.q_target, algo / "q_target.safetensors")
            policy.v = ValueNetwork(features, ccfg)
            _load_state(policy.v, algo / "v.safetensors")
            if (algo / "advantages.safetensors").is_file():
                cached = ckpt.load_tensors(algo / "advantages.safetensors")
                policy.advantages, policy.values = cached["advantages"], cached.get("values")
        return policy

    @classmethod
    def resume(cls, run_dir: str | Path, expect_adapter: str | None = None
               ) -> tuple[HVDPolicy, dict]:
        """The policy and training state of a run folder's `checkpoints/last`, for
        `policy.fit(data, run_dir, resume=state)`: the run continues bit-identically.

        A damaged checkpoint (files that differ from its checksums.json, or cannot be read) is
        passed over for the newest intact one; `state["damaged"]` lists what was passed over,
        as (checkpoint, first problem), newest first."""
        run_dir = Path(run_dir)
        candidates = ckpt.checkpoints_newest_first(run_dir)
        if not candidates:
            raise ckpt.CheckpointError(
                f"{run_dir}/checkpoints/last is missing or names no checkpoint: nothing to "
                "resume (start the run without --resume, or pass the right --out)")
        damaged: list[tuple[str, str]] = []
        for checkpoint in candidates:
            try:
                policy, state = cls._resume_from(checkpoint, expect_adapter)
            except ckpt.DamagedCheckpointError as err:
                damaged.append((str(checkpoint), err.problems[0]))
                continue
            except ckpt.DamagedFileError as err:
                damaged.append((str(checkpoint), str(err)))
                continue
            state["damaged"] = damaged
            return policy, state
        raise ckpt.CheckpointError(
            f"{run_dir}: every checkpoint is damaged (newest: {damaged[0][0]}: {damaged[0][1]}); "
            "nothing intact to resume: restore the run folder from a copy, or start the run "
            "again in a new --out")

    @classmethod
    def _resume_from(cls, last: Path, expect_adapter: str | None) -> tuple[HVDPolicy, dict]:
        ckpt.verify_checksums(last)
        policy = cls.from_pretrained(last, expect_adapter=expect_adapter, verify=False)
        state_dir = last / "training_state"
        state = ckpt.read_json(state_dir / "state.json")
        if state.get("format_version") != CHECKPOINT_FORMAT:
            raise ckpt.CheckpointError(
                f"{state_dir / 'state.json'}: format_version {state.get('format_version')!r}; "
                f"this version resumes format {CHECKPOINT_FORMAT}")
        state["rng"] = ckpt.load_tensors(state_dir / "rng.safetensors")
        if state["optimizer"] is not None:
            state["optimizer_tensors"] = ckpt.load_tensors(state_dir / "optimizer.safetensors")
        state["checkpoint"] = str(last)
        return policy, state


def _holds_run(folder: Path) -> bool:
    """Whether `folder` holds a run's training output: a checkpoint or a log."""
    logs = folder / "logs"
    return bool(ckpt.checkpoints_newest_first(folder)) or (logs.is_dir() and any(logs.iterdir()))


def _load_state(module: torch.nn.Module, path: Path) -> None:
    try:
        module.load_state_dict(ckpt.load_tensors(path))
    except RuntimeError as err:
        raise ckpt.CheckpointError(
            f"{path} does not fit the network its config describes ({str(err)[:300]}); was "
            "it written by another version?") from err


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
