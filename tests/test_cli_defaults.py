"""Defaults in one place: the recipe schema. ``--help`` shows the schema's default, options not
given leave the recipe (then the schema) in charge, and a given option reaches the stage as a typed
value, never a string parsed back (``--lr 1e-5`` used to arrive as the YAML string ``'1e-05'``)."""
from __future__ import annotations

import pytest
from click.testing import CliRunner

from curate import recipe as rcp
from curate.cli import main
from curate.stage import StageError


def _help(*cmd) -> str:
    r = CliRunner().invoke(main, [*cmd, "--help"])
    assert r.exit_code == 0, r.output
    return " ".join(r.output.split())


def test_filter_help_shows_the_schema_defaults(monkeypatch):
    out = _help("filter")
    assert "--top FLOAT RANGE" in out and "[default: 0.7; 0<x<=1]" in out
    assert "[default: 10.0]" in out and "[default: 2.0; x>0]" in out
    assert "Example: curate filter" in out
    # the text comes from the schema: another schema default shows up in --help
    from curate.cli import SchemaOption

    monkeypatch.setattr(rcp, "schema_default", lambda key: 0.42 if key == "filter.top" else None)
    assert SchemaOption(["--top"], schema_key="filter.top").schema_default == "0.42"


@pytest.mark.parametrize("cmd", [("ingest",), ("synth",), ("check",), ("train",), ("score",), ("fit",),
                                 ("filter",), ("bench",), ("report",), ("demo",), ("pretrain", "vae"),
                                 ("pretrain", "video")])
def test_every_command_help_has_an_example(cmd):
    assert f"Example: curate {' '.join(cmd)}" in _help(*cmd)


def test_score_help_shows_schema_defaults():
    out = _help("score")
    assert "[default: 8; x>=1]" in out and "[default: auto]" in out and "[default: 64; x>=1]" in out


def _recipe(tmp_path, extra: str = "") -> str:
    p = tmp_path / "r.yaml"
    p.write_text(f"output: {tmp_path / 'out'}\nsources:\n  - {{name: a, format: lerobot, path: {tmp_path}}}\n"
                 + extra)
    return str(p)


class _Captured(StageError):
    pass


def test_train_lr_override_reaches_the_stage_as_a_float(tmp_path, monkeypatch):
    import curate.stages.train as train

    seen = {}

    def fake(r, overwrite=False, quiet=False):
        seen.update(r)
        raise _Captured("captured")

    monkeypatch.setattr(train, "run_train", fake)
    r = CliRunner().invoke(main, ["train", _recipe(tmp_path), "--lr", "1e-5", "--steps", "7",
                                  "--set", "train.steps=3"])
    assert "captured" in r.output, r.output
    assert seen["train"]["lr"] == 1e-5 and isinstance(seen["train"]["lr"], float)
    assert seen["train"]["steps"] == 7  # a named option wins over --set (as before)


def test_score_overrides_are_typed_values(tmp_path, monkeypatch):
    import curate.stages.score as score

    seen = {}

    class Fake:
        def __init__(self, out, r):
            seen.update(r)
            raise _Captured("captured")

    monkeypatch.setattr(score, "ScoreStage", Fake)
    r = CliRunner().invoke(main, ["score", _recipe(tmp_path, "score: {block: 4}\n"), "--gpus-per-actor", "0.00001",
                                  "--stride", "2", "--device", "cpu", "--fast"])
    assert "captured" in r.output, r.output
    s = seen["score"]
    assert s["gpus_per_actor"] == 1e-5 and isinstance(s["gpus_per_actor"], float)
    assert s["stride"] == 2 and s["device"] == "cpu" and s["exact"] is False
    assert s["block"] == 4 and "batch_size" not in s  # not given: the recipe's value, else the schema's default
    from curate.stages.score import score_config

    assert score_config(seen)["batch_size"] == rcp.schema_default("score.batch_size") == 8


def test_filter_cli_over_recipe_over_schema(tmp_path, monkeypatch):
    import curate.stages.filter as filt

    seen = {}

    def fake(quality_dir, out, cfg, **kw):
        seen["cfg"] = cfg
        raise _Captured("captured")

    monkeypatch.setattr(filt, "run_filter", fake)
    q = tmp_path / "quality"
    q.mkdir()
    rec = _recipe(tmp_path, "filter: {top: 1, tau: 3, extend: 2}\n")
    r = CliRunner().invoke(main, ["filter", str(q), "--recipe", rec, "--extend", "5", "--copy"])
    assert "captured" in r.output, r.output
    cfg = seen["cfg"]
    assert cfg.top == 1.0 and isinstance(cfg.top, float)  # the recipe's, as the field's type
    assert cfg.tau == 3.0 and cfg.extend == 5 and cfg.hardlink is False
    assert cfg.clip == rcp.schema_default("filter.clip") and cfg.rule == rcp.schema_default("filter.rule")
    r = CliRunner().invoke(main, ["filter", str(q), "--awr", "--tau", "2.5"])
    assert "captured" in r.output and seen["cfg"].rule == "awr" and seen["cfg"].tau == 2.5
    assert seen["cfg"].top == rcp.schema_default("filter.top")


def test_typed_override_is_set_as_is_and_string_override_parsed():
    base = {"output": "o", "sources": [{"name": "a", "format": "lerobot", "path": "/x"}]}
    r = rcp.load(None, [("score.device", "yes"), "score.stride=2", ("train.lr", 1e-5)], base=base)
    assert r["score"]["device"] == "yes"  # as YAML it would be True
    assert r["score"]["stride"] == 2 and r["train"]["lr"] == 1e-5
    with pytest.raises(rcp.RecipeError, match="score.stride"):
        rcp.load(None, [("score.stride", "2")], base=base)  # a typed value is validated, not coerced


def test_stage_defaults_are_the_schema_defaults():
    from curate.stages.encode import ENCODE_DEFAULTS
    from curate.stages.filter import FilterConfig
    from curate.stages.score import DEFAULTS
    from curate.stages.train_config import MODEL_DEFAULTS, TRAIN_DEFAULTS

    assert TRAIN_DEFAULTS == rcp.section_defaults("train") and ENCODE_DEFAULTS == rcp.section_defaults("encode")
    from curate.stages.pretrain import VAE_DEFAULTS, VIDEO_DEFAULTS

    assert DEFAULTS == rcp.section_defaults("score")
    assert {"vae": VAE_DEFAULTS, "video": VIDEO_DEFAULTS} == rcp.section_defaults("pretrain")
    m = rcp.section_defaults("model")
    assert all(MODEL_DEFAULTS[k] == m[k] for k in MODEL_DEFAULTS)
    f = FilterConfig()
    assert all(getattr(f, k) == v for k, v in rcp.section_defaults("filter").items())
