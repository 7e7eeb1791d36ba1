"""The report of ``python train.py --experiment peers`` (:mod:`torchsga.studies.peers.study`): REPORT.md,
one learning-curve and one performance-profile figure per task, ``runs.csv`` (every run's measures
and costs) and ``curves.csv`` (every run's learning curve)."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from torchsga.plots.figures import agg_figure, finish_axes
from torchsga.studies.cache import versions
from torchsga.studies.peers.protocol import (CURVE_BIN, EPISODE_GRID, FINAL_WINDOW, METHODS, TORCHSGA_METHODS,
                                             TUNING_SEEDS, VERSIONS, PeerTask)
from torchsga.studies.writing import markdown_table, write_csv, write_markdown
from torchsga.studies.peers.stats import RESAMPLES, Estimate, iqm_and_mean, iqm_ratio, performance_profile, \
    probability_of_improvement

__all__ = ["write_report", "task_measures"]

RIVAL_ORDER = ("ppo", "ppo-zoo", "ppo-zoo-pendulum", "a2c", "random", "gait")


def _machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}, Python {platform.python_version()}"


def task_measures(task: PeerTask) -> list[tuple[str, str, bool]]:
    """``(record key, what it is, higher is better)`` for each measure of ``task``."""
    if task.episodic:
        out = []
        if task.target is not None:
            out.append(("steps_to_target", f"env steps until the mean return of the last 100 episodes first reaches "
                        f"{task.target:g} (runs that never reach it: censored at the budget, {task.budget:,})", False))
        if not task.stop_at_target:
            out.append(("last100", f"mean return of the last 100 episodes at the budget ({task.budget:,} env steps)",
                        True))
        return out
    return [(f"final_{b}", f"mean reward per step over the last {min(FINAL_WINDOW, b):,} steps before step {b:,}",
             True) for b in task.measure_at]


def _scores(recs: list[dict[str, Any]], key: str, task: PeerTask, censored: int = 0) -> np.ndarray:
    """The runs' ``key``; a run that never reached the target scores ``budget + censored``."""
    if key == "steps_to_target":
        return np.asarray([r[key] if r[key] is not None else task.budget + censored for r in recs],
                          dtype=np.float64)
    return np.asarray([r[key] for r in recs], dtype=np.float64)


def _by(records: list[dict[str, Any]], task: str, method: str) -> list[dict[str, Any]]:
    return sorted((r for r in records if r["task"] == task and r["method"] == method), key=lambda r: r["seed"])


def _band(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean across runs (rows) and its 95% bootstrap band, per column."""
    from scipy.stats import bootstrap

    mean = curves.mean(axis=0)
    if curves.shape[0] < 2:
        return mean, mean.copy(), mean.copy()
    res = bootstrap((curves,), np.mean, axis=0, n_resamples=1_000, method="percentile", vectorized=True,
                    rng=np.random.default_rng(0))
    lo, hi = np.asarray(res.confidence_interval.low), np.asarray(res.confidence_interval.high)
    flat = np.ptp(curves, axis=0) == 0
    lo[flat], hi[flat] = mean[flat], mean[flat]
    return mean, lo, hi


def _smooth(x: np.ndarray, k: int) -> np.ndarray:
    if k <= 1 or x.shape[-1] < k:
        return x
    kernel = np.ones(k) / k
    return np.apply_along_axis(lambda v: np.convolve(v, kernel, mode="valid"), -1, x)


def _reached_figure(task: PeerTask, hits: dict[str, list[int | None]], path: Path) -> None:
    """A task whose runs stop at the target: the fraction of runs that have reached it by each step."""
    fig = agg_figure((7, 4.2), dpi=110)
    ax = fig.add_subplot()
    x = np.arange(0, task.budget + 1, EPISODE_GRID)
    for mk, h in hits.items():
        steps = np.asarray([v if v is not None else np.inf for v in h], dtype=np.float64)
        frac = (steps[:, None] <= x[None, :]).mean(axis=0)
        ax.step(x, frac, where="post", lw=1.4, label=f"{METHODS[mk].title} ({len(h)} runs)")
    ax.set_ylim(-0.02, 1.02)
    finish_axes(fig, ax, xlabel="environment steps", ylabel=f"fraction of runs at a 100-episode mean of {task.target:g}",
                path=path, title=f"{task.title}: runs that have reached {task.target:g}")


def _curve_figure(task: PeerTask, curves: dict[str, np.ndarray], path: Path) -> None:
    fig = agg_figure((7, 4.2), dpi=110)
    ax = fig.add_subplot()
    for mk, c in curves.items():
        if task.episodic:
            x = np.arange(1, c.shape[1] + 1) * EPISODE_GRID
            keep = ~np.isnan(c).any(axis=0)
            x, c = x[keep], c[:, keep]
        else:
            k = 5  # 500-step moving mean of the 100-step bins
            c = _smooth(c, k)
            x = (np.arange(c.shape[1]) + k) * CURVE_BIN
        if c.shape[1] == 0:
            continue
        mean, lo, hi = _band(c)
        line, = ax.plot(x, mean, lw=1.4, label=f"{METHODS[mk].title} ({c.shape[0]} runs)")
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.18, lw=0)
    if task.target is not None:
        ax.axhline(task.target, color="0.4", ls=":", lw=1)
    ylabel = "mean return of the last 100 episodes" if task.episodic else "reward per step (500-step mean)"
    finish_axes(fig, ax, xlabel="environment steps", ylabel=ylabel, path=path,
                title=f"{task.title}: mean and 95% bootstrap band across seeds")


def _profile_figure(task: PeerTask, key: str, label: str, scores: dict[str, np.ndarray], path: Path) -> None:
    allv = np.concatenate(list(scores.values()))
    lo, hi = float(allv.min()), float(allv.max())
    pad = 0.05 * (hi - lo or 1.0)
    taus = np.linspace(lo - pad, hi + pad, 101)
    fig = agg_figure((7, 4.2), dpi=110)
    ax = fig.add_subplot()
    for mk, s in scores.items():
        frac, flo, fhi = performance_profile(s, taus)
        line, = ax.plot(taus, frac, lw=1.4, label=METHODS[mk].title)
        ax.fill_between(taus, flo, fhi, color=line.get_color(), alpha=0.15, lw=0, step=None)
    ax.set_ylim(-0.02, 1.02)
    finish_axes(fig, ax, xlabel=label, ylabel="fraction of runs scoring above", path=path,
                title=f"{task.title}: performance profile (95% bootstrap bands)")


def _fmt_value(x: Any, key: str, budget: int) -> str:
    if key == "steps_to_target":
        return f"not reached (> {budget:,})" if x is None else f"{x:,}"
    if key == "last100":
        return "no episode ended" if np.isnan(x) else f"{x:.1f}"
    return f"{x:+.3f}"


MIN_RUNS = 5  #: fewer runs per method than this: no verdict (a bootstrap of 2 runs is no interval)


def _verdict_word(poi: Estimate, n: int) -> str:
    if n < MIN_RUNS:
        return "few"
    if poi.low > 0.5:
        return "ours"
    if poi.high < 0.5:
        return "rival"
    return "neither"


def _pairs(present: list[str]) -> list[tuple[str, str]]:
    """Every pair compared: each of this library's learners against every rival and every learner of
    the library after it (one row per unordered pair)."""
    ours = [mk for mk in TORCHSGA_METHODS if mk in present]
    rivals = [mk for mk in RIVAL_ORDER if mk in present]
    return [(a, b) for i, a in enumerate(ours) for b in ours[i + 1:] + rivals]


def _verdict(task: PeerTask, short: str, a: str, b: str, poi: Estimate, word: str, n: int) -> tuple[int, str]:
    ta, tb = METHODS[a].title, METHODS[b].title
    rank = {"rival": 0 if b.startswith("ppo") else 1, "neither": 2, "ours": 3, "few": 4, "none": 4}[word]
    if word == "none":
        return rank, (f"{task.title}, {short}: no verdict on {ta} against {tb}: no run of either reached "
                      f"{task.target:g} within {task.budget:,} env steps.")
    if word == "few":
        return rank, f"{task.title}, {short}: no verdict on {ta} against {tb} from {n} runs."
    if word == "rival":
        return rank, f"**{task.title}, {short}: {tb} is better than {ta}** (P({ta} better) = {poi})."
    if word == "ours":
        return rank, f"{task.title}, {short}: {ta} is better than {tb} (P({ta} better) = {poi})."
    return rank, (f"{task.title}, {short}: no clear difference between {ta} and {tb} (P({ta} better) = {poi}, "
                  "the interval holds 0.5).")


def write_report(out: Path, records: list[dict[str, Any]], tasks: dict[str, PeerTask], methods: tuple[str, ...],
                 info: dict[str, Any]) -> dict[str, Any]:
    """Write REPORT.md, the figures and the CSVs into ``out`` from ``records`` (one per run)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    seeds = info["seeds"]
    task_seeds = info.get("task_seeds") or {k: seeds for k in tasks}
    verdicts: list[tuple[int, str]] = []
    results: dict[str, Any] = {"verdicts": [], "estimates": {}, "poi": {}, "ratios": {}, "missing": []}
    task_sections: list[str] = []
    for task in tasks.values():
        meant = [mk for mk in methods if task.key in METHODS[mk].tasks]
        present = [mk for mk in meant if _by(records, task.key, mk)]
        recs = {mk: _by(records, task.key, mk) for mk in present}
        n_seeds = len(task_seeds[task.key])
        sec = [f"## {task.title}", ""]
        sec.append(f"`{task.env_id}`" + (f" with `{task.env_kwargs}`" if task.env_kwargs else "")
                   + (f", at most {task.budget:,} env steps per run, each run stopped once the mean return of its "
                      f"last 100 episodes reaches {task.target:g}" if task.stop_at_target
                      else f", {task.budget:,} env steps per run") + f", {n_seeds} seeds per method.")
        sec.append("")
        short_of = [(mk, len(recs.get(mk, []))) for mk in meant if len(recs.get(mk, [])) < n_seeds]
        if short_of:
            results["missing"] += [(task.key, mk, n) for mk, n in short_of]
            sec += ["**Incomplete:** " + "; ".join(f"{METHODS[mk].title}: {n} of {n_seeds} runs" for mk, n in short_of)
                    + " (the runs missing had not finished when this report was written; every figure of this "
                      "section is from the runs present).", ""]
        if task.stop_at_target:
            _reached_figure(task, {mk: [r["steps_to_target"] for r in recs[mk]] for mk in present},
                            out / f"curves_{task.key}.png")
        else:
            curves = {mk: np.asarray([r["curve"] for r in recs[mk]], dtype=np.float64) for mk in present}
            _curve_figure(task, curves, out / f"curves_{task.key}.png")
        sec += [f"![learning curves, {task.title}](curves_{task.key}.png)", ""]
        for key, what, higher in task_measures(task):
            sec += [f"### {what[0].upper() + what[1:]}", ""]
            reached = key == "steps_to_target"
            # a run in which no episode ended by the budget has no mean return (only at a smoke test's tiny
            # budgets: every task truncates its episodes); such runs are counted and left out of the figures
            raw = {mk: _scores(recs[mk], key, task) for mk in present}
            blank = {mk: int(np.isnan(v).sum()) for mk, v in raw.items()}
            scores = {mk: v[~np.isnan(v)] for mk, v in raw.items() if blank[mk] < v.size}
            if any(blank.values()):
                sec += ["Runs in which no episode ended within the budget (no figure; left out below): "
                        + "; ".join(f"{METHODS[mk].title}: {n} of {len(recs[mk])}" for mk, n in blank.items() if n)
                        + ".", ""]
            rows = []
            for mk in scores:
                q, m = iqm_and_mean(scores[mk])
                results["estimates"][(task.key, key, mk)] = (q, m)
                rows.append([METHODS[mk].title, len(scores[mk]), q, m]
                            + ([f"{sum(r['reached'] for r in recs[mk])} of {len(recs[mk])}"] if reached else []))
            sec += markdown_table(["method", "runs", "IQM [95% CI]", "mean [95% CI]"]
                                  + ([f"reached {task.target:g}"] if reached else []), "lrrrr" if reached else "lrrr",
                                  rows)
            sec.append("")
            if reached and "ppo" in present:
                rows = []
                for mk in [m for m in TORCHSGA_METHODS if m in present]:
                    ratio = iqm_ratio(scores[mk], scores["ppo"])
                    results["ratios"][(task.key, mk, "ppo")] = ratio
                    reading = ("fewer steps than PPO" if ratio.high < 1 else "more steps than PPO" if ratio.low > 1
                               else "not told apart (the interval holds 1)")
                    if not any(r["reached"] for r in recs[mk] + recs["ppo"]):
                        reading = f"no verdict: no run of either reached {task.target:g}"
                    rows.append([METHODS[mk].title, ratio, reading])
                if rows:
                    sec += [f"The IQM of each torchsga learner's env steps to {task.target:g} divided by PPO's (SB3 "
                            "defaults), with its 95% bootstrap interval (each method's runs resampled on their own; "
                            "runs that never reached it count as the budget):", ""]
                    sec += markdown_table(["learner", "IQM steps / PPO's IQM steps [95% CI]", "reading"], "lrl", rows)
                    sec.append("")
            pairs = _pairs(list(scores))
            if pairs:
                better = "higher" if higher else "fewer steps"
                sec += [f"Probability that a run of the first method does better ({better}) than a run of the second "
                        "(ties count one half), with its 95% bootstrap interval:", ""]
                rows = []
                # lower is better: compare negated scores; a censored run ranks below one that reached the
                # target at the budget's last step (budget + 1)
                ranked = {mk: -_scores(recs[mk], key, task, censored=1) if not higher else scores[mk]
                          for mk in scores}
                short = what.split(" (")[0]
                for a, b in pairs:
                    poi = probability_of_improvement(ranked[a], ranked[b])
                    results["poi"][(task.key, key, a, b)] = poi
                    n = min(len(ranked[a]), len(ranked[b]))
                    word = _verdict_word(poi, n)
                    if reached and not any(r["reached"] for r in recs[a] + recs[b]):
                        word = "none"
                    text = {"ours": f"{METHODS[a].title} better", "rival": f"{METHODS[b].title} better",
                            "neither": "no clear difference", "few": f"none: fewer than {MIN_RUNS} runs",
                            "none": f"neither reached {task.target or 0:g} in any run"}[word]
                    rows.append([METHODS[a].title, METHODS[b].title, poi, text])
                    verdicts.append(_verdict(task, short, a, b, poi, word, n))
                sec += markdown_table(["method", "against", "P(method better) [95% CI]", "verdict"], "llrl", rows)
                sec.append("")
            if key in ("last100", f"final_{task.budget}") and scores:
                _profile_figure(task, key, what.split(" (")[0], scores, out / f"profile_{task.key}.png")
                sec += [f"![performance profile, {task.title}](profile_{task.key}.png)", ""]
            elif key == "steps_to_target" and task.stop_at_target and scores:
                _profile_figure(task, key, what.split(" (")[0], scores, out / f"profile_{task.key}.png")
                sec += [f"![performance profile, {task.title}](profile_{task.key}.png)", ""]
        # every run, every seed
        sec += ["### Every run", ""]
        keys = [k for k, _, _ in task_measures(task)]
        extra = ["env steps run", "last 100 when it ended"] if task.stop_at_target else []
        sec += markdown_table(["method", "seed", *(k.replace("_", " ") for k in keys), *extra, "wall (s)"],
                              "lr" + "r" * (len(keys) + len(extra) + 1),
                              [[METHODS[mk].title, r["seed"], *(_fmt_value(r[k], k, task.budget) for k in keys),
                                *([f"{r['env_steps']:,}", f"{r['last100']:.1f}"] if task.stop_at_target else []),
                                f"{r['wall_s']:.1f}"] for mk in present for r in recs[mk]])
        sec.append("")
        task_sections += sec
    verdicts.sort(key=lambda v: v[0])
    results["verdicts"] = [v for _, v in verdicts]

    # ---- costs
    if info["workers"]:
        how = (f"Measured in the same runs: each run in a process of its own, {info['workers']} at a time, with "
               "torch set to one thread. Wall and CPU time cover the run from the import of its method's libraries "
               "(about a second) to its end, process start excluded; peak memory is the process's maximum resident "
               "set (Python, torch and the libraries included).")
    else:
        how = ("Measured in the same runs, one after another in one process (workers=0), torch set to one thread. "
               "Wall and CPU time cover each run; the process's peak memory is shared by all its runs, so the "
               "memory columns are not per run here.")
    rows = []
    per_step: dict[tuple[str, str], float] = {}
    cpu_step: dict[tuple[str, str], float] = {}
    for task in tasks.values():
        for mk in methods:
            rs = _by(records, task.key, mk)
            if not rs:
                continue
            wall = np.asarray([r["wall_s"] for r in rs])
            steps = np.asarray([r["env_steps"] for r in rs], dtype=np.float64)
            cpu = np.asarray([r["cpu_s"] for r in rs])
            us = float(np.median(wall / steps) * 1e6)
            per_step[(task.key, mk)] = us
            cpu_step[(task.key, mk)] = float(np.median(cpu / steps) * 1e6)
            rows.append([task.title, METHODS[mk].title, len(rs), f"{np.median(wall):.1f}", f"{us:,.0f}",
                         f"{np.median(cpu / steps) * 1e6:,.0f}", max(r["threads"] for r in rs),
                         f"{max(r['peak_rss_mb'] for r in rs):,.0f}",
                         f"{max(r['peak_rss_mb'] - r['start_rss_mb'] for r in rs):,.0f}"])
    cost = ["## Cost", "", how, ""]
    cost += markdown_table(["task", "method", "runs", "wall per run, median (s)", "wall per env step (µs)",
                            "CPU per env step (µs)", "torch threads", "peak memory, max (MB)",
                            "grown during the run (its libraries' imports included), max (MB)"], "llrrrrrrr", rows)
    cost.append("")
    shown = [mk for mk in methods if any((t, mk) in cpu_step for t in tasks)]
    cost += ["CPU time per env step (µs, median over runs) of each method on each task:", ""]
    cost += markdown_table(["method", *(t.title for t in tasks.values())], "l" + "r" * len(tasks),
                           [[METHODS[mk].title, *(f"{cpu_step[(t, mk)]:,.0f}" if (t, mk) in cpu_step else "-"
                                                  for t in tasks)] for mk in shown])
    cost.append("")
    # every task, method and seed of the protocol at its budget (a stopped run: at the median length of
    # those here), at the CPU time per env step measured here
    projected = 0.0
    for task in tasks.values():
        for mk in methods:
            rs = _by(records, task.key, mk)
            if task.key in METHODS[mk].tasks and rs:
                length = float(np.median([r["env_steps"] for r in rs])) if task.stop_at_target else task.budget
                projected += cpu_step[(task.key, mk)] * 1e-6 * length * len(task_seeds[task.key])
    cost.append(f"The whole protocol (every task, method and seed above at its budget; a run stopped at its target "
                f"at the median length of those here), at these CPU times per env step, comes to "
                f"{projected / 3600:.1f} hours of CPU time on this machine, about {projected / 7200:.1f} hours with "
                "two runs at a time on its two cores.")
    cost.append("")
    load = info.get("load") or []
    if load:
        cost.append(f"One-minute load average when runs ended: median {np.median(load):.1f}, max {max(load):.1f} "
                    f"(this machine has {os.cpu_count()} logical CPUs; above that, runs shared a core with other "
                    "work and their wall times are longer than on an idle machine; CPU time is not).")
        cost.append("")

    total_wall = sum(r["wall_s"] for r in records)
    total_cpu = sum(r["cpu_s"] for r in records)
    head = ["# torchsga's learners beside PPO and A2C: the same tasks, the same env-step budgets", "",
            "Generated by `python train.py --experiment peers` (torchsga/studies/peers/, "
            "the `peers` extra brings Stable-Baselines3). Every number below "
            "comes from the runs listed in the \"Every run\" tables (also `runs.csv`; the curves in `curves.csv`).",
            "",
            f"- Machine: {_machine()}.",
            "- Versions: " + ", ".join(f"{k} {v}" for k, v in versions(VERSIONS).items()) + ".",
            f"- Time: this invocation took {info['wall_s']:.1f} s ({info['new_runs']} runs run now on "
            f"{info['workers'] or 1} process(es), {info['cached_runs']} taken from the run cache, made earlier by the "
            f"same code). The {len(records)} runs took {total_wall:,.0f} s of wall time and {total_cpu:,.0f} s of CPU "
            f"time in all: the whole experiment needs at least {total_cpu / max(info['workers'], 1) / 60:.0f} minutes "
            f"of this machine with {max(info['workers'], 1)} run(s) at a time.",
            "", "## Protocol", ""]
    head += markdown_table(["task", "Gymnasium id", "env-step budget", "measured at", "stopped at", "seeds"], "llrlll",
                           [[t.title, f"`{t.env_id}` {t.env_kwargs or ''}", f"{t.budget:,}",
                             "every episode's end" if t.episodic else ", ".join(f"{b:,}" for b in t.measure_at),
                             f"a 100-episode mean of {t.target:g}" if t.stop_at_target else "the budget",
                             _seed_list(tuple(task_seeds[t.key]))]
                            for t in tasks.values()])
    shown = info.get("methods", METHODS)
    head += [""] + markdown_table(["method", "what runs", "settings"], "lll",
                                  [[shown[mk].title, shown[mk].source, shown[mk].settings or "defaults"]
                                   for mk in methods])
    head += ["",
             f"- Reported seeds: {', '.join(map(str, seeds))} (each task's in the table above). Every method runs "
             "every seed of its tasks; no run is dropped.",
             "- Seeds on which a default used here was chosen (none of them is reported): "
             + "; ".join(f"{k}: {_seed_list(v)}" for k, v in TUNING_SEEDS.items())
             + ". SB3's defaults and the RL Zoo's hyperparameters were chosen by their authors, on seeds unknown to "
               "us. The Zoo's `lin_` schedules decay linearly to 0 over the run's budget (the Zoo's own runs are "
               "100,000 steps long).",
             "- On the crawler, this library's learners, the random policy and the gait run this library's own "
             "crawler env (the model behind the Gymnasium id, with the same observations, actions and rewards), SB3 "
             "runs the Gymnasium id; on the Gymnasium tasks every method runs Gymnasium's env (this library's "
             "learners through its vector env, as many at a time as train.py's defaults for the task say). On "
             "CartPole-v1 this library's learners train on `sutton_barto_reward=True` (their preset) and every "
             "figure is the standard return (the episode length).",
             "- Stopping at the target: SB3's runs stop at the first env step after which the mean return of the "
             "last 100 episodes is at least the target (a callback); this library's stop at the end of the "
             "logging interval in which it first is (`log.stop_at_target`). Either way the env steps to the target "
             "are read from the episodes (the step at which the 100th episode of the first such window ended), so "
             "where a run stopped does not change them; CPU per env step counts the steps each run ran.",
             f"- Statistics (torchsga/studies/peers/stats.py): interquartile mean (IQM: the mean once 25% of the "
             f"runs are trimmed from each end, as rliable computes it) and mean, each with a 95% percentile-bootstrap interval from `scipy.stats.bootstrap` "
             f"({RESAMPLES:,} resamples; each task on its own, i.e. the stratified bootstrap of Agarwal et al. 2021). "
             "The probability of improvement P(A better) is the chance that a random run of A beats a random "
             "run of B; its interval resamples each method's runs on their own. A verdict names a "
             "winner only when that interval excludes 0.5. Each of this library's learners is compared with every "
             "rival and with this library's other learners.",
             ""]
    verdict_lines = ["## Verdicts", "", "Where a rival beats one of this library's learners it is listed first.", ""]
    if results["missing"]:
        verdict_lines += ["**This report is incomplete.** Runs missing (not finished when it was written): "
                          + "; ".join(f"{tasks[t].title}, {METHODS[mk].title}: {n} of {len(task_seeds[t])} runs present"
                                      for t, mk, n in results["missing"]) + ".", ""]
    verdict_lines += [f"- {v}" for v in results["verdicts"]] + [""]
    write_markdown(out / "REPORT.md", head + verdict_lines + task_sections + cost)
    _write_csvs(out, records, tasks)
    results["report_s"] = time.perf_counter() - t0
    results["per_step_us"] = per_step
    results["path"] = out / "REPORT.md"
    return results


def _seed_list(seeds: tuple[int, ...]) -> str:
    s = sorted(seeds)
    if len(s) > 2 and s == list(range(s[0], s[-1] + 1)):
        return f"{s[0]}-{s[-1]}"
    return ", ".join(map(str, s))


def _write_csvs(out: Path, records: list[dict[str, Any]], tasks: dict[str, PeerTask]) -> None:
    keys = sorted({k for r in records for k in r if k != "curve"})
    first = ["task", "method", "seed"]
    cols = first + [k for k in keys if k not in first]
    ordered = sorted(records, key=lambda r: (r["task"], r["method"], r["seed"]))
    write_csv(out / "runs.csv", cols, ([r.get(k) for k in cols] for r in ordered))
    unit = {k: EPISODE_GRID if t.episodic else CURVE_BIN for k, t in tasks.items()}
    write_csv(out / "curves.csv", ["task", "method", "seed", "step", "value"],
              ([r["task"], r["method"], r["seed"], (i + 1) * unit[r["task"]], f"{v:.6g}"]
               for r in ordered for i, v in enumerate(r["curve"])))
