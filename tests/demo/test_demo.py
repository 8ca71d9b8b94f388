"""curate demo end to end (a quick, small run: the real stages, fewer episodes and steps)."""
from __future__ import annotations

import json

import polars as pl
import pytest
from click.testing import CliRunner

from curate.cli import main


@pytest.mark.slow
def test_demo_quick(tmp_path, ray_local):
    out = tmp_path / "demo"
    r = CliRunner().invoke(main, ["demo", "--out", str(out), "--quick", "--set", "train.steps=30",
                                  "--set", "train.checkpoint_every=30", "--set", "encode.window_stride=3",
                                  "--set", "demo.train_data.episodes=48"])
    assert r.exit_code == 0, r.output
    for name in ("Hesitation-RMSE", "Retry-VOC", "Expert-VOC", "WVM", "linear", "kept", "report"):
        assert name in r.output
    s = json.loads((out / "demo_summary.json").read_text())
    assert set(s["timings"]) == {"synth", "ingest", "encode", "train", "score", "bench", "filter", "report"}
    # every stage's output is where the summary says
    cat = pl.read_parquet(out / "ingest" / "episodes.parquet")
    assert (cat["status"] == "ok").all()
    assert set(cat.filter(pl.col("dataset") == "evalset")["pool"]) == {"eval"}
    vals = pl.read_parquet(out / "quality" / "values.parquet")
    assert set(vals["dataset"]) == {"evalset"}  # only the held-out set is scored
    assert vals.height == cat.filter(pl.col("dataset") == "evalset")["n_source_frames"].sum()
    rep = json.loads((out / "filtered" / "filter_report.json").read_text())
    assert rep["totals"]["bytes_reencoded"] == 0 and 0.6 < rep["kept_fraction"] <= 0.75
    assert (out / "filtered" / "evalset" / "meta" / "info.json").exists()
    html = (out / "report.html").read_text()
    assert "Suboptimal-Value-Bench" in html and html.count("data:image/png;base64,") >= 4
