"""WB-Sim speed: env steps/s on one core, state-only and with cameras; expert-driven steps/s
(includes the Jacobian IK); dataset generation time. Prints JSON.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python benchmarks/sim_speed.py [--steps 3000] [--dataset small]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from hvd_adapters.sim import robot as R  # noqa: E402
from hvd_adapters.sim.env import TASK_NAMES, WBSimEnv  # noqa: E402
from hvd_adapters.sim.expert import ScriptedExpert  # noqa: E402


def _random_actions(env: WBSimEnv, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    home = np.zeros(R.ACTION_DIM)
    home[R.LEFT_ARM], home[R.RIGHT_ARM] = R.ARM_HOME["left"], R.ARM_HOME["right"]
    a = home + rng.normal(0, 0.1, (n, R.ACTION_DIM))
    return np.clip(a, env.action_low, env.action_high).astype(np.float32)


def env_steps_per_s(task: str, steps: int, **kw) -> float:
    env = WBSimEnv(task, perturbations=("pose", "object", "distractor"), **kw)
    actions = _random_actions(env, steps)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for k in range(steps):
        _, _, term, trunc, _ = env.step(actions[k])
        if term or trunc:
            env.reset(seed=k)
    dt = time.perf_counter() - t0
    env.close()
    return steps / dt


def expert_steps_per_s(task: str, episodes: int) -> float:
    env = WBSimEnv(task)
    n, t0 = 0, time.perf_counter()
    for s in range(episodes):
        pol = ScriptedExpert(s)
        pol.bind(env)
        obs, _ = env.reset(seed=s)
        pol.reset()
        while True:
            obs, _, term, trunc, _ = env.step(pol.select_action(obs))
            n += 1
            if term or trunc:
                break
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--camera-steps", type=int, default=200)
    ap.add_argument("--dataset", default=None, help="also time make_dataset at this size")
    args = ap.parse_args()
    out: dict = {
        "machine": {
            "cpus": os.cpu_count(),
            "omp_threads": os.environ["OMP_NUM_THREADS"],
            "mujoco_gl": os.environ["MUJOCO_GL"],
        }
    }
    out["state_only_steps_per_s"] = {
        t: round(env_steps_per_s(t, args.steps), 1) for t in TASK_NAMES
    }
    out["expert_steps_per_s"] = {t: round(expert_steps_per_s(t, 3), 1) for t in TASK_NAMES}
    out["cameras_3x96x128_steps_per_s"] = round(
        env_steps_per_s("PenInsert", args.camera_steps, cameras=True), 1
    )
    out["cameras_and_point_cloud_steps_per_s"] = round(
        env_steps_per_s("PenInsert", args.camera_steps, cameras=True, point_cloud=True), 1
    )
    out["cameras_3x224x224_steps_per_s"] = round(
        env_steps_per_s("PenInsert", args.camera_steps // 2, cameras=True, image_size=(224, 224)), 1
    )
    so = out["state_only_steps_per_s"]
    out["state_only_mean"] = round(float(np.mean(list(so.values()))), 1)
    out["ratio_vs_robosuite_tiago_48"] = round(out["state_only_mean"] / 48.0, 1)
    if args.dataset:
        from hvd_adapters.sim.dataset import make_dataset

        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            make_dataset(os.path.join(d, "ds"), size=args.dataset, log=lambda *_: None)
            out[f"make_dataset_{args.dataset}_seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
