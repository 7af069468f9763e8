"""Camera frames decoded once into an on-disk uint8 cache and read back per batch.

LeRobot's `dataset[row]` decodes every camera of a frame, so reading one camera at a time through
it costs cameras^2 x frames decodes, and holding the decoded frames in memory does not scale
(500k frames x 3 cameras x 224x224 is 225 GB). Here each camera's frames are decoded once, in
frame order, straight into a raw uint8 file [N, 3, H, W] (an array `np.memmap` can open), and a
training step reads only the rows of its batch.

Rows are read with `os.preadv`, not through a mapping: a mapping's pages count in the process's
resident set as they are touched, so a long run would grow towards the whole cache; reads go
through the same kernel page cache without that (peak RSS then does not grow with the frames).

Where: `cache_dir` (load_lerobot_dataset's keyword), else $HVD_FRAME_CACHE, else
$XDG_CACHE_HOME/hvd_adapters/frames (~/.cache/...). One folder per dataset root; its manifest
records the dataset's fingerprint (every meta/ data/ videos/ file's path, size and mtime, plus
meta/info.json's text), the frame order and each camera's shape. Any mismatch, a missing or
short file, or an unreadable manifest rebuilds the cache. A build is written into a temporary
folder and renamed into place only when complete (manifest last), so an interrupted build never
leaves a cache that looks valid.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

CACHE_ENV = "HVD_FRAME_CACHE"
FORMAT = 1
MANIFEST = "manifest.json"
DECODE_CHUNK = 256  # frames decoded and written per read of the dataset

log = logging.getLogger(__name__)


def default_cache_dir() -> Path:
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "hvd_adapters" / "frames"


def dataset_fingerprint(root: Path) -> str:
    """sha256 of what identifies a dataset's content: each meta/, data/ and videos/ file's
    relative path, size and mtime, and meta/info.json's text. Rewriting any file changes it."""
    digest = hashlib.sha256()
    digest.update((root / "meta" / "info.json").read_bytes())
    for sub in ("meta", "data", "videos"):
        for path in sorted((root / sub).rglob("*")):
            if path.is_file():
                stat = path.stat()
                digest.update(f"{path.relative_to(root)}|{stat.st_size}|{stat.st_mtime_ns}\n"
                              .encode())
    return digest.hexdigest()


class FrameStore:
    """One camera's frames, uint8 [N, 3, H, W] in a raw file; indexing reads only those rows.

    `rows` maps this view's frames onto the file's (select_episodes keeps a view, not a copy).
    Indexing with an int gives [3, H, W]; with a tensor / array / list of any shape S it gives
    [*S, 3, H, W]; a slice works as on a tensor.
    """

    def __init__(self, path: str | Path, frame_shape: tuple[int, int, int], num_frames: int,
                 rows: torch.Tensor | None = None):
        self.path = Path(path)
        self.frame_shape = tuple(int(d) for d in frame_shape)
        self.file_frames = int(num_frames)
        self.rows = rows
        self.frame_bytes = int(np.prod(self.frame_shape))
        self._fd: int | None = None
        self._pid: int | None = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_fd"] = state["_pid"] = None  # a descriptor does not travel to another process
        return state

    def __del__(self):
        if self._fd is not None and self._pid == os.getpid():
            os.close(self._fd)

    def _descriptor(self) -> int:
        if self._fd is None or self._pid != os.getpid():
            self._fd, self._pid = os.open(self.path, os.O_RDONLY), os.getpid()
        return self._fd

    def __len__(self) -> int:
        return self.file_frames if self.rows is None else int(self.rows.shape[0])

    @property
    def shape(self) -> torch.Size:
        return torch.Size((len(self), *self.frame_shape))

    @property
    def dtype(self) -> torch.dtype:
        return torch.uint8

    def select(self, rows: torch.Tensor) -> FrameStore:
        """A view holding frames `rows` of this one."""
        rows = torch.as_tensor(rows, dtype=torch.long)
        mapped = rows if self.rows is None else self.rows[rows]
        return FrameStore(self.path, self.frame_shape, self.file_frames, mapped)

    def __getitem__(self, index) -> torch.Tensor:
        if isinstance(index, int):
            return self.gather(torch.tensor([index]))[0]
        if isinstance(index, slice):
            index = torch.arange(len(self))[index]
        return self.gather(torch.as_tensor(index, dtype=torch.long))

    def gather(self, index: torch.Tensor, pin_memory: bool = False) -> torch.Tensor:
        """uint8 [*index.shape, 3, H, W]; `pin_memory` puts it in page-locked memory (a fast,
        asynchronous copy to a CUDA device)."""
        flat = np.asarray(index.reshape(-1), dtype=np.int64)
        if flat.size and (flat.min() < -len(self) or flat.max() >= len(self)):
            raise IndexError(f"frame index out of range for {len(self)} frames")
        flat = np.where(flat < 0, flat + len(self), flat)
        file_rows = flat if self.rows is None else self.rows.numpy()[flat]
        out = torch.empty((flat.size, *self.frame_shape), dtype=torch.uint8,
                          pin_memory=pin_memory)
        self._read_rows(file_rows, out.numpy())
        return out.reshape(*index.shape, *self.frame_shape)

    def _read_rows(self, rows: np.ndarray, out: np.ndarray) -> None:
        """Read file rows `rows` into `out` in their order, one preadv per run of consecutive
        rows (a window's frames h-1, h are one run). Numpy only: torch's threaded copies stall
        on a busy machine."""
        if rows.size == 0:
            return
        fd = self._descriptor()
        breaks = np.flatnonzero(np.diff(rows) != 1) + 1
        starts = np.concatenate([[0], breaks]).tolist()
        ends = np.concatenate([breaks, [rows.size]]).tolist()
        flat_out = out.reshape(rows.size, self.frame_bytes)
        for s, e in zip(starts, ends, strict=True):
            buffer = memoryview(flat_out[s:e]).cast("B")
            got = os.preadv(fd, [buffer], int(rows[s]) * self.frame_bytes)
            if got != buffer.nbytes:
                raise OSError(f"{self.path}: short read ({got} of {buffer.nbytes} bytes); the "
                              f"frame cache is damaged: delete {self.path.parent} to rebuild it")


def open_frame_cache(dataset, root: Path, keys: list[str], order: np.ndarray,
                     cache_dir: str | Path | None = None) -> dict[str, FrameStore]:
    """Each camera `keys` of LeRobotDataset `dataset` as a FrameStore in the frame order
    `order` (row i of the store is the dataset's row order[i]), built on first use."""
    if not keys:
        return {}
    root = Path(root).resolve()
    parent = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    name = f"{root.name}-{hashlib.sha256(str(root).encode()).hexdigest()[:16]}"
    folder = parent / name
    expected = {
        "format": FORMAT,
        "root": str(root),
        "fingerprint": dataset_fingerprint(root),
        "num_frames": len(order),
        "order_sha256": hashlib.sha256(np.ascontiguousarray(order, np.int64).tobytes())
        .hexdigest(),
        "cameras": {key: {"file": _file_name(key, shape), "shape": list(shape)}
                    for key, shape in ((k, _frame_shape(dataset, k)) for k in sorted(keys))},
    }
    problem = _cache_problem(folder, expected)
    if problem is not None:
        log.info("building the frame cache %s (%s)", folder, problem)
        _build(dataset, keys, order, expected, folder)
    return {key: FrameStore(folder / expected["cameras"][key]["file"],
                            tuple(expected["cameras"][key]["shape"]), len(order))
            for key in keys}


def _file_name(key: str, shape: tuple[int, int, int]) -> str:
    return f"{key}-{'x'.join(str(d) for d in shape)}.u8"


def _frame_shape(dataset, key: str) -> tuple[int, int, int]:
    """(3, H, W) from the feature's (H, W, 3) spec."""
    spec = dataset.meta.features[key]
    names = list(spec.get("names") or [])
    shape = tuple(int(d) for d in spec["shape"])
    if names[:3] == ["channels", "height", "width"]:
        return shape
    return (shape[2], shape[0], shape[1])


def _cache_problem(folder: Path, expected: dict) -> str | None:
    """Why the cache in `folder` cannot serve `expected` (None: it can)."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except FileNotFoundError:
        return "no cache yet"
    except (OSError, ValueError) as err:
        return f"unreadable manifest: {err}"
    for field in ("format", "root", "fingerprint", "num_frames", "order_sha256"):
        if manifest.get(field) != expected[field]:
            return f"the dataset changed ({field})"
    for key, camera in expected["cameras"].items():
        if manifest.get("cameras", {}).get(key) != camera:
            return f"camera {key} is not cached at shape {camera['shape']}"
        path = folder / camera["file"]
        size = path.stat().st_size if path.is_file() else -1
        if size != expected["num_frames"] * int(np.prod(camera["shape"])):
            return f"{path.name} is damaged (size {size})"
    return None


def _build(dataset, keys: list[str], order: np.ndarray, manifest: dict, folder: Path) -> None:
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        with ThreadPoolExecutor(max_workers=max(1, min(len(keys), os.cpu_count() or 1))) as pool:
            jobs = [pool.submit(_write_camera, dataset, key, order,
                                tmp / manifest["cameras"][key]["file"],
                                tuple(manifest["cameras"][key]["shape"])) for key in keys]
            for job in jobs:
                job.result()
        # the manifest last: a cache without one is never taken for a complete one
        with open(tmp / MANIFEST, "w") as f:
            json.dump(manifest, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        _replace(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _replace(tmp: Path, folder: Path) -> None:
    """Move the finished build `tmp` onto `folder`, replacing an old cache there."""
    old = None
    if folder.exists():
        old = folder.parent / f".{folder.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            folder.rename(old)
        except FileNotFoundError:
            old = None  # another process replaced it meanwhile
    try:
        tmp.rename(folder)
    except OSError:
        if not (folder / MANIFEST).is_file():
            raise
        # another process finished the same build first; its files are the same
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _write_camera(dataset, key: str, order: np.ndarray, path: Path,
                  shape: tuple[int, int, int]) -> None:
    frame_bytes = int(np.prod(shape))
    with open(path, "wb") as f:
        for position, frames in _decoded_frames(dataset, key, order, shape):
            os.pwrite(f.fileno(), np.ascontiguousarray(frames).data, position * frame_bytes)
        f.truncate(len(order) * frame_bytes)
        f.flush()
        os.fsync(f.fileno())


def _decoded_frames(dataset, key: str, order: np.ndarray, shape: tuple[int, int, int]):
    """(first position, uint8 [n, 3, H, W]) for consecutive positions of `order`, each frame
    decoded once."""
    if dataset.meta.features[key]["dtype"] == "video":
        yield from _decoded_video_frames(dataset, key, order, shape)
        return
    hf = dataset.hf_dataset.with_format(None).select_columns([key])  # PIL images, no transform
    for start in range(0, len(order), DECODE_CHUNK):
        rows = order[start:start + DECODE_CHUNK].tolist()
        images = hf[rows][key]  # datasets' Image.decode_example, once per frame
        frames = np.stack([_chw(np.asarray(image.convert("RGB")), key, shape)
                           for image in images])
        yield start, frames


def _decoded_video_frames(dataset, key: str, order: np.ndarray, shape: tuple[int, int, int]):
    """One decode_video_frames call (LeRobot's reader) per episode and camera."""
    from lerobot.datasets.video_utils import decode_video_frames

    columns = dataset.hf_dataset.with_format("numpy", columns=["episode_index", "timestamp"])[:]
    episode = np.asarray(columns["episode_index"]).reshape(-1)[order]
    timestamp = np.asarray(columns["timestamp"]).reshape(-1)[order]
    boundaries = np.flatnonzero(np.diff(episode) != 0) + 1
    for start, end in zip(np.concatenate([[0], boundaries]).tolist(),
                          np.concatenate([boundaries, [len(order)]]).tolist(), strict=True):
        ep_idx = int(episode[start])
        ep = dataset.meta.episodes[ep_idx]
        offset = float(ep[f"videos/{key}/from_timestamp"])
        path = dataset.root / dataset.meta.get_video_file_path(ep_idx, key)
        frames = decode_video_frames(path, [offset + float(t) for t in timestamp[start:end]],
                                     dataset.tolerance_s, dataset._video_backend,
                                     return_uint8=True)
        frames = frames.reshape(end - start, *frames.shape[-3:]).numpy()
        if tuple(frames.shape[1:]) != shape:
            raise ValueError(f"{path}: {key} frames are {tuple(frames.shape[1:])}, the dataset's "
                             f"info.json says {shape}; re-encode the video or fix info.json")
        yield start, frames


def _chw(image: np.ndarray, key: str, shape: tuple[int, int, int]) -> np.ndarray:
    frame = image.transpose(2, 0, 1)
    if frame.shape != shape:
        raise ValueError(f"{key}: an image is {frame.shape[1]}x{frame.shape[2]}, the dataset's "
                         f"info.json says {shape[1]}x{shape[2]}; fix the image or info.json")
    return frame
