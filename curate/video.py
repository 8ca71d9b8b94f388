"""Streaming, resampling video decoder (PyAV) and its pure helpers.

Resampling rule (docs/architecture.md, floor 1): target frame ``j`` shows the source frame nearest to
``j / target_fps`` (episode-relative), i.e. source index ``floor(j * src/tgt + 0.5)``
(ties go to the later frame), clipped to the last source frame. The number of target
frames is ``ceil(duration * target_fps)`` with ``duration = n_source / source_fps``:
every target instant that falls inside the episode ``[0, duration)``.

Decoding never holds more than one decoded frame plus (sparse mode) the packets of
one GOP, so memory does not grow with episode length.

Frame identity: a decoded frame's episode-relative source index is
``round((pts * time_base - origin) * source_fps)`` where ``origin`` is
``from_timestamp`` (LeRobot v3.0 semantics: frame ``ts`` of an episode lives at
``from_timestamp + ts`` in the file). For constant-frame-rate files (everything
LeRobot writes) this is exact; for variable-frame-rate files a target is served by
the first decoded frame whose index is ``>=`` the wanted index.

Two decoding strategies, chosen per file (``mode='auto'``):

* **sequential** — feed every packet, convert to RGB only the frames kept. Used for
  codecs with frame reordering (H.264/HEVC with B-frames): skipping packets there is
  unsafe. FFmpeg's H.264/HEVC decoders are told to skip *non-reference* frames (``skip_frame=NONREF``: no
  other frame is predicted from them) that no target shows — a packet of source index
  ``i`` is skippable when ``i`` is not a wanted index and index ``i - 1`` was demuxed
  already (so ``i`` cannot be the first frame after a gap that a target falls back to);
  the last frames of the episode (which may serve trailing targets) and episodes of
  unknown length are never skipped; the kept frames are bit-identical, and for long-GOP H.264 with B-frames this decodes
  roughly a third fewer frames than a full decode.
* **sparse** — for codecs without reordering (AV1, VP8/9; LeRobot writes AV1 with a
  keyframe every 2 frames): demux packets one pass (cheap, no decoding), keep the
  packets since the last keyframe, and feed the decoder only what a wanted frame
  needs: packets from the last keyframe (or from the decoder's current position when
  that is later, i.e. when decoding forward is cheaper) up to the wanted one. Per gap
  this picks the cheaper of "restart at the preceding keyframe" and "decode forward",
  with no container seeks. It never decodes more frames than sequential mode.

Length check: when ``expected_frames`` (the parquet/metadata length) is known the
decoded (sequential) or demuxed (sparse) frame count of the episode must agree within
``LENGTH_TOLERANCE`` = 1 frame, else :class:`LengthMismatch`. Whole-file episodes are
checked up front against the container's frame count when it has one.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from fractions import Fraction
from typing import Iterator

import numpy as np

from curate.errors import BadMetadata, LengthMismatch, VideoDecodeError

__all__ = [
    "Frame", "VideoInfo", "resample_indices", "n_target_frames", "target_source_index",
    "fit_dims", "resize_center_crop", "probe_video", "decode_resampled", "LENGTH_TOLERANCE",
]

LENGTH_TOLERANCE = 1  # frames; metadata length vs video frame count
_THREADS = 0  # decoder threads when a call gives none: 0 = FFmpeg's choice (every core)


def set_decoder_threads(n: int) -> None:
    """Process-wide default of ``decode_resampled(threads=None)``: a Ray actor sets it to
    the CPUs it was given, so N actors on N cores do not each start a thread per core."""
    global _THREADS
    _THREADS = max(0, int(n))
FPS_TOLERANCE = 0.01  # relative; metadata fps vs container fps
_EPS = 1e-9
_SKIP_CODECS = {"h264", "hevc"}  # sequential mode: unused non-reference frames skipped
_SPARSE_CODECS = {"av1", "libdav1d", "libaom-av1", "vp8", "vp9", "libvpx", "libvpx-vp9", "mjpeg"}


@dataclass
class Frame:
    """One output frame. ``index``: target index j; ``source_index``: episode-relative
    source frame shown; ``timestamp``: episode-relative time of that source frame (s);
    ``image``: HxWx3 uint8 RGB."""

    index: int
    source_index: int
    timestamp: float
    image: np.ndarray


@dataclass(frozen=True)
class VideoInfo:
    fps: float | None
    n_frames: int | None  # container frame count (mp4 sample count); None when unknown
    width: int
    height: int
    duration: float | None  # seconds
    codec: str  # the decoder's name (``libdav1d``, ``h264``, ...)
    pix_fmt: str = "yuv420p"
    start: float = 0.0  # the stream's start time (s); LeRobot references need 0


# ----------------------------------------------------------------------------- pure

def target_source_index(j, source_fps: float, target_fps: float):
    """Source index nearest to ``j / target_fps`` (ties → later). Works on ints and arrays."""
    r = source_fps / target_fps
    return np.floor(np.asarray(j, dtype=np.float64) * r + 0.5 + _EPS).astype(np.int64)


def n_target_frames(n_source: int | None, source_fps: float, target_fps: float,
                    duration: float | None = None) -> int:
    """Number of target instants ``j / target_fps`` inside ``[0, duration)``."""
    if duration is None:
        if n_source is None:
            raise ValueError("n_target_frames needs n_source or duration")
        duration = n_source / source_fps
    if duration <= 0 or (n_source is not None and n_source <= 0):
        return 0
    return int(math.ceil(duration * target_fps - 1e-6))


def resample_indices(n_source: int | None, source_fps: float, target_fps: float,
                     duration: float | None) -> np.ndarray:
    """Source frame index for every target frame (int64 array).

    ``duration`` (seconds) defaults to ``n_source / source_fps``; when both are given
    ``duration`` sets the count and indices are clipped to ``n_source - 1``.
    Upsampling (target > source fps) repeats frames.
    """
    if source_fps <= 0 or target_fps <= 0:
        raise ValueError(f"fps must be > 0 (source {source_fps}, target {target_fps})")
    n = n_target_frames(n_source, source_fps, target_fps, duration)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    idx = target_source_index(np.arange(n), source_fps, target_fps)
    if n_source is not None:
        idx = np.minimum(idx, n_source - 1)
    return idx


def fit_dims(w: int, h: int, out_w: int, out_h: int) -> tuple[int, int, int, int]:
    """Scaled size ``(sw, sh)`` that covers ``(out_w, out_h)`` keeping aspect, and the
    centre-crop offsets ``(x0, y0)`` into it."""
    if w <= 0 or h <= 0 or out_w <= 0 or out_h <= 0:
        raise ValueError(f"bad sizes {w}x{h} -> {out_w}x{out_h}")
    s = max(out_w / w, out_h / h)
    sw = max(out_w, int(round(w * s)))
    sh = max(out_h, int(round(h * s)))
    return sw, sh, (sw - out_w) // 2, (sh - out_h) // 2


def resize_center_crop(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Aspect-preserving resize (the image covers ``size``) + centre crop to ``size = (W, H)``."""
    import cv2

    out_w, out_h = size
    h, w = img.shape[:2]
    sw, sh, x0, y0 = fit_dims(w, h, out_w, out_h)
    if (sw, sh) != (w, h):
        interp = cv2.INTER_AREA if sw < w else cv2.INTER_LINEAR
        img = cv2.resize(img, (sw, sh), interpolation=interp)
    return np.ascontiguousarray(img[y0:y0 + out_h, x0:x0 + out_w])


# ----------------------------------------------------------------------------- probe

def _open(path):
    """``path``: a local file, or a seekable binary file object (an object-store reader:
    :func:`curate.storage.open_ranged`; PyAV then reads only the byte ranges it needs)."""
    import av

    if isinstance(path, str) and not os.path.isfile(path):
        raise VideoDecodeError(f"{path}: video file does not exist")
    try:
        container = av.open(path, mode="r")
    except Exception as e:  # av.error.InvalidDataError, OSError, ...
        raise VideoDecodeError(f"{path}: cannot open container ({type(e).__name__}: {e})") from e
    if not container.streams.video:
        container.close()
        raise VideoDecodeError(f"{path}: no video stream")
    return container


def _stream_fps(stream) -> float | None:
    for r in (stream.average_rate, stream.guessed_rate, stream.base_rate):
        if r:
            return float(r)
    return None


def probe_video(path: str | os.PathLike) -> VideoInfo:
    """Container header facts only (no decoding): fps, frame count, size, duration, codec, pixel
    format, start time. The one video probe of curate (readers, the writer, the cut)."""
    path = os.fspath(path)
    container = _open(path)
    try:
        s = container.streams.video[0]
        dur = None
        if s.duration is not None and s.time_base is not None:
            dur = float(s.duration * s.time_base)
        elif container.duration is not None:
            dur = container.duration / 1_000_000
        start = float(s.start_time * s.time_base) if s.start_time is not None and s.time_base else 0.0
        cc = s.codec_context
        return VideoInfo(fps=_stream_fps(s), n_frames=(s.frames or None), width=cc.width, height=cc.height,
                         duration=dur, codec=cc.name, pix_fmt=cc.pix_fmt or "yuv420p", start=start)
    finally:
        container.close()


# ----------------------------------------------------------------------------- decode

def _convert(frame, size: tuple[int, int], interpolation: str, stats: dict | None = None) -> np.ndarray:
    if stats is not None:
        stats["frames_converted"] = stats.get("frames_converted", 0) + 1
    out_w, out_h = size
    sw, sh, x0, y0 = fit_dims(frame.width, frame.height, out_w, out_h)
    arr = frame.reformat(width=sw, height=sh, format="rgb24", interpolation=interpolation).to_ndarray()
    if (sw, sh) != (out_w, out_h):
        arr = np.ascontiguousarray(arr[y0:y0 + out_h, x0:x0 + out_w])
    return arr


def decode_resampled(path, *, target_fps: float, size: tuple[int, int], from_timestamp: float = 0.0,
                     to_timestamp: float | None = None, expected_frames: int | None = None,
                     source_fps: float | None = None, mode: str = "auto", threads: int | None = None,
                     interpolation: str = "AREA", stats: dict | None = None,
                     skip_nonref: bool = True) -> Iterator[Frame]:
    """Stream the frames of one episode resampled to ``target_fps`` and cropped to ``size=(W, H)``.

    ``source_fps``: the dataset's fps (LeRobot ``info.json``); defaults to the
    container's. A disagreement > 1 % with the container raises :class:`BadMetadata`.
    ``mode``: ``'auto'`` | ``'sequential'`` | ``'sparse'`` (see module doc).
    ``stats``: optional dict filled with ``mode``, ``packets_decoded``, ``frames_converted``.
    ``threads``: decoder threads (0 = FFmpeg's choice; None = :func:`set_decoder_threads`'s
    default). Decoding runs in this process (no fork), so the PyAV fork caveat does not
    apply; do not fork while iterating (PyAV 18: a fork after frame threads ran can
    deadlock the child — decode with ``threads=1`` in a process that forks later).
    ``skip_nonref``: sequential mode skips unused non-reference frames (module doc).
    Raises :class:`VideoDecodeError` (unreadable/truncated/zero frames),
    :class:`LengthMismatch`, :class:`BadMetadata`.
    ``path`` may be a seekable binary file object (see :func:`_open`).
    """
    path = path if hasattr(path, "read") else os.fspath(path)
    if target_fps <= 0:
        raise ValueError(f"target_fps must be > 0, got {target_fps}")
    if mode not in ("auto", "sequential", "sparse"):
        raise ValueError(f"mode must be auto|sequential|sparse, got {mode!r}")
    container = _open(path)
    try:
        yield from _decode(container, path, target_fps, tuple(size), float(from_timestamp or 0.0),
                           to_timestamp, expected_frames, source_fps, mode,
                           _THREADS if threads is None else int(threads), interpolation,
                           stats if stats is not None else {}, skip_nonref)
    finally:
        container.close()


def _decode(container, path, target_fps, size, from_ts, to_ts, expected, source_fps, mode, threads, interp, stats,
            skip_nonref=True):
    import av

    stream = container.streams.video[0]
    cfps = _stream_fps(stream)
    if source_fps is None:
        if not cfps:
            raise VideoDecodeError(f"{path}: container has no frame rate; pass source_fps")
        source_fps = cfps
    elif cfps and abs(cfps - source_fps) > FPS_TOLERANCE * source_fps:
        raise BadMetadata(f"{path}: metadata says {source_fps:g} fps but the video stream is {cfps:g} fps")
    tb = stream.time_base or Fraction(1, 1_000_000)
    tbf = float(tb)
    whole_file = from_ts == 0.0 and to_ts is None

    # Frame count of the episode, when known up front.
    n_src = expected
    if n_src is None and to_ts is not None:
        n_src = int(round((to_ts - from_ts) * source_fps))
    if whole_file and stream.frames and expected is not None and abs(stream.frames - expected) > LENGTH_TOLERANCE:
        raise LengthMismatch(f"{path}: metadata/parquet length is {expected} frames but the video has "
                             f"{stream.frames} frames (tolerance ±{LENGTH_TOLERANCE})")
    if n_src is None and whole_file and stream.frames:
        n_src = stream.frames
    n_tgt = n_target_frames(n_src, source_fps, target_fps) if n_src is not None else None
    limit = None  # source indices >= limit are outside the episode
    if to_ts is not None:
        limit = int(round((to_ts - from_ts) * source_fps))

    codec = stream.codec_context.name
    sparse = mode == "sparse" or (mode == "auto" and codec in _SPARSE_CODECS)
    stats.update(mode="sparse" if sparse else "sequential", packets_decoded=0, frames_converted=0,
                 packets_skippable=0, threads=threads)
    cc = stream.codec_context
    cc.thread_type = "AUTO"
    cc.thread_count = threads
    if from_ts > 0:
        try:
            container.seek(max(0, int((from_ts - 0.5 / source_fps) / tbf)), stream=stream,
                           backward=True, any_frame=False)
        except av.error.FFmpegError as e:
            raise VideoDecodeError(f"{path}: seek to {from_ts:.3f}s failed ({e})") from e

    origin = from_ts
    origin_set = not whole_file  # whole file: origin = first frame's time (handles start_time offsets)
    state = {"j": 0, "last": None, "n_seen": 0, "max_idx": -1}

    def want(j: int) -> int:
        return int(target_source_index(j, source_fps, target_fps))

    def done(j: int) -> bool:
        return n_tgt is not None and j >= n_tgt

    def index_of(t: float) -> int:
        return int(math.floor((t - origin) * source_fps + 0.5))

    ratio = target_fps / source_fps
    # the last frames may serve the trailing targets (and the length check may be off by one):
    # never skipped; an episode of unknown length skips nothing
    skip_below = (n_src - 2 - LENGTH_TOLERANCE) if (skip_nonref and n_src is not None) else -1
    # only FFmpeg's own H.264/HEVC decoders read skip_frame per packet (frame threads copy it
    # at submission); libdav1d applies it to whatever frames it has queued
    skip_nonref = skip_nonref and not sparse and codec in _SKIP_CODECS
    demuxed: set[int] = set()  # sequential + skip_nonref: source indices seen by the demuxer
    skipping = [False]

    def is_target(i: int) -> bool:
        j0 = int(math.floor(i * ratio))
        return any(k >= 0 and not done(k) and want(k) == i for k in (j0 - 1, j0, j0 + 1))

    def set_skip(pkt_index: int) -> None:
        """Let the decoder drop this packet's frame if it is non-reference and unused."""
        ok = pkt_index < 0 or (not is_target(pkt_index) and (pkt_index - 1) in demuxed
                               and pkt_index < skip_below)
        if ok != skipping[0]:
            cc.skip_frame = "NONREF" if ok else "DEFAULT"
            skipping[0] = ok
        if ok:
            stats["packets_skippable"] += 1

    def on_frame(frame) -> Iterator[Frame]:
        """Frame leaving the decoder: emit every pending target it serves."""
        if frame.pts is None:
            return
        i = index_of(frame.pts * tbf)
        if i < 0 or (limit is not None and i >= limit):
            return
        state["last"] = (frame, i)
        j = state["j"]
        arr = None
        while not done(j) and want(j) <= i:
            if arr is None:
                arr = _convert(frame, size, interp, stats)
            yield Frame(index=j, source_index=i, timestamp=(frame.pts * tbf - origin), image=arr)
            j += 1
        state["j"] = j

    def feed(pkt) -> Iterator[Frame]:
        if pkt is not None:
            stats["packets_decoded"] += 1
        try:
            frames = cc.decode(pkt)
        except av.error.FFmpegError as e:
            raise VideoDecodeError(f"{path}: decoding failed at pts {pkt.pts if pkt else None} ({e})") from e
        for fr in frames:
            yield from on_frame(fr)

    gop: list = []  # sparse: (ordinal, packet) since the last keyframe, not yet fed
    fed_upto = None  # sparse: ordinal of the last packet the decoder consumed
    ordinal = -1
    keyframe_ordinal = None
    j_in = 0  # sparse: next target not yet requested from the decoder

    def feed_gop(upto_all: bool) -> Iterator[Frame]:
        nonlocal gop, fed_upto
        start = keyframe_ordinal if fed_upto is None or fed_upto < keyframe_ordinal else fed_upto + 1
        for o, p in gop:
            if o >= start:
                yield from feed(p)
                fed_upto = o
        gop = []

    try:
        for pkt in container.demux(stream):
            if pkt.size == 0 or (pkt.pts is None and pkt.dts is None):
                continue
            t = (pkt.pts if pkt.pts is not None else pkt.dts) * tbf
            if not origin_set:
                origin, origin_set = t, True
            i = index_of(t)
            if limit is not None:
                # decode order: stop once the *dts* leaves the range (pts >= dts, so every later
                # packet is outside too); packets shown after the range may still be references.
                if index_of(pkt.dts * tbf if pkt.dts is not None else t) >= limit:
                    break
                if i >= limit:
                    i = -1  # not part of the episode (but fed as a reference in sequential mode)
            if i >= 0:
                state["max_idx"] = max(state["max_idx"], i)
            if done(state["j"]) or (sparse and done(j_in)):
                continue  # keep demuxing (cheap) to count the episode's frames
            if not sparse:
                if skip_nonref:
                    if i >= 0:
                        demuxed.add(i)
                    set_skip(i)
                yield from feed(pkt)
                continue
            ordinal += 1
            if pkt.is_keyframe:
                gop = []
                keyframe_ordinal = ordinal
            gop.append((ordinal, pkt))
            if keyframe_ordinal is not None and i >= 0 and want(j_in) <= i:
                while not done(j_in) and want(j_in) <= i:
                    j_in += 1  # requested; the decoder may hand the frame out later
                yield from feed_gop(False)
        if sparse and not done(j_in) and gop and keyframe_ordinal is not None:
            yield from feed_gop(True)  # the last frame may serve trailing targets
        yield from feed(None)  # flush the decoder
    except av.error.FFmpegError as e:
        raise VideoDecodeError(f"{path}: demuxing failed ({e})") from e

    n_seen = state["max_idx"] + 1
    if n_seen <= 0 or state["last"] is None:
        raise VideoDecodeError(f"{path}: no decodable frames in [{from_ts:.3f}, "
                               f"{'end' if to_ts is None else f'{to_ts:.3f}'}) s")
    if expected is not None and abs(n_seen - expected) > LENGTH_TOLERANCE:
        raise LengthMismatch(f"{path}: metadata/parquet length is {expected} frames but the video has "
                             f"{n_seen} frames in the episode range (tolerance ±{LENGTH_TOLERANCE})")
    # Trailing targets whose wanted index is past the last decoded frame (within tolerance).
    total = n_tgt if n_tgt is not None else n_target_frames(n_seen, source_fps, target_fps)
    frame, i = state["last"]
    j = state["j"]
    arr = None
    while j < total:
        if arr is None:
            arr = _convert(frame, size, interp, stats)
        yield Frame(index=j, source_index=i, timestamp=(frame.pts * tbf - origin), image=arr)
        j += 1
