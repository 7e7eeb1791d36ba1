"""Gymnasium tasks: one shared MLP policy on a vector env, trained online with per-environment SGA
traces (``python train.py --env CartPole-v1``).

Each step: the policy acts in all ``N`` environments, :func:`torchsga.func.per_env_grads` gives
each environment's eligibility, :class:`torchsga.optim.EligibilityTraces` folds them into
per-environment traces and writes the SGA direction into ``.grad``, and the chosen optimizer
steps. Episode ends clear a trace after its final reward is credited. Gymnasium's autoreset modes
are handled: in NEXT_STEP (the default of ``gymnasium.make_vec``), the step after an episode ends
only resets that environment, so its action is ignored and its reward neither credited nor traced
(``valid=False``); in SAME_STEP the reset happens inside the ending step; in DISABLED the runner
resets ended environments itself.
"""

from __future__ import annotations

import ast
import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from torchsga.experiment.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchsga.experiment.config import Config, ConfigError
from torchsga.experiment.curve import ScalarHistory
from torchsga.stats import mean_ci

__all__ = ["GymRunner", "GymResult", "run_gym", "parse_kwargs", "make_vector_env", "moving_mean",
           "first_step_reaching"]


def parse_kwargs(text: str, name: str = "env_kwargs") -> dict[str, Any]:
    """``"sutton_barto_reward=True, max_episode_steps=200"`` -> a dict of Python literals: numbers,
    True/False/None, quoted strings, tuples and lists (``betas=(0.9, 0.99)``). Anything else (a bare
    word such as ``false``) is a ConfigError, not a string."""
    if not text.strip():
        return {}
    try:
        call = ast.parse(f"f({text})", mode="eval").body
    except SyntaxError:
        call = None
    if not isinstance(call, ast.Call) or call.args or any(k.arg is None for k in call.keywords):
        raise ConfigError(f"Invalid {name} value: {text!r} (expected key=value pairs separated by commas)")
    out: dict[str, Any] = {}
    for kw in call.keywords:
        try:
            out[kw.arg] = ast.literal_eval(kw.value)
        except ValueError:
            raise ConfigError(f"Invalid {name} value: {text!r} ({kw.arg}={ast.get_source_segment(f'f({text})', kw.value)} "
                              "is not a Python literal: write True/False, numbers, tuples or quoted strings)") from None
    return out


def make_vector_env(config: Config) -> Any:
    """``gymnasium.make_vec(config.env, num_envs, vectorization_mode="sync")`` with the history window
    wrapper when ``config.history > 1``; raises ConfigError for an unknown id or action space."""
    import gymnasium as gym

    import envs  # noqa: F401  (registers torchsga/Crawler-v1)

    kwargs = parse_kwargs(config.env_kwargs)
    wrappers = []
    if config.history > 1 or config.history_action:
        from envs.history import HistoryWindowGym

        wrappers.append(lambda e: HistoryWindowGym(e, config.history, include_action=config.history_action))
    try:
        vec = gym.make_vec(config.env, num_envs=config.num_envs, vectorization_mode="sync",
                           wrappers=wrappers or None, **kwargs)
    except gym.error.Error as e:
        raise ConfigError(f"Invalid env value: {config.env!r} ({type(e).__name__}: {e})") from None
    except TypeError as e:
        raise ConfigError(f"Invalid env_kwargs value: {config.env_kwargs!r} for {config.env} ({e})") from None
    except ValueError as e:
        raise ConfigError(f"Invalid env value: {config.env!r} ({e})") from None
    obs_space = vec.single_observation_space
    if not isinstance(obs_space, gym.spaces.Box):
        vec.close()
        raise ConfigError(f"Invalid env value: {config.env!r} has a {type(obs_space).__name__} observation space "
                          "(expected Box: the MLP policy reads a vector of numbers)")
    space = vec.single_action_space
    if not isinstance(space, (gym.spaces.Discrete, gym.spaces.Box)):
        vec.close()
        raise ConfigError(f"Invalid env value: {config.env!r} has a {type(space).__name__} action space "
                          "(expected Discrete or Box)")
    return vec


class GymRunner:
    """Steps one shared policy in ``config.num_envs`` Gymnasium environments (see the module).

    ``envs``: a ready ``gymnasium.vector.VectorEnv`` to use instead of ``make_vector_env(config)``
    (its ``num_envs`` must equal ``config.num_envs``).
    """

    def __init__(self, config: Config, envs: Any = None) -> None:
        import gymnasium as gym

        from torchsga.optim import EligibilityTraces
        from torchsga.policies import CategoricalPolicy, GaussianPolicy

        config.validate()
        self.config = config
        self.dtype = getattr(torch, config.dtype)
        self.envs = make_vector_env(config) if envs is None else envs
        self.N = config.num_envs
        if self.envs.num_envs != self.N:
            raise ConfigError(f"Invalid num_envs value: {self.N} (the vector env has {self.envs.num_envs})")
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
        if not isinstance(obs_space, gym.spaces.Box):
            raise ConfigError(f"Invalid envs: a {type(obs_space).__name__} observation space (expected Box)")
        self.obs_dim = int(np.prod(obs_space.shape))
        hidden = config.hidden_tuple
        # three independent streams from one seed: policy initialization, actions, environments
        init_seed, action_seed, self._env_seed = (int(x) for x in np.random.SeedSequence(config.seed).generate_state(3))
        g = torch.Generator().manual_seed(init_seed)
        if isinstance(act_space, gym.spaces.Discrete):
            self.policy = CategoricalPolicy(self.obs_dim, int(act_space.n), hidden, init_scale=config.init_scale,
                                            generator=g, dtype=self.dtype, validate_args=False)
            self.discrete = True
            self._start = int(act_space.start)  # Discrete(n, start): the env's actions are start .. start + n - 1
        else:
            self.policy = GaussianPolicy(self.obs_dim, int(np.prod(act_space.shape)), hidden, init_scale=config.init_scale,
                                         init_log_std=config.init_log_std, generator=g, dtype=self.dtype,
                                         validate_args=False)
            self.discrete = False
            self._low = torch.as_tensor(act_space.low, dtype=self.dtype).flatten()
            self._high = torch.as_tensor(act_space.high, dtype=self.dtype).flatten()
        self.traces = EligibilityTraces(self.policy.named_parameters(), n_envs=self.N, gamma=config.gamma,
                                        baseline=config.baseline)
        self.optimizer = _make_optimizer(config, self.policy)
        self.generator = torch.Generator().manual_seed(action_seed)
        self.autoreset = _autoreset_mode(self.envs)
        self.step = 0  # vector steps
        self.env_steps = 0
        self._reset_envs(self._env_seed)
        self.episodes = ScalarHistory(capacity=1024)  # {"step", "return", "length"}
        self._log: dict[str, float] = {}

    def _reset_envs(self, seed: int) -> None:
        obs, _ = self.envs.reset(seed=seed)
        self.obs = self._as_obs(obs)
        self._pending = np.zeros(self.N, dtype=bool)  # NEXT_STEP: an environment's next step only resets it
        self._ep_return = np.zeros(self.N)
        self._ep_length = np.zeros(self.N, dtype=np.int64)

    def _as_obs(self, obs: Any) -> Tensor:
        return torch.as_tensor(np.asarray(obs), dtype=self.dtype).reshape(self.N, self.obs_dim)

    def advance(self, n: int) -> None:
        from torchsga.func import per_env_grads
        from torchsga.policies import sample

        cfg = self.config
        for _ in range(n):
            dist = self.policy(self.obs)
            action = sample(dist, self.generator)
            elig = per_env_grads(self.policy, self.obs, action)
            if self.discrete:
                env_action = action.numpy() + self._start
            else:  # the env gets the action clipped to its bounds; the log-probability is the sample's
                env_action = torch.maximum(torch.minimum(action, self._high), self._low).numpy().reshape(
                    (self.N, *self.envs.single_action_space.shape))
            obs, reward, terminated, truncated, _ = self.envs.step(env_action)
            valid = ~self._pending
            done = np.logical_and(np.logical_or(terminated, truncated), valid)
            r = torch.as_tensor(np.asarray(reward, dtype=np.float64), dtype=self.dtype)
            self.traces.step(r, elig, done=torch.as_tensor(done), valid=torch.as_tensor(valid))
            if cfg.max_grad_norm > 0:
                self._log["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.max_grad_norm))
            self.optimizer.step()
            self._ep_return[valid] += np.asarray(reward)[valid]
            self._ep_length[valid] += 1
            self.env_steps += int(valid.sum())
            self.step += 1
            for i in np.flatnonzero(done):
                self.episodes.append({"step": self.env_steps, "return": float(self._ep_return[i]),
                                      "length": float(self._ep_length[i])})
                self._ep_return[i] = 0.0
                self._ep_length[i] = 0
            if self.autoreset == "next_step":
                self._pending = done
            elif self.autoreset == "disabled" and done.any():
                obs, _ = self.envs.reset(options={"reset_mask": done})
            self.obs = self._as_obs(obs)

    def recent(self, k: int = 100) -> Tensor:
        """The reported figure (``config.report``: return or length) of the last ``k`` episodes."""
        n = len(self.episodes)
        if n == 0:
            return torch.zeros(0, dtype=torch.float64)
        return self.episodes.column(self.config.report)[max(0, n - k):]

    def interval_record(self, since_episode: int) -> dict[str, float]:
        n = len(self.episodes)
        rec: dict[str, float] = {"charts/env_steps": float(self.env_steps), "charts/episodes": float(n)}
        if n > since_episode:
            rets = self.episodes.column("return")[since_episode:]
            lens = self.episodes.column("length")[since_episode:]
            rec["charts/episodic_return"] = float(rets.mean())
            rec["charts/episodic_length"] = float(lens.mean())
        if n:
            rec["charts/mean_return_100"] = float(self.episodes.column("return")[max(0, n - 100):].mean())
            rec["charts/mean_length_100"] = float(self.episodes.column("length")[max(0, n - 100):].mean())
        with torch.no_grad():
            rec["policy/entropy"] = float(self.policy(self.obs).entropy().mean())
            rec["policy/weight_norm"] = float(torch.sqrt(sum(p.pow(2).sum() for p in self.policy.parameters())))
            rec["policy/trace_norm"] = float(torch.sqrt(sum(t.pow(2).sum() for t in self.traces.traces) / self.N))
        if "grad_norm" in self._log:
            rec["losses/grad_norm"] = self._log["grad_norm"]
        return rec

    def state_dict(self) -> dict[str, Any]:
        """Policy, optimizer, traces, generator, counters and the episodes so far. The environments'
        internal states are not saved: a resumed run starts fresh episodes (and clears the traces)."""
        return {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                "traces": self.traces.state_dict(), "generator": self.generator.get_state(),
                "step": self.env_steps, "vector_steps": self.step, "env_steps": self.env_steps,
                "episodes": self.episodes.state_dict(),
                "torch_rng": torch.get_rng_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.traces.load_state_dict(state["traces"])
        self.traces.reset()  # the episodes in progress are not resumed
        self.generator.set_state(state["generator"])
        self.step, self.env_steps = int(state["vector_steps"]), int(state["env_steps"])
        self.episodes.load_state_dict(state["episodes"])
        torch.set_rng_state(state["torch_rng"])
        self._reset_envs(self._env_seed + self.step)


def _autoreset_mode(vec: Any) -> str:
    mode = vec.metadata.get("autoreset_mode")
    name = getattr(mode, "name", str(mode) if mode is not None else "NEXT_STEP").lower()
    if name not in ("next_step", "same_step", "disabled"):
        raise ConfigError(f"Unsupported autoreset mode {mode!r} of {vec}")
    return name


def _make_optimizer(config: Config, policy: torch.nn.Module) -> torch.optim.Optimizer:
    classes = {"sga": torch.optim.SGD, "sgd": torch.optim.SGD, "adam": torch.optim.Adam,
               "rmsprop": torch.optim.RMSprop}
    if config.optimizer not in classes:
        raise ConfigError(f"Invalid optimizer value: {config.optimizer!r} (expected one of {sorted(classes)})")
    kwargs = parse_kwargs(config.optim_kwargs, "optim_kwargs")
    if config.optimizer == "sga" and kwargs:
        raise ConfigError(f"Invalid optim_kwargs value: {config.optim_kwargs!r} (optimizer 'sga' is plain SGD on "
                          "the SGA direction and takes no options; use optimizer 'sgd' for momentum)")
    try:
        return classes[config.optimizer](policy.parameters(), lr=config.lr, **kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"Invalid optim_kwargs value: {config.optim_kwargs!r} for {config.optimizer} ({e})") from None


class GymResult:
    """What a Gymnasium run produced."""

    def __init__(self, config: Config, runner: GymRunner, wall: float, run_dir: Path | None,
                 history: ScalarHistory, files: dict[str, Path]) -> None:
        self.config, self.runner, self.wall_time, self.run_dir, self.history, self.files = config, runner, wall, run_dir, history, files
        rets = runner.recent(100)
        self.final_mean, self.final_ci = mean_ci(rets) if rets.numel() else (float("nan"), float("nan"))
        self.first_hit = (first_step_reaching(runner.episodes, config.target_return, column=config.report)
                          if config.target_return else None)

    def summary(self) -> str:
        c, r = self.config, self.runner
        n = min(100, len(r.episodes))
        hit = ""
        if c.target_return:
            hit = (f" | mean of 100 reached {c.target_return:g} at env step {self.first_hit:,}" if self.first_hit is not None
                   else f" | mean of 100 did not reach {c.target_return:g}")
        where = f" | {self.run_dir}" if self.run_dir is not None else ""
        what = "return" if c.report == "return" else "episode length"
        return (f"sga on {c.env}, {c.num_envs} envs x {r.env_steps:,} env steps, {len(r.episodes):,} episodes: "
                f"mean {what} of the last {n} episodes {self.final_mean:.1f} +- {self.final_ci:.1f} (95% CI){hit} "
                f"| {self.wall_time:.1f} s{where}")


def moving_mean(episodes: ScalarHistory, column: str = "return", window: int = 100) -> tuple[Tensor, Tensor]:
    """``(steps, means)``: for each episode from the ``window``-th on, the env step at which it ended
    and the mean ``column`` of the ``window`` episodes ending there (empty with fewer episodes)."""
    if len(episodes) < window:
        empty = torch.empty(0, dtype=torch.float64)
        return empty, empty
    values = episodes.column(column)
    means = torch.nn.functional.avg_pool1d(values.view(1, 1, -1), window, stride=1).flatten()
    return episodes.column("step")[window - 1:], means


def first_step_reaching(episodes: ScalarHistory, target: float, window: int = 100, column: str = "return") -> int | None:
    """The env step at which the mean ``column`` of the last ``window`` episodes first reaches ``target``."""
    steps, means = moving_mean(episodes, column, window)
    hit = (means >= target).nonzero()
    return None if hit.numel() == 0 else int(steps[int(hit[0])])


def run_gym(config: Config, *, log: bool = True, progress: bool | None = None,
            on_interval: Callable[[GymRunner, dict[str, float]], None] | None = None) -> GymResult:
    """Train on a Gymnasium task (``config.env``) to ``config.steps`` environment steps."""
    from torchsga.experiment.runner import (_DeferredSigint, _interrupted, _log_learning_curve, _new_run_dir,
                                            _progress_bar)

    config.validate()
    ckpt = load_checkpoint(config.resume, config) if config.resume else None
    runner = GymRunner(config)
    if ckpt is not None:
        try:
            runner.load_state_dict(ckpt)
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise CheckpointError(f"Checkpoint {config.resume} does not fit this run ({type(e).__name__}: {e})") from None
    run_dir = None
    if log:
        run_dir = Path(config.resume).resolve().parent if ckpt is not None else _new_run_dir(config)
    history = ScalarHistory(capacity=1024)
    if ckpt is not None:
        history.load_state_dict(ckpt["history"])
    logger = None
    final_tag = f"final/mean_{config.report}_100"  # the mean of the last 100 episodes' --report figure
    if run_dir is not None:
        from torchsga.logging import TensorBoardLogger

        run_dir.mkdir(parents=True, exist_ok=True)
        logger = TensorBoardLogger(run_dir)
        if ckpt is None:
            logger.config(config.to_dict(), [final_tag])
    ckpt_path = run_dir / "checkpoint.pt" if run_dir is not None else None

    def checkpoint() -> None:
        if ckpt_path is not None:
            save_checkpoint(ckpt_path, {"config": config.to_dict(), "history": history.state_dict(), **runner.state_dict()})

    per_log = max(1, config.log_interval // config.num_envs)  # vector steps between records
    bar = _progress_bar(config.progress if progress is None else progress, config.steps, runner.env_steps)
    t0 = time.perf_counter()
    t_last, steps_last, episodes_last = t0, runner.env_steps, len(runner.episodes)
    sigint = _DeferredSigint()
    next_ckpt = runner.env_steps + config.checkpoint_interval if config.checkpoint_interval else math.inf
    try:
        with sigint:
            while runner.env_steps < config.steps:
                # stop within one vector step of config.steps (NEXT_STEP reset steps are not env steps)
                runner.advance(min(per_log, -(-(config.steps - runner.env_steps) // config.num_envs)))
                now = time.perf_counter()
                rec = runner.interval_record(episodes_last)
                rec["charts/steps_per_second"] = (runner.env_steps - steps_last) / max(now - t_last, 1e-9)
                t_last, steps_last, episodes_last = now, runner.env_steps, len(runner.episodes)
                history.append({"step": runner.env_steps, **{k: rec.get(k, float("nan")) for k in _GYM_TAGS}})
                if logger is not None:
                    logger.scalars(runner.env_steps, rec)
                if bar is not None:
                    bar.update(min(runner.env_steps, config.steps) - bar.n)
                    if "charts/mean_return_100" in rec:
                        bar.set_postfix(return100=f"{rec['charts/mean_return_100']:.1f}")
                if on_interval is not None:
                    on_interval(runner, rec)
                if runner.env_steps >= next_ckpt:
                    checkpoint()
                    next_ckpt += config.checkpoint_interval
                if sigint.requested:
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        _interrupted(runner.env_steps, ckpt_path, sigint, checkpoint, bar, logger)
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    files: dict[str, Path] = {}
    result = GymResult(config, runner, wall, run_dir, history, files)
    if logger is not None:
        logger.scalars(runner.env_steps, {final_tag: result.final_mean})
        checkpoint()
        files["checkpoint"] = ckpt_path
        files["episodes_csv"] = _write_episodes(run_dir / "episodes.csv", runner.episodes)
        _log_learning_curve(_plot_returns(result, run_dir / "learning_curve.png"), run_dir, runner.env_steps, logger,
                            files)
        logger.close()
    runner.envs.close()
    return result


_GYM_TAGS = ("charts/env_steps", "charts/episodes", "charts/episodic_return", "charts/episodic_length",
             "charts/mean_return_100", "charts/mean_length_100", "policy/entropy", "policy/weight_norm",
             "policy/trace_norm")


def _write_episodes(path: Path, episodes: ScalarHistory) -> Path:
    with path.open("w") as fh:
        fh.write("env_step,return,length\n")
        for rec in episodes:
            fh.write(f"{rec['step']},{rec['return']:.6g},{int(rec['length'])}\n")
    return path


def _plot_returns(result: GymResult, path: Path) -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    eps = result.runner.episodes
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    if len(eps):
        steps, rets = eps.column("step").numpy(), eps.column(result.config.report).numpy()
        ax.plot(steps, rets, ".", ms=2, alpha=0.3, label="episodes")
        w = min(100, len(rets))
        ax.plot(*(t.numpy() for t in moving_mean(eps, result.config.report, w)), lw=1.8, label=f"mean of the last {w}")
    if result.config.target_return:
        ax.axhline(result.config.target_return, color="0.4", ls=":", lw=1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodic return" if result.config.report == "return" else "episode length")
    ax.set_title(f"{result.config.env}: SGA, {result.config.num_envs} envs, seed {result.config.seed}")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    return fig
