import numpy as np
import pyarrow.parquet as pq

from curate.framestore import iter_samples, read_episode
from tests.helpers import make_ingested


def test_frame_store_round_trip_and_determinism(tmp_path):
    yy, xx = np.mgrid[0:32, 0:48]

    def frames(n, i):  # smooth, frame-dependent images (JPEG-friendly like real video)
        return np.stack([np.stack([(xx * 4 + t * 9) % 256, (yy * 6 + 40 * i) % 256, np.full_like(xx, 128)], -1)
                         for t in range(n)]).astype(np.uint8)

    eps = [{"frames": frames(5 + i, i), "task": f"task {i % 2}"} for i in range(3)]
    a = make_ingested(tmp_path / "a", eps, per_shard=2)
    b = make_ingested(tmp_path / "b", eps, per_shard=2)
    shards = sorted(p.name for p in (a / "frames").iterdir())
    assert shards == ["synth-00000.tar", "synth-00001.tar"]
    for s in shards:  # byte-identical reruns
        assert (a / "frames" / s).read_bytes() == (b / "frames" / s).read_bytes()
    keys = [smp["__key__"] for smp in iter_samples(a / "frames" / shards[0])]
    assert keys == ["synth_000000", "synth_000001"]
    meta, frames = read_episode(a / "frames", shards[1], "synth_000002")
    assert frames.shape == (7, 32, 48, 3) and meta["n_frames"] == 7
    assert np.abs(frames.astype(int) - eps[2]["frames"]).mean() < 3  # JPEG q95
    cat = pq.read_table(a / "episodes.parquet").to_pylist()
    assert [r["frames_shard"] for r in cat] == ["synth-00000.tar", "synth-00000.tar", "synth-00001.tar"]


def test_catalog_and_sample_match_their_schemas(tmp_path):
    import json

    import jsonschema

    from curate.recipe import schema
    from curate.stages.ingest import CATALOG_COLUMNS

    cat_schema = schema("catalog.schema.json")
    assert list(cat_schema["properties"]) == list(CATALOG_COLUMNS)
    assert {c: p["arrow_type"] for c, p in cat_schema["properties"].items()} == CATALOG_COLUMNS
    out = make_ingested(tmp_path, [{"frames": np.zeros((3, 16, 16, 3), np.uint8), "task": "t"}])
    sample = next(iter_samples(next((out / "frames").glob("*.tar"))))
    jsonschema.validate(json.loads(sample["json"]), schema("framestore.schema.json"))
