import hashlib
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from curate.synth import episode_specs, render_episode, run_synth
from curate.synth.generator import VIDEO_KEY
from curate.value.labels import gt_curve
from tests.lerobot_compat import lerobot_read


@pytest.fixture(scope="module")
def gen(tmp_path_factory):
    root = tmp_path_factory.mktemp("g") / "synth"
    s = run_synth(root, episodes=9, seed=3, resolution=(64, 64))
    return root, s


def _digest(r):
    return {str(p.relative_to(r)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(r.rglob("*")) if p.is_file()}


def test_annotations_consistent_with_dataset(gen):
    root, s = gen
    ann = pq.read_table(root / "annotations.parquet").to_pylist()
    assert [a["type"] for a in ann] == ["expert", "hesitation", "retry"] * 3
    assert s["types"] == {"expert": 3, "hesitation": 3, "retry": 3}
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    info = json.loads((root / "meta/info.json").read_text())
    assert info["total_episodes"] == 9 and info["total_frames"] == sum(a["T"] for a in ann)
    data = pq.read_table(root / "data/chunk-000/file-000.parquet", columns=["episode_index"]).column(0).to_numpy()
    for a, e in zip(ann, eps):
        assert a["episode_index"] == e["episode_index"] and a["T"] == e["length"] == (data == a["episode_index"]).sum()
        assert e["tasks"] == [a["task"]] and a["success"] is True
        assert 30 <= a["T"] <= 80
        if a["type"] == "expert":
            assert a["m"] is None and a["n"] is None
        else:
            assert 0 < a["m"] < a["n"] < a["T"] - 1


def test_progress_labels_have_gt_shape(gen):
    root, _ = gen
    ann = pq.read_table(root / "annotations.parquet").to_pylist()
    pr = pq.read_table(root / "progress.parquet").to_pydict()
    ei, fi, p = (np.array(pr[k]) for k in ("episode_index", "frame_index", "progress"))
    for a in ann:
        sel = ei == a["episode_index"]
        prog = p[sel]
        assert list(fi[sel]) == list(range(a["T"]))
        e0 = int(np.argmax(sel))
        assert list(np.array(pr["index"])[sel]) == list(range(e0, e0 + a["T"]))
        np.testing.assert_allclose(prog, gt_curve(a["type"], a["m"], a["n"], a["T"]), atol=1e-12)
        assert prog[0] == 0 and prog[-1] == pytest.approx(1.0)
        if a["type"] == "expert":
            assert np.all(np.diff(prog) > 0)
        m, n = a["m"], a["n"]
        if a["type"] == "hesitation":
            assert np.ptp(prog[m:n + 1]) == 0
            assert np.all(np.diff(prog[:m + 1]) > 0) and np.all(np.diff(prog[n:]) > 0)
        if a["type"] == "retry":
            seg = prog[m:n + 1]
            assert np.all(np.diff(seg) < 0) or (np.all(np.diff(seg) <= 0) and seg[-1] == 0)
            assert seg[0] > seg[-1]


def test_deterministic_bytes(gen, tmp_path):
    root, _ = gen
    run_synth(tmp_path / "again", episodes=9, seed=3, resolution=(64, 64))
    assert _digest(root) == _digest(tmp_path / "again")
    run_synth(tmp_path / "other", episodes=9, seed=4, resolution=(64, 64))
    assert _digest(root)["data/chunk-000/file-000.parquet"] != _digest(tmp_path / "other")["data/chunk-000/file-000.parquet"]


def _diff(frames):
    return np.abs(np.diff(frames.astype(np.int16), axis=0)).mean(axis=(1, 2, 3))


def test_frames_show_the_motion():
    specs = episode_specs(40, ("expert", "hesitation", "retry"), ("pick_place", "push", "stack"), 0)
    seen = set()
    for sp in specs:
        ep = render_episode(0, sp, 64, 64)
        d = _diff(ep["frames"])
        st = ep["state"]
        if sp.type == "expert":
            assert (d > 0).mean() > 0.9           # the arm moves nearly every frame
        elif sp.type == "hesitation":
            m, n = ep["m"], ep["n"]
            inside = d[m:n]                       # frame diffs m->m+1 ... n-1->n
            if ep["variant"] == "pause":
                assert np.all(inside == 0) and np.all(st[m:n + 1] == st[m])
            else:
                assert inside.mean() > 0 and inside.mean() < d[:m].mean() + d[n:].mean()
            seen.add(ep["variant"])
        else:
            m, n = ep["m"], ep["n"]
            assert (d[m:n] > 0).mean() > 0.8       # the retraction is visible (release may hide behind the object)
            # the fingertip returns towards where it was earlier
            ee = st[:, 7:9]
            assert np.linalg.norm(ee[n] - ee[m]) > 0.02
            seen.add(ep["variant"])
        # different episodes look different (no fixed picture)
    first = [render_episode(0, sp, 64, 64)["frames"][0] for sp in specs[:4]]
    assert all(np.abs(first[0].astype(int) - f).mean() > 3 for f in first[1:])
    assert {"pause", "micro", "miss", "drop"} <= seen


def test_failure_type_and_errors(tmp_path):
    sp = episode_specs(4, ("failure",), ("pick_place",), 1)[0]
    ep = render_episode(1, sp, 64, 64)
    assert ep["success"] is False and ep["progress"].max() < 1
    with pytest.raises(ValueError, match="unknown behaviour"):
        run_synth(tmp_path / "x", episodes=2, types=("bogus",))
    assert not (tmp_path / "x").exists()


def test_lerobot_opens_generated(gen):
    root, s = gen
    res = lerobot_read(root, [0, s["frames"] - 1], [VIDEO_KEY])
    assert res["len"] == s["frames"] and res["num_episodes"] == 9
    assert res["frames"][0][VIDEO_KEY].shape == (64, 64, 3)
