"""``dropped.parquet``: one row per dropped run with its reason, for a small filter run over the
shared LeRobot v3.0 sample (written by lerobot itself). The expected runs are re-derived here in
plain Python from the quality table and the output's lineage, independent of the code."""
from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from curate.stages.filter import FilterConfig, run_filter
from tests.filter.helpers import lerobot_episodes, setup

SAMPLES = Path(__file__).resolve().parents[2].parent / "shared" / "samples"
V30 = SAMPLES / "lerobot-v3.0"
H = 10  # the catalog's action_chunk: the default --min-run
N_NAN = 4  # the first frames of the first episode get a NaN Δ


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    if not V30.is_dir():
        pytest.skip(f"shared samples not found at {SAMPLES}")
    base = tmp_path_factory.mktemp("dropped")
    q = setup(base, [("v30", "lerobot", str(V30), *lerobot_episodes("v30", str(V30)))])
    c = pl.read_parquet(q / "chunks.parquet")
    key0 = c["episode_key"][0]
    c = c.with_columns(pl.when((pl.col("episode_key") == key0) & (pl.col("frame_index") < N_NAN))
                       .then(float("nan")).otherwise(pl.col("delta")).cast(pl.Float32).alias("delta"))
    c.write_parquet(q / "chunks.parquet")
    reps = {"cut": run_filter(q, base / "cut", FilterConfig()),
            "weights": run_filter(q, base / "weights", FilterConfig(mode="weights")),
            "episodes": run_filter(q, base / "episodes", FilterConfig(rule="episodes", top=0.5)),
            "awr": run_filter(q, base / "awr", FilterConfig(rule="awr"))}
    return {"base": base, "q": q, "reports": reps, "chunks": c.sort("episode_key", "frame_index")}


def _runs(per_frame: list) -> list[tuple]:
    """[(reason, a, b)] of consecutive equal non-None reasons."""
    out, f = [], 0
    for r, grp in itertools.groupby(per_frame):
        n = len(list(grp))
        if r is not None:
            out.append((r, f, f + n))
        f += n
    return out


def _table(base: Path, run: str) -> pl.DataFrame:
    return pl.read_parquet(base / run / "dropped.parquet")


def test_cut_mode_every_dropped_frame_once_with_its_reason(small):
    rep = small["reports"]["cut"]
    kappa = rep["kappa"]
    lin = pl.read_parquet(small["base"] / "cut" / "v30" / "meta" / "curate_lineage.parquet")
    out = set(zip(lin["episode_key"].to_list(), lin["source_frame_index"].to_list()))
    d = _table(small["base"], "cut")
    assert d.columns == ["dataset", "source", "episode_key", "episode_index", "from_frame", "to_frame", "frames",
                         "effect", "rule", "reason", "value", "threshold"]
    expected = []
    for (key,), e in small["chunks"].group_by(["episode_key"], maintain_order=True):
        delta = e["delta"].to_numpy().astype(np.float64)
        why = []
        for f, x in enumerate(delta):
            if (key, f) in out:
                why.append(None)
            elif not np.isfinite(x):
                why.append("delta_not_finite")
            elif x < kappa:
                why.append("delta_below_kappa")
            else:
                why.append("run_shorter_than_min_run")
        for r, a, b in _runs(why):
            val = {"delta_not_finite": None, "delta_below_kappa": float(delta[a:b].max()),
                   "run_shorter_than_min_run": float(b - a)}[r]
            thr = {"delta_not_finite": None, "delta_below_kappa": kappa, "run_shorter_than_min_run": float(H)}[r]
            expected.append((key, a, b, r, "min_run" if r.startswith("run_") else "top", val, thr))
    got = [(r["episode_key"], r["from_frame"], r["to_frame"], r["reason"], r["rule"], r["value"], r["threshold"])
           for r in d.iter_rows(named=True)]
    assert len(got) == len(expected)
    for g, x in zip(got, expected):
        assert g[:5] == x[:5]
        assert (g[5] is None and x[5] is None) or g[5] == pytest.approx(x[5], rel=1e-6)
        assert (g[6] is None and x[6] is None) or g[6] == pytest.approx(x[6], rel=1e-9)
    reasons = set(d["reason"].to_list())
    assert {"delta_not_finite", "delta_below_kappa", "run_shorter_than_min_run"} <= reasons
    assert (d["effect"] == "removed").all() and (d["dataset"] == "v30").all() and (d["source"] == "v30").all()
    assert (d["frames"] == d["to_frame"] - d["from_frame"]).all()
    # the frames dropped, plus the frames written, are the source's frames
    assert int(d["frames"].sum()) + lin.height == rep["datasets"]["v30"]["frames_source"]
    assert rep["dropped"]["frames"] == int(d["frames"].sum()) and rep["dropped"]["runs"] == d.height
    # source episode indices as the catalog has them
    idx = dict(zip(small["chunks"]["episode_key"].to_list(), small["chunks"]["episode_index"].to_list()))
    assert all(idx[k] == i for k, i in zip(d["episode_key"].to_list(), d["episode_index"].to_list()))


def test_weights_mode_lists_the_zero_weight_runs(small):
    kappa = small["reports"]["weights"]["kappa"]
    d = _table(small["base"], "weights")
    assert (d["effect"] == "weight_zero").all()
    assert "run_shorter_than_min_run" not in d["reason"].to_list()  # weights mode drops nothing for length
    dd = small["chunks"]["delta"].to_numpy().astype(np.float64)
    assert int(d["frames"].sum()) == int((~(dd >= kappa)).sum())  # every frame with weight 0
    w = pl.read_parquet(small["base"] / "weights" / "v30" / "sample_weights.parquet")
    assert int(d["frames"].sum()) == int((w["weight"] == 0).sum())


def test_episodes_rule_one_row_per_dropped_episode(small):
    rep = small["reports"]["episodes"]
    qe = pl.read_parquet(small["q"] / "episodes.parquet")
    drop = qe.filter(pl.col("quality") < rep["kappa_episodes"]).sort("episode_index")
    d = _table(small["base"], "episodes")
    assert d["episode_key"].to_list() == drop["episode_key"].to_list()
    assert d["reason"].unique().to_list() == ["quality_below_kappa"] and (d["rule"] == "episodes").all()
    assert d["value"].to_list() == pytest.approx(drop["quality"].to_list())
    assert (d["threshold"] == rep["kappa_episodes"]).all()
    assert (d["from_frame"] == 0).all() and d["to_frame"].to_list() == drop["n_frames"].to_list()


def test_awr_drops_nothing_and_the_file_is_owned_and_readable_by_duckdb(small):
    duckdb = pytest.importorskip("duckdb")
    d = _table(small["base"], "awr")
    assert d.height == 0 and d.columns[0] == "dataset"  # written (with its columns) even when empty
    p = small["base"] / "cut" / "dropped.parquet"
    n = duckdb.sql(f"select count(*), sum(frames) from read_parquet('{p}')").fetchall()[0]
    assert n == (small["reports"]["cut"]["dropped"]["runs"], small["reports"]["cut"]["dropped"]["frames"])
    man = json.loads((small["base"] / "cut" / "_manifest.json").read_text())
    assert "dropped.parquet" in man["files"]  # --overwrite may replace it
    assert man["code_version"] and man["started_at"] and man["status"] == "done"


def test_table_and_report_match_their_schemas(small):
    import jsonschema
    import pyarrow.parquet as pq

    from curate.recipe import schema

    cols = schema("dropped.schema.json")["tables"]["dropped"]["columns"]
    t = pq.read_table(small["base"] / "cut" / "dropped.parquet")
    assert t.column_names == list(cols)
    for name, spec in cols.items():
        want = spec.get("type", "string")
        assert str(t.schema.field(name).type) == {"float64": "double"}.get(want, want), name
        if not spec["nullable"]:
            assert t.column(name).null_count == 0, name
        if "enum" in spec:
            assert set(t.column(name).to_pylist()) <= set(spec["enum"]), name
    assert t.schema.metadata[b"curate.schema"] == b"dropped"
    for run in small["reports"]:
        jsonschema.validate(json.loads((small["base"] / run / "filter_report.json").read_text()),
                            schema("filter_report.schema.json"))
