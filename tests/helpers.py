"""Test helpers shared by every suite: ingest output built directly from arrays.

``make_ingested`` writes exactly what ``curate ingest`` writes (catalog + frame store) for
episodes given as uint8 frame arrays, so encode/train/score/filter tests need not decode
videos. Real-layout source datasets live in ``tests.fixtures``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from curate import atomic
from curate.framestore import JpegAccumulator, ShardWriter
from curate.stages.ingest import CATALOG_COLUMNS, task_key


def make_ingested(ingest_dir: str | Path, episodes: list[dict], dataset: str = "synth", fps: float = 2.0,
                  quality: int = 95, per_shard: int = 8) -> Path:
    """episodes: dicts with ``frames`` [T,H,W,3] uint8, ``task`` and optional ``episode_index``,
    ``source_fps``, ``n_source_frames``, ``episode_key``. Returns the ingest folder."""
    out = Path(ingest_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    rows = []
    for s in range(0, len(episodes), per_shard):
        shard = f"{dataset}-{s // per_shard:05d}.tar"
        with atomic.atomic_path(out / "frames" / shard) as tmp, ShardWriter(tmp) as w:
            for i, ep in enumerate(episodes[s:s + per_shard], start=s):
                frames = np.asarray(ep["frames"], np.uint8)
                T, H, W, _ = frames.shape
                key = ep.get("episode_key", f"{dataset}_{i:06d}")
                src_fps = float(ep.get("source_fps", fps))
                step = src_fps / fps
                acc = JpegAccumulator(quality)
                for j, fr in enumerate(frames):
                    acc.add(fr, int(round(j * step)), j / fps)
                meta = {"episode_key": key, "dataset": dataset, "task_key": task_key(ep["task"]), "fps": fps,
                        "n_frames": T, "width": W, "height": H, "source_index": acc.source_index,
                        "timestamp": acc.timestamp}
                w.add(key, {"json": json.dumps(meta, sort_keys=True).encode(),
                            "frames.safetensors": acc.safetensors_bytes()})
                n_src = int(ep.get("n_source_frames", round(T * step)))
                rows.append({c: None for c in CATALOG_COLUMNS} | {
                    "episode_key": key, "dataset": dataset, "format": "lerobot", "source_id": str(i),
                    "episode_index": int(ep.get("episode_index", i)), "task": ep["task"],
                    "task_key": task_key(ep["task"]), "source_fps": src_fps, "n_source_frames": n_src,
                    "fps": fps, "n_frames": T, "width": W, "height": H, "pool": ep.get("pool", "train"),
                    "labels": json.dumps(ep.get("labels", {})), "action_chunk": int(ep.get("action_chunk", 10)),
                    "status": "ok", "frames_shard": shard, "from_timestamp": 0.0})
    table = pa.table({c: pa.array([r[c] for r in rows], type=pa.type_for_alias(t)) for c, t in CATALOG_COLUMNS.items()})
    atomic.write_parquet(out / "episodes.parquet", table)
    return out
