"""train.py and the experiment runner: CLI runs, files, TensorBoard events, resume, bad input."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchsga.experiment import CheckpointError, Config, ConfigError, RunInterrupted, load_checkpoint, run
from torchsga.cli import main

ROOT = Path(__file__).resolve().parents[2]
FAST = ["--trials", "6", "--steps", "300", "--no-progress", "--log-interval", "50", "--curve-bin", "50",
        "--summary-window", "100", "--hist-interval", "150"]


def _only_run_dir(logdir: Path) -> Path:
    (run_dir,) = list(logdir.iterdir())
    return run_dir


@pytest.mark.parametrize("learner, observation", [
    ("sga", "4"), ("sga", "continuous"), ("q", "2"), ("q", "continuous"), ("jsj", "3"),
])
def test_cli_smoke_run_writes_files_and_a_true_summary(tmp_path, capsys, learner, observation):
    code = main(["--learner", learner, "--observation", observation, "--logdir", str(tmp_path), *FAST])
    assert code == 0
    out = capsys.readouterr().out.strip().splitlines()[-1]
    run_dir = _only_run_dir(tmp_path)
    cells = "continuous" if observation == "continuous" else f"cells{int(observation) ** 2}"
    assert re.fullmatch(rf"crawler__{learner}__{cells}__trials__seed1__\d+", run_dir.name)
    names = {p.name for p in run_dir.iterdir()}
    assert {"checkpoint.pt", "learning_curve.png", "curve.csv"} <= names
    assert any(n.startswith("events.out.tfevents") for n in names)
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    assert ckpt["step"] == 300
    # the summary's figure is the mean over trials of the last 100 steps (two 50-step bins)
    bins = ckpt["curve"]["bins"]
    assert bins.shape == (6, 6)
    final = bins[-2:].mean(0)
    m = re.search(r"final mean reward per step (-?[0-9.]+) \+- ([0-9.]+)", out)
    assert m, out
    assert float(m.group(1)) == pytest.approx(float(final.mean()), abs=5e-4)
    assert float(m.group(2)) == pytest.approx(2.5706 * float(final.std()) / 6**0.5, abs=5e-4)  # t(5) = 2.5706
    assert str(run_dir) in out and "300 steps" in out
    lines = (run_dir / "curve.csv").read_text().splitlines()
    assert lines[0] == "step,mean_reward,ci95_low,ci95_high" and len(lines) == 7
    assert float(lines[-1].split(",")[1]) == pytest.approx(float(bins[-1].mean()), rel=1e-5)


def test_train_script_entry_point_runs(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--logdir", str(tmp_path), "--steps", "200", "--trials", "4",
         "--no-progress"], capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert "final mean reward per step" in proc.stdout
    assert (_only_run_dir(tmp_path) / "checkpoint.pt").is_file()


def test_help_lists_every_option(capsys):
    """train.py's --help is torchsga.cli.main's (train.py is the glue test_train_script_entry_point_runs
    runs as a script): read in this process, with no start of its own."""
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for flag in ["--learner", "--observation", "--trials", "--steps", "--seed", "--lr", "--gamma", "--baseline",
                 "--q-alpha", "--q-temp-numerator", "--jsj-gamma", "--noise-std", "--substeps", "--device",
                 "--logdir", "--log-interval", "--checkpoint-interval", "--resume", "--config", "--experiment"]:
        assert flag in out, flag


def test_event_file_scalars_match_the_runners_numbers(tmp_path, monkeypatch):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torchsga.experiment import loop as loop_module

    # the fused path's state figures every 1,000 agent-steps: every 200 steps of these 5 trials
    monkeypatch.setattr(loop_module, "STATE_AGENT_STEPS", 1_000)
    cfg = Config.from_flat(trials=5, steps=400, log_interval=100, curve_bin=100, summary_window=100, hist_interval=200,
                 logdir=str(tmp_path), run_name="tb", progress=False)
    result = run(cfg)
    assert result.runner.path == "fused"
    acc = EventAccumulator(str(tmp_path / "tb"), size_guidance={"scalars": 0, "histograms": 0, "images": 0, "tensors": 0})
    acc.Reload()
    tags = acc.Tags()
    every = {"charts/mean_reward", "charts/mean_reward_ci95", "charts/steps_per_second"}
    state = {"charts/body_x_mean", "policy/entropy", "policy/weight_norm", "policy/trace_norm"}
    assert every | state | {"final/mean_reward"} <= set(tags["scalars"])
    assert len(result.history) == 4
    records = {rec["step"]: rec for rec in result.history}
    assert [set(records[s]) & state for s in (100, 300)] == [set(), set()]  # no state figures between
    for tag in every | state:
        events = acc.Scalars(tag)
        assert [e.step for e in events] == ([100, 200, 300, 400] if tag in every else [200, 400])
        for e in events:
            assert e.value == pytest.approx(records[e.step][tag], rel=1e-6, abs=1e-7)
    # the logged reward is the mean over trials of the last interval: the curve's bins here
    assert [e.value for e in acc.Scalars("charts/mean_reward")] == pytest.approx(result.curve.mean(1).tolist(), rel=1e-6)
    assert acc.Scalars("final/mean_reward")[0].value == pytest.approx(result.final_mean, rel=1e-6)
    # body position: the env's own mean at the end
    assert acc.Scalars("charts/body_x_mean")[-1].value == pytest.approx(float(result.runner.env.body_x.double().mean()), rel=1e-6)
    assert {"weights/linear.weight"} <= set(tags["histograms"])
    assert "charts/learning_curve" in tags["images"]
    assert "config/text_summary" in tags["tensors"]
    assert any(t.startswith("_hparams_") for t in tags["tensors"]) or "_hparams_/experiment" in str(acc.summary_metadata)


@pytest.mark.parametrize("fast", [True, False], ids=["fused", "general"])
@pytest.mark.parametrize("learner, observation", [("sga", 3), ("q", 3), ("jsj", 3), ("sga", "continuous"),
                                                  ("q", "continuous")])
def test_resume_is_bit_identical_to_the_uninterrupted_run(tmp_path, learner, observation, fast):
    common = dict(learner=learner, observation=observation, trials=4, steps=400, log_interval=100, curve_bin=100,
                  summary_window=100, progress=False, hist_interval=0, fast=fast)
    full = run(Config.from_flat(**common, logdir=str(tmp_path / "full"), run_name="a"))
    assert full.runner.path == ("fused" if fast else "general")

    def stop_at_200(runner, rec):  # two records before the cut, two after it
        if runner.step == 200:
            raise KeyboardInterrupt

    with pytest.raises(RunInterrupted) as info:
        run(Config.from_flat(**common, logdir=str(tmp_path / "part"), run_name="b"), on_interval=stop_at_200)
    assert info.value.step == 200 and info.value.checkpoint.is_file()
    resumed = run(Config.from_flat(**common, logdir=str(tmp_path / "part"), resume=str(info.value.checkpoint)))
    assert resumed.run_dir == (tmp_path / "part" / "b").resolve()
    assert torch.equal(full.curve, resumed.curve)
    params_full, params_resumed = full.runner.learner.parameters_per_trial(), resumed.runner.learner.parameters_per_trial()
    assert params_full.keys() == params_resumed.keys()
    for k, a in params_full.items():
        assert torch.equal(a, params_resumed[k]), k
    assert torch.equal(full.runner.env.body_x, resumed.runner.env.body_x)
    assert full.final_mean == resumed.final_mean
    assert [h["charts/mean_reward"] for h in full.history] == [h["charts/mean_reward"] for h in resumed.history]


def test_ctrl_c_saves_a_checkpoint_and_exits_cleanly(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), "--logdir", str(tmp_path), "--run-name", "sigint",
         "--steps", "1000000", "--trials", "4", "--no-progress", "--log-interval", "10"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )
    events = tmp_path / "sigint"
    deadline = time.time() + 60
    while time.time() < deadline and not any(events.glob("events.out.tfevents*")):
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "checkpoint saved to" in err and "--resume" in err
    ckpt = load_checkpoint(events / "checkpoint.pt")
    assert 0 < ckpt["step"] < 1_000_000
    assert not list(events.glob(".*.tmp"))  # the atomic write left no temporary file


def _bad(tmp_path, args, pattern, capsys):
    logdir = tmp_path / "logs"
    with pytest.raises(SystemExit) as info:
        code = main([*args, "--logdir", str(logdir), "--no-progress"])
        raise SystemExit(code)
    assert info.value.code != 0
    err = capsys.readouterr().err
    assert re.search(pattern, err), err
    assert not logdir.exists() or not any(logdir.iterdir()), "no partial files"


@pytest.mark.parametrize("args, pattern", [
    (["--bogus-flag"], r"unrecognized arguments: --bogus-flag"),
    (["--trials", "many"], r"argument --trials: invalid int value: 'many'"),
    (["--learner", "ppo"], r"argument --learner: invalid choice: 'ppo'"),
    (["--observation", "grid"], r"Invalid observation value: 'grid'"),
    (["--gamma", "1.5"], r"Invalid gamma value: 1\.5 \(expected a number in \[0, 1\)\)"),
    (["--learner", "jsj", "--observation", "continuous"], r"'jsj' needs grid-cell observations"),
    (["--steps", "0"], r"Invalid steps value: 0"),
    (["--summary-window", "150"], r"Invalid summary_window value: 150 \(expected a multiple of curve_bin=100\)"),
    (["--device", "gpu"], r"Invalid device value: 'gpu' \(expected cpu, cuda, cuda:N or auto\)"),
    (["--device", "cuda:x"], r"Invalid device value: 'cuda:x' \(expected cpu, cuda, cuda:N or auto\)"),
    pytest.param(["--device", "cuda"], r"Invalid device value: 'cuda' \(CUDA is not available on this machine",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")),
    pytest.param(["--device", "cuda:99"], r"Invalid device value: 'cuda:99' \(expected cuda:0 to cuda:\d+, cpu or auto\)",
                 marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")),
])
def test_bad_flags_give_clear_errors_and_no_files(tmp_path, capsys, args, pattern):
    _bad(tmp_path, args, pattern, capsys)


def test_config_file_sets_values_and_flags_override(tmp_path, capsys):
    cfg = tmp_path / "run.toml"
    cfg.write_text('[run]\nlearner = "q"\ntrials = 3\nsteps = 200\n[crawler]\nobservation = 2\n[q]\nalpha = 0.2\n'
                   '[log]\nrun_name = "from_toml"\n')
    code = main(["--config", str(cfg), "--steps", "100", "--logdir", str(tmp_path / "logs"), "--no-progress",
                 "--summary-window", "100"])
    assert code == 0
    ckpt = load_checkpoint(tmp_path / "logs" / "from_toml" / "checkpoint.pt")
    assert ckpt["config"]["run"]["learner"] == "q" and ckpt["config"]["q"]["alpha"] == 0.2 and ckpt["step"] == 100
    assert "cells4" in capsys.readouterr().out


@pytest.mark.parametrize("text, pattern", [
    ('[sga]\nlearning_rate = 0.3\n', r"Unknown key 'learning_rate' in table \[sga\] of config file"),
    ('[learner]\nlr = 0.3\n', r"Unknown table \[learner\] in config file"),
    ('lr = 0.3\n', r"Unknown table \[lr\] in config file .*settings go in tables such as \[run\] or \[sga\]"),
    ('[run]\ntrials = "ten"\n', r"Invalid trials value: 'ten' of type str in config file .* \(expected int\)"),
    ('[sga]\nlr = true\n', r"Invalid lr value: True of type bool in config file .* \(expected float\)"),
    ('[run]\nsteps = [1, 2]\n', r"Invalid steps value: \[1, 2\]"),
    ('[shared]\nnum_envs = 4\n', r"Invalid num_envs value: 4 \(a shared-policy setting; it has no effect in trials mode"),
    ('[q]\nalpha = 0.1\n', r"Invalid q_alpha value: 0\.1 \(a q setting; it has no effect with learner='sga'"),
    ('this is not toml', r"is not valid TOML"),
])
def test_bad_config_files(tmp_path, capsys, text, pattern):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    _bad(tmp_path, ["--config", str(cfg)], pattern, capsys)


def test_resume_from_a_different_configuration_is_refused(tmp_path, capsys):
    assert main(["--logdir", str(tmp_path / "a"), "--run-name", "r", *FAST]) == 0
    ckpt = tmp_path / "a" / "r" / "checkpoint.pt"
    before = sorted(p.name for p in (tmp_path / "a" / "r").iterdir())
    code = main(["--resume", str(ckpt), *FAST, "--lr", "0.2", "--logdir", str(tmp_path / "a")])
    assert code == 2
    err = capsys.readouterr().err
    assert re.search(r"was written by a different configuration \(lr: checkpoint 0\.4 vs now 0\.2\)", err), err
    assert sorted(p.name for p in (tmp_path / "a" / "r").iterdir()) == before


def test_resume_refuses_a_logdir_or_run_name_it_would_not_use(tmp_path, capsys):
    assert main(["--logdir", str(tmp_path / "a"), "--run-name", "r", *FAST]) == 0
    ckpt = str(tmp_path / "a" / "r" / "checkpoint.pt")
    for extra in (["--logdir", str(tmp_path / "elsewhere")], ["--run-name", "other"]):
        with pytest.raises(SystemExit) as info:
            main(["--resume", ckpt, "--steps", "400", "--no-progress", *extra])
        assert info.value.code == 2
        assert re.search(r"continues the run in its own folder .*/a/r; --(logdir|run-name) .* would not be used",
                         capsys.readouterr().err)
    assert not (tmp_path / "elsewhere").exists()
    assert main(["--resume", ckpt, "--steps", "400", "--no-progress", "--run-name", "r"]) == 0  # the same folder


def test_corrupt_and_foreign_checkpoints_get_clear_errors(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match=r"is corrupt or not a torchsga checkpoint"):
        load_checkpoint(bad)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    with pytest.raises(CheckpointError, match=r"is not a torchsga run checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match=r"Checkpoint not found"):
        load_checkpoint(tmp_path / "missing.pt")
    # a truncated real checkpoint
    assert run(Config.from_flat(trials=2, steps=100, logdir=str(tmp_path), run_name="t", progress=False, summary_window=100)).files
    real = (tmp_path / "t" / "checkpoint.pt").read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(real[: len(real) // 2])
    with pytest.raises(CheckpointError, match=r"is corrupt"):
        load_checkpoint(cut)


def test_same_seed_same_numbers_other_seed_other_numbers():
    a = run(Config.from_flat(trials=3, steps=200, seed=5, progress=False, summary_window=100), log=False)
    b = run(Config.from_flat(trials=3, steps=200, seed=5, progress=False, summary_window=100), log=False)
    c = run(Config.from_flat(trials=3, steps=200, seed=6, progress=False, summary_window=100), log=False)
    assert torch.equal(a.curve, b.curve) and not torch.equal(a.curve, c.curve)


def test_a_failed_checkpoint_write_leaves_no_files(tmp_path):
    from torchsga.experiment.checkpoint import save_checkpoint

    target = tmp_path / "checkpoint.pt"
    save_checkpoint(target, {"step": 1})
    before = target.read_bytes()

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("cannot pickle this")

    with pytest.raises(RuntimeError, match="cannot pickle this"):
        save_checkpoint(target, {"step": 2, "bad": Unpicklable()})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]  # no .checkpoint.pt.tmp
    assert target.read_bytes() == before and load_checkpoint(target)["step"] == 1


@pytest.mark.parametrize("value, ok", [(1.0, True), (0.0, True), (1.01, False), (-0.1, False)])
def test_jsj_gamma_range_is_the_learners(value, ok):
    def make():
        return Config.from_flat(learner="jsj", jsj_gamma=value, steps=100, summary_window=100)

    if ok:
        from torchsga.learners import JSJLearner

        make().validate()
        JSJLearner(4, 2, gamma_t=value)
    else:
        with pytest.raises(ConfigError, match=rf"Invalid jsj_gamma value: {value!r} \(expected a number in \[0, 1\]\)"):
            make()


def test_many_intervals_per_kernel_call_log_what_one_call_per_interval_logs(tmp_path, monkeypatch):
    """The fused path runs many logging intervals per kernel call; a callback makes the loop stop at
    every interval instead. Both give the same records (bit for bit, but the wall-clock rates), the
    same curves and the same weights; the state figures every STATE_AGENT_STEPS agent-steps."""
    from torchsga.experiment import loop as loop_module

    monkeypatch.setattr(loop_module, "STATE_AGENT_STEPS", 2_000)  # 4 trials: every 500 steps
    cfg = Config.from_flat(trials=4, steps=1_250, log_interval=50, curve_bin=50, summary_window=100, hist_interval=0,
                           progress=False)
    seen = []
    batched = run(cfg, log=False)
    stepwise = run(cfg, log=False, on_interval=lambda r, rec: seen.append(r.steps_done))
    assert batched.runner.path == "fused" and seen == list(range(50, 1_251, 50))
    assert loop_module.state_interval(batched.runner, 50) == 500

    def learned(result):
        return [{k: v for k, v in rec.items() if not k.endswith("per_second")} for rec in result.history]

    assert learned(batched) == learned(stepwise)
    assert [r["step"] for r in batched.history if "policy/entropy" in r] == [500, 1_000, 1_250]
    assert all("charts/mean_reward" in r and "charts/steps_per_second" in r for r in batched.history)
    assert torch.equal(batched.curve, stepwise.curve)
    assert torch.equal(batched.runner.learner.policy.weight, stepwise.runner.learner.policy.weight)
    # each record's reward is the mean over trials of its interval's own mean: the curve's bin here
    assert [r["charts/mean_reward"] for r in batched.history] == [float(b.mean()) for b in batched.curve]


def test_run_sets_its_threads_and_restores_the_callers(monkeypatch):
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        inside = []
        spy = lambda r, rec: inside.append(torch.get_num_threads())  # noqa: E731
        run(Config.from_flat(trials=3, steps=100, log_interval=50, progress=False, threads=1), log=False, on_interval=spy)
        assert torch.get_num_threads() == 2
        gym = pytest.importorskip("gymnasium")  # noqa: F841
        run(Config.for_env("CartPole-v1", steps=64, num_envs=4, log_interval=32, progress=False), log=False,
            on_interval=spy)  # shared mode's default: one thread
        assert inside == [1, 1, 1, 1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
