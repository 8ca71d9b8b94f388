"""``curate filter``: filtered LeRobot v3.0 datasets and sample-weight sidecars (docs/architecture.md).

Inputs
------
* ``QUALITY_DIR`` (written by ``curate score``): ``chunks.parquet`` (per source frame Δ),
  ``values.parquet`` (per source frame V, for the progress sidecar), ``episodes.parquet``
  (per episode ``quality``, for ``--episodes``).
* The catalog (``<output>/ingest/episodes.parquet``), found in this order: ``--catalog``;
  ``QUALITY_DIR/_manifest.json`` → ``inputs.catalog`` (a parquet) or ``inputs.ingest`` (the
  ingest folder — what ``curate score`` records); ``QUALITY_DIR/../ingest/episodes.parquet``.
* Each dataset's source root and format: ``--source NAME=PATH`` overrides; else the
  catalog folder's ``_manifest.json`` ``inputs`` (``{name: {format, path}}``, written by
  ``curate ingest``); else ``--recipe``'s ``sources``.

Rules (paper Appendix E; κ computed once over all datasets together and recorded)
------------------------------------------------------------------------------------
The classes of :mod:`.filter_rules` (defaults: the recipe schema's ``filter`` section):

* ``top`` (default, F=0.7): keep chunk t iff Δ_t ≥ κ, κ the top-F threshold of all finite Δ;
* ``binary``: κ = 0; ``awr``: w = min(exp(τΔ), δ) — weights only (``--mode weights``);
* ``episodes``: keep whole episodes whose ``quality`` is in the top F (or ≥ ``min_quality``).

Output (``--out DIR``, written to a temp folder and renamed: complete or absent)
-----------------------------------------------------------------------------------
``DIR/<dataset>/`` a LeRobot v3.0 dataset per source dataset, or ``DIR/<name>/`` one for all with
``--merge NAME`` (same fps, per-frame features and video keys required) (``--mode cut``: kept runs become
episodes, video entries point into the hard-linked source files, no re-encoding;
``--mode weights``: the whole source, files hard-linked, v3.0 metadata copied or — for
other layouts — written), each with the sidecars below keyed by that dataset's global
``index``; ``DIR/filter_report.json`` (``schemas/filter_report.schema.json``);
``DIR/dropped.parquet`` (one row per dropped run and why: :mod:`.filter_dropped`,
``schemas/dropped.schema.json``); ``DIR/errors.parquet`` (the stages' schema: one row per output dataset that
could not be written — left out whole while the others are written; the manifest then says ``partial``, the
command exits 3 and a rerun writes the datasets left out); ``DIR/_ledger/<dataset>.json`` (:mod:`curate.ledger`:
each dataset written, with its report entry — the rerun of a partial output carries those over by hard link);
``DIR/_manifest.json`` (:mod:`curate.manifest`).

Sidecars (per output dataset, keyed by ITS global ``index``; :mod:`curate.lerobot.sidecars`)
------------------------------------------------------------------------------------------
* ``wvm_progress.parquet``: ``index, episode_index, frame_index, progress_sparse, progress_dense``
  — the WVM value V of each frame (both columns; NaN where a frame has no value);
* ``sarm_progress.parquet`` (the file lerobot's RA-BC reads): same columns, the rule's weights
  encoded so that lerobot 0.4.4's RA-BC reproduces them for ``--policy.chunk_size`` = the
  dataset's action chunk H (:mod:`curate.lerobot.rabc`; agreement measured in the report);
* ``sample_weights.parquet``: ``index`` int64, ``weight`` float32 ≥ 0 (lerobot's static sample
  weighting proposal): cut mode 1 for kept frames, 0 for ``--extend`` / bridged frames;
  weights mode 1[Δ ≥ κ] (top/binary), min(exp(τΔ), δ) (awr), 1[episode kept] (episodes).
  Frames with a NaN Δ are never kept (weight 0), AWR gives them 1.0;
* ``meta/curate_lineage.parquet``: per frame its source dataset, ``episode_key``, source
  episode / frame / global index (joins ``quality/``);
* each stamped with the dataset's identity (``curate check``); plus ``README.md`` (dataset card).

Cut mode drops kept runs shorter than ``--min-run`` (default: the action chunk H), bridges gaps
shorter than ``--merge-gap`` and reports the frames with a full action chunk before and after
(:mod:`curate.lerobot.runs`); ``--compact`` copies the kept runs into new video files
(:mod:`curate.lerobot.compact`).

A quality table that does not match its dataset (episodes missing either way, frame
counts or indices that differ) stops the command before anything is written, with every
mismatch listed (:class:`QualityMismatch`).
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from .. import __version__, atomic, manifest as manifests, output_lock, outputs
from ..lerobot import cut
from ..recipe import section_defaults
from ..ledger import _load_done, _record, write_errors
from ..outputs import ERRORS
from ..stage import ErrorRow, StageError, UnitResult
from ..storage import copy_stamp, rename_paths
from .filter_inputs import Prepared, _action_chunk, _catalog, find_catalog, find_sources, prepare_dataset
from .filter_quality import QualityMismatch, load_quality
from .filter_dropped import DROPPED, write_dropped
from .filter_write import DatasetFailed, carry_over, dataset_error, finish_dataset, write_dataset
from .filter_rules import MODES, REGISTRY, RULES, apply_rule, make_rule

log = logging.getLogger(__name__)

LEROBOT_FORMATS = ("lerobot", "lerobot-v2.1", "lerobot-v3.0", "lerobot-v2", "lerobot-v3")


_D = section_defaults("filter")  # the defaults: recipe.schema.json $defs.filter, nowhere else


@dataclass
class FilterConfig:
    """One ``curate filter`` configuration; every default is the recipe schema's (``filter:`` section)."""
    rule: str = _D["rule"]
    top: float = _D["top"]
    tau: float = _D["tau"]
    clip: float = _D["clip"]
    min_quality: float | None = _D["min_quality"]
    mode: str | None = _D["mode"]  # None: cut (weights for a weights-only rule: awr)
    min_run: int | None = _D["min_run"]  # None: the dataset's action chunk H (recipe / catalog action_chunk)
    merge_gap: int = _D["merge_gap"]  # bridge gaps of fewer dropped frames than this between kept runs
    extend: int = _D["extend"]
    hardlink: bool = _D["hardlink"]
    datasets: tuple[str, ...] = ()
    allow_missing: bool = _D["allow_missing"]
    merge: str | None = _D["merge"]  # name of the one merged output dataset (None: one output per dataset)
    compact: bool = _D["compact"]  # cut mode: kept runs into new video files by packet copy (lerobot/compact.py)

    @classmethod
    def from_section(cls, section: dict, **extra) -> "FilterConfig":
        """From a recipe ``filter:`` section (keys of the schema; missing ones take its defaults),
        numbers and flags as their field's type (an integer ``top: 1`` hashes as ``1.0``)."""
        d = {**_D, **{k: v for k, v in section.items() if k in _D}}
        for k, ty in (("top", float), ("tau", float), ("clip", float), ("merge_gap", int), ("extend", int),
                      ("hardlink", bool), ("allow_missing", bool), ("compact", bool)):
            d[k] = ty(d[k])
        return cls(**{**d, **extra})

    def resolved_mode(self) -> str:
        weights_only = self.rule in REGISTRY and REGISTRY[self.rule].weights_only
        m = self.mode or ("weights" if weights_only else "cut")
        if weights_only and m != "weights":
            raise StageError(f"--{self.rule} produces weights, not a filter: use it with --mode weights")
        return m

    def check(self) -> None:
        if self.rule not in RULES:
            raise StageError(f"unknown filter rule {self.rule!r}; one of {RULES}")
        if self.mode is not None and self.mode not in MODES:
            raise StageError(f"unknown --mode {self.mode!r}; one of {MODES}")
        if not 0 < self.top <= 1:
            raise StageError(f"--top must be in (0, 1], got {self.top}")
        if self.clip <= 0:
            raise StageError(f"--clip must be > 0, got {self.clip}")
        if (self.min_run is not None and self.min_run < 1) or self.extend < 0 or self.merge_gap < 0:
            raise StageError("--min-run must be >= 1, --extend and --merge-gap >= 0")
        self.resolved_mode()

    def as_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("rule", "top", "tau", "clip", "min_quality", "min_run", "merge_gap", "extend",
                                           "hardlink", "allow_missing", "merge", "compact")}
        d["mode"] = self.resolved_mode()
        d["datasets"] = list(self.datasets)
        return d


# ============================================================================ run

def config_hash(cfg: FilterConfig, inputs: dict) -> str:
    return manifests.config_digest({"stage": "filter", **cfg.as_dict(), "inputs": inputs})


def _check_out(out: Path, guarded: list, overwrite: bool) -> dict | None:
    """``--out`` by the shared output policy (:mod:`curate.outputs`): never a source, input or
    parent of one; only an empty folder or an earlier filter output, and on --overwrite one that
    holds nothing but the files its manifest lists (the whole folder is replaced). Returns the
    earlier manifest (None: absent or empty)."""
    outputs.check_location(out, guarded)
    if not overwrite:
        return outputs.inspect_output(out, "filter")

    def legacy() -> list[str]:  # written before manifests listed files: what its report names
        rep = _read_json_file(out / "filter_report.json")
        return ["_manifest.json", "filter_report.json", DROPPED] + list(
            outputs.owned_files(out, list((rep.get("datasets") or {}).keys())))

    return outputs.check_replaceable(out, "filter", legacy)


def _read_json_file(p: Path) -> dict:
    try:
        d = json.loads(p.read_text())
        return d if isinstance(d, dict) else {}
    except (OSError, ValueError):
        return {}


def run_filter(quality_dir: str | os.PathLike, out: str | os.PathLike, cfg: FilterConfig, *,
               catalog: str | None = None, sources: dict[str, str] | None = None, recipe: dict | None = None,
               overwrite: bool = False, provenance: dict | None = None, where: dict[str, str] | None = None) -> dict:
    """Run ``curate filter``; returns the report (also written to ``out/filter_report.json``).
    ``where``: {local copy: URI} of inputs read from a bucket (:func:`curate.bucket.filter_anywhere`):
    the report and the configuration name the URIs and the copies' cache keys (URI + ETags), not
    this machine's cache paths and mtimes, so a rerun from another node is the same run."""
    t0, c0 = time.monotonic(), time.process_time()
    cfg.check()
    mode = cfg.resolved_mode()
    qdir = Path(quality_dir)
    out = Path(out)
    cat_path = find_catalog(qdir, catalog)
    specs = find_sources(cat_path, dict(sources or {}), recipe)
    where = where or {}
    inputs = rename_paths({"quality": str(qdir.resolve()), "catalog": str(cat_path.resolve()), "sources": {
        k: {"format": v.get("format"), "path": v.get("path")} for k, v in sorted(specs.items())}}, where)
    # a rescored quality folder or a new catalog under the same paths is another input
    stamp = {p.name: copy_stamp(p, where) or [p.stat().st_size, p.stat().st_mtime_ns] for p in
             [qdir / "chunks.parquet", qdir / "values.parquet", qdir / "episodes.parquet", cat_path] if p.is_file()}
    chash = config_hash(cfg, {**inputs, "stamp": stamp})
    guarded = [("input quality folder", qdir), ("catalog folder", cat_path.parent)] + [
        (f"source dataset root of {n!r}", s.get("path")) for n, s in sorted(specs.items())]
    old = _check_out(out, guarded, overwrite)

    lock = output_lock.OutputLock(out, out.parent / f".{out.name}.lock.json")
    lock.check()
    if old is not None and not overwrite:
        same = old.get("config_hash") == chash
        if same and old.get("status") == "done" and (out / "filter_report.json").is_file():
            log.info("%s: already done for this configuration (pass --overwrite to redo)", out)
            rep = json.loads((out / "filter_report.json").read_text())
            rep["already_done"] = True
            return rep
        if not (same and old.get("status") == "partial"):
            raise StageError(f"{out} exists; pass --overwrite to replace it, or choose another --out")
        # the rerun of a partial output (some datasets failed): the ledger (``_ledger/<dataset>.json``) says which
        # datasets are done; those are carried over by hard link, the others written, and the output published
        # again as one folder
        log.info("%s: an earlier run of this configuration left datasets out; writing those", out)
        overwrite = True
        _check_out(out, guarded, overwrite)
    def ledger(folder: Path) -> SimpleNamespace:  # what curate.ledger reads of a stage
        return SimpleNamespace(out_dir=folder, config_hash=lambda: chash, remote_out=None)

    done = _load_done(ledger(out)) if old is not None and old.get("status") == "partial" else {}

    q = load_quality(qdir)
    t_load, c_load = time.monotonic() - t0, time.process_time() - c0
    names = sorted(set(q.dataset.tolist()))
    if cfg.datasets:
        unknown = sorted(set(cfg.datasets) - set(names))
        if unknown:
            raise StageError(f"--dataset {unknown}: not in the quality tables (have {names})")
        names = [n for n in names if n in set(cfg.datasets)]
    row_sel = np.isin(q.dataset[q.row_ep], names)

    # ---- the rule, over the whole training set (every selected dataset together)
    rule = make_rule(cfg)
    dec = apply_rule(cfg, q, qdir, names, row_sel)
    finite, kappa, kappa_episodes = np.isfinite(q.delta), dec.kappa, dec.kappa_episodes

    # ---- match every dataset; collect every problem before writing anything
    cats = _catalog(cat_path)
    prepared: list[Prepared] = []
    problems: list[str] = []
    for name in names:
        q_eps = np.flatnonzero(q.dataset == name)
        spec = specs.get(name, {})
        p, probs = prepare_dataset(name, spec, cats.get(name), q, q_eps, cfg)
        problems += probs
        if p is not None:
            o = np.argsort(p.src_pos, kind="stable")  # output in source episode order
            p.q_eps, p.src_pos = p.q_eps[o], p.src_pos[o]
            p.action_chunk = _action_chunk(spec, cats.get(name))
            p.spec["lineage_sources"] = {name: {"root": str(p.src.root), "format": p.src.family}}
            prepared.append(p)
    if problems:
        raise QualityMismatch("quality tables do not match the datasets (nothing was written):\n  - " +
                              "\n  - ".join(problems))
    if cfg.merge and prepared:
        try:
            merged, offs = cut.merge_sources(cfg.merge, [p.src for p in prepared])
        except cut.CutError as e:
            raise StageError(f"--merge: {e}") from e
        mp = Prepared(cfg.merge, {"format": "merged", "sources": [p.name for p in prepared],
                                  "lineage_sources": {k: v for p in prepared for k, v in p.spec["lineage_sources"].items()}},
                      merged,
                      np.concatenate([p.q_eps for p in prepared]),
                      np.concatenate([p.src_pos + o for p, o in zip(prepared, offs)]),
                      action_chunk=max(p.action_chunk for p in prepared))
        prepared = [mp]
    t_match, c_match = time.monotonic() - t0 - t_load, time.process_time() - c0 - c_load

    report: dict[str, Any] = {
        "version": 1, "rule": cfg.rule, "mode": mode, "kappa": kappa, "kappa_episodes": kappa_episodes,
        **rule.report_params(), "min_run": cfg.min_run, "merge_gap": cfg.merge_gap, "extend": cfg.extend,
        "chunks_total": int(row_sel.sum()), "chunks_finite": int((row_sel & finite).sum()),
        "chunks_kept": int((dec.keep & row_sel).sum()) if not rule.weights_only else None,
        "datasets": {}, "inputs": inputs,
    }
    if report["chunks_kept"] is not None:
        report["kept_fraction"] = report["chunks_kept"] / max(report["chunks_finite"], 1)
    prov = {"curate": __version__, "rule": cfg.rule, "kappa": kappa, "quality": inputs["quality"],
            "model": (provenance or {}).get("model", "curate-wvm")}
    with lock, atomic.atomic_path(out) as tmp:
        _check_out(out, guarded, overwrite)  # again, under the lock
        tmp.mkdir(parents=True)
        dropped: list = []  # one pyarrow table per output dataset
        errors: list[ErrorRow] = []
        for p in prepared:
            n_dropped = len(dropped)
            if p.name in done and (out / p.name).is_dir():  # written by the earlier run of this configuration
                carry_over(out, tmp, p.name, dropped)
                report["datasets"][p.name] = done[p.name].records[0]
                _record(ledger(tmp), done[p.name])
                continue
            try:
                report["datasets"][p.name] = write_dataset(tmp / p.name, p, q, dec, rule, mode, cfg, prov, dropped)
                finish_dataset(tmp / p.name, report, report["datasets"][p.name], cfg, qdir)
                _record(ledger(tmp), UnitResult(p.name, True, outputs=[p.name], records=[report["datasets"][p.name]]))
            except (cut.CutError, DatasetFailed, OSError) as e:
                # this dataset is left out whole (its partial folder is curate's own temp); the others go on
                errors.append(ErrorRow(p.name, "filter", type(e).__name__, dataset_error(p, e), str(p.src.root)))
                report["datasets"].pop(p.name, None)
                del dropped[n_dropped:]
                shutil.rmtree(tmp / p.name, ignore_errors=True)
        if errors and len(errors) == len(prepared):  # nothing could be written: no output at all
            more = f" (and {len(errors) - 1} more datasets failed)" if len(errors) > 1 else ""
            raise StageError(f"{errors[0].message}{more} (nothing was written)")
        tot = {k: sum(d[k] for d in report["datasets"].values()) for k in
               ("frames_source", "frames_out", "episodes_source", "episodes_out", "bytes_linked", "bytes_copied",
                "bytes_reencoded")}
        report["totals"] = tot
        report["action_chunk"] = _chunk_totals(report["datasets"])
        report["dropped"] = write_dropped(tmp / DROPPED, dropped)
        report["seconds"] = round(time.monotonic() - t0, 3)
        report["timings"] = {"load_quality": round(t_load, 3), "load_quality_cpu": round(c_load, 3),
                             "match": round(t_match, 3), "match_cpu": round(c_match, 3),
                             "cpu": round(time.process_time() - c0, 3)}
        report["errors"] = [{"dataset": e.unit_id, "error_class": e.error_class, "message": e.message}
                            for e in errors]
        write_errors(tmp / ERRORS, errors)
        atomic.write_json(tmp / "filter_report.json", report)
        manifest = manifests.finished(manifests.started("filter", chash, cfg.as_dict(), inputs),
                                      "partial" if errors else "done", counts={**tot, "n_errors": len(errors)},
                                      seconds=report["seconds"])
        outputs.write_listing_manifest(tmp, manifest)
    return report


def _chunk_totals(datasets: dict) -> dict:
    """Full-chunk fractions over all output datasets (each at its own H)."""
    ch = [d["chunk"] for d in datasets.values() if d.get("chunk")]
    src = sum(d["frames_scored"] for d in datasets.values() if d.get("chunk"))
    out = sum(d["frames_out"] for d in datasets.values() if d.get("chunk"))
    return {"H": sorted({c["H"] for c in ch}),
            "full_chunk_fraction_source": sum(c["full_chunk_frames_source"] for c in ch) / src if src else None,
            "full_chunk_fraction_out": sum(c["full_chunk_frames_out"] for c in ch) / out if out else None}
