"""The generic LeRobot adapter: any LeRobot 0.6 policy, by type or from a local checkpoint.

    hvd-wrap --policy lerobot:act --dataset PATH            # a fresh ACT, LeRobot's defaults
    hvd-wrap --policy lerobot:/path/to/lerobot/checkpoint   # start from a LeRobot checkpoint
    hvd-wrap --policy act ...                               # the registered, proven ones

The policy is LeRobot's own: its config class (`lerobot.policies.factory.make_policy_config`),
its policy class (`get_policy_class`), its `forward`, `predict_action_chunk`, `get_optim_params`
and `save_pretrained`. Language prompts go through the text steps of LeRobot's own pre-processor
for that policy (`make_pre_post_processors`: the task-text steps and `TokenizerProcessorStep`);
its normalisation steps are left out because the HVD core normalises (adapter.py's docstring).

Two loss modes, reported as `adapter.loss_mode`:

- "element": the policy's class has an element-wise loss recorder (policies/lerobot_generic/
  recorders.py: ACT, Diffusion, pi0 and their subclasses) and HVD's per-level weights apply per
  action dim (Eq. 8).
- "sample": the policy offers only `forward(batch, reduction="none")`, a loss per sample
  (SmolVLA, pi0.5, ...). `per_element_loss` is that loss broadcast over [T, D], so the core's
  weighted mean gives each sample `l_b * mean_{t,d} W[b,t,d]`: **the dim-share-weighted mean of
  its level weights**, `sum_i (|D_i| / D) * w_i[b]`, times its loss (ignored dims count with
  weight 1, as everywhere in HVD). `native_loss` is `forward(batch, reduction="none").mean()`,
  which is what `lerobot-train` optimises under a `SampleWeighter` of ones; it equals the default
  `forward(batch)` whenever no step of the batch is padded (with padding, LeRobot's per-sample
  and batch reductions count padded steps differently, and the per-sample one is what a sample
  weighting trains).

A policy with neither is refused, naming the method it lacks.

Conditioning (advantage-conditioned extraction, `features.condition_dim` = C > 0): the batch's
"condition" [B, C] (+1 / -1 / 0 per entry, hvd_adapters/adapter.py) joins the state as C extra
dims after it: the policy's `observation.state` is declared with state_dim + C dims and
`_lerobot_batch` appends the indicators (broadcast over the observation steps) to the state the
core has already normalised, so every LeRobot policy that reads the state reads them. LeRobot's
saved processors normalise those C dims as the identity (`condition_stats`), so a LeRobot user
feeds `observation.state` = [the robot's raw state, the C indicators] (+1 each: the policy of the
chunks the critic rated positive). A checkpoint given by "path" must already have those C dims in
its state input. Classifier-free guidance is not offered (the base class's default).

Persistence: the adapter's folder is the LeRobot checkpoint itself (the policy's own
`save_pretrained`, LeRobot's processors with HVD's statistics, hvd_adapter.json beside them:
policies/lerobot_generic/checkpoint.py); folders saved before hold it in `lerobot/` and still load.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import inspect
import json
from pathlib import Path
from typing import Any, ClassVar

import torch
from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import (
    ComplementaryDataProcessorStep,
    PolicyProcessorPipeline,
    TokenizerProcessorStep,
)
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from hvd_adapters.adapter import (
    CONFIG_NAME,
    AdapterError,
    AdapterSpec,
    BackboneAdapter,
    DatasetFeatures,
    read_adapter_config,
)
from hvd_adapters.data.normalize import EPS as NORMALIZER_EPS
from hvd_policies.lerobot_generic.checkpoint import (
    default_processors,
    derived_env_state_width,
    empty_env_state_feature,
    save_lerobot_checkpoint,
)
from hvd_policies.lerobot_generic.config import (
    CONTRACT_FEATURES,
    CONTRACT_TYPES,
    LOSS_MODES,
    OPTION_KEYS,
    PRESET_TYPES,
    PRESETS,
    ZERO_WIDTH_ENV_STATE,
)
from hvd_policies.lerobot_generic.recorders import ELEMENT_LOSSES, element_loss_for

STATE = "observation.state"
ENV_STATE = "observation.environment_state"
HERE = "."  # the saved option path of a folder that is the LeRobot checkpoint itself
CONDITION = "condition"
NORMALIZATION = {"MEAN_STD": "mean_std", "MIN_MAX": "min_max", "IDENTITY": "identity"}


def has_per_sample_loss(policy_cls: type) -> bool:
    """Whether `policy_cls.forward` takes LeRobot's `reduction` argument ("none": per sample)."""
    return "reduction" in inspect.signature(policy_cls.forward).parameters


def resolve_loss_mode(policy_type: str, policy_cls: type, requested: str = "auto") -> str:
    if requested not in LOSS_MODES:
        raise AdapterError(f"lerobot: loss_mode {requested!r} is not one of {LOSS_MODES}")
    element = element_loss_for(policy_cls) is not None
    sample = has_per_sample_loss(policy_cls)
    if requested == "element" and not element:
        raise AdapterError(
            f"lerobot:{policy_type}: no element-wise loss is known for {policy_cls.__name__} "
            f"(known: {sorted(ELEMENT_LOSSES)}); use loss_mode=sample or auto"
        )
    if requested == "sample" and not sample:
        raise AdapterError(
            f"lerobot:{policy_type}: {policy_cls.__name__}.forward has no `reduction` argument, "
            "so it gives no per-sample loss; use loss_mode=element or auto"
        )
    if requested != "auto":
        return requested
    if element:
        return "element"
    if sample:
        return "sample"
    raise AdapterError(
        f"LeRobot policy {policy_type!r} ({policy_cls.__name__}) cannot be reweighted: it exposes "
        f"neither an element-wise loss (hvd-adapters knows how for {sorted(ELEMENT_LOSSES)}) nor "
        f"a per-sample one ({policy_cls.__name__}.forward lacks the `reduction` argument of "
        "LeRobot's `forward(batch, reduction=\"none\")`). Add an ElementLoss for it in "
        "policies/lerobot_generic/recorders.py, or write an adapter (docs/PLUGINS.md)"
    )


# ---- the adapter ------------------------------------------------------------------------------
class LeRobotAdapter(BackboneAdapter):
    """A LeRobot `PreTrainedPolicy` behind the adapter contract (see the module docstring).

    `LeRobotAdapter.bind("act")` (or a checkpoint folder) is the class `--policy lerobot:act`
    names; the unbound class takes the policy from the options "type" or "path".
    """

    name = "lerobot"
    accepts_condition = True  # as extra state dims (append_condition)
    condition_deploy = ("append {dim} ones (every indicator positive) to observation.state, after "
                        "the robot's state; the saved pre-processor passes them through")
    policy_type: ClassVar[str | None] = None  # bound by `bind`
    bound_path: ClassVar[str | None] = None
    _bound: ClassVar[dict[str, type[LeRobotAdapter]]] = {}

    def __init__(self, policy: PreTrainedPolicy, loss_mode: str, language: Any, spec: AdapterSpec,
                 features: DatasetFeatures, options: dict[str, Any]):
        super().__init__(spec, features, options)
        self.policy = policy
        self.loss_mode = loss_mode  # "element" | "sample"
        self._element = element_loss_for(type(policy)) if loss_mode == "element" else None
        width = derived_env_state_width(policy.config)  # (None: the state itself, as before)
        self._env_state_width = width if width is not None else spec.state_dim
        self._language = language  # LeRobot's text pre-processing steps, or None

    @classmethod
    def bind(cls, argument: str) -> type[LeRobotAdapter]:
        """The adapter class for `lerobot:<argument>`: a LeRobot policy type, or a local folder
        holding a LeRobot checkpoint (anything with a path separator, or an existing folder)."""
        if argument not in cls._bound:
            is_path = "/" in argument or Path(argument).is_dir()
            cls._bound[argument] = type(
                f"LeRobotAdapter[{argument}]", (LeRobotAdapter,),
                {"name": f"lerobot:{argument}", "__module__": __name__,
                 "policy_type": None if is_path else argument,
                 "bound_path": argument if is_path else None},
            )
        return cls._bound[argument]

    @classmethod
    def contract_arguments(cls) -> tuple[str, ...]:
        """The `lerobot:<type>` names the contract suite runs besides the registered adapters."""
        return CONTRACT_TYPES

    @classmethod
    def contract_features(cls) -> DatasetFeatures:
        default = DatasetFeatures(action_dim=21, state_dim=24,
                                  tasks=["insert the pen into the holder"])
        return CONTRACT_FEATURES.get(cls.policy_type or "", default)

    # ---- construction -------------------------------------------------------------------
    @classmethod
    def build(cls, features: DatasetFeatures, options: dict[str, Any] | None = None):
        """options: type, path, preset, config, image_keys, loss_mode (config.OPTION_KEYS)."""
        options = dict(options or {})
        unknown = sorted(set(options) - set(OPTION_KEYS))
        if unknown:
            raise AdapterError(f"unknown lerobot options {unknown}; allowed: {list(OPTION_KEYS)}")
        path = options.get("path") or cls.bound_path
        policy_type = options.get("type") or cls.policy_type
        overrides = dict(options.get("config") or {})
        image_keys = _image_keys(features, options.get("image_keys"))
        if path is not None:
            config = _read_checkpoint_config(Path(path), policy_type)
            policy_type = policy_type or config.type
            preset = None
        elif policy_type is None:
            raise AdapterError(
                "lerobot: name the policy, as --policy lerobot:<type> (e.g. lerobot:act) or "
                "lerobot:<a local LeRobot checkpoint folder>, or the option type / path"
            )
        else:
            preset = options.get("preset", "default")
            known_presets = PRESETS.get(policy_type, {"default": {}})
            if preset not in known_presets:
                raise AdapterError(
                    f"lerobot:{policy_type}: unknown preset {preset!r}; known: "
                    f"{sorted(known_presets)}"
                )
        lerobot_type = config.type if path is not None else PRESET_TYPES.get(
            (policy_type, preset), policy_type)
        _register_hvd_types(lerobot_type)
        try:
            policy_cls = get_policy_class(lerobot_type)
        except (ValueError, ImportError) as err:
            raise AdapterError(f"lerobot: cannot load the LeRobot policy {policy_type!r}: {err}") \
                from err
        loss_mode = resolve_loss_mode(policy_type, policy_cls, options.get("loss_mode", "auto"))

        if path is not None:
            config = _replace(config, {**overrides, "device": "cpu"}, policy_type)
            _check_checkpoint_fits(config, features, image_keys, path)
            policy = policy_cls.from_pretrained(str(path), config=config)
        else:
            fields = {**_preset_fields(policy_type, preset), **overrides}
            policy = _fresh_policy(lerobot_type, policy_cls, fields, features, image_keys)
        config = policy.config
        image_keys = tuple(k for k in config.image_features)
        delta = config.action_delta_indices
        if delta is None or list(delta) != list(range(delta[0], delta[0] + len(delta))):
            raise AdapterError(
                f"lerobot:{policy_type}: its action window ({delta}) is not a run of consecutive "
                "steps; hvd-adapters needs one"
            )
        language = _language_steps(config)
        spec = AdapterSpec(
            action_dim=features.action_dim,
            state_dim=features.state_dim,
            horizon=len(delta),
            n_action_steps=config.n_action_steps,
            n_obs_steps=config.n_obs_steps,
            action_offset=delta[0],
            image_keys=image_keys,
            use_language=language is not None,
            normalization={STATE: _normalization(config, "STATE"),
                           "action": _normalization(config, "ACTION")},
        )
        saved = {"type": policy_type, "path": str(path) if path is not None else None,
                 "preset": preset, "config": _jsonable(overrides), "image_keys": list(image_keys),
                 "loss_mode": loss_mode}
        return cls(policy, loss_mode, language, spec, features, saved)

    # ---- batches ------------------------------------------------------------------------
    def _lerobot_batch(self, batch: dict[str, Any]) -> dict[str, Any]:
        """Our convention ([B, n_obs, ...]) -> the policy's ([B, ...] when it sees one step)."""
        config = self.policy.config
        device = next(self.policy.parameters()).device

        def obs(x: torch.Tensor) -> torch.Tensor:
            return (x[:, -1] if config.n_obs_steps == 1 else x).to(device)

        state = append_condition(obs(batch[STATE]), batch, self.features.condition_dim)
        out: dict[str, Any] = {STATE: state, "task": list(batch["task"])}
        if config.env_state_feature is not None:  # built state-only: derived from the state
            out[ENV_STATE] = out[STATE][..., : self._env_state_width]
        for key in self.spec.image_keys:
            if key in batch:
                out[key] = obs(batch[key])
        if self._language is not None:
            if OBS_LANGUAGE_TOKENS in batch:
                out[OBS_LANGUAGE_TOKENS] = batch[OBS_LANGUAGE_TOKENS].to(device)
                out[OBS_LANGUAGE_ATTENTION_MASK] = batch[OBS_LANGUAGE_ATTENTION_MASK].to(device)
            else:
                text = self._language({STATE: out[STATE], "task": out["task"]})
                out[OBS_LANGUAGE_TOKENS] = text[OBS_LANGUAGE_TOKENS].to(device)
                out[OBS_LANGUAGE_ATTENTION_MASK] = text[OBS_LANGUAGE_ATTENTION_MASK].to(device)
        if "action" in batch:
            out["action"] = batch["action"].to(device)
            out["action_is_pad"] = batch["action_is_pad"].to(device)
        return out

    # ---- the contract -------------------------------------------------------------------
    def per_element_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        lerobot_batch = self._lerobot_batch(batch)
        if self.loss_mode == "element":
            return self._element.compute(self.policy, lerobot_batch)
        per_sample, _ = self.policy.forward(lerobot_batch, reduction="none")  # [B]
        return per_sample.view(-1, 1, 1).expand(-1, self.spec.horizon, self.spec.action_dim)

    def loss_mask(self, batch: dict[str, Any]) -> torch.Tensor | None:
        if self.loss_mode == "sample":
            return None
        return self._element.mask(self.policy, self._lerobot_batch(batch))

    def native_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        lerobot_batch = self._lerobot_batch(batch)
        if self.loss_mode == "sample":
            per_sample, _ = self.policy.forward(lerobot_batch, reduction="none")
            return per_sample.mean()
        loss, _ = self.policy.forward(lerobot_batch)
        return loss

    @torch.no_grad()
    def sample_actions(self, obs: dict[str, Any]) -> torch.Tensor:
        was_training = self.policy.training
        self.policy.reset()  # empty queues: LeRobot then uses the batch's own history
        try:
            actions = self.policy.predict_action_chunk(self._lerobot_batch(obs))
        finally:
            self.policy.train(was_training)  # predict_action_chunk switches to eval mode
        return actions[:, : self.spec.n_action_steps, : self.spec.action_dim]

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        params = []
        for item in self.policy.get_optim_params():
            params.extend(item["params"] if isinstance(item, dict) else [item])
        return [p for p in params if p.requires_grad]

    def default_optimizer(self) -> dict[str, Any]:
        """The policy's own optimiser and scheduler presets (LeRobot's `get_optimizer_preset`)."""
        opt = self.policy.config.get_optimizer_preset()
        out = {"lr": opt.lr, "betas": tuple(opt.betas), "eps": opt.eps,
               "weight_decay": opt.weight_decay, "warmup_steps": 0, "min_lr": 0.0}
        sched = self.policy.config.get_scheduler_preset()
        if sched is not None:
            out["warmup_steps"] = getattr(sched, "num_warmup_steps", 0)
            out["min_lr"] = getattr(sched, "decay_lr", 0.0)
        return out

    def reset(self) -> None:
        self.policy.reset()

    # ---- persistence: the folder is LeRobot's checkpoint, hvd_adapter.json beside it ----
    def save_pretrained(self, directory: str | Path) -> None:
        save_lerobot_checkpoint(self, self.policy, Path(directory),
                                options={**self.options, "path": HERE})

    def lerobot_processors(self, dataset_stats):
        stats = condition_stats(dataset_stats, self.features.condition_dim)
        return default_processors(self.policy.config, stats)

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> LeRobotAdapter:
        directory = Path(directory)
        config = read_adapter_config(directory)
        options = dict(config["options"])
        if cls.policy_type is not None and options.get("type") != cls.policy_type:
            held = options.get("type")
            what, flag = ((f"a LeRobot {held!r} policy", f"lerobot:{held}") if held
                          else (f"a {config['adapter']!r} checkpoint", str(config["adapter"])))
            raise AdapterError(
                f"{directory} holds {what}, not a LeRobot {cls.policy_type!r} policy; load it "
                f"with --policy {flag}"
            )
        saved_path = options.get("path")
        if saved_path is None or not (directory / saved_path / CONFIG_NAME).is_file():
            raise AdapterError(
                f"{directory} holds no LeRobot checkpoint (config.json): not a lerobot adapter "
                "checkpoint"
            )
        # the saved LeRobot config already holds the overrides; load it as it is
        adapter = cls.build(DatasetFeatures.from_dict(config["features"]),
                            {**options, "path": str(directory / saved_path), "config": {}})
        adapter.options = options
        return adapter


class ACTAdapter(LeRobotAdapter):
    """LeRobot's ACT (element mode), registered as `act`."""

    name = "act"
    policy_type = "act"


class SmolVLAAdapter(LeRobotAdapter):
    """LeRobot's SmolVLA (sample mode), registered as `lerobot_smolvla`."""

    name = "lerobot_smolvla"
    policy_type = "smolvla"


# ---- helpers of build -------------------------------------------------------------------------
def _image_keys(features: DatasetFeatures, chosen: list[str] | None) -> tuple[str, ...]:
    if chosen is None:
        return tuple(sorted(features.image_shapes))
    missing = [k for k in chosen if k not in features.image_shapes]
    if missing:
        raise AdapterError(
            f"lerobot: images {missing} are not in the dataset ({sorted(features.image_shapes)})"
        )
    return tuple(chosen)


def _preset_fields(policy_type: str, preset: str) -> dict[str, Any]:
    fields = dict(PRESETS.get(policy_type, {}).get(preset, {}))
    if policy_type == "smolvla" and preset == "tiny":
        if importlib.util.find_spec("num2words") is None:
            raise AdapterError(
                "lerobot:smolvla: SmolVLA's processor (transformers' SmolVLMProcessor) needs "
                "num2words; install LeRobot's smolvla extra: pip install 'lerobot[smolvla]'"
            )
        from hvd_policies.lerobot_generic.tiny_vlm import tiny_smolvlm_dir

        fields["vlm_model_name"] = str(tiny_smolvlm_dir())
    return fields


def _fresh_policy(policy_type: str, policy_cls: type, fields: dict[str, Any],
                  features: DatasetFeatures, image_keys: tuple[str, ...]) -> PreTrainedPolicy:
    """LeRobot's config class filled from the dataset; a policy that refuses to run on the state
    alone ("at least one image or the environment state", as ACT and DP say) gets an environment
    state derived from it (checkpoint.py's docstring): zero-width for the types of
    `ZERO_WIDTH_ENV_STATE`, the state itself otherwise."""
    state_width = features.state_dim + features.condition_dim  # the indicators join the state
    inputs = {STATE: PolicyFeature(FeatureType.STATE, (state_width,))}
    for key in image_keys:
        inputs[key] = PolicyFeature(FeatureType.VISUAL, tuple(features.image_shapes[key]))
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (features.action_dim,))}
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}

    def make(input_features):
        try:
            config = make_policy_config(policy_type, input_features=input_features,
                                        output_features=outputs, device="cpu", **fields)
        except (TypeError, ValueError) as err:
            raise AdapterError(
                f"lerobot:{policy_type}: invalid config fields ({err}); see the option 'config'"
            ) from err
        return policy_cls(config)

    try:
        return make(inputs)
    except ValueError as err:
        if "environment state" not in str(err) or image_keys:
            raise AdapterError(f"lerobot:{policy_type}: {err}") from err
        env = empty_env_state_feature() if policy_type in ZERO_WIDTH_ENV_STATE else \
            PolicyFeature(FeatureType.ENV, (state_width,))
        return make({**inputs, ENV_STATE: env})


def _read_checkpoint_config(path: Path, policy_type: str | None) -> PreTrainedConfig:
    if not (path / CONFIG_NAME).is_file():
        raise AdapterError(
            f"lerobot: {path} is not a LeRobot checkpoint folder ({CONFIG_NAME} is missing)"
        )
    saved_type = json.loads((path / CONFIG_NAME).read_text()).get("type")
    _register_hvd_types(saved_type)
    config = PreTrainedConfig.from_pretrained(str(path))
    if policy_type is not None and config.type != policy_type and not issubclass(
            get_policy_class(config.type), get_policy_class(policy_type)):
        raise AdapterError(f"lerobot: {path} holds a {config.type!r} policy, not {policy_type!r}")
    return config


def _register_hvd_types(policy_type: str | None) -> None:
    """LeRobot policy types that hvd-adapters registers itself (policies/pi0/model.py's sized
    pi0) are known to LeRobot once their module is imported."""
    if policy_type in set(PRESET_TYPES.values()):
        import hvd_policies.pi0.model  # noqa: F401  (registers the type with LeRobot)


def _replace(config: PreTrainedConfig, fields: dict[str, Any], policy_type: str):
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
    try:
        return dataclasses.replace(config, **fields)
    except (TypeError, ValueError) as err:
        raise AdapterError(f"lerobot:{policy_type}: invalid config fields ({err})") from err


def _check_checkpoint_fits(config: PreTrainedConfig, features: DatasetFeatures,
                           image_keys: tuple[str, ...], path: Path) -> None:
    state, action = config.robot_state_feature, config.action_feature
    width = features.state_dim + features.condition_dim
    if features.condition_dim and state is not None and \
            tuple(state.shape) == (features.state_dim,):
        raise AdapterError(
            f"lerobot: advantage conditioning feeds the policy {features.condition_dim} indicator "
            f"dims after the state (observation.state of {width} dims), but the checkpoint "
            f"{path} reads a state of {features.state_dim} dims with no room for them; "
            "conditioning needs a policy trained from scratch (--policy lerobot:<type>) or a "
            "checkpoint whose state input already holds the indicators (one an advantage-"
            "conditioned run saved)")
    problems = []
    if state is None or tuple(state.shape) != (width,):
        extra = f" + {features.condition_dim} condition dims" if features.condition_dim else ""
        problems.append(f"state {state.shape if state else None} vs the dataset's "
                        f"({features.state_dim},){extra}")
    if action is None or tuple(action.shape) != (features.action_dim,):
        problems.append(f"action {action.shape if action else None} vs the dataset's "
                        f"({features.action_dim},)")
    missing = sorted(set(config.image_features) - set(features.image_shapes))
    if missing:
        problems.append(f"cameras {missing} that the dataset lacks")
    if problems:
        raise AdapterError(f"lerobot: the checkpoint {path} does not fit the dataset: "
                           + "; ".join(problems))


def _normalization(config: PreTrainedConfig, feature: str) -> str:
    mode = config.normalization_mapping.get(feature)
    value = getattr(mode, "value", "IDENTITY" if mode is None else str(mode))
    if value not in NORMALIZATION:
        raise AdapterError(
            f"lerobot:{config.type}: {feature} normalisation {value!r} is not one hvd-adapters "
            f"does ({sorted(NORMALIZATION)}); set normalization_mapping in the option 'config'"
        )
    return NORMALIZATION[value]


def _language_steps(config: PreTrainedConfig) -> PolicyProcessorPipeline | None:
    """The task-text steps of LeRobot's own pre-processor for this policy (e.g. SmolVLA's
    newline step and its `TokenizerProcessorStep`); None for a policy that reads no language."""
    try:
        preprocessor, _ = make_pre_post_processors(config)
    except (OSError, ValueError, ImportError) as err:  # e.g. a tokenizer that only the hub has
        raise AdapterError(
            f"lerobot:{config.type}: cannot build LeRobot's pre-processor for it, whose text "
            f"steps tokenise the task ({err}); point the tokenizer's field (e.g. "
            "vlm_model_name, tokenizer_name) at a local folder with the option 'config'"
        ) from err
    steps = [s for s in preprocessor.steps
             if isinstance(s, (ComplementaryDataProcessorStep, TokenizerProcessorStep))]
    if not any(isinstance(s, TokenizerProcessorStep) for s in steps):
        return None
    return PolicyProcessorPipeline(steps=steps, name="hvd_language")


# ---- conditioning (the module docstring) --------------------------------------------------
def append_condition(state: torch.Tensor, batch: dict[str, Any],
                     condition_dim: int) -> torch.Tensor:
    """`state` ([B, S] or [B, n_obs, S], already normalised) with the batch's "condition"
    ([B, C]) appended as C more dims, broadcast over the observation steps; `state` itself
    where the adapter is not conditioned (condition_dim 0)."""
    if not condition_dim:
        return state
    if CONDITION not in batch:
        raise AdapterError(
            f"this policy was built advantage-conditioned (condition_dim {condition_dim}): every "
            f"batch and observation must carry {CONDITION!r}, float [B, {condition_dim}] of "
            "+1 / -1 / 0 indicators (+1 each to act as the positive policy)")
    condition = torch.as_tensor(batch[CONDITION]).to(device=state.device, dtype=state.dtype)
    if tuple(condition.shape) != (state.shape[0], condition_dim):
        raise AdapterError(
            f"{CONDITION!r} has shape {tuple(condition.shape)}; this policy takes "
            f"[B={state.shape[0]}, {condition_dim}]")
    if state.ndim == 3:
        condition = condition.unsqueeze(1).expand(-1, state.shape[1], -1)
    return torch.cat([state, condition], dim=-1)


# the statistics under which LeRobot's normalisers leave a value as it is: mean_std's
# (x - mean) / (std + eps) with hvd-adapters' eps (hvd_adapters/checkpoint.py sets it on the saved
# steps) divides by exactly 1 in float32; min_max's 2 (x - min) / (max - min) - 1 is x itself
_IDENTITY_STATS = {"mean": 0.0, "std": 1.0 - NORMALIZER_EPS, "min": -1.0, "max": 1.0}


def condition_stats(stats: dict[str, dict[str, torch.Tensor]],
                    condition_dim: int) -> dict[str, dict[str, torch.Tensor]]:
    """HVD's statistics (LeRobot's form) with the state's extended over the C condition dims
    by the identity (`_IDENTITY_STATS`), so LeRobot's processors pass the indicators as they
    come; `stats` itself where the adapter is not conditioned."""
    if not condition_dim or STATE not in stats:
        return stats
    state = {}
    for name, value in stats[STATE].items():
        value = torch.as_tensor(value)
        if name not in _IDENTITY_STATS or value.ndim != 1:
            state[name] = value  # no per-dim statistic HVD computes
            continue
        pad = torch.full((condition_dim,), _IDENTITY_STATS[name], dtype=value.dtype)
        state[name] = torch.cat([value, pad])
    return {**stats, STATE: state}


def _jsonable(fields: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in fields.items()}
