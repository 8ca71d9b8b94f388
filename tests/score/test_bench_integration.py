"""`curate bench` (branch synth, curate/stages/bench.py) reads values.parquet and segments.parquet as
`curate score` writes them: no conversion step."""
from __future__ import annotations

import math

import pyarrow as pa
import pyarrow.parquet as pq
import pytest


def test_bench_reads_score_tables(scored, tmp_path):
    bench = pytest.importorskip("curate.stages.bench")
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
    assert (tmp_path / "bench" / "metrics.json").is_file()
    flat = repr(rep)
    assert "model" in flat and "linear" in flat
    assert "segment" in flat.lower()
