"""``curate filter``'s rules (paper Appendix E) as small classes, and which released lerobot
honours which part of an output (:func:`_honoured`).

A rule is a :class:`Rule` subclass registered in :data:`REGISTRY` (docs/architecture.md, "How to
add a filter rule"). :meth:`Rule.decide` is pure: per-row Δ (and, for an episode rule, per-episode
quality) in, a :class:`Decision` out — per quality row whether a cut keeps it, its weight, and for
every row it does not keep the reason code, the value compared and the threshold (what
``dropped.parquet`` records). κ is computed once over the rows of every selected dataset together.

* :class:`TopFraction` (``top``, default F=0.7): keep row t iff Δ_t ≥ κ, κ the top-F threshold of
  all finite Δ;
* :class:`Binary` (``binary``): κ = 0;
* :class:`AWR` (``awr``): w = min(exp(τΔ), δ), weights only (NaN Δ weigh 1.0), nothing dropped;
* :class:`EpisodeQuality` (``episodes``): whole episodes whose ``quality`` is in the top F (or ≥
  ``min_quality``).

Rows with a NaN Δ (or an episode with a NaN quality) are never kept by a threshold rule.
"""
from __future__ import annotations

import abc

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from ..errors import InputError
from ..value.advantage import awr_weights, filter_weights, top_fraction_threshold
from .filter_quality import Quality, _episode_quality

if TYPE_CHECKING:  # why: annotations only; filter imports this module (a true cycle)
    from .filter import FilterConfig

MODES = ("cut", "weights")

# per-row reason codes of a Decision (0: kept by the rule)
KEPT, BELOW, NOT_FINITE = 0, 1, 2


@dataclass
class Decision:
    """A rule's verdict over N quality rows.

    ``keep`` (N,) bool: the rows a cut keeps; ``weight`` (N,) float32: ``sample_weights.parquet`` in
    weights mode; ``code`` (N,) int8: :data:`KEPT`, :data:`BELOW` (value < threshold) or
    :data:`NOT_FINITE`; ``value`` (N,) float64: what the rule compared per row (Δ, or the row's
    episode quality); ``threshold``: what it was compared with (κ or κ_episodes; None: no threshold)."""
    keep: np.ndarray
    weight: np.ndarray
    code: np.ndarray
    value: np.ndarray
    threshold: float | None = None
    kappa: float | None = None
    kappa_episodes: float | None = None


class Rule(abc.ABC):
    """One filter rule. Subclasses set ``name`` (the ``filter.rule`` value), ``subject`` (the name of
    the compared value in ``dropped.parquet`` reasons) and implement :meth:`decide`."""

    name: ClassVar[str]
    subject: ClassVar[str] = "delta"
    weights_only: ClassVar[bool] = False  # produces weights, not a filter: --mode weights only
    continuous: ClassVar[bool] = False  # weights other than 0/1 (RA-BC encoding, lerobot warning)
    uses_episode_quality: ClassVar[bool] = False  # decide() needs episodes.parquet's quality

    def __init__(self, cfg: "FilterConfig"):
        self.cfg = cfg

    @abc.abstractmethod
    def decide(self, delta: np.ndarray, row_sel: np.ndarray, row_ep: np.ndarray | None = None,
               quality: np.ndarray | None = None, ep_sel: np.ndarray | None = None) -> Decision:
        """``delta`` (N,) per-row Δ (NaN allowed); ``row_sel`` (N,) bool: rows of the selected
        datasets (κ is computed over them); ``row_ep`` (N,) episode id per row, ``quality`` (E,) and
        ``ep_sel`` (E,) bool — given when :attr:`uses_episode_quality`."""

    def report_params(self) -> dict:
        """The parameters ``filter_report.json`` records (None: not used by this rule)."""
        return {"top": None, "tau": None, "clip": None}

    def reason(self, code: int) -> str:
        """The ``dropped.parquet`` reason of a code, e.g. ``delta_below_kappa``."""
        return f"{self.subject}_below_kappa" if code == BELOW else f"{self.subject}_not_finite"


def _threshold(delta: np.ndarray, kappa: float) -> Decision:
    """Keep Δ ≥ κ (NaN never), as 0/1 weights."""
    finite = np.isfinite(delta)
    keep = filter_weights(np.where(finite, delta, -np.inf), kappa).astype(bool)
    code = np.where(keep, KEPT, np.where(finite, BELOW, NOT_FINITE)).astype(np.int8)
    return Decision(keep, keep.astype(np.float32), code, np.asarray(delta, np.float64), kappa, kappa=kappa)


class TopFraction(Rule):
    """Keep the rows whose Δ is in the top ``cfg.top`` fraction of all finite Δ (one κ)."""
    name = "top"

    def decide(self, delta, row_sel, row_ep=None, quality=None, ep_sel=None) -> Decision:
        finite = np.isfinite(delta)
        return _threshold(delta, top_fraction_threshold(delta[row_sel & finite], self.cfg.top))

    def report_params(self) -> dict:  # (top is recorded as None when a min_quality is configured too)
        return {**super().report_params(), "top": self.cfg.top if self.cfg.min_quality is None else None}


class Binary(Rule):
    """Keep the rows with Δ ≥ 0 (κ = 0)."""
    name = "binary"

    def decide(self, delta, row_sel, row_ep=None, quality=None, ep_sel=None) -> Decision:
        return _threshold(delta, 0.0)


class AWR(Rule):
    """Advantage-weighted regression weights min(exp(τΔ), δ); a NaN Δ weighs 1.0; nothing dropped."""
    name = "awr"
    weights_only = True
    continuous = True

    def decide(self, delta, row_sel, row_ep=None, quality=None, ep_sel=None) -> Decision:
        finite = np.isfinite(delta)
        weight = np.where(finite, awr_weights(np.where(finite, delta, 0.0), self.cfg.tau, self.cfg.clip),
                          1.0).astype(np.float32)
        n = len(delta)
        return Decision(np.ones(n, bool), weight, np.zeros(n, np.int8), np.asarray(delta, np.float64))

    def report_params(self) -> dict:
        return {**super().report_params(), "tau": self.cfg.tau, "clip": self.cfg.clip}


class EpisodeQuality(Rule):
    """Keep whole episodes whose quality is in the top ``cfg.top`` (or ≥ ``cfg.min_quality``)."""
    name = "episodes"
    subject = "quality"
    uses_episode_quality = True

    def decide(self, delta, row_sel, row_ep=None, quality=None, ep_sel=None) -> Decision:
        qual = np.asarray(quality, np.float64)
        if self.cfg.min_quality is not None:
            k = float(self.cfg.min_quality)
        else:
            k = top_fraction_threshold(qual[ep_sel], self.cfg.top)
        ok = np.isfinite(qual)
        ep_keep = ok & (qual >= k)
        ep_code = np.where(ep_keep, KEPT, np.where(ok, BELOW, NOT_FINITE)).astype(np.int8)
        keep = ep_keep[row_ep]
        return Decision(keep, keep.astype(np.float32), ep_code[row_ep], qual[row_ep], k, kappa_episodes=k)

    def report_params(self) -> dict:
        return {**super().report_params(), "top": self.cfg.top if self.cfg.min_quality is None else None}


REGISTRY: dict[str, type[Rule]] = {c.name: c for c in (TopFraction, Binary, AWR, EpisodeQuality)}
RULES = tuple(REGISTRY)


def make_rule(cfg: "FilterConfig") -> Rule:
    return REGISTRY[cfg.rule](cfg)


def apply_rule(cfg: FilterConfig, q: Quality, qdir: Path, names: list[str], row_sel: np.ndarray) -> Decision:
    """The rule's :class:`Decision` over every quality row; κ from the rows ``row_sel`` (datasets ``names``)."""
    delta = q.delta
    finite = np.isfinite(delta)
    if not finite[row_sel].any():
        raise InputError("no finite advantage", qdir / "chunks.parquet",
                         f"every one of {int(row_sel.sum())} Δ values is NaN / inf; rescore with `curate score`")
    rule = make_rule(cfg)
    if rule.uses_episode_quality:
        return rule.decide(delta, row_sel, q.row_ep, _episode_quality(qdir, q), np.isin(q.dataset, names))
    return rule.decide(delta, row_sel)


def _honoured(mode: str, H: int, zero: int) -> dict:
    """Which released lerobot honours which part of an output (and what it does not)."""
    rabc_cmd = (f"lerobot-train --use_rabc=true --policy.chunk_size={H} (--rabc_kappa 0.01, the default) with a "
                "policy whose forward takes reduction= (lerobot 0.4.4: pi0, pi0.5, SmolVLA; ACT and Diffusion raise "
                "TypeError there)")
    out = {"dataset": ("the kept runs as episodes: every LeRobot v3.0 reader (lerobot >= 0.4)" if mode == "cut" else
                       "the whole source, unweighted: every LeRobot v3.0 reader (lerobot >= 0.4)"),
           "sarm_progress.parquet": f"lerobot 0.4.4's RA-BC reproduces the rule (0/1 rules: every frame but each "
                                    f"episode's last; AWR: the same order, not the ratios) under {rabc_cmd}",
           "sample_weights.parquet": "no released lerobot (the static sample-weighting proposal); curate's own "
                                     "benchmarks read it",
           "wvm_progress.parquet": "the WVM value V per frame, for inspection; RA-BC pointed at it "
                                   "(--rabc_progress_path) weighs by V's progress, not by the rule",
           "meta/curate_lineage.parquet": "curate (check, joins to quality/); lerobot loads the dataset and ignores it"}
    out["lerobot_train"] = {
        "plain": f"lerobot-train --dataset.repo_id=local/NAME --dataset.root=DATASET --policy.type=act "
                 f"--policy.chunk_size={H} --policy.n_action_steps={H}",
        "rabc": f"lerobot-train --dataset.repo_id=local/NAME --dataset.root=DATASET --policy.type=pi0 "
                f"--policy.chunk_size={H} --use_rabc=true"}
    if zero:
        out["warning"] = (f"{zero} frames weigh 0 under the rule but are in the dataset: released lerobot trains on "
                          f"them at full weight unless RA-BC is on ({rabc_cmd})")
    return out
