"""The decode-once frame cache (hvd_adapters/data/frame_cache.py) and how batches read it."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import datasets
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image

from hvd_adapters.adapter import AdapterSpec
from hvd_adapters.data import frame_cache
from hvd_adapters.data.frame_cache import FrameStore
from hvd_adapters.data.normalize import Normalizer
from hvd_adapters.data.offline import load_lerobot_dataset
from hvd_adapters.data.windows import BatchMaker, build_chunk_windows

CAMERAS = ("head", "left_wrist", "right_wrist")
H, W = 6, 10


def make_camera_dataset(root: Path, cameras=CAMERAS, lengths=(7, 5, 9), use_videos=False,
                        seed=0, size=(H, W)) -> Path:
    """A LeRobot v3 dataset with `cameras` RGB cameras of random `size` images."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    datasets.disable_progress_bars()
    kind = "video" if use_videos else "image"
    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "source": {"dtype": "int64", "shape": (1,), "names": None},
    }
    for cam in cameras:
        features[f"observation.images.{cam}"] = {
            "dtype": kind, "shape": (*size, 3), "names": ["height", "width", "channels"]}
    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(repo_id=f"local/{root.name}", fps=10, features=features,
                               root=root, use_videos=use_videos)
    for e, length in enumerate(lengths):
        for _ in range(length):
            frame = {"observation.state": rng.normal(size=3).astype(np.float32),
                     "action": rng.normal(size=2).astype(np.float32),
                     "next.reward": np.zeros(1, np.float32),
                     "source": np.array([e % 3]), "task": "t"}
            for cam in cameras:
                frame[f"observation.images.{cam}"] = rng.integers(0, 256, (*size, 3), np.uint8)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture
def camera_root(tmp_path):
    return make_camera_dataset(tmp_path / "cams")


@pytest.fixture
def decode_count(monkeypatch):
    """How many images `datasets` decodes (the call LeRobot's dataset[row] makes per image)."""
    calls = {"n": 0}
    original = datasets.features.Image.decode_example

    def counting(self, value, token_per_repo_id=None):
        calls["n"] += 1
        return original(self, value, token_per_repo_id=token_per_repo_id)

    monkeypatch.setattr(datasets.features.Image, "decode_example", counting)
    return calls


def lerobot_frames(root: Path, key: str) -> torch.Tensor:
    """uint8 [N, 3, H, W] through LeRobot's own per-item reader, in (episode, frame) order."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id=f"local/{root.name}", root=root)
    items = sorted((ds[i] for i in range(len(ds))),
                   key=lambda it: (int(it["episode_index"]), int(it["frame_index"])))
    return torch.stack([(it[key] * 255).round().to(torch.uint8) for it in items])


@pytest.mark.parametrize("cameras", [CAMERAS[:1], CAMERAS])
def test_decode_calls_are_cameras_times_frames_and_none_once_cached(
        tmp_path, decode_count, cameras):
    root = make_camera_dataset(tmp_path / "cams", cameras=cameras)
    frames = 7 + 5 + 9
    cache = tmp_path / "cache"
    decode_count["n"] = 0
    data = load_lerobot_dataset(root, frame_cache=cache)
    assert decode_count["n"] == len(cameras) * frames  # not cameras^2 x frames
    decode_count["n"] = 0
    again = load_lerobot_dataset(root, frame_cache=cache)
    assert decode_count["n"] == 0
    for cam in cameras:
        key = f"observation.images.{cam}"
        assert isinstance(data.images[key], FrameStore)
        assert data.images[key].shape == (frames, 3, H, W)
        assert torch.equal(again.images[key][:], data.images[key][:])


def test_cached_frames_equal_lerobots_own_decoding(camera_root, tmp_path):
    data = load_lerobot_dataset(camera_root, frame_cache=tmp_path / "cache")
    for cam in CAMERAS:
        key = f"observation.images.{cam}"
        assert torch.equal(data.images[key][:], lerobot_frames(camera_root, key))


def test_video_frames_decode_once_per_episode_and_camera(tmp_path, monkeypatch):
    from lerobot.datasets import video_utils

    # the AV1 encoder needs at least 64 x 64 frames
    root = make_camera_dataset(tmp_path / "video", cameras=CAMERAS[:2], lengths=(4, 6),
                               use_videos=True, size=(64, 64))
    calls = []
    original = video_utils.decode_video_frames
    monkeypatch.setattr(video_utils, "decode_video_frames",
                        lambda path, ts, *a, **k: calls.append(len(ts)) or original(
                            path, ts, *a, **k))
    data = load_lerobot_dataset(root, frame_cache=tmp_path / "cache")
    assert sorted(calls) == [4, 4, 6, 6]  # 2 episodes x 2 cameras, every frame once
    monkeypatch.setattr(video_utils, "decode_video_frames", original)
    key = "observation.images.head"
    assert torch.equal(data.images[key][:], lerobot_frames(root, key))


def _replace_first_image(root: Path, key: str, image: np.ndarray) -> None:
    """Rewrite the dataset's data file with frame 0's `key` image replaced."""
    path = sorted((root / "data").rglob("*.parquet"))[0]
    table = pq.read_table(path)
    rows = table.to_pylist()
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    rows[0][key] = {"bytes": buffer.getvalue(), "path": None}
    import pyarrow as pa

    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), path)


def test_cache_is_rebuilt_when_the_dataset_changes(camera_root, tmp_path, decode_count):
    cache = tmp_path / "cache"
    key = "observation.images.head"
    before = load_lerobot_dataset(camera_root, frame_cache=cache).images[key][0]
    new = np.full((H, W, 3), 7, np.uint8)
    _replace_first_image(camera_root, key, new)
    decode_count["n"] = 0
    after = load_lerobot_dataset(camera_root, frame_cache=cache)
    assert decode_count["n"] == len(CAMERAS) * 21  # rebuilt
    assert torch.equal(after.images[key][0], torch.from_numpy(new).permute(2, 0, 1))
    assert not torch.equal(after.images[key][0], before)
    assert len(list(cache.iterdir())) == 1  # the old cache was replaced, not kept beside


def _cache_folder(cache: Path) -> Path:
    (folder,) = [p for p in cache.iterdir() if not p.name.startswith(".")]
    return folder


@pytest.mark.parametrize("damage", ["truncated file", "missing file", "garbled manifest",
                                    "missing manifest"])
def test_a_damaged_cache_is_rebuilt(camera_root, tmp_path, decode_count, damage):
    cache = tmp_path / "cache"
    good = load_lerobot_dataset(camera_root, frame_cache=cache)
    folder = _cache_folder(cache)
    file = next(folder.glob("observation.images.left_wrist-*.u8"))
    if damage == "truncated file":
        os.truncate(file, file.stat().st_size // 2)
    elif damage == "missing file":
        file.unlink()
    elif damage == "garbled manifest":
        (folder / "manifest.json").write_text('{"format": 1, "finger')
    else:
        (folder / "manifest.json").unlink()
    decode_count["n"] = 0
    data = load_lerobot_dataset(camera_root, frame_cache=cache)
    assert decode_count["n"] == len(CAMERAS) * 21
    for key, store in good.images.items():
        assert torch.equal(data.images[key][:], store[:])
    assert json.loads((_cache_folder(cache) / "manifest.json").read_text())["num_frames"] == 21


def test_an_interrupted_build_leaves_no_cache_behind(camera_root, tmp_path, monkeypatch,
                                                     decode_count):
    cache = tmp_path / "cache"
    original = frame_cache._write_camera

    def dies_on_the_second_camera(dataset, key, *args):
        if key.endswith("left_wrist"):
            raise KeyboardInterrupt
        return original(dataset, key, *args)

    monkeypatch.setattr(frame_cache, "_write_camera", dies_on_the_second_camera)
    with pytest.raises(KeyboardInterrupt):
        load_lerobot_dataset(camera_root, frame_cache=cache)
    assert list(cache.iterdir()) == []  # neither a cache nor a half-written temporary folder
    monkeypatch.setattr(frame_cache, "_write_camera", original)
    decode_count["n"] = 0
    load_lerobot_dataset(camera_root, frame_cache=cache)
    assert decode_count["n"] == len(CAMERAS) * 21


def test_frame_store_indexes_like_a_tensor(camera_root, tmp_path):
    data = load_lerobot_dataset(camera_root, frame_cache=tmp_path / "cache")
    store = data.images["observation.images.head"]
    tensor = store[:]
    rows = torch.tensor([[3, 2], [2, 2], [20, 0]])
    assert torch.equal(store[rows], tensor[rows])
    assert torch.equal(store[5], tensor[5])
    assert torch.equal(store[-1], tensor[-1])
    assert torch.equal(store[4:9:2], tensor[4:9:2])
    view = store.select(torch.tensor([10, 11, 12, 0]))
    assert view.shape == (4, 3, H, W)
    assert torch.equal(view[torch.tensor([3, 1])], tensor[torch.tensor([0, 11])])
    with pytest.raises(IndexError):
        store[torch.tensor([21])]
    import pickle

    assert torch.equal(pickle.loads(pickle.dumps(view))[:], view[:])


def test_select_episodes_keeps_a_view_of_the_cache(camera_root, tmp_path):
    data = load_lerobot_dataset(camera_root, frame_cache=tmp_path / "cache")
    kept = data.select_episodes(torch.tensor([False, True, True]))
    key = "observation.images.right_wrist"
    assert isinstance(kept.images[key], FrameStore)
    assert torch.equal(kept.images[key][:], data.images[key][7:])


def test_batches_from_the_cache_equal_batches_from_memory(camera_root, tmp_path):
    data = load_lerobot_dataset(camera_root, frame_cache=tmp_path / "cache")
    in_memory = load_lerobot_dataset(camera_root, frame_cache=tmp_path / "cache")
    in_memory.images = {k: v[:] for k, v in in_memory.images.items()}
    spec = AdapterSpec(action_dim=2, state_dim=3, horizon=4, n_action_steps=2, n_obs_steps=2,
                       action_offset=-1, image_keys=tuple(sorted(data.images)))
    norm = Normalizer(modes={})
    cached = BatchMaker(data, norm, build_chunk_windows(data, 3, 0.9), spec)
    memory = BatchMaker(in_memory, norm, build_chunk_windows(in_memory, 3, 0.9), spec)
    idx = torch.tensor([0, 6, 7, 20, 13, 13])
    for a, b in ((cached.policy_batch(idx), memory.policy_batch(idx)),
                 (cached.critic_batch(idx, monte_carlo=True)["obs"],
                  memory.critic_batch(idx, monte_carlo=True)["obs"])):
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], torch.Tensor):
                assert torch.equal(a[key], b[key]), key
    batch = cached.policy_batch(idx)
    assert batch["observation.images.head"].shape == (6, 2, 3, H, W)
    assert batch["observation.images.head"].dtype == torch.float32
