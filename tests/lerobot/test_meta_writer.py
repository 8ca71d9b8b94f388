"""The two LeRobot v3.0 writers (``LeRobotV3Writer`` and the cut, ``write_cut``) write ``meta/``
through one module (``curate/lerobot/meta_writer.py``): same schemas and pandas / Hugging Face
metadata, equal to what lerobot 0.4.4 itself writes (``../shared/samples/lerobot-v3.0``), and
lerobot 0.4.4 loads both outputs."""
from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from curate.lerobot import cut, meta_writer
from curate.lerobot.layout import hf_feature
from tests.conftest import SAMPLES, needs_samples
from tests.filter.lerobot_env import lerobot_probe
from tests.lerobot.test_writer import KEY, _episodes, _write

SAMPLE = SAMPLES / "lerobot-v3.0"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
DATA = "data/chunk-000/file-000.parquet"


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """A dataset written by the writer and a cut of it (segments of episodes 0 and 2)."""
    base = tmp_path_factory.mktemp("pair")
    _write(base / "w", _episodes())
    src = cut.open_lerobot(str(base / "w"))
    cut.write_cut(base / "c", src, np.array([0, 2]), np.array([2, 3]), np.array([15, 12]))
    return base / "w", base / "c"


def _schema(path):
    s = pq.read_schema(path)
    md = {k: v for k, v in (s.metadata or {}).items()}
    return s.remove_metadata(), md


def _pandas(md):
    p = json.loads(md[b"pandas"])
    p.pop("creator")  # the pyarrow version that wrote it
    return p


@needs_samples
def test_tasks_parquet_is_what_lerobot_writes(pair):
    w, c = pair
    ref_schema, ref_md = _schema(SAMPLE / "meta/tasks.parquet")
    for root in (w, c):
        schema, md = _schema(root / "meta/tasks.parquet")
        assert schema.equals(ref_schema)
        assert _pandas(md) == _pandas(ref_md)  # pandas 3.1.2, index numpy_type "str"
    tw = pq.read_table(w / "meta/tasks.parquet").to_pydict()
    tc = pq.read_table(c / "meta/tasks.parquet").to_pydict()
    assert tw == {"task_index": [0, 1], "__index_level_0__": ["pick it", "push it"]}
    assert tc == {"task_index": [0], "__index_level_0__": ["pick it"]}  # episodes 0 and 2: one task


def test_writer_and_cut_write_the_same_metadata(pair):
    w, c = pair
    for rel in (EPISODES, DATA):
        sw, mw = _schema(w / rel)
        sc, mc = _schema(c / rel)
        assert sw.equals(sc), rel
        assert mw == mc, rel  # data: the same huggingface features and fingerprint; episodes: none
    iw = json.loads((w / "meta/info.json").read_text())
    ic = json.loads((c / "meta/info.json").read_text())
    assert list(iw) == list(ic)
    assert iw["features"] == ic["features"]
    assert (ic["total_episodes"], ic["total_frames"], ic["total_tasks"]) == (2, 13 + 9, 1)
    sw, sc = (json.loads((r / "meta/stats.json").read_text()) for r in (w, c))
    assert list(sw) == list(sc) and all(list(sw[k]) == list(sc[k]) for k in sw)
    assert sc["index"]["count"] == [22] and sc["index"]["max"] == [21]


def test_one_copy_of_the_meta_writing():
    from curate.lerobot import cut_write, writer

    assert writer.link_or_copy is cut.link_or_copy is meta_writer.link_or_copy
    for mod in (writer, cut_write):
        for fn in ("write_episodes", "write_tasks", "write_info", "write_stats"):
            assert getattr(mod, fn) is getattr(meta_writer, fn)
    from curate.lerobot import cut_stats, stats

    assert cut_write.aggregate is cut_stats.aggregate is stats.aggregate  # the writer: stats.aggregate_stats


def test_hf_feature_matches_lerobot_for_scalars_and_vectors():
    # the form lerobot 0.4.4 writes (datasets.Value / datasets.Sequence(length=n))
    assert hf_feature({"dtype": "float32", "shape": [1]}) == {"dtype": "float32", "_type": "Value"}
    assert hf_feature({"dtype": "float32", "shape": [9]}) == \
        {"feature": {"dtype": "float32", "_type": "Value"}, "length": 9, "_type": "List"}
    hf = json.loads(pq.read_schema(SAMPLE / DATA).metadata[b"huggingface"]) if SAMPLE.is_dir() else None
    if hf is not None:
        assert hf["info"]["features"]["observation.state"] == hf_feature({"dtype": "float32", "shape": [9]})


def test_writer_refuses_features_above_1d(tmp_path):
    from curate.lerobot.writer import LeRobotV3Writer

    with pytest.raises(ValueError, match="only scalar or 1-D"):
        LeRobotV3Writer(tmp_path / "x", fps=10, features={"img": {"dtype": "float32", "shape": [2, 3]}})
    assert not list(tmp_path.iterdir())


def test_lerobot_loads_both(pair):
    w, c = pair
    vid = str(w / f"videos/{KEY}/chunk-000/file-000.mp4")
    # cut frame 0 = writer episode 0 frame 2 (t = 0.2 s); cut frame 13 = writer episode 2 frame 3
    # (episode 2 starts at 4.6 s in the writer's video file)
    res = lerobot_probe([{"root": str(w), "probes": [{"index": 0, "videos": {KEY: [vid, 0.0]}}]},
                         {"root": str(c), "probes": [{"index": 0, "videos": {KEY: [vid, 0.2]}},
                                                     {"index": 13, "videos": {KEY: [vid, 4.9]}}]}])
    assert res[str(w)]["len"] == 63 and res[str(w)]["num_episodes"] == 3
    rc = res[str(c)]
    assert rc["len"] == 22 and rc["num_episodes"] == 2
    assert [(i["episode_index"], i["frame_index"], i["task"]) for i in rc["items"]] == \
        [(0, 0, "pick it"), (1, 0, "pick it")]
    for r in list(res.values()):
        for item in r["items"]:
            assert item["diff"][KEY] < 1e-6


def test_hf_metadata_is_one_for_both_writers(tmp_path):
    """Where the cut has no source parquet to copy it from (a video-file source), its data
    parquet carries the same ``huggingface`` metadata as the writer's for the same features."""
    from curate.lerobot.writer import LeRobotV3Writer
    from tests.fixtures.video import write_video

    rels = [f"ep{i}.mp4" for i in range(2)]
    for r in rels:
        write_video(tmp_path / "src" / r, 12, fps=10, size=(32, 32))
    src = cut.video_source("vf", "videofolder", str(tmp_path / "src"),
                           [{"video_path": r, "n_frames": 12, "fps": 10, "task": "wave"} for r in rels])
    cut.write_cut(tmp_path / "c", src, np.array([0, 1]), np.array([0, 2]), np.array([12, 10]))
    w = LeRobotV3Writer(tmp_path / "w", fps=10, features={}, video_keys={"observation.images.main": (32, 32)})
    w.add_episode("wave", {}, {"observation.images.main": np.zeros((12, 32, 32, 3), np.uint8)})
    w.finalize()
    mc, mw = (_schema(tmp_path / r / DATA)[1] for r in ("c", "w"))
    assert mc[b"huggingface"] == mw[b"huggingface"]
    assert _schema(tmp_path / "c" / DATA)[0].equals(_schema(tmp_path / "w" / DATA)[0])
    for rel in (EPISODES, "meta/tasks.parquet"):
        assert _schema(tmp_path / "c" / rel) == _schema(tmp_path / "w" / rel), rel


@needs_samples
def test_cut_of_the_sample_writes_lerobots_tasks_parquet_byte_for_byte(tmp_path):
    import pyarrow as pa

    ref = SAMPLE / "meta/tasks.parquet"
    creator = json.loads(pq.read_schema(ref).metadata[b"pandas"])["creator"]["version"]
    src = cut.open_lerobot(str(SAMPLE))
    n = src.n_episodes
    cut.write_cut(tmp_path / "c", src, np.arange(n), np.zeros(n, np.int64), src.ep_length.copy())
    ours = tmp_path / "c/meta/tasks.parquet"
    assert pq.read_table(ours).to_pydict() == pq.read_table(ref).to_pydict()
    if pa.__version__ != creator:
        pytest.skip(f"byte check needs pyarrow {creator} (the sample's writer), have {pa.__version__}")
    assert ours.read_bytes() == ref.read_bytes()
