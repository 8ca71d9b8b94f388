"""World Value Model: a Wan2.2 video stream + a narrow value DiT coupled by MoT attention.

Public API (what training and scoring call)
-------------------------------------------
``WVMConfig``                       dataclass; presets in ``curate.models.configs``.
``WVM(cfg)``                        ``.video`` = ``WanDiT`` (official Wan key names),
                                    ``.value`` = ``ValueDiT``.
``WVM.training_loss(batch, generator=None, lam=None, prefix_p=None) -> dict``
    batch: ``cur`` [B,C,1,h,w] clean current latent, ``fut`` [B,C,1,h,w] clean future latent,
    ``values`` [B,H+1] (prefix + chunk, in [0,1]), ``text`` [B,L,text_dim] zero padded,
    ``text_lens`` [B], and ``pix`` uint8 [B,R,R',3] (the windows' anchor frames) when
    ``cfg.value_pixels``. Returns ``loss``, ``value_loss``, ``video_loss`` (scalars; video_loss
    is 0 when lam == 0 or the video stream is frozen; then the future tokens are not even
    computed, since nothing the value stream reads depends on them).
``WVM.predict_values(cur, text, text_lens, prefix, steps=1, samples=1, generator=None,
    clamp=False) -> Tensor[B, samples, H]``   (no grad; flow: Euler from noise; hlgauss:
    expectation decoding, ``steps``/noise unused; ``clamp`` clips to [0,1], off by default).
``WVM.build_cache(cur, text, text_lens, text_kv=None, pix=None) -> VideoCache`` and
``WVM.text_kv(text, text_lens) -> TextKV``  (the per-layer text cross-attention keys/values
    of both streams; they depend on the text alone, so scoring computes them once per task
    and passes them to ``build_cache``, which broadcasts a 1-row ``TextKV`` over the windows)
``WVM.value_forward(cache, value_in, t_value) -> [B, H+1, out]``  (cached value passes).
``WVM.forward(cur, text, text_lens, value_in, t_value, fut=None, t_fut=None, pix=None) -> dict``
    (``value`` [B,H+1,out], ``video`` Wan prediction for ``fut`` [B,C,1,h,w] or None).
``WVM.freeze_video(flag=True)``     ablation: video stream frozen.
``WVM.mot_layers``                  list of ``MoTLayer`` (video.blocks[i] + value.blocks[i]): the
                                    units to wrap with FSDP2 / activation checkpointing; the
                                    embeddings and heads stay in ``video``/``value``. (The cached
                                    ``value_forward`` calls value blocks' methods directly, so
                                    run scoring unsharded.)

Conventions
-----------
Flow (paper): y_tau = tau*y + (1-tau)*eps, tau in (0,1), tau = 1 clean, target velocity y-eps.
Wan units: timestep t = sigma*1000 with sigma = 1 - tau; Wan predicts ``eps - x0``, so the
video loss compares ``-wan_pred`` with ``y - eps`` (keeps the pretrained head's sign).
tau sampling: ``cfg.tau_sampling`` 'uniform' (default, U(0,1)) or 'logit_normal', drawn
independently for the value chunk (tau_v) and the future latents (tau_f) per sample.
Tokens: current video (RoPE frame 0, t = 0), future video (RoPE frame 1, t = sigma_f*1000),
value tokens [prefix, v_1..v_H] (no RoPE; a learned per-position embedding; the prefix is
clean, t = 0; chunk tokens t = sigma_v*1000; the hlgauss head feeds the chunk tokens a
constant 0 at t = 1000, i.e. a "pure noise" placeholder). With ``value_pixels`` the value
sequence starts with ``pixel_grid**2`` pixel tokens of the anchor frame (``PixelStem``, t = 0),
[pix_1..pix_P, prefix, v_1..v_H]; outputs keep only the H+1 value positions.
``value_video_dropout`` q (training only; not in the paper): for a share q of the windows the
value tokens read no video token, so the value must come from the pixels, text and prefix
there — what keeps a small value stream from leaning on the video tokens alone.
Attention (every layer): current video -> current video; future video -> current+future;
value -> current video + value. Video never reads value tokens. ``attn_impl='split'``
(default) runs these as three SDPA calls (exactly the masked joint attention, and it keeps
the video stream bit-identical with/without value tokens and makes caching free);
``attn_impl='joint'`` runs one SDPA over the concatenation with the boolean mask.
Value-stream init (Wan style): xavier-uniform linears, zero biases, N(0,.02) text/time MLPs
and value/position embeddings, modulation tables randn/sqrt(D), zero output head.
"""
from __future__ import annotations

from dataclasses import dataclass, field, asdict, replace

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from .wan_dit import DiTConfig, WanDiT, unheads
from .heads import hlgauss_loss, hlgauss_decode, sample_tau
from ..value.augment import shift_crops
from .mot import MoTLayer, mot_mask  # noqa: F401
from .value_dit import ValueDiT  # noqa: F401
from .wvm_cache import TextKV, VideoCache  # noqa: F401


@dataclass
class WVMConfig:
    video: DiTConfig = field(default_factory=DiTConfig)
    value_dim: int = 512
    value_ffn_dim: int = 14336
    value_heads: int = 8          # value-stream text cross-attention heads
    value_freq_dim: int = 256
    h: int = 4                    # value chunk length
    head: str = "flow"            # 'flow' | 'hlgauss'
    n_bins: int = 51
    lam: float = 1.0              # video loss weight (0 disables the video loss)
    prefix_p: float = 0.5         # prefix randomization probability
    prefix_keep_start: bool = False  # never randomize a prefix before the episode start (exactly 0 at inference too)
    prefix_noise: float = 0.0     # std of Gaussian noise on the kept prefixes (inference chains noisy estimates); not in the paper
    tau_sampling: str = "uniform"
    attn_impl: str = "split"      # 'split' | 'joint'
    grad_checkpointing: bool = False
    bf16: bool = False            # bf16 autocast (GPU)
    freeze_video: bool = False
    video_init: str = "wan"       # 'wan' (load official weights) | 'scratch' (random init)
    value_pixels: bool = False    # the anchor frame's pixels as extra value tokens (PixelStem); not in the paper
    pixel_grid: int = 4           # PixelStem tokens: pixel_grid ** 2
    pixel_shift: int = 4          # training augmentation of those pixels: a random ±shift px translation
    value_video_dropout: float = 0.0  # training: share of windows whose value tokens do not see the video tokens

    def to_dict(self) -> dict:
        d = asdict(self)
        d["video"] = self.video.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "WVMConfig":
        d = dict(d)
        return cls(video=DiTConfig(**d.pop("video")), **d)


def random_shift(pix: torch.Tensor, max_shift: int, generator=None) -> torch.Tensor:
    """pix [B,R,R',C] each translated by its own random (dx, dy) in [-max_shift, max_shift],
    edges replicated (the CNN reference's augmentation, on the device's generator)."""
    m = int(max_shift)
    d = torch.randint(-m, m + 1, (pix.shape[0], 2), device=pix.device, generator=generator)  # (dx, dy)
    return shift_crops(pix, torch.stack([m - d[:, 1], m - d[:, 0]], 1), m)


def video_flow_loss(wan_pred, fut, eps):
    """MSE of the velocity: Wan predicts ``eps - x0``, the flow target is ``fut - eps``."""
    return F.mse_loss(-wan_pred, fut.float() - eps)


class WVM(nn.Module):
    def __init__(self, cfg: WVMConfig):
        super().__init__()
        self.cfg = cfg
        self.video = WanDiT(cfg.video)
        self.value = ValueDiT(cfg)
        object.__setattr__(self, "_mot", [MoTLayer(vb, wb, self) for vb, wb in zip(self.video.blocks, self.value.blocks)])
        if cfg.freeze_video:
            self.freeze_video(True)

    def freeze_video(self, flag: bool = True):
        self.cfg = replace(self.cfg, freeze_video=flag)
        for p in self.video.parameters():
            p.requires_grad_(not flag)

    def _autocast(self, device):
        return torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.cfg.bf16)

    # ------------------------------------------------------------------ token preparation
    def _prep_video(self, lat: torch.Tensor, frame: int, t: torch.Tensor | None):
        """lat [B,C,1,h,w] -> (tokens, e, e0, cos, sin, grid); t [B] Wan units (None = clean)."""
        vd = self.video
        tok = vd.embed_latents(lat)
        B, L = tok.shape[:2]
        pt, ph, pw = vd.cfg.patch_size
        grid = (lat.shape[2] // pt, lat.shape[3] // ph, lat.shape[4] // pw)
        tt = torch.zeros(B, L, device=lat.device) if t is None else t.float()[:, None].expand(B, L)
        e, e0 = vd.embed_time(tt)
        cos, sin = vd.rope([frame + i for i in range(grid[0])], grid[1], grid[2], lat.device)
        return tok, e, e0, cos, sin, grid

    @staticmethod
    def _mask_text(text, text_lens):
        if text_lens is None:
            return text
        keep = torch.arange(text.shape[1], device=text.device)[None] < text_lens.to(text.device)[:, None]
        return text * keep[..., None].to(text.dtype)

    @property
    def mot_layers(self) -> list:
        """One ``MoTLayer`` per depth, each owning (not copying) video.blocks[i] and
        value.blocks[i]; not registered as children, so state-dict keys stay Wan's. Wrap these
        with FSDP2 ``fully_shard`` / activation checkpointing at paper scale."""
        return self._mot

    def _layer(self, i, *args, **kw):
        return self._mot[i](*args, **kw)

    # ------------------------------------------------------------------ forward passes
    def forward(self, cur, text, text_lens, value_in=None, t_value=None, fut=None, t_fut=None, pix=None,
                drop_video=None):
        """cur/fut [B,C,1,h,w]; text [B,L,text_dim]; value_in [B,H+1]; t_value [B,H+1] and t_fut
        [B] in Wan units (sigma*1000); pix uint8 [B,R,R',3] (``value_pixels``); drop_video [B] bool:
        windows whose value tokens read no video token (``value_video_dropout``). Returns
        dict(value=[B,H+1,out] | None, video=[B,C,1,h,w] Wan prediction for fut | None,
        cur_tokens=[B,Lc,D])."""
        text = self._mask_text(text, text_lens)
        with self._autocast(cur.device):
            xc, ec, e0c, cc, sc, grid = self._prep_video(cur, 0, None)
            ctx_c = self.video.embed_text(text)
            xf = e0f = rf = ef = None
            if fut is not None:
                xf, ef, e0f, cf, sf, gridf = self._prep_video(fut, 1, t_fut)
                rf = (cf, sf)
            xv = e0v = ev = ctx_v = None
            if value_in is not None:
                xv, ev, e0v = self._value_tokens(value_in, t_value, self._pixel_tokens(pix))
                ctx_v = self.value.embed_text(text)
            lc = n_cur = xc.shape[1]
            vmask = None
            if drop_video is not None and xv is not None:  # value -> [current video ‖ value] keys
                vmask = torch.ones(xc.shape[0], 1, 1, lc + xv.shape[1], dtype=torch.bool, device=xc.device)
                vmask[:, 0, 0, :lc] = ~drop_video.to(xc.device)[:, None]
            if xf is not None and self.cfg.attn_impl == "split":  # one pass over [cur ‖ fut] per layer
                xc = torch.cat([xc, xf], 1)
                e0c = torch.cat([e0c, e0f], 1)
                cc, sc = torch.cat([cc, rf[0]], 0), torch.cat([sc, rf[1]], 0)
                xf = e0f = rf = None
            for i in range(len(self.video.blocks)):
                args = (xc, e0c, (cc, sc), ctx_c, xf, e0f, rf, xv, e0v, ctx_v, n_cur)
                if self.cfg.grad_checkpointing and self.training and torch.is_grad_enabled():
                    xc, xf, xv, _, _ = checkpoint(self._mot[i], *args, use_reentrant=False, vmask=vmask)
                else:
                    xc, xf, xv, _, _ = self._layer(i, *args, vmask=vmask)
            if xc.shape[1] > lc:
                xc, xf = xc[:, :lc], xc[:, lc:]
            out = {"cur_tokens": xc, "value": None, "video": None}
            if xv is not None:
                out["value"] = self.value.head(xv, ev).float()[:, -value_in.shape[1]:]
            if xf is not None:
                out["video"] = self.video.unpatchify(self.video.head(xf, ef).float(), gridf)
        return out

    def _pixel_tokens(self, pix):
        """pix uint8 [B,R,R',3] -> [B,P,Dv] (None without ``value_pixels``)."""
        if self.value.pixel_stem is None:
            return None
        if pix is None:
            raise ValueError("this WVM reads the anchor frames (model.arch.value_pixels): pass pix")
        return self.value.pixel_stem(pix.to(self.value.pixel_stem.proj.weight.device))

    def _value_tokens(self, value_in, t_value, pix_tok=None):
        """Value tokens [B,(P+)H+1,Dv] and their time embeddings; pixel tokens first, clean (t = 0)."""
        xv = self.value.embed_tokens(value_in)
        t_value = t_value.float()
        if pix_tok is not None:
            xv = torch.cat([pix_tok, xv], 1)
            t_value = torch.cat([t_value.new_zeros(t_value.shape[0], pix_tok.shape[1]), t_value], 1)
        ev, e0v = self.value.embed_time(t_value)
        return xv, ev, e0v

    def text_kv(self, text, text_lens=None) -> TextKV:
        """text [B, L, text_dim] -> the per-layer text keys/values of both streams."""
        text = self._mask_text(text, text_lens)
        with self._autocast(text.device):
            ctx_c = self.video.embed_text(text)
            ctx_v = self.value.embed_text(text)
            return TextKV([b.cross_kv(ctx_c) for b in self.video.blocks],
                          [b.cross_kv(ctx_v) for b in self.value.blocks])

    def build_cache(self, cur, text=None, text_lens=None, text_kv: TextKV | None = None, pix=None) -> VideoCache:
        """Run the video stream on the current latent only (t = 0) and keep what the value
        stream reads: per-layer k/v of the current tokens and the value text k/v (and, with
        ``value_pixels``, the anchor frames ``pix`` [B,R,R',3] embedded as pixel tokens).
        ``text_kv`` (from :meth:`text_kv`, one row per window or one for all) replaces
        ``text``/``text_lens``: the text half of the work, done once per task."""
        tkv = (text_kv if text_kv is not None else self.text_kv(text, text_lens)).expand(cur.shape[0])
        ks, vs = [], []
        with self._autocast(cur.device):
            xc, _, e0c, cc, sc, _ = self._prep_video(cur, 0, None)
            for i in range(len(self.video.blocks)):
                xc, _, _, kc, vc = self._layer(i, xc, e0c, (cc, sc), None, None, None, None, None, None, None,
                                               ckv=tkv.video[i])
                ks.append(kc); vs.append(vc)
            pix_tok = self._pixel_tokens(pix)
        return VideoCache(ks, vs, [k for k, _ in tkv.value], [v for _, v in tkv.value], pix_tok)

    def value_forward(self, cache: VideoCache, value_in, t_value):
        """value_in [B,H+1], t_value [B,H+1] (Wan units) -> [B, H+1, out] using the cache."""
        sdpa = F.scaled_dot_product_attention
        with self._autocast(value_in.device):
            xv, ev, e0v = self._value_tokens(value_in, t_value, cache.pix)
            for i, wb in enumerate(self.value.blocks):
                mv = wb.mod(e0v)
                q, k, v = wb.self_qkv(xv, mv)
                o = sdpa(q, torch.cat([cache.k[i], k], 2), torch.cat([cache.v[i], v], 2))
                xv = wb.finish(xv, unheads(o), mv, (cache.ctx_k[i], cache.ctx_v[i]))
            return self.value.head(xv, ev).float()[:, -value_in.shape[1]:]

    # ------------------------------------------------------------------ training
    def training_loss(self, batch: dict, generator=None, lam: float | None = None,
                      prefix_p: float | None = None) -> dict:
        cfg = self.cfg
        lam = cfg.lam if lam is None else lam
        p = cfg.prefix_p if prefix_p is None else prefix_p
        cur, fut, values = batch["cur"], batch["fut"], batch["values"].float()
        dev, B, H = cur.device, cur.shape[0], cfg.h
        assert values.shape == (B, H + 1), values.shape
        prefix, chunk = values[:, 0], values[:, 1:]
        at_start = (batch["prefix_exact"].to(dev) if cfg.prefix_keep_start and "prefix_exact" in batch
                    else torch.zeros(B, dtype=torch.bool, device=dev))
        swap = torch.zeros_like(at_start)
        if p > 0:
            swap = (torch.rand(B, device=dev, generator=generator) < p) & ~at_start
            prefix = torch.where(swap, torch.rand(B, device=dev, generator=generator), prefix)
        zeros = torch.zeros(B, 1, device=dev)
        if cfg.head == "flow":
            tau_v = sample_tau(B, cfg.tau_sampling, dev, generator)[:, None]
            eps_v = torch.randn(B, H, device=dev, generator=generator)
            y_tau = tau_v * chunk + (1 - tau_v) * eps_v
            t_value = torch.cat([zeros, ((1 - tau_v) * 1000).expand(B, H)], 1)
        else:
            y_tau = torch.zeros(B, H, device=dev)
            t_value = torch.cat([zeros, torch.full((B, H), 1000.0, device=dev)], 1)
        fut_in = t_fut = None
        video_on = lam > 0 and not cfg.freeze_video   # frozen: nothing to learn from L_video
        if video_on:
            fut_in, t_fut, eps_f = self.noised_future(fut, generator)
        if cfg.prefix_noise > 0:  # drawn last: the other draws stay those of prefix_noise = 0
            noise = torch.randn(B, device=dev, generator=generator) * cfg.prefix_noise
            prefix = torch.where(at_start | swap, prefix, prefix + noise)
        value_in = torch.cat([prefix[:, None], y_tau], 1)
        pix = batch.get("pix")
        if pix is not None and cfg.value_pixels and cfg.pixel_shift > 0:  # drawn after the others, as prefix_noise
            pix = random_shift(pix.to(dev), cfg.pixel_shift, generator)
        drop = None
        if cfg.value_video_dropout > 0:  # drawn last: the other draws stay those of no dropout
            drop = torch.rand(B, device=dev, generator=generator) < cfg.value_video_dropout
        out = self(cur, batch["text"], batch.get("text_lens"), value_in, t_value, fut_in, t_fut, pix=pix,
                   drop_video=drop)
        pred = out["value"][:, 1:]                       # loss on the H chunk tokens only
        if cfg.head == "flow":
            value_loss = F.mse_loss(pred[..., 0], chunk - eps_v)
        else:
            value_loss = hlgauss_loss(pred, chunk)
        if video_on:
            video_loss = video_flow_loss(out["video"], fut, eps_f)
        else:
            video_loss = torch.zeros((), device=dev)
        return {"loss": value_loss + lam * video_loss, "value_loss": value_loss, "video_loss": video_loss}

    def noised_future(self, fut, generator=None):
        """Flow-matching input for the future latents: (y_tau [B,C,1,h,w], t_fut [B] Wan units,
        eps) with tau ~ ``cfg.tau_sampling``, y_tau = tau*fut + (1-tau)*eps."""
        B, dev = fut.shape[0], fut.device
        tau_f = sample_tau(B, self.cfg.tau_sampling, dev, generator)
        eps_f = torch.randn(fut.shape, device=dev, generator=generator, dtype=torch.float32)
        tf = tau_f.view(B, 1, 1, 1, 1)
        return tf * fut.float() + (1 - tf) * eps_f, (1 - tau_f) * 1000, eps_f

    def video_training_loss(self, batch: dict, generator=None) -> dict:
        """L_video alone (world-model pretraining): the video stream predicts the future latent
        given the clean current latent and the text — the same tokens, attention and target as
        the video term of :meth:`training_loss`; the value stream is not run."""
        fut_in, t_fut, eps_f = self.noised_future(batch["fut"], generator)
        out = self(batch["cur"], batch["text"], batch.get("text_lens"), fut=fut_in, t_fut=t_fut)
        loss = video_flow_loss(out["video"], batch["fut"], eps_f)
        return {"loss": loss, "video_loss": loss}

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict_values(self, cur, text, text_lens, prefix, steps: int = 1, samples: int = 1,
                       generator=None, clamp: bool = False, cache: VideoCache | None = None,
                       noise: torch.Tensor | None = None, pix=None):
        """-> [B, samples, H] value chunk predictions for the current latent ``cur``.

        ``cache`` (from :meth:`build_cache`) replaces ``cur``/``text``/``pix``; ``noise`` [B, S, H]
        replaces drawing ``samples`` noise chunks from ``generator`` (flow head: Euler from it).
        The HL-Gauss head decodes the expectation once per window (noise and steps unused).
        """
        B, H = prefix.shape[0], self.cfg.h
        cache = cache or self.build_cache(cur, text, text_lens, pix=pix)
        dev = cache.k[0].device
        if noise is not None:
            samples = noise.shape[1]
        if self.cfg.head != "flow":
            zeros = torch.zeros(B, 1, device=dev)
            t_value = torch.cat([zeros, torch.full((B, H), 1000.0, device=dev)], 1)
            value_in = torch.cat([prefix.float().to(dev)[:, None], torch.zeros(B, H, device=dev)], 1)
            y = hlgauss_decode(self.value_forward(cache, value_in, t_value)[:, 1:]).float()
            y = y[:, None].expand(B, samples, H)
            return y.clamp(0, 1) if clamp else y
        cache = cache.repeat(samples)
        pre = prefix.float().to(dev).repeat_interleave(samples)[:, None]
        zeros = torch.zeros(B * samples, 1, device=dev)
        y = (torch.randn(B * samples, H, device=dev, generator=generator) if noise is None
             else noise.to(dev).float().reshape(B * samples, H))
        dt = 1.0 / steps
        for s in range(steps):
            sigma = 1.0 - s * dt
            t_value = torch.cat([zeros, torch.full((B * samples, H), sigma * 1000.0, device=dev)], 1)
            vel = self.value_forward(cache, torch.cat([pre, y], 1), t_value)[:, 1:, 0]
            y = y + dt * vel
        y = y.view(B, samples, H)
        return y.clamp(0, 1) if clamp else y

    def num_params(self) -> dict:
        return {"video": sum(p.numel() for p in self.video.parameters()),
                "value": sum(p.numel() for p in self.value.parameters())}
