"""Mixture-of-Transformers coupling of the World Value Model: ``mot_mask`` (the boolean mask of the
joint [cur, fut, value] attention) and ``MoTLayer`` (one video block + one value block sharing the
self-attention, 'split' or 'joint' attention; see :mod:`curate.models.wvm` for the conventions)."""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn as nn
import torch.nn.functional as F

from .wan_dit import WanBlock, unheads

if TYPE_CHECKING:  # why: annotations only; wvm imports this module (a true cycle)
    from .wvm import WVM


def mot_mask(lc: int, lf: int, lv: int, device=None) -> torch.Tensor:
    """Boolean [L, L] (True = may attend) for the joint sequence [cur, fut, value]."""
    L = lc + lf + lv
    m = torch.zeros(L, L, dtype=torch.bool, device=device)
    m[:lc, :lc] = True                      # current -> current
    m[lc:lc + lf, :lc + lf] = True          # future -> current + future
    m[lc + lf:, :lc] = True                 # value -> current
    m[lc + lf:, lc + lf:] = True            # value -> value
    return m


class MoTLayer(nn.Module):
    """One coupled layer: Wan block (video tokens) + value block sharing the self-attention."""

    def __init__(self, vb: WanBlock, wb: WanBlock, owner: "WVM"):
        super().__init__()
        self.vb, self.wb = vb, wb
        object.__setattr__(self, "_owner", owner)   # for cfg.attn_impl; not a child module

    def forward(self, xc, e0c, rc, ctx_c, xf, e0f, rf, xv, e0v, ctx_v, n_cur=None, ckv=None, vmask=None):
        """Tokens x* [B, L*, D*] fp32, modulation inputs e0* [B, L*, 6, D*], RoPE tables r* =
        (cos, sin), embedded text ctx_c / ctx_v. xf/xv may be None (no future / value tokens).
        ``n_cur`` (split attention, no xf): xc holds the current tokens [:n_cur] followed by the
        future tokens (one pass of the shared video block over both: the same numbers, half the
        per-op overhead of two passes). ``ckv``: the video block's text keys/values
        (:class:`TextKV`), replacing ``ctx_c``. ``vmask`` [B, 1, 1, Lc + Lv] bool (split attention
        only): which keys each window's value tokens may read (``value_video_dropout``). Returns
        (xc, xf, xv, k_cur, v_cur)."""
        vb, wb = self.vb, self.wb
        mc = vb.mod(e0c)
        qc, kc, vc = vb.self_qkv(xc, mc, *rc)
        if n_cur is not None and n_cur < xc.shape[1]:
            return self._fused(xc, mc, qc, kc, vc, ctx_c, xv, e0v, ctx_v, n_cur, vmask)
        mf = mv = None
        if xf is not None:
            mf = vb.mod(e0f)
            qf, kf, vf = vb.self_qkv(xf, mf, *rf)
        if xv is not None:
            mv = wb.mod(e0v)
            qv, kv, vv = wb.self_qkv(xv, mv)          # value tokens: no RoPE
        sdpa = F.scaled_dot_product_attention
        if self._owner.cfg.attn_impl == "joint":
            if vmask is not None:
                raise ValueError("value_video_dropout needs attn_impl 'split'")
            qs, ks, vs, lens = [qc], [kc], [vc], [qc.shape[2]]
            for extra in ((qf, kf, vf) if xf is not None else None, (qv, kv, vv) if xv is not None else None):
                if extra is not None:
                    qs.append(extra[0]); ks.append(extra[1]); vs.append(extra[2]); lens.append(extra[0].shape[2])
            lc = lens[0]
            lf = qf.shape[2] if xf is not None else 0
            lv = qv.shape[2] if xv is not None else 0
            mask = mot_mask(lc, lf, lv, xc.device)
            o = sdpa(torch.cat(qs, 2), torch.cat(ks, 2), torch.cat(vs, 2), attn_mask=mask)
            oc, of, ov = o[:, :, :lc], o[:, :, lc:lc + lf], o[:, :, lc + lf:]
        else:
            oc = sdpa(qc, kc, vc)
            of = sdpa(qf, torch.cat([kc, kf], 2), torch.cat([vc, vf], 2)) if xf is not None else None
            ov = sdpa(qv, torch.cat([kc, kv], 2), torch.cat([vc, vv], 2), attn_mask=vmask) if xv is not None else None
        ckv = vb.cross_kv(ctx_c) if ckv is None else ckv
        xc = vb.finish(xc, unheads(oc), mc, ckv)
        if xf is not None:
            xf = vb.finish(xf, unheads(of), mf, ckv)
        if xv is not None:
            xv = wb.finish(xv, unheads(ov), mv, wb.cross_kv(ctx_v))
        return xc, xf, xv, kc, vc

    def _fused(self, x, m, q, k, v, ctx_c, xv, e0v, ctx_v, lc, vmask=None):
        """Split attention over [current ‖ future] tokens computed in one pass (see forward)."""
        vb, wb = self.vb, self.wb
        sdpa = F.scaled_dot_product_attention
        kc, vc = k[:, :, :lc], v[:, :, :lc]
        o = torch.cat([sdpa(q[:, :, :lc], kc, vc), sdpa(q[:, :, lc:], k, v)], 2)
        ov = None
        if xv is not None:
            mv = wb.mod(e0v)
            qv, kv, vv = wb.self_qkv(xv, mv)
            ov = sdpa(qv, torch.cat([kc, kv], 2), torch.cat([vc, vv], 2), attn_mask=vmask)
        x = vb.finish(x, unheads(o), m, vb.cross_kv(ctx_c))
        if xv is not None:
            xv = wb.finish(xv, unheads(ov), mv, wb.cross_kv(ctx_v))
        return x, None, xv, kc, vc
