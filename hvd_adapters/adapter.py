"""The backbone adapter contract and its registry: the one seam between HVD and a policy.

HVD never looks inside a policy. An adapter gives the core its IL loss *unreduced*
(`per_element_loss`), its own inference (`sample_actions`), the parameters to train and a
safetensors + JSON save format. Built-in adapters (policies/dp, policies/wbvima, policies/pi0)
register through the same entry-point group as third-party plugins: `hvd_adapters.backbones`.

Batch convention (what the core hands an adapter; everything already normalised with the
statistics the core computed, see hvd_adapters/data/normalize.py):
- "observation.state": float [B, n_obs_steps, state_dim], oldest step first, the last is step h
- "observation.images.<camera>": float [B, n_obs_steps, 3, H, W] in [0, 1]
- "observation.point_cloud": float [B, n_obs_steps, N, 6] (xyz + rgb) when the dataset has one
- "task": list[str] of length B; "task_index": long [B]
- "action": float [B, horizon, action_dim], steps h + action_offset ... h + action_offset +
  horizon - 1 (padded past the episode end by repeating its last action)
- "action_is_pad": bool [B, horizon]
- "condition": float [B, features.condition_dim], only where the adapter was built with
  `features.condition_dim > 0` (advantage-conditioned extraction, hvd_adapters/extraction/
  conditioned.py): one advantage indicator per entry, +1 positive, -1 not positive, 0 dropped
  (the unconditional input of classifier-free guidance)
`sample_actions(obs)` gets the same keys without "action"/"action_is_pad" and returns the
normalised actions for steps h .. h + n_action_steps - 1: float [B, n_action_steps, action_dim].
A conditioned adapter gets "condition" at inference too (every entry +1: the policy of the
chunks its critic rated positive); `guided_sample_actions(obs, weight)` samples with
classifier-free guidance, v = (1 - w) v(condition 0) + w v(condition), w = 1 meaning none.
"""

from __future__ import annotations

import dataclasses
import json
from abc import ABC, abstractmethod
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, ClassVar

import torch
from safetensors.torch import load_file, save_file

ENTRY_POINT_GROUP = "hvd_adapters.backbones"
CONFIG_NAME = "config.json"
# hvd-adapters' own metadata of an adapter whose folder is a LeRobot checkpoint (whose
# config.json is LeRobot's): adapter name, spec, features, options
HVD_ADAPTER_NAME = "hvd_adapter.json"
WEIGHTS_NAME = "model.safetensors"


@dataclass
class DatasetFeatures:
    """What a dataset offers, as an adapter needs to know it to build itself."""

    action_dim: int
    state_dim: int
    image_shapes: dict[str, tuple[int, int, int]] = field(default_factory=dict)  # key -> C,H,W
    point_cloud_shape: tuple[int, int] | None = None  # N, 6
    tasks: list[str] = field(default_factory=list)
    fps: float = 10.0
    # conditioning inputs the core adds to every batch as "condition" (module docstring): the
    # advantage indicators of advantage-conditioned extraction; 0 for every other method
    condition_dim: int = 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> DatasetFeatures:
        data = dict(data)
        data["image_shapes"] = {k: tuple(v) for k, v in data.get("image_shapes", {}).items()}
        if data.get("point_cloud_shape") is not None:
            data["point_cloud_shape"] = tuple(data["point_cloud_shape"])
        return cls(**data)


@dataclass
class AdapterSpec:
    """What the core must feed an adapter and what it gets back (see the module docstring)."""

    action_dim: int
    state_dim: int
    horizon: int  # T: steps of the action window the loss is computed on
    n_action_steps: int  # actions `sample_actions` returns (executed before the next call)
    n_obs_steps: int = 1  # observation history length
    action_offset: int = 0  # first loss step relative to h (DP: 1 - n_obs_steps)
    image_keys: tuple[str, ...] = ()
    use_point_cloud: bool = False
    use_language: bool = False
    # per feature: "mean_std", "min_max" (to [-1, 1]) or "identity"
    normalization: dict[str, str] = field(
        default_factory=lambda: {"observation.state": "mean_std", "action": "min_max"}
    )

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["image_keys"] = list(self.image_keys)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> AdapterSpec:
        data = dict(data)
        data["image_keys"] = tuple(data.get("image_keys", ()))
        return cls(**data)


class AdapterError(ValueError):
    """An adapter that cannot be found, built or loaded as asked."""


class BackboneAdapter(torch.nn.Module, ABC):
    """Base class of every backbone adapter.

    Subclasses set `name`, implement the abstract methods and the classmethod
    `build(features, options)`; `options` is a JSON-able dict (the adapter's own config), saved
    with the weights so `from_pretrained` can rebuild the same network.
    """

    name: ClassVar[str] = ""
    # Whether the backbone decodes its action part by part, each part its own conditional
    # factor p(a_i | s, a_<i) with its own noise and loss (WB-VIMA), rather than one joint
    # denoiser over every dim (DP, pi0's action expert, most LeRobot policies). Per-part
    # weights (paper Eq. 8) weight one factor each only on such a policy; on a joint one each
    # dim would denoise a differently reweighted data set (docs/TRAINING.md, "Extraction").
    factorises_by_part: ClassVar[bool] = False
    # Whether the adapter reads "condition" when built with features.condition_dim > 0 (the
    # advantage indicators of method conditioned); the contract suite then checks it does
    accepts_condition: ClassVar[bool] = False
    # Where the exported policy reads the indicators, for `hvd-wrap export`'s note to a user
    # who deploys it outside hvd-adapters ("{dim}": their number); "" where it is not exported
    condition_deploy: ClassVar[str] = ""
    # Whether guided_sample_actions implements classifier-free guidance over "condition"
    supports_condition_guidance: ClassVar[bool] = False

    def __init__(self, spec: AdapterSpec, features: DatasetFeatures, options: dict[str, Any]):
        super().__init__()
        self.spec = spec
        self.features = features
        self.options = options

    # ---- construction -------------------------------------------------------------------
    @classmethod
    @abstractmethod
    def build(cls, features: DatasetFeatures,
              options: dict[str, Any] | None = None) -> BackboneAdapter:
        """A fresh (or, where options name a local checkpoint, loaded) backbone for a dataset."""

    # ---- the contract -------------------------------------------------------------------
    @abstractmethod
    def per_element_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        """The backbone's IL training loss, unreduced: float [B, horizon, action_dim]."""

    def loss_mask(self, batch: dict[str, Any]) -> torch.Tensor | None:
        """[B, horizon, action_dim], 1 where an element counts in the native loss; None: all do."""
        return None

    @abstractmethod
    def native_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        """The backbone's own scalar training loss, computed by the backbone's own code path.
        The contract suite checks that reducing `per_element_loss` with unit weights equals it."""

    @abstractmethod
    def sample_actions(self, obs: dict[str, Any]) -> torch.Tensor:
        """The backbone's own inference: float [B, n_action_steps, action_dim], normalised."""

    def guided_sample_actions(self, obs: dict[str, Any], weight: float) -> torch.Tensor:
        """`sample_actions` with classifier-free guidance over obs["condition"]: each
        denoising (or flow) step's prediction is (1 - weight) * pred(condition 0) + weight *
        pred(condition). weight 1 is the conditioned sample itself (no guidance)."""
        if weight == 1.0:
            return self.sample_actions(obs)
        raise AdapterError(
            f"the {self.name!r} policy has no classifier-free guidance (condition_guidance "
            f"{weight}); set condition_guidance=1 to sample with the indicators alone")

    def trainable_parameters(self) -> Iterable[torch.nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def default_optimizer(self) -> dict[str, Any]:
        """The backbone's usual optimiser settings (recipe defaults; the paper's tables)."""
        return {"lr": 1e-4, "betas": (0.9, 0.95), "eps": 1e-8, "weight_decay": 1e-4,
                "warmup_steps": 0, "min_lr": 0.0}

    def reset(self) -> None:
        """Forget any per-episode state before a rollout."""

    def lerobot_processors(self, dataset_stats: dict[str, dict[str, torch.Tensor]]):
        """LeRobot's (pre-processor, post-processor) pipelines for the LeRobot checkpoint that
        `save_pretrained` writes, normalising with `dataset_stats` (HVD's statistics in LeRobot's
        form, {feature: {mean, std, min, max}}); None for an adapter whose folder is no LeRobot
        checkpoint. The core saves them beside the policy."""
        return None

    # ---- persistence: safetensors + JSON ------------------------------------------------
    def save_pretrained(self, directory: str | Path) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        config = {
            "adapter": self.name,
            "format_version": 1,
            "spec": self.spec.to_dict(),
            "features": self.features.to_dict(),
            "options": self.options,
        }
        (directory / CONFIG_NAME).write_text(json.dumps(config, indent=2))
        state = {k: v.detach().contiguous() for k, v in self.state_dict().items()}
        save_file(_untie(state), str(directory / WEIGHTS_NAME))

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> BackboneAdapter:
        directory = Path(directory)
        config = read_adapter_config(directory)
        if cls.name and config["adapter"] != cls.name:
            raise AdapterError(
                f"{directory} holds a {config['adapter']!r} checkpoint, not {cls.name!r}; "
                f"load it with --policy {config['adapter']}"
            )
        if not cls.name:  # called on the base class: let the named adapter load itself
            return get_adapter_class(config["adapter"]).from_pretrained(directory)
        adapter_cls = cls
        features = DatasetFeatures.from_dict(config["features"])
        adapter = adapter_cls.build(features, config["options"])
        weights = directory / WEIGHTS_NAME
        state = load_file(str(weights))
        missing, unexpected = adapter.load_state_dict(state, strict=False)
        if unexpected or missing:
            raise AdapterError(
                f"{weights} does not fit the {adapter_cls.name!r} network its config describes "
                f"(missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}); "
                "was it written by another version?"
            )
        return adapter


def _untie(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """safetensors refuses tensors that share storage; clone the repeats."""
    seen: set[int] = set()
    out = {}
    for key, value in state.items():
        ptr = value.data_ptr()
        out[key] = value.clone() if ptr in seen and value.numel() else value
        seen.add(ptr)
    return out


def read_adapter_config(directory: Path) -> dict:
    """hvd-adapters' metadata of an adapter folder: hvd_adapter.json beside a LeRobot checkpoint,
    or config.json (backbones of their own format, and LeRobot-based ones saved before their
    folder was a LeRobot checkpoint)."""
    path = directory / HVD_ADAPTER_NAME
    if not path.is_file():
        path = directory / CONFIG_NAME
    if not path.is_file():
        raise AdapterError(f"{directory} is not an adapter checkpoint: {HVD_ADAPTER_NAME} and "
                           f"{CONFIG_NAME} are missing")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise AdapterError(f"{path} is not valid JSON ({err}); the checkpoint is damaged") from err
    for key in ("adapter", "spec", "features", "options"):
        if key not in config:
            raise AdapterError(f"{path} lacks {key!r}: not written by hvd-adapters")
    if config.get("format_version", 1) != 1:
        raise AdapterError(
            f"{path} has format_version {config['format_version']}; this hvd-adapters reads 1"
        )
    return config


def registered_adapters() -> dict[str, Any]:
    """name -> entry point, for every installed adapter (built-in or plug-in)."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def family_adapter_class(name: str) -> type[BackboneAdapter] | None:
    """`<family>:<argument>` (e.g. `lerobot:act`, `lerobot:/path/to/checkpoint`): the class that
    the entry point `<family>` of the group `hvd_adapters.families` binds to `<argument>` with its
    `bind` classmethod; None when `name` names no installed family."""
    family, sep, argument = name.partition(":")
    found = [ep for ep in entry_points(group="hvd_adapters.families") if ep.name == family]
    if not sep or not argument or not found:
        return None
    return found[0].load().bind(argument)


def get_adapter_class(name: str) -> type[BackboneAdapter]:
    known = registered_adapters()
    if name not in known and (bound := family_adapter_class(name)) is not None:
        return bound
    if name not in known:
        raise AdapterError(
            f"unknown policy {name!r}; registered adapters: {sorted(known) or 'none'} "
            f"(a plug-in registers under the entry-point group {ENTRY_POINT_GROUP!r})"
        )
    adapter_cls = known[name].load()
    if not (isinstance(adapter_cls, type) and issubclass(adapter_cls, BackboneAdapter)):
        raise AdapterError(f"entry point {name!r} does not name a BackboneAdapter subclass")
    return adapter_cls


def build_adapter(
    name: str, features: DatasetFeatures, options: dict[str, Any] | None = None
) -> BackboneAdapter:
    cls = get_adapter_class(name)
    try:
        return cls.build(features, options or {})
    except (AdapterError, ImportError, OSError):
        raise
    except (TypeError, ValueError, KeyError, AttributeError, AssertionError) as err:
        # LeRobot's config classes check the options (types, divisibility, ...) themselves
        given = {k: v for k, v in (options or {}).items()}
        raise AdapterError(
            f"the {name!r} policy refused its options (policy_options {given}): "
            f"{type(err).__name__}: {err}; fix the value it names (each key under a LeRobot "
            "config, e.g. policy_options.diffusion.<field>, must be a field of that config with "
            "its type)") from err


def example_batch(
    spec: AdapterSpec, features: DatasetFeatures, batch_size: int, seed: int = 0,
    with_actions: bool = True,
) -> dict[str, Any]:
    """A random batch in the adapter batch convention (for the contract suite and benchmarks)."""
    gen = torch.Generator().manual_seed(seed)
    b, n = batch_size, spec.n_obs_steps
    batch: dict[str, Any] = {
        "observation.state": torch.randn(b, n, spec.state_dim, generator=gen),
        "task_index": torch.zeros(b, dtype=torch.long),
        "task": [features.tasks[0] if features.tasks else ""] * b,
    }
    for key in spec.image_keys:
        c, h, w = features.image_shapes[key]
        batch[key] = torch.rand(b, n, c, h, w, generator=gen)
    if spec.use_point_cloud and features.point_cloud_shape is not None:
        batch["observation.point_cloud"] = torch.randn(
            b, n, *features.point_cloud_shape, generator=gen
        )
    if features.condition_dim:
        batch["condition"] = torch.randint(-1, 2, (b, features.condition_dim),
                                           generator=gen).float()
    if with_actions:
        batch["action"] = torch.rand(b, spec.horizon, spec.action_dim, generator=gen) * 2 - 1
        is_pad = torch.zeros(b, spec.horizon, dtype=torch.bool)
        is_pad[0, -2:] = True  # one sample whose window runs past its episode end
        batch["action_is_pad"] = is_pad
    return batch
