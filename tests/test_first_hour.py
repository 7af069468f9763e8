"""Issue 19, a LeRobot user's first hour, item by item, on their own robot's dataset
(tests/first_hour_data.py: LeRobot's own writer, state 10, action 7, 6 episodes, no `source`)."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from first_hour_data import ACTION_DIM, EPISODES, FRAMES, SUCCEEDED, make_user_dataset

from hvd_adapters.cli import main
from hvd_adapters.config import HVDConfig
from hvd_adapters.hierarchy import HierarchyError, resolve_hierarchy

REPO = Path(__file__).resolve().parents[1]
TINY = ["--set", "critic_preset=tiny", "--set", "policy_options={preset: tiny}",
        "--set", "critic_steps=4", "--set", "policy_steps=4", "--set", "critic_batch_size=8",
        "--set", "policy_batch_size=8", "--set", "log_freq=2", "--set", "progress=false"]
EXPERTS = "0,1"


@pytest.fixture(scope="module")
def user_root(tmp_path_factory):
    return make_user_dataset(tmp_path_factory.mktemp("user") / "my_robot")


@pytest.fixture(scope="module")
def user_run(user_root, tmp_path_factory):
    """A run on the user's dataset that named its experts with --expert-episodes."""
    out = tmp_path_factory.mktemp("runs") / "quick"
    code = main(["--policy", "dp", "--dataset", str(user_root), "--out", str(out),
                 "--expert-episodes", EXPERTS, "--set", "hierarchy={base: '0:3', arm: '3:7'}",
                 *TINY])
    assert code == 0
    return out


# ---- 1. the hierarchy of a robot other than the R1 ----------------------------------------------
def test_the_default_hierarchy_on_another_robot_names_the_set_line_that_fits(
        user_root, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["--policy", "dp", "--dataset", str(user_root), "--out", str(out),
                 "--expert-episodes", EXPERTS, *TINY])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists()  # refused before anything is written
    assert "'r1_21dof' (the default)" in err and "this dataset's action has 7" in err
    assert "--set hierarchy=flat" in err
    # the line the message gives, pasted as it stands, trains
    line = re.search(r'--set "(hierarchy=[^"]+)"', err).group(1)
    assert line == "hierarchy={base: '0:3', arm: '3:7'}"
    assert main(["--policy", "dp", "--dataset", str(user_root), "--out", str(out),
                 "--expert-episodes", EXPERTS, "--set", line, *TINY]) == 0


@pytest.mark.parametrize("action_dim", [1, 2, 7, 12, 23])
def test_the_suggested_hierarchy_fits_every_action_size(action_dim):
    with pytest.raises(HierarchyError) as err:
        resolve_hierarchy("r1_21dof", action_dim)
    message = str(err.value)
    assert "--set hierarchy=flat" in message
    if action_dim >= 2:
        from hvd_adapters.recipes import parse_overrides

        line = re.search(r'--set "(hierarchy=[^"]+)"', message).group(1)
        spec = parse_overrides([line])["hierarchy"]
        assert resolve_hierarchy(spec, action_dim).action_dim == action_dim


def test_list_prints_each_presets_layout_and_the_lerobot_family(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"r1_21dof\s+base 0:3, torso 3:7, arms 7:21 \(21 action dims; the default",
                     out)
    assert re.search(r"behavior_r1_23\s+base 0:3, torso 3:7, arms 7:23 \(23 action dims", out)
    assert re.search(r"flat\s+one level", out)
    assert "lerobot:<type>" in out and "lerobot:/abs/path/to/pretrained_model" in out
    assert "hierarchy={base: '0:3', arm: '3:7'}" in out


# ---- 2. export --weights of a run that named its experts ----------------------------------------
def test_export_weights_uses_the_runs_expert_episodes(user_run, tmp_path, capsys):
    from safetensors.torch import load_file

    out = tmp_path / "export"
    assert main(["export", str(user_run), "--out", str(out), "--weights"]) == 0, \
        capsys.readouterr().err
    weights = load_file(str(out / "hvd_weights.safetensors"))
    episode = weights["index"] // FRAMES  # the dataset's global index, 30 frames an episode
    expected = (episode == 0) | (episode == 1)
    assert weights["is_expert"].bool().tolist() == expected.tolist()
    assert (out / "pretrained_model" / "config.json").is_file()


def test_a_failed_export_leaves_nothing_and_a_retry_needs_no_clean_up(user_run, tmp_path,
                                                                      capsys):
    out = tmp_path / "export"
    code = main(["export", str(user_run), "--out", str(out), "--weights",
                 "--expert-episodes", "0,9"])
    assert code == 2 and "episode(s) [9]" in capsys.readouterr().err
    assert not out.exists()
    assert main(["export", str(user_run), "--out", str(out), "--weights",
                 "--expert-episodes", "0,1"]) == 0
    assert (out / "hvd_weights.safetensors").is_file()


# ---- 3. stats on a dataset without `source` ------------------------------------------------------
def test_stats_without_source_says_the_experts_are_unknown(user_root, capsys):
    assert main(["stats", str(user_root)]) == 0
    out = capsys.readouterr().out
    assert not re.search(r"^\s+expert\s+\d+ frames", out, re.M)  # not "180 frames (100 %)"
    assert re.search(r"^\s+unlabelled\s+180 frames \(100\.0%\)", out, re.M)
    assert "--expert-episodes" in out
    assert "0 ok / 0 failed" not in out
    assert f"{EPISODES} episodes, mean return" in out


def test_stats_with_expert_episodes_counts_them_as_training_does(user_root, tmp_path, capsys):
    js = tmp_path / "stats.json"
    assert main(["stats", str(user_root), "--expert-episodes", EXPERTS, "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert re.search(r"expert\s+60 frames \(33\.3%\), 2 episodes", out)
    assert re.search(r"imperfect_teleop\s+120 frames \(66\.7%\), 4 episodes", out)
    stats = json.loads(js.read_text())
    row = stats["composition"]["by_task"]["put the cup on the shelf"]
    # -0.001 a step and 1 at a success's last frame; episodes 0, 1 both succeed
    assert row["expert"]["mean_return"] == pytest.approx(1 - 0.001 * (FRAMES - 1), abs=1e-4)
    assert row["expert"]["terminal_episodes"] == 2
    assert row["imperfect_teleop"]["terminal_episodes"] == len(SUCCEEDED) - 2
    # one task: raw values, not the all-zero normalisation
    assert "raw values" in out and "n/a" in out
    assert stats["complexity"]["put the cup on the shelf"]["C_kinematic"] > 0
    assert main(["stats", str(user_root), "--expert-episodes", "0,x"]) == 2


def test_stats_plot_draws_every_frame_and_the_single_tasks_metrics(user_root, toy_root):
    from hvd_adapters.data.complexity import dataset_stats, stats_figure

    for root, experts in ((user_root, None), (user_root, [0, 1]), (toy_root, None)):
        stats = dataset_stats(root, expert_episodes=experts)
        composition, complexity = stats_figure(stats).axes
        drawn = sum(bar.get_height() for bar in composition.patches)
        assert drawn == stats["composition"]["frames"]  # no empty panel, with source or not
        assert any(bar.get_height() > 0 for bar in complexity.patches)


# ---- 4. the cost of the defaults and the Python keyword ------------------------------------------
def test_the_readme_says_what_the_defaults_cost_and_has_a_quick_start():
    readme = (REPO / "README.md").read_text()
    defaults = HVDConfig()
    assert f"{defaults.critic_steps:,} critic + {defaults.policy_steps:,}" in readme
    blocks = re.findall(r"^```bash\n(.*?)^```", readme, re.S | re.M)
    quick = next(b for b in blocks if "--out runs/quick " in b)
    argv = shlex.split(quick.replace("\\\n", " "))
    steps = {a.split("=")[0]: int(a.split("=")[1]) for a in argv
             if re.fullmatch(r"\w+_steps=\d+", a)}
    assert steps and all(100 <= n <= 1000 for n in steps.values())  # a few hundred
    assert "critic_preset=tiny" in argv and "--expert-episodes" in argv


def test_training_at_the_paper_scale_on_a_cpu_says_so_first(user_root, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    # the defaults; --out under a file stops the run right after the note, before any work
    code = main(["--policy", "dp", "--dataset", str(user_root), "--out", str(blocker / "run"),
                 "--expert-episodes", EXPERTS])
    err = capsys.readouterr().err
    assert code == 2 and "lies under the file" in err
    assert "30,000 critic + 50,000 policy steps (critic_preset paper) on the CPU" in err
    assert "--set critic_steps=200 --set policy_steps=200" in err
    main(["--policy", "dp", "--dataset", str(user_root), "--out", str(blocker / "run"),
          "--expert-episodes", EXPERTS, *TINY])
    assert "note:" not in capsys.readouterr().err  # a small run is not told


def test_loading_without_source_names_the_python_keyword(user_root):
    from hvd_adapters.data.offline import DatasetError, load_lerobot_dataset

    with pytest.raises(DatasetError, match=r"expert_episodes=\[0, 1, 5\]\) in Python"):
        load_lerobot_dataset(user_root)
    data = load_lerobot_dataset(user_root, expert_episodes=[0, 1])
    assert data.is_expert.sum().item() == 2 * FRAMES and data.action.shape[1] == ACTION_DIM


# ---- 5. label ------------------------------------------------------------------------------------
def _annotations(path: Path, entries: dict) -> Path:
    path.write_text(json.dumps({str(k): v for k, v in entries.items()}))
    return path


def test_label_rewards_are_the_stage_score_at_its_end_frame(user_root, tmp_path):
    from hvd_adapters.data.offline import load_lerobot_dataset

    notes = {e: {"stage_end_frames": [9, FRAMES - 1], "stage_scores": [0.5, 1.0]}
             for e in range(EPISODES)}
    notes[0]["stage_scores"] = [1.0, 1.0]
    notes[5] = {"stage_end_frames": [FRAMES - 1], "stage_scores": [0.0], "truncated": True}
    notes[4]["terminal"] = False  # the same as "truncated": true
    out = tmp_path / "labelled"
    assert main(["label", str(user_root), "--annotations",
                 str(_annotations(tmp_path / "stages.json", notes)), "--out", str(out)]) == 0
    data = load_lerobot_dataset(out, expert_episodes=[0, 1])
    reward = data.reward.view(EPISODES, FRAMES).numpy()
    done = data.done.view(EPISODES, FRAMES).numpy()
    assert reward[1, 9] == 0.5 and reward[1, -1] == 1.0
    assert np.allclose(np.delete(reward[1], [9, FRAMES - 1]), -0.001)
    assert reward[5, -1] == 0.0 and np.allclose(reward[5, :-1], -0.001)
    # every episode ends done, a failed one (a stage below 1) too, unless it is named truncated
    for e in (0, 1, 2, 3):
        assert done[e, -1] and not done[e, :-1].any()
    assert not done[4].any() and not done[5].any()


def test_label_truncated_episodes_from_the_flag(user_root, tmp_path, capsys):
    from hvd_adapters.data.offline import load_lerobot_dataset

    notes = {e: {"stage_end_frames": [FRAMES - 1], "stage_scores": [0.5]} for e in range(EPISODES)}
    out = tmp_path / "labelled"
    assert main(["label", str(user_root), "--annotations",
                 str(_annotations(tmp_path / "stages.json", notes)), "--out", str(out),
                 "--truncated-episodes", "2,3"]) == 0
    done = load_lerobot_dataset(out, expert_episodes=[0, 1]).done.view(EPISODES, FRAMES)
    assert done[:, -1].tolist() == [True, True, False, False, True, True]
    assert main(["label", str(user_root), "--annotations", str(tmp_path / "stages.json"),
                 "--out", str(tmp_path / "other"), "--truncated-episodes", "99"]) == 2
    assert not (tmp_path / "other").exists()
    assert main(["label", str(user_root), "--annotations", str(tmp_path / "stages.json"),
                 "--out", str(tmp_path / "other"), "--truncated-episodes", "x"]) == 2
    assert "--truncated-episodes 'x'" in capsys.readouterr().err


@pytest.mark.parametrize("bad, named", [
    ({e: {"stage_end_frames": [29], "stage_scores": [1.0]} for e in range(5)},
     r"episodes \[5\] have no annotation"),
    ({e: {"stage_end_frames": [30], "stage_scores": [1.0]} for e in range(6)},
     r"episode 0 \(30 frames, 0\.\.29\): stage end frame 30 is outside"),
    ({e: {"stage_end_frames": [29], "stage_scores": [0.7]} for e in range(6)},
     r"episode 0 .*0\.7 is not a rubric score"),
])
def test_a_bad_annotation_is_named_and_nothing_is_written(user_root, tmp_path, capsys, bad,
                                                          named):
    out = tmp_path / "labelled"
    code = main(["label", str(user_root), "--annotations",
                 str(_annotations(tmp_path / "stages.json", bad)), "--out", str(out)])
    assert code == 2 and re.search(named, capsys.readouterr().err)
    assert not out.exists() and list(tmp_path.iterdir()) == [tmp_path / "stages.json"]


def test_the_exported_policy_takes_a_state_tensor_in_lerobot(user_run, tmp_path):
    """The docs' LeRobot snippet: a float32 tensor [state_dim] through LeRobot's processors."""
    import torch
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    assert main(["export", str(user_run), "--out", str(tmp_path / "export")]) == 0
    path = str(tmp_path / "export" / "pretrained_model")
    cfg = PreTrainedConfig.from_pretrained(path)
    policy = get_policy_class(cfg.type).from_pretrained(path)
    pre, post = make_pre_post_processors(cfg, pretrained_path=path)
    state = torch.zeros(cfg.input_features["observation.state"].shape)
    action = post(policy.select_action(pre({"observation.state": state,
                                            "observation.environment_state": state})))
    assert tuple(action.shape) == (1, ACTION_DIM)


# ---- 6. list into a closed pipe ------------------------------------------------------------------
def test_list_into_a_closed_pipe_ends_quietly():
    """`hvd-wrap list | head -1`: the reader is gone before list writes."""
    child = subprocess.Popen([sys.executable, "-m", "hvd_adapters.cli", "list"], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    child.stdout.close()  # the pipe's only reader closes it: list's writes hit EPIPE
    stderr = child.stderr.read().decode()
    assert child.wait(timeout=120) == 0
    assert "Traceback" not in stderr and "BrokenPipeError" not in stderr, stderr
