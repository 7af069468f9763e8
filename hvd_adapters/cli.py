"""hvd-wrap: retrain an IL policy with HVD from the command line.

    hvd-wrap --policy dp --dataset PATH            # both phases, writes a run folder
    hvd-wrap train --policy dp --dataset PATH ...  # the same, spelled out
    hvd-wrap list                                  # registered adapters and presets
    hvd-wrap label DATASET --annotations FILE --out DIR
    hvd-wrap demo                                  # the README's main job

Exit codes: 0 success, 2 bad input (nothing written), 1 a failure during training.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import yaml

from hvd_adapters.adapter import AdapterError, registered_adapters
from hvd_adapters.config import ConfigError, HVDConfig
from hvd_adapters.critics.networks import CRITIC_PRESETS
from hvd_adapters.data.offline import DatasetError, load_lerobot_dataset
from hvd_adapters.hierarchy import PRESETS as HIERARCHY_PRESETS
from hvd_adapters.hierarchy import HierarchyError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
DATA_HOME = Path(os.environ.get("HVD_DATA_HOME", Path.home() / ".cache" / "hvd_adapters"))
BAD_INPUT = (ConfigError, DatasetError, HierarchyError, AdapterError, FileExistsError,
             FileNotFoundError)
SUBCOMMANDS = ("train", "list", "label", "demo", "make-dataset", "eval", "stats")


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
            from hvd_adapters.data.toy import make_toy_dataset

            make_toy_dataset(local, overwrite=True)
        return local
    if name.startswith("wb50-sim"):
        try:
            from hvd_adapters.sim.dataset import resolve_sim_dataset
        except ImportError as err:
            raise DatasetError(f"{name}: the simulator is not installed ({err})") from err
        return resolve_sim_dataset(name, DATA_HOME)
    raise DatasetError(
        f"dataset {name!r} is neither a folder nor a known name (wb50, wb50-sim, toy)"
    )


def load_recipe(path: str | None) -> dict:
    if path is None:
        return {}
    file = Path(path)
    if not file.is_file():
        raise ConfigError(f"recipe {path} does not exist")
    try:
        data = yaml.safe_load(file.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"recipe {path} is not valid YAML: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"recipe {path} must be a mapping of settings, got {type(data).__name__}")
    return data


def parse_overrides(items: list[str]) -> dict:
    """--set key=value (value parsed as YAML: numbers, bools, lists, dicts)."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: write key=value")
        key, value = item.split("=", 1)
        target = out
        parts = key.split(".")
        for part in parts[:-1]:
            target = target.setdefault(part, {})
        target[parts[-1]] = yaml.safe_load(value)
    return out


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", help="registered adapter name (see `hvd-wrap list`)")
    parser.add_argument("--dataset", help="LeRobot v3 folder, or wb50 / wb50-sim / toy")
    parser.add_argument("--recipe", help="YAML recipe (settings of HVDConfig, policy, dataset)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="override a setting (repeatable)")
    parser.add_argument("--out", help="run folder (default runs/<policy>-<method>-<time>)")
    parser.add_argument("--expert-episodes", help="comma-separated expert episode indices, for "
                        "datasets without a 'source' column")


def build_config(args) -> tuple[str, str, HVDConfig, dict]:
    recipe = load_recipe(args.recipe)
    settings = _merge(recipe, parse_overrides(args.overrides))
    policy = args.policy or settings.pop("policy", None)
    settings.pop("policy", None)
    dataset = args.dataset or settings.pop("dataset", None)
    settings.pop("dataset", None)
    if not policy:
        raise ConfigError(f"no policy given; pass --policy, one of {sorted(registered_adapters())}")
    if policy not in registered_adapters():
        raise AdapterError(
            f"unknown policy {policy!r}; registered adapters: {sorted(registered_adapters())}"
        )
    if not dataset:
        raise ConfigError("no dataset given; pass --dataset PATH (or wb50, wb50-sim, toy)")
    config = HVDConfig.from_dict(settings, where=args.recipe or "settings")
    return policy, dataset, config, settings


def run_training(args) -> int:
    from hvd_adapters.wrap import HVDPolicy

    started = time.perf_counter()
    policy_name, dataset_name, config, settings = build_config(args)
    experts = ([int(x) for x in args.expert_episodes.split(",")] if args.expert_episodes else None)
    root = resolve_dataset(dataset_name)
    data = load_lerobot_dataset(root, expert_episodes=experts)
    policy = HVDPolicy(policy_name, config)
    policy._prepare(data)  # every check (dims, hierarchy) before anything is written
    out = Path(args.out or f"runs/{policy_name}-{config.method}-{time.strftime('%Y%m%d-%H%M%S')}")
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"run folder {out} is not empty; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(
        {"policy": policy_name, "dataset": str(root), **config.to_dict()}, indent=2))
    policy.fit(data, run_dir=out)
    summary = write_summary(out, policy, data, policy_name, root, time.perf_counter() - started)
    print(summary_text(summary))
    return EXIT_OK


def write_summary(out: Path, policy, data, policy_name: str, root: Path, seconds: float) -> dict:
    logs = out / "logs" / "metrics.jsonl"
    records = [json.loads(line) for line in logs.read_text().splitlines()] if logs.exists() else []
    last = {}
    for record in records:
        last[record["phase"]] = record
    summary = {
        "policy": policy_name, "dataset": str(root), "method": policy.config.method,
        "hierarchy": policy.hierarchy.to_dict(),
        "frames": data.num_frames, "episodes": data.num_episodes,
        "composition": data.composition(),
        "critic_steps": policy.config.critic_steps if policy.config.method == "hvd" else 0,
        "policy_steps": policy.config.policy_steps,
        "last_critic_log": last.get("critics"), "last_policy_log": last.get("policy"),
        "weights": policy.weight_stats,
        "seconds": round(seconds, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "checkpoint": str(out / "checkpoints"),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "summary.md").write_text(summary_text(summary) + "\n")
    return summary


def summary_text(s: dict) -> str:
    lines = [f"# HVD run: {s['policy']} / {s['method']}", "",
             f"- dataset: {s['dataset']} ({s['frames']} frames, {s['episodes']} episodes)"]
    for source, c in s["composition"].items():
        lines.append(f"  - {source}: {c['episodes']} episodes, {c['frame_share']:.1%} of frames")
    lines.append(f"- steps: critics {s['critic_steps']}, policy {s['policy_steps']}")
    if s["last_critic_log"]:
        c = s["last_critic_log"]
        lines.append(f"- critics: L_Q {c['loss_q']:.4f}, L_V {c['loss_v']:.4f}, "
                     f"{c['samples_per_s']:.0f} samples/s")
    if s["weights"]:
        lines.append(f"- weights (clipped {s['weights']['fraction_clipped']:.1%}):")
        for name, lvl in s["weights"]["levels"].items():
            by = ", ".join(f"{k} {v:.3f}" for k, v in lvl["weight_mean_by_source"].items())
            lines.append(f"  - {name}: mean {lvl['weight_mean']:.3f} +- {lvl['weight_std']:.3f} "
                         f"(by source: {by})")
    if s["last_policy_log"]:
        p = s["last_policy_log"]
        lines.append(f"- policy: loss {p['loss']:.4f} (L_RL {p['loss_rl']:.4f}, L_BC "
                     f"{p['loss_bc']:.4f}), {p['samples_per_s']:.0f} samples/s")
    lines.append(f"- time {s['seconds']} s, peak memory {s['peak_rss_mb']} MB")
    lines.append(f"- checkpoints: {s['checkpoint']}")
    return "\n".join(lines)


def run_list(_args) -> int:
    print("adapters:", ", ".join(sorted(registered_adapters())))
    print("hierarchy presets:", ", ".join([*sorted(HIERARCHY_PRESETS), "flat"]))
    print("critic presets:", ", ".join(sorted(CRITIC_PRESETS)))
    return EXIT_OK


def run_label(args) -> int:
    from hvd_adapters.data.labeling import label_dataset

    out = label_dataset(args.dataset, args.annotations, args.out)
    print(f"wrote {out}")
    return EXIT_OK


def run_demo(args) -> int:
    """The README's main job on the embedded default dataset."""
    from hvd_adapters.data.toy import make_toy_dataset

    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty; choose another --out")
    data_root = make_toy_dataset(out / "data" / "toy", overwrite=True)
    common = ["--set", "critic_preset=cpu", "--set", "chunk_size=8", "--set",
              f"critic_steps={args.critic_steps}", "--set", f"policy_steps={args.policy_steps}",
              "--set", "log_every=50"]
    parser = build_parser()
    code = EXIT_OK
    for method in ("il_expert", "hvd"):
        run_args = parser.parse_args(["train", "--policy", "dp", "--dataset", str(data_root),
                                      "--out", str(out / method), "--set", f"method={method}",
                                      *common])
        code = max(code, run_training(run_args))
    return code


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hvd-wrap", description="Retrain an imitation-learning policy with HVD.")
    sub = parser.add_subparsers(dest="command")
    train_p = sub.add_parser("train", help="train critics then the policy (the default command)")
    add_train_arguments(train_p)
    train_p.set_defaults(func=run_training)
    sub.add_parser("list", help="registered adapters and presets").set_defaults(func=run_list)
    label_p = sub.add_parser("label", help="per-step rewards from subtask annotations")
    label_p.add_argument("dataset", help="LeRobot v3 folder")
    label_p.add_argument("--annotations", required=True,
                         help="JSON: {episode_index: {stage_end_frames: [...], stage_scores: [...]}}")
    label_p.add_argument("--out", required=True, help="folder for the labelled copy")
    label_p.set_defaults(func=run_label)
    demo_p = sub.add_parser("demo", help="the main job: IL vs HVD with DP on the embedded dataset")
    demo_p.add_argument("--out", default="runs/demo")
    demo_p.add_argument("--critic-steps", type=int, default=400)
    demo_p.add_argument("--policy-steps", type=int, default=400)
    demo_p.set_defaults(func=run_demo)
    try:
        from hvd_adapters.sim.commands import register as register_sim
    except ImportError:
        register_sim = None
    if register_sim is not None:
        register_sim(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in SUBCOMMANDS and argv[0] not in ("-h", "--help"):
        argv = ["train", *argv]  # `hvd-wrap --policy X --dataset Y` is the main form
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.func(args)
    except BAD_INPUT as err:
        print(f"hvd-wrap: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
