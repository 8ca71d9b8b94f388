"""The frame store: resampled, resized episode frames in WebDataset shards.

One tar per ingest unit (``frames/<unit>.tar``), one sample per episode (key =
``episode_key``, which has no dots):

* ``<key>.json``  — episode_key, dataset, task_key, fps, n_frames, width, height, and
  per resampled frame its ``source_index`` and ``timestamp`` (seconds in the episode);
* ``<key>.frames.safetensors`` — ``jpeg`` (uint8, the JPEG files concatenated) and
  ``offsets`` (int64 [n_frames + 1]): frame i is ``jpeg[offsets[i]:offsets[i+1]]``.

JPEG keeps the store ~10× smaller than raw pixels (paper scale: ~10M frames at 256²);
encoding is deterministic, and tar headers carry no time or owner, so a rerun writes
byte-identical shards. The layout is described in ``schemas/framestore.schema.json``.
"""
from __future__ import annotations

import io
import json
import os
import tarfile
from pathlib import Path
from typing import Iterator

import numpy as np

from .errors import FrameStoreError


class ShardReadError(FrameStoreError, tarfile.ReadError):
    """A shard that is not a readable tar (still a ``tarfile.ReadError`` for callers)."""


def _tarinfo(name: str, size: int) -> tarfile.TarInfo:
    ti = tarfile.TarInfo(name)
    ti.size, ti.mtime, ti.mode, ti.uid, ti.gid, ti.uname, ti.gname = size, 0, 0o644, 0, 0, "", ""
    return ti


class ShardWriter:
    """Writes samples into one tar (the caller makes the file atomic)."""

    def __init__(self, path: str | Path):
        self._tar = tarfile.open(path, "w", format=tarfile.USTAR_FORMAT)

    def add(self, key: str, members: dict[str, bytes]) -> None:
        if "." in key or "/" in key:
            raise ValueError(f"sample key {key!r} must not contain dots or slashes")
        for ext, data in members.items():
            self._tar.addfile(_tarinfo(f"{key}.{ext}", len(data)), io.BytesIO(data))

    def close(self) -> None:
        self._tar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class JpegAccumulator:
    """Collects frames as JPEG bytes while an episode streams through (memory ∝ bytes)."""

    def __init__(self, quality: int = 95):
        self.quality = quality
        self.chunks: list[bytes] = []
        self.source_index: list[int] = []
        self.timestamp: list[float] = []

    def add(self, image_rgb: np.ndarray, source_index: int, timestamp: float) -> None:
        import cv2

        ok, buf = cv2.imencode(".jpg", image_rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        self.chunks.append(buf.tobytes())
        self.source_index.append(int(source_index))
        self.timestamp.append(float(timestamp))

    def __len__(self) -> int:
        return len(self.chunks)

    def safetensors_bytes(self) -> bytes:
        import torch
        from safetensors.torch import save

        sizes = np.fromiter((len(c) for c in self.chunks), dtype=np.int64, count=len(self.chunks))
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        jpeg = np.frombuffer(b"".join(self.chunks), dtype=np.uint8).copy()
        return save({"jpeg": torch.from_numpy(jpeg), "offsets": torch.from_numpy(offsets)})


def decode_frames(frames_member: bytes, indices=None, where: str | os.PathLike | None = None) -> np.ndarray:
    """``<key>.frames.safetensors`` bytes → uint8 RGB frames [n, H, W, 3]. Corrupt bytes raise
    :class:`~curate.errors.FrameStoreError` naming ``where`` (the shard) and the frame."""
    import cv2
    from safetensors.numpy import load

    def bad(why: str) -> FrameStoreError:
        return FrameStoreError("corrupt frame-store sample", where if where is not None else "<frames member>", why)

    try:
        d = load(bytes(frames_member))
        jpeg, offsets = d["jpeg"], d["offsets"]
    except Exception as exc:  # SafetensorError, KeyError: the member's header is damaged
        raise bad(f"frames.safetensors unreadable ({type(exc).__name__}: {exc})") from exc
    if (jpeg.ndim != 1 or offsets.ndim != 1 or len(offsets) == 0 or offsets[0] != 0
            or offsets[-1] != len(jpeg) or np.any(np.diff(offsets) < 0)):
        raise bad(f"frame offsets do not fit the {len(jpeg)} JPEG bytes")
    idx = range(len(offsets) - 1) if indices is None else indices
    out = []
    for i in idx:
        img = cv2.imdecode(jpeg[offsets[i]:offsets[i + 1]], cv2.IMREAD_COLOR)
        if img is None:
            raise bad(f"frame {i}: JPEG data does not decode")
        out.append(img[:, :, ::-1])
    if out and any(o.shape != out[0].shape for o in out):
        raise bad("frames of different sizes")
    return np.stack(out) if out else np.zeros((0, 0, 0, 3), np.uint8)


def _ustar_members(data) -> list[tuple[str, int, int]] | None:
    """(name, offset, size) of the regular files of a plain ustar archive in ``data``, or None
    when it uses anything else (pax / GNU long-name headers, base-256 sizes): those go
    through :mod:`tarfile`. Header checksums are verified, as tarfile does."""
    out, off, n = [], 0, len(data)
    while off + 512 <= n:
        hdr = data[off:off + 512]  # bytes (mmap and bytes slices both are)
        if hdr.count(0) == 512:            # end-of-archive blocks
            return out
        try:
            size = int(hdr[124:136].rstrip(b"\0 ") or b"0", 8)
            chk = int(hdr[148:156].rstrip(b"\0 "), 8)
        except ValueError:
            return None
        if chk != sum(hdr[:148]) + 256 + sum(hdr[156:]):
            raise tarfile.ReadError(f"bad tar header checksum at byte {off}")
        kind = hdr[156:157]
        if kind not in (b"0", b"\0", b"5"):
            return None
        name = hdr[:100].split(b"\0", 1)[0]
        if hdr[257:262] == b"ustar" and hdr[345] != 0:
            name = hdr[345:500].split(b"\0", 1)[0] + b"/" + name
        if kind != b"5":
            if off + 512 + size > n:
                raise tarfile.ReadError(f"tar member {name!r} truncated")
            out.append((name.decode("utf-8"), off + 512, size))
        off += 512 + (size + 511) // 512 * 512
    return out if off >= n else None


def _group(members: Iterator[tuple[str, bytes]]) -> Iterator[dict[str, bytes]]:
    current: dict[str, bytes] | None = None
    for name, data in members:
        key, ext = name.rsplit("/", 1)[-1].split(".", 1)
        if current is None or current["__key__"] != key:
            if current is not None:
                yield current
            current = {"__key__": key}
        current[ext] = data
    if current is not None:
        yield current


def iter_samples(shard: str | Path) -> Iterator[dict[str, bytes]]:
    """Group a tar's members by key, in file order: {"__key__": key, ext: bytes, ...}.

    The shards curate writes are plain ustar; those are walked header by header over a
    memory map (3–5× faster than :mod:`tarfile`: training's data stream reads every shard
    once per epoch). A truncated or corrupt shard raises
    :class:`~curate.errors.FrameStoreError` naming the shard file.
    """
    import mmap

    try:
        with open(shard, "rb") as f:
            if os.fstat(f.fileno()).st_size == 0:
                raise tarfile.ReadError("empty file")
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                members = _ustar_members(mm)
                if members is not None:
                    yield from _group((name, mm[o:o + n]) for name, o, n in members)
                    return
        yield from tarfile_samples(shard)
    except FrameStoreError:
        raise
    except (tarfile.TarError, ValueError, UnicodeDecodeError, EOFError) as exc:
        what = "truncated frame-store shard" if "truncated" in str(exc) or isinstance(exc, EOFError) \
            else "corrupt frame-store shard"
        raise ShardReadError(what, shard, str(exc) or type(exc).__name__) from exc


def tarfile_samples(shard: str | Path) -> Iterator[dict[str, bytes]]:
    """:func:`iter_samples` through :mod:`tarfile` (any tar format; the reference reader)."""
    with tarfile.open(shard, "r") as tar:
        yield from _group((m.name, tar.extractfile(m).read()) for m in tar if m.isfile())


def read_episode(frames_dir: str | Path, shard: str, episode_key: str) -> tuple[dict, np.ndarray]:
    """(metadata json, frames [T, H, W, 3]) of one episode in the frame store."""
    path = Path(frames_dir) / shard
    for s in iter_samples(path):
        if s["__key__"] == episode_key:
            return sample_meta(s, path), decode_frames(s["frames.safetensors"], where=path)
    raise KeyError(f"episode {episode_key} not in {shard}")


def iter_catalog_episodes(ingest_dir: str | Path, rows) -> Iterator[tuple[dict, np.ndarray]]:
    """(catalog row, frames [T, H, W, 3]) of each ``episodes.parquet`` row's episode, each shard of
    ``<ingest_dir>/frames`` read once; shards in name order, episodes in file order."""
    by_shard: dict[str, dict[str, dict]] = {}
    for r in rows:
        by_shard.setdefault(r["frames_shard"], {})[r["episode_key"]] = r
    for shard in sorted(by_shard):
        path = Path(ingest_dir) / "frames" / shard
        for s in iter_samples(path):
            r = by_shard[shard].get(s["__key__"])
            if r is not None:
                yield r, decode_frames(s["frames.safetensors"], where=path)


def sample_meta(sample: dict, shard: str | os.PathLike) -> dict:
    """The ``<key>.json`` member of a sample, or FrameStoreError naming the shard."""
    try:
        meta = json.loads(sample["json"])
        if not isinstance(meta, dict):
            raise ValueError("not an object")
        return meta
    except (KeyError, UnicodeDecodeError, ValueError) as exc:
        raise FrameStoreError("corrupt frame-store sample", shard,
                              f"{sample.get('__key__')}.json unreadable ({type(exc).__name__}: {exc})") from exc
