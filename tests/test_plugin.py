"""The third-party plug-in path: the template package of docs/PLUGINS.md, made in a temporary
folder and registered as an installed distribution (a dist-info with its entry points), is found
by hvd-wrap, trained end to end and passes the contract suite, with no edit to hvd-adapters:
its own test file (hvd_adapters.testing) run from its folder, and this repository's
tests/contract."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
from importlib.metadata import entry_points
from pathlib import Path

import pytest

from hvd_adapters.adapter import ENTRY_POINT_GROUP, registered_adapters
from hvd_adapters.cli import main
from hvd_adapters.wrap import HVDPolicy

REPO = Path(__file__).resolve().parents[1]
PLUGINS_DOC = REPO / "docs" / "PLUGINS.md"
PLUGIN = "mlp_chunk"


def template_files() -> dict[str, str]:
    """The files the page gives, by the `title=` of each fenced block."""
    blocks = re.findall(r"```\w+ title=(\S+)\n(.*?)```", PLUGINS_DOC.read_text(), re.S)
    return dict(blocks)


def register_as_distribution(package_root: Path, site: Path) -> None:
    """What `pip install` leaves behind, minus the copying: the package importable from `site`
    and a `<name>.dist-info` whose entry_points.txt importlib.metadata reads."""
    project = tomllib.loads((package_root / "pyproject.toml").read_text())["project"]
    dist = site / f"{project['name'].replace('-', '_')}-{project['version']}.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n")
    lines = []
    for group, eps in project["entry-points"].items():
        lines.append(f"[{group}]")
        lines.extend(f"{name} = {target}" for name, target in eps.items())
    (dist / "entry_points.txt").write_text("\n".join(lines) + "\n")
    (site / "hvd_mlp_chunk").symlink_to(package_root / "hvd_mlp_chunk")


@pytest.fixture
def installed_plugin(tmp_path, monkeypatch):
    package_root = tmp_path / "hvd-mlp-chunk"
    for rel, text in template_files().items():
        path = package_root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    (package_root / "hvd_mlp_chunk" / "__init__.py").write_text("")
    site = tmp_path / "site"
    register_as_distribution(package_root, site)
    monkeypatch.syspath_prepend(str(site))
    yield site, package_root
    for name in [m for m in sys.modules if m.startswith("hvd_mlp_chunk")]:
        del sys.modules[name]  # forget the plug-in once its folder is gone


def test_the_docs_template_has_the_files_a_plugin_needs():
    assert set(template_files()) == {"pyproject.toml", "hvd_mlp_chunk/adapter.py",
                                     "tests/test_contract.py"}


def test_an_installed_plugin_is_registered(installed_plugin):
    assert PLUGIN in registered_adapters()
    assert any(ep.name == PLUGIN for ep in entry_points(group=ENTRY_POINT_GROUP))


def test_hvd_wrap_trains_a_plugin_end_to_end(installed_plugin, toy_root, tmp_path, capsys):
    out = tmp_path / "plugin-run"
    assert main(["list"]) == 0
    assert PLUGIN in capsys.readouterr().out
    code = main(["--policy", PLUGIN, "--dataset", str(toy_root), "--out", str(out),
                 "--set", "critic_preset=tiny", "--set", "critic_steps=6", "--set",
                 "policy_steps=4", "--set", "critic_chunk_size=4", "--set", "log_freq=2",
                 "--set", "policy_options={preset: tiny}", "--set", "progress=false"])
    assert code == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["policy"] == PLUGIN and summary["policy_steps"] == 4
    restored = HVDPolicy.from_pretrained(out)
    assert type(restored.adapter).__module__ == "hvd_mlp_chunk.adapter"
    restored.reset()
    state_dim = restored.adapter.spec.state_dim
    assert restored.select_action({"observation.state": [0.0] * state_dim}).shape == (21,)


def test_the_plugin_runs_the_contract_suite_in_its_own_folder(installed_plugin):
    """The plug-in's tests/test_contract.py (PLUGINS.md) under pytest, from the plug-in's folder
    outside this repository: hvd_adapters.testing is all it needs, not this repo's tests/."""
    site, package_root = installed_plugin
    assert REPO not in package_root.parents
    env = {**os.environ, "PYTHONPATH": str(site), "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"],
        capture_output=True, text=True, env=env, cwd=package_root, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert re.search(r"\b7 passed\b", result.stdout), result.stdout[-2000:]


def test_the_repository_contract_suite_picks_up_the_plugin(installed_plugin):
    site, _ = installed_plugin
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(site), str(REPO), os.environ.get("PYTHONPATH", "")]),
        "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
         str(REPO / "tests" / "contract"), "-k", PLUGIN],
        capture_output=True, text=True, env=env, cwd=REPO, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert re.search(r"\b7 passed\b", result.stdout), result.stdout[-2000:]
