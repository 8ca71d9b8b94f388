"""``curate score``: a value for every frame of every trajectory → Parquet quality tables.

Inputs: the ingest output (catalog ``episodes.parquet`` + frame store) and a WVM checkpoint
(``save_wvm`` folder) with the VAE and text encoder it was trained with.

Output folder (``<output>/quality``), schemas in ``schemas/quality.schema.json``:

* ``values.parquet``   per source frame: dataset, episode_key, episode_index, frame_index,
  index (LeRobot global frame index, null where the source has none), timestamp, value,
  value_std — values at the scoring fps linearly interpolated (by timestamp) to every
  source frame;
* ``chunks.parquet``   per source frame: Δ = V(min(t+H−1, T−1)) − V(t), H = the dataset's
  action chunk (catalog ``action_chunk``, recipe ``sources[].action_chunk``);
* ``episodes.parquet`` per episode: :func:`curate.value.quality.episode_quality` + provenance
  of the frame grids;
* ``segments.parquet`` detected hesitation/retry segments, start/end in source frames
  (inclusive), the shape of the benchmark annotations;
* ``_parts/<unit>/*.parquet`` the per-unit tables the four are assembled from;
* ``errors.parquet``, ``_manifest.json``, ``_ledger/`` — see :mod:`curate.stage`.

Every table carries provenance in its Parquet schema metadata (``curate.provenance``: model
config, checkpoint hash, recipe hash, score config, code version).

Work units are consecutive groups of catalog episodes of one dataset in catalog order (ids
``<dataset>-<n>``): at most ``score.episodes_per_unit`` each, and at least as many units as
actors can run at once (:func:`curate.stage.split_evenly`), so a dataset smaller than 64
episodes per actor still keeps every core busy (one torch thread per CPU actor: values do
not depend on how many actors ran). The same inputs on the same cluster give the same
units, so a rerun resumes; a unit's
part tables are written atomically before the ledger records it, and the final tables are
rebuilt from the parts of every finished unit in plan order — a killed run resumes with
nothing lost and nothing duplicated. The model is loaded once per Ray actor
(``score.gpus_per_actor`` GPUs each; CPU when 0).
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

from .. import __version__, atomic
from ..errors import FrameStoreError
from ..framestore import decode_frames, iter_samples, sample_meta
from ..models import cnn_value
from ..models.checkpoint import check_wvm, load_wvm
from ..models.cnn_value import CNNScoringEngine
from ..recipe import recipe_hash, section_defaults, setting
from ..textstore import file_sha256  # one file hash for checkpoints, catalogs, encoders
from ..stage import ErrorRow, Plan, Stage, StageError, Unit, UnitResult, Worker, split_evenly
from .score_encoders import _load_text, _load_vae, check_text_spec, check_vae_spec  # noqa: F401
from .score_tables import (COLUMNS, TABLES, _schema, episode_tables, lerobot_from_index,  # noqa: F401
                           segment_to_source, to_source_frames)
from ..storage import is_remote, join, local_copy
from ..value.inference import EpisodeInput, InferenceConfig, ScoringEngine

log = logging.getLogger(__name__)

DEFAULTS = section_defaults("score")  # recipe.schema.json $defs.score: the defaults, written once


def score_config(recipe: dict) -> dict:
    """The recipe's ``score`` section with defaults filled in."""
    s = {**DEFAULTS, **(recipe.get("score") or {})}
    s["segments"] = {**DEFAULTS["segments"], **((recipe.get("score") or {}).get("segments") or {})}
    if s["seed"] is None:
        s["seed"] = int(setting(recipe, "seed"))
    return s


def quality_out_dir(recipe: dict) -> Path | str:

    return join(recipe["output"], "quality")


# ----------------------------------------------------------------------------- the stage
class ScoreStage(Stage):
    name = "score"
    # not elastic: torch's CPU kernels do not give the same bits for 1 and 2 threads, and a
    # resumed run (fewer units left, so fewer actors) must give the tables of one clean run;
    # splitting units already keeps the cores busy (benchmarks/score_cores.py compares both)
    elastic_cpus = False
    owned_outputs = ("_parts",) + tuple(f"{t}.parquet" for t in TABLES) + ("errors.parquet",)
    finalize_reads = ("_parts/",)

    def __init__(self, out_dir, recipe: dict, ingest_dir: str | os.PathLike | None = None):
        super().__init__(out_dir)
        self.recipe = recipe
        self.cfg = score_config(recipe)

        ing = ingest_dir or self.cfg["ingest"] or join(recipe["output"], "ingest")
        # an ingest folder or checkpoint in a bucket: read through local read-only copies (curate.storage)
        self.ingest_uri = str(ing).rstrip("/") if is_remote(ing) else None
        self.ingest_dir = local_copy(ing, include=("episodes.parquet", "_manifest.json")) if self.ingest_uri \
            else Path(ing)
        if not self.cfg["checkpoint"]:
            raise StageError("score: no checkpoint (recipe score.checkpoint or --checkpoint)")
        self.checkpoint_uri = str(self.cfg["checkpoint"]) if is_remote(self.cfg["checkpoint"]) else None
        self.checkpoint = local_copy(self.checkpoint_uri, siblings=("encoders",)) if self.checkpoint_uri \
            else Path(self.cfg["checkpoint"])
        if not (self.checkpoint / "config.json").is_file() or not (self.checkpoint / "model.safetensors").is_file():
            raise StageError(f"score: {self.checkpoint} is not a WVM checkpoint (config.json + model.safetensors)")
        if not (self.ingest_dir / "episodes.parquet").is_file():
            raise StageError(f"score: no catalog at {self.ingest_dir / 'episodes.parquet'} (run curate ingest)")
        self.gpus_per_worker = float(self.cfg["gpus_per_actor"] or 0)
        self.cpus_per_worker = float(self.cfg["cpus_per_actor"] or 1)
        self.max_workers = self.cfg["max_actors"]

        # the no-world-model reference (model.preset cnn-baseline): frames in, no VAE
        self.cnn = cnn_value.is_checkpoint(self.checkpoint)
        if self.cnn:
            self.ck_metadata = cnn_value.check(self.checkpoint)
            self.model_config = json.loads((self.checkpoint / "config.json").read_text())[cnn_value.CONFIG_KEY]
            self.vae_spec = None
        else:
            # every file a worker would load is checked here, once, before any actor starts
            _, self.ck_metadata = check_wvm(self.checkpoint)
            self.model_config = json.loads((self.checkpoint / "config.json").read_text())["wvm_config"]
            self.vae_spec = self.cfg["vae"] or self._bundled(self.ck_metadata.get("vae"), "vae") or "vae-small"
        self.text_spec = (self.cfg["text_encoder"] or self._bundled(self.ck_metadata.get("text_encoder"), "text_encoder")
                          or "text-tiny")
        enc = self.checkpoint.parent / "encoders"  # a recorded encoder folder that is gone is expected here
        if not self.cnn:
            check_vae_spec(self.vae_spec, None if self.cfg["vae"] else enc / "vae")
        check_text_spec(self.text_spec, None if self.cfg["text_encoder"] else enc / "text_encoder")
        # how the encode stage encoded windows (encoding.MODES); scoring must do the same
        self.vae_mode = self.cfg.get("vae_mode") or self.ck_metadata.get("vae_mode") or "window"
        self.checkpoint_hash = file_sha256(self.checkpoint / "model.safetensors")
        self.catalog_hash = file_sha256(self.ingest_dir / "episodes.parquet")

    def _bundled(self, spec, name: str):
        """The checkpoint's encoder spec, pointed at the copy ``curate train`` bundles beside the
        checkpoint (``<train>/encoders/<name>``) rather than at the absolute directory it
        recorded: a checkpoint that was moved or shipped (the demo's) scores with the encoders
        that made its data."""
        if not isinstance(spec, dict):
            return spec
        here = self.checkpoint.parent / "encoders" / name
        return {**spec, "dir": str(here)} if (here / "config.json").is_file() else spec

    def config(self) -> dict:
        skip = {"checkpoint", "ingest", "gpus_per_actor", "cpus_per_actor", "max_actors", "device"}
        if self._exact_default():
            skip.add("batch_size")  # exact mode: the batch size changes speed, never the values
        keep = {k: v for k, v in self.cfg.items() if k not in skip}
        return {"score": keep, "checkpoint_hash": self.checkpoint_hash, "catalog_hash": self.catalog_hash,
                "vae": self.vae_spec, "text_encoder": self.text_spec, "vae_mode": self.vae_mode,
                "code_version": __version__}

    def guarded_paths(self) -> list:
        return [("ingest folder", self.ingest_dir), ("checkpoint folder", self.checkpoint)]

    def _exact_default(self) -> bool:
        ex = self.cfg["exact"]
        return ex is True or (ex is None and not self.gpus_per_worker)

    def provenance(self) -> dict:
        return {"model_config": self.model_config, "checkpoint": str(self.checkpoint),
                "checkpoint_hash": self.checkpoint_hash, "vae": self.vae_spec, "text_encoder": self.text_spec,
                "recipe_hash": recipe_hash(self.recipe), "config_hash": self.config_hash(),
                "score_config": self.config()["score"], "catalog_hash": self.catalog_hash,
                "code_version": __version__, "checkpoint_metadata": self.ck_metadata}

    def plan(self) -> Plan:
        import pyarrow.parquet as pq

        cat = pq.read_table(self.ingest_dir / "episodes.parquet").to_pylist()
        want = set(self.cfg["datasets"] or [])
        sources = {s["name"]: s for s in self.recipe.get("sources", [])}
        errors: list[ErrorRow] = []
        by_ds: dict[str, list[dict]] = {}
        for r in cat:
            if r["status"] != "ok" or (want and r["dataset"] not in want):
                continue
            by_ds.setdefault(r["dataset"], []).append(r)
        units = []
        for ds, rows in by_ds.items():
            from_index: dict[int, int] = {}
            fmt = rows[0].get("format") or ""
            if fmt.startswith("lerobot") and ds in sources:
                try:

                    from_index = lerobot_from_index(local_copy(sources[ds]["path"], include=("meta/",)), fmt)
                except Exception as exc:  # no global index then (null); the values are still fine
                    log.warning("score: %s: no LeRobot global index (%s: %s)", ds, type(exc).__name__, exc)
            H = int(sources.get(ds, {}).get("action_chunk") or 0)
            i = 0
            for j, n in enumerate(split_evenly(len(rows), int(self.cfg["episodes_per_unit"]), self.slots)):
                eps = []
                for r in rows[i:i + n]:
                    ei = r["episode_index"]
                    eps.append({k: r[k] for k in ("episode_key", "dataset", "episode_index", "task", "task_key",
                                                  "source_fps", "n_source_frames", "fps", "n_frames",
                                                  "frames_shard", "action_chunk")}
                               | {"from_index": from_index.get(ei) if ei is not None else None,
                                  "action_chunk": int(r.get("action_chunk") or H or 10)})
                units.append(Unit(f"{ds}-{j:05d}", {"episodes": eps}, weight=len(eps)))
                i += n
        inputs = {"ingest": self.ingest_uri or str(self.ingest_dir),
                  "checkpoint": self.checkpoint_uri or str(self.checkpoint),
                  "checkpoint_hash": self.checkpoint_hash}
        return Plan(units, errors, inputs)

    def make_worker(self) -> Worker:
        return ScoreWorker(self)

    def finalize(self, results: list[UnitResult], errors: list[ErrorRow]) -> dict:
        import pyarrow.parquet as pq

        meta = {b"curate.schema": b"quality", b"curate.provenance": json.dumps(self.provenance(), sort_keys=True,
                                                                               default=str).encode()}
        counts = {}
        for t in TABLES:
            schema = _schema(COLUMNS[t]).with_metadata({**meta, b"curate.table": t.encode()})
            n = 0
            with atomic.atomic_path(self.out_dir / f"{t}.parquet") as tmp:
                with pq.ParquetWriter(tmp, schema) as w:
                    for r in results:  # plan order (run_stage orders them)
                        p = self.out_dir / "_parts" / r.unit_id / f"{t}.parquet"
                        part = pq.read_table(p).select(list(COLUMNS[t])).cast(schema.remove_metadata())
                        part = part.replace_schema_metadata(schema.metadata)
                        w.write_table(part)
                        n += part.num_rows
            counts[t] = n
        return {"episodes": counts["episodes"], "source_frames": counts["values"], "segments": counts["segments"]}


class ScoreWorker(Worker):
    """Loads the WVM, VAE and text encoder once per actor; scores one unit of episodes."""

    def __init__(self, stage: ScoreStage):
        import torch

        self.stage = stage
        c = stage.cfg
        dev = c["device"]
        if dev == "auto":
            dev = "cuda" if stage.gpus_per_worker and torch.cuda.is_available() else "cpu"
        self.device = torch.device(dev)
        if self.device.type == "cpu":  # the CPUs Ray gave this actor (more when it runs alone)
            torch.set_num_threads(max(1, int(stage.actor_cpus or stage.cpus_per_worker)))
        if getattr(stage, "checkpoint_uri", None):  # this node's cached copy ($CURATE_CACHE of this node)

            was, stage.checkpoint = stage.checkpoint, local_copy(stage.checkpoint_uri, siblings=("encoders",))
            for attr in ("vae_spec", "text_spec"):  # bundled encoders: beside this node's copy
                spec = getattr(stage, attr)
                if isinstance(spec, dict) and str(spec.get("dir", "")).startswith(str(was.parent)):
                    setattr(stage, attr, {**spec, "dir": str(stage.checkpoint.parent) +
                                          str(spec["dir"])[len(str(was.parent)):]})
        if stage.cnn:
            self.model, self.vae = cnn_value.load(stage.checkpoint, device=self.device), None
        else:
            self.model = load_wvm(stage.checkpoint, device=self.device).eval()
            self.vae = _load_vae(stage.vae_spec, self.device).eval()
        self.text, self.text_cache = _load_text(stage.text_spec)  # the encode stage's table, if any
        self.icfg = InferenceConfig(stride=int(c["stride"]), steps=int(c["steps"]), samples=int(c["samples"]),
                                    seed=int(c["seed"]), batch_size=int(c["batch_size"]), block=int(c["block"]),
                                    exact=c["exact"], clamp=bool(c["clamp"]), vae_mode=stage.vae_mode)

    def _text(self, task_key: str, task: str):
        import torch

        if task_key not in self.text_cache:  # stored like the encode stage's table: bf16
            self.text_cache[task_key] = self.text.encode([task])[0].to(torch.bfloat16).float()
        return self.text_cache[task_key]

    def _inputs(self, eps: list[dict], result: UnitResult):
        """Stream the unit's episodes from the frame store, shard by shard (lazy decoding)."""
        frames_dir = self.stage.ingest_dir / "frames"
        if getattr(self.stage, "ingest_uri", None):  # a bucket: this unit's shards, downloaded once per node

            frames_dir = local_copy(f"{self.stage.ingest_uri}/frames",
                                    include=sorted({e["frames_shard"] for e in eps}))
        by_shard: dict[str, dict[str, dict]] = {}
        for e in eps:
            by_shard.setdefault(e["frames_shard"], {})[e["episode_key"]] = e
        for shard, want in by_shard.items():
            seen = set()
            try:
                for s in iter_samples(frames_dir / shard):
                    e = want.get(s["__key__"])
                    if e is None:
                        continue
                    seen.add(e["episode_key"])
                    try:
                        meta = sample_meta(s, frames_dir / shard)
                        frames = decode_frames(s["frames.safetensors"], where=frames_dir / shard)
                        if len(frames) == 0:
                            raise ValueError("no frames in the frame store")
                        text = self._text(e["task_key"], e["task"] or "")
                    except Exception as exc:
                        self._fail(result, e, exc)
                        continue
                    yield EpisodeInput(e["episode_key"], frames, text, meta={"ep": e, "store": meta})
            except Exception as exc:  # unreadable shard: every episode not yet read fails
                for k, e in want.items():
                    if k not in seen:
                        self._fail(result, e, exc)
                continue
            for k, e in want.items():
                if k not in seen:
                    self._fail(result, e, FrameStoreError("episode missing from the frame store", frames_dir / shard,
                                                          f"no sample {k}"))

    def _fail(self, result: UnitResult, e: dict, exc: BaseException) -> None:
        result.errors.append(ErrorRow.from_exception(result.unit_id, self.stage.name, exc, item=e["episode_key"]))
        result.items_failed += 1
        self.report(1)

    def run(self, unit: Unit) -> UnitResult:
        st = self.stage
        result = UnitResult(unit.id, ok=True)
        done: dict[str, dict] = {}
        engine_cls = CNNScoringEngine if st.cnn else ScoringEngine  # the cnn-baseline's: same interface, frames in
        engine = engine_cls(self.model, self.vae, self.icfg, device=self.device)
        for res in engine.run(self._inputs(unit.payload["episodes"], result)):
            e, store = res.meta["ep"], res.meta["store"]
            try:
                rows = episode_tables(e, store, res, st.cfg)
            except Exception as exc:
                self._fail(result, e, exc)
                continue
            done[e["episode_key"]] = rows
            result.items_ok += 1
            self.report(1)
        import pyarrow as pa

        order = [e["episode_key"] for e in unit.payload["episodes"] if e["episode_key"] in done]
        part = st.out_dir / "_parts" / unit.id
        for t in TABLES:  # rows in catalog order, whatever order the episodes finished in
            parts = [done[k][t] for k in order]
            tab = pa.concat_tables(parts) if parts else _schema(COLUMNS[t]).empty_table()
            atomic.write_parquet(part / f"{t}.parquet", tab)
            result.outputs.append(f"_parts/{unit.id}/{t}.parquet")
        return result
