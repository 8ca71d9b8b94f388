"""Cut LeRobot v3.0 datasets out of existing sources without re-encoding (``curate filter``).

Vectorised throughout (numpy / pyarrow; no per-frame Python): a 10M-frame source is
handled in seconds. Three pieces:

* run selection (min length, gap bridging, tail extension) lives in :mod:`.runs`;
* sources (:class:`LeRobotV30Source`, :class:`LeRobotV21Source`, :class:`VideoFileSource`)
  — one interface over the families: per source episode its length, task, per video key
  the source file and the episode's ``from_timestamp`` in it, and the per-frame data rows;
* :func:`write_cut` — writes a LeRobot v3.0 dataset whose episodes are segments
  ``[a, b)`` (source frames) of source episodes: data rows taken from the source with
  ``index`` / ``episode_index`` / ``frame_index`` / ``timestamp`` / ``task_index``
  rebuilt, video entries pointing into the source files (hard-linked, copied where the
  filesystem refuses: ``from_timestamp = source from + a/fps``), ``meta/`` complete.

Stats (``meta/stats.json`` and the per-episode ``stats/*`` columns) are recomputed over
what was kept: numeric features exactly per episode (min/max/mean/std/count and the
q01…q99 quantiles — for segments longer than :data:`QUANTILE_ROWS` frames the quantiles
come from that many evenly spaced frames), the global ones aggregated from the episodes the way
lerobot aggregates (count-weighted mean, pooled variance, min/max, count-weighted
quantiles); ``timestamp``/``frame_index``/``index``/… in closed form. Video stats are
**carried over** from the source episode (v3.0 ``stats/{key}/*``, v2.1
``episodes_stats.jsonl``) with ``count`` set to the segment length; where the source
has none (video files, or a source without them) they are computed by decoding up to
:data:`VIDEO_STAT_FRAMES` evenly spaced kept frames per segment.

The code lives in modules named for what each owns; this module is their entry point and
re-exports every name, so ``from curate.lerobot import cut; cut.X`` keeps working:

* :mod:`.cut_common` — layout names, stats constants, :class:`CutError`, :func:`expand_segments`;
* :mod:`.cut_sources` — :class:`CutSource`, :func:`open_lerobot`, :func:`video_source`, :func:`source_file`,
  :class:`SourceEscape`, :func:`link_or_copy`;
* :mod:`.cut_stats` — per-segment stats, quantiles, :func:`aggregate`, decoded video stats;
* :mod:`.cut_write` — :func:`write_cut` and :class:`CutResult`;
* :mod:`.cut_merge` — :func:`link_tree`, :func:`merge_sources`.
"""
from __future__ import annotations

from .cut_common import (CODEBASE_VERSION, DATA_PATH, DEFAULT_COLUMNS, DEFAULT_FEATURES,  # noqa: F401
                         EPISODE_QUANTILE_BUDGET, EPISODES_PATH, GLOBAL_QUANTILE_ROWS, NUMERIC, QKEYS, QUANTILE_ROWS,
                         QUANTILES, STAT_KEYS, VIDEO_PATH, VIDEO_STAT_FRAMES, CutError, expand_segments)
from .cut_merge import link_tree, merge_sources  # noqa: F401
from .cut_sources import (CutSource, SourceEscape, VideoKey, _chunk_file, _data_features, _fps_int,  # noqa: F401
                          _open_v21, _open_v30, _read_json, _task_names, _video_stats_from_table, link_or_copy,
                          open_lerobot, probe_video_file, source_file, take_rows, video_source)
from .cut_stats import (_closed_form_stats, _decode_video_stats, _global_quantiles,  # noqa: F401
                        _segment_stats, aggregate, fill_non_finite)
from .cut_write import (_ARROW, CutResult, _arrow_type, _hf_feature, _list_array, _write_cut,  # noqa: F401
                        strict_stats_json, write_cut, write_sidecars)
