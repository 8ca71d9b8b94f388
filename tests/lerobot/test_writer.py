import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from curate.lerobot._video import decode_frames
from curate.lerobot.writer import LeRobotV3Writer, VideoRef
from tests.lerobot_compat import lerobot_read

from tests.conftest import SAMPLES, needs_samples

SAMPLE = SAMPLES / "lerobot-v3.0"
KEY = "observation.images.front"
FEATS = {"observation.state": {"dtype": "float32", "shape": [9], "names": None},
         "action": {"dtype": "float32", "shape": [7], "names": None}}
H = W = 64


def _frames(n, seed):
    rng = np.random.default_rng(seed)
    f = np.zeros((n, H, W, 3), np.uint8)
    f[:] = rng.integers(30, 200, size=3)
    for i in range(n):
        x = int(5 + i * 40 / max(n - 1, 1))
        f[i, 20:40, x:x + 16] = (230, 40, 40)
        f[i, 45:55, 10:50] = (40, 200, 60)
    return f


def _episodes(lengths=(20, 26, 17)):
    rng = np.random.default_rng(0)
    out = []
    for e, n in enumerate(lengths):
        out.append(dict(task=["pick it", "push it"][e % 2],
                        data={"observation.state": rng.normal(size=(n, 9)).astype(np.float32),
                              "action": rng.normal(size=(n, 7)).astype(np.float32)},
                        frames=_frames(n, e)))
    return out


def _write(root, eps, **kw):
    w = LeRobotV3Writer(root, fps=10, robot_type="synth_arm", features=FEATS, video_keys={KEY: (H, W)}, **kw)
    for ep in eps:
        w.add_episode(task=ep["task"], data=ep["data"], videos={KEY: ep["frames"]})
    return w.finalize()


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("w") / "ds"
    eps = _episodes()
    summary = _write(root, eps)
    return root, eps, summary


def _psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 99.0 if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


@needs_samples
def test_layout_and_schema_match_sample(ds):
    root, eps, summary = ds
    assert summary["episodes"] == 3 and summary["frames"] == 63 and summary["bytes_encoded"] > 0
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/info.json", "meta/stats.json", "meta/tasks.parquet",
                     f"videos/{KEY}/chunk-000/file-000.mp4"]
    assert not list(root.parent.glob(".ds.tmp-*"))
    # data parquet: same arrow schema + huggingface metadata as lerobot's
    ours = pq.read_table(root / "data/chunk-000/file-000.parquet")
    ref = pq.read_table(SAMPLE / "data/chunk-000/file-000.parquet")
    assert ours.schema.remove_metadata().equals(ref.schema.remove_metadata())
    hf_o = json.loads(ours.schema.metadata[b"huggingface"])
    hf_r = json.loads(ref.schema.metadata[b"huggingface"])
    assert hf_o["info"] == hf_r["info"] and set(hf_o) == set(hf_r)
    assert pq.ParquetFile(root / "data/chunk-000/file-000.parquet").metadata.num_row_groups == 3
    # per-episode invariants
    t = ours.to_pydict()
    assert t["index"] == list(range(63))
    start = 0
    for e, ep in enumerate(eps):
        n = len(ep["frames"])
        rows = slice(start, start + n)
        assert t["episode_index"][rows] == [e] * n
        assert t["frame_index"][rows] == list(range(n))
        np.testing.assert_allclose(t["timestamp"][rows], np.arange(n, dtype=np.float32) / 10, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(np.array(t["observation.state"][rows], np.float32), ep["data"]["observation.state"])
        assert t["task_index"][rows] == [e % 2] * n
        start += n
    # tasks
    tt = pq.read_table(root / "meta/tasks.parquet")
    rt = pq.read_table(SAMPLE / "meta/tasks.parquet")
    assert tt.schema.remove_metadata().equals(rt.schema.remove_metadata())
    assert json.loads(tt.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert tt.to_pydict() == {"task_index": [0, 1], "__index_level_0__": ["pick it", "push it"]}


@needs_samples
def test_episodes_meta_stats_info(ds):
    root, eps, _ = ds
    et = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    rt = pq.read_table(SAMPLE / "meta/episodes/chunk-000/file-000.parquet")
    rkey = "observation.images.agentview"
    ref_fields = {f.name.replace(rkey, KEY): f.type for f in rt.schema}
    assert {f.name: f.type for f in et.schema} == ref_fields
    assert et.column_names == [c.replace(rkey, KEY) for c in rt.column_names]
    rows = et.to_pylist()
    prev_to, start = 0.0, 0
    for e, r in enumerate(rows):
        n = len(eps[e]["frames"])
        assert r["episode_index"] == e and r["length"] == n and r["tasks"] == [eps[e]["task"]]
        assert (r["dataset_from_index"], r["dataset_to_index"]) == (start, start + n)
        assert r[f"videos/{KEY}/from_timestamp"] == pytest.approx(prev_to)
        assert r[f"videos/{KEY}/to_timestamp"] == pytest.approx(prev_to + n / 10)
        prev_to, start = r[f"videos/{KEY}/to_timestamp"], start + n
        assert np.array(r[f"stats/{KEY}/mean"]).shape == (3, 1, 1)
        assert r["stats/observation.state/count"] == [n]
        np.testing.assert_allclose(r["stats/observation.state/mean"], eps[e]["data"]["observation.state"].mean(0),
                                   rtol=1e-5, atol=1e-6)
        assert r["stats/frame_index/max"] == [n - 1]
    stats = json.loads((root / "meta/stats.json").read_text())
    rstats = json.loads((SAMPLE / "meta/stats.json").read_text())
    assert set(stats) == set(k.replace(rkey, KEY) for k in rstats)
    for k, v in stats.items():
        assert set(v) == set(rstats["action"])
    assert np.array(stats[KEY]["mean"]).shape == (3, 1, 1)
    assert 0 <= np.min(stats[KEY]["min"]) and np.max(stats[KEY]["max"]) <= 1
    assert stats["index"]["count"] == [63] and stats["index"]["max"] == [62]
    allstate = np.concatenate([e["data"]["observation.state"] for e in eps])
    np.testing.assert_allclose(stats["observation.state"]["mean"], allstate.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["std"], allstate.std(0), rtol=1e-5, atol=1e-6)
    info = json.loads((root / "meta/info.json").read_text())
    rinfo = json.loads((SAMPLE / "meta/info.json").read_text())
    assert list(info) == list(rinfo)
    assert info["total_episodes"] == 3 and info["total_frames"] == 63 and info["total_tasks"] == 2
    assert info["splits"] == {"train": "0:3"} and info["fps"] == 10
    assert info["features"][KEY]["info"]["video.codec"] == "av1"
    assert info["features"][KEY]["shape"] == [H, W, 3]
    assert {k: v for k, v in info["features"].items() if k != KEY} == \
        {**FEATS, **{k: v for k, v in rinfo["features"].items() if k not in (rkey, "observation.state", "action")}}


def test_encoded_frames_decode_close(ds):
    root, eps, _ = ds
    et = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    vid = root / f"videos/{KEY}/chunk-000/file-000.mp4"
    for e, r in enumerate(et):
        fr = decode_frames(vid, r[f"videos/{KEY}/from_timestamp"], r[f"videos/{KEY}/to_timestamp"], 10)
        assert fr.shape == eps[e]["frames"].shape
        assert _psnr(fr, eps[e]["frames"]) > 25


def test_videoref_no_reencode(ds, tmp_path):
    root, eps, _ = ds
    src = root / f"videos/{KEY}/chunk-000/file-000.mp4"
    src_frames = decode_frames(src, 0, None, 10)
    root2 = tmp_path / "kept"
    w = LeRobotV3Writer(root2, fps=10, features=FEATS, video_keys={KEY: (H, W)})
    segs = [(2.0, 3.5), (4.6, 5.6)]  # inside episodes 1 and 2 (episode 1 spans 2.0-4.6 s)
    for a, b in segs:
        n = int(round((b - a) * 10))
        w.add_episode("kept", {"observation.state": np.zeros((n, 9)), "action": np.zeros((n, 7))},
                      {KEY: VideoRef(src, a, b)})
    s = w.finalize()
    assert s["bytes_encoded"] == 0 and s["bytes_linked"] + s["bytes_copied"] == src.stat().st_size
    assert s["video_files"] == {KEY: 1}  # one source file -> linked once
    et = pq.read_table(root2 / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    dst = root2 / f"videos/{KEY}/chunk-000/file-000.mp4"
    for (a, b), r in zip(segs, et):
        assert (r[f"videos/{KEY}/from_timestamp"], r[f"videos/{KEY}/to_timestamp"]) == (a, b)
        got = decode_frames(dst, r[f"videos/{KEY}/from_timestamp"], r[f"videos/{KEY}/to_timestamp"], 10)
        np.testing.assert_array_equal(got, src_frames[int(round(a * 10)):int(round(b * 10))])
    data = pq.read_table(root2 / "data/chunk-000/file-000.parquet").to_pydict()
    assert data["index"] == list(range(25)) and data["frame_index"][:15] == list(range(15))
    assert data["timestamp"][15] == 0.0
    # the real lerobot reads the kept episodes' frames from inside the linked file
    res = lerobot_read(root2, [0, 14, 15, 24], [KEY])
    assert res["len"] == 25 and res["num_episodes"] == 2
    for i, src_i in [(0, 20), (14, 34), (15, 46), (24, 55)]:
        assert _psnr(res["frames"][i][KEY], src_frames[src_i]) > 40, i


def test_h264(tmp_path):
    eps = _episodes((10, 12))
    s = _write(tmp_path / "h", eps, codec="h264")
    info = json.loads((tmp_path / "h/meta/info.json").read_text())
    assert info["features"][KEY]["info"]["video.codec"] == "h264"
    fr = decode_frames(tmp_path / f"h/videos/{KEY}/chunk-000/file-000.mp4", 1.0, 2.2, 10)
    assert fr.shape[0] == 12 and _psnr(fr, eps[1]["frames"]) > 25


def test_rollover_and_chunks(tmp_path):
    eps = _episodes((12, 12, 12, 12, 12))
    s = _write(tmp_path / "r", eps, data_files_size_in_mb=1e-6, video_files_size_in_mb=1e-6, chunks_size=2)
    root = tmp_path / "r"
    et = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in et] == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    assert [(r[f"videos/{KEY}/chunk_index"], r[f"videos/{KEY}/file_index"]) for r in et] == \
        [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    assert all(r[f"videos/{KEY}/from_timestamp"] == 0.0 for r in et)
    assert (root / "data/chunk-002/file-000.parquet").exists()
    assert (root / f"videos/{KEY}/chunk-001/file-001.mp4").exists()
    assert s["data_files"] == 5
    # independent rollover: big video limit, tiny data limit
    _write(tmp_path / "r2", eps[:3], data_files_size_in_mb=1e-6)
    et = pq.read_table(tmp_path / "r2/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["data/file_index"] for r in et] == [0, 1, 2]
    assert [r[f"videos/{KEY}/file_index"] for r in et] == [0, 0, 0]
    assert [r[f"videos/{KEY}/from_timestamp"] for r in et] == pytest.approx([0.0, 1.2, 2.4])


def test_atomic_and_deterministic(tmp_path):
    eps = _episodes((10, 11))
    w = LeRobotV3Writer(tmp_path / "bad", fps=10, features=FEATS, video_keys={KEY: (H, W)})
    w.add_episode(eps[0]["task"], eps[0]["data"], {KEY: eps[0]["frames"]})
    with pytest.raises(ValueError):
        w.add_episode("x", {"observation.state": np.zeros((3, 9))}, {KEY: eps[0]["frames"]})
    w.abort()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError):
        with LeRobotV3Writer(tmp_path / "bad2", fps=10, features=FEATS, video_keys={KEY: (H, W)}) as w:
            w.add_episode(eps[0]["task"], eps[0]["data"], {KEY: eps[0]["frames"]})
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    _write(tmp_path / "a", eps)
    _write(tmp_path / "b", eps)

    def digest(r):
        return {str(p.relative_to(r)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(r.rglob("*")) if p.is_file()}
    assert digest(tmp_path / "a") == digest(tmp_path / "b")


def test_lerobot_opens_it(ds):
    root, eps, _ = ds
    idx = [0, 25, 62]
    res = lerobot_read(root, idx, [KEY])
    assert res["len"] == 63 and res["num_episodes"] == 3
    assert res["episode_index"] == {"0": 0, "25": 1, "62": 2}
    assert res["tasks"]["25"] == "push it"
    flat = np.concatenate([e["frames"] for e in eps])
    for i in idx:
        assert _psnr(res["frames"][i][KEY], flat[i]) > 25
