"""Task-complexity metrics (paper App. B.6) and dataset statistics."""

from __future__ import annotations

import numpy as np

from hvd_adapters.data.complexity import (
    dataset_stats,
    format_stats,
    plot_stats,
    task_complexity,
    trajectory_metrics,
)


def test_metrics_of_a_linear_ramp():
    T, J = 11, 21
    q = np.zeros((T, J))
    q[:, 0] = np.linspace(0, 1, T)  # one joint moves at constant speed
    m = trajectory_metrics(q, dt=0.1)
    assert np.isclose(m["C_time"], 1.1)
    assert np.isclose(m["C_kinematic"], 1.0)
    assert np.isclose(m["C_control"], 0.0)  # no jerk
    assert m["C_coord"] == 1


def test_jerk_of_a_cubic():
    t = np.arange(6, dtype=float)
    q = (t**3)[:, None]
    # third difference of t^3 is 6 everywhere: 3 windows in 6 samples
    assert np.isclose(trajectory_metrics(q)["C_control"], 18.0)


def test_min_max_normalisation_and_final_score():
    short = np.zeros((5, 21))
    long = np.cumsum(np.ones((20, 21)) * 0.1, axis=0)
    out = task_complexity([("A", short), ("B", long), ("B", long)])
    assert out["A"]["C_time_norm"] == 0.0 and out["B"]["C_time_norm"] == 1.0
    assert out["B"]["n"] == 2
    assert out["A"]["C_final"] == 0.0 and out["B"]["C_final"] > 0.5


def test_dataset_stats_and_plot(tiny, tmp_path):
    stats = dataset_stats(tiny)
    cx = stats["complexity"]
    assert set(cx) == {"CupUpright", "PenInsert"}
    assert cx["PenInsert"]["C_time"] > cx["CupUpright"]["C_time"]
    assert {cx[t]["C_time_norm"] for t in cx} == {0.0, 1.0}
    comp = stats["composition"]
    assert set(comp["by_source"]) == {"expert", "imperfect_teleop", "policy_rollout"}
    assert abs(sum(v["frame_fraction"] for v in comp["by_source"].values()) - 1) < 1e-9
    assert "C_final" in format_stats(stats)
    png = plot_stats(stats, tmp_path / "stats.png")
    assert png.stat().st_size > 1000
