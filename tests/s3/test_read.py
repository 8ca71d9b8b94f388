"""Sources in a bucket: LeRobot metadata through a cached copy, video by ranged reads."""
from __future__ import annotations

import numpy as np
import pytest

from curate import storage
from tests.fixtures import write_lerobot_v30
from tests.s3.conftest import upload_tree


@pytest.fixture(scope="module")
def long_video(tmp_path_factory):
    """One v3.0 video file of 20 episodes x 100 frames (100 s, AV1, gop 2)."""
    return write_lerobot_v30(tmp_path_factory.mktemp("long") / "ds", n_episodes=20, fps=20, lengths=[100] * 20,
                             size=(64, 48))


def test_ranged_read_of_a_late_episode(bucket, long_video):
    from curate.sources import get_reader
    from curate.sources.base import SourceConfig
    from curate.video import decode_resampled

    uri = upload_tree(long_video["root"], f"{bucket}/ds")
    reader = get_reader(SourceConfig(name="ds", format="lerobot", path=uri, fps=10.0))
    eps = list(reader.list_episodes())
    assert len(eps) == 20 and all(hasattr(e, "episode_key") for e in eps)
    last = eps[-1]
    vuri = f"{uri}/{last.video_path}"
    f = storage.open_ranged(vuri, block_size=1 << 12)
    got = [fr.image for fr in decode_resampled(f, target_fps=10.0, size=(64, 48), from_timestamp=last.from_timestamp,
                                               to_timestamp=last.to_timestamp, expected_frames=last.n_source_frames,
                                               source_fps=last.source_fps)]
    size, read = f.size, f.bytes_read
    f.close()
    assert len(got) == 50
    assert 0 < read < size / 2, (read, size)  # a seek into the file: far from a whole-file download
    assert f.reads < 40  # a handful of ranged GETs (4 KiB blocks here), not one per packet
    # the same frames as decoding the local file
    local = [fr.image for fr in decode_resampled(f"{long_video['root']}/{last.video_path}", target_fps=10.0,
                                                 size=(64, 48), from_timestamp=last.from_timestamp,
                                                 to_timestamp=last.to_timestamp, expected_frames=last.n_source_frames,
                                                 source_fps=last.source_fps)]
    assert np.array_equal(np.stack(got), np.stack(local))
    # the reader's own path decodes through the same ranged file
    frames = list(reader.frames(last, 10.0, (64, 48)))
    assert np.array_equal(np.stack([fr.image for fr in frames]), np.stack(local))


def test_non_lerobot_uri_is_local_only(bucket):
    from curate.errors import InputError
    from curate.sources import get_reader
    from curate.sources.base import SourceConfig

    with pytest.raises(InputError, match="local paths only"):
        get_reader(SourceConfig(name="v", format="videofolder", path=f"{bucket}/vf", fps=5.0))


def test_missing_source_uri_is_named_before_ray(bucket):
    from curate.stages.ingest import unreadable_sources

    bad = unreadable_sources({"sources": [{"name": "gone", "path": f"{bucket}/nothing-here"}]})
    assert "no such object or prefix" in bad["gone"]


@pytest.mark.slow
def test_ingest_from_a_bucket_into_a_local_folder(tmp_path, bucket, ray_local):
    """Sources in a bucket, output on local disk: the catalog and frame store equal a local ingest."""
    import polars as pl
    import yaml
    from click.testing import CliRunner

    from curate.cli import main
    from curate.framestore import iter_samples

    ds = write_lerobot_v30(tmp_path / "ds", n_episodes=3, fps=20, lengths=[20, 30, 25], size=(32, 24),
                           episodes_per_video_file=2)
    uri = upload_tree(ds["root"], f"{bucket}/ds")
    outs = {}
    for name, path in (("local", ds["root"]), ("bucket", uri)):
        rec = tmp_path / f"{name}.yaml"
        rec.write_text(yaml.safe_dump({"output": str(tmp_path / name), "resolution": [32, 24],
                                       "encode": {"enabled": False},
                                       "sources": [{"name": "ds", "format": "lerobot", "path": str(path), "fps": 5.0}]}))
        r = CliRunner().invoke(main, ["-q", "ingest", str(rec)])
        assert r.exit_code == 0, r.output
        outs[name] = tmp_path / name / "ingest"
    a, b = (pl.read_parquet(outs[n] / "episodes.parquet") for n in ("local", "bucket"))
    assert a.height == 3 and a.equals(b)
    for shard in sorted((outs["local"] / "frames").glob("*.tar")):
        sa = [(s["__key__"], s["frames.safetensors"]) for s in iter_samples(shard)]
        sb = [(s["__key__"], s["frames.safetensors"]) for s in iter_samples(outs["bucket"] / "frames" / shard.name)]
        assert sa == sb
