"""``curate filter --compact``: the kept runs in new video files by packet copy (PyAV remux, no
decode, no re-encode), so the filtered dataset holds only (about) what it keeps.

Per camera and source file, each kept segment's packets — from the last keyframe at or before
its first frame up to its end — are copied back to back into one new file (timestamps made
continuous from 0; one container header per source file, not per run); each episode's
``from_timestamp`` then points at its first frame inside that file. The frames between that keyframe and the segment start are the **keyframe slack**
(LeRobot's AV1 with a keyframe every 2 frames: ≤ 1 frame; long-GOP sources: up to a GOP).
Streams whose packets are reordered (B-frames: pts ≠ dts) are left as they are (the hard
link stays; reported), since a shifted copy of them is not exact.

Afterwards ``meta/episodes``' video columns and ``meta/info.json`` describe the new files, the
hard links to the source files are removed, and the sidecars are re-stamped with the new
identity (:mod:`.sidecars`).
"""
from __future__ import annotations

import json
import os
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import sidecars
from .writer import VIDEO_PATH


class CompactError(RuntimeError):
    pass


def _segment_packets(inp, st, t0: float, t1: float, fps: float, src: str):
    """(packets from the last keyframe at or before t0 up to t1, pts of the frame at t0)."""
    tb = st.time_base
    half = 0.5 / fps
    inp.seek(max(int(round((t0 - half) / tb)), 0), stream=st, backward=True, any_frame=False)
    pkts, kept = [], None
    for p in inp.demux(st):
        if p.pts is None or p.size == 0:
            continue
        ts = float(p.pts * tb)
        if ts >= t1 - half and p.dts is not None and float(p.dts * tb) >= t1 - half:
            break
        if ts < t0 - half:
            if p.is_keyframe:
                pkts = [p]  # a later keyframe before t0: the lead starts there
            elif pkts:
                pkts.append(p)
            continue
        if kept is None:
            if p.is_keyframe:
                pkts = []  # the segment starts on a keyframe: no lead
            elif not pkts:
                raise CompactError(f"{src}: no keyframe at or before {t0:.4f} s after seeking")
            kept = p.pts
        pkts.append(p)
    if kept is None:
        raise CompactError(f"{src}: no frame in [{t0:.4f}, {t1:.4f}) s")
    return pkts, kept


def remux_segments(src: str, segments: list[tuple[float, float]], dst: Path, fps: float) -> list[dict] | None:
    """Copy the packets covering source frames in each [t0, t1) (plus each one's keyframe lead)
    from ``src``'s first video stream into ONE new file ``dst``, back to back, timestamps
    continuous from 0. Per segment: {from_timestamp (its frame t0 in dst), frames (packets
    copied), lead (slack frames before t0), tail, bytes}. None where packets are reordered."""
    import av

    with av.open(src) as inp:
        st = inp.streams.video[0]
        tb = st.time_base
        step = int(round(1 / (fps * tb)))  # one frame in stream ticks
        parts = [_segment_packets(inp, st, t0, t1, fps, src) for t0, t1 in segments]
        if any(p.dts is not None and p.dts != p.pts for pk, _ in parts for p in pk):
            return None
        dst.parent.mkdir(parents=True, exist_ok=True)
        out_info, offset = [], 0
        with av.open(str(dst), "w", format="mp4") as out:
            os_ = out.add_stream_from_template(st, opaque=True)  # codec parameters only: a remux
            os_.time_base = tb
            for (pkts, kept), (t0, t1) in zip(parts, segments):
                shift = pkts[0].pts - offset
                lead = sum(1 for p in pkts if p.pts < kept)
                nbytes, last = 0, offset
                for p in pkts:
                    p.pts -= shift
                    p.dts -= shift
                    last = max(last, p.pts)
                    p.stream = os_
                    nbytes += p.size
                    out.mux(p)
                out_info.append({"from_timestamp": float(Fraction(kept - shift) * tb), "frames": len(pkts),
                                 "lead": lead, "tail": len(pkts) - lead - int(round((t1 - t0) * fps)),
                                 "bytes": nbytes})
                offset = last + step
        return out_info


def compact_dataset(root: str | os.PathLike) -> dict:
    """Rewrite the output dataset at ``root`` (its videos hard-linked source files) so each
    episode's frames live in a file of their own copied from the source. Returns the report block."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    fps = float(info["fps"])
    chunks_size = int(info.get("chunks_size", 1000))
    keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    ep_files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    rep = {"videos": {}, "bytes_before": 0, "bytes_after": 0, "bytes_reencoded": 0, "slack_frames": 0,
           "frames_kept": 0, "not_compacted": []}
    old_files: set[Path] = set()
    new_root = root / ".compact"
    for f in ep_files:
        t = pq.read_table(f)
        eps = t.to_pylist()
        for k in keys:
            chunk = np.asarray(t.column(f"videos/{k}/chunk_index").to_numpy(), np.int64)
            fidx = np.asarray(t.column(f"videos/{k}/file_index").to_numpy(), np.int64)
            frm = t.column(f"videos/{k}/from_timestamp").to_numpy().astype(np.float64)
            to = t.column(f"videos/{k}/to_timestamp").to_numpy().astype(np.float64)
            n_ch, n_fi, n_frm, n_to = chunk.copy(), fidx.copy(), frm.copy(), to.copy()
            kr = rep["videos"].setdefault(k, {"files": 0, "slack_frames": 0, "lead_max": 0})
            # one new file per source file: its kept segments back to back (one container header each)
            fid = chunk * chunks_size + fidx
            for j, u in enumerate(dict.fromkeys(fid.tolist())):
                sel = np.flatnonzero(fid == u)
                src = root / VIDEO_PATH.format(video_key=k, chunk_index=int(chunk[sel[0]]),
                                               file_index=int(fidx[sel[0]]))
                c, fi = divmod(kr["files"], chunks_size)
                rel = VIDEO_PATH.format(video_key=k, chunk_index=c, file_index=fi)
                res = remux_segments(str(src), [(float(frm[i]), float(to[i])) for i in sel], new_root / rel, fps)
                if res is None:
                    rep["not_compacted"].append(f"{k} {src.name}: reordered packets (B-frames)")
                    continue
                old_files.add(src)
                kr["files"] += 1
                for i, r in zip(sel, res):
                    n_ch[i], n_fi[i] = c, fi
                    n_frm[i] = r["from_timestamp"]
                    n_to[i] = r["from_timestamp"] + (to[i] - frm[i])
                    slack = r["lead"] + max(r["tail"], 0)
                    kr["slack_frames"] += slack
                    kr["lead_max"] = max(kr["lead_max"], r["lead"])
                    rep["slack_frames"] += slack
                    rep["frames_kept"] += int(eps[i]["length"])
            for name, arr in (("chunk_index", n_ch), ("file_index", n_fi), ("from_timestamp", n_frm),
                              ("to_timestamp", n_to)):
                col = f"videos/{k}/{name}"
                t = t.set_column(t.column_names.index(col), col, pa.array(arr, t.schema.field(col).type))
        pq.write_table(t, f, compression="snappy", use_dictionary=False)
    if rep["not_compacted"]:
        raise CompactError("; ".join(rep["not_compacted"][:5]))
    for p in (root / "videos").rglob("*.mp4"):
        rep["bytes_before"] += p.stat().st_size
    for p in old_files:
        os.unlink(p)  # the hard links to source files (the sources are untouched)
    for dirpath, dirs, files in os.walk(root / "videos", topdown=False):
        if not os.listdir(dirpath):
            os.rmdir(dirpath)
    for p in sorted(new_root.rglob("*.mp4")):
        d = root / p.relative_to(new_root)
        d.parent.mkdir(parents=True, exist_ok=True)
        os.replace(p, d)
        rep["bytes_after"] += d.stat().st_size
    for dirpath, dirs, files in os.walk(new_root, topdown=False):
        os.rmdir(dirpath)
    rep["slack_fraction"] = rep["slack_frames"] / max(rep["frames_kept"], 1)
    return rep


def restamp_sidecars(root: str | os.PathLike) -> None:
    """Rewrite each sidecar with the identity of the dataset as it is now (after compaction)."""
    root = Path(root)
    ident = sidecars.identity(root)
    for name in sidecars.ALL:
        p = root / name
        if not p.is_file():
            continue
        t = pq.read_table(p)
        md = dict(t.schema.metadata or {})
        old = json.loads(md.get(sidecars.IDENTITY_KEY, b"{}"))
        md[sidecars.IDENTITY_KEY] = json.dumps({**old, **ident, "rows": t.num_rows}, sort_keys=True).encode()
        tmp = p.with_name(p.name + ".tmp")
        pq.write_table(t.replace_schema_metadata(md), tmp)
        os.replace(tmp, p)  # a new file: a hard link shared with another name is not written through
