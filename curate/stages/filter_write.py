"""``curate filter``: writing one output dataset (cut or weights mode), ``--compact`` and its card
(:func:`write_dataset`, :func:`finish_dataset`); :mod:`.filter` runs them per dataset."""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..lerobot import card, cut, lineage, rabc, runs as chunk_runs, sidecars
from ..stage import StageError
from .filter_dropped import DROPPED, dataset_rows
from .filter_inputs import Prepared
from .filter_quality import MAX_LISTED, Quality
from .filter_rules import Decision, Rule, _honoured

if TYPE_CHECKING:
    from .filter import FilterConfig

log = logging.getLogger("curate.stages.filter")


def _warn_skipped(name: str, root: str, skipped: list[dict]) -> None:
    """One line per entry of a source left out for resolving outside its root (at most MAX_LISTED)."""
    for s in skipped[:MAX_LISTED]:
        log.warning("filter: dataset %r: left out %s (resolves to %s, outside the source root %s)", name,
                    s["path"], s["resolves_to"], root)
    if len(skipped) > MAX_LISTED:
        log.warning("filter: dataset %r: %d more entries left out (see filter_report.json "
                    "datasets.%s.skipped_outside_root)", name, len(skipped) - MAX_LISTED, name)


def finish_dataset(root: Path, report: dict, ds: dict, cfg: FilterConfig, qdir: Path) -> None:
    """--compact (cut mode: videos by packet copy, sidecars re-stamped) and the dataset card."""
    from ..lerobot import compact  # why local: it loads PyAV (lerobot.writer); only --compact needs it

    if cfg.compact and report["mode"] == "cut":
        try:
            c = compact.compact_dataset(root)
        except compact.CompactError as e:
            raise DatasetFailed(f"--compact: {e}") from e
        compact.restamp_sidecars(root)
        ds["compact"] = c
        ds["bytes_linked"] = max(ds["bytes_linked"] - c["bytes_before"], 0)
        ds["bytes_remuxed"] = c["bytes_after"]
    elif cfg.compact:
        ds["note"] = "--compact applies to cut mode only (weights mode keeps the whole source)"
    card.write_card(root, report, ds, card.quality_provenance(qdir))


def carry_over(old: Path, tmp: Path, name: str, dropped: list) -> None:
    """Dataset ``name`` of the earlier output ``old`` into the new one ``tmp`` (hard links: the earlier
    folder stays whole until the new one replaces it); appends its ``dropped.parquet`` rows."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from ..lerobot.meta_writer import link_or_copy

    for src in sorted(p for p in (old / name).rglob("*") if p.is_file()):
        link_or_copy(src, tmp / name / src.relative_to(old / name))
    t = pq.read_table(old / DROPPED).replace_schema_metadata(None)
    dropped.append(t.filter(pc.equal(t.column("dataset"), name)))


class DatasetFailed(Exception):
    """One output dataset could not be written (a step after the cut: ``--compact``)."""


def dataset_error(p: Prepared, e: BaseException) -> str:
    """The one-line reason of a dataset left out: names the dataset and, for a cut error, its source root."""
    if isinstance(e, cut.CutError):
        return f"dataset {p.name!r} ({p.src.root}): {e}"
    return f"dataset {p.name!r}: {e}"


def _sidecar_names(value) -> list[str]:
    return list(sidecars.ALL if value is not None else (sidecars.PROGRESS_ALIAS, sidecars.WEIGHTS, sidecars.LINEAGE))


def _lineage(p: Prepared, q: Quality, qrows: np.ndarray) -> dict:
    """Lineage of output rows taken from quality rows ``qrows``."""
    ep_src = np.full(len(q.key), -1, np.int64)
    ep_src[p.q_eps] = p.src.ep_index[p.src_pos]
    return lineage.build(qrows, q.row_ep, q.frame, q.dataset, q.key, ep_src, q.index_col, p.spec["lineage_sources"])


def write_dataset(root: Path, p: Prepared, q: Quality, dec: Decision, rule: Rule, mode: str,
                   cfg: FilterConfig, prov: dict, dropped: list) -> dict:
    """One output dataset; appends its ``dropped.parquet`` rows (:mod:`.filter_dropped`) to ``dropped``."""
    keep, weight = dec.keep, dec.weight
    src = p.src
    q_eps = p.q_eps
    starts, lens = q.ep_start[q_eps], q.ep_len[q_eps]
    rows, row_e, row_off = cut.expand_segments(starts, lens)  # quality rows of this dataset, in output order
    n_frames = int(lens.sum())
    rep: dict[str, Any] = {"source_root": str(src.root), "source_format": src.family, "output": p.name,
                           "frames_source": int(src.ep_length.sum()), "frames_scored": n_frames,
                           "episodes_source": int(src.n_episodes), "episodes_scored": int(len(q_eps)),
                           "bytes_reencoded": 0}
    if p.spec.get("sources"):
        rep["merged_from"] = list(p.spec["sources"])
    value = q.value[rows] if q.value is not None else None
    t0 = time.monotonic()
    if mode == "cut":
        k = keep[rows]
        ep_end = np.cumsum(lens)
        min_run = cfg.min_run if cfg.min_run is not None else p.action_chunk
        runs = chunk_runs.chunk_safe_runs(row_e, k, ep_end, min_run, cfg.merge_gap, cfg.extend)
        ep_row0 = np.concatenate([[0], ep_end[:-1]]).astype(np.int64)
        seg_q = runs.episode
        seg_a = runs.start - ep_row0[seg_q]
        seg_b = runs.end - ep_row0[seg_q]
        out_rows, _, _ = cut.expand_segments(runs.start, runs.end - runs.start)
        in_out = np.zeros(len(rows), bool)
        in_out[out_rows] = True
        dropped.append(dataset_rows(p.name, rows, row_e, in_out, dec, rule, mode, int(min_run), q.dataset, q.key,
                                    src.ep_index[p.src_pos], p.q_eps, q.frame))
        rep.update(frames_kept_by_rule=int(k.sum()), runs_dropped_short=runs.n_short,
                   frames_dropped_short=runs.short_frames, min_run=int(min_run), gaps_bridged=runs.n_bridged,
                   frames_bridged=runs.bridged_frames, frames_extended=runs.extended_frames,
                   chunk=chunk_runs.chunk_summary(lens, runs.end - runs.start, p.action_chunk))
        if len(seg_q) == 0:
            raise StageError(f"dataset {p.name!r}: the rule keeps no run of >= {min_run} frames (--min-run; "
                             f"default the action chunk H={p.action_chunk}); nothing to write")
        w_out = k[out_rows].astype(np.float32)
        rp, rep["rabc"] = rabc.for_rule(w_out, runs.end - runs.start, p.action_chunk, continuous=False)
        rep["honoured_by"] = _honoured(mode, p.action_chunk, int((w_out == 0).sum()))
        res = cut.write_cut(root, src, p.src_pos[seg_q], seg_a, seg_b, rabc_progress=rp,
                            progress_meta={"curate.progress": {**rep["rabc"], "honoured_by": rep["honoured_by"]}},
                            row_weight=w_out,
                            row_progress=None if value is None else value[out_rows], allow_link=cfg.hardlink,
                            provenance=prov, lineage=_lineage(p, q, rows[out_rows]))
        rep.update(frames_out=res.frames, frames_dropped=rep["frames_source"] - res.frames,
                   episodes_out=res.episodes, episodes_with_kept_frames=int(len(np.unique(seg_q))),
                   episodes_dropped=int(src.n_episodes - len(np.unique(seg_q))), tasks_out=res.tasks,
                   bytes_linked=res.bytes_linked, bytes_copied=res.bytes_copied, files_linked=res.files_linked,
                   files_copied=res.files_copied, video_files=res.video_files, data_files=res.data_files,
                   sidecars=_sidecar_names(value), phases=res.phases)
    else:  # weights: the whole source, sidecars over the scored frames
        w = weight[rows]
        dropped.append(dataset_rows(p.name, rows, row_e, w > 0, dec, rule, mode, None, q.dataset, q.key,
                                    src.ep_index[p.src_pos], p.q_eps, q.frame))
        rep["chunk"] = chunk_runs.chunk_summary(lens, lens, p.action_chunk)
        rp, rep["rabc"] = rabc.for_rule(w, lens, p.action_chunk, continuous=rule.continuous)
        rep["honoured_by"] = _honoured(mode, p.action_chunk, int((w == 0).sum()))
        if rule.continuous:
            rep["honoured_by"]["warning"] = ("AWR weights: released lerobot trains on every frame at full weight "
                                             "unless RA-BC is on; RA-BC's weights follow the AWR weights' order, "
                                             "not their ratios (see rabc.agreement)")
        pmeta = {"curate.progress": {**rep["rabc"], "honoured_by": rep["honoured_by"]}}
        rep["weight_mean"] = float(w.mean()) if len(w) else None
        rep["weight_zero_frames"] = int((w == 0).sum())
        if src.family == "lerobot-v3.0":
            counts = cut.link_tree(src.root, root, cfg.hardlink)
            _warn_skipped(p.name, src.root, counts["skipped_outside_root"])
            dfi = src.ep_global_from
            index = dfi[p.src_pos][row_e] + row_off
            ep_index = src.ep_index[p.src_pos][row_e]
            sc = cut.write_sidecars(root, index, ep_index, row_off, value, w, prov, lineage=_lineage(p, q, rows),
                                    rabc_progress=rp, progress_meta=pmeta)
            rep.update(frames_out=rep["frames_source"], episodes_out=int(src.n_episodes), frames_dropped=0,
                       episodes_dropped=0, sidecars=sc, **counts)
        else:
            seg_a = np.zeros(len(q_eps), np.int64)
            seg_b = lens.astype(np.int64)
            res = cut.write_cut(root, src, p.src_pos, seg_a, seg_b, row_weight=w, row_progress=value,
                                allow_link=cfg.hardlink, provenance=prov, lineage=_lineage(p, q, rows),
                                rabc_progress=rp, progress_meta=pmeta)
            rep.update(frames_out=res.frames, episodes_out=res.episodes, frames_dropped=0, episodes_dropped=0,
                       bytes_linked=res.bytes_linked, bytes_copied=res.bytes_copied, files_linked=res.files_linked,
                       files_copied=res.files_copied, video_files=res.video_files, data_files=res.data_files,
                       sidecars=_sidecar_names(value))
            if rep["frames_out"] < rep["frames_source"]:
                rep["note"] = "only the scored episodes of this source are written"
    rep["seconds"] = round(time.monotonic() - t0, 3)
    return rep
