"""The settings of an HVD run, typed, with the paper's defaults (Table 10).

One dataclass, HVDConfig: the algorithm's settings (cfg.critic_steps, cfg.weighting_settings(),
...) and the run's blocks in LeRobot's names (policy.{type,path,device}, dataset.root,
output_dir, save_freq, log_freq, wandb.enable). `hvd-wrap train` parses it as LeRobot's
`lerobot-train` parses its config (draccus), wrap_policy builds it, a run folder saves it in one
file (config.json) and every checkpoint in its hvd.json; a run folder or checkpoint written with
earlier names or the earlier flat layout reads back through saved_tree.

A recipe, `--set key=value` or `--key=value` fills them; every value is checked against its
field's type (typing.get_type_hints, not the annotation's text), every preset name against the
presets, and unknown keys are refused with the allowed ones, before any work starts.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.util
import math
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

from hvd_adapters.errors import ConfigError

# How HVD's AWR weights reach the policy (hvd_adapters/extraction/hvd.py): per part (Eq. 8), one
# whole-body weight per sample (Q_L - V), or "auto": per part where the backbone factorises its
# action by part (WB-VIMA), whole-body on a joint denoiser (DP, pi0, most LeRobot policies)
AwrWeights = Literal["auto", "per_part", "whole_body"]
# Advantage-conditioned extraction's indicators (hvd_adapters/extraction/conditioned.py): one
# per level from its own credit, or one from the whole-body credit (RECAP on this critic)
ConditionLevels = Literal["per_part", "flat"]
AdvantageNormalization = Literal["none", "std", "standardize"]
ADVANTAGE_NORMALIZATION = get_args(AdvantageNormalization)
WeightFunction = Literal["eq7", "exp", "filter"]
WEIGHT_FUNCTIONS = get_args(WeightFunction)
WeightNormalization = Literal["none", "mean"]
WEIGHT_NORMALIZATION = get_args(WeightNormalization)
# How advantages become weights (docs/ARCHITECTURE.md "The method, precisely", items 4-5). Each
# preset fills the weighting settings a run leaves at None; an explicit setting wins. "paper" is
# Eq. 6/7 exactly. "normalized" is what offline RL users expect from AWR: centred per-level
# standardised advantages, an exponential weight whose temperature is set per level to reach a
# target effective sample size, and weights scaled to mean 1 over the dataset, so beta keeps its
# meaning at any temperature; Q_i is compared with half V(s), half the dataset's mean value
# (state_value_share 0.5): with V(s) alone the advantages did not separate expert from rollout
# chunks on WB-Sim (benchmarks/weighting.py); and each level reads its own increment
# Q_i - Q_{i-1} (level_credit "increment"): at WB-Sim's branch states it keeps a base
# mistake out of the torso's and arms' credit, which Eq. 7's u_i gives to every level
# (docs/EVIDENCE_CREDIT.md, benchmarks/credit.py).
# "normalized" is the default: chosen on the weighting sweep's tuning seed (docs/EVIDENCE.md).
WEIGHTING_PRESETS: dict[str, dict] = {
    "paper": {"state_value_share": 1.0, "advantage_normalization": "none", "weight_function": "eq7",
              "weight_temperature": None, "target_ess": None, "weight_normalization": "none",
              "level_credit": "paper"},
    "normalized": {"state_value_share": 0.5, "advantage_normalization": "standardize",
                   "weight_function": "exp", "weight_temperature": None, "target_ess": 0.5,
                   "weight_normalization": "mean", "level_credit": "increment"},
}
Weighting = Literal["normalized", "paper"]  # the keys of WEIGHTING_PRESETS (a test holds them)
WEIGHTING_SETTINGS = tuple(WEIGHTING_PRESETS["paper"])
StatsFrom = Literal["expert", "all"]
STATS_FROM = get_args(StatsFrom)
GuidanceRule = Literal["argmax", "softmax"]  # critic-guided inference (hvd_adapters/guided.py)
GUIDANCE_RULES = get_args(GuidanceRule)
GuidanceLevel = Literal["whole", "hierarchical"]
GUIDANCE_LEVELS = get_args(GuidanceLevel)
LOGGERS = ("tensorboard", "wandb")
ShortEpisodes = Literal["skip", "refuse"]
# How phase 2 draws its samples: "weighted" (in proportion to each sample's Eq. 10 weight, the
# same objective in expectation: weights.sample_weights) or "uniform" (shuffled epochs,
# Eq. 10's weights in the loss)
PolicySampling = Literal["uniform", "weighted"]
# Which advantage each level's weight reads (objectives.level_credit): "paper" u_i = Q_i - V(s)
# (Eq. 7's input) or "increment" delta_i = Q_i - Q_{i-1}, Q_0 = V (the level's own share)
LevelAdvantage = Literal["paper", "increment"]


@dataclass
class PolicyConfig:
    type: str | None = None  # a registered adapter: dp, pi0, wbvima, lerobot:<type>, a plug-in
    path: str | None = None  # a pretrained checkpoint folder to start from (lerobot:*, pi0)
    device: str = "cpu"  # cpu | cuda | cuda:N | mps


@dataclass
class DatasetConfig:
    root: str | None = None  # a LeRobot v3 dataset folder, or wb50 / wb50-sim / toy
    expert_episodes: list[int] | None = None  # expert episode indices (no 'source' column)
    short_episodes: ShortEpisodes = "skip"  # episodes shorter than one chunk: skip | refuse


@dataclass
class WandBConfig:
    enable: bool = False  # log to Weights & Biases too (the same as loggers: [wandb])


# The options that hold a pretrained checkpoint to start from, by adapter family
# (policy.path, as LeRobot's --policy.path); other adapters train from scratch.
START_FROM_OPTION = {"lerobot": "path", "pi0": "checkpoint"}


@dataclass
class HVDConfig:
    """Every setting of a run: the algorithm's (the paper's defaults, Table 10), then the
    run's blocks in LeRobot's names (policy.{type,path,device}, dataset.root, output_dir,
    save_freq, log_freq, wandb.enable). `hvd-wrap train` parses it (draccus, as
    `lerobot-train`), wrap_policy builds it, every run folder saves it once (config.json)
    and every checkpoint in hvd.json."""

    # --- method: the policy extraction, one file of hvd_adapters/extraction/ each ---
    # hvd (AWR + BC, Eq. 8-10) | conditioned (advantage-conditioned BC) | il_expert (weights 1,
    # expert data only) | il_all (weights 1, all data) | pct_bc (weights 1 on the top
    # pct_bc_fraction of episodes by return, per task) | filtered_bc (critics, then weight 1
    # where a level's advantage is > 0, else 0)
    method: str = "hvd"
    # hvd: per_part (Eq. 8) | whole_body (one weight per sample from Q_L - V) | auto (per_part
    # where the policy factorises by part, e.g. wbvima; whole_body on a joint one, e.g. dp)
    awr_weights: AwrWeights = "auto"
    # conditioned: per_part (one indicator per level, from its credit) | flat (one, from Q_L - V)
    condition_levels: ConditionLevels = "per_part"
    # conditioned: the share of each task's chunks whose indicator is positive (RECAP: ~0.3)
    condition_positive_share: float = 0.3
    # conditioned: the probability that a sample's indicators are dropped together (RECAP: 0.3)
    condition_dropout: float = 0.3
    # conditioned: expert frames are positive on every indicator
    condition_expert_positive: bool = True
    # conditioned, at inference: classifier-free guidance weight w of
    # (1 - w) pred(no indicator) + w pred(all positive); 1: none (dp, wbvima, pi0 guide)
    condition_guidance: float = 1.0
    pct_bc_fraction: float = 0.25  # %BC: share of each task's episodes kept, best return first
    # a preset (r1_21dof, behavior_r1_23), "flat" (one level), {level: dims} or {levels: [...]}
    hierarchy: str | dict = "r1_21dof"
    level_order: list[str] | None = None  # a decomposition order of the levels (Table 15)
    critic_chunk_size: int = 20  # k: the actions of one critic chunk (paper: 20)
    gamma: float = 1.0  # discount (paper: 1)
    # temperature of Eq. 6 (and of Eq. 7 unless weight_temperature is set; paper: 1)
    alpha: float = 1.0
    beta: float = 1.0  # weight of L_BC in Eq. 10 (paper: 1)
    # weighted (the default) | uniform: phase 2 draws samples in proportion to their Eq. 10
    # weight, so a batch holds few samples the weights all but drop (IL baselines: the same as
    # uniform). Chosen on the tuning seed: Cup Upright at 16,000 steps, success 0.70 against
    # 0.40 (plentiful) and 0.27 against 0.00 (scarce); docs/EVIDENCE.md
    policy_sampling: PolicySampling = "weighted"
    reward_scale: float = 1.0  # rewards are multiplied by this before chunk returns (Eq. 4)
    # target = (1 - mc_return_mix) * Eq. 4's TD target + mc_return_mix * the observed return
    mc_return_mix: float = 0.0
    # clip of the weights; with weight_normalization mean, of a weight over its level's mean
    weight_clip: float = 100.0
    # --- weighting: a preset (WEIGHTING_PRESETS) and its settings; None takes the preset's ---
    weighting: Weighting = "normalized"  # normalized (the default) | paper (Eq. 7 exactly)
    # paper (u_i = Q_i - V, Eq. 7's input: a base mistake lowers every later level) | increment
    # (delta_i = Q_i - Q_{i-1}, Q_0 = V: each level only its own share; they sum to Q_L - V);
    # None: the preset's
    level_credit: LevelAdvantage | None = None
    # share of V(s) in what Q_i is compared with: 1 is Eq. 7's u_i = Q_i - V(s); below 1 the
    # rest is the dataset's mean value, so chunks from states that go well weigh more (as in
    # reward-weighted regression); 0: u_i = Q_i - mean V
    state_value_share: float | None = None  # share of V(s) in the baseline of u_i; None: preset's
    # none | std (u/std) | standardize ((u-mean)/std); None: the preset's
    advantage_normalization: AdvantageNormalization | None = None
    # eq7 | exp (AWR: exp(weight_temperature*u)) | filter (u > 0); None: the preset's
    weight_function: WeightFunction | None = None
    # temperature of the weights (Eq. 7's alpha for them); None: alpha (or target_ess)
    weight_temperature: float | None = None
    target_ess: float | None = None  # choose weight_temperature per level so ESS/N is this (0, 1]
    # none | mean (each level's weights to mean 1); None: the preset's
    weight_normalization: WeightNormalization | None = None
    target_ema_rate: float = 0.005  # EMA rate of the target Q copy
    stats_from: StatsFrom = "expert"  # normalisation statistics from the expert subset or all
    # train on these tasks (prompts or task indices); None: all tasks = one language-conditioned
    # critic and policy (multi-task, Table 3)
    tasks: list[int | str] | None = None  # task indices or prompts; None: every task
    # --- phase 1: critics ---
    critic_preset: str = "paper"  # the critics' size: paper (Table 10) | cpu | tiny
    critic: dict = field(default_factory=dict)  # overrides of the preset's CriticConfig fields
    critic_steps: int = 30_000  # phase 1 steps (paper: 30k)
    critic_batch_size: int = 32  # the global batch of phase 1
    critic_lr: float = 1e-4  # AdamW learning rate of the critics
    critic_weight_decay: float = 1e-4  # AdamW weight decay of the critics
    # share of each task's and source's episodes phase 1 leaves out, to measure the critic on
    # episodes it never saw (the run summary's critic diagnostics); 0: train on every episode
    critic_holdout: float = 0.1
    # --- phase 2: policy ---
    policy_options: dict = field(default_factory=dict)  # the adapter's own options (preset ...)
    policy_steps: int = 50_000  # phase 2 steps
    policy_batch_size: int = 32  # the global batch of phase 2
    policy_lr: float | None = None  # None: the adapter's default (the paper's table for it)
    policy_weight_decay: float | None = None  # None: the adapter's default
    policy_warmup_steps: int | None = None  # learning-rate warm-up; None: the adapter's default
    # the policy phase keeps an exponential moving average of the policy's weights, as
    # Diffusion Policy evaluates (optim.ParameterEMA: its decay warms up to this), and the run's
    # policy is that average; 0: off (the last step's weights)
    policy_ema_decay: float = 0.0
    # --- inference: critic-guided action selection (hvd_adapters/guided.py) ---
    guidance_samples: int = 1  # N candidate chunks scored by the critic per replan; 1: off
    guidance_rule: GuidanceRule = "argmax"  # argmax | softmax (draw with p ~ exp(A / temp))
    guidance_temperature: float = 1.0  # of the softmax rule
    guidance_level: GuidanceLevel = "whole"  # whole (Q_L of the chunk) | hierarchical (per level)
    guidance_critics: str | None = None  # another run's critics (an IL run trains none)
    # --- run ---
    seed: int = 0  # every random draw of the run (initialisation, batches, guidance)
    keep_last: int = 0  # keep only the newest N checkpoints (0: all); the newest intact one stays
    progress: bool = True  # a progress bar per phase
    loggers: list[str] = field(default_factory=list)  # tensorboard, wandb (CSV/JSONL always)
    # --- the run: the policy, its data, where and how it is saved (LeRobot's names) ---
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    output_dir: str | None = None  # the run folder; None: runs/<policy>-<method>-<time>
    save_freq: int = 0  # checkpoint every N steps; 0: only at the end of each phase
    log_freq: int = 50  # log the losses every N steps
    wandb: WandBConfig = field(default_factory=WandBConfig)

    def validate(self) -> HVDConfig:
        """Every setting's check, each in this one place (tests/test_settings_checks.py lists
        them, and the few values judged where what they name is read)."""
        _check_types(self)
        from hvd_adapters.extraction import method_names

        for name, allowed in (("method", method_names()),
                              ("weighting", tuple(WEIGHTING_PRESETS))):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} {getattr(self, name)!r} is not one of {allowed}")
        if not 0 < self.condition_positive_share < 1:
            raise ConfigError(f"condition_positive_share must be in (0, 1) (the share of each "
                              f"task's chunks marked positive; RECAP: 0.3), got "
                              f"{self.condition_positive_share}")
        if not 0 <= self.condition_dropout < 1:
            raise ConfigError(f"condition_dropout must be in [0, 1) (RECAP: 0.3), got "
                              f"{self.condition_dropout}")
        if not (math.isfinite(self.condition_guidance) and self.condition_guidance >= 0):
            raise ConfigError(f"condition_guidance must be >= 0 (1: no guidance), got "
                              f"{self.condition_guidance}")
        if self.state_value_share is not None and not 0 <= self.state_value_share <= 1:
            raise ConfigError(f"state_value_share must be in [0, 1], got {self.state_value_share}")
        if self.weight_temperature is not None and self.weight_temperature <= 0:
            raise ConfigError(f"weight_temperature must be > 0, got {self.weight_temperature}")
        if self.target_ess is not None and not 0 < self.target_ess <= 1:
            raise ConfigError(f"target_ess must be in (0, 1] (a share of the dataset), got "
                              f"{self.target_ess}")
        if not 0 < self.pct_bc_fraction <= 1:
            raise ConfigError(f"pct_bc_fraction must be in (0, 1], got {self.pct_bc_fraction}")
        if not 0 <= self.critic_holdout <= 0.5:
            raise ConfigError(f"critic_holdout must be in [0, 0.5] (a share of the episodes "
                              f"left out of phase 1; 0 keeps them all), got {self.critic_holdout}")
        if not 0 <= self.mc_return_mix <= 1:
            raise ConfigError(f"mc_return_mix must be in [0, 1], got {self.mc_return_mix}")
        if self.reward_scale <= 0:
            raise ConfigError(f"reward_scale must be > 0, got {self.reward_scale}")
        if self.weight_clip <= 0:
            raise ConfigError(f"weight_clip must be > 0, got {self.weight_clip}")
        for name in ("critic_chunk_size", "critic_batch_size", "policy_batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("critic_steps", "policy_steps", "save_freq"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        self._validate_optimisation()
        check_critic_settings(self.critic_preset, self.critic)
        check_hierarchy_setting(self.hierarchy, self.level_order)
        _check_device(self.policy.device)
        self._validate_run_blocks()
        if self.keep_last < 0:
            raise ConfigError(f"keep_last must be >= 0 (0 keeps every checkpoint), got "
                              f"{self.keep_last}")
        unknown_loggers = set(self.loggers) - set(LOGGERS)
        if unknown_loggers:
            raise ConfigError(f"loggers {sorted(unknown_loggers)} unknown; allowed: {LOGGERS}")
        for name in self.loggers:
            if importlib.util.find_spec(name) is None:
                raise ConfigError(
                    f"loggers: {name!r} was asked for but is not installed; "
                    f"`.venv/bin/pip install {name}` or drop it (CSV/JSONL logs are always written)"
                )
        self._validate_guidance()
        if self.alpha <= 0:
            raise ConfigError(f"alpha must be > 0, got {self.alpha}")
        if not 0 < self.target_ema_rate <= 1:
            raise ConfigError(f"target_ema_rate must be in (0, 1], got {self.target_ema_rate}")
        if not 0 < self.gamma <= 1:
            raise ConfigError(f"gamma must be in (0, 1], got {self.gamma}")
        return self

    def _validate_optimisation(self) -> None:
        """The optimisers' settings, checked here rather than when a phase builds its optimiser
        (after phase 1 for the policy's: a half-written run)."""
        for name in ("critic_lr", "policy_lr"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a learning rate > 0 (e.g. 1e-4), got {value}")
        for name in ("critic_weight_decay", "policy_weight_decay"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be >= 0 (0: no weight decay), got {value}")
        if not 0 <= self.policy_ema_decay < 1:
            raise ConfigError(f"policy_ema_decay must be in [0, 1) (0: off; Diffusion Policy "
                              f"uses 0.9999), got {self.policy_ema_decay}")
        if self.policy_warmup_steps is not None and self.policy_warmup_steps < 0:
            raise ConfigError(f"policy_warmup_steps must be >= 0 (0: no warm-up), got "
                              f"{self.policy_warmup_steps}")
        if self.log_freq < 1:
            raise ConfigError(f"log_freq must be >= 1 (log the losses every N steps), got "
                              f"{self.log_freq}")

    def _validate_run_blocks(self) -> None:
        if any(e < 0 for e in self.dataset.expert_episodes or ()):
            raise ConfigError(f"dataset.expert_episodes must be episode indices >= 0, got "
                              f"{self.dataset.expert_episodes}")
        if self.policy.path is not None:
            option = START_FROM_OPTION.get((self.policy.type or "").split(":")[0])
            if option is None:
                raise ConfigError(
                    f"policy.path: the {self.policy.type!r} policy does not start from a "
                    f"checkpoint; policy.path is read by {sorted(START_FROM_OPTION)} "
                    "(e.g. --policy lerobot --policy.path=FOLDER), or drop it")
            if self.policy_options.get(option) not in (None, self.policy.path):
                raise ConfigError(f"policy.path {self.policy.path!r} and policy_options."
                                  f"{option} {self.policy_options[option]!r} differ; give one")

    def adapter_options(self) -> dict:
        """The options the adapter is built with: policy_options, with policy.path as the
        option that names the checkpoint to start from (START_FROM_OPTION)."""
        options = dict(self.policy_options)
        if self.policy.path is not None:
            options[START_FROM_OPTION[(self.policy.type or "").split(":")[0]]] = self.policy.path
        return options

    def logger_names(self) -> list[str]:
        """The loggers beside CSV/JSONL: `loggers`, and wandb where wandb.enable asks for it."""
        return [*self.loggers, *(["wandb"] if self.wandb.enable
                                 and "wandb" not in self.loggers else [])]

    def _validate_guidance(self) -> None:
        if self.guidance_samples < 1:
            raise ConfigError(f"guidance_samples must be >= 1 (1: the backbone's own "
                              f"inference), got {self.guidance_samples}")
        if not self.guidance_temperature > 0:
            raise ConfigError(f"guidance_temperature must be > 0, got "
                              f"{self.guidance_temperature}")
        from hvd_adapters.extraction import method_names, trains_critics

        if (self.guidance_samples > 1 and not trains_critics(self.method)
                and self.guidance_critics is None):
            with_critics = [m for m in method_names() if trains_critics(m)]
            raise ConfigError(
                f"guidance_samples={self.guidance_samples} needs critics to score the "
                f"candidates, but method {self.method!r} trains none; guide a run of method "
                f"{' or '.join(with_critics)}, name the critics of one trained on the same "
                "data with guidance_critics=RUN (eval: --guidance-critics RUN), or set "
                "guidance_samples=1")

    def reweighted(self, **changes: Any) -> HVDConfig:
        """A copy whose weighting settings are all reset to their preset's (None), then
        `changes` applied (a weighting, method or any other field): what another weighting
        would make of the same critics (benchmarks/credit.py, benchmarks/weighting.py)."""
        return dataclasses.replace(self, **{**dict.fromkeys(WEIGHTING_SETTINGS),
                                            **changes}).validate()

    def weighting_settings(self) -> dict:
        """The weighting settings this run uses: its extraction method's (a method may have
        its own weighting, as filtered_bc: ExtractionMethod.weighting_settings), by default
        `preset_weighting_settings`."""
        from hvd_adapters.extraction import get_method

        return get_method(self.method).weighting_settings(self)

    def preset_weighting_settings(self) -> dict:
        """The weighting preset's settings, overridden by the explicit ones."""
        preset = WEIGHTING_PRESETS[self.weighting]
        out = {k: (getattr(self, k) if getattr(self, k) is not None else v)
               for k, v in preset.items()}
        if out["weight_temperature"] is not None:
            out["target_ess"] = None  # an explicit temperature wins over the automatic one
        return out

    def to_dict(self) -> dict:
        """The settings as a tree, nested as parsed (a run's config.json, hvd.json's
        "config")."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping, where: str = "settings",
                  shown: Mapping[str, str] | None = None,
                  also_allowed: tuple[str, ...] = ()) -> HVDConfig:
        """From a recipe's / --set's / config.json's tree; the short forms `policy: NAME` and
        `dataset: NAME` are read as policy.type and dataset.root. `shown`: {nested name: the
        name the user wrote}, for messages; `also_allowed`: keys the caller reads itself,
        offered as the close match of a misspelt key. Every mistyped value and every unknown
        key is reported in one message, the mistyped values first."""
        data, names = normalize_settings(data, where)
        values = typed_fields(cls, data, where, also_allowed, shown={**names, **(shown or {})})
        for name, block in (("policy", PolicyConfig), ("dataset", DatasetConfig),
                            ("wandb", WandBConfig)):
            values[name] = block(**values.get(name, {}))
        return cls(**values).validate()

    @classmethod
    def from_checkpoint(cls, data: Mapping, where: str) -> HVDConfig:
        """A run's saved settings (config.json, hvd.json's "config"), under their present
        names and layout (saved_tree: a run folder written with the flat layout loads too).
        One saved before the level credit was a setting weighted each level by
        u_i = Q_i - V: it is read back as level_credit "paper"; one saved before awr_weights
        was a setting weighted every backbone per part: it is read back as awr_weights
        "per_part"; so its phase 2 goes on with the weights it began."""
        data = saved_tree(data)
        if "level_credit" not in data:
            data = {**data, "level_credit": "paper"}
        if "awr_weights" not in data:
            data = {**data, "awr_weights": "per_part"}
        return cls.from_dict(data, where)

    @classmethod
    def for_wrap_policy(cls, hierarchy: Any, critic: str | Mapping | None,
                        settings: Mapping) -> HVDConfig:
        """wrap_policy's arguments: `critic` a critic preset name, or a mapping of CriticConfig
        overrides (optionally with its "preset"), never both that and critic_preset/critic."""
        settings = dict(settings)
        if hasattr(hierarchy, "to_dict"):  # an ActionHierarchy
            hierarchy = hierarchy.to_dict()
        if critic is not None:
            if "critic_preset" in settings:
                raise ConfigError("wrap_policy: give the critic preset once, as critic='cpu' "
                                  "or critic_preset='cpu', not both")
            if isinstance(critic, str):
                settings["critic_preset"] = critic
            elif isinstance(critic, Mapping):
                overrides = dict(critic)
                if "preset" in overrides:
                    settings["critic_preset"] = overrides.pop("preset")
                settings["critic"] = overrides
            else:
                raise ConfigError(f"wrap_policy: critic must be a critic preset name "
                                  f"({critic_preset_names()}) or a mapping of CriticConfig "
                                  f"overrides, got {critic!r}")
        return cls.from_dict({"hierarchy": hierarchy, **settings}, where="wrap_policy")


# Settings a run folder written before their present names holds under their earlier ones
# (config.json, hvd.json's "config"): read back under the present name, so an existing run
# resumes, loads and exports. A recipe or --set with an earlier name is refused, pointing to the
# present one (_unknown_text).
RENAMED = {"chunk_size": "critic_chunk_size", "value_baseline": "state_value_share",
           "w_max": "weight_clip", "mc_mix": "mc_return_mix", "tau": "target_ema_rate",
           "weight_alpha": "weight_temperature", "level_advantage": "level_credit",
           "log_every": "log_freq", "save_every": "save_freq",
           "warmup_steps": "policy_warmup_steps"}


def saved_tree(data: Mapping) -> dict:
    """A saved config (a run folder's config.json, hvd.json's "config") as HVDConfig's tree:
    earlier names under their present ones (RENAMED), and the earlier flat layout (the device,
    expert episodes and short-episode rule beside the algorithm's fields; policy and dataset
    as names) nested as HVDConfig holds them. The keys of the earlier run folders' second file
    (train_config.json) are HVDConfig's own."""
    out = {RENAMED.get(k, k): (dict(v) if isinstance(v, Mapping) else v) for k, v in data.items()}
    for key, inner in (("policy", "type"), ("dataset", "root")):
        if not isinstance(out.get(key), Mapping):
            out[key] = {inner: out[key]} if key in out else {}
    if "device" in out:
        out["policy"].setdefault("device", out.pop("device"))
    for key in ("expert_episodes", "short_episodes"):
        if key in out:
            value = out.pop(key)
            if value is not None:
                out["dataset"].setdefault(key, value)
    experts = out["dataset"].get("expert_episodes")
    if isinstance(experts, str):  # the flat layout wrote the flag as typed: "0,3,7"
        out["dataset"]["expert_episodes"] = [int(x) for x in experts.split(",") if x]
    return out


def normalize_settings(data: Mapping, where: str) -> tuple[dict, dict]:
    """The settings tree with `policy: NAME` -> policy.type and `dataset: NAME` ->
    dataset.root; and {nested name: the name the user wrote} for messages."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: the settings must be a mapping, got {data!r}")
    out, shown = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in data.items()}, {}
    for key, inner in (("policy", "type"), ("dataset", "root")):
        if isinstance(out.get(key), str):
            out[key] = {inner: out[key]}
            shown[f"{key}.{inner}"] = key
    if isinstance(out.get("loggers"), str):  # loggers=tensorboard: one logger
        out["loggers"] = [out["loggers"]]
    return out, shown


def typed_fields(cls: type, data: Mapping, where: str, also_allowed: tuple[str, ...] = (),
                 shown: Mapping[str, str] | None = None) -> dict:
    """{field: value} of the dataclass `cls` from `data`, each value checked against its
    field's type (ints are accepted for floats; nested dataclasses are checked field by field
    and returned as dicts). All problems are raised as one ConfigError, the mistyped values
    first, then the unknown keys with their close matches."""
    problems: list[str] = []
    values = _typed_fields(cls, data, "", problems, also_allowed, shown or {})
    if problems:
        raise ConfigError(f"{where}: " + "; ".join(problems))
    return values


def _typed_fields(cls: type, data: Mapping, prefix: str, problems: list[str],
                  also_allowed: tuple[str, ...], shown: Mapping[str, str]) -> dict:
    hints = get_type_hints(cls)
    values = {}
    for key, value in data.items():
        if key not in hints:
            continue
        dotted = prefix + key
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            if isinstance(value, Mapping):
                values[key] = _typed_fields(hint, value, dotted + ".", problems, (), shown)
            else:
                names = [f.name for f in dataclasses.fields(hint)]
                problems.append(f"{shown.get(dotted, dotted)} must be a mapping of {names}, "
                                f"got {value!r}")
            continue
        try:
            values[key] = _typed(value, hint)
        except _Mismatch:
            problems.append(_mismatch_text(shown.get(dotted, dotted), value, hint))
    unknown = sorted(str(k) for k in data if k not in hints)
    if unknown:
        names = sorted(set(hints) | set(also_allowed))
        problems.append(_unknown_text(prefix.rstrip("."), unknown, names))
    return values


def _unknown_text(block: str, unknown: list[str], names: list[str]) -> str:
    close = {k: ([RENAMED[k]] if RENAMED.get(k) in names
                 else difflib.get_close_matches(k, names, n=1, cutoff=0.8)) for k in unknown}
    hints_text = ", ".join(f"{k!r} -> {m[0]!r}" for k, m in close.items() if m)
    return ((f"{block}: " if block else "") + f"unknown setting(s) {unknown}"
            + (f" (did you mean: {hints_text}?)" if hints_text else "") + f"; allowed: {names}")


class _Mismatch(Exception):
    """A value that does not fit a type."""


def _typed(value: Any, hint: Any) -> Any:
    """`value` as the type `hint` names (an int for a float becomes a float), or _Mismatch."""
    if hint is Any:
        return value
    if hint is type(None):
        if value is None:
            return None
        raise _Mismatch
    origin, args = get_origin(hint), get_args(hint)
    if origin in (Union, types.UnionType):
        for arg in args:
            try:
                return _typed(value, arg)
            except _Mismatch:
                pass
        raise _Mismatch
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in args):
            return value
        raise _Mismatch
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise _Mismatch
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _Mismatch
    if hint in (list, tuple) or origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise _Mismatch
        if not args:
            return list(value)
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            if len(args) != len(value):
                raise _Mismatch
            return [_typed(v, a) for v, a in zip(value, args, strict=True)]
        return [_typed(v, args[0]) for v in value]
    if hint is dict or origin is dict:
        if not isinstance(value, Mapping):
            raise _Mismatch
        if not args:
            return dict(value)
        return {_typed(k, args[0]): _typed(v, args[1]) for k, v in value.items()}
    if isinstance(hint, type) and isinstance(value, hint):
        return value
    raise _Mismatch


def type_text(hint: Any) -> str:
    """How a type is written in messages and in --help: int, float | None, list[str], ..."""
    if hint is type(None):
        return "None"
    if hint is Any:
        return "any"
    origin, args = get_origin(hint), get_args(hint)
    if origin in (Union, types.UnionType):
        return " | ".join(type_text(a) for a in args)
    if origin is Literal:
        return "{" + ",".join(str(a) for a in args) + "}"
    if origin in (list, tuple, dict) and args:
        inner = ", ".join("..." if a is Ellipsis else type_text(a) for a in args)
        return f"{origin.__name__}[{inner}]"
    return getattr(hint, "__name__", str(hint))


def _literal_choices(hint: Any) -> tuple | None:
    if get_origin(hint) is Literal:
        return get_args(hint)
    if get_origin(hint) in (Union, types.UnionType):
        for arg in get_args(hint):
            if get_origin(arg) is Literal:
                return get_args(arg)
    return None


def _mismatch_text(key: str, value: Any, hint: Any) -> str:
    choices = _literal_choices(hint)
    if choices is not None and isinstance(value, str):
        return f"{key} {value!r} is not one of {choices}"
    return f"{key} must be {type_text(hint)}, got {value!r} ({type(value).__name__})"


def _check_types(config: Any, prefix: str = "") -> None:
    """Every field of a constructed (nested) config fits its type: a config built in code
    (HVDConfig(level_order="arms")) is held to the same types as a parsed one."""
    problems = []
    for f, hint in ((f, get_type_hints(type(config))[f.name]) for f in dataclasses.fields(config)):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(hint) and dataclasses.is_dataclass(value):
            _check_types(value, f"{prefix}{f.name}.")
            continue
        try:
            _typed(value, hint)
        except _Mismatch:
            problems.append(_mismatch_text(prefix + f.name, value, hint))
    if problems:
        raise ConfigError("; ".join(problems))


# ---- presets: critics, hierarchies ---------------------------------------------------------
def critic_preset_names() -> list[str]:
    from hvd_adapters.critics.networks import CRITIC_PRESETS  # (imports torch)

    return sorted(CRITIC_PRESETS)


def check_critic_settings(preset: object, overrides: object) -> None:
    """critic_preset names a preset; `critic` holds CriticConfig fields, each of its type
    (ints >= 1, floats >= 0): checked before a run writes anything."""
    from hvd_adapters.critics.networks import CRITIC_PRESETS, CriticConfig

    if not isinstance(preset, str) or preset not in CRITIC_PRESETS:
        raise ConfigError(f"critic_preset {preset!r} is unknown; known: {sorted(CRITIC_PRESETS)}")
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"critic must be dict, got {overrides!r} "
                          f"({type(overrides).__name__}): a mapping of CriticConfig fields")
    hints = get_type_hints(CriticConfig)
    unknown = sorted(str(k) for k in overrides if k not in hints)
    if unknown:
        raise ConfigError(_unknown_text("critic", unknown, sorted(hints)))
    for key, value in overrides.items():
        hint = hints[key]
        least = {int: 1, float: 0}.get(hint)  # sizes are >= 1, rates (dropout) >= 0
        bound = f" >= {least}" if least is not None else ""
        try:
            if (typed := _typed(value, hint)) is not None and least is not None \
                    and typed < least:
                raise _Mismatch
        except _Mismatch:
            raise ConfigError(f"critic.{key} must be {type_text(hint)}{bound}, got {value!r}"
                              ) from None


def hierarchy_names(spec: str | Mapping) -> tuple[str, ...] | None:
    """The level names a hierarchy setting gives (None for "flat": one level named by the
    action's size); HierarchyError for an unknown preset or a malformed one, before any data
    is read (the dims are checked against the action when the data is)."""
    from hvd_adapters.hierarchy import PRESETS, ActionHierarchy, HierarchyError

    if spec == "flat":
        return None
    if isinstance(spec, str):
        if spec not in PRESETS:
            raise HierarchyError(
                f"unknown hierarchy preset {spec!r}; known: {sorted(PRESETS)} or 'flat'")
        return PRESETS[spec].names
    if "levels" in spec:
        return ActionHierarchy.from_dict(spec).names
    return ActionHierarchy.from_groups(spec).names


def check_hierarchy_setting(spec: str | Mapping, level_order: list[str] | None) -> None:
    names = hierarchy_names(spec)
    if level_order is not None and names is not None and sorted(level_order) != sorted(names):
        raise ConfigError(f"level_order {level_order} must name each level of the hierarchy "
                          f"{spec!r} once: {list(names)}")


def _check_device(device: object) -> None:
    """A device string torch reads (cpu, cuda, cuda:1, mps, ...); whether this machine has it
    is checked where a run starts (training.check_device_available), not when a checkpoint is
    loaded."""
    import torch

    try:
        torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(f"device {device!r} is not a torch device; use cpu, cuda, cuda:N or "
                          "mps") from err


# ---- --help and docs/SETTINGS.md: every setting with its type and default -----------------
def setting_rows() -> list[tuple[str, str, str, str]]:
    """(name, type, default, what it is) for each setting of HVDConfig (nested ones as
    block.name), then the critic's fields (critic.*, at the paper preset's defaults); the
    text is the field's comment in this file."""
    from draccus.wrappers.docstring import get_attribute_docstring

    from hvd_adapters.critics.networks import CriticConfig

    rows = []

    def describe(cls: type, prefix: str, defaults: Any) -> None:
        hints = get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[f.name]):
                describe(hints[f.name], f"{prefix}{f.name}.", getattr(defaults, f.name))
                continue
            owner = next(c for c in cls.__mro__ if f.name in getattr(c, "__annotations__", {}))
            doc = get_attribute_docstring(owner, f.name)
            text = doc.comment_inline or " ".join(
                line.strip() for line in doc.comment_above.splitlines()
                if line.strip() and not line.strip().startswith("---"))
            type_name = type_text(hints[f.name])
            if f"{prefix}{f.name}" == "method":  # a name of the extraction registry
                from hvd_adapters.extraction import method_names

                type_name = "{" + ",".join(method_names()) + "}"
            rows.append((f"{prefix}{f.name}", type_name, repr(getattr(defaults, f.name)),
                         text.strip()))

    describe(HVDConfig, "", HVDConfig())
    describe(CriticConfig, "critic.", CriticConfig())
    return rows


def settings_help() -> str:
    """One line per setting (setting_rows): `--name TYPE (default: X)  what it is`."""
    from hvd_adapters.critics.networks import CRITIC_PRESETS

    lines = ["settings (--name=VALUE, --set name=VALUE, or a recipe's name: VALUE; "
             "nested ones as block.name):"]
    for name, type_name, default, text in setting_rows():
        if name.startswith("critic.") and not lines[-1].startswith("  --critic."):
            lines.append(f"critic.* (overrides of critic_preset's values; presets "
                         f"{sorted(CRITIC_PRESETS)}; defaults are the paper preset's):")
        lines.append(f"  --{name} {type_name} (default: {default})  {text}")
    lines.append("policy_options.*: the adapter's own options (see `hvd-wrap list` and the "
                 "adapter's docs)")
    return "\n".join(lines)
