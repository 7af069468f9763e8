"""``hvd-wrap`` sub-commands of WB-Sim: ``make-dataset``, ``eval``, ``stats``.

The lead's ``hvd_adapters/cli.py`` calls ``register(subparsers)``; every handler is
``func(args) -> int`` (exit code).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DATASET_NAMES = ("wb50-sim",)


class _CheckpointPolicyFactory:
    """Picklable factory loading a trained policy in every worker process; `guidance`:
    HVDPolicy.configure_guidance overrides (eval's --guidance-* flags)."""

    def __init__(self, path: str, guidance: dict | None = None):
        self.path = path
        self.guidance = guidance or {}

    def __call__(self):
        import warnings

        # the same peft import-time FutureWarning hvd_adapters.cli.main silences
        warnings.filterwarnings("ignore", message="Support for Transformers < 5.6",
                                category=FutureWarning)
        from hvd_adapters.wrap import load_policy_for_rollout

        policy = load_policy_for_rollout(self.path)
        return policy.configure_guidance(**self.guidance) if self.guidance else policy


def _guidance_overrides(args) -> dict:
    return {key: value for key, value in (
        ("samples", args.guidance_samples), ("rule", args.guidance_rule),
        ("temperature", args.guidance_temperature), ("level", args.guidance_level),
        ("critics", args.guidance_critics)) if value is not None}


def check_policy_fits_sim(path: str, guidance: dict | None = None) -> None:
    """Load the trained policy once here (a damaged or foreign checkpoint is named now, not
    inside a worker) and refuse one whose state / action dims are not WB-Sim's."""
    from hvd_adapters.adapter import AdapterError
    from hvd_adapters.sim.env import STATE_DIM
    from hvd_adapters.sim.robot import ACTION_DIM
    from hvd_adapters.wrap import load_policy_for_rollout

    policy = load_policy_for_rollout(path)
    if guidance:  # bad guidance settings, or a run without critics, are refused here
        policy.configure_guidance(**guidance)
        if policy.config.guidance_samples > 1:
            policy.guidance_scorer()
    spec = policy.adapter.spec
    if (spec.state_dim, spec.action_dim) != (STATE_DIM, ACTION_DIM):
        raise AdapterError(
            f"{path}: the policy reads a state of {spec.state_dim} dims and writes actions of "
            f"{spec.action_dim}, but WB-Sim's state has {STATE_DIM} dims and its action "
            f"{ACTION_DIM} (r1_21dof); evaluate a policy trained on a WB-Sim dataset "
            "(`hvd-wrap make-dataset wb50-sim` or --dataset wb50-sim)")


def _tasks(arg: str | None):
    return None if not arg else [t.strip() for t in arg.split(",") if t.strip()]


def _size(value: str) -> str | int:
    from hvd_adapters.sim.dataset import SIZES

    if value.isdigit():
        return int(value)
    if value not in SIZES:
        raise argparse.ArgumentTypeError(
            f"{value!r}: use one of {', '.join(SIZES)} or a number of expert episodes")
    return value


def _episode_counts(value: str) -> dict[int, int]:
    try:
        pairs = [item.split("=") for item in value.split(",") if item]
        return {int(source): int(count) for source, count in pairs}
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"{value!r}: write source=count pairs, e.g. 0=20,1=21,2=59") from err


def _image_size(value: str) -> tuple[int, int]:
    try:
        height, width = (int(v) for v in value.lower().split("x"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{value!r}: write HEIGHTxWIDTH, e.g. 96x96") from err
    if height < 1 or width < 1:
        raise argparse.ArgumentTypeError(f"{value!r}: height and width must be >= 1")
    return height, width


def _error(message: str) -> int:
    """A user error: one `hvd-wrap: error:` line, exit 2 (as hvd_adapters.cli.main reports)."""
    print(f"hvd-wrap: error: {message}", file=sys.stderr)
    return 2


def cmd_make_dataset(args) -> int:
    from hvd_adapters.sim.dataset import make_dataset

    if args.name not in DATASET_NAMES:
        return _error(f"unknown dataset {args.name!r}; this command generates {DATASET_NAMES}. "
                      "The real WB-50 is not generated: place a local LeRobot v3 copy and pass "
                      "its path.")
    try:
        make_dataset(
            args.out,
            size=args.size,
            tasks=_tasks(args.tasks),
            seed=args.seed,
            cameras=args.cameras,
            point_cloud=args.point_cloud,
            perturbations=tuple(args.perturbations.split(",")) if args.perturbations else (),
            image_size=args.image_size,
            overwrite=args.overwrite,
            episodes_per_source=args.episodes_per_source,
        )
    except (FileExistsError, ValueError) as e:
        return _error(str(e))
    return 0


def cmd_eval(args) -> int:
    from hvd_adapters.sim.env import TASK_NAMES
    from hvd_adapters.sim.evaluate import ScriptedPolicyFactory, evaluate, write_report

    for flag, value in (("--episodes", args.episodes), ("--workers", args.workers),
                        ("--max-steps", args.max_steps), ("--batch-size", args.batch_size)):
        if value is not None and value < 1:
            return _error(f"{flag} must be >= 1, got {value}")
    unknown = [t for t in _tasks(args.tasks) or () if t not in TASK_NAMES]
    if unknown:
        return _error(f"--tasks: {unknown} are not WB-Sim tasks; known: {', '.join(TASK_NAMES)}")
    guidance = _guidance_overrides(args)
    if args.policy_checkpoint:
        # before any worker starts a rollout
        check_policy_fits_sim(args.policy_checkpoint, guidance)
        factory = _CheckpointPolicyFactory(args.policy_checkpoint, guidance)
    else:
        if guidance:
            return _error("--guidance-* flags guide a trained policy (--policy-checkpoint), not "
                          "a scripted source")
        factory = ScriptedPolicyFactory(args.policy, seed=args.seed)
    report = evaluate(
        factory,
        tasks=_tasks(args.tasks),
        episodes_per_task=args.episodes,
        perturbations=tuple(p for p in args.perturbations.split(",") if p),
        num_workers=args.workers,
        seed=args.seed,
        max_steps=args.max_steps,
        batch_size=args.batch_size,
    )
    if guidance:
        report["config"]["guidance"] = guidance
    from hvd_adapters import checkpoint as ckpt  # torch: loaded by the commands that need it

    run = Path(args.policy_checkpoint) if args.policy_checkpoint else None
    in_run = run is not None and (run / ckpt.SUMMARY_JSON).is_file() and not guidance
    out = Path(args.out) if args.out else (run / ckpt.EVAL_REPORT_JSON if in_run
                                           else Path(ckpt.EVAL_REPORT_JSON))
    write_report(report, out)
    if in_run:
        from hvd_adapters.report import add_evaluation

        add_evaluation(run, report)  # the run's one-page summary shows the evaluation
    print(f"wrote {out}")
    return 0


def cmd_stats(args) -> int:
    from hvd_adapters.config import ConfigError
    from hvd_adapters.data.complexity import dataset_stats, format_stats, plot_stats
    from hvd_adapters.data.episodes import parse_expert_episodes
    from hvd_adapters.data.offline import check_local_files

    if not args.dataset.strip():  # Path("") is the current folder: not what was meant
        return _error("the dataset path is empty (''); pass the dataset's root folder")
    root = Path(args.dataset)
    if not (root / "meta" / "info.json").is_file():
        return _error(f"{root} is not a LeRobotDataset v3 folder (meta/info.json is missing); "
                      "pass the dataset's root folder")
    try:
        check_local_files(root)
        experts = parse_expert_episodes(args.expert_episodes)
        stats = dataset_stats(root, expert_episodes=experts)
    except (ConfigError, ValueError, FileNotFoundError) as e:  # DatasetError too
        return _error(str(e))
    except KeyError as e:  # a missing column: KeyError's str() quotes its message
        return _error(e.args[0] if e.args else repr(e))
    print(format_stats(stats))
    if args.plot:
        print(f"wrote {plot_stats(stats, args.plot)}")
    if args.json:
        Path(args.json).write_text(json.dumps(stats, indent=1))
        print(f"wrote {args.json}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("make-dataset", help="generate the wb50-sim dataset (LeRobot v3)")
    p.add_argument("name", choices=DATASET_NAMES)
    p.add_argument("--size", type=_size, default="tiny",
                   help="tiny, small, full, or a number of expert episodes per task")
    p.add_argument("--out", required=True, help="dataset root to create")
    p.add_argument("--tasks", default=None, help="comma-separated task names (default: all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cameras", action="store_true", help="record head + wrist RGB images")
    p.add_argument("--point-cloud", action="store_true", help="record head-camera point clouds")
    p.add_argument("--image-size", type=_image_size, default=(96, 128), metavar="HxW",
                   help="every camera's image size (default 96x128)")
    p.add_argument("--perturbations", default="pose,object,distractor")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--episodes-per-source", type=_episode_counts, default=None,
                   metavar="0=N,1=N,2=N",
                   help="fixed episodes per task of each source (0 expert, 1 imperfect teleop, "
                        "2 rollout) instead of WB-50's composition; --size is then ignored")
    p.set_defaults(func=cmd_make_dataset)

    p = subparsers.add_parser("eval", help="roll a policy out on WB-Sim and report SR / score")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--policy-checkpoint", default=None, help="trained policy directory")
    g.add_argument(
        "--policy",
        default="expert",
        choices=("expert", "teleop", "stand-in"),
        help="a scripted source (privileged; for reference numbers)",
    )
    p.add_argument("--tasks", default=None)
    p.add_argument("--episodes", type=int, default=50, help="episodes per task")
    p.add_argument("--max-steps", type=int, default=None,
                   help="cut every episode after this many steps (default: the task's limit)")
    p.add_argument("--perturbations", default="pose,object,distractor")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=1, metavar="N",
                   help="a trained policy rolls out N episodes per worker at a time, in "
                   "lockstep, sampling them in one backbone call per replan (default 1: one "
                   "at a time; the scripted sources always step one)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON report path (default eval_report.json; "
                   "with --guidance-* flags: eval_report.json in the working folder)")
    g = p.add_argument_group("critic-guided inference (override the run's guidance_* settings)")
    g.add_argument("--guidance-samples", type=int, default=None, metavar="N",
                   help="candidate chunks the critic chooses among per replan (1: off)")
    g.add_argument("--guidance-rule", choices=("argmax", "softmax"), default=None)
    g.add_argument("--guidance-temperature", type=float, default=None, metavar="T",
                   help="of the softmax rule: p ~ exp(A / T)")
    g.add_argument("--guidance-level", choices=("whole", "hierarchical"), default=None)
    g.add_argument("--guidance-critics", default=None, metavar="RUN",
                   help="score with this run's critics (for a policy trained without them)")
    p.set_defaults(func=cmd_eval)

    p = subparsers.add_parser("stats", help="composition and task-complexity metrics of a dataset")
    p.add_argument("dataset", help="LeRobot v3 dataset root")
    p.add_argument("--expert-episodes", default=None, metavar="0,1,5",
                   help="for a dataset without a 'source' column: the expert episodes' "
                   "episode_index values (as for training); without either, every episode is "
                   "'unlabelled'")
    p.add_argument("--plot", default=None, help="write a PNG here")
    p.add_argument("--json", default=None, help="write the statistics as JSON here")
    p.set_defaults(func=cmd_stats)


def main(argv=None) -> int:
    """Stand-alone entry (``python -m hvd_adapters.sim.commands ...``) until cli.py wires it."""
    parser = argparse.ArgumentParser(prog="wbsim")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
