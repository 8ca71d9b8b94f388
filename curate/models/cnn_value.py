"""The no-world-model reference: a per-frame image CNN + a small causal temporal transformer
that regresses the value of each frame (``model.preset: cnn-baseline``).

It reads the same frames as the WVM (the ingest frame store, uint8 RGB at the recipe's fps and
resolution, *not* VAE latents) and the same targets (``curate.stages.encode.episode_progress``
with the same rewinding patterns), and is scored into the same quality tables by
``curate score``. There is no video model, no VAE and no flow matching: a value is a
deterministic function of the last ``context`` frames and the task text. That is what makes
it an honest reference for what the WVM's world model adds.

Shapes (B windows, L = ``context`` frames, R = resolution):

* frames uint8 [B, L, R, R, 3] → CNN (a stride-2 3×3 conv per stage, ``convs_per_stage - 1``
  stride-1 convs after it, GroupNorm, GELU; global average pool) → frame tokens [B, L, D];
* text [B, text_len, text_dim] (padded table rows) → masked mean → Linear → [B, 1, D] added to
  every token, plus a learned position embedding [L, D];
* ``layers`` pre-norm transformer blocks with a *causal* mask (token i sees frames ≤ i);
* Linear(D, 1) → values [B, L]: position i predicts the value of frame i.

Checkpoint folder: ``model.safetensors`` (safetensors metadata ``curate: cnn-value``) +
``config.json`` ``{"cnn_value_config": {...}, "metadata": {...}}``.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..value.inference import EpisodeScore
from .checkpoint import CheckpointError, check_weights_file, expected_shapes
from .text import pad_embeddings

PRESET = "cnn-baseline"
CONFIG_KEY = "cnn_value_config"


@dataclass
class CNNValueConfig:
    channels: list = field(default_factory=lambda: [16, 32, 64, 64])  # one stride-2 stage each (CPU-sized)
    convs_per_stage: int = 1  # extra stride-1 3x3 convs after each stage's stride-2 conv: convs_per_stage - 1
    dim: int = 64            # token width D
    layers: int = 2          # temporal transformer blocks
    heads: int = 2
    ffn_dim: int = 128
    context: int = 8         # L: frames a value sees (the frame and the L-1 before it)
    text_dim: int = 64       # width of the text-table rows
    text_len: int = 16       # rows are padded/cut to this many tokens
    shift: int = 4           # training augmentation: random translation of up to ±shift px

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CNNValueConfig":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


def get_config(arch: dict | None = None, text_dim: int | None = None) -> CNNValueConfig:
    """The preset with ``model.arch`` fields replacing its own (unknown fields are an error)."""
    arch = dict(arch or {})
    bad = sorted(set(arch) - set(CNNValueConfig.__dataclass_fields__))
    if bad:
        raise KeyError(f"model.arch: unknown CNNValueConfig field(s) {bad}")
    if text_dim is not None:
        arch.setdefault("text_dim", int(text_dim))
    return CNNValueConfig(**arch)


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, ffn: int):
        super().__init__()
        self.n1, self.n2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn), nn.GELU(), nn.Linear(ffn, dim))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.n1(x)
        x = x + self.attn(h, h, h, attn_mask=mask, need_weights=False)[0]
        return x + self.ffn(self.n2(x))


class CNNValueModel(nn.Module):
    def __init__(self, cfg: CNNValueConfig):
        super().__init__()
        self.cfg = cfg
        convs, c_in = [], 3
        for c in cfg.channels:
            for j in range(max(int(cfg.convs_per_stage), 1)):
                convs += [nn.Conv2d(c_in if j == 0 else c, c, 3, stride=2 if j == 0 else 1, padding=1),
                          nn.GroupNorm(8 if c % 8 == 0 else 1, c), nn.GELU()]
            c_in = c
        self.cnn = nn.Sequential(*convs)
        self.proj = nn.Linear(c_in, cfg.dim)
        self.text = nn.Linear(cfg.text_dim, cfg.dim)
        self.pos = nn.Parameter(torch.zeros(cfg.context, cfg.dim))
        self.blocks = nn.ModuleList(_Block(cfg.dim, cfg.heads, cfg.ffn_dim) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(cfg.dim)
        self.head = nn.Linear(cfg.dim, 1)
        nn.init.normal_(self.pos, std=0.02)

    def embed_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 [N, R, R, 3] → frame features [N, D]."""
        x = frames.permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
        return self.proj(self.cnn(x).mean(dim=(2, 3)))

    def text_token(self, text: torch.Tensor, lens: torch.Tensor) -> torch.Tensor:
        """Padded text [B, Lt, text_dim] + true lengths [B] → [B, 1, D] (masked mean)."""
        m = (torch.arange(text.shape[1], device=text.device)[None] < lens[:, None]).float()
        mean = (text.float() * m[..., None]).sum(1) / m.sum(1, keepdim=True).clamp_min(1.0)
        return self.text(mean)[:, None]

    def temporal(self, tokens: torch.Tensor, text_tok: torch.Tensor) -> torch.Tensor:
        """Frame features [B, L, D] (L ≤ context) + text token [B, 1, D] → values [B, L]."""
        L = tokens.shape[1]
        x = tokens + self.pos[:L] + text_tok
        mask = torch.triu(torch.ones(L, L, dtype=torch.bool, device=x.device), diagonal=1)
        for b in self.blocks:
            x = b(x, mask)
        return self.head(self.norm(x))[..., 0]

    def forward(self, frames: torch.Tensor, text: torch.Tensor, lens: torch.Tensor) -> torch.Tensor:
        """uint8 [B, L, R, R, 3], text [B, Lt, text_dim], lens [B] → values [B, L]."""
        B, L = frames.shape[:2]
        tok = self.embed_frames(frames.reshape(B * L, *frames.shape[2:])).reshape(B, L, -1)
        return self.temporal(tok, self.text_token(text, lens))


# ----------------------------------------------------------------------------- windows
def window_starts(T: int, L: int) -> np.ndarray:
    """Start of the window each frame is read from: frames t ≥ L-1 from the window that ends at
    t (its last position), earlier frames from the first window (causal: position t sees 0…t)."""
    t = np.arange(T)
    return np.where(t >= L - 1, t - L + 1, 0)


@torch.no_grad()
def episode_values(model: CNNValueModel, frames: np.ndarray, text: torch.Tensor, block: int = 64) -> np.ndarray:
    """Values [T] (float64) of one episode: frames uint8 [T, R, R, 3], text [Lt, text_dim].

    Every call has shapes set by this episode alone, so the values do not depend on which
    other episodes are scored with it."""
    dev = next(model.parameters()).device
    T, L = len(frames), min(model.cfg.context, len(frames))
    x = torch.from_numpy(np.ascontiguousarray(frames)).to(dev)
    feats = torch.cat([model.embed_frames(x[i:i + block]) for i in range(0, T, block)], 0)  # [T, D]
    emb, lens = pad_embeddings([text.float()], model.cfg.text_len)
    ttok = model.text_token(emb.to(dev), lens.to(dev))  # [1, 1, D]
    out = np.empty(T, np.float64)
    first = model.temporal(feats[None, :L], ttok)[0]  # frames 0 … L-1
    out[:L] = first.double().cpu().numpy()
    if T > L:
        win = feats.unfold(0, L, 1).permute(0, 2, 1)[1:]  # windows ending at L … T-1: [T-L, L, D]
        for i in range(0, len(win), block):
            w = win[i:i + block]
            out[L + i: L + i + len(w)] = model.temporal(w, ttok.expand(len(w), -1, -1))[:, -1].double().cpu().numpy()
    return out


# ----------------------------------------------------------------------------- checkpoints
def is_checkpoint(path) -> bool:
    """Whether ``path`` holds a cnn-baseline checkpoint (an unreadable config is left to the
    WVM checks, which name the problem)."""
    p = Path(path) / "config.json"
    try:
        cfg = json.loads(p.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(cfg, dict) and CONFIG_KEY in cfg


def check(path) -> dict:
    """Validate a checkpoint folder without loading weights (config + safetensors header and
    every tensor shape against the config); returns its metadata."""
    p = Path(path) / "config.json"
    try:
        doc = json.loads(p.read_text())
        model = CNNValueModel(CNNValueConfig.from_dict(doc[CONFIG_KEY]))
    except Exception as exc:
        raise CheckpointError("bad cnn_value_config", p, f"{type(exc).__name__}: {exc}") from exc
    check_weights_file(Path(path) / "model.safetensors", expected_shapes(model))
    return doc.get("metadata") or {}


def save(model: CNNValueModel, path, metadata: dict | None = None, state_dict: dict | None = None) -> Path:
    from safetensors.torch import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().contiguous().cpu() for k, v in (state_dict or model.state_dict()).items()}
    save_file(sd, str(path / "model.safetensors"), metadata={"format": "pt", "curate": "cnn-value"})
    cfg = {CONFIG_KEY: model.cfg.to_dict(), "preset": PRESET, **({"metadata": metadata} if metadata else {})}
    (path / "config.json").write_text(json.dumps(cfg, indent=2))
    return path


def load(path, device="cpu") -> CNNValueModel:
    from safetensors.torch import load_file

    path = Path(path)
    cfg = CNNValueConfig.from_dict(json.loads((path / "config.json").read_text())[CONFIG_KEY])
    model = CNNValueModel(cfg)
    model.load_state_dict(load_file(str(path / "model.safetensors")), strict=True)
    return model.to(device).eval()


# ----------------------------------------------------------------------------- scoring
class CNNScoringEngine:
    """The ``curate score`` engine for this model: same inputs (``EpisodeInput``) and results
    (``EpisodeScore``) as :class:`curate.value.inference.ScoringEngine`; one forward pass per
    episode, no noise (value_std 0). ``vae`` is unused (there is none)."""

    def __init__(self, model: CNNValueModel, vae=None, cfg=None, device=None):
        self.model, self.cfg = model, cfg
        self.clamp = bool(getattr(cfg, "clamp", False))

    def run(self, episodes: Iterable) -> Iterator:
        for ep in episodes:
            if len(ep.frames) == 0:
                raise ValueError(f"{ep.key}: empty episode")
            v = episode_values(self.model, ep.frames, ep.text)
            if self.clamp:
                v = np.clip(v, 0.0, 1.0)
            yield EpisodeScore(ep.key, v, np.zeros(len(v)), len(v), ep.meta)
