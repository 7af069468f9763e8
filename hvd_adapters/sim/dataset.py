"""Episode collection (the rollout hook) and the ``wb50-sim`` LeRobotDataset v3 writer.

``rollout_episode(env, policy, ...)`` runs any object with ``reset()`` and
``select_action(obs) -> action[21]`` (scripted sources are bound to the env first) and returns
the episode's arrays, labelled with the rubric rewards the env emits (0 / 0.5 / 1 at the step a
stage ends, -0.001 on every other step) and, for a policy that says which mistake each action
makes (the scripted sources' ``mistake``), the ground truth of every frame.

``make_dataset(root, size=...)`` generates the WB-50 composition by frames (43.7 % expert,
14.6 % imperfect teleoperation, 41.7 % rollouts) for each task and writes it with LeRobot's own
``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize`` into a temporary
folder that is renamed onto ``root`` only once complete. Every imperfect-teleop and rollout
episode branches from an expert episode of its task: same env seed, the expert's states and
actions frame for frame up to its first mistake.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from hvd_adapters.folders import mark_folder, refuse_overwrite
from hvd_adapters.sim import robot as R
from hvd_adapters.sim.env import STATE_DIM, STATE_LAYOUT, TASK_NAMES, WBSimEnv
from hvd_adapters.sim.expert import SOURCES, ExpertTrace

FPS = 10
REPO_ID = "local/wb50-sim"
COMPOSITION = {0: 0.437, 1: 0.146, 2: 0.417}  # WB-50 by frames (paper App. B.7)
SOURCE_NAMES = {0: "expert", 1: "imperfect_teleop", 2: "policy_rollout"}
# expert episodes per task; imperfect and rollout episodes follow the composition by frames
SIZES = {"tiny": 1, "small": 30, "full": 100}
EPISODES_FILE = "meta/wbsim_episodes.json"
# The dataset's format and content: a copy written by another version is regenerated, not
# reused (resolve_sim_dataset). 2: sources branch from expert episodes; error_corrected column;
# per-episode branch_of / branch_frame / mistake ranges. 3: one episode per expert episode and
# source branches from it, the others start in scenes of their own (BRANCHES_PER_EXPERT).
GENERATOR_VERSION = 3
# How many episodes of each imperfect source branch from one expert episode. A branching
# episode repeats its expert's scene, so it adds a contrast at one state (the expert's action
# against a mistaken one: what per-part credit is measured on) but no new scene; the others
# start in scenes of their own. With every episode branching, the scarce regime's 80 episodes
# of a task held 10 scenes, and imitation and HVD alike succeeded 0.00-0.03 on Cup Upright's
# perturbed rollouts (benchmarks/results/evidence_scarce_report.json).
BRANCHES_PER_EXPERT = 1


def _names(prefix: str, n: int) -> list[str]:
    return [f"{prefix}_{k}" for k in range(n)]


def state_names() -> list[str]:
    names = ["base_x", "base_y", "base_yaw", "torso_1", "torso_2", "torso_3", "torso_4"]
    names += _names("left_arm", 6) + ["left_gripper"] + _names("right_arm", 6) + ["right_gripper"]
    names += ["base_vx", "base_vy", "base_wz", "left_holding", "right_holding"]
    for k in range(4):
        names += [f"point{k}_x", f"point{k}_y", f"point{k}_z"]
    names += ["axis_x", "axis_y", "axis_z"] + _names("task_scalar", 4)
    names += [f"task_{t}" for t in TASK_NAMES]
    assert len(names) == STATE_DIM and STATE_LAYOUT["task_onehot"].stop == STATE_DIM
    return names


def action_names() -> list[str]:
    return (
        ["base_vx", "base_vy", "base_wz"]
        + _names("torso", 4)
        + _names("left_arm", 6)
        + ["left_gripper"]
        + _names("right_arm", 6)
        + ["right_gripper"]
    )


def dataset_features(
    cameras: bool = False,
    point_cloud: bool = False,
    image_size: tuple[int, int] = (96, 128),
    n_points: int = 1024,
) -> dict:
    """LeRobot feature spec of a wb50-sim dataset."""
    feats: dict[str, dict] = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": state_names()},
        "action": {"dtype": "float32", "shape": (R.ACTION_DIM,), "names": action_names()},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "source": {"dtype": "int64", "shape": (1,), "names": None},
        "stage": {"dtype": "int64", "shape": (1,), "names": None},
        "error_part": {"dtype": "int64", "shape": (1,), "names": None},
        "error_corrected": {"dtype": "int64", "shape": (1,), "names": None},
    }
    h, w = image_size
    if cameras:
        for cam in ("head", "left_wrist", "right_wrist"):
            feats[f"observation.images.{cam}"] = {
                "dtype": "image",
                "shape": (h, w, 3),
                "names": ["height", "width", "channels"],
            }
    if point_cloud:
        feats["observation.point_cloud"] = {
            "dtype": "float32",
            "shape": (n_points, 6),
            "names": None,
        }
    return feats


def rollout_episode(
    env: WBSimEnv, policy: Any, seed: int, source: int = 2, max_steps: int | None = None
) -> dict[str, Any]:
    """Roll out ``policy`` for one episode and return its arrays and outcome.

    ``policy`` is any object with ``reset()`` and ``select_action(obs) -> np.ndarray[21]``;
    one with ``bind(env)`` (the privileged scripted sources) is bound first. One with a
    ``mistake`` attribute (read after each action: None, or an object with ``kind``, ``part``
    and ``corrected``) labels its frames: ``error_part`` / ``error_corrected`` per frame (-1
    where no mistake is made) and ``mistakes``, one range of frames per mistake.
    """
    if hasattr(policy, "bind"):
        policy.bind(env)
    obs, info = env.reset(seed=seed)
    policy.reset()
    keys = list(obs)
    buf: dict[str, list] = {k: [] for k in keys}
    actions, rewards, dones, stages, frame_mistakes = [], [], [], [], []
    # an episode may outlast the time limit by a step or two to emit pending stage rewards
    limit = (max_steps or env.max_steps) + env.task.n_stages + 1
    for _ in range(limit):
        a = np.asarray(policy.select_action(obs), dtype=np.float32)  # env.step validates
        for k in keys:
            buf[k].append(obs[k])
        stages.append(info["stage"])
        frame_mistakes.append(getattr(policy, "mistake", None))
        obs, r, term, trunc, info = env.step(a)
        actions.append(a.reshape(R.ACTION_DIM))
        rewards.append(r)
        # a time-out is the end of a fixed-horizon task, as a success or a failure is: the
        # dataset marks it done so the stage score it pays enters the critic's targets
        # (docs/ARCHITECTURE.md "The method, precisely", item 1); the env keeps gymnasium's
        # terminated / truncated split for whoever steps it
        dones.append(bool(term or trunc))
        if term or trunc:
            break
    mistakes, error_part, error_corrected = _mistake_ranges(frame_mistakes)
    ep = {k: np.stack(v) for k, v in buf.items()}
    ep.update(
        action=np.stack(actions),
        reward=np.asarray(rewards, np.float32),
        done=np.asarray(dones, bool),
        stage=np.asarray(stages, np.int64),
        error_part=error_part,
        error_corrected=error_corrected,
        source=int(source),
        task=env.task.name,
        prompt=env.task.prompt,
        seed=int(seed),
        success=bool(info["success"]),
        score=float(info["score"]),
        stage_scores=list(info["stage_scores"]),
        stage_end_steps=list(info["stage_end_steps"]),
        length=len(actions),
        mistakes=mistakes,
        branch_frame=mistakes[0]["start"] if mistakes else None,
    )
    return ep


def _mistake_ranges(frame_mistakes: list) -> tuple[list[dict], np.ndarray, np.ndarray]:
    """Per-frame mistakes -> one range per run of frames making the same mistake, and the
    per-frame ``error_part`` / ``error_corrected`` columns. A mistake the episode ends inside
    was not corrected, whatever its source meant to do."""
    n = len(frame_mistakes)
    ranges: list[dict] = []
    for t, m in enumerate(frame_mistakes):
        if m is None:
            continue
        if ranges and ranges[-1]["end"] == t and frame_mistakes[t - 1] is m:
            ranges[-1]["end"] = t + 1
        else:
            ranges.append({"kind": m.kind, "part": int(m.part), "start": t, "end": t + 1,
                           "corrected": bool(m.corrected)})
    error_part = np.full(n, -1, np.int64)
    error_corrected = np.full(n, -1, np.int64)
    for r in ranges:
        r["corrected"] = r["corrected"] and r["end"] < n
        error_part[r["start"]:r["end"]] = r["part"]
        error_corrected[r["start"]:r["end"]] = int(r["corrected"])
    return ranges, error_part, error_corrected


def _write_episode(ds, ep: dict[str, Any]) -> None:
    n = ep["length"]
    img_keys = [k for k in ep if k.startswith("observation.images.")]
    for t in range(n):
        frame = {
            "observation.state": ep["observation.state"][t].astype(np.float32),
            "action": ep["action"][t],
            "next.reward": np.array([ep["reward"][t]], np.float32),
            "next.done": np.array([ep["done"][t]], bool),
            "source": np.array([ep["source"]], np.int64),
            "stage": np.array([ep["stage"][t]], np.int64),
            "error_part": np.array([ep["error_part"][t]], np.int64),
            "error_corrected": np.array([ep["error_corrected"][t]], np.int64),
            "task": ep["prompt"],
        }
        for k in img_keys:
            frame[k] = ep[k][t]
        if "observation.point_cloud" in ep:
            frame["observation.point_cloud"] = ep["observation.point_cloud"][t].astype(np.float32)
        ds.add_frame(frame)
    ds.save_episode()


def _episode_summary(ep: dict[str, Any], index: int) -> dict[str, Any]:
    return {
        k: ep[k]
        for k in (
            "task",
            "source",
            "seed",
            "policy_seed",
            "success",
            "score",
            "stage_scores",
            "stage_end_steps",
            "length",
            "branch_of",
            "branch_frame",
            "mistakes",
        )
    } | {"episode_index": index}


def _episode_seed(seed: int, task_index: int, source: int, k: int) -> int:
    """Distinct for every (dataset seed, task, source, episode k)."""
    return seed * 1_000_003 + task_index * 100_000 + source * 10_000 + k


def collect(
    tasks=None,
    size: str | int = "tiny",
    seed: int = 0,
    cameras: bool = False,
    point_cloud: bool = False,
    perturbations=("pose", "object", "distractor"),
    image_size=(96, 128),
    n_points: int = 1024,
    sink=None,
    log=print,
    episodes_per_source: dict[int, int] | None = None,
) -> list[dict]:
    """Generate episodes with the WB-50 composition; ``sink(ep)`` receives each episode (the
    writer), the summaries are returned. Episode k < BRANCHES_PER_EXPERT x (the task's expert
    episodes) of the imperfect or rollout source branches from expert episode k mod (the
    task's expert episodes): it resets the env with that episode's seed and follows it up to
    its first mistake; a later episode (or any, without expert episodes of the task) resets
    the env with its own policy seed, a scene no other episode has. Policy seeds (source s,
    task t, episode k) are distinct, so a dataset with fewer episodes of a source holds the
    first ones of a larger one (branching from the same experts).

    ``episodes_per_source`` {source: count} replaces the composition by fixed episode counts per
    task (the expert-fraction study of Table 14); ``size`` is then ignored."""
    if episodes_per_source is not None:
        bad = {k: v for k, v in episodes_per_source.items() if k not in SOURCES or int(v) < 0}
        if bad or not sum(episodes_per_source.values()):
            raise ValueError(
                f"episodes_per_source {episodes_per_source} must map sources {sorted(SOURCES)} "
                "(0 expert, 1 imperfect teleop, 2 rollout) to counts >= 0, not all 0"
            )
        n_expert = int(episodes_per_source.get(0, 0))
    elif isinstance(size, int):
        n_expert = size
    elif size in SIZES:
        n_expert = SIZES[size]
    else:
        raise ValueError(f"unknown size {size!r}; choose from {sorted(SIZES)} or an int")
    tasks = list(tasks or TASK_NAMES)
    from hvd_adapters.sim.tasks import TASKS

    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ValueError(f"tasks {unknown} are not implemented; available: {sorted(TASKS)}")
    summaries: list[dict] = []
    for ti, task in enumerate(tasks):
        env = WBSimEnv(
            task,
            perturbations=perturbations,
            cameras=cameras,
            point_cloud=point_cloud,
            image_size=image_size,
            n_points=n_points,
        )
        frames = {0: 0, 1: 0, 2: 0}
        targets: dict[int, float] = {}
        experts: list[tuple[int, int, ExpertTrace]] = []  # (env seed, episode index, trace)
        mean_len = float(env.max_steps)
        for src in (0, 1, 2):
            k = 0
            while True:
                if episodes_per_source is not None:
                    if k >= int(episodes_per_source.get(src, 0)):
                        break
                elif src == 0 and k >= n_expert:
                    break
                # stop when one more episode would overshoot the target by more than it fills
                elif src > 0 and frames[src] + 0.5 * mean_len > targets[src] and k > 0:
                    break
                policy_seed = _episode_seed(seed, ti, src, k)
                if src == 0:
                    env_seed, branch_of, trace = policy_seed, None, None
                elif k < BRANCHES_PER_EXPERT * len(experts):
                    env_seed, branch_of, trace = experts[k % len(experts)]
                else:  # a scene of its own, the expert script run there up to its mistake
                    env_seed, branch_of, trace = policy_seed, None, None
                policy = SOURCES[src](policy_seed, expert=trace)
                ep = rollout_episode(env, policy, env_seed, source=src)
                ep.update(policy_seed=policy_seed, branch_of=branch_of)
                if src == 0:
                    experts.append((env_seed, len(summaries), policy.trace))
                frames[src] += ep["length"]
                k += 1
                mean_len = frames[src] / k
                summaries.append(_episode_summary(ep, len(summaries)))
                if sink is not None:
                    sink(ep)
            if src == 0:
                targets = {s: frames[0] * COMPOSITION[s] / COMPOSITION[0] for s in (1, 2)}
        env.close()
        log(f"[wb50-sim] {task}: frames by source {frames}")
    return summaries


def make_dataset(
    root: str | os.PathLike,
    size: str | int = "tiny",
    tasks=None,
    seed: int = 0,
    cameras: bool = False,
    point_cloud: bool = False,
    perturbations=("pose", "object", "distractor"),
    image_size=(96, 128),
    n_points: int = 1024,
    overwrite: bool = False,
    log=print,
    episodes_per_source: dict[int, int] | None = None,
) -> Path:
    """Generate ``wb50-sim`` and write it as a LeRobotDataset v3 at ``root`` (atomically).

    Returns the dataset root. Raises FileExistsError if ``root`` exists and not ``overwrite``.
    """
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    datasets.disable_progress_bars()  # one "Map" bar per saved episode otherwise

    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(
            f"{root} already exists; pass overwrite=True (--overwrite) to replace it"
        )
    if overwrite:
        refuse_overwrite(root, "dataset")  # only a dataset folder the project made is replaced
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp_parent = root.parent / f".{root.name}.tmp-{os.getpid()}-{int(time.time())}"
    tmp_parent.mkdir()
    tmp = tmp_parent / "ds"
    t0 = time.time()
    ds = None
    try:
        features = dataset_features(cameras, point_cloud, image_size, n_points)
        ds = LeRobotDataset.create(
            repo_id=REPO_ID,
            fps=FPS,
            root=tmp,
            features=features,
            robot_type="wbsim_r1",
            use_videos=False,
        )
        summaries = collect(
            tasks,
            size,
            seed,
            cameras,
            point_cloud,
            perturbations,
            image_size,
            n_points,
            sink=lambda ep: _write_episode(ds, ep),
            log=log,
            episodes_per_source=episodes_per_source,
        )
        ds.finalize()
        meta = {
            "generator": "hvd_adapters.sim.make_dataset",
            "generator_version": GENERATOR_VERSION,
            "size": size,
            "seed": seed,
            "tasks": list(tasks or TASK_NAMES),
            "perturbations": list(perturbations),
            "cameras": cameras,
            "point_cloud": point_cloud,
            "source_names": SOURCE_NAMES,
            "composition_target": COMPOSITION,
            "episodes_per_source": episodes_per_source,
            "state_layout": {k: [v.start, v.stop] for k, v in STATE_LAYOUT.items()},
            "generation_seconds": time.time() - t0,
            "episodes": summaries,
        }
        (tmp / EPISODES_FILE).write_text(json.dumps(meta, indent=1))
        mark_folder(tmp, "dataset", "hvd_adapters.sim.make_dataset")
        if root.exists():
            old = root.parent / f".{root.name}.old-{os.getpid()}"
            os.replace(root, old)
            os.replace(tmp, root)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, root)
    except BaseException:
        if ds is not None:  # close LeRobot's writers so nothing is written after the cleanup
            try:
                ds.finalize()
            except Exception:  # noqa: BLE001 - the original error is the one to report
                pass
        raise
    finally:
        shutil.rmtree(tmp_parent, ignore_errors=True)
    log(f"[wb50-sim] wrote {root} in {time.time() - t0:.1f}s")
    return root


def generator_version(root: str | os.PathLike) -> int | None:
    """The generator version a wb50-sim copy at ``root`` was written by (None: no complete
    copy there, or one older than versioning)."""
    root = Path(root)
    if not (root / "meta" / "info.json").is_file() or not (root / EPISODES_FILE).is_file():
        return None
    return json.loads((root / EPISODES_FILE).read_text()).get("generator_version")


def resolve_sim_dataset(name: str, data_home: str | os.PathLike, log=print) -> Path:
    """``wb50-sim[-tiny|-small|-full][-rgb][-pcd]`` -> its folder under ``data_home``,
    generated (seed 0) on first use. Bare ``wb50-sim`` is the small size, state only; ``-rgb``
    adds the three cameras (for pi0), ``-pcd`` the head camera's point cloud (for WB-VIMA).
    Rendering runs at ~65 steps/s here, so a camera dataset takes far longer to generate."""
    parts = name[len("wb50-sim"):].lstrip("-").split("-") if name != "wb50-sim" else []
    parts = [p for p in parts if p]
    modifiers = {p for p in parts if p in ("rgb", "pcd")}
    sizes = [p for p in parts if p not in modifiers]
    size = sizes[0] if sizes else "small"
    if size not in SIZES or len(sizes) > 1:
        raise ValueError(
            f"unknown simulated dataset {name!r}; use wb50-sim[-SIZE][-rgb][-pcd] with SIZE one "
            "of " + ", ".join(SIZES)
        )
    suffix = "".join(f"-{m}" for m in ("rgb", "pcd") if m in modifiers)
    root = Path(data_home) / f"wb50-sim-{size}{suffix}"
    found = generator_version(root)
    if found != GENERATOR_VERSION:
        why = "" if not root.exists() else (
            f", replacing the copy there (generator version {found or 'none'}; this is "
            f"{GENERATOR_VERSION})")
        log(f"[wb50-sim] generating {root} (size {size}{suffix}){why} ...")
        make_dataset(root, size=size, cameras="rgb" in modifiers, point_cloud="pcd" in modifiers,
                     overwrite=root.exists(), log=log)
    return root
