"""Recipes and `lidarnav reproduce`: a recipe is checked before anything runs, and the tiny recipe
runs every stage end to end, then skips everything, then reruns only training and what follows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lidarnav.recipe.reproduce import STAGES, Work, assess, plan, reproduce
from lidarnav.recipe.spec import RecipeError, load_recipe
from lidarnav.models.checkpoint import load_policy

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "recipes" / "tiny.toml"


def _recipe(tmp_path: Path, text: str, name: str = "r.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _edit(old: str, new: str, source: Path = TINY) -> str:
    text = source.read_text()
    assert old in text
    return text.replace(old, new)


@pytest.mark.parametrize("old, new, message", [
    ("km = 0.08", "km = 0.08\nswerve_evry = 50", "'swerve_evry' is no option of lidarnav simulate"),
    ("km = 0.08", "", "[[drives]] lane: needs towns and km"),
    ('towns = "train-1..2"', 'towns = ["test-1"]', "test-1 is of the test split"),
    ('towns = ["dev-0"]', 'towns = ["train-9"]', "from dev towns, not train-9"),
    ('towns = "train-1..2"', 'towns = ["dev-1"]', "dev-1 is a dev town"),
    ("voxel_size = 0.4", "voxel_size = 0.2", "trains at voxel_size 0.4 on caches of 0.2"),
    ('head = "deterministic"', 'init = "x.pt"', "trains from nothing"),
    ('head = "deterministic"', 'head = "bayesian"', "[variants.deterministic]: invalid TrainConfig"),
    ('suite = "lane"', 'suite = "lane"\nlead_s = 0.3', "belong to the deployment setting"),
    ('models = "*"', 'models = ["nav", "pointnet"]', "no model named ['pointnet']"),
    ('suite = "lane"', 'suite = "parking"', "lidarnav drive refuses"),
])
def test_a_bad_recipe_is_refused_naming_table_and_key(tmp_path, old, new, message):
    with pytest.raises(RecipeError) as err:
        load_recipe(_recipe(tmp_path, _edit(old, new)))
    assert message in str(err.value)
    assert str(tmp_path / "r.toml") in str(err.value)


def test_the_shipped_recipes_read(tmp_path):
    for path in sorted((ROOT / "recipes").glob("*.toml")):
        recipe = load_recipe(path)
        units = plan(recipe, Work(tmp_path / path.stem))
        assert [len(units[s]) > 0 for s in STAGES] == [True] * len(STAGES), path


def test_cycled_settings_and_seeds():
    recipe = load_recipe(TINY)
    lane = [d for d in recipe.drives if d.role == "train"]
    assert [d.town for d in lane] == ["1", "2"]  # training towns by number, as `lidarnav simulate --town N`
    assert ["--steer-noise", "0.012", "--seed", "1"] == list(lane[0].args[2:6])
    assert ["--steer-noise", "0.02", "--seed", "2"] == list(lane[1].args[2:6])
    val = [d for d in recipe.drives if d.role == "val"]
    assert val[0].town == "dev-0" and "100" in val[0].args


@pytest.mark.slow
def test_tiny_recipe_end_to_end_then_skipped_then_rerun_from_training(tmp_path):
    pytest.importorskip("open3d", reason="the simulator's ray caster (open3d) is not installed")
    work = Work(tmp_path / "work")
    first = reproduce(load_recipe(TINY), work, workers=2)
    assert all(u.state != "kept" for stage in STAGES for u in first[stage])
    for name in ("nav", "deterministic"):
        policy, record = load_policy(work / f"models/{name}.pt")
        assert record["train_config"]["epochs"] == 1
    results = json.loads((work / "evaluate/lane.json").read_text())["results"]
    assert {r["controller"].split(" / ")[0] for r in results} == {"nav", "deterministic"}
    assert "## Time per stage" in (work / "REPORT.md").read_text()
    assert not any((work / "drives").glob("*/velodyne_points/data")), "keep_scans = false deletes the scans"
    stamps = {p: p.stat().st_mtime_ns for p in (work / "stamps").rglob("*.json")}

    again = reproduce(load_recipe(TINY), work, workers=2)
    assert all(u.state == "kept" for stage in STAGES for u in again[stage])
    assert stamps == {p: p.stat().st_mtime_ns for p in (work / "stamps").rglob("*.json")}

    changed = _recipe(tmp_path, _edit("max_samples = 48", "max_samples = 40"), "tiny.toml")
    third = reproduce(load_recipe(changed), work, workers=2)
    assert {s: {u.state for u in third[s]} for s in STAGES} == {
        "simulate": {"kept"}, "prepare": {"kept"}, "train": {"run"}, "evaluate": {"run"}, "report": {"run"}}
    assert "max_samples=48 -> max_samples=40" in third["train"][0].reason
    assert "its inputs changed (train/nav" in third["evaluate"][0].reason
    assert load_policy(work / "models/nav.pt")[1]["train_config"]["max_samples"] == 40

    # a prepare setting changed after the scans were deleted: the drives are simulated again first
    redo = load_recipe(_recipe(tmp_path, _edit("voxel_size = 0.4", "voxel_size = 0.4\nmin_range = 2.5", changed), "t2.toml"))
    units = plan(redo, work)
    assess(units, work)
    assert all(u.state == "run" and "scans were deleted" in u.reason for u in units["simulate"])
    assert all("--min-range" in u.reason for u in units["prepare"])


def test_a_variant_with_prepare_settings_of_its_own_trains_on_caches_of_its_own(tmp_path):
    recipe = load_recipe(ROOT / "recipes" / "cpu.toml")
    units = plan(recipe, Work(tmp_path))
    fine = next(u for u in units["train"] if u.name == "voxel-0.2")
    nav = next(u for u in units["train"] if u.name == "nav")
    assert {u.outputs[0].parent.name for u in fine.inputs} == {"caches-voxel-0.2"}
    assert {u.outputs[0].parent.name for u in nav.inputs} == {"caches"}
    assert len(fine.inputs) == len(nav.inputs) == len(units["simulate"])
    assert all("--voxel-size 0.2" in " ".join(u.argv) for u in fine.inputs)
    assert {u.name.partition("@")[0] for u in fine.inputs} == {u.name for u in units["simulate"]}


def test_a_config_file_is_read_beside_the_recipe_and_its_content_is_a_setting(tmp_path):
    (tmp_path / "mine.json").write_text(json.dumps({"voxel_size": 0.4, "epochs": 1}))
    path = _recipe(tmp_path, _edit('config = "cpu"', 'config = "mine.json"'))
    nav = plan(load_recipe(path), Work(tmp_path / "w"))["train"][0]
    assert nav.argv[nav.argv.index("--config") + 1] == str((tmp_path / "mine.json").resolve())
    before = nav.digest
    (tmp_path / "mine.json").write_text(json.dumps({"voxel_size": 0.4, "epochs": 2}))
    assert plan(load_recipe(path), Work(tmp_path / "w"))["train"][0].digest != before
