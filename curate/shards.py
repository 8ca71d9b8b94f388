"""Training shards: WebDataset tars of encoded value windows (``<encode>/shards/``).

One sample per window; key ``<episode_key>_<anchor:06d>_<pattern initial>`` (no dots):

* ``<key>.latents.safetensors`` — ``cur`` and ``fut``: the current and future VAE latents,
  each ``[C, 1, h, w]`` (dtype from ``encode.latent_dtype``, bf16 by default), and ``pix``, the
  window's anchor frame uint8 ``[R, R', 3]`` (after an augmented copy's shift), when the
  recipe's model reads pixels (``model.arch.value_pixels``);
* ``<key>.json`` — ``episode_key``, ``dataset``, ``anchor``, ``T`` (frames of the resampled
  episode), ``values`` (h+1 floats: prefix + chunk, after rewinding), ``pattern``, ``clip``
  (the 2h+1 frame indices that were encoded), ``task_key``, ``label_source``
  (``time`` | ``progress_labels``).

Shards are bounded (``encode.shard_max_samples`` / ``encode.shard_max_mb``), written
atomically, named ``<unit>-<n:05d>.tar``; ``shards/index.json`` lists them with their
sample counts (written by the stage's finalize). The format is in ``schemas/shard.schema.json``.
Readable by ``webdataset.WebDataset`` and ``ray.data.read_webdataset``; :func:`decode_sample`
turns a raw sample (member name -> bytes) into tensors.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import torch

from . import atomic
from .framestore import ShardWriter, iter_samples

LATENTS = "latents.safetensors"


def sample_key(episode_key: str, anchor: int, pattern: str, copy: int = 0) -> str:
    """One window's shard key; augmented copies (``encode.copies``) add their index."""
    return f"{episode_key}_{int(anchor):06d}_{pattern[0]}" + (f"{int(copy)}" if copy else "")


def encode_sample(cur: torch.Tensor, fut: torch.Tensor, meta: dict, dtype=torch.bfloat16,
                  pix: torch.Tensor | None = None) -> dict[str, bytes]:
    from safetensors.torch import save

    t = {"cur": cur.to(dtype).contiguous(), "fut": fut.to(dtype).contiguous()}
    if pix is not None:
        t["pix"] = pix.to(torch.uint8).contiguous()
    return {LATENTS: save(t), "json": json.dumps(meta, sort_keys=True).encode()}


def decode_sample(sample: dict) -> dict:
    """Raw sample (``{'latents.safetensors': bytes, 'json': bytes | dict, ...}``) -> tensors fp32 + meta."""
    from safetensors.torch import load

    raw = sample[LATENTS]
    if isinstance(raw, dict):  # already decoded by a reader
        t = raw
    else:
        t = load(bytes(raw))
    meta = sample["json"]
    if isinstance(meta, (bytes, bytearray)):
        meta = json.loads(meta)
    elif isinstance(meta, str):
        meta = json.loads(meta)
    out = {"cur": t["cur"].float(), "fut": t["fut"].float(),
           "values": torch.tensor(meta["values"], dtype=torch.float32), "meta": meta}
    if "pix" in t:
        out["pix"] = t["pix"]
    return out


class BoundedShardWriter:
    """Writes ``<dir>/<prefix>-00000.tar``, ``-00001.tar`` … rolling over at a size bound.

    Each tar is written under a temporary name and renamed when complete (atomic).
    """

    def __init__(self, out_dir: str | Path, prefix: str, max_samples: int = 1000, max_bytes: int = 256 << 20):
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.prefix, self.max_samples, self.max_bytes = prefix, int(max_samples), int(max_bytes)
        self.done: list[dict] = []  # {"shard": name, "samples": n, "bytes": b}
        self._ctx = self._writer = None
        self._n = self._bytes = 0

    def _open(self) -> None:
        name = f"{self.prefix}-{len(self.done):05d}.tar"
        self._name = name
        self._ctx = atomic.atomic_path(self.dir / name)
        tmp = self._ctx.__enter__()
        self._writer = ShardWriter(tmp)
        self._n = self._bytes = 0

    def _close(self, ok: bool = True) -> None:
        if self._writer is None:
            return
        self._writer.close()
        if ok:
            self._ctx.__exit__(None, None, None)
            self.done.append({"shard": self._name, "samples": self._n, "bytes": self._bytes})
        else:
            self._ctx.__exit__(RuntimeError, RuntimeError("aborted"), None)
        self._writer = self._ctx = None

    def add(self, key: str, members: dict[str, bytes]) -> None:
        size = sum(len(v) + 1024 for v in members.values())  # + tar headers / padding
        if self._writer is not None and (self._n >= self.max_samples or self._bytes + size > self.max_bytes):
            self._close()
        if self._writer is None:
            self._open()
        self._writer.add(key, members)
        self._n += 1
        self._bytes += size

    def close(self) -> list[dict]:
        self._close()
        return self.done

    def abort(self) -> None:
        try:
            self._close(ok=False)
        except Exception:
            pass

    def __enter__(self):
        return self

    def __exit__(self, et, ev, tb):
        if et is None:
            self.close()
        else:
            self.abort()


def read_index(encode_dir: str | Path) -> list[dict]:
    return json.loads((Path(encode_dir) / "shards" / "index.json").read_text())["shards"]


def shard_paths(encode_dir: str | Path) -> list[Path]:
    d = Path(encode_dir) / "shards"
    return [d / s["shard"] for s in read_index(encode_dir)]


def iter_decoded(shard: str | Path) -> Iterator[dict]:
    for s in iter_samples(shard):
        d = decode_sample(s)
        d["key"] = s["__key__"]
        yield d
