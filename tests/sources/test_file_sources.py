import json
import os

import pytest

from curate.sources import SourceConfig, get_reader
from curate.sources.egodex import EgoDexReader
from curate.sources.errors import VideoDecodeError
from curate.sources.roboreward import RoboRewardReader, detect_view
from curate.sources.videofolder import VideoFolderReader
from curate.video import resample_indices
from tests.fixtures import corrupt, read_frame_id
from tests.sources.conftest import SAMPLES, listing
from tests.conftest import needs_samples


# ---------------------------------------------------------------- RoboReward

@needs_samples
def test_roboreward_sample():
    r, eps, errs = listing(os.path.join(SAMPLES, "roboreward"), fmt="roboreward", name="rr", splits=("test",))
    assert isinstance(r, RoboRewardReader) and errs == []
    with open(os.path.join(SAMPLES, "roboreward", "roboreward.annotations.jsonl")) as f:
        ann = [json.loads(x) for x in f if x.strip()]
    assert len(eps) == 8
    for ep, a in zip(eps, ann):
        assert ep.source_id == ep.video_path == f"test/{a['file_name']}"
        assert ep.n_source_frames == a["T"] and ep.source_fps == 20.0 and (ep.width, ep.height) == (96, 96)
        assert ep.labels["reward"] == 5 and ep.labels["sub_dataset"] == a["file_name"].split("/")[0]
        assert ep.split == "test" and ep.episode_index is None
    assert eps[0].task == "lift the red cube" and eps[4].task == "pick up the can and put it in the bin"
    frames = list(r.frames(eps[2], 2.0, (64, 64)))
    assert [f.source_index for f in frames] == resample_indices(150, 20, 2, None).tolist()


def test_roboreward_fixture_and_options(pristine):
    m = pristine["roboreward"]
    r, eps, errs = listing(m["root"], fmt="roboreward")
    assert errs == [] and len(eps) == 4
    for ep, want in zip(eps, m["episodes"]):
        assert ep.source_id == want["source_id"] and ep.task == want["task"] and ep.n_source_frames == want["n_frames"]
        frames = list(r.frames(ep, 3.0, (64, 48)))
        assert [read_frame_id(f.image) for f in frames] == [f.source_index for f in frames]
    assert [e.labels["view"] for e in eps[:2]] == ["left", "right"]
    _, eps, _ = listing(m["root"], fmt="roboreward", options={"min_reward": 5, "droid_view": "left"})
    assert [e.source_id for e in eps] == ["train/droid/000001_exterior_image_1_left.mp4",
                                          "train/fractal20220817_data/000003.mp4"]
    _, eps, _ = listing(m["root"], fmt="roboreward", options={"sub_datasets": ["bridge"]})
    assert [e.labels["sub_dataset"] for e in eps] == ["bridge"]
    _, eps, _ = listing(m["root"], fmt="roboreward", options={"probe": False})
    assert eps[0].n_source_frames is None and eps[0].width is None
    assert len(list(r.frames(eps[0], 2.0, (32, 32)))) == 3  # 20 frames @ 15 fps (from the container)


def test_detect_view():
    assert detect_view("droid/1_exterior_image_1_left.mp4") == "left"
    assert detect_view("droid/1_wrist_image_left.mp4") == "wrist"
    assert detect_view("droid/ep_right.mp4") == "right"
    assert detect_view("droid/leftover.mp4") is None
    assert detect_view("droid/x.mp4", {"view": "exterior_image_2_left"}) == "left"


def test_roboreward_bad_lines(fresh, tmp_path):
    root = fresh("roboreward")
    mp = os.path.join(root, "train", "metadata.jsonl")
    outside = tmp_path / "outside.mp4"
    os.replace(os.path.join(root, "train", "bridge", "000002.mp4"), outside)
    corrupt.symlink_outside(os.path.join(root, "train", "bridge", "000002.mp4"), outside)
    corrupt.append_raw_line(mp, b"this is not json")
    corrupt.append_json_line(mp, {"file_name": "../../etc/passwd.mp4", "task": "x", "reward": 5})
    corrupt.append_json_line(mp, {"file_name": "/etc/abs.mp4", "task": "x", "reward": 5})
    corrupt.append_raw_line(mp, b'{"file_name": "bridge/9.mp4", "task": "r\xe9compense", "reward": 5}')
    corrupt.append_json_line(mp, {"file_name": "bridge/missing.mp4", "task": "x", "reward": 5})
    corrupt.append_json_line(mp, {"file_name": "bridge/000002.mp4", "task": "x", "reward": 9})
    corrupt.append_json_line(mp, {"file_name": "bridge/000002.mp4", "reward": 3})
    _, eps, errs = listing(root, fmt="roboreward", name="rr")
    assert len(eps) == 3  # the symlinked one is rejected
    got = [(e.unit_id, e.error_class) for e in errs]
    assert ("rr:train/bridge/000002.mp4", "PathEscapes") == got[0]
    assert ("rr:train/metadata.jsonl:5", "BadMetadata") in got and "not valid JSON" in errs[1].message
    assert mp in errs[1].message
    assert [g[1] for g in got[2:]] == ["PathEscapes", "PathEscapes", "MissingInstruction", "MissingVideo",
                                       "BadMetadata", "MissingInstruction"]
    assert "'..'" in errs[2].message and "absolute" in errs[3].message and "UTF-8" in errs[4].message


def test_roboreward_truncated_video_is_reported(fresh):
    root = fresh("roboreward")
    corrupt.truncate_file(os.path.join(root, "train", "bridge", "000002.mp4"))
    _, eps, errs = listing(root, fmt="roboreward")
    assert len(eps) == 3 and errs[0].error_class == "VideoDecodeError" and "000002.mp4" in errs[0].message
    r, eps, errs = listing(root, fmt="roboreward", options={"probe": False})
    bad = [e for e in eps if "000002" in e.video_path][0]
    with pytest.raises(VideoDecodeError, match="000002.mp4"):
        list(r.frames(bad, 2.0, (32, 32)))


def test_roboreward_empty(tmp_path):
    os.makedirs(tmp_path / "rr" / "train")
    (tmp_path / "rr" / "train" / "metadata.jsonl").write_text("")
    _, eps, errs = listing(tmp_path / "rr", fmt="roboreward", name="e")
    assert eps == [] and [(e.unit_id, e.error_class) for e in errs] == [("e", "EmptySource")]


# ---------------------------------------------------------------- video folder

@pytest.mark.parametrize("key", ["videofolder", "videofolder_csv"])
def test_videofolder(pristine, key):
    m = pristine[key]
    r, eps, errs = listing(m["root"], fmt="videofolder")
    assert isinstance(r, VideoFolderReader) and errs == [] and len(eps) == 3
    for ep, want in zip(eps, m["episodes"]):
        assert ep.source_id == ep.video_path == want["path"] and ep.task == want["task"]
        assert ep.labels == {"success": want["success"], "operator": want["operator"]}
        assert ep.n_source_frames == want["n_frames"] and ep.source_fps == 24.0
        frames = list(r.frames(ep, 2.0, (64, 48)))
        assert [read_frame_id(f.image) for f in frames] == [f.source_index for f in frames]


def test_videofolder_bad(fresh, tmp_path):
    root = fresh("videofolder")
    mp = os.path.join(root, "manifest.jsonl")
    corrupt.append_raw_line(mp, b"{oops")
    corrupt.append_json_line(mp, {"path": "../x.mp4", "task": "t"})
    corrupt.append_raw_line(mp, b'{"path": "clip_00.mp4", "task": "\xff\xfe"}')
    corrupt.append_json_line(mp, {"path": "clip_00.mp4"})
    _, eps, errs = listing(root, fmt="videofolder", name="vf")
    assert len(eps) == 3
    assert [e.error_class for e in errs] == ["BadMetadata", "PathEscapes", "MissingInstruction", "MissingInstruction"]
    assert all("manifest.jsonl" in e.message or "x.mp4" in e.message for e in errs)
    _, eps, errs = listing(corrupt.empty_source(tmp_path / "nothing"), fmt="videofolder", name="n")
    assert errs[0].error_class == "MissingMetadata"
    (tmp_path / "nothing" / "manifest.csv").write_text("path,task\n")
    _, eps, errs = listing(tmp_path / "nothing", fmt="videofolder", name="n")
    assert [(e.unit_id, e.error_class) for e in errs] == [("n", "EmptySource")]


# ---------------------------------------------------------------- EgoDex

def test_egodex(pristine):
    m = pristine["egodex"]
    r, eps, errs = listing(m["root"], fmt="egodex")
    assert isinstance(r, EgoDexReader) and errs == [] and len(eps) == 3
    for ep, want in zip(eps, m["episodes"]):
        assert ep.source_id == want["source_id"] and ep.video_path == want["video_path"]
        assert ep.task == want["task"] and ep.n_source_frames == want["n_frames"] and ep.source_fps == 30.0
        frames = list(r.frames(ep, 2.0, (64, 48)))
        assert [read_frame_id(f.image) for f in frames] == [f.source_index for f in frames]
    assert eps[1].task.endswith("backward 1")  # reversible, which_llm_description '2', bytes attributes
    t = r.frame_data(eps[0])
    assert t.num_rows == eps[0].n_source_frames
    assert "transforms/camera" in t.column_names and "confidences/leftHand" in t.column_names
    cam = t.column("transforms/camera").to_pylist()
    assert len(cam[0]) == 16 and cam[5][3] == 5.0  # row-major: [0, 3] is x translation
    _, eps, _ = listing(m["root"], fmt="egodex", options={"parts": ["part2"]})
    assert [e.source_id for e in eps] == ["part2/stack_cups/0"]


def test_egodex_bad(fresh):
    root = fresh("egodex")
    corrupt.write_unreadable_hdf5(os.path.join(root, "part1", "fold_towel", "0.hdf5"))
    corrupt.strip_instruction(os.path.join(root, "part1", "fold_towel", "1.hdf5"))
    corrupt.set_description_unavailable(os.path.join(root, "part2", "stack_cups", "0.hdf5"))
    open(os.path.join(root, "part2", "stack_cups", "7.mp4"), "wb").close()
    _, eps, errs = listing(root, fmt="egodex", name="ego")
    assert eps == []
    got = [(e.unit_id, e.error_class) for e in errs]
    assert got == [("ego:part1/fold_towel/0", "BadMetadata"), ("ego:part1/fold_towel/1", "MissingInstruction"),
                   ("ego:part2/stack_cups/0", "MissingInstruction"), ("ego:part2/stack_cups/7", "MissingMetadata"),
                   ("ego", "EmptySource")]
    assert "0.hdf5" in errs[0].message and "unreadable" in errs[0].message
    assert "1.hdf5" in errs[1].message and "unavailable" in errs[2].message.lower()


# ---------------------------------------------------------------- registry, keys, paths

def test_registry_and_keys(pristine):
    from curate.sources import make_episode_key, open_readers

    rs = open_readers([SourceConfig(name="a", format="lerobot", path=pristine["v21"]["root"]),
                       SourceConfig(name="b", format="egodex", path=pristine["egodex"]["root"])])
    assert [r.family for r in rs] == ["lerobot", "egodex"]
    with pytest.raises(ValueError, match="unknown format"):
        get_reader(SourceConfig(name="x", format="rlds", path="/nowhere"))
    k = make_episode_key("RoboCOIN.v2/arm", "part1/task.x/3")
    assert k == make_episode_key("RoboCOIN.v2/arm", "part1/task.x/3")
    assert "." not in k and "/" not in k and k.startswith("RoboCOIN_v2_arm-part1_task_x_3-")
    assert k != make_episode_key("RoboCOIN.v2/arm", "part1/task_x/3")
    assert SourceConfig(name="a", format="x", path="p", splits=["train", "val"]).splits == ("train", "val")


def test_safe_join(tmp_path):
    from curate.paths import safe_join
    from curate.sources.errors import PathEscapes

    (tmp_path / "root" / "a").mkdir(parents=True)
    (tmp_path / "other").mkdir()
    root = tmp_path / "root"
    assert safe_join(root, "a/b.mp4") == root / "a" / "b.mp4"
    assert safe_join(root, "./a//b.mp4") == root / "a" / "b.mp4"
    for bad in ["../x", "a/../../x", "/etc/passwd", "", "a\x00b", "C:\\x", "\\\\srv\\x"]:
        with pytest.raises(PathEscapes):
            safe_join(root, bad)
    os.symlink(tmp_path / "other", root / "link")
    with pytest.raises(PathEscapes, match="outside the source root"):
        safe_join(root, "link/x.mp4")
    os.symlink(root / "a", root / "inner")
    assert safe_join(root, "inner/x.mp4") == root / "inner" / "x.mp4"  # symlink staying inside is fine


def test_picklable_for_ray(pristine):
    import pickle

    for key, fmt in [("v30", "lerobot"), ("v21", "lerobot"), ("egodex", "egodex"), ("roboreward", "roboreward"),
                     ("videofolder", "videofolder")]:
        cfg = SourceConfig(name=key, format=fmt, path=pristine[key]["root"], options={"probe": True})
        r = get_reader(cfg)
        eps = list(r.list_episodes())
        r2 = pickle.loads(pickle.dumps(r))
        ep = pickle.loads(pickle.dumps(eps[0]))
        assert ep == eps[0] and ep.episode_key == eps[0].episode_key
        assert len(list(r2.frames(ep, 2.0, (16, 16)))) > 0


def test_egodex_length_mismatch(fresh):
    root = fresh("egodex")
    corrupt.rewrite_video_length(os.path.join(root, "part2", "stack_cups", "0.mp4"), 20, fps=30, codec="h264")
    r, eps, errs = listing(root, fmt="egodex")
    assert not errs
    from curate.sources.errors import LengthMismatch

    with pytest.raises(LengthMismatch, match=r"stack_cups/0.mp4.*30 frames.*20 frames"):
        list(r.frames(eps[2], 2.0, (16, 16)))
