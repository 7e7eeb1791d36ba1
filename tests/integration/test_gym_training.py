"""Gymnasium tasks through the one run loop: the vector-env adapter's autoreset modes, episode
bookkeeping, shared-policy and trials modes, train.py --env."""

import re

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from torchsga.envs.gym_vector import GymVectorEnv
from torchsga.experiment import Config, Runner, load_checkpoint, run
from torchsga.experiment.episodes import first_step_reaching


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


def _scripted(mode, lengths=(3, 5)):
    return GymVectorEnv(SyncVectorEnv([lambda n=n: Scripted(n) for n in lengths], autoreset_mode=mode), seed=0)


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.DISABLED])
def test_the_adapter_resets_in_the_same_step_in_either_mode(mode):
    env = _scripted(mode)
    obs, _ = env.reset()
    for t in range(1, 12):
        obs, reward, terminated, truncated, info = env.step(torch.zeros(2, dtype=torch.long))
        for n, length in enumerate((3, 5)):
            k = (t - 1) % length + 1  # the step of env n's episode that just happened
            assert float(reward[n]) == k and bool(terminated[n]) == (k == length)
            if k == length:  # reset within the step: a fresh observation, the ended one in final_obs
                assert float(obs[n, 0]) == 0.0 and float(info["final_obs"][n, 0]) == length
            else:
                assert float(obs[n, 0]) == k


def test_next_step_autoreset_is_refused_with_the_fix():
    with pytest.raises(ValueError, match=r"NEXT_STEP mode, whose reset steps take no action; build it with "
                                         r"vector_kwargs=\{'autoreset_mode': .*SAME_STEP\}"):
        _scripted(AutoresetMode.NEXT_STEP)


def test_episodes_and_credited_rewards_through_the_run_loop():
    cfg = Config.from_flat(env="CartPole-v1", num_envs=2, hidden_sizes="", optimizer="sgd", lr=0.0, gamma=0.5,
                           baseline="running", progress=False)
    runner = Runner(cfg, env=_scripted(AutoresetMode.SAME_STEP))
    runner.advance(31)
    eps = list(runner.episodes.episodes)
    for n, length in enumerate((3, 5)):
        mine = [e for e in eps if e["env"] == n]
        assert len(mine) == 31 // length and all(e["length"] == length for e in mine)
        assert all(e["return"] == length * (length + 1) / 2 for e in mine)  # 1 + 2 + ... + length
    # every step is an env step: the running baseline is the mean of each env's rewards so far
    real = [[t % length + 1 for t in range(31)] for length in (3, 5)]
    assert torch.allclose(runner.learner.traces.reward_mean.double(),
                          torch.tensor([np.mean(r) for r in real], dtype=torch.float64))
    assert runner.steps_done == 62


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
    from torchsga.cli import main

    assert main(["--env", "CartPole-v1", "--steps", "3000", "--logdir", str(tmp_path), "--no-progress",
                 "--run-name", "cp"]) == 0
    out = capsys.readouterr().out.strip().splitlines()[-1]
    m = re.search(r"sga on CartPole-v1, 32 envs x ([0-9,]+) env steps \(shared policy\), ([0-9,]+) episodes: mean "
                  r"episode length of the last (\d+) episodes (-?[0-9.]+)", out)
    assert m, out
    assert int(m.group(1).replace(",", "")) >= 3000
    run_dir = tmp_path / "cp"
    names = {p.name for p in run_dir.iterdir()}
    assert {"checkpoint.pt", "episodes.csv", "learning_curve.png", "curve.csv"} <= names
    lines = (run_dir / "episodes.csv").read_text().splitlines()
    assert lines[0] == "step,env,return,length" and len(lines) - 1 == int(m.group(2).replace(",", ""))
    # the preset: Sutton & Barto's reward (0 per step, -1 at a fall), so a return is -1 or 0
    assert all(float(line.split(",")[2]) in (-1.0, 0.0) for line in lines[1:])
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    # the report figure is the length: the training return goes by its own name in TensorBoard
    assert {"charts/episodic_train_return", "charts/episodic_length", "charts/mean_length_100",
            "policy/entropy"} <= set(acc.Tags()["scalars"])
    lengths = [float(line.split(",")[3]) for line in lines[1:]]
    assert all(-1.0 <= e.value <= 0.0 for e in acc.Scalars("charts/episodic_train_return"))
    assert all(8.0 <= e.value <= 500.0 for e in acc.Scalars("charts/episodic_length"))
    final = acc.Scalars("final/mean_length_100")[0].value
    assert final == pytest.approx(sum(lengths[-100:]) / len(lengths[-100:]), rel=1e-6)
    first = load_checkpoint(run_dir / "checkpoint.pt")
    # a shared-mode checkpoint counts env steps: fewer steps than it has done is refused
    assert main(["--steps", "1000", "--resume", str(run_dir / "checkpoint.pt"), "--no-progress"]) == 2
    assert f"is at step {first['steps_done']}, beyond steps=1000" in capsys.readouterr().err
    # --resume alone takes the run's settings (env id, preset) from the checkpoint; the envs restart
    assert main(["--steps", "5000", "--resume", str(run_dir / "checkpoint.pt"), "--no-progress"]) == 0
    resumed = load_checkpoint(run_dir / "checkpoint.pt")
    assert resumed["steps_done"] >= 5000 > first["steps_done"]
    old, new = first["episodes"]["episodes"]["values"], resumed["episodes"]["episodes"]["values"]
    assert new.shape[0] > old.shape[0] and torch.equal(new[: old.shape[0]], old)


def test_trials_mode_on_cartpole_gives_a_band_across_independent_trials(tmp_path, capsys):
    """``--mode trials``: K independent SGA agents, one CartPole each, in one process; the curve is each
    trial's mean episode length over its last 100 episodes, with a 95% band across trials."""
    from torchsga.cli import main

    K = 6
    assert main(["--env", "CartPole-v1", "--mode", "trials", "--trials", str(K), "--steps", "1500", "--logdir",
                 str(tmp_path), "--run-name", "t", "--no-progress", "--log-interval", "500"]) == 0
    out = capsys.readouterr().out.strip().splitlines()[-1]
    m = re.search(rf"sga on CartPole-v1, {K} trials x 1,500 steps, ([0-9,]+) episodes: mean episode length of each "
                  r"trial's last 100 episodes ([0-9.]+) \+- ([0-9.]+) \(95% CI across trials\)", out)
    assert m, out
    lines = (tmp_path / "t" / "episodes.csv").read_text().splitlines()[1:]
    rows = [line.split(",") for line in lines]
    assert {int(r[1]) for r in rows} == set(range(K))  # every trial ended episodes of its own
    per_trial = torch.tensor([np.mean([float(r[3]) for r in rows if int(r[1]) == k][-100:]) for k in range(K)])
    assert float(m.group(2)) == pytest.approx(float(per_trial.mean()), abs=0.05)
    from torchsga.stats import mean_ci

    assert float(m.group(3)) == pytest.approx(mean_ci(per_trial)[1], abs=0.05)
    curve = (tmp_path / "t" / "curve.csv").read_text().splitlines()
    assert curve[0] == "step,mean_length_100,ci95_low,ci95_high"
    last = [float(v) for v in curve[-1].split(",")]
    assert last[0] == 1500 and last[1] == pytest.approx(float(per_trial.mean()), rel=1e-4)
    assert last[2] < last[1] < last[3]  # a band, from the spread across trials
    # the trials are independent agents: each has its own weights
    ckpt = load_checkpoint(tmp_path / "t" / "checkpoint.pt")
    w = ckpt["learner"]["policy"]["linear.weight"]
    assert w.shape == (K, 4, 1) and not torch.equal(w[0], w[1])


def test_gym_env_errors(tmp_path, capsys):
    from torchsga.cli import main

    with pytest.raises(SystemExit) as info:
        main(["--env", "NoSuchEnv-v0", "--logdir", str(tmp_path), "--no-progress"])
    assert info.value.code == 2
    assert re.search(r"Invalid env value: 'NoSuchEnv-v0' \(not a registered tensor env", capsys.readouterr().err)
    with pytest.raises(SystemExit) as info:
        main(["--env", "CartPole-v1", "--learner", "q", "--logdir", str(tmp_path), "--no-progress"])
    assert info.value.code == 2
    assert "Invalid learner value: 'q' in shared mode" in capsys.readouterr().err
    assert main(["--env", "CartPole-v1", "--env-kwargs", "no_such_option=1", "--logdir", str(tmp_path),
                 "--no-progress"]) == 2
    assert "Invalid env_kwargs value: 'no_such_option=1'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_presets_apply_unless_a_flag_overrides_them_and_box_actions_get_a_gaussian_policy(tmp_path, capsys):
    from torchsga.cli import main
    from torchsga.experiment.config import PRESETS
    from torchsga.policies import GaussianPolicy

    assert main(["--env", "CartPole-v1", "--num-envs", "4", "--steps", "400", "--logdir", str(tmp_path),
                 "--no-progress", "--run-name", "small"]) == 0
    assert "sga on CartPole-v1, 4 envs x" in capsys.readouterr().out
    saved = load_checkpoint(tmp_path / "small" / "checkpoint.pt")["config"]
    assert saved["shared"]["num_envs"] == 4 and saved["sga"]["lr"] == PRESETS[("CartPole-v1", "shared")]["sga.lr"]
    runner = Runner(Config.for_env("Pendulum-v1", num_envs=3, steps=600, progress=False))
    assert isinstance(runner.learner.policy, GaussianPolicy) and isinstance(runner.learner.optimizer, torch.optim.SGD)
    runner.advance(200)  # one 200-step episode per env
    rets = runner.episodes.episodes.column("return")
    assert len(runner.episodes) == 3 and bool((rets < 0).all())  # Pendulum's reward is <= 0
    assert torch.equal(runner.episodes.episodes.column("length"), torch.full((3,), 200.0, dtype=torch.float64))
    assert runner.steps_done == 600


def test_settings_of_the_other_mode_and_bad_spaces_are_refused(tmp_path, capsys):
    from torchsga.cli import main
    from torchsga.experiment.config import ConfigError

    with pytest.raises(ConfigError, match=r"Invalid num_envs value: 8 \(a shared-policy setting; it has no effect "
                                          r"in trials mode"):
        Config.from_flat(num_envs=8)
    with pytest.raises(ConfigError, match=r"Invalid optimizer value: 'adam' \(a shared-policy setting"):
        Config.from_flat(optimizer="adam")
    with pytest.raises(ConfigError, match=r"Invalid trials value: 5 \(a trials-mode setting; it has no effect in "
                                          r"shared mode"):
        Config.for_env("CartPole-v1", trials=5)
    with pytest.raises(ConfigError, match=r"Invalid device value: 'cuda' \(a tensor-env setting; Gymnasium envs step"):
        Config.for_env("CartPole-v1", device="cuda")
    with pytest.raises(ConfigError, match=r"Invalid observation value: 2 \(a crawler setting; it has no effect "
                                          r"with env='CartPole-v1'"):
        Config.for_env("CartPole-v1", observation=2)
    for name in ("init_log_std", "target_return"):
        with pytest.raises(ConfigError, match=f"Invalid {name} value: nan \\(expected a finite number\\)"):
            Config.for_env("Pendulum-v1", **{name: float("nan")})
    # the env id comes from the flags even when the file or the preset is read first
    toml = tmp_path / "run.toml"
    toml.write_text('[shared]\nnum_envs = 4\n[policy]\nhidden_sizes = "8"\n[run]\nsteps = 200\n')
    assert main(["--config", str(toml), "--env", "CartPole-v1", "--logdir", str(tmp_path), "--no-progress"]) == 0
    assert "sga on CartPole-v1, 4 envs x" in capsys.readouterr().out
    # a Discrete observation space is refused with a clear error (the policies read a vector)
    assert main(["--env", "FrozenLake-v1", "--logdir", str(tmp_path / "fl"), "--no-progress"]) == 2
    assert "Invalid env: FrozenLake-v1 has a Discrete observation space (expected Box" in capsys.readouterr().err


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
    from torchsga.envs.gym_adapters import HistoryWindowGym

    vec = SyncVectorEnv([lambda: HistoryWindowGym(_ShiftedActions(), 2, include_action=True) for _ in range(3)],
                        autoreset_mode=AutoresetMode.SAME_STEP)
    cfg = Config.from_flat(env="CartPole-v1", num_envs=3, hidden_sizes="", steps=30, progress=False)
    runner = Runner(cfg, env=GymVectorEnv(vec, seed=0))
    runner.advance(10)  # the env asserts each action is in Discrete(2, start=5)
    obs = runner.obs
    assert set(obs[:, 0].tolist()) <= {5.0, 6.0}
    assert torch.equal(obs[:, 2:].argmax(-1) + 5, obs[:, 0].long())  # the one-hot of the last action, shifted


def test_an_interrupted_gym_run_saves_a_checkpoint_at_its_env_step(tmp_path):
    from torchsga.experiment import RunInterrupted

    cfg = Config.from_flat(env="CartPole-v1", num_envs=2, hidden_sizes="4", steps=2_000, log_interval=200,
                           progress=False, logdir=str(tmp_path), run_name="cut")

    def stop(runner, rec):
        if runner.steps_done >= 600:
            raise KeyboardInterrupt

    with pytest.raises(RunInterrupted) as info:
        run(cfg, on_interval=stop)
    saved = load_checkpoint(info.value.checkpoint)
    assert info.value.step == saved["steps_done"] == 2 * saved["step"] >= 600
    with pytest.raises(KeyboardInterrupt):  # without a run folder there is nothing to save: it goes through
        run(cfg, log=False, on_interval=stop)
