r"""Hyperparameter sweeps as one batched run: every setting of a grid times the trials, one agent each.

``train.py --sweep "sga.lr=0.05,0.1,0.2,0.4,0.8 sga.gamma=0.5,0.8,0.9,0.95,0.99" --trials 30`` runs the 25
settings x 30 trials as one batch of 750 agents (trials mode, any learner, any environment). The
spec is whitespace-separated ``name=values`` items; ``values`` is a comma-separated list, or
``log:low:high:n`` (``n`` values spaced evenly in log) or ``lin:low:high:n``. The grid is the
product in the order given (the first name varies slowest). Names are the settings each learner takes
per agent (its registration's ``sweepable``, :func:`sweepable`): dotted (``sga.lr``, ``q.alpha``) or
their short flags (``lr``, ``q-alpha``); the table and ``sweep.csv`` name them dotted.

Rows: setting ``s``, trial ``k`` is row ``s * trials + k`` and draws from the random streams of
trial index ``first_trial + k`` (common random numbers): every setting meets the same initial
weights, start states and noise, and row ``(s, k)`` computes exactly what trial ``k`` of a plain run
with setting ``s`` computes. Each setting's figures are over its own ``trials``.

In shared mode (one policy over many envs, e.g. a Gymnasium task) a grid cannot be one batch: the
settings are run one after another in this process (:func:`torchsga.experiment.runner.run_sweep`),
each its own run folder ``<logdir>/<sweep folder>/<setting>`` (``sga.lr=0.01__sga.gamma=0.9``) with
the config's seed, so each computes exactly what a plain run of its setting computes; the result is a
:class:`SweepResult` (the settings' final figures, each with its run's 95% interval; ``sweep.csv`` in
the sweep folder).

Per setting of a trials-mode sweep (:class:`SweepTable`, ``sweep.csv``): the final level (the run's final figure: mean
reward per step over the last ``summary_window`` steps, or of the last 100 episodes), the area under
the curve (the mean reward per step over the whole run) and the early level (mean reward per step
over the first tenth of the run), each as the mean over trials with its 95% t-interval.
"""

from __future__ import annotations

import csv
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from torchsga._atomic import atomic_open, save_figure
from torchsga.experiment.config import Config, ConfigError, check_sweep, parse_sweep, sweep_label, sweepable
from torchsga.plots.figures import agg_figure, finish_axes
from torchsga.stats import t_quantile

__all__ = ["sweepable", "parse_sweep", "check_sweep", "sweep_settings", "SweepTable", "sweep_table",
           "write_sweep_csv", "plot_sensitivity", "SweepResult", "setting_folder", "setting_folders",
           "write_shared_sweep_csv"]


def sweep_settings(config: Config) -> list[dict[str, float]]:
    """The grid of ``config.run.sweep``: one dict of flat name -> value per setting, in the order of
    the rows (checked by :func:`check_sweep` when the config was built)."""
    grid = parse_sweep(config.run.sweep, config.run.learner, config.mode)
    names = list(grid)
    return [dict(zip(names, values)) for values in itertools.product(*grid.values())]


@dataclass
class SweepTable:
    """The figures of every setting (see the module docs): each ``[S]``, CI half-widths beside."""

    settings: list[dict[str, float]]
    trials: int
    final: Tensor
    final_ci: Tensor
    auc: Tensor
    auc_ci: Tensor
    early: Tensor
    early_ci: Tensor

    @property
    def names(self) -> list[str]:
        return list(self.settings[0])

    @property
    def best(self) -> int:
        """The setting with the highest final level (NaN last)."""
        return int(torch.nan_to_num(self.final, nan=-math.inf).argmax())

    def label(self, s: int) -> str:
        return sweep_label(self.settings[s])

    def summary(self) -> str:
        b = self.best
        return (f"best of {len(self.settings)} settings: {self.label(b)}: final {float(self.final[b]):.3f} +- "
                f"{float(self.final_ci[b]):.3f} (95% CI over {self.trials} trials)")

    def metrics(self, s: int) -> dict[str, float]:
        return {"sweep/final": float(self.final[s]), "sweep/final_ci95": float(self.final_ci[s]),
                "sweep/auc": float(self.auc[s]), "sweep/early": float(self.early[s])}


def sweep_table(settings: list[dict[str, float]], final_per_row: Tensor, curve: Tensor) -> SweepTable:
    """Group the rows ``s * trials + k`` of a sweep run: ``final_per_row`` ``[S * trials]`` and the
    binned curve ``[bins, S * trials]`` give each setting's figures."""
    S = len(settings)
    R = final_per_row.numel()
    if R % S:
        raise ValueError(f"Invalid rows: {R} rows for {S} settings (expected a multiple)")
    K = R // S
    bins = curve.shape[0]
    early_bins = max(1, bins // 10)
    per_row_auc = curve.double().mean(0)
    per_row_early = curve[:early_bins].double().mean(0)
    t: dict[str, Tensor] = {}
    for key, values in (("final", final_per_row), ("auc", per_row_auc), ("early", per_row_early)):
        t[key], t[f"{key}_ci"] = _setting_mean_ci(values.double().reshape(S, K))
    return SweepTable(settings, K, **t)


def _setting_mean_ci(x: Tensor) -> tuple[Tensor, Tensor]:
    """Per row of ``x`` ``[S, K]``, over its non-NaN entries: the mean and the half-width of its 95%
    t-interval (:func:`torchsga.stats.mean_ci`, for all settings at once; NaN where a row has fewer
    than 2 entries, the mean NaN where it has none)."""
    seen = ~x.isnan()
    n = seen.sum(1)
    zero = torch.zeros((), dtype=x.dtype)
    mean = torch.where(seen, x, zero).sum(1) / n.to(x.dtype)
    var = torch.where(seen, x - mean[:, None], zero).square().sum(1) / (n - 1).to(x.dtype)
    t = torch.tensor([t_quantile(int(k) - 1) if k >= 2 else math.nan for k in n.tolist()], dtype=x.dtype)
    return mean, t * var.sqrt() / n.to(x.dtype).sqrt()


def write_sweep_csv(path: Path, table: SweepTable) -> Path:
    """``sweep.csv``: one row per setting: its values, then final / auc / early with 95% CI bounds."""
    with atomic_open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        head = ["setting", *table.names, "trials"]
        for key in ("final", "auc", "early"):
            head += [f"{key}_mean", f"{key}_ci95_low", f"{key}_ci95_high"]
        w.writerow(head)
        for s, setting in enumerate(table.settings):
            row: list[Any] = [s, *(_exact(v) for v in setting.values()), table.trials]
            for key in ("final", "auc", "early"):
                m, h = float(getattr(table, key)[s]), float(getattr(table, f"{key}_ci")[s])
                row += [f"{m:.6g}", f"{m - h:.6g}", f"{m + h:.6g}"]
            w.writerow(row)
    return Path(path)


#: the most lines a panel of :func:`plot_sensitivity` draws (a 300-value grid would draw 300 and a legend of 300)
MAX_LINES = 8


def _spread(values: list[float], keep: float) -> list[float]:
    """At most :data:`MAX_LINES` of the sorted ``values``, evenly spread, ``keep`` among them."""
    if len(values) <= MAX_LINES:
        return values
    picked = {values[round(i * (len(values) - 1) / (MAX_LINES - 2))] for i in range(MAX_LINES - 1)}
    return sorted(picked | {keep})


def plot_sensitivity(table: SweepTable, path: Path, *, reference: dict[str, float] | None = None,
                     title: str = "", ylabel: str = "final level") -> Any:
    """The final level against each swept hyperparameter (one panel each), one line per value of the
    next swept one (at most :data:`MAX_LINES`, evenly spread and the best setting's among them; the
    others held at the best setting's values), 95% bands; ``reference`` (e.g.
    the paper's setting) marked by a dashed line. Returns the figure (also saved to ``path``)."""
    names = table.names
    best = table.settings[table.best]
    fig = agg_figure(figsize=(5.0 * len(names), 3.8))
    for j, x_name in enumerate(names):
        ax = fig.add_subplot(1, len(names), j + 1)
        others = [n for n in names if n != x_name]
        line_name = others[0] if others else None
        line_values = _spread(sorted({s[line_name] for s in table.settings}), best[line_name]) if line_name else [None]
        for lv in line_values:
            idx = [s for s, st in enumerate(table.settings)
                   if (line_name is None or st[line_name] == lv)
                   and all(st[o] == best[o] for o in others[1:])]
            idx.sort(key=lambda s: table.settings[s][x_name])
            xs = [table.settings[s][x_name] for s in idx]
            m = table.final[idx].numpy()
            h = torch.nan_to_num(table.final_ci[idx]).numpy()
            label = f"{line_name}={lv:g}" if line_name else None
            line, = ax.plot(xs, m, marker="o", label=label)
            ax.fill_between(xs, m - h, m + h, color=line.get_color(), alpha=0.2)
        xs_all = [s[x_name] for s in table.settings]
        if min(xs_all) > 0 and max(xs_all) / min(xs_all) >= 10:
            ax.set_xscale("log")
            ax.minorticks_off()
        ticks = sorted(set(xs_all))
        if len(ticks) <= 12:  # the swept values themselves, as written
            ax.set_xticks(ticks)
            ax.set_xticklabels([f"{v:g}" for v in ticks])
        if reference and x_name in reference:
            ax.axvline(reference[x_name], color="black", linestyle="--", linewidth=1,
                       label=f"paper: {x_name}={reference[x_name]:g}")
        finish_axes(fig, ax, xlabel=x_name, ylabel=ylabel)
    if title:
        fig.suptitle(title)
        fig.tight_layout()
    save_figure(fig, path, dpi=110)
    return fig


# ---- shared mode: one run per setting ------------------------------------------------------------------
def _exact(value: float) -> str:
    """``value`` written so that it reads back as the same float: ``{:g}`` where that is exact
    (``0.01``, ``1``, ``1e-05``), else the shortest text that is (``repr``: ``0.1234561``)."""
    short = f"{value:g}"
    return short if float(short) == value else repr(float(value))


def setting_folder(setting: dict[str, float]) -> str:
    """The run folder's name of one setting of a shared-mode sweep: ``sga.lr=0.01__sga.gamma=0.9``
    (each value exact: two settings never share a name)."""
    return "__".join(f"{k}={_exact(v)}" for k, v in setting.items())


def setting_folders(settings: list[dict[str, float]]) -> list[str]:
    """The run folders' names of a shared-mode sweep's settings (:func:`setting_folder`), checked
    to differ before any setting runs (a ConfigError naming the one that repeats)."""
    names = [setting_folder(s) for s in settings]
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise ConfigError(f"Invalid sweep value: two settings would share the run folder {name!r} (expected "
                              "settings that differ)")
        seen.add(name)
    return names


@dataclass
class SweepResult:
    """A shared-mode sweep: one :class:`~torchsga.experiment.loop.RunResult` per setting, in the
    grid's order (:func:`sweep_settings`). ``run_dir``: the folder holding the settings' run folders
    and ``sweep.csv`` (None without logging)."""

    config: Config
    settings: list[dict[str, float]]
    results: list[Any]
    run_dir: Path | None = None
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def final(self) -> list[float]:
        """Each setting's final figure (its run's ``final_mean``)."""
        return [r.final_mean for r in self.results]

    @property
    def best(self) -> int:
        """The setting with the highest final figure (NaN last)."""
        finals = [-math.inf if math.isnan(f) else f for f in self.final]
        return finals.index(max(finals))

    @property
    def figure(self) -> str:
        """What the final figure is: the mean report figure of the last 100 episodes, or the mean
        reward per step over the last ``summary_window`` steps."""
        r = self.results[0]
        if r.episodic:
            return f"mean {'return' if r.config.log.report == 'return' else 'episode length'} of the last 100 episodes"
        return f"mean reward per step over the last {r.window:,} steps"

    def table(self) -> list[str]:
        """The settings' final figures as the lines of a Markdown table, the best marked with ``*``."""
        names = list(self.settings[0])
        lines = ["| " + " | ".join([*names, "final", "95% CI", "env steps", "run folder"]) + " |",
                 "|" + "---:|" * (len(names) + 3) + "---|"]
        for s, (setting, r) in enumerate(zip(self.settings, self.results)):
            mark = " *" if s == self.best else ""
            folder = r.run_dir.name if r.run_dir is not None else "-"
            lines.append("| " + " | ".join([*(_exact(v) for v in setting.values()), f"{r.final_mean:.3f}{mark}",
                                            f"+- {r.final_ci:.3f}", f"{r.runner.steps_done:,}", folder]) + " |")
        return lines

    def summary(self) -> str:
        b, r = self.best, self.results[self.best]
        where = f" | {self.run_dir}" if self.run_dir is not None else ""
        wall = sum(x.wall_time for x in self.results)
        return "\n".join([*self.table(),
                          f"{self.config.run.learner} sweep on {r.runner.label} in shared mode, {len(self.settings)} "
                          f"settings, one run each ({self.figure}): best {sweep_label(self.settings[b])}: "
                          f"{r.final_mean:.3f} +- {r.final_ci:.3f} | {wall:.1f} s{where}"])


def write_shared_sweep_csv(path: Path, result: SweepResult) -> Path:
    """``sweep.csv`` of a shared-mode sweep: one row per setting: its values, the final figure with its
    run's 95% CI bounds, the env steps run and the setting's run folder."""
    with atomic_open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["setting", *result.settings[0], "final_mean", "final_ci95_low", "final_ci95_high", "env_steps",
                    "run_dir"])
        for s, (setting, r) in enumerate(zip(result.settings, result.results)):
            m, h = r.final_mean, r.final_ci
            w.writerow([s, *(_exact(v) for v in setting.values()), f"{m:.6g}", f"{m - h:.6g}", f"{m + h:.6g}",
                        r.runner.steps_done, r.run_dir.name if r.run_dir is not None else ""])
    return Path(path)
