"""``curate ingest``: catalog every episode of every source and store resampled frames.

Output folder (``<output>/ingest``):

* ``episodes.parquet`` — the catalog, one row per listed episode (``schemas/catalog.schema.json``);
* ``frames/<unit>.tar`` — the frame store (:mod:`curate.framestore`);
* ``errors.parquet``, ``_manifest.json``, ``_ledger/`` — see :mod:`curate.stage`.

Work units are fixed groups of ``ingest.episodes_per_shard`` episodes of one dataset in
listing order, so a rerun assigns the same units and the same shard names.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from .. import atomic
from ..framestore import JpegAccumulator, ShardWriter
from ..recipe import setting
from ..paths import safe_join
from ..requires import need
from ..sources import get_reader, source_requires
from ..sources.base import ListingError, SourceConfig
from ..sources.errors import BadMetadata, NonFiniteFeature, SourceError
from ..sources.finite import non_finite_by_episode, non_finite_frames, non_finite_message
from ..splits import holdout_mask
from ..stage import ErrorRow, Plan, Stage, StageError, Unit, UnitResult, Worker
from ..storage import is_remote, join, readable
from ..video import set_decoder_threads

CATALOG_COLUMNS: dict[str, str] = {
    "episode_key": "string", "dataset": "string", "format": "string", "embodiment": "string",
    "source_id": "string", "episode_index": "int64", "task": "string", "task_key": "string",
    "source_fps": "float64", "n_source_frames": "int64", "fps": "float64", "n_frames": "int64",
    "camera": "string", "video_path": "string", "from_timestamp": "float64", "to_timestamp": "float64",
    "width": "int64", "height": "int64", "split": "string", "pool": "string",
    "reward": "float64", "success": "bool", "labels": "string", "action_chunk": "int64",
    "status": "string", "error": "string", "frames_shard": "string",
}


def task_key(task: str) -> str:
    """Stable key of an instruction (samples and the text table refer to it)."""
    return hashlib.sha256(task.strip().encode()).hexdigest()[:16]


def source_config(src: dict):
    core = {"name", "format", "path", "fps", "camera", "splits", "embodiment", "action_chunk"}
    options = {k: v for k, v in src.items() if k not in core}
    return SourceConfig(name=src["name"], format=src["format"], path=str(src["path"]), fps=float(src["fps"]),
                        camera=src.get("camera"), splits=tuple(src.get("splits") or ("train",)),
                        embodiment=src.get("embodiment"), action_chunk=int(src.get("action_chunk", 10)),
                        options=options)


def _listing_row(ep, src: dict, pool: str) -> dict[str, Any]:
    labels = dict(ep.labels or {})
    reward = labels.get("reward")
    success = labels.get("success")
    return {
        "episode_key": ep.episode_key, "dataset": ep.dataset, "format": ep.format,
        "embodiment": ep.embodiment or src.get("embodiment"), "source_id": ep.source_id,
        "episode_index": ep.episode_index, "task": ep.task, "task_key": task_key(ep.task),
        "source_fps": float(ep.source_fps), "n_source_frames": ep.n_source_frames, "fps": float(src["fps"]),
        "n_frames": None, "camera": ep.camera, "video_path": ep.video_path,
        "from_timestamp": float(ep.from_timestamp),
        "to_timestamp": None if ep.to_timestamp is None else float(ep.to_timestamp),
        "width": ep.width, "height": ep.height, "split": ep.split, "pool": pool,
        "reward": None if reward is None else float(reward),
        "success": None if success is None else bool(success),
        "labels": json.dumps(labels, sort_keys=True, default=str), "action_chunk": int(src["action_chunk"]),
        "status": "pending", "error": None, "frames_shard": None,
    }


def _unique_keys(eps: list) -> tuple[list, list]:
    """(first listing of every episode_key, the repeats): the catalog has one row per key."""
    seen: set[str] = set()
    keep, dups = [], []
    for e in eps:
        (dups if e.episode_key in seen else keep).append(e)
        seen.add(e.episode_key)
    return keep, dups


class IngestStage(Stage):
    name = "ingest"
    # fewer shards than cores: an actor gets the idle cores as decoder threads (decoded
    # frames do not depend on the thread count)
    elastic_cpus = True
    owned_outputs = ("frames", "episodes.parquet", "errors.parquet")

    def __init__(self, out_dir, recipe: dict):
        super().__init__(out_dir)
        self.recipe = recipe
        self.sources = {s["name"]: s for s in recipe["sources"]}
        self.size = tuple(int(x) for x in recipe["resolution"])
        self.per_shard = int(recipe["ingest"]["episodes_per_shard"])
        self.quality = int(recipe["ingest"]["frame_quality"])
        self._rows: list[dict] = []
        self._unit_of: dict[str, str] = {}

    def config(self) -> dict:
        # role / value_episodes choose what later stages take, not what is ingested
        srcs = [{k: v for k, v in s.items() if k not in ("role", "value_episodes")} for s in self.recipe["sources"]]
        return {"sources": srcs, "resolution": list(self.size),
                "ingest": self.recipe["ingest"]}

    def guarded_paths(self) -> list:
        return source_roots(self.recipe)

    def plan(self) -> Plan:
        units: list[Unit] = []
        errors: list[ErrorRow] = []
        self._rows = []
        for name, src in self.sources.items():
            cfg = source_config(src)
            try:
                reader = get_reader(cfg)
                listed = list(reader.list_episodes())
            except Exception as exc:  # a source that cannot be opened at all
                errors.append(ErrorRow.from_exception(name, self.name, exc))
                continue
            eps = [e for e in listed if not isinstance(e, ListingError)]
            for e in listed:
                if isinstance(e, ListingError):
                    errors.append(ErrorRow(e.unit_id, self.name, e.error_class, e.message))
            eps, dups = _unique_keys(eps)
            errors += [ErrorRow(f"{name}:{e.source_id}", self.name, "DuplicateEpisode",
                                f"{src['path']}: episode {e.source_id} is listed twice; the repeat is ignored",
                                item=e.episode_key) for e in dups]
            if src.get("max_episodes"):
                eps = eps[: int(src["max_episodes"])]
            if not eps and not any(isinstance(e, ListingError) for e in listed):
                errors.append(ErrorRow(name, self.name, "EmptySource", f"{src['path']}: no episodes found"))
            hold = src["holdout"]
            durations = [None if e.n_source_frames is None else e.n_source_frames / e.source_fps for e in eps]
            mask = holdout_mask([e.episode_key for e in eps], [e.task for e in eps], durations,
                                hold["rule"], hold["fraction"], hold["seed"])
            for e, m in zip(eps, mask):
                self._rows.append(_listing_row(e, src, "eval" if m else "train"))
            for i in range(0, len(eps), self.per_shard):
                group = eps[i:i + self.per_shard]
                uid = f"{name}-{i // self.per_shard:05d}"
                self._unit_of.update({e.episode_key: uid for e in group})
                units.append(Unit(uid, {"dataset": name, "episodes": group}, weight=len(group)))
        inputs = {n: {"format": s["format"], "path": str(s["path"])} for n, s in self.sources.items()}
        return Plan(units, errors, inputs)

    def make_worker(self) -> Worker:
        return IngestWorker(self)

    def finalize(self, results: list[UnitResult], errors: list[ErrorRow]) -> dict:
        import pyarrow as pa

        by_key = {rec["episode_key"]: rec for r in results for rec in r.records}
        failed_items = {e.item: e for e in errors if e.item}
        failed_units = {e.unit_id: e for e in errors if not e.item}
        rows = []
        for row in self._rows:
            row = dict(row)
            rec = by_key.get(row["episode_key"])
            if rec:
                row.update(rec)
            elif row["episode_key"] in failed_items:
                e = failed_items[row["episode_key"]]
                row.update(status="failed", error=f"{e.error_class}: {e.message}")
            else:  # its whole unit failed (worker crash, …) or was not reached (--strict)
                e = failed_units.get(self._unit_of.get(row["episode_key"], ""))
                row.update(status="failed", error=f"{e.error_class}: {e.message}" if e else "not processed")
            rows.append(row)
        table = pa.table({c: pa.array([r[c] for r in rows], type=pa.type_for_alias(t))
                          for c, t in CATALOG_COLUMNS.items()})
        atomic.write_parquet(self.out_dir / "episodes.parquet", table,
                             metadata={"curate.schema": "catalog", "curate.resolution": self.size})
        ok = sum(r["status"] == "ok" for r in rows)
        return {"episodes": len(rows), "episodes_ok": ok, "frames": sum(r["n_frames"] or 0 for r in rows)}


class IngestWorker(Worker):
    """Decodes, resamples and stores the frames of one unit's episodes."""

    def __init__(self, stage: IngestStage):
        self.stage = stage
        self.readers: dict[str, Any] = {}
        # decoder threads = the cores this actor owns (FFmpeg's default, one per core of the
        # machine, oversubscribes N actors on N cores)
        set_decoder_threads(max(1, int(stage.actor_cpus or stage.cpus_per_worker or 1)))

    def _reader(self, dataset: str):
        if dataset not in self.readers:
            self.readers[dataset] = get_reader(source_config(self.stage.sources[dataset]))
        return self.readers[dataset]

    def run(self, unit: Unit) -> UnitResult:
        st = self.stage
        dataset = unit.payload["dataset"]
        src = st.sources[dataset]
        reader = self._reader(dataset)
        shard = f"{unit.id}.tar"
        result = UnitResult(unit.id, ok=True, outputs=[f"frames/{shard}"])
        (st.out_dir / "frames").mkdir(parents=True, exist_ok=True)
        with atomic.atomic_path(st.out_dir / "frames" / shard) as tmp:
            with ShardWriter(tmp) as writer:
                for ep in unit.payload["episodes"]:
                    key = ep.episode_key
                    try:
                        flagged = self._check_finite(reader, ep, src)
                        acc = JpegAccumulator(st.quality)
                        for fr in reader.frames(ep, float(src["fps"]), st.size):
                            acc.add(fr.image, fr.source_index, fr.timestamp)
                        if len(acc) == 0:
                            raise ValueError(f"{ep.video_path}: no frames decoded")
                    except Exception as exc:
                        result.errors.append(ErrorRow.from_exception(unit.id, st.name, exc, item=key))
                        result.items_failed += 1
                        self.report(1)
                        continue
                    meta = {"episode_key": key, "dataset": dataset, "task_key": task_key(ep.task),
                            "fps": float(src["fps"]), "n_frames": len(acc), "width": st.size[0],
                            "height": st.size[1], "source_index": acc.source_index,
                            "timestamp": acc.timestamp}
                    writer.add(key, {"json": json.dumps(meta, sort_keys=True).encode(),
                                     "frames.safetensors": acc.safetensors_bytes()})
                    result.items_ok += 1
                    rec = {"episode_key": key, "n_frames": len(acc), "status": "ok", "error": None,
                           "frames_shard": shard}
                    if flagged:  # ingest.non_finite: keep — kept, and flagged in the catalog labels
                        rec["labels"] = json.dumps({**dict(ep.labels or {}), "non_finite": flagged},
                                                   sort_keys=True, default=str)
                    result.records.append(rec)
                    self.report(1)
        return result

    def _non_finite(self, reader, ep) -> dict[str, list[int]]:
        """{column: frames} of NaN / inf in the episode's float features. A LeRobot data file
        (v3.0: many episodes) is scanned once per worker, its float columns only."""
        if getattr(reader, "family", None) != "lerobot" or ep.data_path is None or ep.episode_index is None:
            table = reader.frame_data(ep)
            return non_finite_frames(table) if table is not None else {}
        import pyarrow as pa
        import pyarrow.parquet as pq

        key = (reader.root, ep.data_path)
        if getattr(self, "_nf_key", None) != key:
            p = safe_join(reader.root, ep.data_path)
            if not p.is_file():
                return {}
            try:
                schema = pq.read_schema(p)
                cols = [f.name for f in schema if f.name in ("episode_index", "frame_index")
                        or pa.types.is_floating(f.type) or (pa.types.is_list(f.type) or pa.types.is_fixed_size_list(
                            f.type) or pa.types.is_large_list(f.type))]
                table = pq.read_table(p, columns=cols)
            except (pa.ArrowException, OSError) as exc:
                raise BadMetadata(f"{p}: unreadable parquet ({exc})") from exc
            if "episode_index" not in table.column_names:
                return {}
            self._nf_key, self._nf = key, non_finite_by_episode(table)
        return self._nf.get(int(ep.episode_index), {})

    def _check_finite(self, reader, ep, src: dict) -> dict | None:
        """NaN / inf in the episode's float features: NonFiniteFeature (ingest.non_finite: drop,
        the default) or, with ``keep``, {column: frames} for the catalog labels."""
        import logging

        try:
            bad = self._non_finite(reader, ep)
        except SourceError as exc:  # no per-frame data (a v2.1 episode without parquet, …): nothing to check
            logging.getLogger(__name__).debug("%s: no frame data checked (%s)", ep.episode_key, exc)
            return None
        if not bad:
            return None
        where = str(Path(reader.root) / ep.data_path) if getattr(reader, "root", None) and ep.data_path \
            else str(src["path"])
        msg = non_finite_message(where, ep, bad)
        if setting(self.stage.recipe, "ingest.non_finite") == "keep":
            logging.getLogger(__name__).warning("kept (ingest.non_finite: keep): %s", msg)
            return bad
        raise NonFiniteFeature(msg + " (set ingest.non_finite: keep to keep such episodes, flagged)")


def unreadable_sources(recipe: dict) -> dict[str, str]:
    """Source name -> why its ``path`` cannot be read at all (checked before Ray starts)."""
    import os


    bad = {}
    for s in recipe.get("sources") or []:
        if is_remote(s["path"]):
            why = readable(str(s["path"]))
            if why:
                bad[s["name"]] = why
            continue
        p = Path(str(s["path"]))
        if not p.exists():
            bad[s["name"]] = f"{p}: no such file or directory"
        elif not os.access(p, os.R_OK | (os.X_OK if p.is_dir() else 0)):
            bad[s["name"]] = f"{p}: permission denied"
    return bad


def check_sources(recipe: dict) -> list[str]:
    """Raise :class:`StageError` (one line) when no source can be read; else the warnings
    for the unreadable ones (their errors also land in errors.parquet)."""
    for s in recipe.get("sources") or []:  # a family's optional package (EgoDex: h5py), before Ray starts
        need(*source_requires(str(s.get("format", ""))))
    bad = unreadable_sources(recipe)
    if bad and len(bad) == len(recipe.get("sources") or []):
        raise StageError("no source can be read: " + "; ".join(f"{n}: {why}" for n, why in bad.items()))
    return [f"warning: source {n} cannot be read ({why}); ingesting the others" for n, why in bad.items()]


def source_roots(recipe: dict) -> list[tuple[str, str]]:
    """(what, path) of every source root: no output may be, lie inside or contain one."""
    return [(f"source dataset root of {s['name']!r}", str(s["path"])) for s in recipe.get("sources") or []
            if s.get("path")]


def ingest_out_dir(recipe: dict) -> Path | str:

    return join(recipe["output"], "ingest")
