"""Reproduce section 4.3 of Kimura, Miyazaki & Kobayashi (1997) on crawler model v1.

``python train.py --experiment paper`` runs every curve of Figures 10 and 12-16 with 100 trials
each, draws Figure 17, and writes ``reports/paper/``: one PNG per figure, the curves as CSV, and
``REPORT.md`` with the paper's claims, the criterion fixed in advance for each, the measured
numbers and a verdict; then the paper's future work (history windows), a tuned comparison, and
the authors' next step: actor-critic (Kimura & Kobayashi 1998) against SGA, with its own criteria.
"""

from __future__ import annotations

import math
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
from torch import Tensor

from torchsga._atomic import save_figure
from torchsga._primitives import categorical_sample
from torchsga.envs.plotting import animate_gait, plot_trajectory
from torchsga.experiment.config import Config, ConfigError
from torchsga.experiment.preflight import check_folder
from torchsga.experiment.runner import Runner, _torch_threads
from torchsga.experiment.sweep import plot_sensitivity, sweep_table
from torchsga.plots import plot_learning_curves
from torchsga.plots.curves import curve_band
from torchsga.stats import mean_ci, welch_ci
from torchsga.studies.registry import StudyCall
from torchsga.studies.writing import markdown_table, write_csv, write_markdown

__all__ = ["PaperRun", "paper_runs", "ac_runs", "ac_verdicts", "run_paper", "CLAIMS"]

EARLY_STEPS = 2_000  # "early performance" window (claim 3)
FINAL_STEPS = 1_000  # "final performance" window (every claim on final levels)


@dataclass(frozen=True)
class PaperRun:
    key: str
    label: str
    learner: str
    observation: int | str
    steps: int
    overrides: dict[str, Any] = field(default_factory=dict)


def paper_runs(discrete_steps: int = 10_000, continuous_steps: int = 30_000) -> list[PaperRun]:
    runs = []
    for k in (2, 3, 4, 7, 8):
        runs.append(PaperRun(f"sga_c{k * k}", f"SGA, {k * k} cells", "sga", k, discrete_steps))
    for k in (2, 3, 4, 8):
        runs.append(PaperRun(f"q_c{k * k}", f"Q-learning, {k * k} cells", "q", k, discrete_steps))
        runs.append(PaperRun(f"jsj_c{k * k}", f"JSJ, {k * k} cells", "jsj", k, discrete_steps))
    runs.append(PaperRun("sga_cont", "SGA, continuous", "sga", "continuous", continuous_steps))
    runs.append(PaperRun("q_cont", "linear Q, temp 1000/(100+t)", "q", "continuous", continuous_steps))
    runs.append(PaperRun("q_cont_t2", "linear Q, temp 10000/(1000+t)", "q", "continuous", continuous_steps,
                         {"q_temp_numerator": 10_000.0, "q_temp_offset": 1_000.0}))
    runs += history_runs(discrete_steps)
    runs += ac_runs(discrete_steps, continuous_steps)
    return runs


#: the paper's future work (section 5): SGA on a finite history window of the last m observations
HISTORY_CELLS = (2, 3)  # k: 4 and 9 cells
HISTORY_LENGTHS = (2, 3)  # m = 1 is the memory-less run above


def history_runs(discrete_steps: int = 10_000) -> list[PaperRun]:
    return [PaperRun(f"sga_c{k * k}_h{m}", f"SGA, {k * k} cells, last {m} obs", "sga", k, discrete_steps,
                     {"history": m})
            for k in HISTORY_CELLS for m in HISTORY_LENGTHS]


#: the authors' next step (Kimura & Kobayashi 1998): actor-critic against SGA at these cells per joint
#: (4, 16 and 64 cells) and with continuous input, at ac's defaults
AC_CELLS = (2, 4, 8)
#: (condition key, words): the runs ``ac_<key>`` and ``sga_<key>`` compared
AC_CONDITIONS = (("c4", "4 cells"), ("c16", "16 cells"), ("c64", "64 cells"), ("cont", "continuous input"))


def ac_runs(discrete_steps: int = 10_000, continuous_steps: int = 30_000) -> list[PaperRun]:
    """Actor-critic (``--learner ac`` at its defaults) beside the SGA runs of :func:`paper_runs`."""
    runs = [PaperRun(f"ac_c{k * k}", f"actor-critic, {k * k} cells", "ac", k, discrete_steps) for k in AC_CELLS]
    runs.append(PaperRun("ac_cont", "actor-critic, continuous", "ac", "continuous", continuous_steps))
    return runs


FIGURES: dict[str, tuple[str, list[str]]] = {
    "fig10": ("Figure 10: SGA, discrete input", ["sga_c4", "sga_c9", "sga_c16", "sga_c49"]),
    "fig12": ("Figure 12: 4 cells", ["sga_c4", "q_c4", "jsj_c4"]),
    "fig13": ("Figure 13: 9 cells", ["sga_c9", "q_c9", "jsj_c9"]),
    "fig14": ("Figure 14: 16 cells", ["sga_c16", "q_c16", "jsj_c16"]),
    "fig15": ("Figure 15: 64 cells", ["sga_c64", "q_c64", "jsj_c64"]),
    "fig16": ("Figure 16: continuous input", ["sga_cont", "q_cont", "q_cont_t2"]),
    "history4": ("History windows, 4 cells: SGA on the last m observations",
                 ["sga_c4", "sga_c4_h2", "sga_c4_h3"]),
    "history9": ("History windows, 9 cells: SGA on the last m observations",
                 ["sga_c9", "sga_c9_h2", "sga_c9_h3"]),
    **{f"ac_{key}": (f"Actor-critic against SGA, {words}", [f"sga_{key}", f"ac_{key}"])
       for key, words in AC_CONDITIONS},
}


@dataclass
class RunCurves:
    run: PaperRun
    steps: Tensor  # [n_bins]
    curve: Tensor  # [n_bins, K]
    wall_time: float

    def window(self, first: int | None = None, last: int | None = None) -> Tensor:
        """Per-trial mean reward per step over the first or last ``n`` steps (whole bins)."""
        bin_size = int(self.steps[0])
        if first is not None:
            return self.curve[: max(1, first // bin_size)].mean(0)
        return self.curve[-max(1, (last or FINAL_STEPS) // bin_size):].mean(0)

    @property
    def final(self) -> Tensor:
        return self.window(last=FINAL_STEPS)

    @property
    def auc(self) -> Tensor:
        return self.curve.mean(0)


# ---------------------------------------------------------------------------------------------
# Claims: each a criterion fixed before the runs, evaluated on the measured curves.


@dataclass
class Verdict:
    claim: str
    criterion: str
    measured: str
    verdict: str  # "holds", "does not hold", "inconclusive"


def _fmt(m: float, h: float) -> str:
    return f"{m:.3f} ± {h:.3f}"


def _signed(a: Tensor, b: Tensor) -> tuple[str, float, float]:
    """'a - b = d ± h' and the difference with its Welch half-width."""
    d, h = welch_ci(a, b)
    return f"{d:+.3f} ± {h:.3f}", d, h


def _greater(d: float, h: float) -> str:
    """Verdict for 'difference > 0' from a 95% interval d ± h."""
    if d - h > 0:
        return "holds"
    if d + h < 0:
        return "does not hold"
    return "inconclusive"


def _all_hold(*verdicts: str) -> str:
    """A claim that needs every part: holds if all hold, does not hold if any does not."""
    if all(v == "holds" for v in verdicts):
        return "holds"
    return "does not hold" if "does not hold" in verdicts else "inconclusive"


def _bootstrap(fn: Callable[[Callable[[RunCurves], Tensor]], float], n: int = 400, seed: int = 0) -> tuple[float, float, float]:
    """Point value and 95% percentile interval of ``fn`` under resampling of trials.

    ``fn(pick)`` computes the statistic, calling ``pick(run)`` to get that run's curve with its
    trials resampled (each run independently).
    """
    g = torch.Generator().manual_seed(seed)
    point = fn(lambda rc: rc.curve)
    values = []
    for _ in range(n):
        def pick(rc: RunCurves) -> Tensor:
            K = rc.curve.shape[1]
            return rc.curve[:, torch.randint(0, K, (K,), generator=g)]
        values.append(fn(pick))
    v = torch.tensor(values, dtype=torch.float64)
    v = v[torch.isfinite(v)]
    if v.numel() < n // 2:
        return point, float("nan"), float("nan")
    return point, float(v.quantile(0.025)), float(v.quantile(0.975))


def _steps_to_plateau(steps: Tensor, curve: Tensor, frac: float = 0.9, smooth: int = 5) -> float:
    """First step at which the across-trial mean curve, smoothed over ``smooth`` bins, reaches
    ``frac`` of its own final level (mean of the last FINAL_STEPS steps); inf if never."""
    mean = curve.mean(1)
    bin_size = int(steps[0])
    final = float(mean[-max(1, FINAL_STEPS // bin_size):].mean())
    if final <= 0:
        return float("inf")
    kernel = torch.ones(1, 1, smooth, dtype=mean.dtype) / smooth
    sm = torch.nn.functional.conv1d(mean.view(1, 1, -1), kernel).flatten()  # bins smooth-1 ..
    hit = (sm >= frac * final).nonzero()
    if hit.numel() == 0:
        return float("inf")
    return float(steps[int(hit[0]) + smooth - 1])


def evaluate_claims(r: dict[str, RunCurves], stochasticity: tuple[Tensor, Tensor] | None) -> list[Verdict]:
    out: list[Verdict] = []
    fin = {k: v.final for k, v in r.items()}

    # 1
    m, h = mean_ci(fin["sga_c4"])
    out.append(Verdict(
        "1. SGA at 4 cells moves forward (positive reward) despite the hidden state.",
        "Final mean reward per step (last 1,000 steps) of SGA at 4 cells: holds if its 95% CI lies above 0, "
        "does not hold if it lies below 0.",
        f"SGA 4 cells: {_fmt(m, h)}",
        _greater(m, h),
    ))
    # 2
    s1, d1, h1 = _signed(fin["sga_c9"], fin["sga_c4"])
    s2, d2, h2 = _signed(fin["sga_c16"], fin["sga_c9"])
    v1, v2 = _greater(d1, h1), _greater(d2, h2)
    out.append(Verdict(
        "2. SGA's final performance improves from 4 to 9 to 16 cells.",
        "Welch 95% CIs of final(9) - final(4) and final(16) - final(9): holds if both lie above 0; does not "
        "hold if either lies below 0; inconclusive otherwise.",
        f"9 - 4: {s1}; 16 - 9: {s2}",
        _all_hold(v1, v2),
    ))
    # 3
    s, d, h = _signed(r["sga_c16"].window(first=EARLY_STEPS), r["sga_c49"].window(first=EARLY_STEPS))
    out.append(Verdict(
        "3. At 49 cells SGA's early performance is worse than at 16 cells.",
        f"Mean reward per step over the first {EARLY_STEPS:,} steps: holds if the Welch 95% CI of "
        "early(16) - early(49) lies above 0; does not hold if it lies below 0; inconclusive otherwise.",
        f"early(16) - early(49): {s} (16: {_fmt(*mean_ci(r['sga_c16'].window(first=EARLY_STEPS)))}, "
        f"49: {_fmt(*mean_ci(r['sga_c49'].window(first=EARLY_STEPS)))})",
        _greater(d, h),
    ))
    # 4
    out.append(_claim4(fin))
    # 5
    mq9, hq9 = mean_ci(fin["q_c9"])
    ms9, _ = mean_ci(fin["sga_c9"])
    ok5 = mq9 - hq9 > 0 and mq9 >= 0.5 * ms9
    out.append(Verdict(
        "5. At 9 cells Q-learning finds an adequate policy.",
        "Q-learning's final level at 9 cells: holds if its 95% CI lies above 0 and its mean is at least half of "
        "SGA's at 9 cells; does not hold if its CI upper bound is below 0 or its mean below a quarter of SGA's.",
        f"Q 9 cells {_fmt(mq9, hq9)}; SGA 9 cells {ms9:.3f}",
        "holds" if ok5 else "does not hold" if (mq9 + hq9 < 0 or mq9 < 0.25 * ms9) else "inconclusive",
    ))
    # 6
    out.append(_claim6(fin))
    # 7
    def ratio_gap(pick: Callable[[RunCurves], Tensor]) -> float:
        auc = {k: float(pick(r[k]).mean()) for k in ("sga_c16", "sga_c64", "jsj_c16", "jsj_c64")}
        if auc["sga_c16"] <= 0 or auc["jsj_c16"] <= 0:
            return float("nan")
        return auc["sga_c64"] / auc["sga_c16"] - auc["jsj_c64"] / auc["jsj_c16"]

    p7, lo7, hi7 = _bootstrap(ratio_gap)
    auc = {k: float(r[k].auc.mean()) for k in ("sga_c16", "sga_c64", "jsj_c16", "jsj_c64")}
    out.append(Verdict(
        "7. JSJ is more sensitive than SGA to increasing the number of cells.",
        "Mean reward per step over the whole run (area under the learning curve), 64 cells relative to 16 cells: "
        "holds if SGA's ratio exceeds JSJ's with the bootstrap 95% interval (400 resamples of trials) of "
        "ratio(SGA) - ratio(JSJ) above 0; does not hold if it lies below 0.",
        f"ratio SGA {auc['sga_c64'] / auc['sga_c16']:.3f}, JSJ {auc['jsj_c64'] / auc['jsj_c16']:.3f}; "
        f"difference {p7:+.3f} [{lo7:+.3f}, {hi7:+.3f}]" if auc["sga_c16"] > 0 and auc["jsj_c16"] > 0
        else f"AUC at 16 cells not positive (SGA {auc['sga_c16']:.3f}, JSJ {auc['jsj_c16']:.3f})",
        "holds" if lo7 > 0 else "does not hold" if hi7 < 0 else "inconclusive",
    ))
    # 8
    mc, hc = mean_ci(fin["sga_cont"])
    mlq, hlq = mean_ci(fin["q_cont"])
    s8, d8, h8 = _signed(fin["sga_cont"], fin["q_cont"])
    ok8 = mc - hc > 0 and d8 - h8 > 0 and mlq < 0.25 * mc
    out.append(Verdict(
        "8. With continuous input SGA learns to move forward; linear Q-learning does not.",
        "Final levels with continuous input: holds if SGA's 95% CI lies above 0, the Welch CI of SGA - Q lies "
        "above 0 and Q's mean is below a quarter of SGA's; does not hold if SGA's CI includes or lies below 0, "
        "or Q reaches at least half of SGA's level.",
        f"SGA {_fmt(mc, hc)}, linear Q {_fmt(mlq, hlq)} (other temperature schedule: "
        f"{_fmt(*mean_ci(fin['q_cont_t2']))}); SGA - Q {s8}",
        "holds" if ok8 else "does not hold" if (mc - hc <= 0 or mlq >= 0.5 * mc) else "inconclusive",
    ))
    # 9
    def plateau_ratio(pick: Callable[[RunCurves], Tensor]) -> float:
        a = _steps_to_plateau(r["sga_cont"].steps, pick(r["sga_cont"]))
        b = _steps_to_plateau(r["sga_c16"].steps, pick(r["sga_c16"]))
        return a / b if math.isfinite(a) and math.isfinite(b) and b > 0 else float("nan")

    p9, lo9, hi9 = _bootstrap(plateau_ratio, seed=1)
    t_c = _steps_to_plateau(r["sga_cont"].steps, r["sga_cont"].curve)
    t_16 = _steps_to_plateau(r["sga_c16"].steps, r["sga_c16"].curve)
    out.append(Verdict(
        "9. Continuous-input SGA needs about twice the steps of SGA with sufficient cells.",
        "Steps until the mean curve (5-bin moving average) first reaches 90% of the run's own final level, "
        "continuous input over 16 cells: holds if the bootstrap 95% interval of the ratio lies within [1.5, 3]; "
        "does not hold if it lies entirely outside; inconclusive otherwise. Each run is measured against its own "
        "final level, and the continuous run is 30,000 steps long, the 16-cell run 10,000: a run that is still "
        "improving late reaches 90% of its (higher) final level later, which raises the ratio.",
        f"continuous {t_c:,.0f} steps, 16 cells {t_16:,.0f} steps: ratio {p9:.2f} [{lo9:.2f}, {hi9:.2f}]",
        "holds" if 1.5 <= lo9 and hi9 <= 3 else "does not hold" if (hi9 < 1.5 or lo9 > 3) else "inconclusive",
    ))
    # 10
    if stochasticity is not None:
        ent, near_det = stochasticity
        me, he = mean_ci(ent)
        mfrac, hfrac = mean_ci(near_det)
        out.append(Verdict(
            "10. After 30,000 steps the continuous-input SGA policy is still stochastic.",
            "The trained policy, frozen, acts for 1,000 more steps: holds if the per-trial mean entropy of its "
            "action distribution (4 actions, nats) has a 95% CI above 0.05 nats (a policy that gives every "
            "action it takes probability >= 0.99 has entropy below 0.056); does not hold if the CI lies below.",
            f"mean entropy {_fmt(me, he)} nats (uniform: {math.log(4):.3f}); share of steps whose chosen action "
            f"had probability < 0.9: {_fmt(mfrac, hfrac)}",
            "holds" if me - he > 0.05 else "does not hold" if me + he < 0.05 else "inconclusive",
        ))
    return out


def _claim4(fin: dict[str, Tensor]) -> Verdict:
    """Claim 4 on the final levels ``fin`` (per-trial tensors keyed sga_c4, jsj_c4, q_c4)."""
    ms, hs = mean_ci(fin["sga_c4"])
    mj, hj = mean_ci(fin["jsj_c4"])
    mq, hq = mean_ci(fin["q_c4"])
    sq_s, dqs, hqs = _signed(fin["sga_c4"], fin["q_c4"])
    sq_j, dqj, hqj = _signed(fin["jsj_c4"], fin["q_c4"])
    both_pos = ms - hs > 0 and mj - hj > 0
    rel = abs(ms - mj) / max(abs(ms + mj) / 2, 1e-12)
    q_fails = dqs - hqs > 0 and dqj - hqj > 0 and mq < 0.5 * min(ms, mj)
    same = rel <= 0.25
    verdict4 = "holds" if (both_pos and q_fails and same) else (
        "does not hold" if (dqs + hqs < 0 or dqj + hqj < 0 or (both_pos and rel > 0.5)) else "inconclusive")
    return Verdict(
        "4. At 4 cells Q-learning fails, while SGA and JSJ converge to about the same positive reward.",
        "Final levels at 4 cells: holds if SGA's and JSJ's 95% CIs lie above 0, differ by at most 25% of their "
        "mean, and Q-learning's final is below half of the smaller of them with both Welch CIs "
        "(SGA - Q, JSJ - Q) above 0; does not hold if Q is significantly better than either, or SGA's and JSJ's "
        "CIs lie above 0 and they differ by more than 50%; inconclusive otherwise.",
        f"SGA {_fmt(ms, hs)}, JSJ {_fmt(mj, hj)}, Q {_fmt(mq, hq)}; SGA - Q {sq_s}, JSJ - Q {sq_j}; "
        f"SGA and JSJ differ by {rel:.0%} of their mean",
        verdict4,
    )


def _claim6(fin: dict[str, Tensor]) -> Verdict:
    """Claim 6 on the final levels ``fin`` (per-trial tensors keyed q_c64, sga_c64, jsj_c64)."""
    s_qs, d_qs, h_qs = _signed(fin["q_c64"], fin["sga_c64"])
    s_qj, d_qj, h_qj = _signed(fin["q_c64"], fin["jsj_c64"])
    v_a, v_b = _greater(d_qs, h_qs), _greater(d_qj, h_qj)
    return Verdict(
        "6. At 64 cells Q-learning dominates the others.",
        "Final levels at 64 cells: holds if the Welch 95% CIs of Q - SGA and Q - JSJ both lie above 0; does not "
        "hold if either lies below 0.",
        f"Q - SGA {s_qs}; Q - JSJ {s_qj} (Q {_fmt(*mean_ci(fin['q_c64']))}, SGA {_fmt(*mean_ci(fin['sga_c64']))}, "
        f"JSJ {_fmt(*mean_ci(fin['jsj_c64']))})",
        _all_hold(v_a, v_b),
    )


CLAIMS = 10


# ---------------------------------------------------------------------------------------------
# The authors' next step: actor-critic (Kimura & Kobayashi 1998) against SGA, criteria fixed before the runs.


def ac_verdicts(r: dict[str, RunCurves], tuned: dict[str, Tuned] | None = None) -> list[Verdict]:
    """Per condition of :data:`AC_CONDITIONS` whose ``ac_`` and ``sga_`` runs are in ``r``: ac's final
    level against SGA's (the paper's setting), its whole-run mean against SGA's, and, where ``tuned``
    has SGA tuned at that resolution, its final level against tuned SGA's. Each holds if the Welch 95%
    interval of ac - SGA lies above 0, does not hold if it lies below 0, and is inconclusive
    otherwise."""
    out: list[Verdict] = []
    for key, words in AC_CONDITIONS:
        ac, sga = r.get(f"ac_{key}"), r.get(f"sga_{key}")
        if ac is None or sga is None:
            continue
        s, d, h = _signed(ac.final, sga.final)
        out.append(Verdict(
            f"ac's final level is above SGA's ({words}).",
            f"Final mean reward per step (last {FINAL_STEPS:,} steps), ac at its defaults against SGA at the paper's "
            "setting: holds if the Welch 95% CI of ac - SGA lies above 0; does not hold if it lies below 0; "
            "inconclusive otherwise.",
            f"ac {_fmt(*mean_ci(ac.final))}, SGA {_fmt(*mean_ci(sga.final))}; ac - SGA {s}",
            _greater(d, h),
        ))
        s, d, h = _signed(ac.auc, sga.auc)
        out.append(Verdict(
            f"ac learns faster than SGA ({words}).",
            f"Mean reward per step over the whole run ({ac.run.steps:,} steps; the area under the learning curve): "
            "holds if the Welch 95% CI of ac - SGA lies above 0; does not hold if it lies below 0; inconclusive "
            "otherwise.",
            f"ac {_fmt(*mean_ci(ac.auc))}, SGA {_fmt(*mean_ci(sga.auc))}; ac - SGA {s}",
            _greater(d, h),
        ))
        t = (tuned or {}).get(f"sga_{key}")
        if t is not None:
            s, d, h = _signed(ac.final, t.rerun.final)
            out.append(Verdict(
                f"ac's final level is above tuned SGA's ({words}).",
                f"As the first criterion, against SGA at its best setting of the tuned comparison (tuned on seed "
                f"{TUNING_SEED}, rerun on the report's seed).",
                f"ac {_fmt(*mean_ci(ac.final))}, tuned SGA `{t.table.label(t.table.best)}` "
                f"{_fmt(*mean_ci(t.rerun.final))}; ac - SGA {s}",
                _greater(d, h),
            ))
    return out


# ---------------------------------------------------------------------------------------------
# The tuned comparison: every method swept on tuning seeds, its best setting rerun on others.

#: cells per joint of the tuned comparison (4, 16 and 64 cells)
TUNED_CELLS = (2, 4, 8)
#: each method's grid of its main hyperparameters (torchsga.experiment.sweep), fixed before the runs
TUNING_GRIDS = {
    "sga": "sga.lr=0.1,0.2,0.4,0.8,1.6 sga.gamma=0.5,0.8,0.9,0.95",
    "q": "q.alpha=0.1,0.2,0.4,0.8 q.gamma=0.8,0.9,0.95 q.temp_numerator=100,1000,10000",
    "jsj": "jsj.gamma=0.8,0.9,0.95,0.99 jsj.increment=0.001,0.0025,0.005,0.01,0.02",
}
#: tuning runs: this seed (disjoint from the reported runs' seed) and this many trials per setting
TUNING_SEED = 1001
TUNING_TRIALS = 20
_METHOD = {"sga": "SGA", "q": "Q-learning", "jsj": "JSJ"}


@dataclass
class Tuned:
    """One method at one resolution: its tuning sweep and the rerun of its best setting."""

    learner: str
    k: int
    table: Any  # torchsga.experiment.sweep.SweepTable of the tuning runs (final = last FINAL_STEPS steps)
    best: dict[str, float]
    rerun: RunCurves
    sweep_wall: float


def tuned_comparison(base: Config, trials: int, steps: int, log: Callable[[str], None] = print,
                     cells: tuple[int, ...] = TUNED_CELLS, tuning_trials: int = TUNING_TRIALS) -> dict[str, Tuned]:
    """Sweep each method's :data:`TUNING_GRIDS` at each resolution on seed :data:`TUNING_SEED`
    (``tuning_trials`` per setting, one batched run each), pick the setting with the best final level,
    and rerun it with ``trials`` trials on ``base.run.seed``. Keys ``sga_c16`` etc."""
    out: dict[str, Tuned] = {}
    for learner in TUNING_GRIDS:
        for k in cells:
            cfg = base.adapted(learner=learner, observation=k, trials=tuning_trials, steps=steps, seed=TUNING_SEED,
                               sweep=TUNING_GRIDS[learner], resume="", progress=False)
            runner = Runner(cfg)
            t0 = time.perf_counter()
            runner.advance(steps)
            wall = time.perf_counter() - t0
            bins, curve = runner.curve.values()
            rc = RunCurves(PaperRun("", "", learner, k, steps), bins, curve, wall)
            table = sweep_table(list(runner.layout.settings), rc.final, curve)
            best = table.settings[table.best]
            label = f"{_METHOD[learner]}, {k * k} cells, tuned"
            rerun, _ = _run_one(PaperRun(f"{learner}_c{k * k}_tuned", label, learner, k, steps, dict(best)), base, trials)
            key = f"{learner}_c{k * k}"
            out[key] = Tuned(learner, k, table, best, rerun, wall)
            m, h = mean_ci(rerun.final)
            log(f"  tuned {_METHOD[learner]:10s} {k * k:>2} cells: {len(table.settings)} settings x {tuning_trials} "
                f"trials in {wall:.1f} s; best {table.label(table.best)}: final {m:+.3f} ± {h:.3f} on seed "
                f"{base.run.seed}")
    return out


def _tuned_section(tuned: dict[str, Tuned], results: dict[str, RunCurves], files: dict[str, Path],
                   trials: int, base: Config) -> list[str]:
    if not tuned:
        return []
    lines = ["", "## Tuned comparison", "",
             "The paper fixes every method's hyperparameters. Here each method is swept over its main "
             "hyperparameters on tuning runs, and only its best setting is reported, on other runs (the protocol "
             "of Patterson et al. 2024, \"Empirical design in reinforcement learning\", and Eimer et al. 2023):", "",
             f"- Grids, fixed before the runs: SGA `{TUNING_GRIDS['sga']}`; Q-learning `{TUNING_GRIDS['q']}` (temperature "
             f"numerator/({base.q.temp_offset:g} + step)); JSJ `{TUNING_GRIDS['jsj']}`.",
             f"- Tuning: seed {TUNING_SEED}, {next(iter(tuned.values())).table.trials} trials per setting, every setting "
             "of a grid in one batched run (`--sweep`); every setting meets the same initial weights, starts and "
             "noise (common random numbers). The best setting is the one with the highest final level (last "
             f"{FINAL_STEPS:,} steps).",
             f"- Reported: the best setting rerun with {trials} trials on seed {base.run.seed}, the seed of the runs "
             f"above (disjoint from the tuning seed {TUNING_SEED}); \"paper setting\" is the run above with the "
             "paper's hyperparameters.", ""]
    rows = []
    for key, t in tuned.items():
        b = t.table.best
        paper = results.get(key)
        rows.append([_METHOD[t.learner], t.k * t.k, f"`{t.table.label(b)}`",
                     _fmt(float(t.table.final[b]), float(t.table.final_ci[b])), _fmt(*mean_ci(t.rerun.final)),
                     _fmt(*mean_ci(paper.final)) if paper is not None else "—"])
    lines += markdown_table(["method", "cells", "best setting (tuning)", "tuning final (95% CI)",
                             "reported final, tuned (95% CI)", "reported final, paper setting (95% CI)"],
                            "lrlrrr", rows)
    verdicts = tuned_verdicts(tuned)
    if verdicts:
        lines += ["", "Claims 4 and 6 judged again with the tuned methods, by the same criteria:", ""]
        lines += _claims_table(verdicts, "measured (tuned, reported runs)")
    sens = [name for name in files if name.startswith("sens_")]
    if sens:
        lines += ["", "Sensitivity: each tuning sweep's final level against each hyperparameter (one line per value of "
                      "the next one, the others at the best setting; 95% bands; dashed: the paper's value).", ""]
        lines += [f"![{name}]({files[name].name})" for name in sens]
    return lines


def tuned_verdicts(tuned: dict[str, Tuned]) -> list[Verdict]:
    """Claims 4 and 6 on the tuned methods' reported runs (those whose runs exist)."""
    fin = {key: t.rerun.final for key, t in tuned.items()}
    out = []
    if all(k in fin for k in ("sga_c4", "jsj_c4", "q_c4")):
        out.append(_claim4(fin))
    if all(k in fin for k in ("sga_c64", "jsj_c64", "q_c64")):
        out.append(_claim6(fin))
    return out


# ---------------------------------------------------------------------------------------------


def _run_one(run: PaperRun, base: Config, trials: int) -> tuple[RunCurves, Runner]:
    cfg = base.adapted(learner=run.learner, observation=run.observation, trials=trials, steps=run.steps,
                       resume="", progress=False, **run.overrides)
    runner = Runner(cfg)
    t0 = time.perf_counter()
    runner.advance(run.steps)
    wall = time.perf_counter() - t0
    steps, curve = runner.curve.values()
    return RunCurves(run, steps, curve, wall), runner


def _frozen_rollout(runner: Runner, steps: int, record: int = 0) -> tuple[Tensor, Tensor, list, list]:
    """Act ``steps`` more steps with the policy frozen; per-trial mean entropy, share of steps whose
    chosen action had probability < 0.9, and trial ``record``'s angles and body_x per step."""
    learner, env = runner.learner, runner.env
    obs = runner.obs
    K = learner.n_trials
    ent = torch.zeros(K, dtype=torch.float64)
    low = torch.zeros(K, dtype=torch.float64)
    thetas, xs = [env.theta[record].double().cpu().numpy()], [float(env.body_x[record])]
    for _ in range(steps):
        probs = learner.action_probs(obs)  # [K, 4] over a = 2*y1 + y2
        ent += -(probs * probs.clamp_min(1e-30).log()).sum(-1).double().cpu()
        a = categorical_sample(probs, learner.streams)
        low += (probs.gather(-1, a[:, None])[:, 0] < 0.9).double().cpu()
        obs, *_ = env.step(a)
        thetas.append(env.theta[record].double().cpu().numpy())
        xs.append(float(env.body_x[record]))
    return ent / steps, low / steps, thetas, xs


def run_paper(
    out: str | Path = "reports/paper",
    *,
    base: Config | None = None,
    trials: int | None = None,
    discrete_steps: int | None = None,
    continuous_steps: int | None = None,
    runs: list[PaperRun] | None = None,
    tuned: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run the paper's experiments and write figures, CSV and REPORT.md into ``out``.

    Defaults come from ``base`` (the CLI's config): ``base.run.trials`` trials (100), ``base.run.steps``
    steps for the discrete-input runs (10,000) and three times that for continuous input (30,000,
    the paper's Figure 17).
    """
    base = base or Config()
    if base.env.id != "crawler" or base.mode != "trials":
        raise ConfigError(f"Invalid env value: {base.env.id!r} in {base.mode} mode (the paper experiment runs the "
                          "crawler as independent trials)")
    trials = trials or base.run.trials
    discrete_steps = discrete_steps or base.run.steps
    continuous_steps = continuous_steps or 3 * discrete_steps
    out = Path(out)
    runs = runs or paper_runs(discrete_steps, continuous_steps)
    _check_paper(out, runs, base.log.curve_bin)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    results: dict[str, RunCurves] = {}
    kept: dict[str, Runner] = {}
    for i, pr in enumerate(runs):
        rc, runner = _run_one(pr, base, trials)
        results[pr.key] = rc
        if pr.key in ("sga_cont", "sga_c16"):
            kept[pr.key] = runner
        m, h = mean_ci(rc.final)
        log(f"[{i + 1}/{len(runs)}] {pr.label:34s} {pr.steps:>6,} steps: final {m:+.3f} ± {h:.3f}  ({rc.wall_time:.1f} s)")

    tuned_runs: dict[str, Tuned] = {}
    if tuned:
        log("tuned comparison: each method swept on seed "
            f"{TUNING_SEED}, its best setting rerun on seed {base.run.seed}")
        tuned_runs = tuned_comparison(base, trials, discrete_steps, log)

    stochasticity = None
    files: dict[str, Path] = {}
    for key, t in tuned_runs.items():
        name = f"sens_{key}"
        defaults = base.flat()
        fig_path = out / f"{name}.png"
        plot_sensitivity(t.table, fig_path, reference={n: defaults[n] for n in t.table.names},
                         title=f"{_METHOD[t.learner]}, {t.k * t.k} cells: tuning sweep, seed {TUNING_SEED}",
                         ylabel=f"final level (last {FINAL_STEPS:,} steps)")
        files[name] = fig_path
    if "sga_cont" in kept:
        # Figure 17 shows the trial whose final level is the median one: a typical learned policy
        final = results["sga_cont"].final
        typical = int((final - final.median()).abs().argmin())
        ent, low, thetas, xs = _frozen_rollout(kept["sga_cont"], 1_000, record=typical)
        stochasticity = (ent, low)
        files["fig17"] = _figure17(out / "fig17.png", kept["sga_cont"], thetas[-41:], xs[-41:], continuous_steps,
                                   typical, float(final[typical]))
    if "sga_c16" in kept:  # the learned gait of trial 0 of the 16-cell SGA run, as an animation
        files["gait"] = _gait(out / "gait_sga_c16.gif", kept["sga_c16"], discrete_steps)
    for name, (title, keys) in FIGURES.items():
        if all(k in results for k in keys):
            files[name] = _plot(out / f"{name}.png", title, [results[k] for k in keys])
    files["curves"] = _write_csv(out / "curves.csv", results)
    verdicts = evaluate_claims(results, stochasticity) if _has_all(results) else []
    wall = time.perf_counter() - t_all
    files["report"] = _write_report(out / "REPORT.md", base, trials, results, verdicts, wall, files, tuned_runs)
    log(f"paper experiment: {len(runs)} runs x {trials} trials in {wall:.1f} s; report: {files['report']}")
    return {"results": results, "verdicts": verdicts, "wall_time": wall, "files": files, "tuned": tuned_runs,
            "tuned_verdicts": tuned_verdicts(tuned_runs), "ac_verdicts": ac_verdicts(results, tuned_runs)}


def _has_all(results: dict[str, RunCurves]) -> bool:
    return all(r.key in results for r in paper_runs())


def _check_paper(out: Path, runs: list[PaperRun], curve_bin: int) -> None:
    """Before anything runs: ``out`` can be a folder, and with every run of the report (whose claims
    are then evaluated) each is long enough for the report's windows."""
    check_folder(out, "out")
    if not _has_all({r.key: None for r in runs}):
        return
    least = max(EARLY_STEPS, FINAL_STEPS, 5 * curve_bin)  # 5 bins: the smoothing of the plateau claims
    short = min(runs, key=lambda r: r.steps)
    if short.steps < least:
        raise ConfigError(f"Invalid steps value: {short.steps:,} (the paper report compares the first {EARLY_STEPS:,} "
                          f"and the last {FINAL_STEPS:,} steps of each run, and smooths over 5 bins of {curve_bin}: "
                          f"--steps must be at least {least:,})")


def _plot(path: Path, title: str, rcs: list[RunCurves]) -> Path:
    plot_learning_curves({rc.run.label: (rc.steps, rc.curve) for rc in rcs}, path, title=title)
    return path


def _figure17(path: Path, runner: Runner, thetas: list, xs: list, steps: int, trial: int, level: float) -> Path:
    fig = plot_trajectory(runner.env.params, thetas, xs,
                          title=f"Fig. 17: continuous-input SGA after {steps:,} steps; trial {trial} (median final "
                                f"{level:.2f}/step); 40 steps, body {xs[-1] - xs[0]:+.1f}")
    save_figure(fig, path, dpi=110)
    return path


def _gait(path: Path, runner: Runner, steps: int, frames: int = 80) -> Path:
    """The first ``frames`` steps of trial 0 acting after its run with its policy frozen, as a GIF."""
    _, _, thetas, xs = _frozen_rollout(runner, frames, record=0)
    return animate_gait(runner.env.params, thetas, xs, path, title=f"SGA, 16 cells, trial 0 after {steps:,} steps")


def _write_csv(path: Path, results: dict[str, RunCurves]) -> Path:
    def rows() -> Iterator[list[Any]]:
        for key, rc in results.items():
            mean, lo, hi = curve_band(rc.curve)
            for s, m, a, b in zip(rc.steps.tolist(), mean.tolist(), lo.tolist(), hi.tolist()):
                yield [key, rc.run.learner, rc.run.observation, s, f"{m:.6g}", f"{a:.6g}", f"{b:.6g}"]

    return write_csv(path, ["run", "learner", "observation", "step", "mean_reward", "ci95_low", "ci95_high"], rows())


def _history_section(results: dict[str, RunCurves], files: dict[str, Path]) -> list[str]:
    """The paper's future work: SGA with a window of the last m observations, against m = 1."""
    if not all(f"sga_c{k * k}_h{m}" in results and f"sga_c{k * k}" in results
               for k in HISTORY_CELLS for m in HISTORY_LENGTHS):
        return []
    lines = ["", "## History windows (the paper's future work)", "",
             "Section 5 leaves \"the combination of SGA method and some state estimation (finite history windows, "
             "...)\" to future work. Here the SGA policy sees the last m one-hot cell observations concatenated "
             "(`--history m`, envs/history.py: m·k² inputs, one Bernoulli unit per joint as before, same "
             "hyperparameters); m = 1 is the memory-less run above. Difference = final(m) − final(m = 1) with a "
             "95% Welch interval.", ""]
    rows = []
    for k in HISTORY_CELLS:
        one = results[f"sga_c{k * k}"]
        for m in (1, *HISTORY_LENGTHS):
            rc = one if m == 1 else results[f"sga_c{k * k}_h{m}"]
            rows.append([k * k, m, m * k * k, _fmt(*mean_ci(rc.final)), _fmt(*mean_ci(rc.window(first=EARLY_STEPS))),
                         "—" if m == 1 else _signed(rc.final, one.final)[0]])
    lines += markdown_table(["cells", "m", "inputs", "final mean reward per step (95% CI)", "early (first 2,000)",
                             "difference to m = 1 (95% CI)"], "rrrrrr", rows)
    for name in ("history4", "history9"):
        if name in files:
            lines += ["", f"![{name}]({files[name].name})"]
    return lines


def _ac_section(results: dict[str, RunCurves], files: dict[str, Path], verdicts: list[Verdict],
                tuned: dict[str, Tuned], base: Config) -> list[str]:
    """The authors' next step: ac against SGA per condition (a table), the verdicts of
    ``ac_verdicts`` and where ac loses, in words."""
    have = [(key, words) for key, words in AC_CONDITIONS if f"ac_{key}" in results and f"sga_{key}" in results]
    if not have:
        return []
    c = base.adapted(learner="ac").ac
    lines = ["", "## The authors' next step: actor-critic (Kimura & Kobayashi 1998)", "",
             "H. Kimura and S. Kobayashi, \"An analysis of actor/critic algorithms using eligibility traces: "
             "reinforcement learning with imperfect value functions\" (ICML 1998), keep the SGA actor with its "
             "eligibility trace and replace r - b by the TD error of a critic learned by TD(lambda). Here: "
             "`--learner ac` (torchsga.learners.ACLearner, docs/guides/actor_critic.md), the paper's Bernoulli actor "
             "and a linear critic on the same input, at its defaults: "
             f"actor_lr {c.actor_lr:g}, critic_lr {c.critic_lr:g}, gamma {c.gamma:g}, actor_lambda {c.actor_lambda:g}, "
             f"critic_lambda {c.critic_lambda:g}, actor weights uniform in ±{c.init_scale:g}. Same protocol as the runs "
             f"above (seed {base.run.seed}, the same trials), against SGA at the paper's setting (the runs above) and, "
             "with cells, SGA at its tuned setting (the tuned comparison). The defaults were chosen on the tuning "
             f"seed {TUNING_SEED}, never on seed {base.run.seed} (docs/guides/actor_critic.md gives the sweeps).", ""]
    rows = []
    for key, words in have:
        ac, sga = results[f"ac_{key}"], results[f"sga_{key}"]
        t = tuned.get(f"sga_{key}")
        rows.append([words, f"{ac.run.steps:,}", _fmt(*mean_ci(ac.final)), _fmt(*mean_ci(sga.final)),
                     _fmt(*mean_ci(t.rerun.final)) if t is not None else "—", _signed(ac.final, sga.final)[0],
                     _fmt(*mean_ci(ac.auc)), _fmt(*mean_ci(sga.auc)), f"{ac.wall_time:.1f}"])
    lines += markdown_table(["input", "steps", "ac final (95% CI)", "SGA final", "SGA tuned final", "ac - SGA final",
                             "ac whole-run mean", "SGA whole-run mean", "ac wall time (s)"], "lrrrrrrrr", rows)
    lines += ["", "Criteria were fixed in the code before the runs (torchsga.studies.paper.study.ac_verdicts); "
                  "verdicts are what the runs show.", ""]
    lines += _claims_table(verdicts, "measured")
    lost = [v for v in verdicts if v.verdict == "does not hold"]
    open_ = [v for v in verdicts if v.verdict == "inconclusive"]
    lines += [""]
    if lost:
        lines += ["Where ac loses (the criterion does not hold: the interval of ac - SGA lies below 0):", ""]
        lines += [f"- {v.claim.rstrip('.')}: does not hold ({v.measured})." for v in lost]
    else:
        lines += ["By these criteria ac loses to SGA nowhere (no interval of ac - SGA lies below 0)."]
    if open_:
        lines += ["", "Not told apart (the interval includes 0):", ""]
        lines += [f"- {v.claim.rstrip('.')} ({v.measured})." for v in open_]
    lines += ["", "The defaults are one setting for every input: in the tuning sweeps larger step sizes did better at "
                  "16 and 64 cells and stood still with continuous input (docs/guides/actor_critic.md)."]
    for key, _ in have:
        if f"ac_{key}" in files:
            lines += ["", f"![ac_{key}]({files[f'ac_{key}'].name})"]
    return lines


def _load_average() -> str:
    """'one-minute load average L at the end (...)' where the platform has one (not on Windows)."""
    if not hasattr(os, "getloadavg"):
        return "no load average on this platform"
    return f"one-minute load average {os.getloadavg()[0]:.1f} at the end (other jobs on the machine slow it)"


def _ac_time(results: dict[str, RunCurves]) -> str:
    """'' or ', of which the actor-critic runs took T s'."""
    ac = [rc.wall_time for key, rc in results.items() if rc.run.learner == "ac"]
    return f", of which the actor-critic runs took {sum(ac):.1f} s" if ac else ""


def _write_report(path: Path, base: Config, trials: int, results: dict[str, RunCurves], verdicts: list[Verdict],
                  wall: float, files: dict[str, Path], tuned: dict[str, Tuned] | None = None) -> Path:
    lines = [
        "# Reproducing Kimura, Miyazaki & Kobayashi (1997), section 4.3, on crawler model v1",
        "",
        "Generated by `python train.py --experiment paper` (torchsga/studies/paper/); every number below "
        "comes from that run.",
        "",
        "## Setup",
        "",
        f"- Environment: crawler model v1 (docs/crawler.md): sensor noise {base.crawler.noise_std}°, {base.crawler.substeps} "
        "substeps, random start angles, continuing task.",
        f"- {trials} independent trials per curve, batched in one run; seed {base.run.seed} for every run "
        f"(learner streams `seed`, environment streams `seed + 1`, one stream per trial); dtype {base.run.dtype}, device {base.run.device}.",
        f"- SGA: lr (alpha) {base.sga.lr}, gamma {base.sga.gamma}, baseline b {base.sga.baseline}, weights uniform in "
        f"±{base.sga.init_scale}. Q-learning: alpha {base.q.alpha}, gamma {base.q.gamma}, Boltzmann temperature "
        f"{base.q.temp_numerator:g}/({base.q.temp_offset:g} + step). JSJ: gamma_t {base.jsj.gamma}, "
        f"increment {base.jsj.increment}, initial weights 0.25.",
        f"- Curves: mean reward per step in {base.log.curve_bin}-step bins, mean across trials with a 95% "
        "t-interval band. \"Final\" = the last 1,000 steps; \"early\" = the first 2,000.",
        f"- Wall time of the whole experiment: {wall:.1f} s on {platform.machine()} with "
        f"{torch.get_num_threads()} torch threads ({platform.processor() or platform.platform()}){_ac_time(results)}; "
        f"{_load_average()}.",
        "",
        "## Runs",
        "",
    ]
    lines += markdown_table(
        ["run", "steps", "final mean reward per step (95% CI)", "early (first 2,000)", "wall time (s)"], "lrrrr",
        [[rc.run.label, f"{rc.run.steps:,}", _fmt(*mean_ci(rc.final)), _fmt(*mean_ci(rc.window(first=EARLY_STEPS))),
          f"{rc.wall_time:.1f}"] for rc in results.values()])
    lines += ["", "## The paper's claims", "",
              "Criteria were fixed in the code before the runs; verdicts are what the runs show.", ""]
    lines += _claims_table(verdicts, "measured")
    lines += _history_section(results, files)
    lines += _tuned_section(tuned or {}, results, files, trials, base)
    lines += _ac_section(results, files, ac_verdicts(results, tuned), tuned or {}, base)
    lines += ["", "## Figures", ""]
    for name in ("fig10", "fig12", "fig13", "fig14", "fig15", "fig16", "fig17"):
        if name in files:
            lines.append(f"![{name}]({files[name].name})")
            lines.append("")
    if "gait" in files:
        lines += [f"![the learned gait of SGA at 16 cells, trial 0]({files['gait'].name})", "",
                  "The learned gait: trial 0 of the SGA run at 16 cells, acting after its run with its policy "
                  "frozen (torchsga.envs.plotting.animate_gait).", ""]
    lines.append(f"Curves as CSV: [{files['curves'].name}]({files['curves'].name}).")
    return write_markdown(path, lines)


def _claims_table(verdicts: list[Verdict], measured: str) -> list[str]:
    return markdown_table(["claim", "criterion", measured, "verdict"], "llll",
                          [[v.claim, v.criterion, v.measured, f"**{v.verdict}**"] for v in verdicts])


def from_command_line(call: StudyCall) -> int:
    """``train.py --experiment paper``: the runs take train.py's settings (``--trials``, ``--steps``, ...)."""
    with _torch_threads(call.config):  # the threads run() takes for these settings (``--threads``, default 0)
        run_paper(call.out, base=call.config, log=call.log)
    return 0
