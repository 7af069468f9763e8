"""The package's own names: `from hvd_adapters import wrap_policy, HVDPolicy, ActionHierarchy`
gives the objects of their modules, imported on first use (a bare `import hvd_adapters` loads no
torch)."""

from __future__ import annotations

import subprocess
import sys

import pytest

import hvd_adapters


def test_the_public_names_are_the_modules_objects():
    from hvd_adapters import ActionHierarchy, HVDPolicy, Trainer, wrap_policy
    from hvd_adapters.engine import Trainer as engine_trainer
    from hvd_adapters.hierarchy import ActionHierarchy as hierarchy_class
    from hvd_adapters.wrap import HVDPolicy as policy_class
    from hvd_adapters.wrap import wrap_policy as wrap_function

    assert wrap_policy is wrap_function and HVDPolicy is policy_class
    assert ActionHierarchy is hierarchy_class and Trainer is engine_trainer
    assert set(hvd_adapters.__all__) <= set(dir(hvd_adapters))
    for name in hvd_adapters.__all__:
        assert getattr(hvd_adapters, name) is not None


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="has no attribute 'wrap_polcy'"):
        hvd_adapters.wrap_polcy  # noqa: B018


def test_import_alone_loads_no_torch():
    code = "import sys, hvd_adapters; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_the_backbones_import_under_the_projects_name():
    """policies/<name>/ installs as hvd_policies.<name> (pyproject's package-dir), which no
    other package's top-level `policies` shadows; the entry points name it so."""
    import re
    from importlib.metadata import entry_points
    from pathlib import Path

    import hvd_policies.dp.adapter

    repo = Path(__file__).resolve().parents[1]
    assert Path(hvd_policies.dp.adapter.__file__).resolve() == repo / "policies/dp/adapter.py"
    for group in ("hvd_adapters.backbones", "hvd_adapters.families"):
        found = entry_points(group=group)
        assert found and all(ep.value.startswith("hvd_policies.") for ep in found), group
    stale = re.compile(r"(?<![\w.])(from|import) policies\b|(?<![\w./])policies\.(dp|wbvima|pi0|"
                       r"lerobot_generic)\b")
    hits = [f"{p.relative_to(repo)}:{i}" for folder in ("hvd_adapters", "policies", "tests",
                                                         "benchmarks", "docs")
            for p in (repo / folder).rglob("*.*") if p.suffix in (".py", ".md")
            for i, line in enumerate(p.read_text().splitlines(), 1) if stale.search(line)]
    assert not hits, hits
