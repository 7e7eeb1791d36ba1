"""``train.py --experiment peers`` (torchsga.studies.peers.study): a smoke run at a tiny budget whose
report must have every part and take every number from the runs; the statistics; bad input."""

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("scipy")

from torchsga.studies.peers import stats as peer_stats  # noqa: E402
from torchsga.studies.peers.report import task_measures  # noqa: E402
from torchsga.studies.peers.study import METHODS, TASKS, run_peers  # noqa: E402

TINY = {"crawler16": 200, "crawler-continuous": 200, "cartpole": 1000, "cartpole-475": 1000, "acrobot": 1000,
        "pendulum": 1000}
SMALL_ROLLOUTS = {"ppo": {"n_steps": 64, "batch_size": 64, "n_epochs": 1}, "a2c": {"n_steps": 25},
                  "ppo-zoo-pendulum": {"n_steps": 64, "batch_size": 64, "n_epochs": 1}}
SEEDS = (2001, 2002)


def _global_rngs():
    import random

    import torch

    return random.getstate(), np.random.get_state()[1].tolist(), torch.get_rng_state().tolist()


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("peers")
    before = _global_rngs()
    result = run_peers(root / "out", seeds=SEEDS, budgets=TINY, workers=0, cache=root / "cache",
                       settings=SMALL_ROLLOUTS, log=lambda s: None)
    result["rngs_unchanged"] = _global_rngs() == before  # SB3's seed= reseeds all three; run_record restores them
    return root, result


def test_the_callers_global_random_state_is_left_alone(smoke):
    assert smoke[1]["rngs_unchanged"]


def _records(root: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((root / "cache").rglob("*.json"))]


def test_every_task_method_and_seed_ran_once_and_is_cached(smoke):
    root, _ = smoke
    recs = _records(root)
    expected = {(t, m, s) for m, meth in METHODS.items() for t in meth.tasks for s in SEEDS}
    assert {(r["task"], r["method"], r["seed"]) for r in recs} == expected
    assert len(recs) == len(expected)
    for r in recs:
        assert r["env_steps"] >= TINY[r["task"]]  # SB3 may finish its last rollout past the budget
        assert r["threads"] == 1 and r["wall_s"] > 0 and r["cpu_s"] > 0 and r["peak_rss_mb"] > 0


def test_report_has_every_part(smoke):
    root, result = smoke
    text = (root / "out" / "REPORT.md").read_text()
    for part in ("## Protocol", "## Verdicts", "## Cost", "- Time: this invocation took", "Reported seeds: 2001, 2002",
                 "Seeds on which a default used here was chosen"):
        assert part in text, part
    for task in TASKS.values():
        assert f"## {task.title}" in text
        assert (root / "out" / f"curves_{task.key}.png").stat().st_size > 10_000
        assert (root / "out" / f"profile_{task.key}.png").stat().st_size > 10_000
    # too few runs for a verdict: the report says so instead of naming a winner
    assert result["verdicts"] and all("no verdict" in v for v in result["verdicts"])


def test_every_run_row_is_the_runs_own_numbers(smoke):
    root, _ = smoke
    text = (root / "out" / "REPORT.md").read_text()
    for r in _records(root):
        task = TASKS[r["task"]].scaled(TINY[r["task"]])
        cells = []
        for key, _, _ in task_measures(task):
            v = r[key]
            if key == "steps_to_target":
                cells.append(f"not reached (> {task.budget:,})" if v is None else f"{v:,}")
            elif key == "last100":
                cells.append("no episode ended" if np.isnan(v) else f"{v:.1f}")
            else:
                cells.append(f"{v:+.3f}")
        if task.stop_at_target:
            cells += [f"{r['env_steps']:,}", f"{r['last100']:.1f}"]
        row = f"| {METHODS[r['method']].title} | {r['seed']} | " + " | ".join(cells) + f" | {r['wall_s']:.1f} |"
        assert row in text, row


def test_summary_rows_are_recomputed_from_runs_csv(smoke):
    root, _ = smoke
    text = (root / "out" / "REPORT.md").read_text()
    with (root / "out" / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(_records(root))
    for tk in TASKS:
        task = TASKS[tk].scaled(TINY[tk])
        key = f"final_{task.budget}" if not task.episodic else "steps_to_target" if task.stop_at_target else "last100"
        section = text.split(f"## {task.title}\n")[1].split("\n## ")[0]
        table = section.split("### ")[[k for k, _, _ in task_measures(task)].index(key) + 1]
        checked = 0
        for mk, m in METHODS.items():
            if tk not in m.tasks:
                continue
            x = np.array([float(r[key]) if r[key] != "" else task.budget for r in rows
                          if r["task"] == tk and r["method"] == mk])  # steps to target: never reached -> budget
            x = x[~np.isnan(x)]  # tiny budgets: runs in which no episode ended have no figure
            if x.size:
                q, mean = peer_stats.iqm_and_mean(x)
                assert f"| {m.title} | {len(x)} | {q} | {mean} |" in table
                checked += 1
        assert checked >= 2


def test_the_reported_costs_are_the_medians_of_the_runs(smoke):
    root, _ = smoke
    text = (root / "out" / "REPORT.md").read_text()
    recs = [r for r in _records(root) if r["task"] == "cartpole" and r["method"] == "random"]
    us = np.median([r["wall_s"] / r["env_steps"] for r in recs]) * 1e6
    assert re.search(rf"\| CartPole-v1 \| uniform random \| 2 \| [0-9.]+ \| {us:,.0f} \|", text)


def test_a_rerun_takes_the_runs_from_the_cache(smoke, tmp_path):
    root, _ = smoke
    again = run_peers(tmp_path / "out", seeds=SEEDS, budgets=TINY, workers=0, cache=root / "cache",
                      settings=SMALL_ROLLOUTS, log=lambda s: None)
    text = (tmp_path / "out" / "REPORT.md").read_text()
    assert f"(0 runs run now on 1 process(es), {len(_records(root))} taken from the run cache, made" in text
    # only the experiment's own wall time and the load while runs ended (none ended now) differ
    strip = lambda t: re.sub(r"(- Time: this invocation took|One-minute load average).*\n", "", t)  # noqa: E731
    assert strip(text).rstrip() == strip((root / "out" / "REPORT.md").read_text()).rstrip()
    assert again["verdicts"] == smoke[1]["verdicts"]


def test_runs_in_worker_processes_match_runs_in_this_one(smoke, tmp_path):
    """The default path: each run in a spawned process of its own; same seeds, same numbers."""
    root, _ = smoke
    res = run_peers(tmp_path / "out", seeds=SEEDS, budgets={"cartpole": 1000}, tasks=("cartpole",),
                    methods=("sga",), workers=1, cache=tmp_path / "cache", report=False, log=lambda s: None)
    assert res["new_runs"] == 2
    mine = {(r["method"], r["seed"]): r for r in _records(root) if r["task"] == "cartpole"}
    for r in res["records"]:
        theirs = mine[(r["method"], r["seed"])]
        assert r["curve"] == theirs["curve"] and r["last100"] == theirs["last100"]


@pytest.mark.parametrize("kwargs, match", [
    ({"seeds": (1, 2001)}, r"Invalid seeds value: \[1\] were used to choose defaults"),
    ({"seeds": (2001,)}, "at least 2 distinct"),
    ({"tasks": ("pong",)}, "Invalid tasks value"),
    ({"budgets": {"cartpole": 0}}, "Invalid budgets value"),
    ({"workers": -1}, "Invalid workers value"),
    ({"methods": ("dqn",)}, "Invalid methods value"),
    ({"settings": {"sga": {"lr": 1.0}}}, "Invalid settings value"),
])
def test_bad_arguments_are_refused_before_any_run(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        run_peers(tmp_path / "out", cache=tmp_path / "cache", report=False, log=lambda s: None, **kwargs)
    assert not (tmp_path / "cache").exists()


# ---- the statistics ---------------------------------------------------------------------------------
def test_iqm_is_the_mean_of_the_middle_half():
    x = np.array([100.0, 1, 2, 3, 4, 5, 6, -100])  # middle half: 2, 3, 4, 5
    assert peer_stats.iqm(x) == pytest.approx(3.5)


def test_probability_of_improvement_counts_pairs_and_ties():
    assert peer_stats.probability_of_improvement(np.array([3.0, 4]), np.array([1.0, 2])).value == 1.0
    assert peer_stats.probability_of_improvement(np.array([1.0, 2]), np.array([1.0, 2])).value == 0.5
    p = peer_stats.probability_of_improvement(np.array([1.0, 3, 5]), np.array([2.0, 4]))
    assert p.value == pytest.approx(3 / 6)  # (3>2, 5>2, 5>4) of 6 pairs
    assert p.low <= p.value <= p.high


def test_bootstrap_interval_of_the_mean_has_the_width_of_the_normal_one():
    rng = np.random.default_rng(5)
    n = 400
    x = rng.normal(size=n)
    _, mean = peer_stats.iqm_and_mean(x)
    half = 1.96 * x.std(ddof=1) / np.sqrt(n)
    assert mean.low < x.mean() < mean.high
    # the bootstrap's half-width estimates the normal one with a relative error of about 1/sqrt(2n)
    # (the sample sd's), plus the Monte Carlo error of two 2.5% quantiles of 10,000 resamples; 3 of each
    mc = np.sqrt(0.025 * 0.975 / peer_stats.RESAMPLES) / 0.0584 / 1.96  # quantile sd / density at 1.96, relative
    assert (mean.high - mean.low) / 2 == pytest.approx(half, rel=3 * (1 / np.sqrt(2 * n) + mc))
    # and a wrong centre or width would fail: the interval of a shifted sample does not hold 0
    _, shifted = peer_stats.iqm_and_mean(x + 4 * half)
    assert shifted.low > 0


def test_performance_profile_is_the_fraction_above_each_threshold():
    x = np.array([0.0, 1, 2, 3])
    frac, lo, hi = peer_stats.performance_profile(x, np.array([-1.0, 0.5, 2.5, 9]))
    assert frac.tolist() == [1.0, 0.75, 0.25, 0.0]
    assert (lo <= frac).all() and (frac <= hi).all() and lo.shape == (4,)


def test_statistics_refuse_bad_scores():
    with pytest.raises(ValueError, match="Invalid scores"):
        peer_stats.iqm_and_mean(np.array([1.0, float("nan")]))


def test_train_py_refuses_tuning_seeds_and_bad_budgets(capsys):
    from torchsga.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--experiment", "peers", "--peer-seeds", "3", "2001"])
    assert e.value.code == 2
    assert "Invalid seeds value: [3] were used to choose defaults" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--experiment", "peers", "--peer-budgets", "pong=100"])
    assert e.value.code == 2
    assert "Invalid budgets value: 'pong=100'" in capsys.readouterr().err


def test_budgets_parse_task_names_with_hyphens():
    from torchsga.studies.peers.study import parse_budgets

    assert parse_budgets("crawler-continuous=300, cartpole=1_000") == {"crawler-continuous": 300, "cartpole": 1000}
    with pytest.raises(ValueError, match="Invalid budgets value: 'cartpole=-3'"):
        parse_budgets("cartpole=-3")


def test_train_py_refuses_settings_that_would_be_ignored(capsys):
    from torchsga.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--experiment", "peers", "--lr", "0.1"])
    assert e.value.code == 2 and "--lr does not apply to --experiment peers" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--workers", "3", "--steps", "10"])
    assert e.value.code == 2 and "--workers applies only to --experiment peers" in capsys.readouterr().err


def test_a_locked_cache_is_refused(tmp_path):
    from torchsga.experiment.rundir import RunLock

    lock = RunLock(tmp_path / "cache")
    (tmp_path / "cache").mkdir()
    lock.acquire()
    try:
        with pytest.raises(ValueError, match="locked"):
            run_peers(tmp_path / "out", cache=tmp_path / "cache", tasks=("cartpole",), methods=("random",),
                      budgets={"cartpole": 1000}, report=False, log=lambda s: None)
    finally:
        lock.release()


@pytest.mark.parametrize("kwargs, match", [
    ({"budgets": {"crawler16": 250}}, "multiples of 100"),
    ({"budgets": {"cartpole": 500}}, "at least 1,000"),
    ({"methods": ("sga", "sga")}, "distinct keys"),
    ({"tasks": ("cartpole",), "methods": ("gait",)}, "none of them runs on task 'cartpole'"),
    ({"settings": {"ppo": {"n_step": 5}}}, r"\['n_step'\] are not arguments of PPO"),
])
def test_more_bad_arguments(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        run_peers(tmp_path / "out", cache=tmp_path / "cache", report=False, log=lambda s: None, **kwargs)


# ---- the measures and the verdicts, on runs made by hand -------------------------------------------
def test_cartpole_measures_from_an_episode_log():
    from torchsga.studies.peers.study import _Log, _measures

    task = TASKS["cartpole"].scaled(10_000)
    log = _Log()
    # 100 episodes of return 400 ending every 50 steps, then episodes of 500 every 60 steps, some past
    # the budget (not counted): the mean of the last 100 first reaches 475 at the 75th episode of 500
    ends = list(range(50, 5_001, 50)) + list(range(5_060, 12_000, 60))
    log.episodes = [(e, 400.0 if i < 100 else 500.0) for i, e in enumerate(ends)]
    m = _measures(task, log)
    assert m["steps_to_target"] == ends[100 + 74]
    kept = [g for e, g in log.episodes if e <= 10_000]
    assert m["reached"] and m["episodes"] == len(kept) == 100 + 83
    assert m["last100"] == pytest.approx(sum(kept[-100:]) / 100)  # 17 of 400, 83 of 500
    assert m["last100"] == pytest.approx(483.0)
    assert len(m["curve"]) == 10 and m["curve"][0] == 400.0 and m["curve"][-1] == pytest.approx(483.0)
    log.episodes = log.episodes[:170]  # the 100-episode mean stops at 470: never reaches 475
    assert _measures(task, log)["steps_to_target"] is None


def test_crawler_measures_from_rewards():
    from torchsga.studies.peers.study import _Log, _measures

    task = TASKS["crawler16"].scaled(2_000)  # measured at 1,000 and 2,000
    log = _Log()
    log.rewards = [0.0] * 1_000 + [1.0] * 500 + [2.0] * 500 + [9.0] * 100  # past the budget: not counted
    m = _measures(task, log)
    assert m["final_1000"] == 0.0 and m["final_2000"] == 1.5
    assert len(m["curve"]) == 20 and m["curve"][9] == 0.0 and m["curve"][-1] == 2.0


def _hand_records(task, method, values, key):
    out = []
    for i, v in enumerate(values):
        r = {"task": task, "method": method, "seed": 2001 + i, "budget": 50_000, "env_steps": 50_000, "wall_s": 1.0,
             "cpu_s": 1.0, "threads": 1, "peak_rss_mb": 300.0, "start_rss_mb": 250.0, "curve": [0.0] * 50}
        if key == "steps_to_target":
            r.update(steps_to_target=v, reached=v is not None, last100=500.0 if v else 100.0, episodes=500)
        out.append(r)
    return out


def test_verdicts_name_the_winner_and_put_ppo_first(tmp_path):
    from torchsga.studies.peers.report import write_report

    task = TASKS["cartpole"]
    recs = (_hand_records("cartpole", "sga", [None] * 6, "steps_to_target")  # never reaches 475
            + _hand_records("cartpole", "ppo", [20_000 + 1_000 * i for i in range(6)], "steps_to_target")
            + _hand_records("cartpole", "random", [None] * 6, "steps_to_target"))
    info = {"wall_s": 1.0, "new_runs": 0, "cached_runs": len(recs), "workers": 2, "load": [], "seeds": list(range(6))}
    res = write_report(tmp_path, recs, {"cartpole": task}, ("sga", "ppo", "random"), info)
    first = res["verdicts"][0]
    assert first.startswith("**CartPole-v1, env steps until the mean return") and "PPO (SB3 defaults) is better" in first
    poi = res["poi"][("cartpole", "steps_to_target", "sga", "ppo")]
    assert poi.value == 0.0 and poi.high < 0.5  # every PPO run reached 475 sooner than every SGA run
    same = res["poi"][("cartpole", "steps_to_target", "sga", "random")]
    assert same.value == 0.5  # both censored everywhere: ties
    assert any("no verdict on SGA (torchsga defaults) against uniform random: no run of either reached 475" in v
               for v in res["verdicts"])
    assert any("no clear difference between SGA (torchsga defaults) and uniform random" in v for v in res["verdicts"])
    text = (tmp_path / "REPORT.md").read_text()
    assert "| PPO (SB3 defaults) | 6 | 22,500.0 [" not in text  # steps print as whole numbers
    assert "| SGA (torchsga defaults) | 6 | 50,000 [50,000, 50,000] | 50,000 [50,000, 50,000] | 0 of 6 |" in text


def test_sb3_runs_stop_at_the_step_their_episodes_reach_the_target():
    """The SB3 callback inside PPO's own loop: the run ends at the env step at which the last 100
    episodes' mean first reaches the target (a low one here, so that it comes within seconds)."""
    from dataclasses import replace

    from torchsga.studies.peers.study import PeerMethod, run_record

    task = replace(TASKS["cartpole-475"], budget=20_000, target=23.0)
    ppo = METHODS["ppo"]
    small = {"n_steps": 128, "batch_size": 64, "n_epochs": 2}
    ppo = PeerMethod(ppo.key, ppo.title, ppo.tasks, {**ppo.settings, **small}, ppo.source)
    rec = run_record(task, ppo, 2001)
    assert rec["stopped"] and rec["reached"] and rec["episodes"] >= 100
    assert rec["env_steps"] == rec["steps_to_target"] < task.budget
