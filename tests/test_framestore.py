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


def _tar(path, members, fmt):
    import io
    import tarfile

    with tarfile.open(path, "w", format=fmt) as tar:
        for name, data in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tar.addfile(ti, io.BytesIO(data))


def test_iter_samples_reads_ustar_directly_and_other_tars_through_tarfile(tmp_path):
    import tarfile

    import pytest

    from curate.framestore import _ustar_members

    long_dir = "d" * 120  # > 100 chars: ustar puts it in the prefix field
    members = [("a.json", b"{}"), ("a.latents.safetensors", b"x" * 700), (f"{long_dir}/b.json", b"1"),
               ("b.txt", b""), ("c.json", b"2" * 512)]
    want = [{"__key__": "a", "json": b"{}", "latents.safetensors": b"x" * 700},
            {"__key__": "b", "json": b"1", "txt": b""}, {"__key__": "c", "json": b"2" * 512}]
    for fmt in (tarfile.USTAR_FORMAT, tarfile.GNU_FORMAT, tarfile.PAX_FORMAT):
        p = tmp_path / f"{fmt}.tar"
        _tar(p, members, fmt)
        assert list(iter_samples(p)) == want, fmt
        if fmt == tarfile.USTAR_FORMAT:  # GNU and pax store the long name in an extra member
            assert _ustar_members(p.read_bytes()) is not None, fmt  # the direct path, not the fallback
    # a pax header (non-ASCII name) and a GNU long name take the tarfile path, same result
    for fmt in (tarfile.PAX_FORMAT, tarfile.GNU_FORMAT):
        p = tmp_path / f"long{fmt}.tar"
        _tar(p, [("x" * 150 + ".json", b"{}"), ("é.json", b"1")], fmt)
        assert [s["__key__"] for s in iter_samples(p)] == ["x" * 150, "é"]
    # a corrupted header is an error, not silently skipped data
    p = tmp_path / "bad.tar"
    _tar(p, members, tarfile.USTAR_FORMAT)
    raw = bytearray(p.read_bytes())
    raw[124] ^= 1  # a size digit
    p.write_bytes(bytes(raw))
    with pytest.raises(tarfile.ReadError, match="checksum"):
        list(iter_samples(p))
    (tmp_path / "empty.tar").write_bytes(b"")
    with pytest.raises(tarfile.ReadError):
        list(iter_samples(tmp_path / "empty.tar"))
