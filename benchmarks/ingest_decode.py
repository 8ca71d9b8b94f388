"""Throughput of the streaming resampling decoder vs a full ffmpeg decode, and peak RSS.

    PYTHONPATH=. python benchmarks/ingest_decode.py [--seconds 60] [--height 480] [--skip-long]

* Inputs (generated once with the ffmpeg CLI from ``testsrc2``, cached under
  ``/tmp/curate_bench``): a long-GOP H.264 file (libx264, GOP 250, B-frames) and an AV1
  file encoded as LeRobot encodes (libsvtav1, keyframe every 2 frames, crf 30,
  yuv420p), 30 fps.
* Reference: ``ffmpeg -i X -f null -`` (full decode, wall time, FFmpeg's threading;
  AV1 decoded with libdav1d like PyAV). Ours: ``decode_resampled`` 30 -> 2 fps at 256x256
  (aspect resize + centre crop), timed in this process. Ratio = ffmpeg wall / ours wall
  (> 1: faster than a full decode).
* Peak RSS: a 1-hour 30 fps 480p H.264 episode (the 60 s file concatenated 60x by stream
  copy, 108,000 frames) decoded to 2 fps 256x256 in a fresh
  subprocess (``ru_maxrss`` of that child). ``--skip-long`` skips it.
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time

CACHE = "/tmp/curate_bench"


def encode(path: str, codec: str, seconds: int, height: int) -> str:
    if os.path.exists(path):
        return path
    os.makedirs(os.path.dirname(path), exist_ok=True)
    width = (height * 16 // 9) // 2 * 2
    src = ["-f", "lavfi", "-i", f"testsrc2=size={width}x{height}:rate=30", "-t", str(seconds)]
    if codec == "h264":
        enc = ["-c:v", "libx264", "-preset", "veryfast", "-g", "250", "-bf", "2", "-pix_fmt", "yuv420p"]
    else:
        enc = ["-c:v", "libsvtav1", "-g", "2", "-crf", "30", "-preset", "12", "-pix_fmt", "yuv420p"]
    tmp = path + ".tmp.mp4"
    t = time.time()
    subprocess.run(["ffmpeg", "-v", "error", "-y", *src, *enc, tmp], check=True)
    os.replace(tmp, path)
    print(f"  encoded {path} ({codec}, {seconds}s, {width}x{height}) in {time.time() - t:.1f}s", flush=True)
    return path


def long_file(short: str, path: str, seconds: int) -> str:
    """1-hour file = the short H.264 file concatenated (ffmpeg concat demuxer, stream copy)."""
    if os.path.exists(path):
        return path
    lst = path + ".txt"
    with open(lst, "w") as f:
        f.writelines(f"file '{short}'\n" for _ in range(max(1, 3600 // seconds)))
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-f", "concat", "-safe", "0", "-i", lst, "-c", "copy",
                    path + ".tmp.mp4"], check=True)
    os.replace(path + ".tmp.mp4", path)
    return path


def ffmpeg_full(path: str, codec: str) -> float:
    dec = ["-c:v", "libdav1d"] if codec == "av1" else []
    t = time.perf_counter()
    subprocess.run(["ffmpeg", "-v", "error", *dec, "-i", path, "-f", "null", "-"], check=True)
    return time.perf_counter() - t


LAST_STATS: dict = {}


def ours(path: str, mode: str = "auto") -> tuple[float, int]:
    from curate.video import decode_resampled

    t = time.perf_counter()
    n = 0
    for _ in decode_resampled(path, target_fps=2.0, size=(256, 256), mode=mode, stats=LAST_STATS):
        n += 1
    return time.perf_counter() - t, n


def best(fn, repeat):
    out = [fn() for _ in range(repeat)]
    return min(out, key=lambda x: x if isinstance(x, float) else x[0])


def rss_child(path: str) -> None:
    from curate.video import decode_resampled

    t = time.perf_counter()
    n = sum(1 for _ in decode_resampled(path, target_fps=2.0, size=(256, 256)))
    dt = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"RSS_RESULT frames={n} seconds={dt:.1f} peak_rss_mb={peak:.0f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=int, default=60)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--skip-long", action="store_true")
    ap.add_argument("--rss-child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.rss_child:
        rss_child(a.rss_child)
        return
    print(f"curate decode benchmark: {a.seconds}s @30fps, {a.height}p -> 2 fps @256x256; cpus={os.cpu_count()}")
    n_src = a.seconds * 30
    for codec in ("h264", "av1"):
        p = encode(f"{CACHE}/{codec}_{a.height}p_{a.seconds}s.mp4", codec, a.seconds, a.height)
        tf = best(lambda: ffmpeg_full(p, codec), a.repeat)
        to, n = best(lambda: ours(p), a.repeat)
        line = (f"{codec:5s} ffmpeg full decode {tf:6.2f}s ({n_src / tf:7.0f} src fps) | decode_resampled "
                f"{to:6.2f}s ({n / to:6.1f} out fps, {n_src / to:7.0f} src fps covered; {LAST_STATS['mode']}, "
                f"{LAST_STATS['packets_decoded']} packets decoded) | ratio ffmpeg/ours {tf / to:5.2f}x")
        if codec == "av1":
            ts, _ = best(lambda: ours(p, "sequential"), 1)
            line += f" | sequential mode {ts:6.2f}s ({tf / ts:4.2f}x)"
        print(line, flush=True)
    if a.skip_long:
        print("1-hour RSS check skipped (--skip-long)")
        return
    p = long_file(f"{CACHE}/h264_{a.height}p_{a.seconds}s.mp4", f"{CACHE}/h264_{a.height}p_3600s.mp4", a.seconds)
    r = subprocess.run([sys.executable, __file__, "--rss-child", p], check=True, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    print("1-hour 30 fps episode (h264):", [x for x in r.stdout.splitlines() if x.startswith("RSS_RESULT")][0])


if __name__ == "__main__":
    main()
