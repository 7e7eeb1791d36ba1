"""Evaluation during training, and the episodes a policy plays when it is watched.

``train.py --eval-every N --eval-episodes M [--deterministic]`` (the ``[eval]`` section) adds an
:class:`Evaluate` callback: at every multiple of ``N`` run steps the policy as it is then plays
``M`` episodes on an environment of its own (trials mode: each trial's policy on its own copy, one
per trial; shared mode: the one policy over ``M`` copies, an episode each). The evaluation env is
built like the training env (:func:`~torchsga.experiment.factory.make_env`), but it is reset, and
the actions are drawn, from seeds of its own, which depend on the run's seed and the step alone
(:func:`evaluation_seeds`): nothing of the training env's or the learner's random streams is read
or advanced, so a run's training numbers are the same with and without evaluation, and a resumed run
evaluates at the same steps with the same numbers.

Each evaluation is logged as TensorBoard scalars (``eval/mean_return``, ``eval/mean_return_ci95``,
``eval/mean_length``, ``eval/mean_reward``: the mean reward per step, the figure of a continuing
task such as the crawler) and as a row of ``eval.csv`` in the run folder. An episode that has not
ended after ``eval.steps`` steps is cut there: a continuing task's episodes are windows of that many
steps (the env is not reset at a cut, since a batched env restarts a copy only where its episode
ends; the next window goes on from there).

:func:`play_episodes` is the loop behind it, for any function from observations to actions
(:func:`learner_actor` for a learner, :func:`policy_actor` for a policy module, as
``train.py --experiment watch`` uses).
"""

from __future__ import annotations

import csv
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor
from torch.distributions import Bernoulli, Categorical, Distribution, Independent

from torchsga._atomic import atomic_open
from torchsga._primitives import TrialStreams
from torchsga.experiment.callbacks.base import Callback
from torchsga.experiment.config import Config, ConfigError
from torchsga.experiment.factory import make_env
from torchsga.policies import sample
from torchsga.stats import mean_ci

__all__ = ["Evaluate", "EvalResult", "choose_action", "evaluation_seeds", "learner_actor", "learner_policy",
           "play_episodes", "policy_actor", "EVAL_CSV_COLUMNS"]

#: the spawn key that sets the evaluation's seeds apart from the training's (numpy.random.SeedSequence)
EVAL_STREAM = 0x65766131

#: the columns of ``eval.csv``
EVAL_CSV_COLUMNS = ("step", "episodes", "mean_return", "mean_return_ci95", "mean_length", "mean_reward",
                    "mean_reward_ci95")

Actor = Callable[[Tensor], Tensor]


def evaluation_seeds(seed: int, step: int) -> tuple[int, int]:
    """``(env_seed, action_seed)`` of the evaluation at run step ``step`` of a run seeded ``seed``:
    from ``numpy.random.SeedSequence(seed, spawn_key=(EVAL_STREAM, step))``, independent of the
    training's streams (which come from ``seed`` itself) and of every other evaluation's."""
    env_seed, action_seed = np.random.SeedSequence(seed, spawn_key=(EVAL_STREAM, step)).generate_state(2)
    return int(env_seed), int(action_seed)


def _mode(dist: Distribution) -> Tensor:
    """The most probable action of ``dist``: a Categorical's argmax, a Bernoulli's bits (each bit's
    more probable value: the most probable joint action of independent bits), a Normal's mean."""
    base = dist.base_dist if isinstance(dist, Independent) else dist
    if isinstance(base, Categorical):
        return base.probs.argmax(-1)
    if isinstance(base, Bernoulli):
        return (base.probs > 0.5).to(base.probs.dtype)
    return dist.mean


def choose_action(dist: Distribution, deterministic: bool, source: Any) -> Tensor:
    """The one rule by which an evaluation and a watch act on ``dist``: its most probable action
    (``deterministic``; :func:`_mode`) or a draw from ``source`` (a torch.Generator or a draw
    source) by :func:`torchsga.policies.sample`."""
    return _mode(dist) if deterministic else sample(dist, source)


def policy_actor(policy: Any, deterministic: bool, source: Any) -> Actor:
    """Actions of a policy module (``policy(obs)`` returns a distribution) by :func:`choose_action`."""
    def act(obs: Tensor) -> Tensor:
        with torch.no_grad():
            return choose_action(policy(obs), deterministic, source)
    return act


def learner_policy(learner: Any) -> Any:
    """The policy module ``learner`` acts with now (``learner.policy_module()``); a learner that has
    none is refused with a ConfigError naming it."""
    try:
        return learner.policy_module()
    except (NotImplementedError, AttributeError):
        raise ConfigError(f"Invalid eval_every value: learner {type(learner).__name__} gives no policy module to "
                          "evaluate (it does not define Learner.policy_module): leave --eval-every at 0") from None


def learner_actor(learner: Any, deterministic: bool, source: Any) -> Actor:
    """Actions of a learner as it is now, without changing it: :func:`policy_actor` of its
    :meth:`~torchsga.learners.base.Learner.policy_module` (a detached copy, taken now), the policy a
    run saves as ``policy.pt`` and a watch plays."""
    return policy_actor(learner_policy(learner), deterministic, source)


@dataclass
class EvalResult:
    """The episodes of an evaluation, ``[rows, episodes]`` each: ``returns``, ``lengths``, ``cut``
    (whether the episode was cut at the horizon rather than ended by the env); and ``reward_per_step``
    ``[rows]``, each row's mean reward per step over its episodes."""

    returns: Tensor
    lengths: Tensor
    cut: Tensor
    reward_per_step: Tensor

    def figures(self, per_row: bool) -> dict[str, float]:
        """The figures logged: means over rows of each row's mean (``per_row``: trials mode, the CI
        across trials) or over every episode (shared mode), with 95% CIs."""
        ret = self.returns.double().mean(1) if per_row else self.returns.double().flatten()
        length = self.lengths.double().mean(1) if per_row else self.lengths.double().flatten()
        reward = (self.reward_per_step.double() if per_row
                  else (self.returns.double() / self.lengths.double()).flatten())
        m_ret, ci_ret = mean_ci(ret)
        m_rew, ci_rew = mean_ci(reward)
        return {"mean_return": m_ret, "mean_return_ci95": ci_ret, "mean_length": float(length.mean()),
                "mean_reward": m_rew, "mean_reward_ci95": ci_rew}


def play_episodes(env: Any, act: Actor, episodes: int, max_steps: int, *, seed: int, rows: int | None = None,
                  on_step: Callable[[Any], None] | None = None) -> EvalResult:
    """Reset ``env`` with ``seed`` and step it with ``act(obs)`` until each of its first ``rows``
    copies (default: all) has played ``episodes`` episodes, an episode being cut after ``max_steps``
    steps. The copies that are done keep stepping (a batched env steps all its copies) and are not
    counted. ``on_step(env)``: called after the reset and after each step (to draw frames)."""
    if episodes < 1 or max_steps < 1:
        raise ValueError(f"Invalid episodes/max_steps values: {episodes!r}, {max_steps!r} (expected ints >= 1)")
    n = env.num_envs if rows is None else rows
    obs, _ = env.reset(seed=seed)
    if on_step is not None:
        on_step(env)
    device = obs.device
    ret = torch.zeros(env.num_envs, dtype=torch.float64, device=device)
    length = torch.zeros(env.num_envs, dtype=torch.int64, device=device)
    count = torch.zeros(env.num_envs, dtype=torch.int64, device=device)
    count[n:] = episodes  # rows beyond the first n are not counted
    returns = torch.zeros(env.num_envs, episodes, dtype=torch.float64, device=device)
    lengths = torch.zeros(env.num_envs, episodes, dtype=torch.int64, device=device)
    cut = torch.zeros(env.num_envs, episodes, dtype=torch.bool, device=device)
    while bool((count < episodes).any()):
        obs, reward, terminated, truncated, _ = env.step(act(obs))
        if on_step is not None:
            on_step(env)
        active = count < episodes
        ret += torch.where(active, reward.double(), 0.0)
        length += active.long()
        horizon = length >= max_steps
        ended = active & (terminated | truncated | horizon)
        if bool(ended.any()):
            idx = ended.nonzero().squeeze(1)
            slot = count[idx]
            returns[idx, slot] = ret[idx]
            lengths[idx, slot] = length[idx]
            cut[idx, slot] = (horizon & ~(terminated | truncated))[idx]
            count[idx] += 1
            ret[idx] = 0.0
            length[idx] = 0
    returns, lengths, cut = returns[:n].cpu(), lengths[:n].cpu(), cut[:n].cpu()
    return EvalResult(returns, lengths, cut, returns.sum(1) / lengths.sum(1).double())


class Evaluate(Callback):
    """At every multiple of ``every`` run steps (default: ``eval.every``), the policy as it is then
    plays ``episodes`` episodes (``eval.episodes``) of at most ``steps`` steps (``eval.steps``),
    sampling or, with ``deterministic`` (``eval.deterministic``), acting greedily, on an evaluation
    env of its own (see the module docstring). The figures go to TensorBoard (``eval/*``), to
    ``eval.csv`` in the run folder (rewritten whole, atomically, at each evaluation) and to
    :attr:`records` (one dict per evaluation: the columns of ``eval.csv``). A resumed run keeps the
    rows of ``eval.csv`` up to its checkpoint's step and goes on evaluating at the same steps.

    ``train.py --eval-every N`` adds one (:func:`~torchsga.experiment.callbacks.builtin_callbacks`);
    ``run(config, callbacks=[Evaluate(every=1_000)])`` adds one to a run whose ``eval.every`` is 0."""

    reads_runner = False  # it reads the runner in on_step, at the steps of its own step_interval

    def __init__(self, every: int | None = None, episodes: int | None = None, steps: int | None = None,
                 deterministic: bool | None = None) -> None:
        for name, value in (("every", every), ("episodes", episodes), ("steps", steps)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"Invalid {name} value: {value!r} (expected None or an int >= 1)")
        if deterministic is not None and not isinstance(deterministic, bool):
            raise ValueError(f"Invalid deterministic value: {deterministic!r} (expected None, True or False)")
        self._given = {"every": every, "episodes": episodes, "steps": steps, "deterministic": deterministic}
        self.every = self.episodes = self.steps = 0
        self.deterministic = False
        self.records: list[dict[str, float]] = []
        self.env: Any = None
        self._path: Path | None = None

    def init_callback(self, loop: Any) -> None:
        super().init_callback(loop)
        for name, value in self._given.items():
            setattr(self, name, getattr(loop.config.eval, name) if value is None else value)
        if self.every < 1:
            raise ConfigError(f"Invalid eval_every value: {self.every!r} (an Evaluate callback needs every >= 1 or "
                              "eval.every >= 1)")

    def step_interval(self, runner: Any) -> int:
        return runner.vector_steps(self.every)

    def on_training_start(self, runner: Any) -> None:
        # every check of whether this run can be evaluated is here, before the first step (a config's
        # eval.every with a sweep is refused earlier still, by Config.validate, before the run folder
        # is claimed); on_step only evaluates
        config: Config = self.loop.config
        if config.run.sweep:
            raise ConfigError("Invalid eval_every value: an evaluation of a sweep is not supported (leave "
                              "--eval-every at 0, or evaluate the settings as runs of their own)")
        if getattr(runner, "group", None) is not None:
            raise ConfigError("Invalid eval_every value: evaluation runs in one process (leave --eval-every at 0 "
                              "under torchrun)")
        learner_policy(runner.learner)  # the learner gives the policy module evaluation acts with
        if runner.mode == "trials":
            layout = runner.layout
            if layout is None or len(layout.indices) != runner.learner.num_envs:
                raise ConfigError("Invalid eval_every value: the learner's rows do not match the run's trials")
            self.env = make_env(config, torch.device(runner.env.device), layout=layout)
        else:
            self.env = make_env(config.replace(**{"shared.num_envs": self.episodes}),
                                torch.device(runner.env.device))
        train = runner.env
        if (self.env.obs_dim, self.env.num_actions, self.env.action_dim) != (train.obs_dim, train.num_actions,
                                                                          train.action_dim):
            self.env.close()
            self.env = None
            raise ConfigError(f"Invalid eval_every value: the evaluation env built from env {config.env.id!r} does "
                              "not match the training env (a run given its own env= cannot be evaluated: leave "
                              "eval.every at 0)")
        if self.loop.run_dir is not None and runner.primary:
            self._path = self.loop.run_dir / "eval.csv"
            if self.loop.resumed:
                self.records = _read_rows(self._path, runner.steps_done)

    def on_step(self, runner: Any) -> None:
        every = self.step_interval(runner)
        if runner.step % every:
            return
        config = self.loop.config
        step = runner.steps_done
        env_seed, action_seed = evaluation_seeds(config.run.seed, step)
        layout = runner.layout if runner.mode == "trials" else None
        streams = (TrialStreams(action_seed, indices=list(layout.indices), dtype=self.env.dtype, device=self.env.device)
                   if layout is not None else
                   TrialStreams(action_seed, self.env.num_envs, dtype=self.env.dtype, device=self.env.device))
        act = learner_actor(runner.learner, self.deterministic, streams)
        if runner.mode == "trials":
            result = play_episodes(self.env, act, self.episodes, self.steps, seed=env_seed, rows=runner.n)
        else:
            result = play_episodes(self.env, act, 1, self.steps, seed=env_seed)
        figures = result.figures(per_row=runner.mode == "trials")
        record = {"step": step, "episodes": int(result.returns.numel()), **figures}
        self.records.append(record)
        if self.loop.logger is not None:
            self.loop.logger.scalars(step, {f"eval/{k}": v for k, v in figures.items()})
        if self._path is not None:
            _write_rows(self._path, self.records)

    def on_training_end(self, runner: Any, result: Any) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None
        if result is not None and self._path is not None and self._path.is_file():
            result.files["eval_csv"] = self._path


def _write_rows(path: Path, records: list[dict[str, float]]) -> None:
    with atomic_open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(EVAL_CSV_COLUMNS)
        for rec in records:
            w.writerow([int(rec["step"]), int(rec["episodes"]),
                        *(f"{rec[k]:.9g}" for k in EVAL_CSV_COLUMNS[2:])])


def _read_rows(path: Path, up_to: int) -> list[dict[str, float]]:
    """The rows of a resumed run's ``eval.csv`` up to step ``up_to`` (its checkpoint's: later rows are
    evaluated again). A file that does not parse is set aside with a warning (the run rewrites it)."""
    if not path.is_file():
        return []
    out = []
    try:
        with path.open(newline="") as fh:
            reader = csv.reader(fh)
            if tuple(next(reader, ())) != EVAL_CSV_COLUMNS:
                raise ValueError("unexpected header")
            for row in reader:
                if len(row) != len(EVAL_CSV_COLUMNS):
                    raise ValueError(f"a row of {len(row)} fields")
                rec: dict[str, float] = {"step": int(row[0]), "episodes": int(row[1])}
                rec.update({k: float(v) for k, v in zip(EVAL_CSV_COLUMNS[2:], row[2:])})
                if not all(math.isfinite(v) or math.isnan(v) for v in rec.values()):
                    raise ValueError("a value that is not a number")
                if rec["step"] <= up_to:
                    out.append(rec)
    except (ValueError, OSError, UnicodeDecodeError, csv.Error) as e:
        warnings.warn(f"torchsga: {path} does not parse ({e}); the evaluations before the resume are not kept",
                      stacklevel=2)
        return []
    return out
