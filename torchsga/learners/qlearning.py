r"""One-step Q-learning with Boltzmann exploration, tabular and linear (Kimura et al. 1997, 4.2.2).

Both learners keep ``K`` independent trials as one tensor with ``K`` first and share the
Boltzmann core (:class:`BoltzmannSchedule`, :func:`boltzmann_probs`, inverse-CDF sampling from
one uniform per trial and step).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from torchsga._per_agent import PerAgent, add_scaled_, check_per_agent, finite, per_agent
from torchsga._primitives import DrawSource, categorical_sample
from torchsga.checks import check_device, check_dtype, check_float, check_positive_int, is_real
from torchsga.learners.base import Learner, check_draws, check_obs, make_streams
from torchsga.learners.registry import BuildContext, number_range, register_learner, setting
from torchsga.policies import CategoricalPolicy

__all__ = ["BoltzmannSchedule", "boltzmann_probs", "TabularQLearner", "LinearQLearner", "linear_categorical"]


@dataclass(frozen=True, eq=False)
class BoltzmannSchedule:
    r"""The temperature schedule :math:`\mathrm{temp}(step) = \mathrm{numerator} / (\mathrm{offset} + step)`.

    The paper's default is ``BoltzmannSchedule(1000, 100)``; its other try (section 4.3 (2)) is
    ``BoltzmannSchedule(10000, 1000)``. ``step`` is the learner's count of ``learn`` calls, so the
    first action is drawn at ``temp = numerator / offset`` (10 by default).

    Args:
        numerator: the scale, a finite number > 0, or a ``[K]`` tensor of them, one per trial
            (kept as a checked float64 copy; the schedule then gives a float64 ``[K]`` temperature,
            entry ``k`` the number ``numerator[k] / (offset + step)`` would give).
        offset: a finite number > 0, shared by all trials.
    """

    numerator: PerAgent = 1000.0
    offset: float = 100.0

    def __post_init__(self) -> None:
        finite_positive = "a finite number > 0"
        object.__setattr__(self, "numerator", check_per_agent("numerator", self.numerator,
                                                              lambda v: finite(v) & (v > 0), finite_positive,
                                                              what="trial"))
        object.__setattr__(self, "offset", check_float(self.offset, "offset", min=0.0, min_open=True))

    def __call__(self, step: int) -> PerAgent:
        return self.numerator / (self.offset + step)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, BoltzmannSchedule):
            return NotImplemented
        a, b = self.numerator, other.numerator
        same = torch.equal(a, b) if isinstance(a, Tensor) and isinstance(b, Tensor) else (
            not isinstance(a, Tensor) and not isinstance(b, Tensor) and a == b)
        return same and self.offset == other.offset

    def __hash__(self) -> int:
        a = self.numerator
        return hash((tuple(a.tolist()) if isinstance(a, Tensor) else a, self.offset))


def boltzmann_probs(q: Tensor, temp: PerAgent) -> Tensor:
    r"""``softmax(q / temp)`` over the last dimension, computed as ``softmax((q - max q) / temp)``
    so that large values of ``q`` or a small ``temp`` never overflow (``q / temp`` alone can).
    ``temp`` is a number, or a ``[K]`` tensor along ``q``'s first dimension (one per trial)."""
    return torch.softmax((q - q.amax(-1, keepdim=True)).div_(per_agent(temp, q)), -1)


class _BoltzmannQLearner(Learner):
    """The part shared by tabular and linear Q-learning: validation, Boltzmann acting, the update.

    Subclasses say how an observation becomes features (``_features``), how features give
    ``Q(., X)`` (``_q``) and how the taken action's value moves (``_add``).
    """

    _table_key: str

    def __init__(
        self, obs_dim: int, n_trials: int, *, num_actions: int = 4, alpha: PerAgent = 0.4, gamma: PerAgent = 0.9,
        temperature: BoltzmannSchedule | Callable[[int], float] | float = BoltzmannSchedule(),
        seed: int | None = None, device: torch.device | str | None = None, dtype: torch.dtype | None = None,
        draws: DrawSource | None = None, first_index: int = 0,
    ) -> None:
        who = type(self).__name__
        obs_dim, n_trials = check_positive_int(obs_dim, "obs_dim"), check_positive_int(n_trials, "n_trials")
        num_actions = check_positive_int(num_actions, "num_actions")
        where = check_device(device, available=True, allow_none=True)  # "cuda" -> the concrete cuda:0 of the table
        per_trial = dict(n=n_trials, device=where, what="trial")
        alpha = check_per_agent("alpha", alpha, lambda v: finite(v) & (v > 0), "a finite number > 0", **per_trial)
        gamma = check_per_agent("gamma", gamma, lambda v: (v >= 0) & (v < 1), "a number in [0, 1)", **per_trial)
        if isinstance(temperature, BoltzmannSchedule) and isinstance(temperature.numerator, Tensor):
            check_per_agent("numerator", temperature.numerator, lambda v: v > 0, "a finite number > 0", **per_trial)
        if is_real(temperature):
            if not math.isfinite(temperature) or temperature <= 0:
                raise ValueError(
                    f"Invalid temperature value: {temperature!r} (expected a number > 0, a "
                    "BoltzmannSchedule, or a callable step -> temperature)"
                )
            temperature = _Constant(float(temperature))
        elif not callable(temperature):
            raise TypeError(
                f"Invalid temperature value: {temperature!r} (expected a number > 0, a "
                "BoltzmannSchedule, or a callable step -> temperature)"
            )
        dtype = check_dtype(torch.get_default_dtype() if dtype is None else dtype, floating=True)
        self.obs_dim, self.n_trials, self.num_actions = obs_dim, n_trials, num_actions
        self.alpha, self.gamma = (x if isinstance(x, Tensor) else float(x) for x in (alpha, gamma))
        self.temperature = temperature
        self.streams = make_streams(seed, self.n_trials, first_index, dtype=dtype, device=device)
        self.draws = check_draws(draws, who)
        self.table = torch.zeros(self.n_trials, self.obs_dim, self.num_actions, device=device, dtype=dtype)
        self.step = 0
        self._rows = torch.arange(self.n_trials, device=self.table.device)
        self._last: tuple[Tensor, Tensor] | None = None  # (features of X_t, a_t) between act and learn
        # (a copy of X_{t+1}, its features) from learn: act(X_{t+1}) reuses the features where its
        # observation equals the copy, so the one-hot check (~135 us for K=100, 64 cells) runs once
        # per step; comparing with the copy costs ~10 us and holds whatever happened to the tensor
        self._next: tuple[Tensor, Tensor] | None = None

    # ---- what the subclasses define -----------------------------------------------------------

    def _features(self, obs: Tensor) -> Tensor:
        raise NotImplementedError

    def _q(self, feats: Tensor) -> Tensor:
        """``Q(., X)`` for every trial, ``[K, num_actions]``."""
        raise NotImplementedError

    def _add(self, feats: Tensor, action: Tensor, step: Tensor) -> None:
        """Move ``Q(a_t, X_t)`` by ``step`` ``[K]`` (already scaled by alpha)."""
        raise NotImplementedError

    # ---- the learner interface ----------------------------------------------------------------

    def current_temperature(self) -> PerAgent:
        """``temperature(step)`` for the next action: a finite number > 0, or a ``[K]`` tensor of
        them (one per trial, e.g. a :class:`BoltzmannSchedule` with a ``[K]`` numerator); checked."""
        temp = self.temperature(self.step)
        if isinstance(self.temperature, BoltzmannSchedule) and isinstance(temp, Tensor):
            return temp  # numerator (checked, [K] on this device) / (offset + step): finite and > 0
        if isinstance(temp, Tensor) and temp.ndim == 1:
            try:
                return check_per_agent("temperature", temp, lambda v: finite(v) & (v > 0), "a finite number > 0",
                                       n=self.n_trials, device=self.table.device, what="trial")
            except (TypeError, ValueError) as e:
                raise ValueError(f"{e}: the schedule gave it at step {self.step}") from None
        if not is_real(temp) or not math.isfinite(temp) or temp <= 0:
            raise ValueError(
                f"Invalid temperature value: the schedule gave {temp!r} at step {self.step} "
                "(expected a finite number > 0, or a [K] tensor of them)"
            )
        return float(temp)

    def action_probs(self, obs: Tensor) -> Tensor:
        return boltzmann_probs(self._q(self._features(obs)), self.current_temperature())

    def _features_cached(self, obs: Tensor) -> Tensor:
        cached = self._next
        if (cached is not None and isinstance(obs, Tensor) and obs.shape == cached[0].shape
                and obs.dtype == cached[0].dtype and obs.device == cached[0].device and torch.equal(obs, cached[0])):
            return cached[1]
        return self._features(obs)

    def act(self, obs: Tensor) -> Tensor:
        feats = self._features_cached(obs)
        action = categorical_sample(boltzmann_probs(self._q(feats), self.current_temperature()), self.randomness)
        self._last = (feats, action)
        return action

    def learn(self, reward: Tensor, next_obs: Tensor, terminated: Tensor | None = None,
              truncated: Tensor | None = None) -> None:
        """``dQ = r + gamma max_u Q(u, X') - Q(a, X)`` (no bootstrap where ``terminated``);
        truncation bootstraps from ``next_obs`` like any other step."""
        if self._last is None:
            raise RuntimeError(f"{type(self).__name__}.learn() called before act(): act on X_t first")
        feats, action = self._last
        reward = _check_per_trial(reward, self.n_trials, "reward", type(self).__name__).to(self.table.dtype)
        next_feats = self._features(next_obs)
        next_max = self._q(next_feats).amax(-1)
        if terminated is not None:
            terminated = _check_per_trial(terminated, self.n_trials, "terminated", type(self).__name__)
            next_max = next_max.masked_fill(terminated.to(torch.bool), 0.0)
        q_taken = self._q(feats).gather(-1, action[:, None]).squeeze(-1)
        delta = add_scaled_(reward.clone(), next_max, self.gamma).sub_(q_taken)  # r + gamma max Q' - Q
        self._add(feats, action, delta.mul_(per_agent(self.alpha, delta)))
        self._last = None
        self._next = (next_obs.clone(), next_feats)
        self.step += 1

    def metrics(self, obs: Tensor) -> dict[str, Tensor]:
        p = self.action_probs(obs)
        return {
            "entropy": -(p * p.clamp_min(1e-30).log()).sum(-1),
            "q_norm": self.table.reshape(self.n_trials, -1).norm(dim=-1),
            "q_max": self._q(self._features(obs)).amax(-1),
            "temperature": torch.as_tensor(self.current_temperature(), dtype=p.dtype, device=p.device)
            .expand(self.n_trials).clone(),
        }

    def parameters_per_trial(self) -> dict[str, Tensor]:
        return {self._table_key: self.table}

    def policy_module(self) -> nn.Module:
        r"""The Boltzmann policy of the next action: a linear
        :class:`~torchsga.policies.CategoricalPolicy` without bias (``n_agents=K``) whose weight is
        :math:`Q / \mathrm{temp}` at the current temperature, so that its logits are
        :math:`Q(\cdot, X) / \mathrm{temp}` (tabular: on one-hot cells) and its probabilities
        :meth:`action_probs` (to rounding: :func:`boltzmann_probs` subtracts the max first)."""
        return linear_categorical(self.table / per_agent(self.current_temperature(), self.table))

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {self._table_key: self.table.clone(), "step": self.step,
                                 "streams": self.streams.state_dict()}
        if self._last is not None:  # a checkpoint taken between act and learn
            state["last_features"], state["last_action"] = (t.clone() for t in self._last)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        table = state[self._table_key]
        if table.shape != self.table.shape:
            raise ValueError(
                f"Invalid state for {type(self).__name__}: {self._table_key} has shape {tuple(table.shape)}, "
                f"expected {tuple(self.table.shape)}"
            )
        self.table.copy_(table)
        self.step = int(state["step"])
        self.streams.load_state_dict(state["streams"])
        self._last = self._next = None
        if "last_action" in state:
            self._last = (state["last_features"].to(self.table.device), state["last_action"].to(self.table.device))

    def after_external_steps(self, n: int) -> None:
        self.step += n
        self._last = self._next = None


class TabularQLearner(_BoltzmannQLearner):
    r"""Tabular one-step Q-learning (Watkins) with Boltzmann exploration, ``K`` trials at once.

    Section 4.2.2 (1) of H. Kimura, K. Miyazaki and S. Kobayashi, "Reinforcement Learning in
    POMDPs with Function Approximation", ICML 1997. With the cell :math:`X_t` (the index of the
    one-hot observation), the action :math:`a_t` and the reward :math:`r_t`:

    .. math::
        \begin{aligned}
            \pi(a \mid X) &= \frac{\exp(Q(a, X)/\mathrm{temp})}{\sum_u \exp(Q(u, X)/\mathrm{temp})},
                \qquad \mathrm{temp} = \mathrm{temperature}(step) \\
            \Delta Q &= r_t + \gamma \max_{u} Q(u, X_{t+1}) - Q(a_t, X_t) \\
            Q(a_t, X_t) &\leftarrow Q(a_t, X_t) + \alpha\, \Delta Q
        \end{aligned}

    ===========  =====================  ===================================================
    symbol       shape                  meaning
    ===========  =====================  ===================================================
    ``obs``      ``[K, obs_dim]``       one-hot cells (what the crawler and POMDPEnv emit)
    ``table``    ``[K, obs_dim, A]``    ``Q(a, X)`` per trial, stored ``[trial, X, a]``; 0 at start
    ``act``      -> ``[K]`` long        action index ``a = 2 y1 + y2`` for the crawler
    ===========  =====================  ===================================================

    Args:
        obs_dim: number of cells.
        n_trials: ``K``.
        num_actions: ``A`` (4: the crawler's ``(y1, y2)`` pairs).
        alpha: learning rate, a finite number > 0 (the paper's 0.4), or a ``[K]`` tensor of them,
            one per trial (on the table's device; trial ``k`` uses ``alpha[k]``, with the bits a
            run with the number ``alpha[k]`` gives).
        gamma: discount in ``[0, 1)`` (the paper's 0.9), or a ``[K]`` tensor of them, as ``alpha``.
        temperature: a :class:`BoltzmannSchedule` (default ``1000 / (100 + step)``; its numerator
            may be a ``[K]`` tensor, one scale per trial), any callable ``step -> temp`` (a number,
            or a ``[K]`` tensor), or a constant number > 0. ``step`` counts ``learn`` calls from 0.
        seed: seeds the learner's per-trial streams (action draws); ``None`` draws fresh entropy.
        first_index: the global index of trial 0 (its stream is that index's, see
            :class:`~torchsga._primitives.TrialStreams`).
        device, dtype: of the table (default CPU and the default dtype).
        draws: ``None``, or a draw source that replaces the streams for the action draws
            (:class:`~torchsga.learners.Learner`).

    Notes (choices the paper leaves open):
        * ``Q`` starts at 0 for every pair.
        * Each action is drawn by inverse CDF from one uniform per trial, ``rand([K, 1])``.
        * ``learn(..., terminated)``: no bootstrap where ``terminated``; ``truncated`` bootstraps
          from ``next_obs`` (the final observation of the ended episode) as usual.
        * A non-one-hot observation (continuous readings, a wrong width) raises ``ValueError``.
        * Differences from the paper: none in the update or the action choice. The
          ``terminated`` handling and the other schedules are additions (the crawler never
          terminates).
    """

    _table_key = "q"

    # features: the row k * obs_dim + X of each trial's cell in the table viewed as [K * obs_dim, A]

    @functools.cached_property
    def _row_offset(self) -> Tensor:
        return self._rows * self.obs_dim

    def _features(self, obs: Tensor) -> Tensor:
        return one_hot_index(obs, self.n_trials, self.obs_dim, type(self).__name__).add_(self._row_offset)

    def _q(self, flat: Tensor) -> Tensor:
        return self.table.view(-1, self.num_actions).index_select(0, flat)

    def _add(self, flat: Tensor, action: Tensor, step: Tensor) -> None:
        self.table.view(-1, self.num_actions).index_put_((flat, action), step, accumulate=True)


class LinearQLearner(_BoltzmannQLearner):
    r"""One-step Q-learning with a linear Q-function, for continuous observations (section 4.2.2 (2)).

    .. math::
        \begin{aligned}
            Q(a, X) &= \textstyle\sum_i x_i\, w_{ia} \\
            \Delta Q &= r_t + \gamma \max_{u} Q(u, X_{t+1}) - Q(a_t, X_t) \\
            w_{ia} &\leftarrow w_{ia} + \alpha\, \Delta Q\, x_i(t) \qquad \text{for } a = a_t
                \text{ only } (\partial Q(a_t, X_t)/\partial w_{ia} = x_i \text{ there, 0 elsewhere})
        \end{aligned}

    Actions are drawn from the same Boltzmann distribution as :class:`TabularQLearner`. On
    one-hot inputs the two learners coincide exactly.

    ===========  =====================  ===================================================
    symbol       shape                  meaning
    ===========  =====================  ===================================================
    ``obs``      ``[K, obs_dim]``       features :math:`x_i`, e.g. the crawler's ``(u1, u2, 1)``
    ``table``    ``[K, obs_dim, A]``    :math:`w_{ia}` per trial; 0 at start
    ===========  =====================  ===================================================

    Arguments and notes as for :class:`TabularQLearner` (``obs_dim`` is the input size). The
    paper does not give the initial weights; they start at 0.
    """

    _table_key = "weight"

    def _features(self, obs: Tensor) -> Tensor:
        check_obs(obs, self.n_trials, self.obs_dim, type(self).__name__)
        return obs.to(self.table.dtype, copy=True)  # kept until learn: never alias the caller's tensor

    def _q(self, x: Tensor) -> Tensor:
        return torch.bmm(x.unsqueeze(1), self.table).squeeze(1)

    def _add(self, x: Tensor, action: Tensor, step: Tensor) -> None:
        # w[k, :, a_k] += step_k * x_k
        self.table[self._rows, :, action] += step[:, None] * x


def linear_categorical(weight: Tensor) -> nn.Module:
    """A linear :class:`~torchsga.policies.CategoricalPolicy` without bias, one agent per row of
    ``weight`` ``[K, obs_dim, A]`` (logits ``x W``), holding a copy of ``weight``."""
    K, X, A = weight.shape
    policy = CategoricalPolicy(X, A, (), n_agents=K, bias=False, device=weight.device, dtype=weight.dtype,
                               generator=torch.Generator(device=weight.device))  # overwritten: no global RNG
    with torch.no_grad():
        policy.net[0].weight.copy_(weight)
    return policy


def one_hot_index(obs: Tensor, n_trials: int, obs_dim: int, who: str) -> Tensor:
    """The cell index of each row of a one-hot ``[K, obs_dim]`` observation, ``[K]`` long.

    Raises ``ValueError`` unless every row has exactly one non-zero entry and it equals 1.
    """
    if not isinstance(obs, Tensor) or obs.shape != (n_trials, obs_dim):
        got = f"shape {tuple(obs.shape)}" if isinstance(obs, Tensor) else type(obs).__name__
        raise ValueError(
            f"Invalid obs for {who}: expected one-hot cell observations of shape [{n_trials}, {obs_dim}] "
            f"(trials, cells), got {got}"
        )
    idx = obs.argmax(-1)
    # obs is one-hot exactly when it equals the one-hot of its argmax (4 tensor ops, one sync)
    if not torch.equal(obs, torch.zeros_like(obs).scatter_(-1, idx[:, None], 1)):
        ok = (obs.count_nonzero(-1) == 1) & (obs.gather(-1, idx[:, None]).squeeze(-1) == 1)
        bad = int((~ok).nonzero()[0, 0])
        raise ValueError(
            f"Invalid obs for {who}: expected one-hot cell observations (one 1 per row, zeros elsewhere), "
            f"got row {bad} = {obs[bad].tolist()} in a tensor of shape {tuple(obs.shape)}; encode continuous "
            "readings as cells first (e.g. Crawler(observation=k))"
        )
    return idx


class _Constant:
    """A constant temperature; a class (not a lambda) so a learner stays picklable."""

    def __init__(self, value: float) -> None:
        self.value = value

    def __call__(self, step: int) -> float:
        return self.value

    def __repr__(self) -> str:
        return f"{self.value!r}"


def _check_per_trial(x: Any, n_trials: int, arg: str, who: str) -> Tensor:
    if not isinstance(x, Tensor) or x.shape != (n_trials,):
        got = f"shape {tuple(x.shape)}" if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"Invalid {arg} for {who}: expected a [{n_trials}] tensor (one per trial), got {got}")
    return x


# ---- registration: the learner "q" (torchsga.learners.registry) --------------------------------------------------

@dataclass
class QConfig:
    """[q]: Q-learning (section 4.2.2); applies to learner 'q'."""

    alpha: float = setting(0.4, "Q-learning rate alpha", number_range(0, None), alias="q_alpha")
    gamma: float = setting(0.9, "Q-learning discount gamma", number_range(0, 1, high_open=True), alias="q_gamma")
    temp_numerator: float = setting(1000.0, "Boltzmann temperature temp = numerator / (offset + step)",
                                    number_range(0, None, low_open=True), alias="q_temp_numerator")
    temp_offset: float = setting(100.0, "Boltzmann temperature offset (see --q.temp-numerator)",
                                 number_range(0, None, low_open=True), alias="q_temp_offset")


def discrete_actions(config: Any, env: Any, learner: str) -> int:
    """The env's number of actions; a ValueError naming ``learner`` where its actions are continuous."""
    if env.num_actions is None:
        raise ValueError(f"Invalid learner value: {learner!r} needs discrete actions; {config.env.id} has "
                         "continuous ones (use learner sga)")
    return env.num_actions


def _build(config: Any, env: Any, ctx: BuildContext) -> _BoltzmannQLearner:
    """Tabular on one-hot observations, linear in the observation otherwise."""
    A = discrete_actions(config, env, "q")
    cls = TabularQLearner if getattr(env, "one_hot_obs", False) else LinearQLearner
    temperature = BoltzmannSchedule(ctx.value("q.temp_numerator"), config.q.temp_offset)
    return cls(env.obs_dim, env.num_envs, num_actions=A, alpha=ctx.value("q.alpha"), gamma=ctx.value("q.gamma"),
               temperature=temperature, seed=ctx.seeds["learner"], device=ctx.device, dtype=ctx.dtype,
               first_index=ctx.first_index)


def _memory(config: Any, obs_dim: int, num_actions: int | None, action_dim: int | None) -> int:
    """Per trial: one ``[obs_dim, A]`` table."""
    return (num_actions or 0) * obs_dim * (8 if config.run.dtype == "float64" else 4)


register_learner("q", _build, sections={"q": QConfig}, sweepable=("q.alpha", "q.gamma", "q.temp_numerator"),
                 step_size="q.alpha", memory=_memory,
                 description="q (Q-learning: tabular on one-hot observations, linear otherwise)")
