"""Policy extraction: how phase 2 turns the critics' values into a policy, one module per method.

A method is one file here, `hvd_adapters/extraction/<name>.py`, holding one subclass of
`ExtractionMethod` whose `name` is the file's name; the setting `method: <name>` selects it.
Adding a method is adding a file, its import below and its test: nothing else names methods
(the package imports no module by a name computed at run time: a setting can never choose
code to import).

    il_expert     IL on the expert part: weights 1 on D^E only
    il_all        IL on all data: weights 1 everywhere
    pct_bc        %BC: IL on the top pct_bc_fraction of each task's episodes by return
    filtered_bc   advantage-filtered BC: weight 1 where a level's advantage is > 0, else 0
    hvd           HVD's AWR + BC (paper Eq. 8-10): per-part weights on a policy that factorises
                  by part, one whole-body weight per sample on a joint one (awr_weights)
    conditioned   advantage-conditioned BC (RECAP / CFGRL): the policy is trained on all data
                  given each part's (or the whole body's) advantage indicator, sampled with
                  every indicator positive

Each method returns `PolicyTargets`: the samples phase 2 draws from, their per-level weights
(Eq. 7's, or ones), beta (Eq. 10), whether the batch may be drawn in proportion to the weights
(policy_sampling "weighted"), and, for a conditioned method, the indicators every sample is
trained with. The weighting maths itself (Eq. 4-7, presets, normalisation, the BC term,
weighted drawing) is hvd_adapters/weights.py's.
"""

from __future__ import annotations

import pkgutil
from functools import cache
from pathlib import Path

from hvd_adapters.extraction import (  # every method module, so that each registers its class
    conditioned,
    filtered_bc,
    hvd,
    il_all,
    il_expert,
    pct_bc,
)
from hvd_adapters.extraction.base import (
    ExtractionContext,
    ExtractionMethod,
    PolicyTargets,
)

__all__ = ["ExtractionContext", "ExtractionMethod", "PolicyTargets", "get_method",
           "method_names", "run_level_weights", "trains_critics"]

_HERE = Path(__file__).resolve().parent
_NOT_METHODS = {"base"}
_MODULES = (conditioned, filtered_bc, hvd, il_all, il_expert, pct_bc)


@cache
def method_names() -> tuple[str, ...]:
    """Every extraction method: the modules of this package (base aside), sorted. A module
    left out of the imports above is named here but refused by get_method (a test holds the
    two equal)."""
    return tuple(sorted(m.name for m in pkgutil.iter_modules([str(_HERE)])
                        if m.name not in _NOT_METHODS and not m.name.startswith("_")))


@cache
def _registry() -> dict[str, type[ExtractionMethod]]:
    found: dict[str, type[ExtractionMethod]] = {}
    for module in _MODULES:
        name = module.__name__.rsplit(".", 1)[1]
        classes = [obj for obj in vars(module).values()
                   if isinstance(obj, type) and issubclass(obj, ExtractionMethod)
                   and obj is not ExtractionMethod and obj.name == name]
        if len(classes) != 1:
            raise TypeError(f"hvd_adapters/extraction/{name}.py must define one "
                            f"ExtractionMethod subclass with name = {name!r}; found "
                            f"{len(classes)}")
        found[name] = classes[0]
    return found


@cache
def get_method(name: str) -> ExtractionMethod:
    """The method `name`; ValueError naming the methods."""
    registry = _registry()
    if name not in registry:
        raise ValueError(f"method {name!r} is not one of {tuple(sorted(registry))} "
                         "(hvd_adapters/extraction/<name>.py)")
    return registry[name]()


def trains_critics(name: str) -> bool:
    """Whether the method `name` trains critics (phase 1) before the policy."""
    return get_method(name).trains_critics


def run_level_weights(cfg, advantages, values, factorises_by_part: bool):
    """A run's per-level weights [N, L] of every critic chunk, as its phase 2 used them (the
    method's: per part, whole body, filtered), and their statistics; explain and export read
    them. ValueError for a method whose policy is not trained with critic weights."""
    return get_method(cfg.method).level_weights(cfg, advantages, values, factorises_by_part)
