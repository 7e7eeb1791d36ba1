"""Sweeps in shared mode: one run per setting (torchsga.experiment.runner.run_sweep, train.py --sweep)."""

from __future__ import annotations

import csv

import pytest
import torch

from torchsga.experiment import Config, run
from torchsga.experiment.config import ConfigError
from torchsga.experiment.runner import run_sweep
from torchsga.experiment.sweep import SweepResult

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

#: CartPole in shared mode (its preset), tiny: 2 envs x 100 vector steps
TINY = dict(steps=200, num_envs=2, log_interval=100, progress=False)


def test_each_setting_gives_what_a_run_of_it_alone_gives_in_its_own_folder(tmp_path) -> None:
    config = Config.for_env("CartPole-v1", sweep="sga.lr=0.005,0.05", logdir=str(tmp_path), run_name="grid", **TINY)
    result = run_sweep(config)
    assert isinstance(result, SweepResult) and result.settings == [{"sga.lr": 0.005}, {"sga.lr": 0.05}]
    assert result.run_dir == tmp_path / "grid"
    assert [r.run_dir for r in result.results] == [tmp_path / "grid" / "sga.lr=0.005", tmp_path / "grid" / "sga.lr=0.05"]
    for setting, r in zip(result.settings, result.results):
        alone = run(config.replace(sweep="", **setting), log=False)  # the same seed: the same run
        assert r.config.sga.lr == setting["sga.lr"]
        assert r.final_mean == alone.final_mean and torch.equal(r.curve, alone.curve)
    with open(result.files["sweep_csv"], newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(row["sga.lr"], float(row["final_mean"]), row["run_dir"]) for row in rows] == [
        ("0.005", pytest.approx(result.final[0], rel=1e-5), "sga.lr=0.005"),
        ("0.05", pytest.approx(result.final[1], rel=1e-5), "sga.lr=0.05")]
    lines = result.summary().splitlines()
    assert lines[0] == "| sga.lr | final | 95% CI | env steps | run folder |" and len(lines) == 5
    assert lines[2 + result.best].split(" | ")[1].endswith(" *")  # the best setting is marked
    assert "2 settings, one run each (mean episode length of the last 100 episodes): best sga.lr=" in lines[-1]


def test_run_refuses_a_shared_sweep_naming_run_sweep_and_train_py_runs_it(tmp_path, capsys) -> None:
    from torchsga.cli import main

    with pytest.raises(ConfigError, match=r"shared-mode sweep is one run per setting: call "
                       r"torchsga\.experiment\.runner\.run_sweep\(config\)"):
        run(Config.for_env("CartPole-v1", sweep="lr=0.01,0.02", **TINY), log=False)
    assert main(["--env", "CartPole-v1", "--sweep", "lr=0.01,0.02", "--steps", "200", "--num-envs", "2",
                 "--no-progress", "--logdir", str(tmp_path), "--run-name", "g"]) == 0
    out = capsys.readouterr().out
    assert "| 0.01 |" in out and "| 0.02 |" in out and "sga sweep on CartPole-v1 in shared mode, 2 settings" in out
    assert sorted(p.name for p in (tmp_path / "g").iterdir()) == ["sga.lr=0.01", "sga.lr=0.02", "sweep.csv"]


def test_settings_that_agree_to_six_digits_get_folders_of_their_own_and_exact_csv_values(tmp_path) -> None:
    from torchsga.experiment.sweep import setting_folders

    config = Config.for_env("CartPole-v1", sweep="sga.lr=0.1234561,0.1234562", logdir=str(tmp_path), run_name="g",
                            **TINY)
    result = run_sweep(config)
    assert [r.run_dir.name for r in result.results] == ["sga.lr=0.1234561", "sga.lr=0.1234562"]
    with open(result.files["sweep_csv"], newline="") as fh:
        assert [float(row["sga.lr"]) for row in csv.DictReader(fh)] == [0.1234561, 0.1234562]  # read back exact
    with pytest.raises(ConfigError, match=r"two settings would share the run folder 'sga\.lr=0\.5'"):
        setting_folders([{"sga.lr": 0.5}, {"sga.lr": 0.5}])


def test_a_shared_mode_sweep_takes_any_number_setting_of_the_learners_sections() -> None:
    from torchsga.experiment.sweep import sweep_settings

    config = Config.for_env("CartPole-v1", learner="stream_ac", sweep="stream_ac.lambda_=0.5,0.8", **TINY)
    assert config.mode == "shared" and sweep_settings(config) == [{"stream_ac.lambda_": 0.5},
                                                                  {"stream_ac.lambda_": 0.8}]
    with pytest.raises(ConfigError, match=r"Invalid sweep setting stream_ac\.lambda_=1\.5"):  # still checked
        Config.for_env("CartPole-v1", learner="stream_ac", sweep="stream_ac.lambda_=0.5,1.5", **TINY)
    with pytest.raises(ConfigError, match=r"log\.log_interval is not a number setting of learner stream_ac's"):
        Config.for_env("CartPole-v1", learner="stream_ac", sweep="log.log_interval=10,20", **TINY)
    with pytest.raises(ConfigError, match=r"sga\.init_scale is not swept per agent for learner sga"):  # trials mode
        Config.from_flat(env="aliased-cycle", sweep="sga.init_scale=0.01,0.02")
