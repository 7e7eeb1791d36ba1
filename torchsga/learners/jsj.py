r"""The JSJ method: Monte-Carlo policy evaluation and incremental policy improvement
(Jaakkola, Singh & Jordan 1994, as implemented in Kimura et al. 1997, section 4.2.3)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from torchsga._per_agent import PerAgent, check_per_agent, finite, per_agent
from torchsga._primitives import DrawSource, categorical_sample
from torchsga.checks import check_device, check_dtype, check_positive_int
from torchsga.learners.base import Learner, check_draws, make_streams
from torchsga.learners.qlearning import _check_per_trial, discrete_actions, linear_categorical, one_hot_index
from torchsga.learners.registry import BuildContext, number_range, register_learner, setting

__all__ = ["JSJLearner"]

_STATE_KEYS = ("k_xa", "k_x", "beta_xa", "beta_x", "q", "v", "weights", "reward_mean")


class JSJLearner(Learner):
    r"""Policy improvement on Monte-Carlo estimates of :math:`Q(X, a)` and :math:`V(X)` under
    the average-reward criterion, ``K`` trials at once.

    Section 4.2.3 of H. Kimura, K. Miyazaki and S. Kobayashi, "Reinforcement Learning in POMDPs
    with Function Approximation", ICML 1997, after T. Jaakkola, S. Singh and M. Jordan,
    "Reinforcement Learning Algorithm for Partially Observable Markov Decision Problems",
    NIPS 7, 1994. At step :math:`t` the agent sees the cell :math:`X_t`, draws
    :math:`a_t \sim \pi(\cdot \mid X_t)`, receives :math:`r_t` and updates (:math:`\gamma_t` is
    ``gamma_t``, fixed):

    .. math::
        \begin{aligned}
            k_t(X_t, a_t) &= k_{t-1}(X_t, a_t) + 1, \qquad k_t(X_t) = k_{t-1}(X_t) + 1,
                \qquad \bar r_t = \tfrac{1}{t+1} \textstyle\sum_{s=0}^{t} r_s \\
            \intertext{for the visited pair :math:`(X, a) = (X_t, a_t)`:}
            \beta_t(X, a) &= \bigl(1 - \tfrac{1}{k_t(X, a)}\bigr)\, \gamma_t\, \beta_{t-1}(X, a) + \tfrac{1}{k_t(X, a)} \\
            Q_t(X, a) &= \bigl(1 - \tfrac{1}{k_t(X, a)}\bigr)\, Q_{t-1}(X, a) + \beta_t(X, a)\,(r_t - \bar r_t) \\
            \intertext{for every other pair:}
            \beta_t(X, a) &= \gamma_t\, \beta_{t-1}(X, a), \qquad
                Q_t(X, a) = Q_{t-1}(X, a) + \beta_t(X, a)\,(r_t - \bar r_t) \\
            \intertext{for the visited observation :math:`X = X_t`:}
            \beta_t(X) &= \bigl(1 - \tfrac{1}{k_t(X)}\bigr)\, \gamma_t\, \beta_{t-1}(X) + \tfrac{1}{k_t(X)} \\
            V_t(X) &= \bigl(1 - \tfrac{1}{k_t(X)}\bigr)\, V_{t-1}(X) + \beta_t(X)\,(r_t - \bar r_t) \\
            \intertext{for every other observation:}
            \beta_t(X) &= \gamma_t\, \beta_{t-1}(X), \qquad V_t(X) = V_{t-1}(X) + \beta_t(X)\,(r_t - \bar r_t) \\
            \intertext{then the policy improvement at :math:`X_t`:}
            a^* &= \operatorname{argmax}_a \bigl[Q_t(X_t, a) - V_t(X_t)\bigr], \qquad
            w(X_t, a^*) \leftarrow w(X_t, a^*) + \mathrm{increment}, \qquad
            w(X_t, \cdot) \leftarrow \frac{w(X_t, \cdot)}{\sum_a w(X_t, a)}
        \end{aligned}

    and :math:`\pi(a \mid X) = w(X, a) / \sum_u w(X, u)`, with :math:`w = 1/A` (0.25 for the
    crawler's four actions) and :math:`k = \beta = Q = V = 0` at the start.

    ===============  ==================  ===================================================
    symbol           shape               meaning
    ===============  ==================  ===================================================
    ``obs``          ``[K, obs_dim]``    one-hot cells :math:`X`
    ``k_xa``         ``[K, X, A]``       visit counts :math:`k_t(X, a)` (int64)
    ``k_x``          ``[K, X]``          visit counts :math:`k_t(X)` (int64)
    ``beta_xa``      ``[K, X, A]``       traces :math:`\beta_t(X, a)`
    ``beta_x``       ``[K, X]``          traces :math:`\beta_t(X)`
    ``q``            ``[K, X, A]``       :math:`Q_t(X, a)`
    ``v``            ``[K, X]``          :math:`V_t(X)`
    ``weights``      ``[K, X, A]``       :math:`w(X, a)`; each row sums to 1, so it is :math:`\pi`
    ``reward_mean``  ``[K]``             :math:`\bar r_t`
    ===============  ==================  ===================================================

    Args:
        obs_dim: number of cells ``X``.
        n_trials: ``K``.
        num_actions: ``A`` (4: the crawler's ``(y1, y2)`` pairs, ``a = 2 y1 + y2``).
        gamma_t: the trace discount :math:`\gamma_t`, fixed, in ``[0, 1]`` (the paper's 0.95), or a
            ``[K]`` tensor of them, one per trial (on the estimates' device; trial ``k`` uses
            ``gamma_t[k]``, with the bits a run with the number ``gamma_t[k]`` gives).
        increment: added to the best action's weight each step, a finite number > 0 (0.005), or a
            ``[K]`` tensor of them, as ``gamma_t``.
        seed: seeds the learner's per-trial streams (action draws); ``None`` draws fresh entropy.
        first_index: the global index of trial 0 (its stream is that index's, see
            :class:`~torchsga._primitives.TrialStreams`).
        device, dtype: of the estimates (default CPU and the default dtype).
        draws: ``None``, or a draw source that replaces the streams for the action draws
            (:class:`~torchsga.learners.Learner`).

    Notes (choices the paper leaves open):
        * The branch for :math:`Q, \beta(X, a)` is chosen by the pair, :math:`(X, a) = (X_t, a_t)`;
          the branch for :math:`V, \beta(X)` by the observation alone, :math:`X = X_t` (the paper
          writes both under "when :math:`a_t = a`"; a per-:math:`X` quantity is visited when
          :math:`X` is).
        * :math:`k_t` counts the current visit, so a first visit sets :math:`\beta = 1` and
          :math:`Q = r_t - \bar r_t`.
        * :math:`\bar r_t` is the per-trial mean of :math:`r_0, \dots, r_t`, *including* the
          current reward (so :math:`r_0 - \bar r_0 = 0`).
        * The improvement is applied at :math:`X_t` only (the observation whose pair was just
          evaluated), every step, whatever the sign of :math:`\max_a [Q - V]`; ties go to the
          first index. :math:`V(X_t)` is the same for every :math:`a`, so it does not change the
          argmax: it is evaluated as the paper states and reported by :meth:`metrics`
          (``advantage`` = :math:`\max_a Q(X, a) - V(X)`).
        * Only the improved row is renormalized (every other row already sums to 1).
        * Episode ends (``terminated | truncated``): the traces :math:`\beta` of those trials are
          zeroed after the step's update, so the next episode's rewards are not credited to the
          last one's pairs; counts, estimates, :math:`\bar r` and weights are kept. The method is
          defined for continuing tasks, where this never happens.
        * Each action is drawn by inverse CDF from one uniform per trial, ``rand([K, 1])``.
    """

    def __init__(
        self, obs_dim: int, n_trials: int, *, num_actions: int = 4, gamma_t: PerAgent = 0.95, increment: PerAgent = 0.005,
        seed: int | None = None, device: torch.device | str | None = None, dtype: torch.dtype | None = None,
        draws: DrawSource | None = None, first_index: int = 0,
    ) -> None:
        X, K = check_positive_int(obs_dim, "obs_dim"), check_positive_int(n_trials, "n_trials")
        A = check_positive_int(num_actions, "num_actions")
        per_trial = dict(n=K, device=check_device(device, available=True, allow_none=True), what="trial")
        gamma_t = check_per_agent("gamma_t", gamma_t, lambda v: (v >= 0) & (v <= 1), "a number in [0, 1]", **per_trial)
        increment = check_per_agent("increment", increment, lambda v: finite(v) & (v > 0), "a finite number > 0",
                                    **per_trial)
        dtype = check_dtype(torch.get_default_dtype() if dtype is None else dtype, floating=True)
        self.obs_dim, self.n_trials, self.num_actions = X, K, A
        self.gamma_t, self.increment = (x if isinstance(x, Tensor) else float(x) for x in (gamma_t, increment))
        self.streams = make_streams(seed, K, first_index, dtype=dtype, device=device)
        self.draws = check_draws(draws, "JSJLearner")
        kw = dict(device=device, dtype=dtype)
        self.k_xa = torch.zeros(K, X, A, device=device, dtype=torch.long)
        self.k_x = torch.zeros(K, X, device=device, dtype=torch.long)
        self.beta_xa = torch.zeros(K, X, A, **kw)
        self.beta_x = torch.zeros(K, X, **kw)
        self.q = torch.zeros(K, X, A, **kw)
        self.v = torch.zeros(K, X, **kw)
        self.weights = torch.full((K, X, A), 1.0 / A, **kw)
        self.reward_mean = torch.zeros(K, **kw)
        self._increment = torch.as_tensor(self.increment, **kw).expand(K).reshape(K, 1).clone()
        self.step = 0
        self._rows = torch.arange(K, device=self.q.device)
        self._row_offset = self._rows * X  # row k * X + X_t of the [K * X, A] views
        self._last: tuple[Tensor, Tensor] | None = None  # (X_t, a_t) between act and learn

    def _cells(self, obs: Tensor) -> Tensor:
        return one_hot_index(obs, self.n_trials, self.obs_dim, "JSJLearner")

    def _rows_at(self, table: Tensor, x: Tensor) -> Tensor:
        """``table[k, x[k]]`` for every trial, ``[K, A]`` (one index_select on the flat view)."""
        return table.view(-1, self.num_actions).index_select(0, x + self._row_offset)

    def action_probs(self, obs: Tensor) -> Tensor:
        return self._rows_at(self.weights, self._cells(obs))

    def act(self, obs: Tensor) -> Tensor:
        x = self._cells(obs)
        action = categorical_sample(self._rows_at(self.weights, x), self.randomness)
        self._last = (x, action)
        return action

    def learn(self, reward: Tensor, next_obs: Tensor, terminated: Tensor | None = None,
              truncated: Tensor | None = None) -> None:
        """One evaluation step for ``(X_t, a_t, r_t)`` and one improvement step at ``X_t``.

        ``next_obs`` is not needed by the method (it is a Monte-Carlo method); it is accepted for
        the common interface and not read.
        """
        if self._last is None:
            raise RuntimeError("JSJLearner.learn() called before act(): act on X_t first")
        x, a = self._last
        K, A = self.n_trials, self.num_actions
        r = _check_per_trial(reward, K, "reward", "JSJLearner").to(self.q.dtype)

        self.step += 1
        self.reward_mean.add_(r - self.reward_mean, alpha=1.0 / self.step)
        delta = (r - self.reward_mean)[:, None]  # [K, 1]: r_t - rbar_t

        # (X, a) pairs, flattened to [K, X*A]; i = the visited pair
        i = (x * A + a)[:, None]
        self._evaluate(self.k_xa.view(K, -1), self.beta_xa.view(K, -1), self.q.view(K, -1), i, delta, self.gamma_t)
        # observations [K, X]; the visited one is X_t
        self._evaluate(self.k_x, self.beta_x, self.v, x[:, None], delta, self.gamma_t)

        # policy improvement at X_t; V(X_t) is the same for every a, written out as the paper does
        flat = x + self._row_offset
        adv = self.q.view(-1, A).index_select(0, flat).sub_(self.v.gather(1, x[:, None]))  # [K, A]
        best = adv.argmax(-1, keepdim=True)  # first index on ties
        w = self.weights.view(-1, A).index_select(0, flat).scatter_add_(1, best, self._increment)
        self.weights.view(-1, A).index_copy_(0, flat, w.div_(w.sum(-1, keepdim=True)))

        done = _done(terminated, truncated, K)
        if done is not None:  # masked in place without asking done.any(): no device sync
            self.beta_xa.masked_fill_(done[:, None, None], 0.0)
            self.beta_x.masked_fill_(done[:, None], 0.0)
        self._last = None

    @staticmethod
    def _evaluate(k: Tensor, beta: Tensor, est: Tensor, i: Tensor, delta: Tensor, gamma: PerAgent) -> None:
        """The two branches on ``[K, N]`` tensors, in place; ``i`` ``[K, 1]`` the visited entry;
        ``gamma`` a number or ``[K]``."""
        k.scatter_add_(1, i, torch.ones_like(i))
        c = k.gather(1, i).to(beta.dtype).reciprocal_()  # 1 / k_t at the visited entry
        keep = 1.0 - c  # 1 - 1/k_t
        est_prev = est.gather(1, i)
        # every other entry: beta = gamma beta_prev; est = est_prev + beta (r - rbar)
        beta.mul_(per_agent(gamma, beta))
        est.addcmul_(beta, delta)
        # the visited entry: beta = (1 - 1/k) (gamma beta_prev) + 1/k; est = (1 - 1/k) est_prev + beta (r - rbar)
        beta_vis = beta.gather(1, i).mul_(keep).add_(c)
        beta.scatter_(1, i, beta_vis)
        est.scatter_(1, i, est_prev.mul_(keep).addcmul_(beta_vis, delta))

    def metrics(self, obs: Tensor) -> dict[str, Tensor]:
        x = self._cells(obs)
        p = self._rows_at(self.weights, x)
        return {
            "entropy": -(p * p.clamp_min(1e-30).log()).sum(-1),
            "q_norm": self.q.reshape(self.n_trials, -1).norm(dim=-1),
            "advantage": self._rows_at(self.q, x).amax(-1) - self.v[self._rows, x],
            "reward_mean": self.reward_mean.clone(),
        }

    def parameters_per_trial(self) -> dict[str, Tensor]:
        return {"weights": self.weights, "q": self.q, "v": self.v}

    def policy_module(self) -> nn.Module:
        r"""The stochastic table policy :math:`\pi(a \mid X) = w(X, a)`: a linear
        :class:`~torchsga.policies.CategoricalPolicy` without bias (``n_agents=K``) whose weight is
        :math:`\ln w`, so that on a one-hot cell its probabilities are the row :math:`w(X, \cdot)`
        (to rounding; a weight that has underflowed to 0 counts as the dtype's smallest normal number,
        so that the logits stay finite)."""
        return linear_categorical(self.weights.clamp_min(torch.finfo(self.weights.dtype).tiny).log())

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {key: getattr(self, key).clone() for key in _STATE_KEYS}
        state["step"] = self.step
        state["streams"] = self.streams.state_dict()
        if self._last is not None:  # a checkpoint taken between act and learn
            state["last_obs_index"], state["last_action"] = (t.clone() for t in self._last)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for key in _STATE_KEYS:
            mine = getattr(self, key)
            if state[key].shape != mine.shape:
                raise ValueError(
                    f"Invalid state for JSJLearner: {key} has shape {tuple(state[key].shape)}, "
                    f"expected {tuple(mine.shape)}"
                )
        for key in _STATE_KEYS:
            getattr(self, key).copy_(state[key])
        self.step = int(state["step"])
        self.streams.load_state_dict(state["streams"])
        self._last = None
        if "last_action" in state:
            self._last = (state["last_obs_index"].to(self.q.device), state["last_action"].to(self.q.device))

    def after_external_steps(self, n: int) -> None:
        self.step += n
        self._last = None


def _done(terminated: Tensor | None, truncated: Tensor | None, n_trials: int) -> Tensor | None:
    flags = [
        _check_per_trial(f, n_trials, arg, "JSJLearner").to(torch.bool)
        for arg, f in (("terminated", terminated), ("truncated", truncated)) if f is not None
    ]
    if not flags:
        return None
    return flags[0] if len(flags) == 1 else flags[0] | flags[1]


# ---- registration: the learner "jsj" (torchsga.learners.registry) ------------------------------------------------

@dataclass
class JSJConfig:
    """[jsj]: the JSJ method (section 4.2.3); applies to learner 'jsj'."""

    gamma: float = setting(0.95, "evaluation discount gamma_t (fixed; 1 keeps undiscounted Monte-Carlo traces)",
                           number_range(0, 1), alias="jsj_gamma")
    increment: float = setting(0.005, "policy-improvement increment added to the best action's weight",
                               number_range(0, None), alias="jsj_increment")


def _check(config: Any) -> str | None:
    """JSJ keeps a table per observation cell: no history windows, no continuous crawler."""
    if config.env.history > 1 or config.env.history_action:
        return "Invalid learner value: 'jsj' needs one cell per observation, not a history window"
    if config.env.id == "crawler" and config.crawler.observation == "continuous":
        return "Invalid learner value: 'jsj' needs grid-cell observations, not observation='continuous'"
    return None


def _build(config: Any, env: Any, ctx: BuildContext) -> JSJLearner:
    A = discrete_actions(config, env, "jsj")
    if not getattr(env, "one_hot_obs", False):
        raise ValueError(f"Invalid learner value: 'jsj' needs one-hot cell observations; {config.env.id} gives other "
                         "observations")
    return JSJLearner(env.obs_dim, env.num_envs, num_actions=A, gamma_t=ctx.value("jsj.gamma"),
                      increment=ctx.value("jsj.increment"), seed=ctx.seeds["learner"], device=ctx.device,
                      dtype=ctx.dtype, first_index=ctx.first_index)


def _memory(config: Any, obs_dim: int, num_actions: int | None, action_dim: int | None) -> int:
    """Per trial: seven ``[obs_dim, A]`` tables (counts, traces, estimates, weights)."""
    return 7 * (num_actions or 0) * obs_dim * (8 if config.run.dtype == "float64" else 4)


register_learner("jsj", _build, sections={"jsj": JSJConfig}, sweepable=("jsj.gamma", "jsj.increment"),
                 step_size="jsj.increment", memory=_memory, check=_check,
                 description="jsj (Jaakkola-Singh-Jordan; trials mode)")
