"""The click layer: version, help, global options, recipe errors before any work."""
from __future__ import annotations

from click.testing import CliRunner

from curate import __version__
from curate.cli import main


def test_version_and_help():
    r = CliRunner().invoke(main, ["--version"])
    assert r.exit_code == 0 and __version__ in r.output
    r = CliRunner().invoke(main, ["--help"])
    assert r.exit_code == 0
    for opt in ("--address", "--num-cpus", "--overwrite", "--strict", "--quiet", "--verbose", "ingest"):
        assert opt in r.output
    r = CliRunner().invoke(main, ["ingest", "--help"])
    assert r.exit_code == 0 and "--source" in r.output and "--overwrite" in r.output


def test_bad_recipe_rejected_before_work(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text("output: out\nsources:\n  - {name: a, format: lerobot, path: /nope, fps: 0}\n")
    r = CliRunner().invoke(main, ["ingest", str(p), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2
    assert "sources[0].fps" in r.output
    assert not (tmp_path / "o").exists()


def test_source_spec_needs_format():
    r = CliRunner().invoke(main, ["ingest", "--source", "/data/x", "--out", "o"])
    assert r.exit_code == 2 and "FORMAT:PATH" in r.output


def test_synth_then_bench_linear(tmp_path):
    import json

    r = CliRunner().invoke(main, ["synth", "--out", str(tmp_path / "d"), "--episodes", "6", "--seed", "3",
                                  "--resolution", "64", "64"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "d" / "meta" / "info.json").exists() and (tmp_path / "d" / "annotations.parquet").exists()
    r = CliRunner().invoke(main, ["bench", "--annotations", str(tmp_path / "d" / "annotations.parquet"),
                                  "--baseline", "linear", "--out", str(tmp_path / "b")])
    assert r.exit_code == 0, r.output
    assert "Retry-VOC" in r.output and "-1.000" in r.output
    m = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert m["tables"]["expert_voc"]["linear"]["Average"]["mean"] == 1.0
