"""Pre-encoding (the second stage of ``curate ingest``): value windows -> VAE latents in shards.

Input: the ingest folder (catalog ``episodes.parquet`` + frame store). Output folder
(``<output>/encode``, layout in ``schemas/encode.schema.json``):

* ``vae/config.json`` (+ ``model.safetensors`` for the small random VAE): the exact VAE used;
* ``text/encoder/config.json`` (+ ``model.safetensors`` for the tiny text encoder);
* ``text/table.safetensors`` + ``text/tasks.json``: one bf16 embedding per ``task_key``;
* ``shards/<unit>-<n>.tar``: WebDataset shards of windows (:mod:`curate.shards`), and
  ``shards/index.json`` (shard names, sample counts) written by finalize;
* ``encoded.parquet``: per episode, how many windows it gave or why it was skipped;
* ``errors.parquet``, ``_manifest.json`` (with the encoder hashes), ``_ledger/``.

Units: one per frame-store shard of the selected episodes (catalog ``status == 'ok'`` and
``pool`` in ``encode.pools``, default ``['train']``), plus one ``text`` unit. Workers load
the VAE once per Ray actor (``encode.gpus_per_worker`` GPUs each where there are GPUs).

Windows: anchors :func:`curate.value.windows.train_anchors` (``encode.window_stride``; value
windows also from frame 0 with ``encode.start_windows``, the default), a
rewinding pattern per window drawn from a generator seeded by (seed, episode_key, anchor);
``encode.copies`` > 1 adds augmented passes over each episode (copy c: its own pattern draws and
one random translation of up to ``encode.shift`` px, :func:`curate.value.augment.shift_frames`),
values t/(T-1) (successful demonstrations) or the source's progress labels
(``sources[i].progress_labels``: a parquet ``episode_index, frame_index, progress`` relative to
the source root, mapped through the frame store's ``source_index``). Episodes with
``success == False`` and no progress labels are skipped (no trustworthy target); an episode
the labels file does not cover falls back to that default rule (``encoded.parquet`` records
each episode's ``label_source``).

With ``model.arch.value_pixels`` every value window also stores its anchor frame (the pixels the
value stream's ``PixelStem`` reads; :mod:`curate.shards`).

Which sources and episodes (``sources[i].role`` / ``value_episodes``, :mod:`curate.value.roles`):
``encode.purpose: value`` (default) encodes the value-training windows; ``pretrain`` (what
``curate pretrain video`` / ``curate fit`` run into ``<output>/pretrain/encode``) encodes every
episode of the pretraining sources, and an episode without a target gets values 0 and
``label_source: none`` (L_video reads only the latents).
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .. import atomic
from ..framestore import decode_frames, iter_samples, sample_meta
from ..recipe import section_defaults, setting
from ..stage import ErrorRow, Plan, Stage, StageError, Unit, UnitResult, Worker
from ..paths import check_relative, safe_join
from ..storage import is_remote, join, local_copy
from ..value.augment import choose_pattern, shift_frames
from ..value.roles import select_episodes, selection_config
from ..value.windows import H, train_anchors
from .ingest import source_roots

ENCODE_DEFAULTS: dict[str, Any] = section_defaults("encode")  # recipe.schema.json $defs.encode
MODEL_ENCODER_DEFAULTS: dict[str, Any] = {k: section_defaults("model")[k] for k in (
    "vae", "vae_path", "vae_seed", "text", "text_path", "text_seed")}


def encode_config(recipe: dict) -> dict:
    return {**ENCODE_DEFAULTS, **(recipe.get("encode") or {})}


def encoder_config(recipe: dict) -> dict:
    m = recipe.get("model") or {}
    return {k: m.get(k, v) for k, v in MODEL_ENCODER_DEFAULTS.items()}


def stores_pixels(recipe: dict, purpose: str = "value") -> bool:
    """Whether value windows carry their anchor frame (``pix``): the recipe's WVM reads pixels
    (``model.arch.value_pixels``); world-model pretraining windows never need them."""
    arch = (recipe.get("model") or {}).get("arch") or {}
    return purpose == "value" and bool(arch.get("value_pixels"))


def _key_seed(episode_key: str) -> int:
    return int(hashlib.sha256(episode_key.encode()).hexdigest()[:15], 16)


def window_pattern_rng(seed: int, episode_key: str, anchor: int, copy: int = 0) -> np.random.Generator:
    """The rewinding draw of one window (of augmented copy ``copy`` > 0, see ``encode.copies``)."""
    return np.random.default_rng([int(seed), _key_seed(episode_key), int(anchor)] + ([int(copy)] if copy else []))


def copy_shift(seed: int, episode_key: str, copy: int, max_shift: int) -> tuple[int, int]:
    """(dx, dy) of augmented copy ``copy`` of an episode; copy 0 (as recorded) is never shifted."""
    if copy == 0 or max_shift == 0:
        return 0, 0
    rng = np.random.default_rng([int(seed), _key_seed(episode_key + "/shift"), int(copy)])
    dx, dy = rng.integers(-int(max_shift), int(max_shift) + 1, 2)
    return int(dx), int(dy)


def episode_progress(T: int, success, labels: np.ndarray | None, source_index) -> tuple[np.ndarray | None, str]:
    """Per resampled frame targets and their origin; (None, reason) when there is none."""
    if labels is not None:
        si = np.clip(np.asarray(source_index, np.int64), 0, len(labels) - 1)
        return np.clip(np.asarray(labels, np.float32)[si], 0.0, 1.0), "progress_labels"
    if success is False:
        return None, "unsuccessful episode without progress labels"
    return (np.arange(T, dtype=np.float32) / max(T - 1, 1)), "time"


def progress_labels_path(source: dict) -> str | None:
    """A source's ``progress_labels`` file, inside its root (a path or a URI); None when it has none."""
    rel = source.get("progress_labels")
    if not rel:
        return None
    root = source["path"]
    return str(join(root, check_relative(rel)) if is_remote(root) else safe_join(root, rel))


def read_progress_labels(path: str | Path) -> dict[int, np.ndarray]:
    """A ``progress_labels`` parquet (episode_index, frame_index, progress) → {episode_index:
    progress per source frame}; a hole takes the previous frame's label. ``path`` may be a URI
    (a bucket source's labels: read from a cached copy)."""
    import pyarrow.parquet as pq

    t = pq.read_table(local_copy(path), columns=["episode_index", "frame_index", "progress"]).to_pydict()
    by: dict[int, dict[int, float]] = {}
    for e, f, p in zip(t["episode_index"], t["frame_index"], t["progress"]):
        by.setdefault(int(e), {})[int(f)] = float(p)
    out = {}
    for e, d in by.items():
        arr = np.full(max(d) + 1, np.nan, np.float32)
        for f, p in d.items():
            arr[f] = p
        for i in range(1, len(arr)):  # labels are per source frame
            if math.isnan(arr[i]):
                arr[i] = arr[i - 1]
        out[e] = np.nan_to_num(arr, nan=0.0)
    return out


class EncodeStage(Stage):
    name = "encode"
    owned_outputs = ("shards", "vae", "text", "encoded.parquet", "errors.parquet")
    worker_reads = ("vae/", "text/encoder/")  # written by plan(); an actor with its own scratch fetches them

    def __init__(self, out_dir, recipe: dict, ingest_dir):
        super().__init__(out_dir)
        self.recipe = recipe

        # an ingest folder in a bucket: its catalog and manifest through a local copy, taken when first
        # needed (the stage is built before `curate ingest` writes them)
        self.ingest_uri = str(ingest_dir).rstrip("/") if is_remote(ingest_dir) else None
        self._ingest_dir = None if self.ingest_uri else Path(ingest_dir)
        self.enc = encode_config(recipe)
        self.models = encoder_config(recipe)
        self.seed = int(setting(recipe, "seed"))
        self.gpus_per_worker = float(self.enc["gpus_per_worker"])
        self.cpus_per_worker = float(self.enc["cpus_per_worker"])
        self.max_workers = self.enc["max_workers"]
        self.labels = {s["name"]: progress_labels_path(s) for s in recipe["sources"]}
        self.pixels = stores_pixels(recipe, self.enc["purpose"])
        # L_video gains nothing from chunks before the start: pretraining windows stay as they were
        self.start_windows = bool(self.enc["start_windows"]) and self.enc["purpose"] == "value"
        self._planned: list[dict] = []
        # checked here, before `curate ingest` does any work, not after it
        if self.enc["vae_mode"] not in ("window", "episode"):
            raise StageError(f"encode.vae_mode must be 'window' or 'episode', got {self.enc['vae_mode']!r}")
        res = self.recipe.get("resolution") or []
        if any(int(x) % 16 for x in res):
            raise StageError(f"resolution {res}: the Wan VAE needs multiples of 16 (or pass --no-encode)")

    def guarded_paths(self) -> list:
        return [("ingest folder", self.ingest_uri or self.ingest_dir)] + source_roots(self.recipe)

    @property
    def ingest_dir(self) -> Path:
        if self._ingest_dir is None:

            self._ingest_dir = local_copy(self.ingest_uri, include=("episodes.parquet", "_manifest.json"))
        return self._ingest_dir

    def config(self) -> dict:
        enc = {k: v for k, v in self.enc.items() if k not in ("gpus_per_worker", "cpus_per_worker", "max_workers")}
        man = self.ingest_dir / "_manifest.json"
        ingest_hash = json.loads(man.read_text()).get("config_hash") if man.exists() else None

        enc.pop("purpose")
        if int(enc["copies"]) == 1:  # no augmented pass: the windows (and the hash of earlier outputs) as before
            enc.pop("copies"), enc.pop("shift")
        if not self.start_windows:  # the windows of earlier outputs: their hash as before
            enc.pop("start_windows", None)
        cfg = {"encode": enc, "encoders": self.models, "seed": self.seed, "labels": self.labels,
               "resolution": list(self.recipe.get("resolution", [])), "ingest_config_hash": ingest_hash}
        if self.pixels:  # only then: the hash of earlier outputs stays as it was
            cfg["anchor_frames"] = True
        sel = selection_config(self.recipe, self.enc["purpose"])  # None (the default) keeps old hashes
        return cfg if sel is None else {**cfg, "selection": sel}

    # ------------------------------------------------------------------ plan
    def _save_encoders(self) -> dict:
        # why local: textstore loads torch; importing this module stays torch-free (`import torch` is local too)
        from ..textstore import save_text_encoder, save_vae

        vae_cfg = self.out_dir / "vae" / "config.json"
        if not vae_cfg.exists():
            save_vae(self.out_dir / "vae", {"vae": self.models["vae"], "vae_path": self.models["vae_path"]},
                     self.models["vae_seed"], self.enc["vae_mode"])
        txt_cfg = self.out_dir / "text" / "encoder" / "config.json"
        if not txt_cfg.exists():
            save_text_encoder(self.out_dir / "text" / "encoder", self.models)
        v = json.loads(vae_cfg.read_text())
        t = json.loads(txt_cfg.read_text())
        return {"vae": {"path": "vae", "preset": v["preset"], "sha256": v["weights_sha256"],
                        "vae_mode": v["vae_mode"]},
                "text_encoder": {"path": "text/encoder", "preset": t["preset"], "sha256": t["weights_sha256"]}}

    def plan(self) -> Plan:
        import pyarrow.parquet as pq

        cat_path = self.ingest_dir / "episodes.parquet"
        if not cat_path.exists():
            raise StageError(f"{cat_path}: no ingest catalog; run `curate ingest` first")
        cat = pq.read_table(cat_path).to_pylist()
        ok = [r for r in cat if r["status"] == "ok"]
        pools = set(self.enc["pools"])
        chosen = [r for r in ok if (r["pool"] or "train") in pools]
        try:  # sources[].role / value_episodes (curate.value.roles)
            chosen = select_episodes(self.recipe, chosen, self.enc["purpose"])
        except ValueError as e:
            raise StageError(str(e)) from None
        by_shard: dict[str, list[dict]] = {}
        for r in chosen:
            by_shard.setdefault(r["frames_shard"], []).append(
                {k: r[k] for k in ("episode_key", "dataset", "episode_index", "task_key", "n_frames", "success")})
        units = [Unit(Path(s).stem, {"kind": "episodes", "shard": s, "episodes": eps}, weight=len(eps))
                 for s, eps in sorted(by_shard.items())]
        tasks = {r["task_key"]: r["task"] for r in ok}
        units.append(Unit("text", {"kind": "text", "tasks": dict(sorted(tasks.items()))}, weight=1))
        self._planned = chosen
        inputs = {"ingest": self.ingest_uri or str(self.ingest_dir), **self._save_encoders()}
        man = self.ingest_dir / "_manifest.json"
        if man.exists():
            inputs["ingest_config_hash"] = json.loads(man.read_text()).get("config_hash")
        return Plan(units, [], inputs)

    def make_worker(self) -> Worker:
        return EncodeWorker(self)

    # ------------------------------------------------------------------ finalize
    def finalize(self, results: list[UnitResult], errors: list[ErrorRow]) -> dict:
        import pyarrow as pa

        shards, rows = [], []
        for r in results:
            for rec in r.records:
                if rec.get("kind") == "shard":
                    shards.append({k: rec[k] for k in ("shard", "samples", "bytes")})
                elif rec.get("kind") == "episode":
                    rows.append({k: rec[k] for k in ("episode_key", "dataset", "n_frames", "windows",
                                                     "label_source", "skipped")})
        shards.sort(key=lambda s: s["shard"])
        total = sum(s["samples"] for s in shards)
        atomic.write_json(self.out_dir / "shards" / "index.json",
                          {"shards": shards, "samples": total, "config_hash": self.config_hash()})
        cols = {"episode_key": pa.string(), "dataset": pa.string(), "n_frames": pa.int64(), "windows": pa.int64(),
                "label_source": pa.string(), "skipped": pa.string()}
        atomic.write_parquet(self.out_dir / "encoded.parquet",
                             pa.table({c: pa.array([r[c] for r in rows], t) for c, t in cols.items()}))
        return {"windows": total, "shards": len(shards), "episodes_encoded": sum(r["windows"] > 0 for r in rows),
                "episodes_skipped": sum(r["skipped"] is not None for r in rows)}


class EncodeWorker(Worker):
    """Loads the saved VAE once per actor; encodes one frame-store shard per unit."""

    def __init__(self, stage: EncodeStage):
        import torch

        # why local: textstore loads torch, like the import above (a worker's, not the driver's)
        from ..textstore import load_vae

        self.stage = stage
        dev = "cuda" if stage.gpus_per_worker > 0 and torch.cuda.is_available() else "cpu"
        self.device = torch.device(dev)
        self.vae, self.vae_info = load_vae(stage.out_dir / "vae", device=dev)
        self._labels: dict[str, dict[int, np.ndarray]] = {}

    def _progress_labels(self, dataset: str) -> dict[int, np.ndarray] | None:
        path = self.stage.labels.get(dataset)
        if not path:
            return None
        if dataset not in self._labels:
            self._labels[dataset] = read_progress_labels(path)
        return self._labels[dataset]

    def run(self, unit: Unit) -> UnitResult:
        if unit.payload["kind"] == "text":
            return self._run_text(unit)
        return self._run_episodes(unit)

    def _run_text(self, unit: Unit) -> UnitResult:
        # why local: textstore loads torch (a worker's import, not the driver's)
        from ..textstore import load_text_encoder, write_table

        st = self.stage
        enc, _ = load_text_encoder(st.out_dir / "text" / "encoder", device=str(self.device))
        tasks = unit.payload["tasks"]
        keys = list(tasks)
        embs = {}
        for s in range(0, len(keys), 32):
            chunk = keys[s:s + 32]
            for k, e in zip(chunk, enc.encode([tasks[k] for k in chunk])):
                embs[k] = e
        write_table(st.out_dir / "text", embs, tasks)
        return UnitResult(unit.id, ok=True, items_ok=len(keys), outputs=["text/table.safetensors", "text/tasks.json"])

    def _run_episodes(self, unit: Unit) -> UnitResult:
        import torch

        # why local: shards and value.encoding load torch (a worker's imports, not the driver's)
        from ..shards import BoundedShardWriter, encode_sample, sample_key
        from ..value.encoding import encode_windows, window_clips

        st, enc = self.stage, self.stage.enc
        wanted = {e["episode_key"]: e for e in unit.payload["episodes"]}
        result = UnitResult(unit.id, ok=True)
        dtype = getattr(torch, enc["latent_dtype"])
        writer = BoundedShardWriter(st.out_dir / "shards", unit.id, enc["shard_max_samples"],
                                    int(float(enc["shard_max_mb"]) * (1 << 20)))
        seen = set()
        frames_dir = st.ingest_dir / "frames" if not st.ingest_uri else None
        if frames_dir is None:  # a bucket: this unit's shard, downloaded once per node

            frames_dir = local_copy(f"{st.ingest_uri}/frames", include=[unit.payload["shard"]])
        try:
            for s in iter_samples(frames_dir / unit.payload["shard"]):
                key = s["__key__"]
                if key not in wanted:
                    continue
                seen.add(key)
                ep = wanted[key]
                try:
                    shard_path = frames_dir / unit.payload["shard"]
                    meta = sample_meta(s, shard_path)
                    frames = decode_frames(s["frames.safetensors"], where=shard_path)
                    T = len(frames)
                    lab = self._progress_labels(ep["dataset"])
                    # an episode the labels file does not cover falls back to the default rule
                    labels = None if lab is None else lab.get(int(ep["episode_index"]))
                    progress, origin = episode_progress(T, ep["success"], labels, meta["source_index"])
                    if progress is None and enc["purpose"] == "pretrain":  # L_video needs no value target
                        progress, origin = np.zeros(T, np.float32), "none"
                    row = {"kind": "episode", "episode_key": key, "dataset": ep["dataset"], "n_frames": T,
                           "windows": 0, "label_source": None if progress is None else origin,
                           "skipped": None if progress is not None else origin}
                    if progress is None:
                        result.records.append(row)
                        result.items_ok += 1
                        continue
                    anchors = train_anchors(T, int(enc["window_stride"]), H, start=st.start_windows)
                    for c in range(int(enc["copies"])):  # copy 0: as recorded; then augmented passes
                        shift = copy_shift(st.seed, key, c, int(enc["shift"]))
                        pats = [choose_pattern(window_pattern_rng(st.seed, key, a, c), float(enc["rewind_ratio"]),
                                               float(enc["plateau_ratio"])) for a in anchors]
                        clips, values = window_clips(T, progress, anchors, pats, H)
                        shifted = shift_frames(frames, *shift)
                        cur, fut = encode_windows(self.vae, shifted, anchors, pats,
                                                  enc["vae_mode"], batch_size=int(enc["batch_size"]),
                                                  device=self.device)
                        pix = torch.from_numpy(shifted[clips[:, H]]) if st.pixels else None  # anchor frames
                        for i, (a, p) in enumerate(zip(anchors, pats)):
                            m = {"episode_key": key, "dataset": ep["dataset"], "anchor": int(a), "T": T,
                                 "values": [float(x) for x in values[i]], "pattern": p,
                                 "clip": [int(x) for x in clips[i]], "task_key": ep["task_key"],
                                 "label_source": origin, **({"copy": c, "shift": list(shift)} if c else {})}
                            writer.add(sample_key(key, a, p, c),
                                       encode_sample(cur[i], fut[i], m, dtype, None if pix is None else pix[i]))
                    row["windows"] = len(anchors) * int(enc["copies"])
                    result.records.append(row)
                    result.items_ok += 1
                except Exception as exc:
                    result.errors.append(ErrorRow.from_exception(unit.id, st.name, exc, item=key))
                    result.items_failed += 1
            for key in sorted(set(wanted) - seen):
                result.errors.append(ErrorRow(unit.id, st.name, "KeyError", "episode not in the frame store", key))
                result.items_failed += 1
            done = writer.close()
        except BaseException:
            writer.abort()
            raise
        for d in done:
            result.records.append({"kind": "shard", **d})
            result.outputs.append(f"shards/{d['shard']}")
        return result


def vae_configured(recipe: dict) -> bool:
    """A VAE with weights (``model.vae_path``): without one, window latents would come from a
    randomly initialised VAE and mean nothing."""
    return bool((recipe.get("model") or {}).get("vae_path"))


NO_VAE_LINE = ("encode: skipped, no VAE configured: window latents from a random VAE mean nothing. "
               "Set --set model.vae_path=/path/to/Wan2.2_VAE.pth (model.vae: wan2.2-vae) and rerun "
               "`curate ingest` to pre-encode training shards (the catalog and frame store are done; "
               "`curate score` needs no shards), or pass --encode to encode with a random-weight VAE (tests)")


def random_vae_line(recipe: dict) -> str:
    m = encoder_config(recipe)
    return (f"encode: warning: model.vae_path not set, encoding with a random-weight {m['vae']} "
            f"(seed {m['vae_seed']}): these latents are for tests only")


def encode_out_dir(recipe: dict) -> Path | str:

    return join(recipe["output"], "encode")
