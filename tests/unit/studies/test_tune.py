"""The Optuna tuner (torchsga.studies.tune): search specs, seeds per trial, pruning, a study that
resumes from its SQLite storage, and best.toml."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

from torchsga.experiment import Config, run
from torchsga.experiment.callbacks import Callback
from torchsga.experiment.config import ConfigError
from torchsga.studies.tune import parse_search, tune
from torchsga.studies.tune import study as tune_study
from torchsga.studies.tune.study import ReportToTrial, batched, trial_configs

optuna = pytest.importorskip("optuna")
pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

#: a tiny crawler run: 200 steps per trial, records every 50
CRAWLER = dict(steps=200, curve_bin=20, summary_window=100, log_interval=50, progress=False)


def _states(study) -> dict[str, int]:
    names = [t.state.name for t in study.get_trials(deepcopy=False)]
    return {n: names.count(n) for n in set(names)}


# ---- search specs ---------------------------------------------------------------------------------
def test_specs_read_ranges_log_ranges_integers_and_choices() -> None:
    lr, gamma, envs, hidden = parse_search(["lr=log:0.01:1.0", "sga.gamma=0.8:0.99", "shared.num_envs=4:32",
                                            "policy.hidden_sizes=choice:32|64,64"])
    assert (lr.name, lr.kind, lr.low, lr.high, lr.log) == ("sga.lr", "float", 0.01, 1.0, True)  # short names -> dotted
    assert (gamma.kind, gamma.log) == ("float", False)
    assert (envs.kind, envs.low, envs.high) == ("int", 4, 32)  # an integer setting draws integers
    assert hidden.choices == ("32", "64,64")  # '|' separates values that hold commas
    assert parse_search(["crawler.observation=choice:2,4,continuous"])[0].choices == (2, 4, "continuous")


@pytest.mark.parametrize("spec, match", [
    ("sga.lr", r"'sga.lr' \(expected NAME=LOW:HIGH"),
    ("sga.nope=0:1", r"'sga.nope=0:1' \(sga.nope is not a setting"),
    ("seed=0:10", r"run.seed is not searched: the seeds of a trial are --seeds"),
    ("log.report=choice:return,length", "log.report is not searched"),
    ("sga.lr=1:0.1", r"expected finite LOW < HIGH, got 1.0 and 0.1"),
    ("sga.lr=log:0:1", r"a log range needs LOW > 0"),
    ("sga.lr=a:b", r"expected two numbers for sga.lr"),
    ("sga.gamma=0.5:1.5", r"'sga.gamma=0.5:1.5' \(Invalid gamma value: 1.5 \(expected"),  # the setting's own check
    ("shared.num_envs=2.5:8", r"expected two integers for shared.num_envs"),
    ("shared.optimizer=0:1", r"shared.optimizer takes str, not a number: use choice"),
    ("shared.optimizer=choice:adam,lbfgs", r"Invalid optimizer value: 'lbfgs' \(expected one of"),
    ("policy.hidden_sizes=choice:32,32", "a choice repeats"),
    ("sga.lr=choice:0.1,", "no empty value"),
])
def test_a_bad_spec_is_refused_naming_it(spec: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_search([spec])


def test_a_setting_searched_twice_or_that_does_not_apply_is_refused(tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"'gamma=0.1:0.2' \(sga.gamma is searched twice \(also by 'sga.gamma="):
        parse_search(["sga.gamma=0.8:0.9", "gamma=0.1:0.2"])
    with pytest.raises(ConfigError, match=r"'shared.num_envs=2:8' \(Invalid num_envs value: 2 \(a shared-policy "
                       "setting; it has no effect in trials mode"):
        tune(Config.from_flat(**CRAWLER), ["shared.num_envs=2:8"], out=tmp_path, log=False)


def test_without_optuna_the_error_names_the_extra(monkeypatch, tmp_path) -> None:
    monkeypatch.setitem(sys.modules, "optuna", None)
    with pytest.raises(ModuleNotFoundError, match=r'pip install "torchsga\[tune\]"'):
        tune(Config.from_flat(**CRAWLER), ["lr=0.1:1"], out=tmp_path)


# ---- seeds --------------------------------------------------------------------------------------------
def test_trials_mode_runs_a_trials_seeds_as_one_batch_equal_to_one_run_per_seed(monkeypatch, tmp_path) -> None:
    base = Config.from_flat(**CRAWLER)
    assert batched(base, parse_search(["lr=0.1:1", "gamma=0.8:0.99"]))
    assert not batched(base, parse_search(["sga.init_scale=0.1:1"]))  # not taken per agent: one run per seed
    calls = []
    monkeypatch.setattr(tune_study, "run", lambda cfg, **kw: calls.append(cfg) or run(cfg, **kw))
    result = tune(base, ["lr=0.1:1"], trials=2, seeds=3, sampler="random", pruner="none", out=tmp_path, log=False,
                  storage=optuna.storages.InMemoryStorage(), echo=lambda _: None)
    assert [(c.run.trials, c.run.first_trial) for c in calls] == [(3, 0), (3, 0)]  # one run of K = 3 per trial
    one = result.study.trials[0]
    assert len(one.user_attrs["figures"]) == 3 and one.value == pytest.approx(sum(one.user_attrs["figures"]) / 3)
    # the batch's trial k is seed k of one run per seed (trials=1, first_trial=k): the same numbers
    per_seed = trial_configs(base, one.params, 3, 0, None, batch=False)
    assert [(c.run.trials, c.run.first_trial, i) for c, i in per_seed] == [(1, 0, 0), (1, 1, 1), (1, 2, 2)]
    figures = [float(run(c, log=False).final_per_trial[0]) for c, _ in per_seed]
    assert figures == one.user_attrs["figures"]


def test_shared_mode_runs_one_run_per_seed_named_by_trial_and_seed(tmp_path) -> None:
    base = Config.for_env("CartPole-v1", steps=200, num_envs=2, log_interval=100, progress=False)
    result = tune(base, ["policy.hidden_sizes=choice:8|16", "sga.lr=log:0.005:0.05"], trials=2, seeds=2,
                  sampler="random", pruner="none", storage=optuna.storages.InMemoryStorage(), out=tmp_path,
                  log=False, echo=lambda _: None)
    assert _states(result.study) == {"COMPLETE": 2}
    t = result.study.trials[1]
    runs = trial_configs(base, t.params, 2, t.number, Path("out/runs"), batch=False)
    assert [(c.run.seed, c.log.run_name, c.log.logdir, i) for c, i in runs] == [
        (1, "trial0001__seed0", "out/runs", 0), (2, "trial0001__seed1", "out/runs", 1)]
    seeds = [run(c, log=False).final_mean for c, _ in runs]  # seeds run.seed + i
    assert t.user_attrs["figures"] == seeds and t.value == pytest.approx(sum(seeds) / 2)


# ---- pruning -------------------------------------------------------------------------------------------
class _Trial:
    """An Optuna trial's reporting side: should_prune from the second report on."""

    def __init__(self) -> None:
        self.reports: list[tuple[float, int]] = []

    def report(self, value: float, step: int) -> None:
        self.reports.append((value, step))

    def should_prune(self) -> bool:
        return len(self.reports) >= 2


def test_the_pruning_callback_reports_the_interval_figure_and_stops_the_run() -> None:
    trial = _Trial()
    reporter = ReportToTrial(trial, offset=1_000)
    result = run(Config.from_flat(**CRAWLER), log=False, callbacks=[reporter])
    assert result.stopped_by == "ReportToTrial" and result.runner.steps_done == 100  # stopped at the 2nd record
    assert [s for _, s in trial.reports] == [1_050, 1_100] and reporter.pruned_at == 1_100
    assert trial.reports[1][0] == result.history[-1]["charts/mean_reward"]  # the record's figure


def test_a_pruned_trial_is_stored_pruned_with_its_intermediate_values(tmp_path) -> None:
    result = tune(Config.from_flat(**CRAWLER), ["lr=0.1:1"], trials=2, pruner=optuna.pruners.ThresholdPruner(lower=9.0),
                  storage=optuna.storages.InMemoryStorage(), out=tmp_path, log=False, echo=lambda _: None)
    assert _states(result.study) == {"PRUNED": 2}
    assert all(list(t.intermediate_values) == [50] for t in result.study.trials)


# ---- a persistent study ---------------------------------------------------------------------------------
class _Interrupt(Callback):
    """Raises KeyboardInterrupt (as Ctrl-C would) when run number ``at`` starts."""

    def __init__(self, at: int) -> None:
        self.at, self.runs = at, 0

    def on_training_start(self, runner) -> None:
        self.runs += 1
        if self.runs == self.at:
            raise KeyboardInterrupt


@pytest.mark.slow  # SQLite: creating a study's tables takes about 1 s, and each trial commits several times
def test_an_interrupted_study_resumes_from_its_sqlite_storage_losing_and_repeating_no_trial(tmp_path) -> None:
    base = Config.from_flat(**CRAWLER)
    storage = f"sqlite:///{tmp_path / 'tune.db'}"
    kw = dict(trials=4, seeds=2, sampler="tpe", pruner="median", storage=storage, study_name="s", out=tmp_path,
              echo=lambda _: None)
    with pytest.raises(KeyboardInterrupt):
        tune(base, ["lr=log:0.1:1"], callbacks=[_Interrupt(3)], **kw)  # two trials finish, the third is interrupted
    study = optuna.load_study(study_name="s", storage=storage)
    assert _states(study) == {"COMPLETE": 2, "FAIL": 1}
    result = tune(base, ["lr=log:0.1:1"], **kw)
    assert result.ran == 2  # only the rest
    trials = result.study.get_trials(deepcopy=False)
    assert [t.number for t in trials] == [0, 1, 2, 3, 4]
    assert sum(t.state.name in ("COMPLETE", "PRUNED") for t in trials) == 4 and trials[2].state.name == "FAIL"
    folders = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert folders == [f"trial{n:04d}__seeds0-1" for n in range(5)]  # one folder per trial, none reused


# ---- best.toml ---------------------------------------------------------------------------------------------
def test_best_toml_is_the_base_config_with_the_best_trials_settings_and_runs_with_config(tmp_path) -> None:
    from torchsga.cli import parse_config

    base = Config.from_flat(**CRAWLER, observation=2, trials=7)
    kw = dict(trials=3, seeds=2, sampler="random", pruner="none", storage=optuna.storages.InMemoryStorage(),
              out=tmp_path, log=False, echo=lambda _: None)
    result = tune(base, ["lr=log:0.1:1", "gamma=0.5:0.99"], **kw)
    assert tune(base, ["lr=log:0.1:1", "gamma=0.5:0.99"], **kw).ran == 0  # done: a second call runs nothing
    with pytest.raises(ConfigError, match=r"'tune' \(the study in the InMemoryStorage was made with other search"):
        tune(base, ["lr=log:0.1:2", "gamma=0.5:0.99"], **kw)
    best = result.study.best_trial
    path = result.files["best_toml"]
    assert path == tmp_path / "best.toml" and math.isfinite(best.value)
    config, _ = parse_config(["--config", str(path)])
    assert config == base.replace(**best.params)  # the best trial's lr and gamma, and the base's other settings
    assert run(config, log=False).runner.n == 7


def test_train_py_runs_a_study_and_its_best_toml(tmp_path, capsys) -> None:
    from torchsga.cli import main

    out = tmp_path / "study"
    argv = ["--experiment", "tune", "--out", str(out), "--steps", "200", "--curve-bin", "20", "--summary-window",
            "100", "--no-progress", "--search", "lr=log:0.1:1", "--tune-trials", "2", "--seeds", "2",
            "--sampler", "random"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "study tune: 2 trials (2 complete; 2 run by this process): best trial" in text
    assert (out / "study.db").is_file() and (out / "trials.csv").read_text().count("\n") == 3
    assert main(["--config", str(out / "best.toml"), "--logdir", str(tmp_path / "runs")]) == 0
    assert "sga on the crawler, cells16, 100 trials x 200 steps" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([*argv, "--trials", "5"])
    assert "--trials does not apply to --experiment tune: --seeds N sets the trials" in capsys.readouterr().err


def test_same_seed_same_study(tmp_path) -> None:
    """A study is reproducible: the same command on a fresh storage draws the same settings and figures."""
    kw = dict(trials=2, seeds=2, sampler="tpe", pruner="none", log=False, echo=lambda _: None, out=tmp_path)
    a, b = (tune(Config.from_flat(**CRAWLER), ["lr=log:0.1:1"], storage=optuna.storages.InMemoryStorage(),
                 **kw).study.trials for _ in range(2))
    assert [(t.params, t.value) for t in a] == [(t.params, t.value) for t in b]
    assert torch.tensor([t.params["sga.lr"] for t in a]).unique().numel() == 2
    # each trial's draws are seeded by its number: a study resumed (2, then 4 trials) draws what a fresh one does
    kw.update(sampler="random", seeds=1)
    fresh = tune(Config.from_flat(**CRAWLER), ["lr=log:0.1:1"], storage=optuna.storages.InMemoryStorage(),
                 **{**kw, "trials": 4}).study.trials
    storage = optuna.storages.InMemoryStorage()
    tune(Config.from_flat(**CRAWLER), ["lr=log:0.1:1"], storage=storage, **kw)
    resumed = tune(Config.from_flat(**CRAWLER), ["lr=log:0.1:1"], storage=storage, **{**kw, "trials": 4}).study.trials
    assert [t.params for t in resumed] == [t.params for t in fresh]


def test_a_parameter_name_in_the_storage_that_was_not_searched_is_refused_naming_it(tmp_path) -> None:
    base = Config.from_flat(**CRAWLER)
    storage = optuna.storages.InMemoryStorage()
    kw = dict(trials=1, seeds=1, sampler="random", pruner="none", storage=storage, out=tmp_path, log=False,
              echo=lambda _: None)
    first = tune(base, ["lr=log:0.1:1"], **kw)
    (name,) = first.study.best_trial.params
    # the storage is a database anyone may have written: a best trial with a name that was not searched
    first.study.add_trial(optuna.trial.create_trial(
        params={"no.such_setting": 0.5}, distributions={"no.such_setting": optuna.distributions.FloatDistribution(0, 1)},
        value=first.study.best_value + 1e6))
    with pytest.raises(ConfigError, match=rf"'no\.such_setting' \(expected one of the searched settings: "
                                          rf"{name}\)"):
        tune(base, ["lr=log:0.1:1"], **kw)
    assert not (tmp_path / "best.toml").exists() or "no.such_setting" not in (tmp_path / "best.toml").read_text()
