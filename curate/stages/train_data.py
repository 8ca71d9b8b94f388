"""The training data of ``curate train``: :func:`readable_shards` (the shards that can be read,
and an error row for each one that cannot), :class:`ShardStream` (the seeded, shuffled, rank-split
stream of encoded samples, resumable from a position) and :func:`collate` (samples → batch)."""
from __future__ import annotations

import tarfile
from pathlib import Path
from typing import Iterator

import numpy as np

from ..framestore import iter_samples
from ..stage import ErrorRow, StageError


def readable_shards(encode_dirs: list[Path]) -> tuple[list[Path], int, list[ErrorRow]]:
    """(shards, their samples, errors) of the encode folders' shard indexes. A shard that is
    missing, not a readable tar, or holds fewer samples than its index lists is left out with an
    error row (file and reason) instead of stopping the run mid-epoch; reading the tar headers
    costs a fraction of one epoch."""
    from ..shards import read_index, shard_paths  # why local: shards loads torch

    good, n, errors = [], 0, []
    for d in encode_dirs:
        for s, p in zip(read_index(d), shard_paths(d)):
            try:
                with tarfile.open(p) as tf:
                    got = sum(1 for m in tf.getmembers() if m.name.endswith(".json"))
                if got < int(s["samples"]):
                    raise ValueError(f"{got} samples, the shard index lists {s['samples']}")
            except (OSError, tarfile.TarError, ValueError) as exc:
                errors.append(ErrorRow.from_exception(s["shard"], "train", exc, item=str(p)))
                continue
            good.append(p)
            n += int(s["samples"])
    if not good:
        raise StageError("no readable training shards: " + "; ".join(f"{e.item}: {e.message}" for e in errors)
                         if errors else "no training shards (did `curate ingest` encode any window?)")
    return good, n, errors


class ShardStream:
    """Endless, seeded, shuffled stream of decoded samples over a list of shards.

    Epoch e: shards in the order ``rng(seed, e).permutation``, samples through a shuffle
    buffer seeded by (seed, e). ``position`` = (epoch, global samples consumed in the epoch).
    From a start position, rank r of ``world`` yields every ``world``-th sample of the global
    stream (offsets r, r + world, …), across epoch ends: every rank gets the same number of
    samples whatever the epoch size, so the global position after a step is well defined.
    """

    def __init__(self, shards: list[Path], seed: int, buffer: int = 2048, rank: int = 0, world: int = 1,
                 epoch_size: int | None = None):
        if not shards:
            raise StageError("no training shards (did `curate ingest` encode any window?)")
        self.shards, self.seed, self.buffer, self.rank, self.world = list(shards), int(seed), int(buffer), rank, world
        self._epoch_size = epoch_size

    @property
    def epoch_size(self) -> int:
        if self._epoch_size is None:  # not given (the shard index has it): count once
            self._epoch_size = sum(1 for sh in self.shards for _ in iter_samples(sh))
        return self._epoch_size

    def advance(self, epoch: int, pos: int, n: int) -> tuple[int, int]:
        """The position ``n`` samples after (epoch, pos)."""
        e, p = divmod(pos + n, self.epoch_size)
        return epoch + e, p

    def _epoch(self, epoch: int) -> Iterator[dict]:
        rng = np.random.default_rng([self.seed, epoch, 1])
        order = rng.permutation(len(self.shards))
        buf: list = []
        for i in order:
            for s in iter_samples(self.shards[i]):
                if len(buf) < self.buffer:
                    buf.append(s)
                    continue
                j = int(rng.integers(len(buf)))
                yield buf[j]
                buf[j] = s
        for j in rng.permutation(len(buf)):
            yield buf[j]

    def iterate(self, epoch: int = 0, pos: int = 0) -> Iterator[tuple[dict, int, int]]:
        """Yields (raw sample, epoch, position after it) from (epoch, pos) on, forever."""
        from ..shards import decode_sample  # why local: shards loads torch

        offset = 0  # samples of the global stream since the start position
        while True:
            k = 0
            n_epoch = 0
            for s in self._epoch(epoch):
                n_epoch += 1
                k += 1
                if k <= pos:
                    continue
                if offset % self.world == self.rank:
                    yield decode_sample(s), epoch, k
                offset += 1
            if n_epoch == 0:
                raise StageError("training shards hold no samples")
            epoch, pos = epoch + 1, 0


def collate(samples: list[dict], text_table: dict, text_len: int, h: int = 4) -> dict:
    """``prefix_exact`` marks rising windows whose prefix frame precedes the episode (value 0
    by definition, at inference too: ``model.prefix_keep_start`` never randomizes those);
    ``pix`` [B, R, R', 3] uint8 when every sample carries its anchor frame."""
    import torch

    from ..models.text import pad_embeddings  # why local: curate.models loads torch

    embs = [text_table[s["meta"]["task_key"]] for s in samples]
    text, lens = pad_embeddings(embs, text_len)
    exact = [s["meta"].get("pattern", "rising") == "rising" and int(s["meta"]["anchor"]) < h for s in samples]
    batch = {"cur": torch.stack([s["cur"] for s in samples]), "fut": torch.stack([s["fut"] for s in samples]),
             "values": torch.stack([s["values"] for s in samples]), "text": text, "text_lens": lens,
             "prefix_exact": torch.tensor(exact)}
    if all("pix" in s for s in samples):  # anchor frames, for a model.arch.value_pixels WVM
        batch["pix"] = torch.stack([s["pix"] for s in samples])
    return batch


