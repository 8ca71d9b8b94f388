"""Fixture sources (several cameras, several video files, a video folder) and bad input:
mismatches are reported precisely and nothing partial is left behind."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import jsonschema
import pytest
from click.testing import CliRunner

from curate.recipe import schema
from curate.stages.filter import FilterConfig, QualityMismatch, run_filter
from curate.stage import StageError
from tests.filter.helpers import file_episodes, lerobot_episodes, setup
from tests.fixtures import read_frame_id, write_lerobot_v30, write_videofolder


@pytest.fixture(scope="module")
def fx(tmp_path_factory):
    base = tmp_path_factory.mktemp("fx")
    v30 = write_lerobot_v30(base / "src_v30", n_episodes=5, fps=10, lengths=[30, 25, 40, 20, 35],
                            cameras=("observation.images.front", "observation.images.wrist"),
                            episodes_per_video_file=2, codec="h264")
    vf = write_videofolder(base / "src_vf", n=3, fps=24)
    return base, v30, vf


def _parts(base, v30, vf):
    rels = [e["path"] for e in vf["episodes"]]
    return [("multi", "lerobot", v30["root"], *lerobot_episodes("multi", v30["root"])),
            ("clips", "videofolder", vf["root"], *file_episodes("clips", "videofolder", vf["root"], rels,
                                                                 [e["task"] for e in vf["episodes"]]))]


def test_multi_camera_multi_file_source_and_video_folder(fx, tmp_path):
    base, v30, vf = fx
    q = setup(tmp_path, _parts(base, v30, vf))
    rep = run_filter(q, tmp_path / "out", FilterConfig(top=0.6, extend=2))
    root = tmp_path / "out" / "multi"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert [k for k, f in info["features"].items() if f["dtype"] == "video"] == \
        ["observation.images.front", "observation.images.wrist"]
    eps = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    data = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    state = np.array(data.column("observation.state").to_pylist())  # fixture: [frame, episode]
    w = pl.read_parquet(root / "sample_weights.parquet")["weight"].to_numpy()
    assert set(np.unique(w)) <= {0.0, 1.0} and (w == 0).any()  # --extend frames carry weight 0
    n_files = {k: set() for k in ("observation.images.front", "observation.images.wrist")}
    import av

    for e in eps:
        g, n = e["dataset_from_index"], e["length"]
        src_ep, a = int(state[g, 1]), int(state[g, 0])
        np.testing.assert_array_equal(state[g:g + n, 0], np.arange(a, a + n))  # contiguous source frames
        fe = v30["episodes"][src_ep]
        for cam in n_files:
            n_files[cam].add(e[f"videos/{cam}/file_index"])
            src = fe["videos"][cam]
            assert e[f"videos/{cam}/from_timestamp"] == pytest.approx(src["from_timestamp"] + a / 10)
            # the linked file holds the source frame at that timestamp (frame number pattern)
            p = root / "videos" / cam / "chunk-000" / f"file-{e[f'videos/{cam}/file_index']:03d}.mp4"
            assert os.stat(p).st_ino == os.stat(os.path.join(v30["root"], src["video_path"])).st_ino or \
                rep["datasets"]["multi"]["bytes_copied"] > 0
            with av.open(str(p)) as c:
                frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
            k0 = round(e[f"videos/{cam}/from_timestamp"] * 10)
            assert read_frame_id(frames[k0]) == src["file_frame_offset"] + a
            assert read_frame_id(frames[k0 + n - 1]) == src["file_frame_offset"] + a + n - 1
    assert all(len(s) >= 2 for s in n_files.values())  # several source video files referenced
    # the video folder became a v3.0 dataset with timestamp-only rows
    vroot = tmp_path / "out" / "clips"
    vinfo = json.loads((vroot / "meta" / "info.json").read_text())
    assert vinfo["fps"] == 24 and set(vinfo["features"]) == {"observation.images.main", "timestamp", "frame_index",
                                                             "episode_index", "index", "task_index"}
    assert rep["totals"]["bytes_reencoded"] == 0


def test_lerobot_reads_multi_camera_output(fx, tmp_path):
    from tests.filter.lerobot_env import lerobot_probe

    base, v30, vf = fx
    q = setup(tmp_path, _parts(base, v30, vf))
    run_filter(q, tmp_path / "out", FilterConfig(top=0.6))
    jobs = []
    for name in ("multi", "clips"):
        root = tmp_path / "out" / name
        eps = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
        info = json.loads((root / "meta" / "info.json").read_text())
        keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
        probes = []
        for e in eps[:6]:
            for off in (0, e["length"] // 2, e["length"] - 1):
                vids = {}
                for k in keys:
                    p = root / "videos" / k / "chunk-000" / f"file-{e[f'videos/{k}/file_index']:03d}.mp4"
                    vids[k] = [str(p), e[f"videos/{k}/from_timestamp"] + off / info["fps"]]
                probes.append({"index": e["dataset_from_index"] + off, "videos": vids})
        jobs.append({"root": str(root), "probes": probes})
    res = lerobot_probe(jobs)
    for job in jobs:
        r = res[job["root"]]
        assert r["num_episodes"] == json.loads((Path(job["root"]) / "meta" / "info.json").read_text())["total_episodes"]
        for it in r["items"]:
            assert all(d == 0.0 for d in it["diff"].values())
        # fixture frames carry their number: check the decoded frame is the source's
        if job["root"].endswith("multi"):
            data = pq.read_table(Path(job["root"]) / "data" / "chunk-000" / "file-000.parquet")
            st = np.array(data.column("observation.state").to_pylist())
            for it in r["items"]:
                a, ep = int(st[it["index"], 0]), int(st[it["index"], 1])
                off = v30["episodes"][ep]["videos"]["observation.images.front"]["file_frame_offset"]
                img = np.array(it["frame"]["observation.images.front"], np.uint8)
                assert read_frame_id(img) == off + a


def _mutated(tmp_path, fx, mutate):
    base, v30, vf = fx
    return setup(tmp_path, _parts(base, v30, vf), mutate=mutate)


def _assert_nothing_left(out: Path):
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.tmp")]


def test_missing_episode_is_reported(fx, tmp_path):
    q = _mutated(tmp_path, fx, lambda qe: [e for e in qe if not (e["dataset"] == "multi" and e["episode_index"] == 3)])
    with pytest.raises(QualityMismatch) as ei:
        run_filter(q, tmp_path / "out", FilterConfig())
    msg = str(ei.value)
    assert "dataset 'multi'" in msg and "1 catalog episodes (status ok) have no rows" in msg
    assert "(episode_index 3)" in msg
    _assert_nothing_left(tmp_path / "out")


def test_frame_count_mismatch_is_reported(fx, tmp_path):
    def mutate(qe):
        for e in qe:
            if e["dataset"] == "multi" and e["episode_index"] == 2:
                e["n_frames"] += 1
            if e["dataset"] == "clips" and e["n_frames"] == 22:
                e["n_frames"] -= 2
        return qe
    q = _mutated(tmp_path, fx, mutate)
    with pytest.raises(QualityMismatch) as ei:
        run_filter(q, tmp_path / "out", FilterConfig())
    msg = str(ei.value)
    assert "(episode_index 2): quality 41 frames, source 40" in msg
    assert "dataset 'clips'" in msg and "quality 20 frames, source 22" in msg
    _assert_nothing_left(tmp_path / "out")


def test_unknown_episode_and_duplicate_frames(fx, tmp_path):
    def mutate(qe):
        qe.append({**qe[0], "episode_key": "multi-99-deadbeef0000", "episode_index": 99})
        return qe
    q = _mutated(tmp_path, fx, mutate)
    with pytest.raises(QualityMismatch, match=r"1 quality episodes are not in the catalog: multi-99-deadbeef0000"):
        run_filter(q, tmp_path / "out", FilterConfig())
    # duplicated rows
    c = pl.read_parquet(q / "chunks.parquet")
    pl.concat([c, c.head(3)]).write_parquet(q / "chunks.parquet")
    with pytest.raises(QualityMismatch, match="frame_index 0..n-1 exactly once"):
        run_filter(q, tmp_path / "out", FilterConfig())
    _assert_nothing_left(tmp_path / "out")


def test_failure_while_writing_leaves_nothing(fx, tmp_path):
    base, v30, vf = fx
    broken = tmp_path / "broken"
    shutil.copytree(v30["root"], broken)
    os.remove(broken / "videos" / "observation.images.wrist" / "chunk-000" / "file-002.mp4")
    parts = [("multi", "lerobot", str(broken), *lerobot_episodes("multi", str(broken)))]
    q = setup(tmp_path, parts)
    with pytest.raises(StageError, match="file-002.mp4 does not exist"):
        run_filter(q, tmp_path / "out", FilterConfig(top=1.0))
    _assert_nothing_left(tmp_path / "out")


def test_a_dataset_that_cannot_be_written_is_left_out_and_the_rest_go_on(fx, tmp_path):
    """Two datasets, one with a video file gone: the other is written whole, the broken one is a row
    of errors.parquet (dataset, class, reason naming the file), exit 3 with one line each; the rerun
    after the file is back redoes the partial output and ends clean."""
    from curate.cli import main

    base, v30, vf = fx
    broken = tmp_path / "broken"
    shutil.copytree(v30["root"], broken)
    gone = Path("videos") / "observation.images.wrist" / "chunk-000" / "file-002.mp4"
    os.remove(broken / gone)
    rels = [e["path"] for e in vf["episodes"]]
    parts = [("multi", "lerobot", str(broken), *lerobot_episodes("multi", str(broken))),
             ("clips", "videofolder", vf["root"], *file_episodes("clips", "videofolder", vf["root"], rels,
                                                                  [e["task"] for e in vf["episodes"]]))]
    q = setup(tmp_path, parts)
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["filter", str(q), "--out", str(out), "--top", "1.0"])
    assert r.exit_code == 3, r.output
    assert "filter: error: dataset 'multi' (" in r.output and "file-002.mp4 does not exist" in r.output
    assert "1 of 2 datasets could not be written" in r.output
    err = pq.read_table(out / "errors.parquet").to_pylist()
    assert [(e["unit_id"], e["stage"], e["error_class"], e["item"]) for e in err] == \
        [("multi", "filter", "CutError", str(broken))]
    assert "file-002.mp4" in err[0]["message"]
    assert not (out / "multi").exists() and (out / "clips" / "meta" / "info.json").is_file()
    rep = json.loads((out / "filter_report.json").read_text())
    assert list(rep["datasets"]) == ["clips"] and [e["dataset"] for e in rep["errors"]] == ["multi"]
    jsonschema.validate(rep, schema("filter_report.schema.json"))
    assert set(pq.read_table(out / "dropped.parquet").column("dataset").to_pylist()) <= {"clips"}
    assert json.loads((out / "_manifest.json").read_text())["status"] == "partial"
    assert sorted(p.name for p in (out / "_ledger").iterdir()) == ["clips.json"]  # what is done
    kept = {p.relative_to(out): p.stat().st_ino for p in (out / "clips").rglob("*") if p.is_file()}
    clips_dropped = pq.read_table(out / "dropped.parquet").to_pylist()
    # the rerun writes the dataset left out and carries the done one over (the same files, by hard link)
    shutil.copy(Path(v30["root"]) / gone, broken / gone)
    r = CliRunner().invoke(main, ["filter", str(q), "--out", str(out), "--top", "1.0"])
    assert r.exit_code == 0, r.output
    assert (out / "multi" / "meta" / "info.json").is_file() and (out / "clips" / "meta" / "info.json").is_file()
    assert {p.relative_to(out): p.stat().st_ino for p in (out / "clips").rglob("*") if p.is_file()} == kept
    assert sorted(p.name for p in (out / "_ledger").iterdir()) == ["clips.json", "multi.json"]
    again = pq.read_table(out / "dropped.parquet").to_pylist()
    assert [x for x in again if x["dataset"] == "clips"] == clips_dropped
    rep2 = json.loads((out / "filter_report.json").read_text())
    assert rep2["datasets"]["clips"] == rep["datasets"]["clips"] and list(rep2["datasets"]) == ["clips", "multi"]
    jsonschema.validate(rep2, schema("filter_report.schema.json"))
    assert pq.read_table(out / "errors.parquet").num_rows == 0
    assert json.loads((out / "_manifest.json").read_text())["status"] == "done"
    r = CliRunner().invoke(main, ["filter", str(q), "--out", str(out), "--top", "1.0"])
    assert r.exit_code == 0 and "[already done]" in r.output


def test_cli(fx, tmp_path):
    from curate.cli import main

    base, v30, vf = fx
    q = setup(tmp_path, _parts(base, v30, vf))
    r = CliRunner().invoke(main, ["filter", str(q), "--binary", "--min-run", "2"])
    assert r.exit_code == 0, r.output
    assert "kappa=0" in r.output and "0 re-encoded" in r.output
    assert (tmp_path / "filtered" / "multi" / "meta" / "info.json").is_file()
    r = CliRunner().invoke(main, ["filter", str(q), "--awr", "--mode", "cut", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "--mode weights" in r.output
    r = CliRunner().invoke(main, ["filter", str(q), "--binary", "--awr", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2
    # the catalog found through --catalog and the source root through --source
    (q / "_manifest.json").unlink()
    os.rename(tmp_path / "ingest", tmp_path / "cat")
    r = CliRunner().invoke(main, ["filter", str(q), "--out", str(tmp_path / "y"), "--catalog", str(tmp_path / "cat"),
                                  "--dataset", "multi", "--source", f"multi={v30['root']}", "--copy"])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "y" / "filter_report.json").read_text())
    assert list(rep["datasets"]) == ["multi"] and rep["datasets"]["multi"]["bytes_linked"] == 0
    # every run prints (and records) the frames that keep a full action chunk, before and after
    ac = rep["action_chunk"]
    assert ac["H"] == [10] and rep["datasets"]["multi"]["min_run"] == 10
    assert (f"full action chunk (H=10): {ac['full_chunk_fraction_source']:.1%} of the source, "
            f"{ac['full_chunk_fraction_out']:.1%} of the output") in r.output
    eps = pq.read_table(tmp_path / "y" / "multi" / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert min(eps.column("length").to_pylist()) >= 10
    r = CliRunner().invoke(main, ["filter", str(q), "--out", str(tmp_path / "z")])
    assert r.exit_code == 2 and "no catalog found" in r.output


def test_egodex_source_keeps_transforms_as_per_frame_data(tmp_path):
    """EgoDex: the kept segments' HDF5 transforms become observation.transforms.<joint>
    float32[16] (4x4 row-major) and observation.confidences.<joint> float32 rows."""
    from tests.filter.helpers import catalog_rows, write_catalog, write_quality
    from tests.fixtures import write_egodex

    ed = write_egodex(tmp_path / "ego", parts={"part1": {"fold_towel": 2}}, n_frames=30, fps=30)
    eps = [{"source_id": e["source_id"], "episode_index": None, "n_frames": e["n_frames"], "task": e["task"],
            "video_path": e["video_path"], "fps": 30} for e in ed["episodes"]]
    rows = catalog_rows("ego", "egodex", eps, 30)
    cat = write_catalog(tmp_path, {"ego": {"format": "egodex", "path": ed["root"]}}, rows)
    q = write_quality(tmp_path, [{"dataset": "ego", "episode_key": r["episode_key"], "episode_index": None,
                                  "n_frames": e["n_frames"], "index0": None, "kind": "noisy", "fps": 30}
                                 for e, r in zip(eps, rows)], catalog=cat)
    run_filter(q, tmp_path / "out", FilterConfig(top=0.5))
    root = tmp_path / "out" / "ego"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["observation.transforms.hip"]["shape"] == [16]
    assert "observation.confidences.hip" in info["features"] and "/" not in "".join(info["features"])
    data = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    eps_out = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    hip = np.array(data.column("observation.transforms.hip").to_pylist())
    for e in eps_out:
        g, n = e["dataset_from_index"], e["length"]
        a = round(e["videos/observation.images.main/from_timestamp"] * 30)
        # the fixture's transforms carry the frame number in [0, 3] (+ joint offset 1 for the hip)
        np.testing.assert_allclose(hip[g:g + n, 3], np.arange(a, a + n) + 1)


def test_a_2d_feature_of_a_v21_source_reads_back_through_lerobot(tmp_path):
    """A v2.1 source with a per-frame float32[2, 3] feature: the cut writes it (nested fixed-size lists,
    info.json shape [2, 3]) and the real LeRobotDataset returns each output frame's 2×3 value of the
    source frame its lineage names (lerobot describes it as Array2D and casts on load); stats.json holds
    its stats in its shape; a shape-[1] column stored as 1-element lists comes out as scalars (lerobot
    reads shape [1] as a scalar and cannot cast lists: the whole dataset failed to load before)."""
    from tests.filter.lerobot_env import lerobot_probe
    from tests.fixtures import write_lerobot_v21
    from tests.fixtures.datasets import tactile_value

    src = write_lerobot_v21(tmp_path / "v21", n_episodes=3, fps=10, lengths=[24, 30, 20], codec="h264",
                            tactile=True)
    q = setup(tmp_path, [("tac", "lerobot", src["root"], *lerobot_episodes("tac", src["root"]))])
    run_filter(q, tmp_path / "out", FilterConfig(top=0.6, min_run=2))
    root = tmp_path / "out" / "tac"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["observation.tactile"]["shape"] == [2, 3]
    st = json.loads((root / "meta" / "stats.json").read_text())["observation.tactile"]
    n_out = pl.read_parquet(root / "meta" / "curate_lineage.parquet").height
    assert np.array(st["mean"]).shape == (2, 3) and st["count"] == [n_out]
    assert np.array(st["max"])[0, 2] == 0.5 and np.array(st["min"])[1, 1] == 2.0
    # the fixture's shape-[1] RoboCOIN column (1-element lists in the source) is written as scalars
    assert pq.read_schema(root / "data" / "chunk-000" / "file-000.parquet").field("scene_annotation").type == "int32"
    lin = pl.read_parquet(root / "meta" / "curate_lineage.parquet")
    rows = [lin.row(int(i), named=True) for i in np.linspace(0, lin.height - 1, 5).astype(int)]
    res = lerobot_probe([{"root": str(root), "probes": [{"index": r["index"], "videos": {},
                                                         "features": ["observation.tactile"]} for r in rows]}])
    got = res[str(root)]["items"]
    assert [g["index"] for g in got] == [r["index"] for r in rows]
    for g, r in zip(got, rows):
        np.testing.assert_array_equal(np.array(g["features"]["observation.tactile"], np.float32),
                                      tactile_value(r["source_episode_index"], r["source_frame_index"]))
