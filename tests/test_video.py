import numpy as np
import pytest

from curate.errors import LengthMismatch, VideoDecodeError
from curate.video import (decode_resampled, fit_dims, n_target_frames, probe_video, resample_indices,
                          resize_center_crop)
from tests.fixtures import corrupt, read_frame_id, write_video
from tests.conftest import needs_samples


# ---------------------------------------------------------------- pure functions

def test_resample_indices_basic():
    assert resample_indices(30, 30, 2, None).tolist() == [0, 15]
    assert resample_indices(31, 30, 2, None).tolist() == [0, 15, 30]
    assert resample_indices(68, 20, 2, None).tolist() == [0, 10, 20, 30, 40, 50, 60]
    # 25 -> 2 fps: 12.5 source frames per target: ties go to the later frame
    assert resample_indices(50, 25, 2, None).tolist() == [0, 13, 25, 38]


def test_resample_indices_edges():
    assert resample_indices(0, 30, 2, None).tolist() == []
    assert resample_indices(1, 30, 2, None).tolist() == [0]
    # upsampling repeats frames, never past the last one
    up = resample_indices(3, 2, 4, None)
    assert up.tolist() == [0, 1, 1, 2, 2, 2] and up.max() == 2
    # duration only (unknown frame count)
    assert resample_indices(None, 30, 2, 1.0).tolist() == [0, 15]
    # duration longer than the frames: clipped
    assert resample_indices(10, 30, 2, 2.0).tolist() == [0, 9, 9, 9]
    # NTSC rates
    idx = resample_indices(300, 30000 / 1001, 3, None)
    assert len(idx) == n_target_frames(300, 30000 / 1001, 3) == 31 and idx[-1] <= 299
    assert np.all(np.diff(idx) > 0)
    with pytest.raises(ValueError):
        resample_indices(10, 0, 2, None)


def test_resample_nearest_property():
    for n, s, t in [(97, 30, 2), (1000, 29.97, 3), (55, 20, 7), (40, 15, 2)]:
        idx = resample_indices(n, s, t, None)
        for j, i in enumerate(idx):
            want = j / t
            # no other source frame is strictly nearer to the target instant
            assert abs(i / s - want) <= min(abs(k / s - want) for k in range(n)) + 1e-9


def test_fit_dims_and_crop():
    assert fit_dims(640, 480, 256, 256) == (341, 256, 42, 0)
    assert fit_dims(480, 640, 256, 256) == (256, 341, 0, 42)
    assert fit_dims(64, 48, 64, 48) == (64, 48, 0, 0)
    img = np.zeros((48, 96, 3), np.uint8)
    img[:, :24] = 255  # left quarter white: cropped away for a square output
    img[:, 72:] = 255
    out = resize_center_crop(img, (48, 48))
    assert out.shape == (48, 48, 3) and out.dtype == np.uint8 and out.max() == 0
    out = resize_center_crop(img, (32, 24))  # W, H
    assert out.shape == (24, 32, 3)
    tall = np.zeros((100, 20, 3), np.uint8)
    assert resize_center_crop(tall, (10, 10)).shape == (10, 10, 3)


# ---------------------------------------------------------------- decoding

@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    d = tmp_path_factory.mktemp("vid")
    return {c: write_video(d / f"{c}.mp4", 75, fps=30, codec=c) for c in ("h264", "av1")}


def _full(path):
    return list(decode_resampled(path, target_fps=30, size=(64, 48), mode="sequential"))


@pytest.mark.parametrize("codec", ["h264", "av1"])
def test_resampled_equals_full_decode_picks(videos, codec):
    p = videos[codec]
    full = _full(p)
    assert len(full) == 75 and [read_frame_id(f.image) for f in full] == list(range(75))
    idx = resample_indices(75, 30, 2, None)
    for mode in ("auto", "sequential", "sparse") if codec == "av1" else ("auto", "sequential"):
        out = list(decode_resampled(p, target_fps=2, size=(64, 48), mode=mode, expected_frames=75))
        assert [f.source_index for f in out] == idx.tolist()
        assert [f.index for f in out] == list(range(len(idx)))
        for f in out:
            assert np.array_equal(f.image, full[f.source_index].image)
            assert read_frame_id(f.image) == f.source_index
            assert abs(f.timestamp - f.source_index / 30) < 1e-6


def test_av1_sparse_identical_to_sequential_with_range(videos):
    p = videos["av1"]
    for a, b in [(0.5, 1.7), (1.0, 2.5), (0.0, 2.5)]:
        kw = dict(target_fps=3, size=(32, 32), from_timestamp=a, to_timestamp=b)
        seq = list(decode_resampled(p, mode="sequential", **kw))
        sp = list(decode_resampled(p, mode="sparse", **kw))
        assert [f.source_index for f in seq] == [f.source_index for f in sp] == \
            resample_indices(round((b - a) * 30), 30, 3, None).tolist()
        assert all(np.array_equal(x.image, y.image) for x, y in zip(seq, sp))


def test_range_frames_are_the_right_ones(videos):
    p = videos["h264"]
    out = list(decode_resampled(p, target_fps=30, size=(64, 48), from_timestamp=1.0, to_timestamp=1.5))
    assert [read_frame_id(f.image) for f in out] == list(range(30, 45))
    assert [f.source_index for f in out] == list(range(15))


def test_upsample_and_resize(videos):
    out = list(decode_resampled(videos["av1"], target_fps=60, size=(16, 16), to_timestamp=0.5))
    assert len(out) == 30 and out[0].image.shape == (16, 16, 3)
    assert [f.source_index for f in out][:4] == [0, 1, 1, 2]


def test_length_tolerance(videos):
    p = videos["h264"]
    assert len(list(decode_resampled(p, target_fps=2, size=(8, 8), expected_frames=76))) == 6
    with pytest.raises(LengthMismatch, match="h264.mp4"):
        list(decode_resampled(p, target_fps=2, size=(8, 8), expected_frames=80))
    with pytest.raises(LengthMismatch):
        list(decode_resampled(p, target_fps=2, size=(8, 8), expected_frames=60))


def test_probe(videos):
    vi = probe_video(videos["av1"])
    assert (vi.fps, vi.n_frames, vi.width, vi.height) == (30.0, 75, 64, 48)
    assert (vi.pix_fmt, vi.start) == ("yuv420p", 0.0)
    assert vi.codec in ("libdav1d", "libaom-av1", "av1")


def test_decode_errors(tmp_path, videos):
    import shutil

    t = tmp_path / "trunc.mp4"
    shutil.copy(videos["h264"], t)
    corrupt.truncate_file(t)
    with pytest.raises(VideoDecodeError, match="trunc.mp4"):
        list(decode_resampled(t, target_fps=2, size=(8, 8)))
    z = corrupt.write_zero_frame_video(tmp_path / "zero.mp4")
    with pytest.raises(VideoDecodeError, match="zero.mp4"):
        list(decode_resampled(z, target_fps=2, size=(8, 8)))
    g = tmp_path / "garbage.mp4"
    g.write_bytes(b"\x00" * 100)
    with pytest.raises(VideoDecodeError, match="garbage.mp4"):
        list(decode_resampled(g, target_fps=2, size=(8, 8)))
    with pytest.raises(VideoDecodeError, match="missing.mp4"):
        list(decode_resampled(tmp_path / "missing.mp4", target_fps=2, size=(8, 8)))


def test_streaming_is_lazy(videos):
    gen = decode_resampled(videos["h264"], target_fps=2, size=(8, 8))
    first = next(gen)
    assert first.index == 0
    gen.close()


@needs_samples
def test_sample_v30_sparse_equals_sequential():
    """The real lerobot 0.4.4 AV1 file (GOP 2, 8 episodes in one mp4)."""
    from tests.conftest import SAMPLES
    p = str(SAMPLES / "lerobot-v3.0/videos/observation.images.agentview/chunk-000/file-000.mp4")
    for a, b, n in [(8.3, 15.8, 150), (61.5, 72.7, 224)]:
        kw = dict(target_fps=3, size=(96, 96), from_timestamp=a, to_timestamp=b, expected_frames=n, source_fps=20)
        seq = list(decode_resampled(p, mode="sequential", **kw))
        sp = list(decode_resampled(p, mode="auto", **kw))
        assert [f.source_index for f in sp] == resample_indices(n, 20, 3, None).tolist()
        assert [f.source_index for f in seq] == [f.source_index for f in sp]
        assert all(np.array_equal(x.image, y.image) for x, y in zip(seq, sp))


def test_sparse_decodes_fewer_frames(videos):
    st = {}
    for mode in ("sequential", "sparse"):
        st[mode] = {}
        out = list(decode_resampled(videos["av1"], target_fps=2, size=(16, 16), mode=mode, stats=st[mode]))
        assert [f.source_index for f in out] == [0, 15, 30, 45, 60]
    assert st["sequential"]["packets_decoded"] >= 61 and st["sequential"]["frames_converted"] == 5
    # GOP 2: each wanted frame costs at most its keyframe + itself
    assert st["sparse"]["packets_decoded"] <= 10 and st["sparse"]["frames_converted"] == 5


def test_h264_skipping_nonref_frames_keeps_the_picks(videos):
    """Sequential mode lets the decoder drop unused non-reference frames: the kept frames are
    those (and the bytes) of decoding every frame, whole file and ranges, with 1 or more threads."""
    p = videos["h264"]
    for kw in (dict(), dict(expected_frames=75), dict(from_timestamp=0.4, to_timestamp=2.2)):
        for threads in (1, 2):
            st = {}
            got = list(decode_resampled(p, target_fps=2, size=(64, 48), threads=threads, stats=st, **kw))
            ref = list(decode_resampled(p, target_fps=2, size=(64, 48), threads=threads, skip_nonref=False, **kw))
            assert [f.source_index for f in got] == [f.source_index for f in ref] and len(got) > 2
            assert all(np.array_equal(a.image, b.image) for a, b in zip(got, ref))
            assert st["threads"] == threads and st["packets_skippable"] > 0, st
