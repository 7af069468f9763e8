import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402

TINY_TASKS = ["PenInsert", "CupUpright"]


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """A tiny wb50-sim dataset (two tasks), generated once per pytest run."""
    from hvd_adapters.sim import dataset as D

    root = tmp_path_factory.mktemp("wb") / "wb50-sim-tiny"
    D.make_dataset(root, size="tiny", tasks=TINY_TASKS, seed=0, log=lambda *_: None)
    return root
