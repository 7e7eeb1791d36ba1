"""The statistics of the peers comparison, after Agarwal et al. (2021), "Deep reinforcement learning
at the edge of the statistical precipice": interquartile mean (IQM) and mean with 95% bootstrap
confidence intervals, the probability of improvement with its interval, and performance profiles.

Every interval comes from :func:`scipy.stats.bootstrap` (percentile method). Each task is summarized
on its own, so resampling the runs of each method on one task is the paper's stratified bootstrap
(strata = tasks); in a comparison of two methods each method's runs are resampled on their own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Estimate", "iqm", "interval", "iqm_and_mean", "iqm_ratio", "probability_of_improvement",
           "performance_profile", "RESAMPLES"]

RESAMPLES = 10_000  #: bootstrap resamples of every interval
CONFIDENCE = 0.95


@dataclass(frozen=True)
class Estimate:
    """A point estimate and its 95% bootstrap interval ``[low, high]``."""

    value: float
    low: float
    high: float

    def __str__(self) -> str:
        return f"{_fmt(self.value)} [{_fmt(self.low)}, {_fmt(self.high)}]"

    def above(self, x: float) -> bool:
        return self.low > x

    def below(self, x: float) -> bool:
        return self.high < x


def _fmt(x: float) -> str:
    if not np.isfinite(x):
        return "n/a"
    return f"{x:,.0f}" if abs(x) >= 1_000 else f"{x:.3f}" if abs(x) < 10 else f"{x:.1f}"


def iqm(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """The interquartile mean: the mean of the values left when 25% are trimmed from each end
    (``scipy.stats.trim_mean(x, 0.25)``, as rliable computes it; of 10 runs, the middle 6)."""
    from scipy.stats import trim_mean

    return trim_mean(x, 0.25, axis=axis)


def _mean(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis)


def _check(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1 or x.size == 0 or not np.isfinite(x).all():
        raise ValueError(f"Invalid {name}: expected a non-empty 1-D array of finite scores, got {x!r}")
    return x


def interval(statistic, *samples: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """The 95% percentile-bootstrap interval of ``statistic(*samples, axis=-1)`` (each sample
    resampled on its own); a sample of one run gives the point itself."""
    from scipy.stats import bootstrap

    if min(s.size for s in samples) < 2 or all(np.ptp(s) == 0 for s in samples):
        v = float(statistic(*samples, axis=-1))
        return v, v
    res = bootstrap(samples, statistic, n_resamples=RESAMPLES, confidence_level=CONFIDENCE, method="percentile",
                    paired=False, vectorized=True, rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def iqm_and_mean(scores: np.ndarray, *, seed: int = 0) -> tuple[Estimate, Estimate]:
    """``(IQM, mean)`` of one method's per-run scores on one task, each with its 95% interval."""
    x = _check(scores, "scores")
    out = []
    for stat in (iqm, _mean):
        lo, hi = interval(stat, x, seed=seed)
        out.append(Estimate(float(stat(x)), lo, hi))
    return out[0], out[1]


def _ratio(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    return iqm(x, axis=axis) / iqm(y, axis=axis)


def iqm_ratio(x: np.ndarray, y: np.ndarray, *, seed: int = 0) -> Estimate:
    """IQM(x) / IQM(y) with its 95% interval (each method's runs resampled on their own): e.g. the
    env steps one method needs to a target as a fraction of another's."""
    x, y = _check(x, "x"), _check(y, "y")
    if not (iqm(y) > 0 and (y > 0).all()):
        raise ValueError(f"Invalid y: expected positive scores (the ratio's denominator), got {y!r}")
    lo, hi = interval(_ratio, x, y, seed=seed)
    return Estimate(float(_ratio(x, y)), lo, hi)


def _poi(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    a = np.expand_dims(np.moveaxis(x, axis, -1), -1)
    b = np.expand_dims(np.moveaxis(y, axis, -1), -2)
    return ((a > b) + 0.5 * (a == b)).mean(axis=(-1, -2))


def probability_of_improvement(x: np.ndarray, y: np.ndarray, *, seed: int = 0) -> Estimate:
    """P(X > Y): the probability that a run of method X scores higher than a run of method Y on the
    task (ties count one half; the Mann-Whitney U statistic over ``len(x) * len(y)``), with its
    95% interval (each method's runs resampled on their own)."""
    x, y = _check(x, "x"), _check(y, "y")
    lo, hi = interval(_poi, x, y, seed=seed)
    return Estimate(float(_poi(x, y)), lo, hi)


def performance_profile(scores: np.ndarray, taus: np.ndarray, *, seed: int = 0, resamples: int = 2_000
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(fraction, low, high)``: for each threshold ``tau``, the fraction of runs scoring above it,
    with a 95% bootstrap band (``resamples`` resamples: a band to draw, not a figure to quote)."""
    from scipy.stats import bootstrap

    x = _check(scores, "scores")
    taus = np.asarray(taus, dtype=np.float64)

    def frac(s: np.ndarray, axis: int = -1) -> np.ndarray:
        s = np.moveaxis(s, axis, -1)
        # [..., T]; scipy wants the thresholds first and the resamples last: [T, ...]
        return np.moveaxis((s[..., None, :] > taus[:, None]).mean(axis=-1), -1, 0)

    point = frac(x)
    if x.size < 2 or np.ptp(x) == 0:
        return point, point.copy(), point.copy()
    res = bootstrap((x,), frac, n_resamples=resamples, confidence_level=CONFIDENCE, method="percentile",
                    vectorized=True, rng=np.random.default_rng(seed))
    return point, np.asarray(res.confidence_interval.low), np.asarray(res.confidence_interval.high)
