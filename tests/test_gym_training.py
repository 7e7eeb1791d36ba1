"""Gymnasium training: autoreset modes, episode bookkeeping, train.py --env."""

import re

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from torchsga.experiment import Config, load_checkpoint
from torchsga.experiment.gym_runner import GymRunner, first_step_reaching


class Scripted(gym.Env):
    """Episodes of a fixed length; the reward of step k (1-based) is k; the observation is k."""

    def __init__(self, length):
        self.length = length
        self.observation_space = gym.spaces.Box(0.0, 100.0, (1,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.k = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.k += 1
        return np.array([self.k], np.float32), float(self.k), self.k == self.length, False, {}


def _runner(mode, lengths=(3, 5)):
    vec = SyncVectorEnv([lambda n=n: Scripted(n) for n in lengths], autoreset_mode=mode)
    cfg = Config(env="Scripted", num_envs=len(lengths), hidden_sizes="", optimizer="sgd", lr=0.0, gamma=0.5,
                 baseline="running", progress=False)
    return GymRunner(cfg, envs=vec)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED])
def test_episodes_and_credited_rewards_in_every_autoreset_mode(mode):
    runner = _runner(mode)
    assert runner.autoreset == mode.name.lower()
    seen_zero_traces = 0
    for _ in range(31):
        pending = runner._pending.copy()
        runner.advance(1)
        for n in np.flatnonzero(pending):  # a NEXT_STEP reset step: nothing entered that env's trace
            assert all(torch.count_nonzero(t[n]) == 0 for t in runner.traces.traces)
            seen_zero_traces += 1
    eps = list(runner.episodes)
    for n, length in enumerate((3, 5)):
        mine = [e for e in eps if e["length"] == length]
        assert mine and all(e["return"] == length * (length + 1) / 2 for e in mine)  # 1 + 2 + ... + length
    assert {e["length"] for e in eps} == {3.0, 5.0}
    # the running baseline saw only the envs' own rewards: for env 0 the mean of 1, 2, 3, 1, 2, 3, ...
    real = [[], []]
    for n, length in enumerate((3, 5)):
        per_episode = length + (1 if mode == AutoresetMode.NEXT_STEP else 0)  # NEXT_STEP: one reset step each
        k = 0
        for t in range(31):
            k = t % per_episode
            if k < length:
                real[n].append(k + 1)
    assert torch.allclose(runner.traces.reward_mean.double(), torch.tensor([np.mean(real[0]), np.mean(real[1])], dtype=torch.float64))
    assert (seen_zero_traces > 0) == (mode == AutoresetMode.NEXT_STEP)
    env_steps = sum(len(r) for r in real)
    assert runner.env_steps == env_steps


def test_first_step_reaching_a_target():
    from torchsga.experiment.curve import ScalarHistory

    h = ScalarHistory()
    for i in range(150):
        h.append({"step": 10 * (i + 1), "return": 1.0 if i < 120 else 5.0, "length": 1.0})
    assert first_step_reaching(h, 5.0) is None
    # the last 100 episodes hold five 5s first at episode index 124: mean 1 + 4 * 5 / 100 = 1.2
    assert first_step_reaching(h, 1.2) == 10 * 125
    assert first_step_reaching(h, 1.0) == 10 * 100  # the first full window


def test_train_py_env_cartpole_smoke(tmp_path, capsys):
    from torchsga.experiment.cli import main

    assert main(["--env", "CartPole-v1", "--steps", "3000", "--logdir", str(tmp_path), "--no-progress",
                 "--run-name", "cp"]) == 0
    out = capsys.readouterr().out.strip().splitlines()[-1]
    m = re.search(r"sga on CartPole-v1, 32 envs x ([0-9,]+) env steps, ([0-9,]+) episodes: mean episode length of "
                  r"the last (\d+) episodes (-?[0-9.]+)", out)
    assert m, out
    assert int(m.group(1).replace(",", "")) >= 3000
    run_dir = tmp_path / "cp"
    names = {p.name for p in run_dir.iterdir()}
    assert {"checkpoint.pt", "episodes.csv", "learning_curve.png"} <= names
    lines = (run_dir / "episodes.csv").read_text().splitlines()
    assert lines[0] == "env_step,return,length" and len(lines) - 1 == int(m.group(2).replace(",", ""))
    # the preset: Sutton & Barto's reward (0 per step, -1 at a fall), so a return is -1 or 0
    assert all(float(line.split(",")[1]) in (-1.0, 0.0) for line in lines[1:])
    # TensorBoard: episodic return and length; the final figure is the mean of the last 100 lengths
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    assert {"charts/episodic_return", "charts/episodic_length", "charts/mean_length_100",
            "policy/entropy"} <= set(acc.Tags()["scalars"])
    lengths = [float(line.split(",")[2]) for line in lines[1:]]
    assert all(-1.0 <= e.value <= 0.0 for e in acc.Scalars("charts/episodic_return"))
    assert all(8.0 <= e.value <= 500.0 for e in acc.Scalars("charts/episodic_length"))
    final = acc.Scalars("final/mean_length_100")[0].value
    assert final == pytest.approx(sum(lengths[-100:]) / len(lengths[-100:]), rel=1e-6)
    # resume continues from the checkpoint, with more steps
    from torchsga.experiment import load_checkpoint

    first = load_checkpoint(run_dir / "checkpoint.pt")
    # a Gymnasium checkpoint counts env steps: fewer steps than it has done is refused
    assert main(["--steps", "1000", "--resume", str(run_dir / "checkpoint.pt"), "--no-progress"]) == 2
    assert f"is at step {first['env_steps']}, beyond steps=1000" in capsys.readouterr().err
    # --resume alone takes the run's settings (env id, preset) from the checkpoint
    assert main(["--steps", "5000", "--resume", str(run_dir / "checkpoint.pt"), "--no-progress"]) == 0
    resumed = load_checkpoint(run_dir / "checkpoint.pt")
    assert resumed["env_steps"] >= 5000 > first["env_steps"]
    assert resumed["episodes"]["values"].shape[0] > first["episodes"]["values"].shape[0]
    assert torch.equal(resumed["episodes"]["values"][: first["episodes"]["values"].shape[0]], first["episodes"]["values"])


def test_gym_env_errors(tmp_path, capsys):
    from torchsga.experiment.cli import main

    assert main(["--env", "NoSuchEnv-v0", "--logdir", str(tmp_path), "--no-progress"]) == 2
    assert re.search(r"Invalid env value: 'NoSuchEnv-v0' \(\w+: .*NoSuchEnv", capsys.readouterr().err)
    with pytest.raises(SystemExit) as info:
        main(["--env", "CartPole-v1", "--learner", "q", "--logdir", str(tmp_path), "--no-progress"])
    assert info.value.code == 2
    assert "Invalid learner value: 'q' on a Gymnasium env" in capsys.readouterr().err
    assert main(["--env", "CartPole-v1", "--env-kwargs", "no_such_option=1", "--logdir", str(tmp_path),
                 "--no-progress"]) == 2
    assert "Invalid env_kwargs value: 'no_such_option=1'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_presets_apply_unless_a_flag_overrides_them_and_box_actions_get_a_gaussian_policy(tmp_path, capsys):
    from torchsga.experiment.cli import main
    from torchsga.experiment.config import ENV_PRESETS
    from torchsga.experiment.gym_runner import GymRunner
    from torchsga.policies import GaussianPolicy

    assert main(["--env", "CartPole-v1", "--num-envs", "4", "--steps", "400", "--logdir", str(tmp_path),
                 "--no-progress", "--run-name", "small"]) == 0
    assert "sga on CartPole-v1, 4 envs x" in capsys.readouterr().out
    saved = load_checkpoint(tmp_path / "small" / "checkpoint.pt")["config"]
    assert saved["num_envs"] == 4 and saved["lr"] == ENV_PRESETS["CartPole-v1"]["lr"]  # flag, then preset
    cfg = Config.for_env("Pendulum-v1", num_envs=3, steps=600, progress=False)
    runner = GymRunner(cfg)
    assert isinstance(runner.policy, GaussianPolicy) and isinstance(runner.optimizer, torch.optim.SGD)
    runner.advance(201)  # one 200-step episode per env, then NEXT_STEP's reset step
    rets = runner.episodes.column("return")
    assert len(runner.episodes) == 3 and bool((rets < 0).all())  # Pendulum's reward is <= 0
    assert torch.equal(runner.episodes.column("length"), torch.full((3,), 200.0, dtype=torch.float64))
    assert runner.env_steps == 600  # the reset step is not an env step


def test_settings_of_the_other_mode_and_bad_spaces_are_refused(tmp_path, capsys):
    from torchsga.experiment.cli import main
    from torchsga.experiment.config import ConfigError

    with pytest.raises(ConfigError, match=r"Invalid num_envs value: 8 \(a Gymnasium setting; it has no effect with "
                                          r"env='crawler'"):
        Config(num_envs=8)
    with pytest.raises(ConfigError, match=r"Invalid optimizer value: 'adam' \(a Gymnasium setting"):
        Config(optimizer="adam")
    with pytest.raises(ConfigError, match=r"Invalid trials value: 5 \(a crawler setting; it has no effect with "
                                          r"env='CartPole-v1'"):
        Config.for_env("CartPole-v1", trials=5)
    with pytest.raises(ConfigError, match="Invalid device value: 'cuda' \\(a crawler setting"):
        Config.for_env("CartPole-v1", device="cuda")
    for name in ("init_log_std", "target_return"):
        with pytest.raises(ConfigError, match=f"Invalid {name} value: nan \\(expected a finite number\\)"):
            Config.for_env("Pendulum-v1", **{name: float("nan")})
    # the env id comes from the flags even when the file or the preset is read first
    toml = tmp_path / "run.toml"
    toml.write_text('num_envs = 4\nhidden_sizes = "8"\nsteps = 200\n')
    assert main(["--config", str(toml), "--env", "CartPole-v1", "--logdir", str(tmp_path), "--no-progress"]) == 0
    assert "sga on CartPole-v1, 4 envs x" in capsys.readouterr().out
    # a Discrete observation space is refused with a clear error (the MLP reads a vector)
    assert main(["--env", "FrozenLake-v1", "--logdir", str(tmp_path / "fl"), "--no-progress"]) == 2
    assert "Invalid env value: 'FrozenLake-v1' has a Discrete observation space (expected Box" in capsys.readouterr().err


class _ShiftedActions(gym.Env):
    """Discrete(2, start=5) actions; the observation says which action came last."""

    observation_space = gym.spaces.Box(-10.0, 10.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2, start=5)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        assert self.action_space.contains(action), action
        return np.array([float(action)], np.float32), 0.0, False, False, {}


def test_discrete_spaces_with_a_start_get_actions_in_the_space():
    from envs.history import HistoryWindowGym

    envs = SyncVectorEnv([lambda: HistoryWindowGym(_ShiftedActions(), 2, include_action=True) for _ in range(3)])
    runner = GymRunner(Config(env="CartPole-v1", num_envs=3, hidden_sizes="", steps=30, progress=False), envs=envs)
    runner.advance(10)  # the env asserts each action is in Discrete(2, start=5)
    obs = runner.obs
    assert set(obs[:, 0].tolist()) <= {5.0, 6.0}
    assert torch.equal(obs[:, 2:].argmax(-1) + 5, obs[:, 0].long())  # the one-hot of the last action, shifted


def test_an_interrupted_gym_run_saves_a_checkpoint_at_its_env_step(tmp_path):
    from torchsga.experiment import RunInterrupted
    from torchsga.experiment.gym_runner import run_gym

    cfg = Config(env="CartPole-v1", num_envs=2, hidden_sizes="4", steps=2_000, log_interval=200,
                 progress=False, logdir=str(tmp_path), run_name="cut")

    def stop(runner, rec):
        if runner.env_steps >= 600:
            raise KeyboardInterrupt

    with pytest.raises(RunInterrupted) as info:
        run_gym(cfg, on_interval=stop)
    saved = load_checkpoint(info.value.checkpoint)
    assert info.value.step == saved["env_steps"] == saved["step"] >= 600
    with pytest.raises(KeyboardInterrupt):  # without a run folder there is nothing to save: it goes through
        run_gym(cfg, log=False, on_interval=stop)
