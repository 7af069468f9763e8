"""benchmarks/extraction_toy.py at a tiny step count: the structure of its numbers and that they
are valid shares. No threshold on the outcome: what each extraction converges to is the
benchmark's measurement, not a property to pin."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import extraction_toy  # noqa: E402


def _is_share(v: float) -> bool:
    return math.isfinite(v) and -1e-9 <= v <= 1 + 1e-9


def test_run_gives_every_method_valid_shares_and_means():
    numbers = extraction_toy.run(steps=20, seed=0, samples=200)
    assert set(numbers) >= {"config", "methods", "skipped", "train_s", "wall_time_s"}
    assert numbers["config"]["steps"] == 20 and numbers["config"]["samples"] == 200
    assert set(numbers["methods"]) == {"data", *extraction_toy.METHODS}
    assert "cond_flat" in numbers["skipped"]
    for name, m in numbers["methods"].items():
        assert set(m["near"]) == set(extraction_toy.CORNERS), name
        assert all(_is_share(v) for v in m["near"].values()), name
        for key in ("on_support", "joined", "elsewhere"):
            assert _is_share(m[key]), (name, key)
        # The corners' circles are disjoint, so the three shares partition the samples.
        assert abs(m["on_support"] + m["joined"] + m["elsewhere"] - 1) < 1e-9, name
        assert len(m["mean"]) == 2 and all(math.isfinite(v) for v in m["mean"]), name
    json.dumps(numbers)  # what main() writes must serialise


def test_main_writes_the_json_and_the_figure(tmp_path):
    out = tmp_path / "toy.json"
    assert extraction_toy.main(["--steps", "5", "--samples", "50", "--out", str(out)]) == 0
    payload = json.loads(out.read_text())
    assert payload["config"]["steps"] == 5 and "command" in payload
    assert set(payload["methods"]) == {"data", *extraction_toy.METHODS}
    assert out.with_suffix(".png").stat().st_size > 0
