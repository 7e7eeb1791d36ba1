"""``train.py --experiment peers`` (torchsga.experiment.peers): a smoke run at a tiny budget whose
report must have every part and take every number from the runs; the statistics; bad input."""

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("scipy")

from torchsga.experiment import peer_stats  # noqa: E402
from torchsga.experiment.peer_report import task_measures  # noqa: E402
from torchsga.experiment.peers import METHODS, TASKS, run_peers  # noqa: E402

TINY = {"crawler16": 200, "crawler-continuous": 200, "cartpole": 1000}
SMALL_ROLLOUTS = {"ppo": {"n_steps": 64, "batch_size": 64, "n_epochs": 1}, "a2c": {"n_steps": 25}}
SEEDS = (2001, 2002)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("peers")
    result = run_peers(root / "out", seeds=SEEDS, budgets=TINY, workers=0, cache=root / "cache",
                       settings=SMALL_ROLLOUTS, log=lambda s: None)
    return root, result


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
    for part in ("## Protocol", "## Verdicts", "## Cost", "Wall time of the whole experiment:", "Reported seeds: 2001, 2002",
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
            else:
                cells.append(f"{v:.1f}" if key == "last100" else f"{v:+.3f}")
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
        key = f"final_{task.budget}" if not task.episodic else "last100"
        section = text.split(f"## {task.title}\n")[1].split("\n## ")[0]
        table = section.split("### ")[[k for k, _, _ in task_measures(task)].index(key) + 1]
        for mk, m in METHODS.items():
            if tk not in m.tasks:
                continue
            x = np.array([float(r[key]) for r in rows if r["task"] == tk and r["method"] == mk])
            q, mean = peer_stats.iqm_and_mean(x)
            assert f"| {m.title} | {len(x)} | {q} | {mean} |" in table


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
    assert f"(0 runs run now on 1 process(es), {len(_records(root))} taken from the run cache)" in text
    # only the experiment's own wall time and the load while runs ended (none ended now) differ
    strip = lambda t: re.sub(r"(- Wall time of the whole experiment:|One-minute load average).*\n", "", t)  # noqa: E731
    assert strip(text).rstrip() == strip((root / "out" / "REPORT.md").read_text()).rstrip()
    assert again["verdicts"] == smoke[1]["verdicts"]


def test_runs_in_worker_processes_match_runs_in_this_one(smoke, tmp_path):
    """The default path: each run in a spawned process of its own; same seeds, same numbers."""
    root, _ = smoke
    res = run_peers(tmp_path / "out", seeds=SEEDS, budgets={"cartpole": 1000}, tasks=("cartpole",),
                    methods=("random", "sga"), workers=1, cache=tmp_path / "cache", report=False, log=lambda s: None)
    assert res["new_runs"] == 4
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
    x = rng.normal(size=400)
    _, mean = peer_stats.iqm_and_mean(x)
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size)
    assert mean.low < x.mean() < mean.high
    # the percentile bootstrap of a mean of 400 normals agrees with the t-interval to within 15%
    assert (mean.high - mean.low) / 2 == pytest.approx(half, rel=0.15)


def test_performance_profile_is_the_fraction_above_each_threshold():
    x = np.array([0.0, 1, 2, 3])
    frac, lo, hi = peer_stats.performance_profile(x, np.array([-1.0, 0.5, 2.5, 9]))
    assert frac.tolist() == [1.0, 0.75, 0.25, 0.0]
    assert (lo <= frac).all() and (frac <= hi).all() and lo.shape == (4,)


def test_statistics_refuse_bad_scores():
    with pytest.raises(ValueError, match="Invalid scores"):
        peer_stats.iqm_and_mean(np.array([1.0, float("nan")]))


def test_train_py_refuses_tuning_seeds_and_bad_budgets(capsys):
    from torchsga.experiment.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--experiment", "peers", "--peer-seeds", "3", "2001"])
    assert e.value.code == 2
    assert "Invalid seeds value: [3] were used to choose defaults" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--experiment", "peers", "--peer-budgets", "pong=100"])
    assert e.value.code == 2
    assert "Invalid budgets value: 'pong=100'" in capsys.readouterr().err


def test_budgets_parse_task_names_with_hyphens():
    from torchsga.experiment.peers import parse_budgets

    assert parse_budgets("crawler-continuous=300, cartpole=1_000") == {"crawler-continuous": 300, "cartpole": 1000}
    with pytest.raises(ValueError, match="Invalid budgets value: 'cartpole=-3'"):
        parse_budgets("cartpole=-3")
