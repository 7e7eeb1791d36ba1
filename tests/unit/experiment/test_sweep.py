"""Hyperparameter sweeps as one batched run (torchsga.experiment.sweep)."""

from __future__ import annotations

import csv
import math

import pytest
import torch

from torchsga.experiment import Config, run
from torchsga.experiment.config import ConfigError
from torchsga.experiment.loop import RunInterrupted
from torchsga.experiment.sweep import parse_sweep, sweep_table


def test_parse_lists_and_ranges() -> None:
    grid = parse_sweep("sga.lr=0.05,0.1 gamma=log:0.01:1:3 baseline=lin:0:1:5")
    assert grid["sga.lr"] == [0.05, 0.1]
    assert grid["sga.gamma"] == pytest.approx([0.01, 0.1, 1.0])  # short names become the dotted ones
    assert grid["sga.baseline"] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert list(parse_sweep("q-alpha=0.1,0.2", "q")) == list(parse_sweep("q.alpha=0.1,0.2", "q")) == ["q.alpha"]


@pytest.mark.parametrize("spec, match", [
    ("lr", "expected name=v1"),
    ("lr=0.1 lr=0.2", "swept twice"),
    ("lr=a,b", "expected a number"),
    ("lr=log:-1:1:3", "low > 0"),
    ("lr=log:0.1:1:0", "count >= 1"),
    ("init_scale=0.1,0.2", "not swept per agent for learner sga"),
    ("q.alpha=0.1,0.2", r"sga.init_scale|expected one of sga\.lr, sga\.gamma, sga\.baseline"),
    ("lr=0.1,0.1", "a value repeats"),
])
def test_bad_specs_name_the_item(spec: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_sweep(spec)


def test_a_bad_value_is_refused_with_the_fields_message() -> None:
    with pytest.raises(ConfigError, match=r"Invalid sweep setting sga\.gamma=1\.5: Invalid gamma value: 1\.5"):
        Config.from_flat(sweep="gamma=0.5,1.5").validate()


def _plain(fast: bool, **kw) -> torch.Tensor:
    r = run(Config.from_flat(progress=False, fast=fast, **kw), log=False)
    return r.curve


@pytest.mark.parametrize("fast", [False, True], ids=["general", "fused"])
def test_every_setting_computes_what_a_plain_run_of_it_computes(fast: bool) -> None:
    base = dict(steps=200, trials=6, summary_window=100)  # a wrong column's lr or gamma shows from step 1
    sweep = run(Config.from_flat(progress=False, fast=fast, sweep="lr=0.2,0.8 gamma=0.8,0.95", **base), log=False)
    assert sweep.runner.path == ("fused" if fast else "general"), sweep.runner.path_note
    assert sweep.curve.shape[1] == 4 * 6
    for s, setting in enumerate(sweep.sweep.settings):
        plain = _plain(fast, **base, **setting)
        assert torch.equal(sweep.curve[:, s * 6:(s + 1) * 6], plain), setting


def test_q_learning_sweep_matches_plain_runs() -> None:
    base = dict(steps=400, trials=5, learner="q")
    sweep = run(Config.from_flat(progress=False, fast=False, sweep="q_alpha=0.2,0.6", **base), log=False)
    for s, setting in enumerate(sweep.sweep.settings):
        assert torch.equal(sweep.curve[:, s * 5:(s + 1) * 5], _plain(False, **base, **setting))


def test_table_groups_rows_by_setting() -> None:
    final = torch.tensor([1.0, 2.0, 3.0, 10.0, 20.0, 30.0])
    curve = torch.arange(60, dtype=torch.float64).reshape(10, 6)
    t = sweep_table([{"lr": 0.1}, {"lr": 0.2}], final, curve)
    assert t.trials == 3 and t.best == 1
    assert float(t.final[0]) == 2.0 and float(t.final[1]) == 20.0
    # t-interval from the sample: sd 1 over 3 trials -> t(2, 0.975) / sqrt(3)
    assert float(t.final_ci[0]) == pytest.approx(4.302653 / math.sqrt(3), rel=1e-4)  # t_quantile: a close approximation
    assert float(t.auc[0]) == pytest.approx(float(curve[:, :3].mean()))
    assert float(t.early[0]) == pytest.approx(float(curve[:1, :3].mean()))


def test_sweep_writes_csv_figure_and_hparams(tmp_path) -> None:
    cfg = Config.from_flat(steps=1000, trials=4, sweep="lr=0.1,0.4,0.8", logdir=str(tmp_path), run_name="sw",
                           progress=False)
    result = run(cfg)
    d = tmp_path / "sw"
    with open(d / "sweep.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r["sga.lr"]) for r in rows] == [0.1, 0.4, 0.8]
    for r, s in zip(rows, range(3)):
        assert float(r["final_mean"]) == pytest.approx(float(result.sweep.final[s]), rel=1e-5)
        assert float(r["final_ci95_low"]) < float(r["final_mean"]) < float(r["final_ci95_high"])
        assert int(r["trials"]) == 4
    assert (d / "sweep_sensitivity.png").stat().st_size > 1000
    for s in range(3):  # one HParams entry (its own events file) per setting
        assert list((d / "sweep" / f"setting{s:03d}").glob("events.out.tfevents.*"))
    assert "best of 3 settings: sga.lr=" in result.summary()


def test_a_sweep_resumes_like_a_run(tmp_path) -> None:
    kw = dict(steps=600, trials=3, sweep="lr=0.2,0.8", progress=False, log_interval=200, fast=False)
    whole = run(Config.from_flat(**kw), log=False)

    def stop(runner, rec) -> None:
        if runner.steps_done == 200:
            raise KeyboardInterrupt

    with pytest.raises(RunInterrupted) as info:
        run(Config.from_flat(**kw, logdir=str(tmp_path), run_name="r"), on_interval=stop)
    resumed = run(Config.from_flat(**kw, logdir=str(tmp_path), resume=str(info.value.checkpoint)))
    assert torch.equal(resumed.curve, whole.curve)
    assert torch.equal(resumed.sweep.final, whole.sweep.final)


def test_a_wide_grids_figure_draws_a_few_lines_per_panel_the_best_among_them(tmp_path) -> None:
    from torchsga.experiment.sweep import MAX_LINES, SweepTable, plot_sensitivity, sweep_settings

    settings = sweep_settings(Config.from_flat(sweep="lr=lin:0.1:1:30 gamma=lin:0:0.9:30"))
    final = torch.arange(len(settings), dtype=torch.float64).flip(0)  # the best: lr=0.1 gamma=0
    final[len(settings) // 2 + 7] = 1e9  # now the best is in the middle of the grid
    table = SweepTable(settings, 2, final, final * 0, final, final * 0, final, final * 0)
    fig = plot_sensitivity(table, tmp_path / "s.png")
    best = settings[table.best]
    for ax, other in zip(fig.axes, ("sga.gamma", "sga.lr")):
        labels = [line.get_label() for line in ax.get_lines()]
        assert 2 <= len(labels) <= MAX_LINES and f"{other}={best[other]:g}" in labels, labels
