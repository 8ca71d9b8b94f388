"""Fast tests of the policy-improvement pipeline pieces that need no simulator: the
stand-in filter's output layout and weights, the trainer's sidecar join and loss, the CI."""
from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)  # tiny models; more threads only fight the other jobs on a small box

from benchmarks.policy import bc, curation, evaluate, recorder  # noqa: E402
from curate.lerobot.writer import LeRobotV3Writer  # noqa: E402
from curate.value.labels import gt_curve  # noqa: E402

S, A, KEY = 22, 7, "observation.images.agentview"


def _write_sub(root, with_video=True):
    """Three episodes (expert, hesitation, retry) with annotations, like the recorder."""
    rng = np.random.default_rng(0)
    anns = [("expert", None, None, 30), ("hesitation", 8, 18, 40), ("retry", 12, 20, 44)]
    feats = {"observation.state": {"dtype": "float32", "shape": [S], "names": None},
             "action": {"dtype": "float32", "shape": [A], "names": None}}
    w = LeRobotV3Writer(root, fps=20, features=feats, video_keys={KEY: (16, 16)} if with_video else None,
                        robot_type="panda", codec="h264")
    lines = []
    for e, (typ, m, n, T) in enumerate(anns):
        st = rng.normal(size=(T, S)).astype(np.float32)
        st[:, 0] = e  # episode id in the state, to check rows stay aligned
        st[:, 1] = np.arange(T)
        act = np.tile(np.arange(T, dtype=np.float32)[:, None], (1, A)) + 100 * e
        vids = {KEY: rng.integers(0, 255, (T, 16, 16, 3), dtype=np.uint8)} if with_video else {}
        w.add_episode(task="lift", data={"observation.state": st, "action": act}, videos=vids)
        lines.append(json.dumps({"episode_index": e, "type": typ, "m": m, "n": n, "T": T, "success": True,
                                 "task": "lift"}))
    w.finalize()
    recorder.annotations_path(root).write_text("\n".join(lines) + "\n")
    return anns


@pytest.fixture(scope="module")
def sub(tmp_path_factory):
    root = tmp_path_factory.mktemp("pi") / "sub"
    anns = _write_sub(root)
    return root, anns


def test_oracle_values_are_annotation_curves(sub):
    root, anns = sub
    v = curation.oracle_values(root)
    fr = curation.read_frames(root)
    for e, (typ, m, n, T) in enumerate(anns):
        np.testing.assert_allclose(v[fr["episode_index"] == e], gt_curve(typ, m, n, T))


@pytest.mark.parametrize("variant", ["binary", "top", "awr"])
def test_standin_filter_layout_and_weights(sub, tmp_path, variant):
    root, anns = sub
    v = curation.oracle_values(root)
    d = curation.frame_deltas(root, v).astype(np.float32).astype(np.float64)  # as chunks.parquet stores Δ
    out = tmp_path / variant
    s = curation.curate_variant(root, out, v, variant, quality=None)
    fr = curation.read_frames(out)
    prog = pq.read_table(out / "wvm_progress.parquet").to_pydict()
    wt = pq.read_table(out / "sample_weights.parquet").to_pydict()
    assert list(prog) == ["index", "episode_index", "frame_index", "progress_dense"]
    assert list(wt) == ["index", "weight"]
    np.testing.assert_array_equal(wt["index"], fr["index"])
    assert s["kept_frames"] == len(fr["index"])
    # the kept rows are exactly the source rows whose chunk advantage passes the filter
    src = curation.read_frames(root)
    w_src, _ = curation.variant_weights(variant, d)
    keep = np.ones(len(d), bool) if variant == "awr" else w_src > 0
    np.testing.assert_array_equal(fr["observation.state"], src["observation.state"][keep])
    np.testing.assert_allclose(prog["progress_dense"], v[keep].astype(np.float32))
    if variant == "awr":
        np.testing.assert_allclose(wt["weight"], np.minimum(np.exp(10 * d), 2.0), rtol=1e-6)
    else:
        assert np.all(np.asarray(wt["weight"]) == 1.0)
        # retry frames whose chunk falls are gone; top also drops hesitation plateaus
        assert len(fr["index"]) < len(d)
    # video entries of each kept run point into the source video at the run's frames
    eps = curation.read_episodes_meta(out)
    assert sum(e["length"] for e in eps) == len(fr["index"])
    for e in eps:
        span = e[f"videos/{KEY}/to_timestamp"] - e[f"videos/{KEY}/from_timestamp"]
        assert span == pytest.approx(e["length"] / 20)


def test_load_chunks_joins_sidecar_by_index_and_pads(sub, tmp_path):
    root, _ = sub
    v = curation.oracle_values(root)
    curation.curate_variant(root, tmp_path / "awr", v, "awr", quality=None)
    # shuffle the sidecar rows: the join must go by index, not by position
    t = pq.read_table(tmp_path / "awr" / "sample_weights.parquet")
    perm = np.random.default_rng(1).permutation(t.num_rows)
    pq.write_table(t.take(perm), tmp_path / "awr" / "sample_weights.parquet")
    data = bc.load_chunks(tmp_path / "awr", H=10)
    d = curation.frame_deltas(root, v)
    np.testing.assert_allclose(data.weights, np.minimum(np.exp(10 * d), 2.0), rtol=1e-6)
    # chunk j of frame t is action t+j of the same episode, padded (mask 0) past its end
    e0 = data.states[:, 0] == 0
    T = int(e0.sum())
    ch = data.chunks[e0]
    assert ch[0, :, 0].tolist() == list(range(10))
    assert ch[T - 1, :, 0].tolist() == [T - 1] * 10
    assert data.mask[e0][T - 1].tolist() == [1] + [0] * 9
    assert data.has_sidecar
    van = bc.load_chunks(root, H=10)
    assert not van.has_sidecar and np.all(van.weights == 1)


def test_weighted_training_ignores_zero_weight_frames():
    """A weight-0 half of contradictory labels must not pull the fit."""
    n = 256
    st = np.zeros((n, 3), np.float32)
    st[:, 0] = np.linspace(-1, 1, n)
    good = np.ones((n, 2, 2), np.float32)
    ch = np.concatenate([good, -good])
    data = bc.ChunkData(np.concatenate([st, st]), ch, np.ones((2 * n, 2), np.float32),
                        np.concatenate([np.ones(n), np.zeros(n)]).astype(np.float32), 2, True)
    model, info = bc.train_bc(data, bc.TrainConfig(H=2, steps=80, batch=32, hidden=32, depth=2, lr=3e-3, obs_noise=0.0))
    assert info["samples"] == n
    assert np.allclose(model.act_chunk(st[0]), 1.0, atol=0.15)


def test_mean_ci():
    m, lo, hi = evaluate.mean_ci([0.5, 0.6, 0.7])
    assert m == pytest.approx(0.6)
    assert lo < m < hi and hi - m == pytest.approx(4.303 * 0.1 / np.sqrt(3))
    assert evaluate.mean_ci([0.3]) == (0.3, 0.3, 0.3)


@pytest.mark.parametrize("variant", ["binary", "top", "awr"])
def test_real_curate_filter_matches_standin(sub, tmp_path, variant):
    """The quality tables written for the oracle stand-in go through the real filter stage
    (in-process, with a catalog as `curate ingest` writes it) and give exactly the stand-in's
    rows, runs and weights -- so the trainer sees the same data on either path."""
    from curate.stages import filter as filt
    from tests.filter.helpers import lerobot_episodes, write_catalog

    root, _ = sub
    rows, _q = lerobot_episodes("sub", str(root))
    write_catalog(tmp_path, {"sub": {"format": "lerobot", "path": str(root)}}, rows)
    v = curation.oracle_values(root)
    q = curation.write_quality(root, v, tmp_path, "oracle progress, not WVM")
    # the stand-in keeps every kept run (min_run 1), not curate's chunk-safe default (min_run H)
    cfg = filt.FilterConfig(rule=variant, top=curation.TOP, tau=curation.TAU, clip=curation.CLIP, min_run=1)
    filt.run_filter(q, tmp_path / "real", cfg)
    real = tmp_path / "real" / "sub"
    curation.standin_filter(root, tmp_path / "standin", v, variant)
    a, b = curation.read_frames(real), curation.read_frames(tmp_path / "standin")
    for k in ("observation.state", "action", "index", "frame_index", "episode_index"):
        np.testing.assert_array_equal(a[k], b[k])
    wa = bc.load_chunks(real, H=10).weights
    wb = bc.load_chunks(tmp_path / "standin", H=10).weights
    np.testing.assert_allclose(wa, wb, rtol=1e-6)


def test_wvm_recipe_is_a_valid_curate_recipe(tmp_path):
    """The recipes the WVM value source writes pass curate's own validation and name the set."""
    import yaml

    from curate.recipe import validate

    p = curation.wvm_recipe(tmp_path / "r.yaml", tmp_path / "o", "Lift_expert", tmp_path / "data",
                            vae_path=curation.WVM_VAE, steps=123)
    r = validate(yaml.safe_load(p.read_text()))
    (src,) = r["sources"]
    assert src["name"] == "Lift_expert" and src["action_chunk"] == curation.H and src["fps"] == 10
    assert r["train"]["steps"] == 123 and r["model"]["preset"] == "wvm-tiny"
    assert curation.WVM_VAE.is_file()
