import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from curate.stages.bench import run_bench
from curate.synth import run_synth
from curate.value.labels import gt_curve
from curate.value.metrics import MissingDataError


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("b") / "synth12"
    run_synth(root, episodes=12, seed=1, resolution=(64, 64))
    return root, pq.read_table(root / "annotations.parquet").to_pylist()


def _hand_linear_rmse(m, n, T):
    c = m / (T - 1 - (n - m))
    return math.sqrt(sum((t / (T - 1) - c) ** 2 for t in range(m, n + 1)) / (n - m + 1))


def test_linear_baseline_end_to_end(synth, tmp_path):
    root, ann = synth
    rep = run_bench(None, root / "annotations.parquet", tmp_path / "out", baselines=("linear",), verbose=False)
    hes = [_hand_linear_rmse(a["m"], a["n"], a["T"]) for a in ann if a["type"] == "hesitation"]
    t = rep["tables"]
    assert rep["datasets"] == ["synth12"] and rep["methods"] == ["linear"]
    assert t["hesitation_rmse"]["linear"]["synth12"] == {"mean": pytest.approx(np.mean(hes)), "n": 4, "undefined": 0}
    assert t["retry_voc"]["linear"]["synth12"]["mean"] == pytest.approx(-1.0)
    assert t["expert_voc"]["linear"]["synth12"]["mean"] == pytest.approx(1.0)
    assert t["expert_voc"]["linear"]["Average"]["mean"] == pytest.approx(1.0)
    assert rep["frames"]["linear"]["used"] == rep["frames"]["linear"]["annotated"]
    out = tmp_path / "out"
    js = json.loads((out / "metrics.json").read_text())
    assert js["tables"]["hesitation_rmse"]["linear"]["Average"]["mean"] == pytest.approx(np.mean(hes))
    md = (out / "metrics.md").read_text()
    assert "Hesitation-RMSE" in md and f"{np.mean(hes):.3f}" in md and "-1.000" in md
    pt = pq.read_table(out / "per_trajectory.parquet").to_pylist()
    assert len(pt) == 12
    for r in pt:
        if r["type"] == "hesitation":
            assert r["value"] == pytest.approx(_hand_linear_rmse(r["m"], r["n"], r["T"]))
    assert sorted(p.name for p in (out / "plots").iterdir()) == ["expert.png", "hesitation.png", "retry.png"]


def _values_table(ann, frames_of, value_of, dataset="synth12"):
    rows = {"dataset": [], "episode_index": [], "frame_index": [], "value": []}
    for a in ann:
        fr = frames_of(a)
        v = value_of(a)[fr]
        rows["dataset"] += [dataset] * len(fr)
        rows["episode_index"] += [a["episode_index"]] * len(fr)
        rows["frame_index"] += list(map(int, fr))
        rows["value"] += list(map(float, v))
    return pa.table(rows)


def test_model_values_coarse_grid_and_motion(synth, tmp_path):
    root, ann = synth
    vt = _values_table(ann, lambda a: np.arange(0, a["T"], 2), lambda a: gt_curve(a["type"], a["m"], a["n"], a["T"]))
    pq.write_table(vt, tmp_path / "values.parquet")
    rep = run_bench(tmp_path / "values.parquet", root / "annotations.parquet", tmp_path / "o",
                    baselines=("linear", "motion"), dataset_root=root, verbose=False)
    t = rep["tables"]
    assert rep["methods"] == ["model", "linear", "motion"]
    assert t["hesitation_rmse"]["model"]["synth12"]["mean"] == pytest.approx(0.0, abs=1e-12)
    assert t["retry_voc"]["model"]["synth12"]["mean"] == pytest.approx(1.0)
    assert t["expert_voc"]["model"]["synth12"]["mean"] == pytest.approx(1.0)
    fr = rep["frames"]["model"]
    assert fr["used"] < fr["annotated"] and rep["frames"]["linear"]["used"] == fr["annotated"]
    assert "model: " in rep["table_md"] and f"{fr['used']}/{fr['annotated']}" in rep["table_md"]
    assert t["expert_voc"]["motion"]["synth12"]["mean"] > 0.9
    # exact values beat linear on every hesitation trajectory: the paired difference is the
    # mean gap, its interval below 0, and the table says so
    p = rep["paired"]["hesitation_rmse"]["linear"]
    n_hes = sum(1 for a in ann if a["type"] == "hesitation")
    assert p["n"] == p["wins"] == n_hes
    assert p["mean"] == pytest.approx(-t["hesitation_rmse"]["linear"]["synth12"]["mean"])
    assert p["lo"] <= p["mean"] <= p["hi"] < 0
    assert rep["paired"]["retry_voc"]["linear"]["mean"] == pytest.approx(2.0)
    assert "paired over trajectories" in rep["table_md"] and f"{n_hes}/{n_hes}" in rep["table_md"]


def test_constant_values_are_undefined(synth, tmp_path):
    root, ann = synth
    vt = _values_table(ann, lambda a: np.arange(a["T"]), lambda a: np.full(a["T"], 0.5))
    pq.write_table(vt, tmp_path / "v.parquet")
    rep = run_bench(tmp_path / "v.parquet", root / "annotations.parquet", None, baselines=(), verbose=False)
    assert rep["tables"]["retry_voc"]["model"]["synth12"] == {"mean": None, "n": 0, "undefined": 4}
    assert rep["tables"]["expert_voc"]["model"]["Average"]["undefined"] == 4
    assert "undef (4 undef)" in rep["table_md"]


def test_missing_episode_is_a_clear_error(synth, tmp_path):
    root, ann = synth
    vt = _values_table([a for a in ann if a["episode_index"] != 5], lambda a: np.arange(a["T"]),
                       lambda a: np.linspace(0, 1, a["T"]))
    pq.write_table(vt, tmp_path / "v.parquet")
    with pytest.raises(MissingDataError, match=r"\('synth12', 5\)"):
        run_bench(tmp_path / "v.parquet", root / "annotations.parquet", None, verbose=False)
    # values with no frame inside a retry window
    retry = next(a for a in ann if a["type"] == "retry")
    vt = _values_table(ann, lambda a: np.array([0, a["T"] - 1]) if a is retry else np.arange(a["T"]),
                       lambda a: np.linspace(0, 1, a["T"]))
    pq.write_table(vt, tmp_path / "v2.parquet")
    with pytest.raises(MissingDataError, match=f"episode {retry['episode_index']}"):
        run_bench(tmp_path / "v2.parquet", root / "annotations.parquet", None, verbose=False)


def test_jsonl_annotations_matching_and_ambiguity(tmp_path):
    ann = [{"episode_index": 0, "type": "expert", "m": None, "n": None, "T": 10, "success": True, "task": "t"},
           {"episode_index": 1, "type": "retry", "m": 3, "n": 5, "T": 12, "success": True, "task": "t"}]
    p = tmp_path / "toy.annotations.jsonl"
    p.write_text("\n".join(json.dumps(a) for a in ann))
    vt = _values_table(ann, lambda a: np.arange(a["T"]), lambda a: gt_curve(a["type"], a["m"], a["n"], a["T"]),
                       dataset="whatever")
    pq.write_table(vt, tmp_path / "v.parquet")
    rep = run_bench(tmp_path / "v.parquet", p, None, baselines=(), verbose=False)
    assert rep["datasets"] == ["toy"] and rep["tables"]["retry_voc"]["model"]["toy"]["mean"] == pytest.approx(1.0)
    two = pa.concat_tables([vt, _values_table(ann, lambda a: np.arange(a["T"]), lambda a: np.zeros(a["T"]),
                                              dataset="other")])
    pq.write_table(two, tmp_path / "v2.parquet")
    with pytest.raises(ValueError, match="ambiguous|several datasets"):
        run_bench(tmp_path / "v2.parquet", p, None, baselines=(), verbose=False)


def test_segment_detection(synth, tmp_path):
    root, ann = synth
    segs = {"dataset": [], "episode_index": [], "type": [], "start": [], "end": [], "confidence": []}
    sub = [a for a in ann if a["type"] in ("hesitation", "retry")]
    for i, a in enumerate(sub):
        if i == 0:   # far off: IoU < 0.3 -> a false positive and a miss
            s, e = a["n"] + 1, a["n"] + 20
        else:
            s, e = a["m"], a["n"]
        for k, v in zip(segs, ("synth12", a["episode_index"], a["type"], s, e, 0.9)):
            segs[k].append(v)
    pq.write_table(pa.table(segs), tmp_path / "segments.parquet")
    rep = run_bench(None, root / "annotations.parquet", None, segments=tmp_path / "segments.parquet", verbose=False)
    o = rep["segments"]["overall"]
    assert o["detections"] == 8 and o["annotated"] == 8 and o["matched"] == 7
    assert o["precision"] == pytest.approx(7 / 8) and o["recall"] == pytest.approx(7 / 8) and o["mean_iou"] == 1.0
    assert "Segment detection" in rep["table_md"]


def test_group_by_family(synth):
    root, ann = synth
    rep = run_bench(None, root / "annotations.parquet", None, group_by="family", verbose=False)
    fams = sorted({a["family"] for a in ann})
    assert rep["datasets"] == fams and rep["group_by"] == "family"
    per = rep["tables"]["hesitation_rmse"]["linear"]
    means = [per[f]["mean"] for f in fams if f in per and per[f]["mean"] is not None]
    assert per["Average"]["mean"] == pytest.approx(np.mean(means))
    assert rep["table_md"].splitlines()[2].startswith("| family |")
