"""Recipes: validation messages name the key; overrides; defaults."""
from __future__ import annotations

import pytest

from curate import recipe as rcp

GOOD = {
    "output": "out/demo",
    "sources": [{"name": "robosuite_lift", "format": "lerobot", "path": "/data/lift", "fps": 2.0,
                 "camera": "observation.images.agentview", "splits": ["train"], "embodiment": "panda",
                 "action_chunk": 10}],
    "resolution": [256, 256],
}


def test_good_recipe_gets_defaults():
    r = rcp.validate(GOOD)
    assert r["seed"] == 0 and r["ingest"]["episodes_per_shard"] == 64
    assert r["sources"][0]["holdout"] == {"rule": "none", "fraction": 0.05, "seed": 0}


@pytest.mark.parametrize("mutate, where, what", [
    (lambda r: r["sources"][0].update(fps=-1), "sources[0].fps", "less than or equal to the minimum"),
    (lambda r: r["sources"][0].update(format="rlds"), "sources[0].format", "is not one of"),
    (lambda r: r["sources"][0].update(fsp=2), "sources[0]", "fsp"),
    (lambda r: r.pop("output"), "(top level)", "'output' is a required property"),
    (lambda r: r.update(resolution=[256]), "resolution", "too short"),
    (lambda r: r["sources"].append(dict(r["sources"][0])), "sources", "repeated: robosuite_lift"),
])
def test_bad_recipe_names_key_and_problem(mutate, where, what):
    import copy

    r = copy.deepcopy(GOOD)
    mutate(r)
    with pytest.raises(rcp.RecipeError) as ei:
        rcp.validate(r)
    msg = str(ei.value)
    assert where in msg and what in msg, msg


def test_overrides(tmp_path):
    p = tmp_path / "r.yaml"
    import yaml

    p.write_text(yaml.safe_dump(GOOD))
    r = rcp.load(p, ["sources[0].fps=3", "train.steps=100", "resolution=[128, 96]"])
    assert r["sources"][0]["fps"] == 3 and r["train"]["steps"] == 100 and r["resolution"] == [128, 96]
    with pytest.raises(rcp.RecipeError, match="sources\\[3\\]"):
        rcp.load(p, ["sources[3].fps=3"])
    with pytest.raises(rcp.RecipeError, match="KEY=VALUE"):
        rcp.load(p, ["nonsense"])


def test_yaml_is_safe_loaded(tmp_path):
    p = tmp_path / "evil.yaml"
    p.write_text("output: !!python/object/apply:os.system ['echo pwned']\nsources: []\n")
    with pytest.raises(rcp.RecipeError, match="not valid YAML"):
        rcp.load(p)


def test_shipped_recipes_validate():
    from pathlib import Path

    recipes = sorted((Path(__file__).parent.parent / "recipes").glob("*.yaml"))
    assert recipes, "recipes/ is empty"
    for p in recipes:
        rcp.load(p)


def test_holdout_rules():
    from curate.splits import holdout_mask

    keys = [f"k{i}" for i in range(2000)]
    m = holdout_mask(keys, ["t"] * 2000, [1.0] * 2000, "uniform", 0.05)
    assert 0.03 < sum(m) / 2000 < 0.07
    assert m == holdout_mask(list(reversed(keys)), ["t"] * 2000, [1.0] * 2000, "uniform", 0.05)[::-1]
    assert holdout_mask(["a", "b", "c"], ["x", "x", "y"], [3.0, 2.0, 9.0], "shortest_per_instruction") == [False, True, True]
    assert holdout_mask(["a", "b"], ["x", "y"], [1, 2], "all") == [True, True]
    assert holdout_mask(["a", "b"], ["x", "y"], [1, 2], "none") == [False, False]


def test_setting_reads_the_recipe_then_the_schema_default():
    from curate.recipe import schema_default, setting

    assert setting({}, "seed") == 0 and setting({"seed": 3}, "seed") == 3
    assert setting({"encode": {"rewind_ratio": 0.2}}, "encode.rewind_ratio") == 0.2
    assert setting({"encode": {"rewind_ratio": None}}, "encode.rewind_ratio") == schema_default("encode.rewind_ratio")
    assert setting({}, "ingest.non_finite") == "drop" and setting({"train": {}}, "train.workers") == 1
