"""`curate score` command-line surface (no Ray needed for usage errors)."""
from __future__ import annotations

import yaml
from click.testing import CliRunner

from curate.cli import main


def test_score_help_lists_options():
    r = CliRunner().invoke(main, ["score", "--help"])
    assert r.exit_code == 0
    for opt in ("--checkpoint", "--stride", "--steps", "--samples", "--batch-size", "--gpus-per-actor",
                "--exact / --fast", "--episodes-per-unit", "--seed", "--block", "--device"):
        assert opt in r.output


def test_score_usage_errors(tmp_path, checkpoint):
    rec = tmp_path / "r.yaml"
    rec.write_text(yaml.safe_dump({"output": str(tmp_path / "o"),
                                   "sources": [{"name": "d", "format": "lerobot", "path": "/x"}]}))
    r = CliRunner().invoke(main, ["score", str(rec)])
    assert r.exit_code == 2 and "no checkpoint" in r.output
    r = CliRunner().invoke(main, ["score", str(rec), "--checkpoint", str(checkpoint)])
    assert r.exit_code == 2 and "no catalog" in r.output
    r = CliRunner().invoke(main, ["score", str(rec), "--checkpoint", str(checkpoint), "--set", "score.stride=9"])
    assert r.exit_code == 2 and "score.stride" in r.output
