"""Every recipe in recipes/ loads and validates; the CPU-scale ones train a few steps."""

from pathlib import Path

import pytest
import yaml

from hvd_adapters.cli import main
from hvd_adapters.config import ConfigError
from hvd_adapters.recipes import load_recipe, resolve_config

RECIPE_DIR = Path(__file__).resolve().parent.parent / "recipes"
BASES = sorted((RECIPE_DIR / "base").glob("*.yaml"))  # what the recipes start from
RECIPES = sorted(r for r in RECIPE_DIR.rglob("*.yaml") if r not in BASES)
SMALL = [r for r in RECIPES if r.parent.name == "wb50-sim"]
FEW_STEPS = ["--set", "critic_steps=2", "--set", "policy_steps=2", "--set", "critic_preset=tiny",
             "--set", "policy_options.preset=tiny", "--set", "log_freq=1", "--set",
             "progress=false", "--set", "critic_batch_size=8", "--set", "policy_batch_size=4",
             "--set", "critic_chunk_size=4"]


def test_there_is_a_recipe_per_backbone_dataset_and_variant():
    names = {(r.parts[-3], r.parts[-2], r.stem) for r in RECIPES}
    for backbone in ("pi0", "wbvima", "dp"):
        for dataset in ("wb50", "wb50-sim"):
            for variant in ("hvd", "il_expert", "il_all", "hvd_flat", "order_base_torso_arm",
                            "order_torso_arm_base", "order_arm_torso_base", "residual",
                            "multitask"):
                assert (backbone, dataset, variant) in names


@pytest.mark.parametrize("recipe", RECIPES, ids=lambda p: "/".join(p.parts[-3:]))
def test_recipe_validates(recipe):
    config = resolve_config(str(recipe), [], None, None)
    assert config.policy.type == recipe.parts[-3]
    assert config.dataset.root.startswith(recipe.parts[-2])
    if recipe.stem == "il_expert":
        assert config.method == "il_expert"
    if recipe.stem == "hvd_flat":
        assert config.hierarchy == "flat"
    if recipe.stem == "multitask":
        assert config.tasks is None
    if recipe.stem == "residual":
        assert config.critic["residual"] is True


def test_recipes_are_a_base_and_each_variants_few_lines():
    """Each backbone/dataset's hvd.yaml starts from base/<dataset>.yaml; every other variant
    starts from its hvd.yaml and holds only what it changes (a few lines)."""
    assert sorted(b.stem for b in BASES) == ["wb50", "wb50-sim"]
    for recipe in RECIPES:
        data = yaml.safe_load(recipe.read_text())
        expected = f"../../base/{recipe.parts[-2]}.yaml" if recipe.stem == "hvd" else "hvd.yaml"
        assert data["base"] == expected, recipe
        settings = [line for line in recipe.read_text().splitlines()
                    if line.strip() and not line.startswith("#")]
        assert len(settings) <= (8 if recipe.stem == "hvd" else 4), (recipe, settings)


def test_a_variant_resolves_to_its_base_plus_its_lines():
    hvd = load_recipe(RECIPE_DIR / "dp" / "wb50-sim" / "hvd.yaml")
    flat = load_recipe(RECIPE_DIR / "dp" / "wb50-sim" / "hvd_flat.yaml")
    assert flat == {**hvd, "hierarchy": "flat"}
    assert hvd["critic_preset"] == "cpu" and hvd["policy"] == "dp"  # from base/ and its own
    residual = load_recipe(RECIPE_DIR / "pi0" / "wb50-sim" / "residual.yaml")
    assert residual["critic"] == {"residual": True}
    assert residual["policy_options"] == {"preset": "tiny", "pi0": {"max_state_dim": 64}}


def test_base_is_resolved_relative_to_the_recipe_and_merges(tmp_path):
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "root.yaml").write_text(
        "policy: dp\ndataset: toy\ncritic: {width: 64, depth: 2}\n"
        "hierarchy: {base: [0, 1], arm: [2, 3]}\npolicy_options: {preset: tiny}\n")
    (tmp_path / "mid.yaml").write_text("base: shared/root.yaml\ncritic: {depth: 1}\n")
    (tmp_path / "leaf.yaml").write_text("base: mid.yaml\nhierarchy: {all: '0:4'}\n"
                                        "policy_options: {diffusion: {horizon: 8}}\n")
    leaf = load_recipe(tmp_path / "leaf.yaml")
    assert leaf["critic"] == {"width": 64, "depth": 1}  # mappings merge key by key
    assert leaf["hierarchy"] == {"all": "0:4"}  # a hierarchy is replaced whole, not merged
    assert leaf["policy_options"] == {"preset": "tiny", "diffusion": {"horizon": 8}}
    assert "base" not in leaf
    (tmp_path / "two.yaml").write_text("base: [shared/root.yaml, mid.yaml]\nseed: 3\n")
    assert load_recipe(tmp_path / "two.yaml")["seed"] == 3


@pytest.mark.parametrize("text, message", [
    ("base: nowhere.yaml\n", "nowhere.yaml (the base of "),
    ("base: os.system\n", "os.system (the base of "),  # a name is a file, never code
    ("base: {a: 1}\n", "base must name a recipe file"),
    ("base: loop.yaml\n", "inherits from itself"),
])
def test_a_bad_base_is_refused(tmp_path, text, message):
    recipe = tmp_path / "loop.yaml"
    recipe.write_text(text)
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        load_recipe(recipe)


def test_every_base_loads_but_is_no_recipe_alone():
    for base in BASES:
        with pytest.raises(ConfigError, match="no policy given"):
            resolve_config(str(base), [], None, None)


@pytest.mark.parametrize("recipe", SMALL, ids=lambda p: "/".join(p.parts[-3:]))
def test_small_recipe_runs_a_few_steps(recipe, toy_root, toy_root_rgb_pcd, tmp_path):
    """pi0 needs a camera and WB-VIMA reads point clouds: they train on the toy dataset with
    both (so both phases run end to end with images and point clouds)."""
    out = tmp_path / "run"
    root = toy_root if recipe.parts[-3] == "dp" else toy_root_rgb_pcd
    code = main(["--recipe", str(recipe), "--dataset", str(root), "--out", str(out),
                 *FEW_STEPS])
    assert code == 0
    assert (out / "summary.json").is_file() and (out / "config.json").is_file()
    resolved = yaml.safe_load((out / "config.json").read_text())
    assert resolved["policy_steps"] == 2 and resolved["policy"]["type"] == recipe.parts[-3]


def test_recipe_key_typo_is_refused_and_writes_nothing(tmp_path, toy_root, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("policy: dp\ncritic_stpes: 10\n")
    out = tmp_path / "never"
    assert main(["--recipe", str(bad), "--dataset", str(toy_root), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "unknown setting(s) ['critic_stpes']" in err and "allowed:" in err
    assert not out.exists()


def test_recipe_wrong_type_names_the_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("policy: dp\ndataset: x\ncritic_steps: many\n")
    with pytest.raises(ConfigError, match="critic_steps must be int"):
        resolve_config(str(bad), [], None, None)


def test_set_overrides_nested_keys(tmp_path):
    recipe = RECIPES[0]
    config = resolve_config(str(recipe), ["policy_options.preset=tiny", "alpha=2"], None, None)
    assert config.policy_options["preset"] == "tiny" and config.alpha == 2.0


def test_recipe_must_be_a_mapping(tmp_path):
    bad = tmp_path / "list.yaml"
    bad.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="must be a mapping"):
        resolve_config(str(bad), [], None, None)


def test_critics_then_policy_subcommands(toy_root, tmp_path):
    import json

    out = tmp_path / "phased"
    assert main(["critics", "--policy", "dp", "--dataset", str(toy_root), "--out", str(out),
                 *FEW_STEPS]) == 0
    assert (out / "checkpoints" / "last").resolve().name.startswith("critics-")
    phases = {json.loads(x)["phase"] for x in (out / "logs/metrics.jsonl").read_text().splitlines()}
    assert "policy" not in phases
    assert main(["policy", "--out", str(out)]) == 0
    assert (out / "checkpoints" / "last").resolve().name == "policy-000002"


def test_tensorboard_logger_writes_events(toy_root, tmp_path):
    out = tmp_path / "tb"
    assert main(["--policy", "dp", "--dataset", str(toy_root), "--out", str(out), *FEW_STEPS,
                 "--set", "loggers=[tensorboard]"]) == 0
    assert list((out / "logs" / "tensorboard").glob("events.out.tfevents.*"))


@pytest.mark.parametrize("setting, message", [
    ("loggers=[mlflow]", "loggers ['mlflow'] unknown"),  # an unknown logger
    ("tasks=[3]", "task index 3 is out of range"),  # a task the dataset lacks
])
def test_refused_setting_writes_nothing(toy_root, tmp_path, capsys, setting, message):
    out = tmp_path / "never"
    assert main(["--policy", "dp", "--dataset", str(toy_root), "--out", str(out), *FEW_STEPS,
                 "--set", setting]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
