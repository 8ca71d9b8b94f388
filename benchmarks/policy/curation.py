"""Value sources and curation variants for the policy-improvement experiment.

Value sources (per-frame V in [0, 1] for every frame of the suboptimal dataset, keyed by
the dataset's global ``index``):

* ``oracle_values(root)`` -- the Suboptimal-Value-Bench ground-truth curve built from the
  recorder's annotations (piecewise linear through (0,0), (m,v_m), (n,v_n), (T-1,1)).
  A **stand-in** to develop and test the pipeline: every result computed with it must be
  labelled "oracle progress, not WVM".
* ``wvm_values(...)`` -- ``curate train`` on the expert set, ``curate score`` on the
  suboptimal set, read ``quality/values.parquet``.  One function call; it raises
  ``CurateCommandMissing`` while those commands do not exist on this branch.

Curation (``curate_variant``): ``vanilla`` (the source dataset, no sidecar), ``binary``
(keep Δ ≥ 0), ``top`` (keep the top 70 % of chunks by Δ, one κ over the training set) and
``awr`` (all frames, w = min(exp(τΔ), δ)).  When ``curate filter`` exists it is called;
otherwise ``standin_filter`` writes the layout DESIGN.md §8 specifies for it: a LeRobot
v3.0 dataset whose episodes are the kept runs (video entries point into the source video
files, no re-encode) plus ``progress.parquet`` (index, episode_index, frame_index,
progress_dense) and ``weights.parquet`` (index, weight) keyed by the *output* dataset's
global ``index``.  The trainer only ever sees the output directory.
"""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from curate.value.advantage import awr_weights, chunk_delta, filter_weights, top_fraction_threshold

VARIANTS = ("vanilla", "binary", "top", "awr")
H, TAU, CLIP, TOP = 10, 10.0, 2.0, 0.7   # RoboSuite settings, paper Appendix E


class CurateCommandMissing(RuntimeError):
    pass


# --------------------------------------------------------------------------- dataset io
def read_frames(root: str | Path) -> dict[str, np.ndarray]:
    """All rows of a LeRobot v3.0 dataset's data files, sorted by global ``index``."""
    files = sorted(Path(root).glob("data/chunk-*/file-*.parquet"))
    t = pa.concat_tables([pq.read_table(f) for f in files])
    out = {}
    for c in t.column_names:
        col = t.column(c).combine_chunks()
        if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
            out[c] = np.asarray(col.flatten().to_numpy(zero_copy_only=False)).reshape(len(col), -1)
        else:
            out[c] = col.to_numpy(zero_copy_only=False)
    order = np.argsort(out["index"], kind="stable")
    return {k: v[order] for k, v in out.items()}


def read_episodes_meta(root: str | Path) -> list[dict]:
    files = sorted(Path(root).glob("meta/episodes/chunk-*/file-*.parquet"))
    rows = []
    for f in files:
        rows += pq.read_table(f).to_pylist()
    return sorted(rows, key=lambda r: r["episode_index"])


# --------------------------------------------------------------------------- values
def oracle_values(root: str | Path) -> np.ndarray:
    """Stand-in value source: the annotation ground truth per frame, aligned with read_frames order."""
    from curate.value.labels import gt_curve

    from .recorder import read_annotations

    anns = {a["episode_index"]: a for a in read_annotations(root)}
    fr = read_frames(root)
    v = np.zeros(len(fr["index"]), np.float64)
    for e in np.unique(fr["episode_index"]):
        a = anns[int(e)]
        sel = np.nonzero(fr["episode_index"] == e)[0]
        curve = gt_curve(a["type"], a["m"], a["n"], a["T"])
        v[sel] = curve[fr["frame_index"][sel]]
    return v


def _have_command(name: str) -> bool:
    try:
        r = subprocess.run(["curate", name, "--help"], capture_output=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def wvm_values(sub_root: str | Path, expert_root: str | Path, workdir: str | Path,
               train_args: list[str] | None = None, score_args: list[str] | None = None) -> np.ndarray:
    """Train a small WVM on the expert set with ``curate train`` and score the suboptimal
    set with ``curate score``; returns per-frame values aligned with read_frames(sub_root).

    Command lines follow DESIGN.md §1 (``curate train`` / ``curate score DATA --out``);
    adjust ``train_args`` / ``score_args`` once the encode/score branches settle them."""
    for cmd in ("train", "score"):
        if not _have_command(cmd):
            raise CurateCommandMissing(f"`curate {cmd}` is not available on this branch yet")
    workdir = Path(workdir)
    ckpt = workdir / "wvm"
    subprocess.run(["curate", "train", "--source", f"lerobot:{expert_root}", "--out", str(ckpt),
                    *(train_args or [])], check=True)
    q = workdir / "quality"
    subprocess.run(["curate", "score", "--source", f"lerobot:{sub_root}", "--checkpoint", str(ckpt),
                    "--out", str(q), *(score_args or [])], check=True)
    vals = pq.read_table(q / "values.parquet").to_pydict()
    by_index = dict(zip(vals["index"], vals["value"]))
    fr = read_frames(sub_root)
    return np.array([by_index[int(i)] for i in fr["index"]], np.float64)


# --------------------------------------------------------------------------- weights
def frame_deltas(root: str | Path, values: np.ndarray, h: int = H) -> np.ndarray:
    fr = read_frames(root)
    d = np.zeros(len(values), np.float64)
    for e in np.unique(fr["episode_index"]):
        sel = np.nonzero(fr["episode_index"] == e)[0]
        sel = sel[np.argsort(fr["frame_index"][sel])]
        d[sel] = chunk_delta(values[sel], h)
    return d


def variant_weights(variant: str, deltas: np.ndarray, top: float = TOP, tau: float = TAU,
                    clip: float = CLIP) -> tuple[np.ndarray, dict]:
    if variant == "vanilla":
        return np.ones(len(deltas), np.float32), {}
    if variant == "binary":
        return filter_weights(deltas, 0.0), {"kappa": 0.0}
    if variant == "top":
        k = top_fraction_threshold(deltas, top)
        return filter_weights(deltas, k), {"kappa": k, "keep": top}
    if variant == "awr":
        return awr_weights(deltas, tau, clip), {"tau": tau, "clip": clip}
    raise ValueError(variant)


# --------------------------------------------------------------------------- stand-in filter
def standin_filter(src: str | Path, out: str | Path, values: np.ndarray, variant: str,
                   h: int = H, top: float = TOP, tau: float = TAU, clip: float = CLIP) -> dict:
    """Write what ``curate filter`` is specified to write (DESIGN.md §8), for one variant.

    binary / top: kept runs (consecutive frames with w = 1) become episodes; awr: every
    frame is kept and weighted.  Sidecars keyed by the output dataset's global index."""
    from curate.lerobot.writer import LeRobotV3Writer, VideoRef

    src, out = Path(src), Path(out)
    info = json.loads((src / "meta/info.json").read_text())
    fr = read_frames(src)
    eps = {e["episode_index"]: e for e in read_episodes_meta(src)}
    deltas = frame_deltas(src, values, h)
    w, params = variant_weights(variant, deltas, top, tau, clip)
    vkeys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    user = {k: {"dtype": f["dtype"], "shape": f["shape"], "names": f.get("names")}
            for k, f in info["features"].items()
            if f["dtype"] != "video" and k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")}
    writer = LeRobotV3Writer(out, fps=info["fps"], features=user,
                             video_keys={k: tuple(info["features"][k]["shape"][:2]) for k in vkeys},
                             robot_type=info.get("robot_type"), overwrite=True)
    fps = float(info["fps"])
    prog_rows, weight_rows, gidx, kept_frames, runs = [], [], 0, 0, 0
    for e in sorted(eps):
        sel = np.nonzero(fr["episode_index"] == e)[0]
        sel = sel[np.argsort(fr["frame_index"][sel])]
        keep = np.ones(len(sel), bool) if variant in ("awr", "vanilla") else w[sel] > 0
        # runs of kept frames
        edges = np.flatnonzero(np.diff(np.concatenate([[0], keep.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            rows = sel[a:b]
            ep = eps[e]
            videos = {}
            for k in vkeys:
                base = ep[f"videos/{k}/from_timestamp"]
                vpath = src / info["video_path"].format(video_key=k, chunk_index=ep[f"videos/{k}/chunk_index"],
                                                        file_index=ep[f"videos/{k}/file_index"])
                videos[k] = VideoRef(vpath, base + a / fps, base + b / fps)
            writer.add_episode(task=ep["tasks"][0], data={k: fr[k][rows] for k in user}, videos=videos)
            n = len(rows)
            idx = np.arange(gidx, gidx + n)
            prog_rows.append({"index": idx, "episode_index": np.full(n, runs), "frame_index": np.arange(n),
                              "progress_dense": values[rows].astype(np.float32)})
            weight_rows.append({"index": idx, "weight": w[rows].astype(np.float32)})
            gidx += n
            kept_frames += n
            runs += 1
    writer.finalize()
    cat = lambda rows, k: np.concatenate([r[k] for r in rows]) if rows else np.zeros(0)
    pq.write_table(pa.table({k: cat(prog_rows, k) for k in ("index", "episode_index", "frame_index", "progress_dense")}),
                   out / "progress.parquet")
    pq.write_table(pa.table({"index": cat(weight_rows, "index").astype(np.int64),
                             "weight": cat(weight_rows, "weight").astype(np.float32)}), out / "weights.parquet")
    summary = {"variant": variant, "src_frames": int(len(values)), "kept_frames": int(kept_frames),
               "episodes": runs, "mean_weight": float(w.mean()), "filter": "stand-in (benchmarks/policy/curation.py)",
               **params}
    (out / "curation.json").write_text(json.dumps(summary, indent=1))
    return summary


def curate_variant(src: str | Path, out: str | Path, values: np.ndarray, variant: str,
                   use_cli: bool | None = None, quality: str | Path | None = None) -> dict:
    """Produce the training directory of one variant. ``vanilla`` is the source itself.
    With ``use_cli`` (default: when `curate filter` exists and a quality dir is given) the
    real ``curate filter`` runs on the score stage's output."""
    if variant == "vanilla":
        return {"variant": "vanilla", "path": str(src), "kept_frames": int(len(values)), "filter": "none"}
    if use_cli is None:
        use_cli = quality is not None and _have_command("filter")
    if use_cli:
        flag = {"binary": ["--binary"], "top": ["--top", str(TOP)], "awr": ["--awr"]}[variant]
        if Path(out).exists():
            shutil.rmtree(out)
        subprocess.run(["curate", "filter", str(quality), *flag, "--out", str(out)], check=True)
        return {"variant": variant, "path": str(out), "filter": "curate filter"}
    s = standin_filter(src, out, values, variant)
    s["path"] = str(out)
    return s
