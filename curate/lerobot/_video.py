"""Minimal PyAV helpers for the LeRobot writer and the bench baselines (probing is
:func:`curate.video.probe_video`'s).

Encoding: one episode at a time into an in-memory MP4 (fresh encoder, so every
episode starts on a keyframe), then its packets are remuxed into the open output
file with shifted timestamps (no re-encode).  Decoding: frames of one file between
two timestamps.  The general readers live elsewhere; this is deliberately small.
"""
from __future__ import annotations

import io
from fractions import Fraction
from pathlib import Path

import os

os.environ.setdefault("SVT_LOG", "1")  # only errors from SVT-AV1
import av
import numpy as np

# mp4 time base lerobot files carry (fps * 512 for 20 fps); we use fps*512 too
def _time_base(fps: int) -> Fraction:
    return Fraction(1, int(fps) * 512)


def encode_episode(frames: np.ndarray, fps: int, codec: str = "libsvtav1", gop: int = 2,
                   crf: int = 30, pix_fmt: str = "yuv420p", preset: int | None = None) -> bytes:
    """Encode uint8 frames [N,H,W,3] (RGB) into a small standalone MP4, return its bytes."""
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be uint8 [N,H,W,3], got {frames.dtype} {frames.shape}")
    n, h, w, _ = frames.shape
    buf = io.BytesIO()
    with av.open(buf, mode="w", format="mp4", options={"fflags": "+bitexact"}) as out:
        opts = {"g": str(gop), "crf": str(crf)}
        if codec == "libsvtav1":
            opts["preset"] = str(12 if preset is None else preset)
            opts["svtav1-params"] = "lp=1"  # single logical processor -> deterministic, 2-core friendly
        elif codec in ("h264", "libx264"):
            codec = "libx264"
            opts["preset"] = "veryfast" if preset is None else str(preset)
            opts["threads"] = "1"
        st = out.add_stream(codec, rate=int(fps), options=opts)
        st.width, st.height, st.pix_fmt = w, h, pix_fmt
        st.time_base = _time_base(fps)
        for i in range(n):
            fr = av.VideoFrame.from_ndarray(frames[i], format="rgb24")
            fr.pts = i
            fr.time_base = Fraction(1, int(fps))
            for p in st.encode(fr):
                out.mux(p)
        for p in st.encode(None):
            out.mux(p)
    _normal_scheduling()
    return buf.getvalue()


def _normal_scheduling() -> None:
    """SVT-AV1 switches the encoding thread to SCHED_FIFO (priority 99) where it may (root):
    a real-time process then starves every other one on the machine. Put it back."""
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


class Mp4Concat:
    """Append the packets of standalone MP4s (same codec/size) to one output MP4."""

    def __init__(self, path: Path, fps: int):
        self.path = Path(path)
        self.fps = int(fps)
        self._out = av.open(str(self.path), mode="w", format="mp4", options={"fflags": "+bitexact"})
        self._st = None
        self.duration_s = 0.0  # end of the last appended episode (seconds)
        self.n_frames = 0
        self.bytes = 0

    def append(self, mp4_bytes: bytes, n_frames: int) -> tuple[float, float]:
        start_frames = self.n_frames
        with av.open(io.BytesIO(mp4_bytes), mode="r") as inp:
            ist = inp.streams.video[0]
            if self._st is None:
                self._st = self._out.add_stream_from_template(ist, opaque=True)
                self._st.time_base = ist.time_base
            tb_in = ist.time_base
            for pkt in inp.demux(ist):
                if pkt.dts is None and pkt.pts is None:
                    continue
                # shift by whole frames in the input's time base
                off = int(round(start_frames / self.fps / tb_in))
                if pkt.pts is not None:
                    pkt.pts += off
                if pkt.dts is not None:
                    pkt.dts += off
                pkt.stream = self._st
                self.bytes += pkt.size
                self._out.mux(pkt)
        self.n_frames += int(n_frames)
        frm = start_frames / self.fps
        to = self.n_frames / self.fps
        self.duration_s = to
        return frm, to

    def close(self):
        if self._out is not None:
            self._out.close()
            self._out = None


def decode_frames(path: str | Path, from_timestamp: float = 0.0, to_timestamp: float | None = None,
                  fps: float | None = None) -> np.ndarray:
    """RGB uint8 frames [N,H,W,3] whose presentation time t satisfies
    from_timestamp - tol <= t < to_timestamp - tol (tol = a quarter frame)."""
    frames = []
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        rate = fps or (float(s.average_rate) if s.average_rate else 30.0)
        tol = 0.25 / rate
        for fr in c.decode(s):
            t = float(fr.pts * s.time_base) if fr.pts is not None else float(fr.time)
            if t < from_timestamp - tol:
                continue
            if to_timestamp is not None and t >= to_timestamp - tol:
                break
            frames.append(fr.to_ndarray(format="rgb24"))
    if not frames:
        return np.zeros((0, 0, 0, 3), np.uint8)
    return np.stack(frames)
