import json
import os

import numpy as np
import pytest

from curate.lerobot import meta
from curate.sources import EpisodeRef, SourceConfig, get_reader
from curate.sources.errors import BadMetadata, LengthMismatch, VideoDecodeError
from curate.sources.lerobot_v21 import LeRobotV21Reader
from curate.sources.lerobot_v30 import LeRobotV30Reader
from curate.video import resample_indices
from tests.fixtures import corrupt, read_frame_id
from tests.sources.conftest import SAMPLES, listing
from tests.conftest import needs_samples


def _sample_ann(name):
    with open(os.path.join(SAMPLES, f"{name}.annotations.jsonl")) as f:
        return [json.loads(x) for x in f if x.strip()]


# ---------------------------------------------------------------- real samples (lerobot writers)

@needs_samples
@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_shared_samples(version):
    r, eps, errs = listing(os.path.join(SAMPLES, f"lerobot-{version}"), name=f"sample-{version}")
    assert isinstance(r, LeRobotV30Reader if version == "v3.0" else LeRobotV21Reader)
    assert errs == []
    ann = _sample_ann(f"lerobot-{version}")
    assert len(eps) == 8 == len(ann)
    for ep, a in zip(eps, ann):
        assert ep.episode_index == a["episode_index"] and ep.source_id == str(a["episode_index"])
        assert ep.n_source_frames == a["T"]
        assert ep.task == a["task"]
        assert ep.source_fps == 20.0 and (ep.width, ep.height) == (96, 96)
        assert ep.camera == "observation.images.agentview" and ep.split == "train" and ep.embodiment == "panda"
        assert os.path.isfile(os.path.join(SAMPLES, f"lerobot-{version}", ep.video_path))
        assert "." not in ep.episode_key and "/" not in ep.episode_key
    if version == "v3.0":
        assert all(ep.video_path == "videos/observation.images.agentview/chunk-000/file-000.mp4" for ep in eps)
        assert eps[0].from_timestamp == 0.0
        for a, b in zip(eps, eps[1:]):
            assert b.from_timestamp == pytest.approx(a.to_timestamp)
        for ep in eps:
            assert ep.to_timestamp - ep.from_timestamp == pytest.approx(ep.n_source_frames / 20)
        assert eps[-1].to_timestamp == pytest.approx(72.7)
    else:
        assert eps[3].video_path == "videos/chunk-000/observation.images.agentview/episode_000003.mp4"
        assert all(ep.from_timestamp == 0.0 and ep.to_timestamp is None for ep in eps)
    # decode two episodes and the per-frame rows
    for ep in (eps[1], eps[7]):
        frames = list(r.frames(ep, 2.0, (64, 48)))
        assert [f.source_index for f in frames] == resample_indices(ep.n_source_frames, 20, 2, None).tolist()
        assert frames[0].image.shape == (48, 64, 3)
        rows = r.frame_data(ep)
        assert rows.num_rows == ep.n_source_frames
        assert rows.column("episode_index").to_pylist() == [ep.episode_index] * ep.n_source_frames
        assert rows.column("frame_index").to_pylist() == list(range(ep.n_source_frames))


@needs_samples
def test_samples_v30_and_v21_decode_the_same_pictures():
    _, e3, _ = listing(os.path.join(SAMPLES, "lerobot-v3.0"))
    r3 = get_reader(SourceConfig(name="a", format="lerobot", path=os.path.join(SAMPLES, "lerobot-v3.0")))
    r2 = get_reader(SourceConfig(name="b", format="lerobot", path=os.path.join(SAMPLES, "lerobot-v2.1")))
    _, e2, _ = listing(os.path.join(SAMPLES, "lerobot-v2.1"))
    a = list(r3.frames(e3[5], 2.0, (96, 96)))
    b = list(r2.frames(e2[5], 2.0, (96, 96)))
    assert len(a) == len(b) == 27  # 269 frames at 20 fps -> 13.45 s -> 27 targets at 2 fps
    # separate encodes of the same renders: close, not bit-identical
    diff = np.mean([np.abs(x.image.astype(int) - y.image.astype(int)).mean() for x, y in zip(a, b)])
    assert diff < 8


@needs_samples
def test_meta_functions_on_samples():
    info = meta.read_info(os.path.join(SAMPLES, "lerobot-v3.0"))
    tasks, errs = meta.read_tasks(os.path.join(SAMPLES, "lerobot-v3.0"), info)
    assert tasks.column("task").to_pylist() == ["lift the red cube", "pick up the can and put it in the bin"]
    assert errs == []
    (f, t), = list(meta.read_episodes_v30(os.path.join(SAMPLES, "lerobot-v3.0"), info))
    assert t.num_rows == 8 and not any(c.startswith("stats/") for c in t.column_names)
    info2 = meta.read_info(os.path.join(SAMPLES, "lerobot-v2.1"))
    tasks2, _ = meta.read_tasks(os.path.join(SAMPLES, "lerobot-v2.1"), info2)
    assert tasks2.column("task").to_pylist() == tasks.column("task").to_pylist()


# ---------------------------------------------------------------- fixtures

def test_v30_fixture_listing_and_frames(pristine):
    m = pristine["v30"]
    r, eps, errs = listing(m["root"], name="v30")
    assert errs == [] and len(eps) == 3
    for ep, want in zip(eps, m["episodes"]):
        v = want["videos"]["observation.images.front"]
        assert (ep.task, ep.n_source_frames, ep.video_path) == (want["task"], want["length"], v["video_path"])
        assert ep.from_timestamp == pytest.approx(v["from_timestamp"])
        assert ep.to_timestamp == pytest.approx(v["to_timestamp"])
        assert ep.data_path == "data/chunk-000/file-000.parquet" and ep.format == "lerobot-v3.0"
        frames = list(r.frames(ep, 3.0, (64, 48)))
        assert [f.source_index for f in frames] == resample_indices(ep.n_source_frames, 30, 3, None).tolist()
        # the picture is the right frame of the (shared) file
        assert [read_frame_id(f.image) for f in frames] == [v["file_frame_offset"] + f.source_index for f in frames]
        rows = r.frame_data(ep)
        assert rows.num_rows == ep.n_source_frames and set(rows.column("episode_index").to_pylist()) == {ep.episode_index}
    assert eps[2].video_path.endswith("file-001.mp4") and eps[2].from_timestamp == 0.0


def test_v30_camera_selection(pristine):
    root = pristine["v30_h264"]["root"]
    _, eps, _ = listing(root)
    assert eps[0].camera == "observation.images.top"
    r, eps, errs = listing(root, camera="observation.images.wrist")
    assert errs == [] and eps[0].camera == "observation.images.wrist" and "wrist" in eps[0].video_path
    frames = list(r.frames(eps[1], 2.0, (64, 48)))
    off = pristine["v30_h264"]["episodes"][1]["videos"]["observation.images.wrist"]["file_frame_offset"]
    assert [read_frame_id(f.image) for f in frames] == [off + f.source_index for f in frames]
    _, eps, errs = listing(root, camera="wrist")  # short name
    assert eps and eps[0].camera == "observation.images.wrist"
    _, eps, errs = listing(root, name="cams", camera="observation.images.nope")
    assert eps == [] and len(errs) == 1 and errs[0].error_class == "BadMetadata" and errs[0].unit_id == "cams"
    assert "observation.images.nope" in errs[0].message and "info.json" in errs[0].message


def test_v21_fixture_robocoin(pristine):
    m = pristine["v21"]
    r, eps, errs = listing(m["root"], name="coin")
    assert errs == [] and len(eps) == 3
    assert eps[2].video_path == "videos/chunk-001/observation.images.cam_high_rgb/episode_000002.mp4"
    assert eps[2].data_path == "data/chunk-001/episode_000002.parquet"
    ann = eps[0].labels["annotations"]
    assert ann["subtask_annotations"] == {0: "reach the object", 1: "grasp", 2: "place"}
    assert ann["scene_annotations"] == {0: "kitchen table", 1: "office desk"}
    for ep, want in zip(eps, m["episodes"]):
        assert ep.task == want["task"] and ep.n_source_frames == want["length"]
        frames = list(r.frames(ep, 2.0, (64, 48)))
        assert [read_frame_id(f.image) for f in frames] == [f.source_index for f in frames]
    rows = r.frame_data(eps[1])
    assert "subtask_annotation" in rows.column_names and rows.num_rows == eps[1].n_source_frames


def test_lerobot_splits(fresh):
    root = fresh("v30")
    corrupt.edit_info(root, lambda i: i.update(splits={"train": "0:2", "val": "2:3"}))
    _, eps, _ = listing(root)
    assert [e.episode_index for e in eps] == [0, 1]
    _, eps, _ = listing(root, splits=("val",))
    assert [(e.episode_index, e.split) for e in eps] == [(2, "val")]


# ---------------------------------------------------------------- bad inputs

@pytest.mark.parametrize("key", ["v30", "v21"])
def test_missing_info(fresh, key):
    root = fresh(key)
    p = corrupt.remove_info(root)
    _, eps, errs = listing(root, name="gone")
    assert eps == [] and [(e.unit_id, e.error_class) for e in errs] == [("gone", "MissingMetadata")]
    assert p in errs[0].message


@pytest.mark.parametrize("key", ["v30", "v21"])
def test_wrong_fps_in_info(fresh, key):
    root = fresh(key)
    p = corrupt.set_info_fps(root, 25)
    _, eps, errs = listing(root, name="fps")
    assert eps == [] and errs[0].error_class == "BadMetadata" and p in errs[0].message and "fps" in errs[0].message
    # consistent metadata but the video disagrees: caught when decoding
    corrupt.set_info_fps(root, 25, also_features=True)
    r, eps, errs = listing(root)
    assert eps and not errs
    with pytest.raises(BadMetadata, match=r"25 fps.*30 fps"):
        list(r.frames(eps[0], 2.0, (32, 32)))
    corrupt.set_info_fps(root, "thirty", also_features=False)
    _, _, errs = listing(root)
    assert errs[0].error_class == "BadMetadata"


def test_missing_feature(fresh):
    root = fresh("v30")
    p = corrupt.drop_feature(root, "observation.images.front")
    _, eps, errs = listing(root, name="nf")
    assert eps == [] and errs[0].error_class == "BadMetadata" and "no video feature" in errs[0].message
    _, eps, errs = listing(root, name="nf", camera="observation.images.front")
    assert errs[0].error_class == "BadMetadata" and "observation.images.front" in errs[0].message and p in errs[0].message
    corrupt.edit_info(root, lambda i: i.pop("features"))
    _, _, errs = listing(root)
    assert errs[0].error_class == "BadMetadata" and "features" in errs[0].message


def test_v30_episodes_table_missing_camera_columns(fresh, pristine):
    root = fresh("v30_h264")
    # info.json announces a camera the episodes table has no columns for
    corrupt.edit_info(root, lambda i: i["features"].update(
        {"observation.images.extra": i["features"]["observation.images.top"]}))
    _, eps, errs = listing(root, camera="observation.images.extra")
    assert eps == [] and errs[0].error_class == "BadMetadata"
    assert "videos/observation.images.extra/from_timestamp" in errs[0].message and "file-000.parquet" in errs[0].message


def test_length_mismatch(fresh, pristine):
    root = fresh("v21")
    ep1 = pristine["v21"]["episodes"][1]
    vp = os.path.join(root, ep1["videos"]["observation.images.cam_high_rgb"]["video_path"])
    corrupt.rewrite_video_length(vp, ep1["length"] - 5)
    r, eps, errs = listing(root)
    assert not errs
    with pytest.raises(LengthMismatch, match="episode_000001.mp4") as ei:
        list(r.frames(eps[1], 2.0, (32, 32)))
    assert str(ep1["length"]) in str(ei.value)
    list(r.frames(eps[0], 2.0, (32, 32)))  # others fine


def test_truncated_and_zero_frame_video(fresh, pristine):
    root = fresh("v21")
    eps_meta = pristine["v21"]["episodes"]
    cam = "observation.images.cam_high_rgb"
    corrupt.truncate_file(os.path.join(root, eps_meta[0]["videos"][cam]["video_path"]))
    corrupt.write_zero_frame_video(os.path.join(root, eps_meta[1]["videos"][cam]["video_path"]))
    r, eps, errs = listing(root)
    assert len(eps) == 3
    with pytest.raises(VideoDecodeError, match="episode_000000.mp4"):
        list(r.frames(eps[0], 2.0, (32, 32)))
    with pytest.raises(VideoDecodeError, match="episode_000001.mp4"):
        list(r.frames(eps[1], 2.0, (32, 32)))


def test_v30_truncated_shared_file(fresh):
    root = fresh("v30")
    corrupt.truncate_file(os.path.join(root, "videos/observation.images.front/chunk-000/file-000.mp4"))
    r, eps, errs = listing(root)
    with pytest.raises(VideoDecodeError, match="file-000.mp4"):
        list(r.frames(eps[0], 2.0, (32, 32)))
    assert len(list(r.frames(eps[2], 2.0, (32, 32)))) > 0  # other file intact


def test_video_path_escapes(fresh, tmp_path):
    root = fresh("v21")
    corrupt.edit_info(root, lambda i: i.update(video_path="../outside/{video_key}/episode_{episode_index:06d}.mp4"))
    _, eps, errs = listing(root, name="esc")
    assert eps == [] and {e.error_class for e in errs} == {"PathEscapes", "EmptySource"}
    assert "'..'" in errs[0].message
    corrupt.edit_info(root, lambda i: i.update(video_path="/etc/{video_key}/episode_{episode_index:06d}.mp4"))
    _, _, errs = listing(root)
    assert errs[0].error_class == "PathEscapes" and "absolute" in errs[0].message


def test_video_symlink_outside(fresh, tmp_path, pristine):
    root = fresh("v21")
    outside = tmp_path / "outside.mp4"
    vp = os.path.join(root, pristine["v21"]["episodes"][0]["videos"]["observation.images.cam_high_rgb"]["video_path"])
    os.replace(vp, outside)
    corrupt.symlink_outside(vp, outside)
    _, eps, errs = listing(root, name="sym")
    assert [e.episode_index for e in eps] == [1, 2]
    assert errs[0].unit_id == "sym:0" and errs[0].error_class == "PathEscapes" and "outside the source root" in errs[0].message


def test_non_utf8_and_bad_lines_v21(fresh):
    root = fresh("v21")
    p = os.path.join(root, "meta", "episodes.jsonl")
    corrupt.append_raw_line(p, b'{"episode_index": 3, "tasks": ["caf\xe9 au lait"], "length": 24}')
    corrupt.append_raw_line(p, b'{"episode_index": 4, "tasks": ')
    corrupt.append_json_line(p, {"episode_index": 5, "tasks": [""], "length": 24})
    _, eps, errs = listing(root, name="u", splits=("*",))  # info.json splits cover 0:3 only
    assert [e.episode_index for e in eps] == [0, 1, 2]
    by = {e.error_class: e for e in errs}
    assert by["MissingInstruction"].unit_id in ("u:meta/episodes.jsonl:4", "u:5")
    assert any(e.unit_id == "u:meta/episodes.jsonl:4" and "UTF-8" in e.message and p in e.message for e in errs)
    assert any(e.unit_id == "u:meta/episodes.jsonl:5" and e.error_class == "BadMetadata" for e in errs)
    assert any(e.unit_id == "u:5" and e.error_class == "MissingInstruction" for e in errs)


def test_empty_sources(tmp_path, fresh):
    empty = corrupt.empty_source(tmp_path / "empty")
    _, eps, errs = listing(empty, name="e")
    assert eps == [] and errs[0].error_class == "MissingMetadata"
    root = fresh("v21")
    open(os.path.join(root, "meta", "episodes.jsonl"), "w").close()
    _, eps, errs = listing(root, name="e2")
    assert eps == [] and [(e.unit_id, e.error_class) for e in errs] == [("e2", "EmptySource")]


def test_readers_never_write(pristine):
    import hashlib

    def snap(root):
        out = {}
        for d, _, fs in os.walk(root):
            for f in fs:
                p = os.path.join(d, f)
                out[p] = (os.stat(p).st_mtime_ns, hashlib.md5(open(p, "rb").read()).hexdigest())
        return out

    root = pristine["v30"]["root"]
    before = snap(root)
    r, eps, _ = listing(root)
    list(r.frames(eps[0], 2.0, (16, 16)))
    r.frame_data(eps[0])
    assert snap(root) == before


def test_v30_non_utf8_task(fresh):
    root = fresh("v30")
    p = corrupt.v30_non_utf8_task(root, 1)
    _, eps, errs = listing(root, name="u8")
    assert [e.episode_index for e in eps] == [0, 2] and eps[0].task == "pick up the red cube"
    assert [(e.unit_id, e.error_class) for e in errs] == [("u8:1", "MissingInstruction")]
    assert p in errs[0].message and "UTF-8" in errs[0].message
