"""hvd-wrap: retrain an IL policy with HVD from the command line.

    hvd-wrap --policy dp --dataset PATH            # both phases, writes a run folder
    hvd-wrap train --policy dp --dataset PATH ...  # the same, spelled out
    hvd-wrap --policy.type=dp --dataset.root=PATH --output_dir=DIR --critic_steps=500
                                                   # LeRobot's spelling (draccus), same run
    hvd-wrap train --help                          # every setting, its type and default
    hvd-wrap list                                  # registered adapters and presets
    hvd-wrap label DATASET --annotations FILE --out DIR
    hvd-wrap demo                                  # the README's main job

Exit codes: 0 success, 2 bad input (nothing written), 1 a failure during training (a
non-finite loss, a full disk), 130 / 143 stopped by SIGINT / SIGTERM (a checkpoint was saved:
--resume continues).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import signal
import sys
import time
import warnings
from importlib.metadata import entry_points
from pathlib import Path
from typing import get_type_hints

import torch

from hvd_adapters.adapter import AdapterError, registered_adapters
from hvd_adapters.checkpoint import CheckpointError, RunFolder
from hvd_adapters.config import (
    ConfigError,
    HVDConfig,
    settings_help,
)
from hvd_adapters.critics.networks import CRITIC_PRESETS
from hvd_adapters.data.episodes import parse_expert_episodes
from hvd_adapters.data.labeling import label_dataset
from hvd_adapters.data.offline import DatasetError
from hvd_adapters.data.toy import make_toy_dataset
from hvd_adapters.distributed import init as init_distributed
from hvd_adapters.explain import explain
from hvd_adapters.folders import check_out_folder
from hvd_adapters.hierarchy import DEFAULT_PRESET, HierarchyError, example_hierarchy
from hvd_adapters.hierarchy import PRESETS as HIERARCHY_PRESETS
from hvd_adapters.recipes import (
    layer_settings,
    load_recipe,
    merge_settings,
    parse_overrides,
    resolve_config,
)
from hvd_adapters.report import summary_text
from hvd_adapters.stopping import Interrupted, NonFiniteLoss
from hvd_adapters.training import (
    PHASES,
    RESUME_MAY_CHANGE,
    RunFolderWriteError,
    check_phase_steps,
    train,
)

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
EXIT_SIGTERM = 128 + signal.SIGTERM  # the shell's code of a process SIGTERM stopped
DATA_HOME = Path(os.environ.get("HVD_DATA_HOME", Path.home() / ".cache" / "hvd_adapters"))

BAD_INPUT = (ConfigError, DatasetError, HierarchyError, AdapterError, FileExistsError,
             FileNotFoundError, CheckpointError)
SUBCOMMANDS = ("train", "critics", "policy", "list", "label", "demo", "explain", "export",
               "make-dataset", "eval", "stats")
RECIPES = Path(__file__).resolve().parent.parent / "recipes"


def resolve_dataset(name: str) -> Path:
    """A path, or a dataset name: 'wb50' (a local copy) or 'toy' (made on first use)."""
    path = Path(name)
    if path.exists():
        return path
    if name == "wb50":
        local = DATA_HOME / "wb50"
        if (local / "meta" / "info.json").is_file():
            return local
        raise DatasetError(
            f"WB-50 is not on this machine; put the LeRobot v3 copy at {local} (or set "
            "HVD_DATA_HOME), or train on the simulated stand-in: --dataset wb50-sim"
        )
    if name == "toy":
        local = DATA_HOME / "toy"
        if not (local / "meta" / "info.json").is_file():
            # episodes of at least one default chunk: the toy trains at default settings
            make_toy_dataset(local, overwrite=True, min_frames=2 * HVDConfig().critic_chunk_size)
        return local
    if name.startswith("wb50-sim"):
        try:
            from hvd_adapters.sim.dataset import resolve_sim_dataset
        except ImportError as err:
            raise DatasetError(f"{name}: the simulator is not installed ({err})") from err
        try:
            return resolve_sim_dataset(name, DATA_HOME)
        except ValueError as err:
            raise DatasetError(str(err)) from err
    raise DatasetError(
        f"dataset {name!r} is neither a folder nor a known name (wb50, wb50-sim, toy)"
    )


class _HelpListsSettings(argparse.ArgumentParser):
    """`hvd-wrap train --help`: the flags, then every setting with its type and default
    (built when asked for: it reads the config classes' comments)."""

    lists_settings = False

    def format_help(self) -> str:
        text = super().format_help()
        return f"{text}\n{settings_help()}\n" if self.lists_settings else text


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", help="registered adapter name (see `hvd-wrap list`); "
                        "the same as --policy.type")
    parser.add_argument("--dataset", help="LeRobot v3 folder, or wb50 / wb50-sim / toy; the "
                        "same as --dataset.root")
    parser.add_argument("--recipe", help="YAML recipe (the settings below, policy, dataset; "
                        "`base: FILE` starts from another recipe)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="override a setting (repeatable); the same "
                        "as --KEY=VALUE")
    parser.add_argument("--out", help="run folder (default runs/<policy>-<method>-<time>); the "
                        "same as --output_dir")
    parser.add_argument("--expert-episodes", help="comma-separated expert episode indices, for "
                        "datasets without a 'source' column (--dataset.expert_episodes)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its checkpoints/last (settings, "
                        "policy and dataset come from the run folder)")
    parser.add_argument("--short-episodes", choices=("skip", "refuse"), default=None,
                        help="episodes shorter than one chunk (critic_chunk_size frames): skip "
                             "them "
                        "(counted in the summary) or refuse the dataset (default: skip; "
                        "--dataset.short_episodes)")
    parser.set_defaults(settings_args=[])
    parser.lists_settings = True


def _settings_names(cls: type = HVDConfig, prefix: str = "") -> set[str]:
    """Every setting's dotted name (policy.type, critic_steps, ...)."""
    names = set()
    for name, hint in get_type_hints(cls).items():
        if dataclasses.is_dataclass(hint):
            names |= _settings_names(hint, f"{prefix}{name}.")
        else:
            names.add(prefix + name)
    return names


def parse_long_forms(items: list[str]) -> tuple[dict, dict]:
    """`--name=value`, `--name value`, `--block.name=value` (LeRobot's spelling): the settings
    tree draccus parses from them (values read as YAML, as --set's), and {"config_path": FILE}
    for lerobot-train's name of --recipe. A name that is no setting is kept in the tree, so the
    settings check names it with its close match and the allowed ones."""
    import draccus.argparsing
    from draccus import cfgparsing, utils

    class TreeParser(draccus.argparsing.ArgumentParser):
        """draccus's parser of HVDConfig, giving back what was written as a tree (not
        yet a config), to lay over a recipe and --set."""

        def _postprocessing(self, parsed_args):
            values = {k: cfgparsing.parse_string(v) for k, v in vars(parsed_args).items()}
            return utils.deflatten(values, sep=".")

    known, words = _settings_names(), {}
    parsed, loose, i = [], [], 0
    while i < len(items):
        item = items[i]
        if not item.startswith("--") or item == "--":
            raise ConfigError(f"{item!r}: write settings as --name=value (or --set name=value)")
        name, has_value, value = item[2:].partition("=")
        if not has_value and i + 1 < len(items) and not items[i + 1].startswith("--"):
            value, i = items[i + 1], i + 1
        elif not has_value:
            value = "true"  # a bare --wandb.enable
        i += 1
        if name == "config_path":
            words[name] = value
        elif name in known:
            parsed.append(f"--{name}={value}")
        else:  # a key of a mapping setting (critic.width, policy_options.preset): as --set
            #      reads it, then checked against its schema; or no setting at all: named
            loose.append(f"{name}={value}")
    parser = TreeParser(HVDConfig, exit_on_error=False)
    for action in parser.parser._actions:
        action.choices = None  # a value's choices are checked with the settings' types
    try:
        tree = parser.parse_args(parsed)
    except (argparse.ArgumentError, draccus.utils.DraccusException) as err:
        raise ConfigError(f"command line: {err}") from err
    return merge_settings(tree, parse_overrides(loose)), words


def config_from_args(args) -> HVDConfig:
    """The run's config from --recipe, --set, --name=value and the short flags (--policy,
    --dataset, --out, --expert-episodes, --short-episodes), later ones winning; with --resume,
    from the run folder."""
    long_forms, words = parse_long_forms(getattr(args, "settings_args", []))
    if "config_path" in words and not args.recipe:
        args.recipe = words["config_path"]
    flags: dict = {}
    if args.out:
        flags["output_dir"] = args.out
    if args.expert_episodes:
        flags["dataset"] = {"expert_episodes": parse_expert_episodes(args.expert_episodes)}
    if getattr(args, "short_episodes", None):
        flags.setdefault("dataset", {})["short_episodes"] = args.short_episodes
    extra = [(long_forms, "command line"), (flags, "command line")]
    if args.resume:
        return _resume_settings(args, extra)
    return resolve_config(args.recipe, args.overrides, args.policy, args.dataset, extra)


def _resume_settings(args, extra: list[tuple[dict, str]]) -> HVDConfig:
    """The config of `--out RUN --resume`: the run folder's settings (its config.json), with
    what may change (RESUME_MAY_CHANGE) taken from the command line; anything else given must
    agree."""
    where = args.recipe or "settings"
    given, shown = layer_settings([(load_recipe(args.recipe), where),
                                   (parse_overrides(args.overrides), "--set"), *extra])
    out = given.pop("output_dir", None)
    if not out:
        raise ConfigError("--resume needs --out RUN, the run folder to continue")
    saved_path = RunFolder(out).config_json
    if not saved_path.is_file():
        fix = ("`hvd-wrap policy --out RUN` continues a run `hvd-wrap critics` wrote: name "
               "that run folder" if getattr(args, "command", None) == "policy"
               else "drop --resume to start a new run")
        raise CheckpointError(f"{saved_path} is missing: {out} is not an hvd-wrap run "
                              f"folder to resume ({fix})")
    try:
        run_config = HVDConfig.from_checkpoint(json.loads(saved_path.read_text()),
                                               where=str(saved_path))
        if run_config.policy.type is None or run_config.dataset.root is None:
            raise KeyError("policy.type" if run_config.policy.type is None else "dataset.root")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError, TypeError, KeyError,
            ConfigError) as err:
        raise CheckpointError(
            f"{saved_path} is damaged ({type(err).__name__}: {err}); it holds the run's settings "
            "(also in checkpoints/<step>/algorithm/hvd.json under 'config'): restore it from a "
            "copy, or start the run again in a new --out") from err
    saved = run_config.to_dict()
    given_policy = dict(given.pop("policy", None) or {})
    given_dataset = dict(given.pop("dataset", None) or {})  # its flags are the run's
    for flag, name, kept in (("--policy", args.policy or given_policy.pop("type", None),
                              run_config.policy.type),
                             ("--dataset", args.dataset or given_dataset.get("root"),
                              run_config.dataset.root)):
        if name and not _same(flag, name, kept):
            raise ConfigError(f"--resume: {flag} {name!r} differs from the run's {kept!r} "
                              f"({saved_path}); drop {flag} or start a new run")
    tree, _ = layer_settings([({**saved, "output_dir": str(out)}, str(saved_path)),
                              ({**given, "policy": given_policy}, where)])
    resumed = HVDConfig.from_dict(tree, where=where, shown=shown)
    changed = sorted(k for k, v in _leaves(resumed.to_dict()).items()
                     if k not in (*RESUME_MAY_CHANGE, "output_dir")
                     and v != _leaves(saved).get(k))
    if changed:
        raise ConfigError(f"--resume: settings {changed} differ from the run's "
                          f"({saved_path}); a resumed run keeps its settings")
    return resumed


def _leaves(tree: dict, prefix: str = "") -> dict:
    """{dotted name: value} of a config's tree (its blocks' settings as block.name)."""
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict) and key in ("policy", "dataset", "wandb"):
            out.update(_leaves(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _same(flag: str, given: str, kept: str) -> bool:
    """Whether --policy / --dataset `given` names what the run was started with, `kept`: the
    same text or path, or a dataset name (toy, wb50, wb50-sim...) and the folder it resolves
    to."""
    if given == kept or Path(given).resolve() == Path(kept).resolve():
        return True
    if flag != "--dataset" or Path(given).exists():
        return False
    try:
        return resolve_dataset(given).resolve() == Path(kept).resolve()
    except DatasetError:
        return False


def run_training(args) -> int:
    """`hvd-wrap train` / `critics` / `policy`: the settings from the command line, then
    training.train (the run folder, its lock, both phases, the summary); its stops and
    failures as exit codes."""
    rank, world = _init_distributed()
    args.resume = getattr(args, "resume", False)
    phases = getattr(args, "phases", PHASES)
    config = config_from_args(args)  # every setting checked: nothing written yet
    check_phase_steps(config, phases)  # before a dataset name may build the dataset
    if rank == 0 and not args.resume:
        _note_the_scale(config)
    safe_name = re.sub(r"[^A-Za-z0-9_.-]+", "_", config.policy.type).strip("_")
    out = Path(config.output_dir
               or f"runs/{safe_name}-{config.method}-{time.strftime('%Y%m%d-%H%M%S')}")
    check_out_folder(out)  # before a dataset name is resolved: that may build the dataset
    root = resolve_dataset(config.dataset.root)
    config = dataclasses.replace(config, output_dir=str(out),
                                 dataset=dataclasses.replace(config.dataset, root=str(root)))
    try:
        run = train(config, resume=args.resume or None, phases=phases, started_by="hvd-wrap")
    except Interrupted as err:
        if err.signal == signal.SIGTERM:
            print(f"hvd-wrap: stopped by SIGTERM: {err}", file=sys.stderr)
            return EXIT_SIGTERM
        print(f"hvd-wrap: {err}", file=sys.stderr)
        return 130
    except NonFiniteLoss as err:
        print(f"hvd-wrap: training stopped: {err}", file=sys.stderr)
        return EXIT_FAILED
    except RunFolderWriteError as err:
        print(f"hvd-wrap: error: {err.strerror}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        if world > 1:
            torch.distributed.destroy_process_group()
    if run.summary is None:  # not rank 0: rank 0 wrote the run folder
        return EXIT_OK
    print(summary_text(run.summary))
    if run.data_report.get("episodes_skipped"):
        print(f"- skipped {run.data_report['episodes_skipped']} episodes shorter than one chunk "
              f"({run.data_report['frames_skipped']} frames; --short-episodes refuse to stop "
              "instead)")
    return EXIT_OK


def _init_distributed() -> tuple[int, int]:
    """Join the processes `accelerate launch` (or torchrun) started, WORLD_SIZE > 1, through
    accelerate (hvd_adapters.distributed.init); (0, 1) for one process."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return 0, 1
    return init_distributed()


def _note_the_scale(config) -> None:
    """The defaults are the paper's scale (30,000 + 50,000 steps, its critic): hours to days on
    a CPU (README, "Full scale", measured there). Say so before the run starts, with the line
    that checks the whole path first (README's quick start)."""
    if config.policy.device != "cpu" or config.critic_steps + config.policy_steps < 20_000:
        return
    print(f"hvd-wrap: note: {config.critic_steps:,} critic + {config.policy_steps:,} policy "
          f"steps (critic_preset {config.critic_preset}) on the CPU are the paper's scale: hours "
          "to days here (README, 'Full scale'); a GPU: --set policy.device=cuda. To check the "
          "whole "
          "path on your data first: --set critic_preset=tiny --set \"policy_options={preset: "
          "tiny}\" --set critic_steps=200 --set policy_steps=200", file=sys.stderr, flush=True)


def list_text() -> str:
    """What `hvd-wrap list` prints: what --policy, --set hierarchy=, --set critic_preset= and
    --recipe can name, with each hierarchy preset's layout."""
    lines = [f"adapters (--policy NAME): {', '.join(sorted(registered_adapters()))}"]
    for family in sorted(ep.name for ep in entry_points(group="hvd_adapters.families")):
        if family == "lerobot":
            lines.append("  lerobot:<type>  any LeRobot 0.6 policy type, fresh (e.g. lerobot:act, "
                         "lerobot:diffusion, lerobot:smolvla, lerobot:pi05)")
            lines.append("  lerobot:/abs/path/to/pretrained_model  your trained LeRobot "
                         "checkpoint (config.json + model.safetensors)")
        else:
            lines.append(f"  {family}:<argument>  (the {family!r} adapter family)")
    example = "{" + ", ".join(f"{k}: '{v}'" for k, v in example_hierarchy(7).items()) + "}"
    lines.append("hierarchies (--set hierarchy=NAME, or your own: --set "
                 f"\"hierarchy={example}\" for a 7-dim action):")
    width = max(len(name) for name in [*HIERARCHY_PRESETS, "flat"])
    for name in sorted(HIERARCHY_PRESETS):
        preset = HIERARCHY_PRESETS[name]
        default = "; the default" if name == DEFAULT_PRESET else ""
        lines.append(f"  {name:<{width}}  {preset.layout()} ({preset.action_dim} action dims"
                     f"{default})")
    lines.append(f"  {'flat':<{width}}  one level holding every action dim (any action size)")
    lines.append(f"critic presets (--set critic_preset=NAME): {', '.join(sorted(CRITIC_PRESETS))}"
                 " (paper: the default, Table 10; tiny: seconds on a CPU)")
    folders: dict[str, list[str]] = {}
    for path in sorted(RECIPES.rglob("*.yaml")):
        folder = str(path.parent.relative_to(RECIPES))
        if folder != "base":  # recipes/base/ holds what recipes start from, not runs of their own
            folders.setdefault(folder, []).append(path.stem)
    if folders:
        lines.append(f"recipes (--recipe {RECIPES}/FOLDER/NAME.yaml):")
        lines.extend(f"  {folder}: {', '.join(names)}" for folder, names in folders.items())
    return "\n".join(lines)


def run_list(_args) -> int:
    try:
        print(list_text(), flush=True)
    except BrokenPipeError:
        # `hvd-wrap list | head`: the reader closed the pipe; what it read is what it asked for.
        # Point stdout at /dev/null so the interpreter's final flush raises nothing either.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return EXIT_OK


def run_explain(args) -> int:
    for what, path in (("run folder", args.run), ("--compare run folder", args.compare)):
        if path is not None and not path.strip():  # Path("") is the current folder
            raise ConfigError(f"explain: the {what} is an empty path (''); name the run folder")
    out = explain(args.run, args.episode, args.compare, args.out)
    print(f"wrote {out}/episode_{args.episode}.png, episode_{args.episode}.csv, stage_weights.csv")
    return EXIT_OK


def run_label(args) -> int:
    out = label_dataset(args.dataset, args.annotations, args.out,
                        parse_expert_episodes(args.truncated_episodes, "--truncated-episodes",
                                              "truncated")
                        if args.truncated_episodes else None)
    print(f"wrote {out}")
    return EXIT_OK


def run_demo(args) -> int:
    """The README's main job (hvd_adapters/sim/demo.py): one task's scarce data, DP trained by
    imitation on the expert part and with HVD, rolled out side by side. Every argument is
    checked before the data are generated."""
    from hvd_adapters.sim import evidence_cell as cell
    from hvd_adapters.sim.demo import run_demo as demo
    from hvd_adapters.sim.tasks import TASKS

    def given(value, default):
        return default if value is None else value

    if args.task not in TASKS:
        raise ConfigError(f"demo: --task {args.task!r} is not a WB-Sim task; one of "
                          f"{sorted(TASKS)}")
    counts = {"--expert-episodes": (args.expert_episodes, 1),
              "--imperfect-episodes": (args.imperfect_episodes, 0),
              "--rollout-episodes": (args.rollout_episodes, 0),
              "--critic-steps": (args.critic_steps, 1), "--policy-steps": (args.policy_steps, 1),
              "--eval-episodes": (args.eval_episodes, 1), "--workers": (args.workers, 1)}
    for flag, (value, least) in counts.items():
        if value is not None and value < least:
            raise ConfigError(f"demo: {flag} must be >= {least}, got {value}")
    episodes = {source: given(n, cell.SCARCE_EPISODES[source]) for source, n in
                enumerate((args.expert_episodes, args.imperfect_episodes, args.rollout_episodes))}
    try:
        demo(Path(args.out), args.task, episodes,
             given(args.critic_steps, cell.BUDGET["critic_steps"]),
             given(args.policy_steps, cell.BUDGET["policy_steps"]),
             given(args.eval_episodes, cell.EVAL_EPISODES), args.workers, args.seed,
             log=lambda line: print(line, flush=True))
    except RuntimeError as err:  # a run failed: the message names its log
        print(f"hvd-wrap demo: {err}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hvd-wrap", description="Retrain an imitation-learning policy with HVD.")
    sub = parser.add_subparsers(dest="command", parser_class=_HelpListsSettings)
    train_p = sub.add_parser("train", help="train critics then the policy (the default command)")
    add_train_arguments(train_p)
    train_p.set_defaults(func=run_training)
    critics_p = sub.add_parser("critics", help="phase 1 only: train the critics and stop "
                               "(continue with `hvd-wrap policy --out RUN`)")
    add_train_arguments(critics_p)
    critics_p.set_defaults(func=run_training, phases=("critics",))
    policy_p = sub.add_parser("policy", help="phase 2 of a run whose critics are trained: "
                              "the same as `train --out RUN --resume`")
    policy_p.add_argument("--out", required=True, help="the run folder `hvd-wrap critics` wrote")
    policy_p.set_defaults(func=run_training, resume=True, policy=None, dataset=None,
                          recipe=None, overrides=[], expert_episodes=None,
                          short_episodes=None, settings_args=[])
    sub.add_parser("list", help="registered adapters and presets").set_defaults(func=run_list)
    label_p = sub.add_parser("label", help="per-step rewards from subtask annotations")
    label_p.add_argument("dataset", help="LeRobot v3 folder")
    label_p.add_argument("--annotations", required=True,
                         help="JSON, one entry per episode (every episode): {episode_index: "
                         "{stage_end_frames: [...], stage_scores: [...], truncated: bool}}; "
                         "frames counted from the episode's first (0), scores 0 / 0.5 / 1; "
                         "reward = the stage's score on its end frame, -0.001 elsewhere "
                         "(docs/BRING_YOUR_OWN_POLICY.md, 'Your dataset')")
    label_p.add_argument("--out", required=True, help="folder for the labelled copy")
    label_p.add_argument("--truncated-episodes", default=None, metavar="0,3",
                         help="episodes (episode_index) whose recording stopped while the task "
                         "went on: their last frame is written not-done. Every other episode "
                         "ends done, a failure or time-out included (its task is over)")
    label_p.set_defaults(func=run_label)
    explain_p = sub.add_parser("explain",
                               help="per-level weights over an episode (Fig. 5, Table 11)")
    explain_p.add_argument("run", help="an HVD run folder")
    explain_p.add_argument("--episode", type=int, default=0, help="episode index in the run's data")
    explain_p.add_argument("--compare", help="a flat-critic run on the same data, drawn beside")
    explain_p.add_argument("--out", help="where to write (default RUN/explain)")
    explain_p.set_defaults(func=run_explain)
    demo_p = sub.add_parser("demo", help="the main job: on one simulated task's scarce data, DP by "
                            "imitation (expert part) and with HVD, side by side")
    # left out, each count is the evidence benchmark's cell's (hvd_adapters/sim/evidence_cell.py,
    # read when the demo runs: importing WB-Sim here would slow every command)
    cell = "default: the evidence benchmark's cell's, hvd_adapters/sim/evidence_cell.py"
    demo_p.add_argument("--out", default="runs/demo")
    demo_p.add_argument("--task", default="CupUpright", help="a WB-Sim task")
    demo_p.add_argument("--expert-episodes", type=int, help=f"expert episodes ({cell})")
    demo_p.add_argument("--imperfect-episodes", type=int,
                        help=f"imperfect teleoperation episodes ({cell})")
    demo_p.add_argument("--rollout-episodes", type=int,
                        help=f"policy rollout episodes, failures and partial successes ({cell})")
    demo_p.add_argument("--critic-steps", type=int, help=cell)
    demo_p.add_argument("--policy-steps", type=int, help=cell)
    demo_p.add_argument("--eval-episodes", type=int, help=cell)
    demo_p.add_argument("--workers", type=int, default=2, help="runs at a time, one thread each")
    demo_p.add_argument("--seed", type=int, default=0,
                        help="the training seed (0: the evidence benchmark's tuning seed); the "
                        "data are the benchmark's whatever it is")
    demo_p.set_defaults(func=run_demo)
    from hvd_adapters.export import register as register_export

    register_export(sub)
    try:
        from hvd_adapters.sim.commands import register as register_sim
    except ImportError:
        register_sim = None
    if register_sim is not None:
        register_sim(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    # peft 0.22 warns on every import that transformers < 5.6 support is deprecated; LeRobot
    # 0.6 pins transformers 5.5, so the warning says nothing a user can act on.
    warnings.filterwarnings("ignore", message="Support for Transformers < 5.6",
                            category=FutureWarning)
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in SUBCOMMANDS and argv[0] not in ("-h", "--help"):
        argv = ["train", *argv]  # `hvd-wrap --policy X --dataset Y` is the main form
    # lerobot-train's --resume=true / --resume=false: our --resume flag, or none
    argv = [a for a in argv if a != "--resume=false"]
    argv = ["--resume" if a == "--resume=true" else a for a in argv]
    parser = build_parser()
    args, settings_args = parser.parse_known_args(argv)
    if settings_args and args.command in ("train", "critics"):
        args.settings_args = settings_args  # --name=value: parsed by draccus (run_training)
    elif settings_args:
        parser.error(f"unrecognized arguments: {' '.join(settings_args)}")
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.func(args)
    except BAD_INPUT as err:
        print(f"hvd-wrap: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:  # Ctrl-C while loading, or a second one during training
        print("hvd-wrap: interrupted; a run folder keeps its newest complete checkpoint "
              "(`--resume` continues it)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
