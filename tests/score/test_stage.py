"""curate score on ingested data: the four tables, schemas, provenance, readers, joins, resume."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from curate.stage import RunOptions, run_stage
from curate.stages.score import COLUMNS, TABLES, ScoreStage, quality_out_dir, segment_to_source, to_source_frames
from tests.score.conftest import recipe_for  # noqa: F401

REPO = Path(__file__).resolve().parents[2]


def _tables(q: Path) -> dict:
    return {t: pq.read_table(q / f"{t}.parquet") for t in TABLES}


def test_four_tables_schema_and_provenance(scored, ingested, checkpoint):
    q, r = scored
    tabs = _tables(q)
    doc = json.loads((REPO / "curate" / "schemas" / "quality.schema.json").read_text())
    cat = pq.read_table(ingested / "episodes.parquet").to_pylist()
    for t, tab in tabs.items():
        assert tab.column_names == list(COLUMNS[t]) == list(doc["tables"][t]["columns"])
        for c, spec in doc["tables"][t]["columns"].items():
            assert str(tab.schema.field(c).type) == {"string": "string", "float32": "float", "float64": "double"}.get(
                spec["type"], spec["type"]), (t, c)
            if not spec["nullable"]:
                assert tab.column(c).null_count == 0, (t, c)
        md = tab.schema.metadata
        prov = json.loads(md[b"curate.provenance"])
        assert md[b"curate.table"] == t.encode()
        assert prov["model_config"]["h"] == 4 and len(prov["checkpoint_hash"]) == 64
        assert prov["recipe_hash"] and prov["code_version"] and prov["score_config"]["samples"] == 2
    vals = tabs["values"].to_pandas() if False else tabs["values"].to_pylist()
    assert len(vals) == sum(c["n_source_frames"] for c in cat)
    assert tabs["episodes"].num_rows == len(cat)
    ep = tabs["episodes"].to_pylist()
    assert [e["episode_key"] for e in ep] == [c["episode_key"] for c in cat]  # catalog order
    for e, c in zip(ep, cat):
        assert e["n_frames"] == c["n_frames"] and e["n_source_frames"] == c["n_source_frames"]
        assert 0 <= e["quality"] <= 1 and 0 <= e["non_progress_fraction"] <= 1
    assert all(v["value_std"] > 0 for v in vals)  # samples=2
    assert all(v["source_index"] is None for v in vals)  # the fixture has no LeRobot metadata on disk
    seg = tabs["segments"].to_pylist()
    n_src = {c["episode_key"]: c["n_source_frames"] for c in cat}
    assert all(0 <= s["start"] <= s["end"] < n_src[s["episode_key"]] for s in seg)
    assert (q / "_manifest.json").is_file() and pq.read_table(q / "errors.parquet").num_rows == 0


def test_chunks_delta_and_source_interpolation(scored, ingested):
    q, _ = scored
    cat = {c["episode_key"]: c for c in pq.read_table(ingested / "episodes.parquet").to_pylist()}
    vals, chunks = pq.read_table(q / "values.parquet").to_pylist(), pq.read_table(q / "chunks.parquet").to_pylist()
    from collections import defaultdict

    v = defaultdict(list)
    for row in vals:
        v[row["episode_key"]].append(row)
    for row in chunks:
        vv = v[row["episode_key"]]
        T, t, H = len(vv), row["frame_index"], row["chunk"]
        assert H == cat[row["episode_key"]]["action_chunk"]
        assert row["delta"] == pytest.approx(vv[min(t + H - 1, T - 1)]["value"] - vv[t]["value"], abs=1e-6)
    # target frames j (t = j/2 s) sit on source frames 5j (10 fps): the value there is the scored value
    for key, rows in v.items():
        ts = np.array([r["timestamp"] for r in rows])
        assert np.allclose(ts, np.arange(len(rows)) / 10.0)
        fv = np.array([r["value"] for r in rows])
        mid = fv[2]  # source frame 2 = 0.2 s, between target frames 0 (0 s) and 1 (0.5 s)
        if len(rows) > 5:
            assert mid == pytest.approx(0.6 * fv[0] + 0.4 * fv[5], abs=1e-6)


def test_pure_interpolation_helpers():
    ts, v = to_source_frames(np.array([0.0, 1.0, 0.5]), np.array([0.0, 0.5, 1.0]), 12, 10.0)
    assert np.allclose(ts, np.arange(12) / 10)
    assert np.allclose(v[:6], np.arange(6) / 5) and v[10] == 0.5 and v[11] == 0.5  # constant past the last frame
    assert segment_to_source(1, 2, np.array([0, 5, 10, 15]), 20) == (5, 14)
    assert segment_to_source(2, 3, np.array([0, 5, 10, 15]), 20) == (10, 19)


def test_polars_duckdb_and_catalog_join(scored, ingested):
    polars = pytest.importorskip("polars")
    duckdb = pytest.importorskip("duckdb")
    q, _ = scored
    df = polars.read_parquet(q / "values.parquet")
    assert df.height == pq.read_table(q / "values.parquet").num_rows
    con = duckdb.connect()
    n = con.execute(f"""select count(*) from read_parquet('{q / "values.parquet"}') v
                        join read_parquet('{ingested / "episodes.parquet"}') c using (episode_key)""").fetchone()[0]
    assert n == df.height
    rows = con.execute(f"""select c.episode_key, c.n_source_frames, e.final_value, count(s.type) as nseg
                           from read_parquet('{ingested / "episodes.parquet"}') c
                           join read_parquet('{q / "episodes.parquet"}') e using (episode_key)
                           left join read_parquet('{q / "segments.parquet"}') s using (episode_key)
                           group by all""").fetchall()
    assert len(rows) == 5
    for t in TABLES:
        assert polars.read_parquet(q / f"{t}.parquet").columns == list(COLUMNS[t])


def test_rerun_is_a_noop_and_batch_size_free(scored, ray_local):
    q, r = scored
    before = {t: (q / f"{t}.parquet").read_bytes() for t in TABLES}
    r2 = json.loads(json.dumps(r))
    r2["score"]["batch_size"] = 1  # exact mode: not part of the config, values are bit-identical anyway
    rep = run_stage(ScoreStage(q, r2), RunOptions(quiet=True))
    assert rep.units_skipped == rep.units_total and rep.exit_code == 0
    assert {t: pq.read_table(q / f"{t}.parquet") for t in TABLES} == {t: pq.read_table(q / f"{t}.parquet") for t in TABLES}
    for t in TABLES:
        assert pq.read_table(q / f"{t}.parquet").equals(pq.read_table(__import__("io").BytesIO(before[t])))


def test_batch_size_one_vs_four_stage(tmp_path, ray_local, ingested, checkpoint, scored):
    q, _ = scored
    r = recipe_for(tmp_path, ingested, checkpoint, samples=2, batch_size=1, episodes_per_unit=5)
    rep = run_stage(ScoreStage(quality_out_dir(r), r), RunOptions(quiet=True))
    assert rep.exit_code == 0
    for t in TABLES:
        a, b = pq.read_table(q / f"{t}.parquet"), pq.read_table(quality_out_dir(r) / f"{t}.parquet")
        assert a.replace_schema_metadata(None).equals(b.replace_schema_metadata(None)), t


def test_missing_frames_recorded_as_errors(tmp_path, ray_local, ingested, checkpoint):
    import shutil

    import pyarrow as pa

    ing = tmp_path / "ingest"
    shutil.copytree(ingested, ing)
    cat = pq.read_table(ing / "episodes.parquet").slice(0, 2)
    shards = cat.column("frames_shard").to_pylist()
    shards[1] = "missing.tar"
    cat = cat.set_column(cat.column_names.index("frames_shard"), "frames_shard", pa.array(shards, pa.string()))
    pq.write_table(cat, ing / "episodes.parquet")
    r = recipe_for(tmp_path, ing, checkpoint)
    rep = run_stage(ScoreStage(quality_out_dir(r), r), RunOptions(quiet=True))
    assert rep.exit_code == 3 and rep.items_ok == 1
    err = pq.read_table(quality_out_dir(r) / "errors.parquet").to_pylist()
    assert [e["item"] for e in err] == [cat.column("episode_key")[1].as_py()]
    assert pq.read_table(quality_out_dir(r) / "episodes.parquet").num_rows == 1


def test_kill_and_rerun(tmp_path, ray_local, ingested, checkpoint, scored):
    """SIGKILL `curate score` part-way, rerun: the same tables, nothing lost or duplicated."""
    q_ref, _ = scored
    recipe = tmp_path / "recipe.yaml"
    out = tmp_path / "out"
    import yaml

    recipe.write_text(yaml.safe_dump({"output": str(out), "sources": [{"name": "synth", "format": "lerobot",
                                                                       "path": "/nonexistent"}],
                                      "score": {"samples": 2, "max_actors": 1}}))
    cmd = [sys.executable, "-m", "curate.cli", "score", str(recipe), "--checkpoint", str(checkpoint), "--ingest",
           str(ingested), "--episodes-per-unit", "1", "--num-cpus", "1", "-q"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen(cmd, cwd=REPO, env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    ledger = out / "quality" / "_ledger"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 300 and p.poll() is None:  # a loaded box starts Ray slowly: it breaks when 2 are done
        if ledger.is_dir() and len(list(ledger.glob("*.json"))) >= 2:
            break
        time.sleep(0.05)
    killed = p.poll() is None
    if killed:
        os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    n_done = len(list(ledger.glob("*.json"))) if ledger.is_dir() else 0
    assert killed and 1 <= n_done < 5, (killed, n_done, p.stderr.read()[-2000:])
    assert not (out / "quality" / "values.parquet").exists()
    # rerun (in-process, on the session's Ray: the same stage the CLI builds)
    from curate import recipe as rcp

    r = rcp.load(recipe, [f"score.checkpoint={checkpoint}", f"score.ingest={ingested}", "score.episodes_per_unit=1"])
    rep = run_stage(ScoreStage(quality_out_dir(r), r), RunOptions(quiet=True))
    assert rep.exit_code == 0 and rep.units_skipped == n_done and rep.units_ok == 5 - n_done
    for t in TABLES:
        a = pq.read_table(q_ref / f"{t}.parquet").replace_schema_metadata(None)
        b = pq.read_table(out / "quality" / f"{t}.parquet").replace_schema_metadata(None)
        assert a.equals(b), t


def test_checkpoint_with_saved_encoders(tmp_path, ray_local, ingested):
    """A checkpoint as `curate train` writes it: metadata names the encoders folder (VAE dir,
    text encoder dir + the encode stage's text table, vae_mode); scoring uses them."""
    import torch

    from curate.models.checkpoint import save_wvm
    from curate.stages.score import _load_text, _load_vae
    from curate.stages.ingest import task_key
    from curate.textstore import save_text_encoder, save_vae, write_table
    from tests.score.conftest import tiny_model

    enc = tmp_path / "train" / "encoders"
    save_vae(enc / "vae", {"vae": "vae-small"}, 3, "window")
    save_text_encoder(enc / "text_encoder", {"text": "text-tiny"})
    tasks = {task_key(t): t for t in ("pick the cube", "push the block")}
    write_table(enc / "text", {k: torch.full((3, 64), 0.5) for k in tasks}, tasks)
    meta = {"vae": {"preset": "vae-small", "dir": str(enc / "vae")}, "vae_mode": "window",
            "text_encoder": {"preset": "text-tiny", "dir": str(enc / "text_encoder")}}
    ck = save_wvm(tiny_model(1), tmp_path / "train" / "ckpt", metadata=meta)
    te, table = _load_text(meta["text_encoder"])
    assert set(table) == set(tasks) and torch.equal(table[next(iter(tasks))], torch.full((3, 64), 0.5))
    v1, v2 = _load_vae(meta["vae"], "cpu"), _load_vae(meta["vae"], "cpu")
    assert all(torch.equal(a, b) for a, b in zip(v1.state_dict().values(), v2.state_dict().values()))
    r = recipe_for(tmp_path / "out", ingested, ck, episodes_per_unit=5)
    st = ScoreStage(quality_out_dir(r), r)
    assert st.vae_mode == "window" and st.config()["vae"]["dir"] == str(enc / "vae")
    rep = run_stage(st, RunOptions(quiet=True))
    assert rep.exit_code == 0 and pq.read_table(quality_out_dir(r) / "episodes.parquet").num_rows == 5
