"""Critic-guided action selection at inference: the trained critic picks among the policy's own
samples (as IDQL does for its diffusion behaviour policy), whole-body or part by part.

At each replan the backbone draws N candidate chunks in ONE batched call (the observation batch
repeated N times), the frozen target critic `q_target` scores them in one call (the observation
encoded once), and the chunk executed is

- `guidance_level: whole`: the candidate of the highest Q_L (rule argmax), or one drawn with
  probability exp(A_L / T) / sum (rule softmax, T = guidance_temperature). A = Q - V(s) and
  V(s) is the same for every candidate, so this is softmax(Q_L / T): V is not evaluated.
- `guidance_level: hierarchical`: level by level in the hierarchy's order (base, torso, arms):
  the base part of the candidate with the highest Q_base; then, with that base fixed, the
  torso part of the candidate j whose composite (base*, torso_j) has the highest Q_torso; then
  the arms given both. Q_i reads levels <= i only (the critic's mask), so level i costs one
  critic call of N composites; L calls in all. Dims of no level (`ignored`) come with the
  candidate chosen at the last level.

The critic scores k = critic_chunk_size actions; the backbone returns n_action_steps. A shorter
candidate is padded to k by repeating its last action, the way training pads a chunk that runs
past its episode's end (data/windows.py); a longer one is cut to its first k (`fit_chunk`).
The critic sees what training fed it (BatchMaker.observation): the current frame's normalised
state, its task index, and the cameras / point cloud the critic reads.

Randomness comes from one torch.Generator seeded from the run's seed: the backbone's sampling
runs under the global RNG re-seeded from it and restored afterwards (`seeded_rng`), the softmax
draw uses it directly, so a guided policy loaded twice with the same seed acts the same.

`GuidedPolicy` does the same for a LeRobot policy written by `hvd-wrap export`.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.adapter import DatasetFeatures, read_adapter_config
from hvd_adapters.config import HVDConfig
from hvd_adapters.critics.build import build_critics
from hvd_adapters.critics.networks import HierarchicalQNetwork
from hvd_adapters.data.normalize import Normalizer
from hvd_adapters.hierarchy import ActionHierarchy

STATE = "observation.state"
POINT_CLOUD = "observation.point_cloud"


def fit_chunk(chunks: torch.Tensor, k: int) -> torch.Tensor:
    """[N, n, D] -> [N, k, D]: cut to the first k actions, or pad by repeating the last one
    (as training's chunks are padded past an episode's end)."""
    n = chunks.shape[1]
    if n >= k:
        return chunks[:, :k]
    return torch.cat([chunks, chunks[:, -1:].expand(-1, k - n, -1)], dim=1)


def draw(scores: torch.Tensor, rule: str, temperature: float,
         generator: torch.Generator) -> int:
    """Index of the chosen candidate: the first highest score (argmax), or a draw with
    probability softmax(scores / temperature) (softmax)."""
    if rule == "argmax":
        return int(torch.argmax(scores))
    probs = torch.softmax(scores.detach().double().cpu() / temperature, dim=0)
    return int(torch.multinomial(probs, 1, generator=generator))


@dataclass
class GuidedChoice:
    chunk: torch.Tensor  # [n, D]: the executed chunk (normalised, as the candidates)
    indices: list[int]  # the candidate chosen: one (whole) or one per level (hierarchical)
    q: torch.Tensor  # [N, L]: the candidates' Q values (hierarchical: each level's composites)


@torch.no_grad()
def choose_chunk(q: HierarchicalQNetwork, obs: dict[str, torch.Tensor], chunks: torch.Tensor,
                 rule: str = "argmax", temperature: float = 1.0, level: str = "whole",
                 generator: torch.Generator | None = None) -> GuidedChoice:
    """Score N candidate chunks [N, n, D] (normalised actions) of one observation (the critic's
    obs dict, batch 1) with `q` and choose one (see the module docstring)."""
    generator = generator if generator is not None else torch.Generator()
    tokens = q.encoder(obs)  # [1, n_obs_tokens, width]: shared by every candidate
    scored = fit_chunk(chunks, q.chunk_size)
    values = q.q_from_tokens(tokens, scored)  # [N, L]
    if level == "whole":
        i = draw(values[:, -1], rule, temperature, generator)
        return GuidedChoice(compose(chunks, [i], q.level_dims), [i], values)
    chosen_dims: list[int] = []
    indices: list[int] = []
    per_level = []
    composite = best = scored
    for li, dims in enumerate(q.level_dims):
        if li > 0:  # the levels chosen so far fixed, this level's part from each candidate
            composite = scored.clone()
            composite[:, :, chosen_dims] = best[:, chosen_dims]
            values = q.q_from_tokens(tokens, composite)
        per_level.append(values[:, li])
        j = draw(values[:, li], rule, temperature, generator)
        indices.append(j)
        best = composite[j]
        chosen_dims += dims
    return GuidedChoice(compose(chunks, indices, q.level_dims), indices,
                        torch.stack(per_level, dim=1))


def compose(chunks: torch.Tensor, indices: list[int], level_dims: list[list[int]]) -> torch.Tensor:
    """The executed chunk [n, D] of a choice: candidate indices[0] (whole), or each level's
    dims from its own chosen candidate and the ignored dims from the last one's."""
    if len(indices) == 1:
        return chunks[indices[0]]
    out = chunks[indices[-1]].clone()
    for j, dims in zip(indices, level_dims, strict=True):
        out[:, dims] = chunks[j][:, dims]
    return out


def repeat_batch(batch: dict[str, Any], n: int) -> dict[str, Any]:
    """A batch of one observation as n identical rows (tensors and lists along dim 0)."""
    out: dict[str, Any] = {}
    for key, value in batch.items():
        if isinstance(value, torch.Tensor) and value.ndim > 0:
            out[key] = value.expand(n * value.shape[0], *value.shape[1:]).contiguous() \
                if value.shape[0] == 1 else value.repeat(n, *([1] * (value.ndim - 1)))
        elif isinstance(value, list):
            out[key] = value * n
        else:
            out[key] = value
    return out


@contextlib.contextmanager
def seeded_rng(generator: torch.Generator, device: str | torch.device = "cpu"):
    """Run the block under the global torch RNG (which the backbones sample from) seeded from
    `generator`; the RNG state outside the block is restored."""
    seed = int(torch.randint(0, 2**62, (1,), generator=generator))
    dev = torch.device(device)
    cuda = [dev.index or 0] if dev.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):
        torch.default_generator.manual_seed(seed)
        if cuda:
            torch.cuda.manual_seed(seed)
        yield


class CriticScorer:
    """A frozen target critic with what scoring needs: its normaliser, task table, chunk size."""

    def __init__(self, q: HierarchicalQNetwork, normalizer: Normalizer, tasks: list[str],
                 device: str | torch.device = "cpu"):
        self.q = q.to(device).eval().requires_grad_(False)
        self.normalizer = normalizer
        self.tasks = list(tasks)
        self.device = torch.device(device)
        self.config: HVDConfig | None = None  # the critic's run settings (from_checkpoint)

    @property
    def image_keys(self) -> list[str]:
        return list(self.q.encoder.image_keys)

    @property
    def reads_point_cloud(self) -> bool:
        return self.q.encoder.point_cloud is not None

    def task_index(self, task: str | None) -> int:
        return self.tasks.index(task) if task in self.tasks else 0

    def env_observation(self, obs: dict[str, Any]) -> dict[str, torch.Tensor]:
        """The critic's obs dict (batch 1) from an environment observation: raw state [S],
        images HxWx3 uint8 (or CxHxW), point cloud [P, 6], "task" str."""
        missing = [k for k in (STATE, *self.image_keys,
                               *((POINT_CLOUD,) if self.reads_point_cloud else ())) if k not in obs]
        if missing:
            raise KeyError(f"the guidance critic reads {missing}, which the observation lacks "
                           f"(it has {sorted(obs)}); create the environment with the policy's "
                           "observation_requirements()")
        state = torch.as_tensor(np.asarray(obs[STATE]), dtype=torch.float32)
        out = {STATE: self.normalizer.normalize(STATE, state).unsqueeze(0),
               "task_index": torch.tensor([self.task_index(obs.get("task"))])}
        for key in self.image_keys:
            image = torch.as_tensor(np.asarray(obs[key]))
            if image.shape[-1] == 3:
                image = image.permute(2, 0, 1)
            out[key] = (image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
                        ).unsqueeze(0)
        if self.reads_point_cloud:
            out[POINT_CLOUD] = torch.as_tensor(np.asarray(obs[POINT_CLOUD]),
                                               dtype=torch.float32).unsqueeze(0)
        return {k: v.to(self.device) for k, v in out.items()}

    def actions_from(self, chunks: torch.Tensor, normalizer: Normalizer) -> torch.Tensor:
        """Chunks normalised with a policy's `normalizer` in this critic's action space."""
        if normalizer is self.normalizer or normalizer.to_dict() == self.normalizer.to_dict():
            return chunks
        raw = normalizer.unnormalize("action", chunks.float().cpu())
        return self.normalizer.normalize("action", raw).to(chunks.device)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu"
                        ) -> CriticScorer:
        """The target critic of a run folder, a checkpoint folder or an `hvd-wrap export`
        folder (its algorithm/ and the features hvd_export.json records)."""
        path = Path(path)
        if not path.is_dir():
            raise ckpt.CheckpointError(f"guidance critics {str(path)!r}: no such folder; name "
                                       "a run folder, checkpoint or export of a run with critics")
        if (path / ckpt.EXPORT_INFO).is_file():
            folder = ckpt.CheckpointFolder(path)
            info = ckpt.read_json(path / ckpt.EXPORT_INFO)
            if "features" not in info:
                raise ckpt.CheckpointError(
                    f"{path / ckpt.EXPORT_INFO} does not record the dataset features the "
                    "critic was built for (an export of an earlier version); pass the run "
                    f"folder {info.get('source_checkpoint', '')} as the critic folder instead")
            features = DatasetFeatures.from_dict(info["features"])
        else:
            folder = ckpt.CheckpointFolder(ckpt.resolve(path))
            features = DatasetFeatures.from_dict(read_adapter_config(folder.pretrained)["features"])
        meta = ckpt.read_json(folder.hvd_json)
        if not meta.get("has_critics"):
            raise ckpt.CheckpointError(
                f"{path} has no critics to guide with (method "
                f"{meta.get('config', {}).get('method')!r} trains none); name an HVD run "
                "trained on the same data")
        config = HVDConfig.from_checkpoint(meta["config"], where=str(folder.hvd_json))
        q = build_critics(config, features, ActionHierarchy.from_dict(meta["hierarchy"]),
                          value=False).q
        try:
            q.load_state_dict(ckpt.load_tensors(folder.q_target))
        except RuntimeError as err:
            raise ckpt.CheckpointError(f"{folder.q_target} does not fit the critic its config "
                                       f"describes ({str(err)[:200]})") from err
        scorer = cls(q, Normalizer.from_dict(meta["normalizer"]), features.tasks, device)
        scorer.config = config
        return scorer


class GuidedPolicy:
    """Critic-guided inference for a LeRobot policy written by `hvd-wrap export` (dp, pi0, any
    policy whose `select_action` draws its chunks through `predict_action_chunk`):

        policy = get_policy_class(cfg.type).from_pretrained(EXPORT / "pretrained_model")
        pre, post = make_pre_post_processors(cfg, pretrained_path=EXPORT / "pretrained_model")
        guided = GuidedPolicy(policy, EXPORT, samples=16)      # or a run folder as critic_dir
        action = post(guided.select_action(pre(obs)))

    `select_action` takes LeRobot's preprocessed batch (batch 1) and runs the policy's own
    `select_action` on it repeated N times; when the policy plans, the critic picks the chunk
    every row then executes. The settings default to those saved with the run. The critic's
    state is LeRobot's normalised one (the export's processors carry HVD's statistics); its
    action space is the policy's normalised one (to within LeRobot's min-max epsilon).
    """

    def __init__(self, policy, critic_dir: str | Path, samples: int | None = None,
                 rule: str | None = None, temperature: float | None = None,
                 level: str | None = None, seed: int | None = None):
        self.policy = policy
        device = next(policy.parameters()).device
        self.critic = CriticScorer.from_checkpoint(critic_dir, device)
        cfg = self.critic.config
        settings = {"guidance_samples": samples, "guidance_rule": rule,
                    "guidance_temperature": temperature, "guidance_level": level, "seed": seed}
        cfg = HVDConfig.from_dict({**cfg.to_dict(), **{k: v for k, v in settings.items()
                                                       if v is not None}}, where="GuidedPolicy")
        self.samples, self.rule, self.temperature, self.level = (
            cfg.guidance_samples, cfg.guidance_rule, cfg.guidance_temperature, cfg.guidance_level)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.last_choice: GuidedChoice | None = None
        self._plan = policy.predict_action_chunk
        policy.predict_action_chunk = self._guided_plan  # what the policy's select_action calls

    def reset(self) -> None:
        self.policy.reset()

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any]) -> torch.Tensor:
        if self.samples == 1:
            return self.policy.select_action(batch)
        return self.policy.select_action(repeat_batch(batch, self.samples))[:1]

    def _guided_plan(self, batch: dict[str, Any], **kwargs) -> torch.Tensor:
        if self.samples == 1:
            return self._plan(batch, **kwargs)
        with seeded_rng(self.generator, self.critic.device):
            chunks = self._plan(batch, **kwargs)  # [N, horizon, D]
        n = self.policy.config.n_action_steps
        reads = [STATE, *self.critic.image_keys,
                 *((POINT_CLOUD,) if self.critic.reads_point_cloud else ())]
        missing = [k for k in reads if k not in batch]
        if missing:
            raise KeyError(f"the guidance critic reads {missing}, which the batch lacks (it has "
                           f"{sorted(batch)}); put them in the observation you preprocess: "
                           "LeRobot's processors pass keys the policy does not read through")
        obs = {STATE: batch[STATE][:1].float(),
               "task_index": torch.tensor([self.critic.task_index(
                   (batch.get("task") or [None])[0])], device=self.critic.device)}
        for key in self.critic.image_keys:
            obs[key] = batch[key][:1].float()
        if self.critic.reads_point_cloud:
            # a key the policy does not read passes LeRobot's processors without a batch axis
            points = batch[POINT_CLOUD]
            obs[POINT_CLOUD] = (points if points.ndim == 3 else points.unsqueeze(0))[:1].float()
        self.last_choice = choose_chunk(self.critic.q, obs, chunks[:, :n].float(), self.rule,
                                        self.temperature, self.level, self.generator)
        chosen = chunks.clone()
        chosen[:, :n] = self.last_choice.chunk.to(chunks.dtype)
        return chosen

