"""`curate bench` (curate/stages/bench.py) reads values.parquet and segments.parquet as
`curate score` writes them: no conversion step."""
from __future__ import annotations

import json

import pyarrow as pa
import pyarrow.parquet as pq

from curate.stages import bench
from curate.value.metrics import METRIC_OF_TYPE, METRICS


def test_bench_reads_score_tables(scored, tmp_path):
    q, _ = scored
    eps = pq.read_table(q / "episodes.parquet").to_pylist()
    ann = []
    for i, e in enumerate(eps):
        T = e["n_source_frames"]
        typ = ["expert", "hesitation", "retry"][i % 3]
        m, n = (0, 0) if typ == "expert" else (T // 4, T // 2)
        ann.append({"dataset": e["dataset"], "episode_index": e["episode_index"], "type": typ, "m": m, "n": n, "T": T})
    ap = tmp_path / "annotations.parquet"
    pq.write_table(pa.Table.from_pylist(ann), ap)
    rep = bench.run_bench(q / "values.parquet", ap, out=tmp_path / "bench", baselines=("linear",),
                          segments=q / "segments.parquet", plots=False, verbose=False)
    # the score tables' values were matched to every annotated trajectory, on every frame a metric
    # reads (score values every source frame), as the linear baseline is
    assert rep["methods"] == ["model", "linear"]
    assert rep["frames"]["model"]["used"] == rep["frames"]["model"]["annotated"] > 0
    assert rep["frames"]["model"] == rep["frames"]["linear"]
    per = pq.read_table(tmp_path / "bench" / "per_trajectory.parquet").to_pylist()
    assert len(per) == 2 * len(ann)
    for r in per:
        assert r["metric"] == METRIC_OF_TYPE[r["type"]]
    # one table cell per metric and method whose count is the annotated trajectories of that type
    for met in METRICS:
        n = sum(1 for a in ann if METRIC_OF_TYPE[a["type"]] == met)
        for mth in rep["methods"]:
            assert rep["tables"][met][mth]["Average"]["n"] == n
    # the detected segments of score were read and matched against the annotations
    segs = pq.read_table(q / "segments.parquet")
    det = sum(1 for t in segs.column("type").to_pylist() if t in ("hesitation", "retry"))
    assert rep["segments"]["overall"]["detections"] == segs.num_rows
    assert rep["segments"]["hesitation"]["detections"] + rep["segments"]["retry"]["detections"] == det
    assert rep["segments"]["overall"]["annotated"] == sum(1 for a in ann if a["type"] != "expert")
    on_disk = json.loads((tmp_path / "bench" / "metrics.json").read_text())
    assert on_disk["methods"] == rep["methods"] and on_disk["segments"] == rep["segments"]
