"""Mean learning curves across trials with 95% confidence bands."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from torchsga.plots.figures import agg_figure, finish_axes
from torchsga.stats import t_quantile

__all__ = ["curve_band", "plot_learning_curves"]


def curve_band(curve: Tensor, level: float = 0.95) -> tuple[Tensor, Tensor, Tensor]:
    """``curve`` ``[n_bins, K]`` per-trial values -> mean, lower and upper band ``[n_bins]``
    (Student-t interval across the ``K`` trials)."""
    K = curve.shape[1]
    # in blocks of bins, so that a long curve never needs a temporary as large as itself
    parts = [(c.double().mean(1), c.double().std(1) if K > 1 else None) for c in curve.split(512)]
    mean = torch.cat([m for m, _ in parts]) if parts else torch.zeros(0, dtype=torch.float64)
    if K < 2:
        return mean, mean, mean
    half = t_quantile(K - 1, level) * torch.cat([s for _, s in parts]) / K**0.5
    return mean, mean - half, mean + half


def _coarsen(steps: Tensor, curve: Tensor, max_points: int) -> tuple[Tensor, Tensor]:
    """Average groups of ``g`` adjacent bins so that at most ``max_points`` remain; each point sits
    at its group's last step, and a trailing partial group becomes a last point of its own, so the
    curve reaches the run's end. Each trial's coarse value is its mean over the group."""
    n = curve.shape[0]
    if n <= max_points:
        return steps, curve
    g = -(-n // max_points)
    m = n // g
    xs, ys = steps[: m * g].view(m, g)[:, -1], curve[: m * g].reshape(m, g, -1).mean(1)
    if m * g < n:
        xs, ys = torch.cat([xs, steps[-1:]]), torch.cat([ys, curve[m * g :].mean(0, keepdim=True)])
    return xs, ys


def plot_learning_curves(
    curves: Mapping[str, tuple[Tensor, Tensor]],
    path: str | Path | None = None,
    *,
    title: str = "",
    ylabel: str = "mean reward per step",
    xlabel: str = "step",
    max_points: int = 500,
) -> Any:
    """Plot ``{label: (bin_end_steps [n_bins], per-trial curve [n_bins, K])}`` as mean lines with
    95% bands; save a PNG to ``path`` if given. Returns the figure (a ``Figure`` on its own Agg
    canvas, unknown to pyplot: nothing to close). Curves longer than ``max_points`` bins are drawn
    from averages of adjacent bins (the picture cannot show more)."""
    def band(steps: Tensor, curve: Tensor) -> tuple[Any, Any, Any, Any]:  # the coarse per-trial values end here
        steps, curve = _coarsen(steps, curve, max_points)
        return steps.cpu().numpy(), *(v.cpu().numpy() for v in curve_band(curve))

    fig = agg_figure((7, 4.2), dpi=110)
    ax = fig.subplots()
    for label, (steps, curve) in curves.items():
        x, mean, lo, hi = band(steps, curve)
        line = ax.plot(x, mean, label=f"{label} ({curve.shape[1]} trials)", lw=1.6)[0]
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.25, lw=0)
    ax.axhline(0.0, color="0.5", lw=0.8, ls=":")
    return finish_axes(fig, ax, xlabel=xlabel, ylabel=ylabel, title=title, path=path)
