"""A real-layout LeRobot v3.0 dataset through the real `curate ingest`, then `curate score`:
values carry the LeRobot global `index` (dataset_from_index + frame_index)."""
from __future__ import annotations

import pyarrow.parquet as pq

from curate import recipe as rcp
from curate.stage import RunOptions, run_stage
from curate.stages.ingest import IngestStage, ingest_out_dir
from curate.stages.score import ScoreStage, quality_out_dir


def test_lerobot_v30_ingest_then_score(tmp_path, ray_local, checkpoint):
    from tests.fixtures import write_lerobot_v30

    info = write_lerobot_v30(tmp_path / "src", n_episodes=3, fps=10, lengths=[12, 7, 15], size=(64, 64),
                             codec="h264")
    r = rcp.validate({"output": str(tmp_path / "out"), "resolution": [64, 64],
                      "sources": [{"name": "robo", "format": "lerobot", "path": str(info["root"]), "fps": 2.0,
                                   "action_chunk": 5}],
                      "score": {"checkpoint": str(checkpoint), "max_actors": 1}})
    assert run_stage(IngestStage(ingest_out_dir(r), r), RunOptions(quiet=True)).exit_code == 0
    rep = run_stage(ScoreStage(quality_out_dir(r), r), RunOptions(quiet=True))
    assert rep.exit_code == 0, rep.line()
    q = quality_out_dir(r)
    vals = pq.read_table(q / "values.parquet").to_pylist()
    assert len(vals) == 12 + 7 + 15
    src = pq.read_table(next((info["root"] / "meta" / "episodes").rglob("*.parquet")) if hasattr(info["root"], "rglob")
                        else next(__import__("pathlib").Path(info["root"], "meta", "episodes").rglob("*.parquet")))
    start = dict(zip(src.column("episode_index").to_pylist(), src.column("dataset_from_index").to_pylist()))
    for v in vals:
        assert v["index"] == start[v["episode_index"]] + v["frame_index"]
    assert sorted({v["index"] for v in vals}) == list(range(34))
    ch = pq.read_table(q / "chunks.parquet").column("chunk").to_pylist()
    assert set(ch) == {5}
    assert pq.read_table(q / "episodes.parquet").num_rows == 3
