"""WVM inference: per-frame values of whole episodes (docs/architecture.md; paper §3.2 + Appendix A).

Importable without Ray (training's validation hook uses :func:`score_episode`).

Windows and chaining
--------------------
Windows are anchored at :func:`curate.value.windows.score_anchors` (stride ``s`` < h+1,
default 1). The window at anchor ``t`` predicts the value chunk v[t-h+1 … t] from the
clip's current latent, the task text and a *prefix value*: the current estimate of frame
t-h (:meth:`OverlapAverager.prefix`, 0 at the start; :attr:`EpisodeInput.prefix` replaces it
with given values, to measure what chaining costs). Every frame's value is the average
of all window predictions that cover it. The prefix chains windows within an episode:
window k+1 cannot start before window k is done.

What can be batched
-------------------
Only the value stream depends on the prefix. The VAE window encoding and the video stream
(:meth:`WVM.build_cache`: per-layer current-video keys/values + value text keys/values)
depend on the frames and text alone, so for each episode they are computed ahead in
*blocks* of ``block`` consecutive windows (one VAE call and one video-stream call per
block). The text half of the video stream (both streams' per-layer text cross-attention
keys/values, :meth:`WVM.text_kv`) depends on the instruction alone: it is computed once per
task (one row) and broadcast over every window of every episode with that task
(``text_cache_mb`` bounds the tasks kept beyond those in flight; ``text_cache=False``
recomputes it for every block, the reference path the tests compare with). The chained value stream runs one window per episode per step, with ``batch_size``
episodes in flight: each step gathers the next window of every active episode, runs the
Euler steps for all of them and all ``samples`` noise draws at once on the cached video
keys/values, adds the chunks to each episode's :class:`OverlapAverager`, and a slot whose
episode ends is refilled with the next episode at once (continuous batching).

Determinism
-----------
The initial noise of (episode_key, anchor, sample) comes from its own generator seeded
from ``(seed, episode_key, anchor, sample)``: it does not depend on which other episodes
share the batch, on the batch size or on ``samples``' order of draws.

Bit-identity across batch sizes also needs every kernel to compute a row independently of
the other rows. CPU BLAS does not promise that (measured: an ``nn.Linear`` row differs in
the last bit between M=1, 5 and 40 rows, and the oneDNN 3D convolutions of the VAE differ
with the batch size). With ``exact=True`` (the default on CPU) every model call therefore
has shapes determined by one episode alone: blocks are encoded/cached per episode and the
value stream runs per episode (its ``samples`` rows), so values are bit-identical whatever
``batch_size`` is; the continuous batching then only schedules (blocks amortise the VAE
and the video stream, which dominate the cost). With ``exact=False`` (the default on
GPU) the blocks of all episodes that need one are concatenated into one video-stream call
(the VAE still encodes per episode block) and the value stream runs once per step for all slots: fastest, equal to exact mode up to
float rounding.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import torch

from ..models.text import pad_embeddings
from ..models.wvm_cache import TextKV, VideoCache
from . import encoding
from .windows import H as DEFAULT_H, OverlapAverager, clip_indices, score_anchors


# ----------------------------------------------------------------------------- window encoding
def _default_encode_windows(vae, frames: np.ndarray, anchors: np.ndarray, h: int, device=None,
                            dtype=None) -> torch.Tensor:
    """Paper-exact window encoding: the prefix + current frames o[t-h … t] of each window
    (clamped) → VAE → 2 latent frames; the prefix latent is discarded. [n, C, 1, hh, ww]."""
    T = len(frames)
    idx = np.stack([clip_indices(int(t), T, h)[: h + 1] for t in anchors])  # [n, h+1]
    x = torch.from_numpy(np.ascontiguousarray(frames[idx]))  # [n, h+1, H, W, 3] uint8
    p = next(vae.parameters())
    x = x.to(device or p.device).permute(0, 4, 1, 2, 3).to(dtype or p.dtype).div(127.5).sub(1.0)
    z = vae.encode(x)
    return z[:, :, 1:2]


def window_encoder() -> Callable:
    """The window-encoding function shared with ``curate encode``/training:
    ``curate.value.encoding.encode_current_windows(vae, frames, anchors, h, device=None)``, so
    scoring encodes windows exactly as training did (the benchmarks time it against the
    paper-exact per-window encoding above)."""
    return encoding.encode_current_windows


# ----------------------------------------------------------------------------- noise
def window_seed(seed: int, episode_key: str, anchor: int, sample: int) -> int:
    d = hashlib.sha256(f"{int(seed)}|{episode_key}|{int(anchor)}|{int(sample)}".encode()).digest()
    return int.from_bytes(d[:8], "little") & ((1 << 63) - 1)


def window_noise(seed: int, episode_key: str, anchor: int, samples: int, h: int) -> torch.Tensor:
    """Initial flow noise of one window, [samples, h] fp32 (CPU), one generator per sample."""
    out = torch.empty(samples, h)
    for s in range(samples):
        g = torch.Generator().manual_seed(window_seed(seed, episode_key, anchor, s))
        out[s] = torch.randn(h, generator=g)
    return out


# ----------------------------------------------------------------------------- config + inputs
@dataclass
class InferenceConfig:
    stride: int = 1          # anchor stride (< h+1); 1 = every frame anchors a window
    steps: int = 1           # Euler steps from noise (paper: 1)
    samples: int = 1         # noise samples per window (value_std from their spread)
    seed: int = 0
    batch_size: int = 8      # episodes in flight
    block: int = 8           # windows per episode encoded + video-cached together
    exact: bool | None = None  # batch-invariant shapes; None: True on CPU, False on GPU
    clamp: bool = False      # clip window predictions to [0, 1]
    vae_mode: str = "window"  # curate.value.encoding mode the checkpoint's windows were encoded with
    text_cache: bool = True  # text K/V once per task (False: per block, the uncached reference)
    text_cache_mb: float = 1024.0  # tasks kept for reuse beyond the episodes in flight

    def resolved_exact(self, device) -> bool:
        return (torch.device(device).type == "cpu") if self.exact is None else bool(self.exact)


@dataclass
class EpisodeInput:
    key: str                 # episode_key (seeds the noise)
    frames: np.ndarray       # uint8 [T, H, W, 3] at the scoring fps
    text: torch.Tensor       # [L, text_dim] true-length text embedding
    meta: Any = None         # carried through to the result
    prefix: np.ndarray | None = None  # [T] teacher forcing (diagnostics): window t's prefix is prefix[t-h]


@dataclass
class EpisodeScore:
    key: str
    values: np.ndarray       # [T] float64
    std: np.ndarray          # [T] float64 (0 with one sample)
    n_windows: int
    meta: Any = None


@dataclass
class EngineStats:
    windows: int = 0
    episodes: int = 0
    value_calls: int = 0
    video_calls: int = 0
    text_calls: int = 0  # text K/V computations (one per distinct task with the cache)


# ----------------------------------------------------------------------------- model calls
def _cache_rows(cache, idx: list[int] | slice):
    pick = (lambda x: x[idx]) if isinstance(idx, slice) else (lambda x: x.index_select(0, torch.tensor(idx, device=x.device)))
    return cache.map(pick)


def _cat_text_kv(kvs: list):
    cat = lambda parts: [(torch.cat([p[i][0] for p in parts], 0), torch.cat([p[i][1] for p in parts], 0))
                         for i in range(len(parts[0]))]
    return TextKV(cat([t.video for t in kvs]), cat([t.value for t in kvs]))


def predict_chunks(model, cache, prefix: torch.Tensor, noise: torch.Tensor, steps: int = 1,
                   clamp: bool = False) -> torch.Tensor:
    """Value chunks of B windows from their video cache. prefix [B], noise [B, S, h] → [B, S, h].

    ``WVM.predict_values`` with the noise supplied by the caller (seeded per window, so the
    values do not depend on which windows share a batch) instead of a batch-wide generator.
    """
    return model.predict_values(None, None, None, prefix, steps=steps, cache=cache, noise=noise, clamp=clamp)


def _text_batch(model, text: torch.Tensor, n: int, device):
    emb, lens = pad_embeddings([text.float()], model.cfg.video.text_len)
    return emb.to(device).expand(n, -1, -1), lens.to(device).expand(n)


# ----------------------------------------------------------------------------- the engine
class _Slot:
    def __init__(self, ep: EpisodeInput, cfg: InferenceConfig, h: int):
        self.ep = ep
        self.T = len(ep.frames)
        if self.T == 0:
            raise ValueError(f"{ep.key}: empty episode")
        self.anchors = score_anchors(self.T, cfg.stride, h)
        self.avg = OverlapAverager(self.T, h)
        self.k = 0                     # next window (index into anchors)
        self.block_start = 0           # anchors[block_start : block_start + n] are cached
        self.cache = None
        self.cache_n = 0
        self.text_kv = None            # this episode's TextKV (1 row), when cached

    def needs_block(self) -> bool:
        return self.cache is None or self.k >= self.block_start + self.cache_n

    def done(self) -> bool:
        return self.k >= len(self.anchors)


class ScoringEngine:
    """Cross-episode continuous batching over a stream of episodes (see the module docstring)."""

    def __init__(self, model, vae, cfg: InferenceConfig | None = None, device=None,
                 encode_windows: Callable | None = None):
        self.model, self.vae = model, vae
        self.cfg = cfg or InferenceConfig()
        p = next(model.parameters())
        self.device = torch.device(device) if device is not None else p.device
        self.h = int(model.cfg.h)
        self.exact = self.cfg.resolved_exact(self.device)
        self.encode = encode_windows or window_encoder()
        self.stats = EngineStats()
        self._text_lru: "OrderedDict[bytes, Any]" = OrderedDict()
        self._text_bytes = 0
        if not 1 <= self.cfg.stride <= self.h:
            raise ValueError(f"stride must be in [1, {self.h}], got {self.cfg.stride}")
        if self.cfg.steps < 1 or self.cfg.samples < 1 or self.cfg.batch_size < 1 or self.cfg.block < 1:
            raise ValueError("steps, samples, batch_size and block must be >= 1")

    # -- video side: blocks of windows, per episode (exact) or concatenated (fast)
    def _encode_block(self, slot: _Slot):
        # 'episode' VAE mode: latents depend on the phase groups of the whole episode → one block
        n = len(slot.anchors) if self.cfg.vae_mode == "episode" else self.cfg.block
        a = slot.anchors[slot.k: slot.k + n]
        if self.cfg.vae_mode == "window":
            cur = self.encode(self.vae, slot.ep.frames, a, self.h, device=self.device)
        else:
            cur = self.encode(self.vae, slot.ep.frames, a, self.h, device=self.device, mode=self.cfg.vae_mode)
        return a, cur

    def _text_kv(self, text: torch.Tensor):
        """The 1-row TextKV of an instruction embedding, from the per-task LRU (keyed by the
        embedding's bytes: equal embeddings, equal keys/values)."""
        t = text.detach().float().contiguous().cpu()
        key = hashlib.sha1(t.numpy().tobytes()).digest() + bytes(str(tuple(t.shape)), "ascii")
        hit = self._text_lru.get(key)
        if hit is not None:
            self._text_lru.move_to_end(key)
            return hit
        emb, lens = _text_batch(self.model, t, 1, self.device)
        kv = self.model.text_kv(emb, lens)
        self.stats.text_calls += 1
        self._text_lru[key] = kv
        self._text_bytes += kv.nbytes()
        cap = float(self.cfg.text_cache_mb) * 2 ** 20
        while self._text_bytes > cap and len(self._text_lru) > 1:  # slots keep their own reference
            _, old = self._text_lru.popitem(last=False)
            self._text_bytes -= old.nbytes()
        return kv

    @torch.no_grad()
    def _fill(self, slots: list[_Slot]) -> None:
        if not slots:
            return
        groups = [[s] for s in slots] if self.exact else [slots]
        for g in groups:
            # the VAE runs per episode block (a window encoding is episode-local); fast mode
            # concatenates the blocks of every due episode into one video-stream call
            enc = [self._encode_block(s) for s in g]
            curs = torch.cat([c for _, c in enc], 0)
            pix = None  # a value_pixels model also reads each window's anchor frame
            if getattr(self.model.value, "pixel_stem", None) is not None:
                pix = torch.from_numpy(np.concatenate([s.ep.frames[np.asarray(a, np.int64)] for s, (a, _) in zip(g, enc)]))
            if self.cfg.text_cache:
                for s in g:
                    if s.text_kv is None:
                        s.text_kv = self._text_kv(s.ep.text)
                kvs = [s.text_kv.expand(len(a)) for s, (a, _) in zip(g, enc)]
                tkv = kvs[0] if len(kvs) == 1 else _cat_text_kv(kvs)
                cache = self.model.build_cache(curs.to(self.device), text_kv=tkv, pix=pix)
            else:
                texts = [_text_batch(self.model, s.ep.text, len(a), self.device) for s, (a, _) in zip(g, enc)]
                text = torch.cat([t for t, _ in texts], 0)
                lens = torch.cat([n for _, n in texts], 0)
                cache = self.model.build_cache(curs.to(self.device), text, lens, pix=pix)
                self.stats.text_calls += 1
            self.stats.video_calls += 1
            off = 0
            for s, (a, _) in zip(g, enc):
                s.cache = _cache_rows(cache, slice(off, off + len(a))) if len(g) > 1 else cache
                s.block_start, s.cache_n = s.k, len(a)
                off += len(a)

    # -- value side: one chained window per active episode
    @torch.no_grad()
    def _step(self, slots: list[_Slot]) -> None:
        S, h = self.cfg.samples, self.h
        anchors = [int(s.anchors[s.k]) for s in slots]
        prefix = torch.tensor([s.avg.prefix(t) if s.ep.prefix is None or t < h else float(s.ep.prefix[t - h])
                               for s, t in zip(slots, anchors)], dtype=torch.float32)
        noise = torch.stack([window_noise(self.cfg.seed, s.ep.key, t, S, h) for s, t in zip(slots, anchors)])
        rows = [_cache_rows(s.cache, slice(s.k - s.block_start, s.k - s.block_start + 1)) for s in slots]
        if self.exact:
            outs = [predict_chunks(self.model, r, prefix[i:i + 1], noise[i:i + 1], self.cfg.steps, self.cfg.clamp)
                    for i, r in enumerate(rows)]
            y = torch.cat(outs, 0)
            self.stats.value_calls += len(slots)
        else:
            y = predict_chunks(self.model, VideoCache.cat(rows), prefix, noise, self.cfg.steps, self.cfg.clamp)
            self.stats.value_calls += 1
        y = y.double().cpu().numpy()  # [B, S, h]
        for s, t, yy in zip(slots, anchors, y):
            s.avg.add(t, yy.mean(0), yy.var(0) if S > 1 else None)
            s.k += 1
        self.stats.windows += len(slots)

    def run(self, episodes: Iterable[EpisodeInput]) -> Iterator[EpisodeScore]:
        """Score a stream of episodes; yields each episode's result as soon as it finishes."""
        it = iter(episodes)
        slots: list[_Slot] = []
        exhausted = False
        while True:
            while not exhausted and len(slots) < self.cfg.batch_size:
                try:
                    ep = next(it)
                except StopIteration:
                    exhausted = True
                    break
                slots.append(_Slot(ep, self.cfg, self.h))
            if not slots:
                return
            self._fill([s for s in slots if s.needs_block()])
            self._step(slots)
            keep = []
            for s in slots:
                if s.done():
                    self.stats.episodes += 1
                    std = s.avg.std() if self.cfg.samples > 1 else np.zeros(s.T)
                    yield EpisodeScore(s.ep.key, s.avg.estimate(), std, len(s.anchors), s.ep.meta)
                else:
                    keep.append(s)
            slots = keep


def score_episode(model, vae, frames: np.ndarray, text_emb: torch.Tensor, *, stride: int = 1, steps: int = 1,
                  samples: int = 1, seed: int = 0, episode_key: str = "", block: int = 8, exact: bool | None = None,
                  device=None) -> tuple[np.ndarray, np.ndarray]:
    """Values of one episode: frames uint8 [T, H, W, 3] at the scoring fps, text [L, D] →
    (values [T], std [T]). For training's validation hook; same numbers as the engine."""
    cfg = InferenceConfig(stride=stride, steps=steps, samples=samples, seed=seed, batch_size=1, block=block,
                          exact=exact)
    eng = ScoringEngine(model, vae, cfg, device=device)
    (res,) = list(eng.run([EpisodeInput(episode_key, np.asarray(frames, np.uint8), text_emb)]))
    return res.values, res.std


def score_episodes(model, vae, episodes: Iterable[EpisodeInput], cfg: InferenceConfig | None = None,
                   device=None) -> Iterator[EpisodeScore]:
    """The batched engine as a function (results in completion order)."""
    return ScoringEngine(model, vae, cfg, device=device).run(episodes)
