from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


@pytest.fixture(scope="session", autouse=True)
def frame_cache_dir(tmp_path_factory):
    """Camera frame caches (hvd_adapters/data/frame_cache.py) in this pytest run's temporary folder,
    not the user's ~/.cache (subprocesses inherit it)."""
    os.environ.setdefault("HVD_FRAME_CACHE", str(tmp_path_factory.mktemp("frame_cache")))
    return os.environ["HVD_FRAME_CACHE"]


@pytest.fixture(scope="session")
def toy_root(tmp_path_factory):
    """A small mixed-quality dataset written with LeRobot's own LeRobotDataset.create."""
    from hvd_adapters.data.toy import make_toy_dataset

    return make_toy_dataset(tmp_path_factory.mktemp("data") / "toy", episodes=(6, 3, 6), seed=0)


@pytest.fixture(scope="session")
def toy_data(toy_root):
    from hvd_adapters.data.offline import load_lerobot_dataset

    return load_lerobot_dataset(toy_root)


@pytest.fixture(scope="session")
def toy_root_rgb_pcd(tmp_path_factory):
    """The toy dataset with a head-camera image and a point cloud per frame."""
    from hvd_adapters.data.toy import make_toy_dataset

    return make_toy_dataset(tmp_path_factory.mktemp("data") / "toy_rgb_pcd", episodes=(4, 2, 4),
                            seed=1, images=True, point_cloud=True)
