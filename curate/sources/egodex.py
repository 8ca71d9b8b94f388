"""EgoDex reader: ``{part}/{task}/{i}.hdf5`` + ``{i}.mp4``, paired by stem.

Layout and attribute semantics from FORMATS.md (third-party loaders; no real EgoDex
file was available here — the fixtures follow that description).

* Parts: every sub-folder of the root (``part1..part5``, ``test``, ``extra``), or the
  ``options.parts`` allow-list. ``split`` = 'test' for the ``test`` part, else 'train';
  ``cfg.splits`` filters (``'*'`` = all).
* ``source_id`` = ``"part/task/i"``; ``video_path`` = ``"part/task/i.mp4"``.
* Instruction (root attributes, str or bytes, UTF-8): if ``llm_type == 'reversible'``:
  ``llm_description`` when ``which_llm_description == '1'`` else ``llm_description2``;
  otherwise ``llm_description``. Missing, empty, non-UTF-8 or containing
  "description unavailable" (case-insensitive) -> :class:`MissingInstruction`.
* Required HDF5 groups: ``transforms/`` (non-empty) and ``camera/``; a file without them is a
  :class:`BadMetadata` listing error.
* ``n_source_frames`` = length of ``transforms/camera`` (else the first transforms
  dataset); ``source_fps`` = ``options.source_fps`` (default 30, EgoDex's rate; the
  decoder checks it against the container). ``width``/``height`` from the container
  only with ``options.probe: true`` (default false: listing opens only the HDF5).
* ``labels``: ``egodex_task``, ``environment``, ``object``, ``llm_type``, ``part``.
* :meth:`frame_data`: ``frame_index`` (int64), ``transforms/<joint>`` as
  ``fixed_size_list<float32>[16]`` (the 4×4 pose flattened row-major) for every
  dataset under ``transforms/`` (or ``options.joints``), and ``confidences/<joint>``
  (float32) where present with the same length.
"""
from __future__ import annotations

import math
import os
from typing import Iterator

import numpy as np

from curate.paths import safe_join
from curate.requires import need
from curate.sources._files import FileReaderBase
from curate.sources.base import EpisodeRef, ListingError
from curate.sources.errors import BadMetadata, MissingInstruction, MissingMetadata, MissingVideo, SourceError
from curate.video import probe_video


def _attr(attrs, key: str, path: str) -> str | None:
    if key not in attrs:
        return None
    v = attrs[key]
    if isinstance(v, np.ndarray) and v.shape == ():
        v = v[()]
    if isinstance(v, (bytes, np.bytes_)):
        try:
            v = bytes(v).decode("utf-8")
        except UnicodeDecodeError as e:
            raise MissingInstruction(f"{path}: attribute {key!r} is not valid UTF-8 ({e})") from e
    return str(v)


def choose_instruction(attrs, path: str = "<hdf5>") -> str:
    llm_type = (_attr(attrs, "llm_type", path) or "").strip()
    which = (_attr(attrs, "which_llm_description", path) or "1").strip()
    key = "llm_description"
    if llm_type == "reversible" and which != "1":
        key = "llm_description2"
    text = _attr(attrs, key, path)
    if text is None or not text.strip():
        raise MissingInstruction(f"{path}: no instruction (root attribute {key!r} missing or empty)")
    if "description unavailable" in text.lower():
        raise MissingInstruction(f"{path}: instruction is {text!r}")
    return text.strip()


REQUIRED_GROUPS = ("transforms", "camera")  # per-frame poses; camera intrinsics


class EgoDexReader(FileReaderBase):
    family = "egodex"
    default_probe = False

    requires = ("h5py",)  # EgoDex metadata is HDF5 (the 'egodex' extra)

    def __init__(self, cfg):
        need(*self.requires)  # said before any listing
        super().__init__(cfg)

    def list_episodes(self) -> Iterator[EpisodeRef | ListingError]:
        import h5py

        if not os.path.isdir(self.root):
            yield ListingError(self.cfg.name, "MissingMetadata", f"{self.root}: source root does not exist")
            return
        allow = self.cfg.options.get("parts")
        parts = sorted(d for d in os.listdir(self.root) if os.path.isdir(os.path.join(self.root, d)))
        if allow:
            parts = [p for p in parts if p in set(allow)]
        want = set(self.cfg.splits)
        sfps = float(self.cfg.options.get("source_fps", 30.0))
        n_ok = 0
        for part in parts:
            split = "test" if part == "test" else "train"
            if "*" not in want and split not in want:
                continue
            for task in sorted(os.listdir(os.path.join(self.root, part))):
                tdir = os.path.join(self.root, part, task)
                if not os.path.isdir(tdir):
                    continue
                files = os.listdir(tdir)
                stems = {os.path.splitext(f)[0] for f in files if f.endswith((".hdf5", ".mp4"))}
                for stem in sorted(stems, key=lambda s: (not s.isdigit(), int(s) if s.isdigit() else 0, s)):
                    sid = f"{part}/{task}/{stem}"
                    uid = f"{self.cfg.name}:{sid}"
                    try:
                        h5rel, mp4rel = f"{sid}.hdf5", f"{sid}.mp4"
                        h5 = safe_join(self.root, h5rel, resolved_root=self._rroot)
                        mp4 = safe_join(self.root, mp4rel, resolved_root=self._rroot)
                        if not h5.is_file():
                            raise MissingMetadata(f"{h5}: missing (video {mp4rel} has no HDF5)")
                        if not mp4.is_file():
                            raise MissingVideo(f"{mp4}: missing (HDF5 {h5rel} has no video)")
                        try:
                            f = h5py.File(h5, "r")
                        except OSError as e:
                            raise BadMetadata(f"{h5}: unreadable HDF5 ({e})") from e
                        with f:
                            missing = [g + "/" for g in REQUIRED_GROUPS
                                       if not (g in f and isinstance(f[g], h5py.Group) and len(f[g]))]
                            if missing:
                                raise BadMetadata(f"{h5}: missing the group(s) {', '.join(missing)} an EgoDex "
                                                  "file has (transforms/<joint> poses, camera/intrinsic)")
                            text = choose_instruction(f.attrs, str(h5))
                            g = f["transforms"]
                            ds = g["camera"] if "camera" in g else g[sorted(g)[0]]
                            n = int(ds.shape[0])
                            labels = {"egodex_task": _attr(f.attrs, "task", str(h5)) or task,
                                      "environment": _attr(f.attrs, "environment", str(h5)),
                                      "object": _attr(f.attrs, "object", str(h5)),
                                      "llm_type": _attr(f.attrs, "llm_type", str(h5)), "part": part}
                        w = h = None
                        fps = sfps
                        if self.probe:
                            vi = probe_video(mp4)
                            w, h = vi.width, vi.height
                            fps = vi.fps or sfps
                        n_ok += 1
                        yield EpisodeRef(dataset=self.cfg.name, format="egodex", source_id=sid, episode_index=None,
                                         task=text, source_fps=fps, n_source_frames=n, camera=None,
                                         video_path=mp4rel, from_timestamp=0.0, to_timestamp=None, width=w, height=h,
                                         split=split, embodiment=self.cfg.embodiment or "human_hands", labels=labels,
                                         data_path=h5rel)
                    except SourceError as e:
                        yield ListingError(uid, type(e).__name__, str(e))
        if n_ok == 0:
            yield ListingError(self.cfg.name, "EmptySource", f"{self.root}: no EgoDex episodes listed")

    def frame_data(self, ep: EpisodeRef):
        import h5py
        import pyarrow as pa

        rel = ep.data_path or ep.source_id + ".hdf5"
        p = safe_join(self.root, rel, resolved_root=self._rroot)
        try:
            f = h5py.File(p, "r")
        except OSError as e:
            raise BadMetadata(f"{p}: unreadable HDF5 ({e})") from e
        joints = self.cfg.options.get("joints")
        cols: dict = {}
        with f:
            g = f.get("transforms")
            if g is None:
                return None
            names = [j for j in (joints or sorted(g)) if j in g]
            n = None
            for j in names:
                a = np.asarray(g[j], dtype=np.float32)
                if a.ndim != 3 or a.shape[1:] != (4, 4):
                    raise BadMetadata(f"{p}: transforms/{j} has shape {a.shape}, expected (N, 4, 4)")
                n = a.shape[0] if n is None else n
                if a.shape[0] != n:
                    raise BadMetadata(f"{p}: transforms/{j} has {a.shape[0]} frames, others {n}")
                cols[f"transforms/{j}"] = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), 16)
            c = f.get("confidences")
            if c is not None:
                for j in names:
                    if j in c and c[j].shape == (n,):
                        cols[f"confidences/{j}"] = pa.array(np.asarray(c[j], dtype=np.float32))
        if not cols:
            return None
        return pa.table({"frame_index": pa.array(np.arange(n), pa.int64()), **cols})
