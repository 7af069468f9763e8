"""The docs as tests: every shell and Python block of README.md, docs/BRING_YOUR_OWN_POLICY.md and
docs/PLUGINS.md is either run, in order, as a user would copy it, or marked as not runnable with
the reason, so that a documented step that stops working fails here.

Each block is marked by an HTML comment on the line before its fence (invisible on GitHub):

    <!-- docs-test: run -->              run it (in the fast suite)
    <!-- docs-test: run slow -->         run it in the slow suite only (minutes)
    <!-- docs-test: skip: REASON -->     not run, and why ("downloads weights", "runs for hours")
    <!-- docs-test: file PATH -->        (any language) write the block's text to PATH in the
                                         working folder, for the blocks after it to use
    <!-- docs-test: install DIR -->      (a `pip install -e DIR` block) register the package in
                                         DIR as an installed distribution instead of pip (a
                                         dist-info with its entry points on sys.path and
                                         PYTHONPATH, as tests/test_plugin.py does), so that the
                                         test never changes the environment it runs in

A shell or Python block without a marker fails `test_every_block_is_marked`. The blocks of one
file run in one fresh working folder (with `.venv`, `recipes` and `tests` linked from this
repository), in order, sharing one Python namespace, on a user's own dataset
(tests/first_hour_data.py: LeRobot's own writer, state 10, action 7, 6 episodes, no `source`
column). What the test changes in a block, and only this:
- the dataset placeholders (`path/to/your_dataset`, `PATH/TO/LEROBOT_V3_DATASET`, ...) name that
  dataset, `/abs/path/to/pretrained_model` a LeRobot Diffusion Policy checkpoint saved with
  LeRobot's own `save_pretrained`, `/path/to/hvd-adapters` this repository;
- training is cut to tiny sizes: every `hvd-wrap` training command gets TINY appended (later
  `--set`s win), and in Python `critic_steps=` / `policy_steps=` become TINY_STEPS.
`hvd-wrap` commands run in this process (`hvd_adapters.cli.main`, their exit code checked, no
interpreter start per command); every other command runs in bash with `.venv/bin` first on PATH.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from first_hour_data import ACTION_DIM, STATE_DIM, make_user_dataset

REPO = Path(__file__).resolve().parents[1]
DOCS = ("README.md", "docs/BRING_YOUR_OWN_POLICY.md", "docs/PLUGINS.md")
SHELL = {"bash", "sh", "shell", "console"}
PYTHON = {"python", "py"}
TINY_STEPS = 4
TINY = ["--set", f"critic_steps={TINY_STEPS}", "--set", f"policy_steps={TINY_STEPS}",
        "--set", "critic_preset=tiny", "--set", "policy_options.preset=tiny",
        "--set", "critic_batch_size=8", "--set", "policy_batch_size=8",
        "--set", "log_freq=2", "--set", "progress=false"]
TRAINING = {"train", "critics"}  # hvd-wrap sub-commands that train (a bare `--policy` too)
DATASET_PLACEHOLDERS = ("path/to/your_dataset", "PATH/TO/LEROBOT_V3_DATASET",
                        "PATH/TO/DATASET", "path/to/lerobot_v3_root", "path/to/root")
MARKER = re.compile(r"<!--\s*docs-test:\s*(.*?)\s*-->")
FENCE = re.compile(r"^```(\S*)[^\n]*\n(.*?)^```[ \t]*$", re.S | re.M)


@dataclass
class Block:
    doc: str
    line: int
    lang: str
    text: str
    mark: str | None  # the marker's text: "run", "run slow", "skip: ...", "file PATH"

    @property
    def id(self) -> str:
        return f"{self.doc}:{self.line}"

    @property
    def runnable(self) -> bool:
        return self.lang in SHELL | PYTHON


def doc_blocks(doc: str) -> list[Block]:
    return parse_blocks((REPO / doc).read_text(), doc)


def parse_blocks(text: str, doc: str) -> list[Block]:
    """The fenced blocks of a Markdown text, each with the marker on the line before it."""
    blocks = []
    for match in FENCE.finditer(text):
        before = text[:match.start()].rstrip("\n").rsplit("\n", 1)[-1]
        mark = MARKER.fullmatch(before.strip())
        blocks.append(Block(doc, text.count("\n", 0, match.start()) + 1, match.group(1).lower(),
                            match.group(2), mark.group(1) if mark else None))
    return blocks


def test_every_block_is_marked():
    """Every shell and Python block says whether it runs; a skip names its reason; a marker
    is one the runner knows."""
    problems = [p for doc in DOCS for p in marking_problems(doc_blocks(doc))]
    assert not problems, "\n".join(problems)


def test_an_unmarked_or_unreasoned_block_is_caught():
    text = ("```bash\nhvd-wrap list\n```\n\n<!-- docs-test: skip: -->\n```python\nx = 1\n```\n"
            "\n<!-- docs-test: run -->\n```json\n{}\n```\n\n```text\nnot code\n```\n"
            "\n<!-- docs-test: run -->\n```sh\ntrue\n```\n")
    problems = marking_problems(parse_blocks(text, "x.md"))
    assert [p.split(":")[1] for p in problems] == ["1", "6", "11"], problems
    assert "without a" in problems[0] and "needs a reason" in problems[1]


def marking_problems(blocks: list[Block]) -> list[str]:
    """What is wrong with the blocks' markers, one line per block ("doc:line: why")."""
    problems = []
    for block in blocks:
        mark = block.mark
        if mark is None:
            if block.runnable:
                problems.append(f"{block.id}: a {block.lang} block without a "
                                "<!-- docs-test: ... --> marker (run, run slow, skip: REASON)")
        elif mark.startswith("skip"):
            if not re.fullmatch(r"skip:\s*\S.{3,}", mark):
                problems.append(f"{block.id}: 'skip' needs a reason: skip: REASON")
        elif mark.startswith("file"):
            if not re.fullmatch(r"file\s+\S+", mark):
                problems.append(f"{block.id}: 'file' needs the path: file PATH")
        elif mark.startswith("install"):
            folder = mark.split(None, 1)[1] if " " in mark else ""
            if block.lang not in SHELL or f"pip install -e {folder}" not in block.text:
                problems.append(f"{block.id}: 'install DIR' marks a `pip install -e DIR` "
                                "shell block")
        elif mark not in ("run", "run slow") or not block.runnable:
            problems.append(f"{block.id}: unknown marker {mark!r} for a {block.lang} block")
    return problems


def test_the_docs_have_runnable_blocks():
    """The runner is not vacuous: each file has blocks it runs, and README's quick start is one."""
    for doc in DOCS:
        assert any(b.mark and b.mark.startswith("run") for b in doc_blocks(doc)), doc
    quick = [b for b in doc_blocks("README.md") if "runs/quick" in b.text]
    assert quick and quick[0].mark == "run"
    # the first command retrains the user's own LeRobot checkpoint; from scratch comes second
    first = next(b for b in doc_blocks("README.md") if b.mark == "run")
    assert first.line == quick[0].line
    assert "--policy lerobot:/abs/path/to/pretrained_model" in first.text


# ---- running the blocks ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def user_world(tmp_path_factory):
    """The user's dataset and a LeRobot checkpoint of their own (a tiny Diffusion Policy, the
    policy most LeRobot users train first), made once for every file."""
    from hvd_adapters.adapter import DatasetFeatures
    from hvd_policies.dp.adapter import DiffusionPolicyAdapter

    root = tmp_path_factory.mktemp("user")
    dataset = make_user_dataset(root / "my_robot")
    dp = DiffusionPolicyAdapter.build(DatasetFeatures(action_dim=ACTION_DIM, state_dim=STATE_DIM),
                                      {"preset": "tiny"})
    checkpoint = root / "lerobot_diffusion" / "pretrained_model"
    dp.policy.save_pretrained(checkpoint)  # LeRobot's own format: config.json + model.safetensors
    assert json.loads((checkpoint / "config.json").read_text())["type"] == "diffusion"
    return {"dataset": dataset, "checkpoint": checkpoint}


def substitute(text: str, world: dict) -> str:
    for placeholder in DATASET_PLACEHOLDERS:
        text = text.replace(placeholder, str(world["dataset"]))
    text = text.replace("/abs/path/to/pretrained_model", str(world["checkpoint"]))
    text = text.replace("/path/to/hvd-adapters", str(REPO))
    return text


def shell_commands(text: str) -> list[str]:
    """The block's commands: one per logical line (backslash continuations joined)."""
    return [line for line in text.replace("\\\n", " ").splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


def hvd_wrap_argv(command: str) -> list[str] | None:
    """The arguments of a plain `hvd-wrap ...` command (no pipes, redirections, variables),
    which runs in this process; None for anything else."""
    if re.search(r"[|&;<>$`]", command.split(" #")[0]):
        return None
    words = shlex.split(command, comments=True)
    if not words or Path(words[0]).name != "hvd-wrap":
        return None
    argv = words[1:]
    if argv and (argv[0] in TRAINING or argv[0].startswith("--")):
        argv = argv + TINY
    return argv


def run_hvd_wrap(argv: list[str]) -> tuple[int, str]:
    from hvd_adapters.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            code = main(argv)
        except SystemExit as stop:  # argparse refuses a command line with exit 2
            code = stop.code if isinstance(stop.code, int) else 1
    return code, out.getvalue()


def register_as_distribution(package_root: Path, site: Path) -> list[str]:
    """What `pip install -e` leaves behind, minus the copying: the package's modules importable
    from `site` and a `<name>.dist-info` whose entry_points.txt importlib.metadata reads.
    Returns the top-level package names."""
    import tomllib

    pyproject = tomllib.loads((package_root / "pyproject.toml").read_text())
    project = pyproject["project"]
    dist = site / f"{project['name'].replace('-', '_')}-{project['version']}.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n")
    lines = []
    for group, eps in project.get("entry-points", {}).items():
        lines.append(f"[{group}]")
        lines.extend(f"{name} = {target}" for name, target in eps.items())
    (dist / "entry_points.txt").write_text("\n".join(lines) + "\n")
    packages = pyproject.get("tool", {}).get("setuptools", {}).get("packages", [])
    for package in packages:
        (site / package).symlink_to(package_root / package)
    return packages


def run_block(block: Block, world: dict, work: Path, namespace: dict) -> list[tuple[str, int]]:
    """Run one block in `work`; returns (command, exit code) per command; raises on failure."""
    text = substitute(block.text, world)
    if block.mark.startswith("install"):
        site = work / ".site"
        packages = register_as_distribution(work / block.mark.split(None, 1)[1], site)
        sys.path.insert(0, str(site))
        world.setdefault("installed", []).extend(packages)
        world.setdefault("site", []).append(str(site))
        return [(f"(registered {', '.join(packages)} in {site.name} instead of pip)", 0)]
    if block.mark.startswith("file"):
        path = work / block.mark.split(None, 1)[1]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        return []
    if block.lang in PYTHON:
        text = re.sub(r"\b(critic_steps|policy_steps)=\d[\d_]*", rf"\1={TINY_STEPS}", text)
        code = compile(text, block.id, "exec")
        exec(code, namespace)  # noqa: S102 - the documented code, as a user runs it
        return [("python block", 0)]
    results = []
    env = {**os.environ, "PATH": f"{REPO / '.venv' / 'bin'}{os.pathsep}{os.environ['PATH']}",
           "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(
               [*world.get("site", []), str(REPO), os.environ.get("PYTHONPATH", "")])}
    for command in shell_commands(text):
        argv = hvd_wrap_argv(command)
        if argv is not None:
            code, output = run_hvd_wrap(argv)
        else:
            done = subprocess.run(["bash", "-c", command], cwd=work, env=env, text=True,
                                  capture_output=True, timeout=900)
            code, output = done.returncode, done.stdout + done.stderr
        results.append((command, code))
        assert code == 0, (f"{block.id}: `{command}` exited {code}\n"
                           f"{' '.join(argv) if argv else ''}\n{output[-4000:]}")
    return results


def run_doc(doc: str, world: dict, work: Path, monkeypatch, include_slow: bool) -> list:
    for name in (".venv", "recipes", "tests"):
        (work / name).symlink_to(REPO / name)
    monkeypatch.chdir(work)
    monkeypatch.setattr(sys, "path", list(sys.path))  # an `install` block's site goes with it
    world = {**world, "site": [], "installed": []}
    try:
        return _run_doc_blocks(doc, world, work, include_slow)
    finally:
        for name in [m for m in sys.modules
                     if m.split(".")[0] in world["installed"]]:
            del sys.modules[name]  # forget an installed package once its folder is gone


def _run_doc_blocks(doc: str, world: dict, work: Path, include_slow: bool) -> list:
    namespace: dict = {"__name__": "__docs__"}
    steps = []
    try:
        for block in doc_blocks(doc):
            mark = block.mark or ""
            if not mark:  # an unmarked block that is neither shell nor Python (a file tree)
                continue
            if mark.startswith("skip") or (mark == "run slow" and not include_slow):
                steps.append((block.id, None, mark))
                continue
            started = len(steps)
            try:
                for command, code in run_block(block, world, work, namespace):
                    steps.append((block.id, code, command))
            except AssertionError as failed:  # a command exited non-zero: its exit code
                code = re.search(r"`(.*)` exited (-?\d+)", str(failed), re.S)
                steps.append((block.id, int(code.group(2)) if code else "fail",
                              code.group(1) if code else "?"))
                raise
            except Exception as failed:  # a Python block raised
                del steps[started:]
                steps.append((block.id, type(failed).__name__, f"{block.lang} block"))
                raise
    finally:
        print(f"\n{doc}, step by step (exit code; None: not run):")
        for block_id, code, what in steps:
            print(f"  {block_id:36} {code!s:>5}  {what[:150]}")
    return steps


@pytest.mark.parametrize("doc", DOCS)
def test_the_documented_steps_run(doc, user_world, tmp_path, monkeypatch):
    run_doc(doc, user_world, tmp_path, monkeypatch, include_slow=False)


@pytest.mark.slow
@pytest.mark.parametrize("doc", DOCS)
def test_the_documented_steps_run_including_the_slow_ones(doc, user_world, tmp_path,
                                                          monkeypatch):
    if not any(b.mark == "run slow" for b in doc_blocks(doc)):
        pytest.skip(f"{doc} has no slow blocks")
    run_doc(doc, user_world, tmp_path, monkeypatch, include_slow=True)


def test_the_runner_fails_on_a_failing_step(user_world, tmp_path, monkeypatch):
    """A documented command that exits non-zero fails the test (it is not just logged)."""
    monkeypatch.chdir(tmp_path)
    bad = Block("x.md", 1, "bash", "hvd-wrap --policy no_such_policy --dataset "
                "path/to/your_dataset --out runs/x\n", "run")
    with pytest.raises(AssertionError, match="exited 2"):
        run_block(bad, user_world, tmp_path, {})
    assert sys.modules.get("hvd_adapters.cli") is not None
