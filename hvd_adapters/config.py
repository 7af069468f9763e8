"""HVDConfig: every setting of an HVD run, with the paper's defaults (DESIGN.md, Table 10).

A recipe or `--set key=value` fills it; unknown keys and wrong types are refused with the
allowed values, before any work starts.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from dataclasses import dataclass, field
from typing import Any, get_type_hints

METHODS = ("hvd", "il_expert", "il_all", "pct_bc", "filtered_bc")
# Methods that train critics (phase 1); the others are IL baselines with weights 1.
CRITIC_METHODS = ("hvd", "filtered_bc")
ADVANTAGE_NORMALIZATION = ("none", "std", "standardize")
WEIGHT_FUNCTIONS = ("eq7", "exp", "filter")
WEIGHT_NORMALIZATION = ("none", "mean")
# How advantages become weights (DESIGN items 4-5). Each preset fills the weighting settings a
# run leaves at None; an explicit setting wins. "paper" is Eq. 6/7 exactly. "normalized" is what
# offline RL users expect from AWR: centred per-level standardised advantages, an exponential
# weight whose temperature is set per level to reach a target effective sample size, and weights
# scaled to mean 1 over the dataset, so beta keeps its meaning at any temperature; Q_i is compared
# with half V(s), half the dataset's mean value (value_baseline 0.5): with V(s) alone the
# advantages did not separate expert from rollout chunks on WB-Sim (benchmarks/weighting.py).
# "normalized" is the default: chosen on the weighting sweep's tuning seed (README).
WEIGHTING_PRESETS: dict[str, dict] = {
    "paper": {"value_baseline": 1.0, "advantage_normalization": "none", "weight_function": "eq7",
              "weight_alpha": None, "target_ess": None, "weight_normalization": "none"},
    "normalized": {"value_baseline": 0.5, "advantage_normalization": "standardize",
                   "weight_function": "exp", "weight_alpha": None, "target_ess": 0.5,
                   "weight_normalization": "mean"},
}
WEIGHTING_SETTINGS = tuple(WEIGHTING_PRESETS["paper"])
STATS_FROM = ("expert", "all")
GUIDANCE_RULES = ("argmax", "softmax")  # critic-guided inference (hvd_adapters/guided.py)
GUIDANCE_LEVELS = ("whole", "hierarchical")
LOGGERS = ("tensorboard", "wandb")


class ConfigError(ValueError):
    """A setting that does not exist or has the wrong type or value."""


@dataclass
class HVDConfig:
    # --- method (DESIGN.md "The method, precisely"; variants of item 7) ---
    method: str = "hvd"  # hvd | il_expert (weights 1, expert data only) | il_all (weights 1, all)
    #   | pct_bc (weights 1 on the top pct_bc_fraction of episodes by return, per task)
    #   | filtered_bc (critics, then weight 1 where a level's advantage is > 0, else 0)
    pct_bc_fraction: float = 0.25  # %BC: share of each task's episodes kept, best return first
    hierarchy: Any = "r1_21dof"  # preset name, "flat", or {level: indices}; see hierarchy.py
    level_order: list[str] | None = None  # a decomposition order (Table 15); None keeps it
    chunk_size: int = 20  # k: the critic's action chunk (paper: 20)
    gamma: float = 1.0  # discount (paper: 1)
    alpha: float = 1.0  # temperature of Eq. 6 (and of Eq. 7 unless weight_alpha is set; paper: 1)
    beta: float = 1.0  # weight of L_BC in Eq. 10 (paper: 1)
    reward_scale: float = 1.0  # rewards are multiplied by this before chunk returns (Eq. 4)
    mc_mix: float = 0.0  # target = (1 - mc_mix) * Eq. 4's TD target + mc_mix * observed return
    w_max: float = 100.0  # clip of the weights (before weight_normalization)
    # --- weighting: a preset (WEIGHTING_PRESETS) and its settings; None takes the preset's ---
    weighting: str = "normalized"  # normalized (the product's default) | paper (Eq. 7 exactly)
    # share of V(s) in what Q_i is compared with: 1 is Eq. 7's u_i = Q_i - V(s); below 1 the
    # rest is the dataset's mean value, so chunks from states that go well weigh more (as in
    # reward-weighted regression); 0: u_i = Q_i - mean V
    value_baseline: float | None = None
    advantage_normalization: str | None = None  # none | std (u/std) | standardize ((u-mean)/std)
    weight_function: str | None = None  # eq7 | exp (AWR: exp(weight_alpha*u)) | filter (u > 0)
    weight_alpha: float | None = None  # temperature of the weights; None: alpha (or target_ess)
    target_ess: float | None = None  # choose weight_alpha per level so ESS/N is this (0, 1]
    weight_normalization: str | None = None  # none | mean (each level's weights to mean 1)
    tau: float = 0.005  # EMA rate of the target Q copy
    stats_from: str = "expert"  # normalisation statistics from the expert subset or all data
    tasks: list | None = None  # train on these tasks (prompts or task indices); None: all
    #   (all tasks = one language-conditioned critic and policy: multi-task, Table 3)
    # --- phase 1: critics ---
    critic_preset: str = "paper"  # paper (Table 10) | cpu | tiny
    critic: dict = field(default_factory=dict)  # CriticConfig overrides
    critic_steps: int = 30_000  # paper: 30k
    critic_batch_size: int = 32
    critic_lr: float = 1e-4
    critic_weight_decay: float = 1e-4
    # --- phase 2: policy ---
    policy_options: dict = field(default_factory=dict)  # the adapter's own options (preset ...)
    policy_steps: int = 50_000
    policy_batch_size: int = 32
    policy_lr: float | None = None  # None: the adapter's default (the paper's table for it)
    policy_weight_decay: float | None = None
    warmup_steps: int | None = None
    # --- inference: critic-guided action selection (hvd_adapters/guided.py) ---
    guidance_samples: int = 1  # N candidate chunks scored by the critic per replan; 1: off
    guidance_rule: str = "argmax"  # argmax | softmax (draw with p ~ exp(A / temperature))
    guidance_temperature: float = 1.0  # of the softmax rule
    guidance_level: str = "whole"  # whole (Q_L of the chunk) | hierarchical (per level, in order)
    guidance_critics: str | None = None  # another run's critics (an IL run trains none)
    # --- run ---
    seed: int = 0
    device: str = "cpu"
    log_every: int = 50
    save_every: int = 0  # 0: only at the end of each phase
    keep_last: int = 0  # keep only the newest N checkpoints (0: all); the newest intact one stays
    progress: bool = True
    loggers: list[str] = field(default_factory=list)  # "tensorboard", "wandb" (CSV/JSONL always)

    def validate(self) -> HVDConfig:
        if self.method not in METHODS:
            raise ConfigError(f"method {self.method!r} is not one of {METHODS}")
        if self.weighting not in WEIGHTING_PRESETS:
            raise ConfigError(f"weighting {self.weighting!r} is not one of "
                              f"{tuple(WEIGHTING_PRESETS)}")
        for name, allowed in (("advantage_normalization", ADVANTAGE_NORMALIZATION),
                              ("weight_function", WEIGHT_FUNCTIONS),
                              ("weight_normalization", WEIGHT_NORMALIZATION)):
            value = getattr(self, name)
            if value is not None and value not in allowed:
                raise ConfigError(f"{name} {value!r} is not one of {allowed}")
        if self.value_baseline is not None and not 0 <= self.value_baseline <= 1:
            raise ConfigError(f"value_baseline must be in [0, 1], got {self.value_baseline}")
        if self.weight_alpha is not None and self.weight_alpha <= 0:
            raise ConfigError(f"weight_alpha must be > 0, got {self.weight_alpha}")
        if self.target_ess is not None and not 0 < self.target_ess <= 1:
            raise ConfigError(f"target_ess must be in (0, 1] (a share of the dataset), got "
                              f"{self.target_ess}")
        if not 0 < self.pct_bc_fraction <= 1:
            raise ConfigError(f"pct_bc_fraction must be in (0, 1], got {self.pct_bc_fraction}")
        if not 0 <= self.mc_mix <= 1:
            raise ConfigError(f"mc_mix must be in [0, 1], got {self.mc_mix}")
        if self.reward_scale <= 0:
            raise ConfigError(f"reward_scale must be > 0, got {self.reward_scale}")
        if self.w_max <= 0:
            raise ConfigError(f"w_max must be > 0, got {self.w_max}")
        if self.stats_from not in STATS_FROM:
            raise ConfigError(f"stats_from {self.stats_from!r} is not one of {STATS_FROM}")
        for name in ("chunk_size", "critic_batch_size", "policy_batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("critic_steps", "policy_steps", "log_every", "save_every"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        from hvd_adapters.critics.networks import check_critic_settings  # (imports torch)

        try:
            check_critic_settings(self.critic_preset, self.critic)
        except ValueError as err:
            raise ConfigError(str(err)) from err
        _check_device(self.device)
        if self.keep_last < 0:
            raise ConfigError(f"keep_last must be >= 0 (0 keeps every checkpoint), got "
                              f"{self.keep_last}")
        if isinstance(self.loggers, str):
            self.loggers = [self.loggers]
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
        if not 0 < self.tau <= 1:
            raise ConfigError(f"tau must be in (0, 1], got {self.tau}")
        if not 0 < self.gamma <= 1:
            raise ConfigError(f"gamma must be in (0, 1], got {self.gamma}")
        return self

    def _validate_guidance(self) -> None:
        if self.guidance_samples < 1:
            raise ConfigError(f"guidance_samples must be >= 1 (1: the backbone's own "
                              f"inference), got {self.guidance_samples}")
        if self.guidance_rule not in GUIDANCE_RULES:
            raise ConfigError(f"guidance_rule {self.guidance_rule!r} is not one of "
                              f"{GUIDANCE_RULES}")
        if self.guidance_level not in GUIDANCE_LEVELS:
            raise ConfigError(f"guidance_level {self.guidance_level!r} is not one of "
                              f"{GUIDANCE_LEVELS}")
        if not self.guidance_temperature > 0:
            raise ConfigError(f"guidance_temperature must be > 0, got "
                              f"{self.guidance_temperature}")
        if (self.guidance_samples > 1 and self.method not in CRITIC_METHODS
                and self.guidance_critics is None):
            raise ConfigError(
                f"guidance_samples={self.guidance_samples} needs critics to score the "
                f"candidates, but method {self.method!r} trains none; guide a run of method "
                f"{' or '.join(CRITIC_METHODS)}, name the critics of one trained on the same "
                "data with guidance_critics=RUN (eval: --guidance-critics RUN), or set "
                "guidance_samples=1")

    def reweighted(self, **changes: Any) -> HVDConfig:
        """A copy whose weighting settings are all reset to their preset's (None), then
        `changes` applied (a weighting, method or any other field): what another weighting
        would make of the same critics (benchmarks/credit.py, benchmarks/weighting.py)."""
        return dataclasses.replace(self, **{**dict.fromkeys(WEIGHTING_SETTINGS),
                                            **changes}).validate()

    def weighting_settings(self) -> dict:
        """The weighting settings this run uses: the preset's, overridden by explicit ones.
        filtered_bc is its own weighting: 1 where u > 0, scaled to mean 1 (BC on the kept)."""
        if self.method == "filtered_bc":
            baseline = self.value_baseline if self.value_baseline is not None else 1.0
            return {"value_baseline": baseline, "advantage_normalization": "none",
                    "weight_function": "filter",
                    "weight_alpha": None, "target_ess": None, "weight_normalization": "mean"}
        preset = WEIGHTING_PRESETS[self.weighting]
        out = {k: (getattr(self, k) if getattr(self, k) is not None else v)
               for k, v in preset.items()}
        if out["weight_alpha"] is not None:
            out["target_ess"] = None  # an explicit temperature wins over the automatic one
        return out

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: str = "config",
                  also_allowed: tuple[str, ...] = ()) -> HVDConfig:
        """`also_allowed`: keys the caller reads itself (a recipe's policy, dataset): never
        passed here, but offered as the close match of a misspelt key. Every mistyped value
        and every unknown key is reported in one message, the mistyped values first."""
        import difflib

        hints = get_type_hints(cls)
        known = {f.name for f in dataclasses.fields(cls)}
        problems, values = [], {}
        for key, value in data.items():
            if key in known:
                try:
                    values[key] = _check_type(key, value, hints[key], where)
                except ConfigError as err:
                    problems.append(str(err).removeprefix(f"{where}: "))
        unknown = sorted(str(k) for k in set(data) - known)
        if unknown:
            names = sorted(known | set(also_allowed))
            close = {k: difflib.get_close_matches(k, names, n=1, cutoff=0.8) for k in unknown}
            hints_text = ", ".join(f"{k!r} -> {m[0]!r}" for k, m in close.items() if m)
            problems.append(f"unknown setting(s) {unknown}"
                            + (f" (did you mean: {hints_text}?)" if hints_text else "")
                            + f"; allowed: {names}")
        if problems:
            raise ConfigError(f"{where}: " + "; ".join(problems))
        return cls(**values).validate()


def _check_device(device: object) -> None:
    """A device string torch reads (cpu, cuda, cuda:1, mps, ...); whether this machine has it
    is checked where a run starts (cli.run_training), not when a checkpoint is loaded."""
    import torch

    try:
        torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(f"device {device!r} is not a torch device; use cpu, cuda, cuda:N or "
                          "mps") from err


def _check_type(key: str, value: Any, hint: Any, where: str) -> Any:
    """Accept a value when it fits the field's annotation (ints for floats too)."""
    text = hint.__name__ if isinstance(hint, type) else str(hint)
    if hint is Any:
        return value
    allowed: list[type] = []
    for name, typ in (("int", int), ("float", float), ("str", str), ("bool", bool),
                      ("dict", dict), ("list", list)):
        if name in text:
            allowed.append(typ)
    if value is None and "None" in text:
        return None
    if float in allowed and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, bool) and bool not in allowed:
        raise ConfigError(f"{where}: {key} must be {text}, got {value!r}")
    if not any(isinstance(value, t) for t in allowed):
        raise ConfigError(f"{where}: {key} must be {text}, got {value!r} ({type(value).__name__})")
    return value
