"""Value sources and curation variants for the policy-improvement experiment.

Value sources (per-frame V in [0, 1] for every frame of the suboptimal dataset, keyed by
the dataset's global ``index``):

* ``oracle_values(root)`` -- the Suboptimal-Value-Bench ground-truth curve built from the
  recorder's annotations (piecewise linear through (0,0), (m,v_m), (n,v_n), (T-1,1)).
  A **stand-in** to develop and test the pipeline: every result computed with it must be
  labelled "oracle progress, not WVM".
* ``wvm_values(...)`` -- ``curate ingest`` + ``curate train`` on an expert set,
  ``curate ingest`` + ``curate score`` on the suboptimal set (recipes written by
  ``wvm_recipe``), read ``quality/values.parquet``.

Curation (``curate_variant``): ``vanilla`` (the source dataset, no sidecar), ``binary``
(keep Δ ≥ 0), ``top`` (keep the top 70 % of chunks by Δ, one κ over the training set) and
``awr`` (all frames, w = min(exp(τΔ), δ)).  When ``curate filter`` exists it is called;
the default path is the real one: ``curate ingest`` (catalog) -> the per-frame values written
as ``quality/{values,chunks,episodes}.parquet`` in ``curate score``'s schema (for the
oracle stand-in; ``curate score`` writes them itself for the WVM) -> ``curate filter``,
which writes a LeRobot v3.0 dataset (kept runs as episodes for binary/top, the whole
source for awr) with ``sample_weights.parquet`` (index, weight) and ``wvm_progress.parquet``
keyed by the output dataset's global ``index``.  ``standin_filter`` is a fallback that
writes the same layout without the curate CLI (``--filter standin``).  The trainer only
ever sees the output directory.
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


WVM_VAE = Path(__file__).resolve().parents[2] / "curate/assets/demo_model/vae-small-synth.safetensors"


def wvm_quality_dir(workdir: str | Path) -> Path:
    """Where :func:`wvm_values` leaves ``curate score``'s tables of the suboptimal set."""
    return Path(workdir) / "sub" / "quality"


def wvm_recipe(path: Path, output: Path, name: str, root: Path, *, vae_path: str | Path, steps: int,
               seed: int = 0) -> Path:
    """A curate recipe for one robosuite dataset: 10 fps, 64 px agentview, H = 10 chunks, the
    demo's small WVM (wvm-tiny, vae-small, text-tiny, λ = 0, p = 0.5) trained for ``steps``."""
    import yaml

    r = {"output": str(output), "seed": seed, "resolution": [64, 64],
         "sources": [{"name": name, "format": "lerobot", "path": str(Path(root).resolve()), "fps": 10,
                      "camera": "observation.images.agentview", "embodiment": "panda", "action_chunk": H,
                      "holdout": {"rule": "none"}}],
         "ingest": {"episodes_per_shard": 16},
         "encode": {"window_stride": 2, "rewind_ratio": 0.5, "plateau_ratio": 0.1, "shard_max_samples": 500},
         "model": {"preset": "wvm-tiny", "vae": "vae-small", "vae_path": str(vae_path), "text": "text-tiny",
                   "lam": 0.0, "prefix_p": 0.5},
         "train": {"steps": int(steps), "batch_size": 32, "lr": 2e-3, "warmup_steps": 200,
                   "checkpoint_every": 2000, "threads": 1},
         "score": {"samples": 4}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(r, sort_keys=False))
    return path


def wvm_values(task: str, sub_root: str | Path, expert_root: str | Path, workdir: str | Path, *,
               vae_path: str | Path = WVM_VAE, steps: int = 8000, checkpoint: str | Path | None = None,
               log=None) -> tuple[np.ndarray, Path]:
    """The WVM value source, through the curate CLI: ``curate ingest`` (catalog, frames,
    value windows) + ``curate train`` on the expert set, then ``curate ingest --no-encode`` +
    ``curate score`` on the suboptimal set. Returns (values aligned with read_frames(sub_root),
    quality dir for ``curate filter``). Every step resumes: a rerun skips finished work."""
    workdir = Path(workdir)
    tr = wvm_recipe(workdir / "expert.yaml", workdir / "expert", f"{task}_expert", Path(expert_root),
                    vae_path=vae_path, steps=steps)
    sc = wvm_recipe(workdir / "sub.yaml", workdir / "sub", f"{task}_suboptimal", Path(sub_root),
                    vae_path=vae_path, steps=steps)
    if checkpoint is None:
        curate_cli("--num-cpus", "2", "ingest", str(tr), log=log)
        if not (workdir / "expert" / "train" / "final" / "model.safetensors").exists():
            curate_cli("train", str(tr), log=log)
        checkpoint = workdir / "expert" / "train" / "final"
    curate_cli("--num-cpus", "2", "ingest", str(sc), "--no-encode", log=log)
    curate_cli("--num-cpus", "2", "score", str(sc), "--checkpoint", str(checkpoint), log=log)
    q = wvm_quality_dir(workdir)
    vals = pq.read_table(q / "values.parquet", columns=["source_index", "value"]).to_pydict()
    by_index = dict(zip(vals["source_index"], vals["value"]))
    fr = read_frames(sub_root)
    return np.array([by_index[int(i)] for i in fr["index"]], np.float64), q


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
    """Write what ``curate filter`` is specified to write (docs/architecture.md, "On-disk contracts":
    filter outputs and sidecars), for one variant.

    binary / top: kept runs (consecutive frames with w = 1) become episodes; awr: every
    frame is kept and weighted.  Sidecars keyed by the output dataset's global index."""
    from curate.lerobot.writer import LeRobotV3Writer, VideoRef

    src, out = Path(src), Path(out)
    info = json.loads((src / "meta/info.json").read_text())
    fr = read_frames(src)
    eps = {e["episode_index"]: e for e in read_episodes_meta(src)}
    # Δ rounded to float32 as chunks.parquet stores it, so ties at κ break as in curate filter
    deltas = frame_deltas(src, values, h).astype(np.float32).astype(np.float64)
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
                   out / "wvm_progress.parquet")
    pq.write_table(pa.table({"index": cat(weight_rows, "index").astype(np.int64),
                             "weight": cat(weight_rows, "weight").astype(np.float32)}), out / "sample_weights.parquet")
    summary = {"variant": variant, "src_frames": int(len(values)), "kept_frames": int(kept_frames),
               "episodes": runs, "mean_weight": float(w.mean()), "filter": "stand-in (benchmarks/policy/curation.py)",
               **params}
    (out / "curation.json").write_text(json.dumps(summary, indent=1))
    return summary


CURATE = None  # argv prefix of the curate CLI; set by the benchmark (e.g. [python, -m, curate.cli])


def curate_cli(*args: str, log=None) -> None:
    cmd = [*(CURATE or ["curate"]), *args]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if log:
        log(f"$ {' '.join(cmd)}\n{(r.stderr or '').strip()[-800:]}")
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")


def ingest(src: str | Path, workdir: str | Path, log=None) -> Path:
    """``curate ingest`` of the suboptimal dataset: the catalog ``curate filter`` needs."""
    workdir = Path(workdir)
    cat = workdir / "ingest" / "episodes.parquet"
    if not cat.exists():
        curate_cli("ingest", "--source", f"lerobot:{Path(src).resolve()}", "--out", str(workdir.resolve()),
                   "--num-cpus", "1", log=log)
    return cat


def write_quality(src: str | Path, values: np.ndarray, workdir: str | Path, value_label: str,
                  h: int = H) -> Path:
    """Per-frame ``values`` (aligned with read_frames(src)) as ``workdir/quality/`` tables in
    ``curate score``'s schema (values, chunks with Δ over chunk length h, episodes), keyed by
    the catalog's episode keys.  Used for the oracle stand-in only; a real run uses the
    tables ``curate score`` writes."""
    workdir = Path(workdir)
    cat = pq.read_table(workdir / "ingest" / "episodes.parquet").to_pylist()
    key_of = {int(r["episode_index"]): r for r in cat}
    fr = read_frames(src)
    d = frame_deltas(src, values, h)
    ds = cat[0]["dataset"]
    ekey = np.array([key_of[int(e)]["episode_key"] for e in fr["episode_index"]], object)
    q = workdir / "quality"
    q.mkdir(parents=True, exist_ok=True)
    fps = float(cat[0]["source_fps"])
    base = {"dataset": pa.array([ds] * len(d), pa.string()), "episode_key": pa.array(ekey.tolist(), pa.string()),
            "episode_index": pa.array(fr["episode_index"], pa.int64()),
            "frame_index": pa.array(fr["frame_index"], pa.int64()),
            "source_index": pa.array(fr["index"], pa.int64())}
    md = {b"curate.provenance": json.dumps({"model": value_label, "stand_in": True}).encode()}
    pq.write_table(pa.table({**base, "timestamp": pa.array(fr["frame_index"] / fps, pa.float64()),
                             "value": pa.array(values, pa.float32()),
                             "value_std": pa.array(np.zeros(len(d)), pa.float32())}).replace_schema_metadata(md),
                   q / "values.parquet")
    pq.write_table(pa.table({**base, "chunk": pa.array(np.full(len(d), h), pa.int64()),
                             "delta": pa.array(d, pa.float32())}).replace_schema_metadata(md), q / "chunks.parquet")
    rows = []
    for e in sorted(key_of):
        v = values[fr["episode_index"] == e]
        rows.append({"dataset": ds, "episode_key": key_of[e]["episode_key"], "episode_index": e,
                     "n_frames": len(v), "n_source_frames": len(v), "fps": fps, "source_fps": fps,
                     "final_value": float(v[-1]), "max_value": float(v.max()), "mean_value": float(v.mean()),
                     "quality": float(v[-1])})
    pq.write_table(pa.Table.from_pylist(rows), q / "episodes.parquet")
    (q / "_manifest.json").write_text(json.dumps({"stage": "score", "status": "done", "stand_in": value_label,
                                                  "inputs": {"catalog": str((workdir / "ingest").resolve())}}))
    return q


def run_filter(quality: str | Path, out: str | Path, variant: str, log=None) -> Path:
    """``curate filter`` for one variant; returns the filtered dataset's directory."""
    flag = {"binary": ["--binary"], "top": ["--top", str(TOP)],
            "awr": ["--awr", "--tau", str(TAU), "--clip", str(CLIP)]}[variant]
    out = Path(out)
    curate_cli("filter", str(quality), *flag, "--out", str(out), "--overwrite", log=log)
    dirs = [p for p in out.iterdir() if (p / "meta/info.json").exists()]
    if len(dirs) != 1:
        raise RuntimeError(f"expected one filtered dataset under {out}, found {dirs}")
    return dirs[0]


def curate_variant(src: str | Path, out: str | Path, values: np.ndarray, variant: str,
                   quality: str | Path | None = None, log=None) -> dict:
    """The training directory of one variant. ``vanilla`` is the source itself; with a
    ``quality`` dir the real ``curate filter`` runs on it, otherwise the stand-in filter."""
    if variant == "vanilla":
        return {"variant": "vanilla", "path": str(src), "kept_frames": int(len(values)), "filter": "none"}
    if quality is not None:
        d = run_filter(quality, out, variant, log=log)
        rep = json.loads((Path(out) / "filter_report.json").read_text())
        kept = len(read_frames(d)["index"])
        return {"variant": variant, "path": str(d), "kept_frames": kept, "src_frames": int(len(values)),
                "filter": "curate filter", "kappa": rep.get("kappa"), "mode": rep.get("mode")}
    s = standin_filter(src, out, values, variant)
    s["path"] = str(out)
    return s
