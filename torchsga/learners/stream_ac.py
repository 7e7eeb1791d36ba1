r"""Stream AC(:math:`\lambda`): one MLP actor and one MLP critic over ``N`` environments, learning
from each transition once (no replay, no batch), with per-environment eligibility traces.

The learner of M. Elsayed, G. Vasan and A. R. Mahmood, "Streaming Deep Reinforcement Learning
Finally Works", 2024, behind the library's learner interface (shared mode), with each part of
their recipe an option: observation normalization, reward scaling, sparse initialization, layer
normalization, an entropy term and the overshooting bound of ObGD (or its adaptive variant), all
through :class:`torchsga.optim.TDLambda`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.distributions import Categorical, Independent
from torch.nn import functional as F

from torchsga.checks import check_bool, check_choice, check_float, check_int_list, check_positive_int
from torchsga.learners.base import Learner, check_obs, make_streams
from torchsga.learners.registry import BuildContext, number_range, register_learner, setting
from torchsga.optim import TDLambda
from torchsga.policies import sample
from torchsga.policies.stream import StreamMLP, StreamPolicy, sparse_init_, standardize, stream_distribution

__all__ = ["StreamACLearner", "StreamACConfig", "RunningMeanVar", "StreamMLP", "sparse_init_"]

#: how the ``N`` environments' updates combine: their mean (each bounded on its own; ``lr`` means the
#: same for every ``N``) or their sum (as ``N`` single-environment steps taken from the same weights)
COMBINE = ("mean", "sum")


class RunningMeanVar:
    r"""A running mean and variance per feature (Welford's algorithm; a batch of rows merged as in
    Chan, Golub & LeVeque, 1979), in float64.

    After ``count`` samples :attr:`mean` is their mean and :attr:`var` their sample variance
    (divisor ``count - 1``; 1 before two samples, as in the stream-x algorithms).

    Args:
        shape: the shape of one sample (``()`` for scalars).
        device: where the statistics live.
    """

    def __init__(self, shape: tuple[int, ...] = (), *, device: torch.device | str | None = None) -> None:
        self.shape = tuple(shape)
        self.count = 0
        self.mean = torch.zeros(self.shape, dtype=torch.float64, device=device)
        self.m2 = torch.zeros(self.shape, dtype=torch.float64, device=device)

    @property
    def var(self) -> Tensor:
        """The sample variance (ones before two samples)."""
        if self.count < 2:
            return torch.ones_like(self.mean)
        return self.m2 / (self.count - 1)

    @torch.no_grad()
    def update(self, rows: Tensor) -> None:
        """Add the samples ``rows`` ``[B, *shape]`` (``B`` may be 0)."""
        x = rows.detach().to(device=self.mean.device, dtype=torch.float64).reshape(-1, *self.shape)
        b = x.shape[0]
        if b == 0:
            return
        batch_mean = x.mean(0)
        batch_m2 = ((x - batch_mean) ** 2).sum(0)
        n = self.count + b
        diff = batch_mean - self.mean
        self.mean = self.mean + diff * (b / n)
        self.m2 = self.m2 + batch_m2 + diff * diff * (self.count * b / n)
        self.count = n

    def normalize(self, x: Tensor, eps: float = 1e-8) -> Tensor:
        """``(x - mean) / sqrt(var + eps)``, in ``x``'s dtype."""
        return standardize(x, self.mean, self.var, eps)

    def state_dict(self) -> dict[str, Any]:
        return {"count": self.count, "mean": self.mean.clone(), "m2": self.m2.clone()}

    def load_state_dict(self, state: dict[str, Any], name: str = "statistics") -> None:
        """Restore :meth:`state_dict`'s output, checked first (a ``ValueError`` naming ``name``)."""
        if not isinstance(state, dict) or set(state) != {"count", "mean", "m2"}:
            got = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"Invalid state_dict: {name} holds {got}, expected count, mean and m2")
        count = state["count"]
        if type(count) is not int or count < 0:
            raise ValueError(f"Invalid state_dict: {name} count is {count!r}, expected an int >= 0")
        for key in ("mean", "m2"):
            t = state[key]
            if not isinstance(t, Tensor) or t.dtype != torch.float64 or tuple(t.shape) != self.shape \
                    or not bool(torch.isfinite(t).all()):
                got = f"a {t.dtype} tensor of shape {tuple(t.shape)}" if isinstance(t, Tensor) else repr(t)
                raise ValueError(f"Invalid state_dict: {name} {key} is {got}, expected a finite float64 tensor of "
                                 f"shape {self.shape}")
        if bool((state["m2"] < 0).any()):
            raise ValueError(f"Invalid state_dict: {name} m2 is negative somewhere (a sum of squares)")
        self.count = count
        self.mean = state["mean"].to(self.mean.device, copy=True)
        self.m2 = state["m2"].to(self.m2.device, copy=True)


class _Actor(nn.Module):
    """The policy: a :class:`StreamMLP` whose output is a categorical's logits (``num_actions``) or a
    Gaussian's mean and, through softplus, standard deviation (``action_dim`` of each)."""

    def __init__(self, obs_dim: int, num_actions: int | None, action_dim: int | None, **mlp: Any) -> None:
        super().__init__()
        self.continuous = num_actions is None
        self.num_out = action_dim if self.continuous else num_actions
        self.mlp = StreamMLP(obs_dim, out_features=2 * action_dim if self.continuous else num_actions, **mlp)

    def forward(self, x: Tensor) -> Categorical | Independent:
        return self.distribution(self.mlp(x))

    def distribution(self, y: Tensor) -> Categorical | Independent:
        """The policy at the network's output ``y``."""
        return stream_distribution(y, self.continuous)

    @torch.no_grad()
    def output_grad(self, y: Tensor, action: Tensor, coef: Tensor | None) -> Tensor:
        r"""The gradient at the output ``y`` of :math:`\ln\pi(a_n \mid \cdot) + c_n H(\pi)` per row
        (``coef`` :math:`c`, ``[N]``, or ``None`` for 0), in closed form."""
        if not self.continuous:
            logp = torch.log_softmax(y, -1)
            p = logp.exp()
            g = -p
            g.scatter_add_(-1, action.long().unsqueeze(-1), torch.ones_like(g[:, :1]))  # onehot(a) - softmax
            if coef is not None:  # dH/dy = -p (log p + H)
                entropy = -(p * logp).sum(-1, keepdim=True)
                g = g - coef.unsqueeze(-1) * p * (logp + entropy)
            return g
        mean, pre_std = y.chunk(2, -1)
        std = F.softplus(pre_std)
        z = (action.to(y.dtype) - mean) / std
        g_std = (z * z - 1) / std  # d ln N(a; mean, std) / d std
        if coef is not None:  # H = sum log std + const
            g_std = g_std + coef.unsqueeze(-1) / std
        return torch.cat([z / std, g_std * torch.sigmoid(pre_std)], -1)


class StreamACLearner(Learner):
    r"""Stream AC(:math:`\lambda`) of Elsayed, Vasan & Mahmood (2024) over ``N`` environments.

    One actor :math:`\pi_\theta` and one critic :math:`\hat v_w`, each a :class:`StreamMLP`, each
    stepped by a :class:`~torchsga.optim.TDLambda` with per-environment traces. For every
    environment ``n`` at each step, with :math:`\tilde r_n` the (scaled) reward and :math:`x` the
    (normalized) observations:

    .. math::
        \begin{aligned}
            \delta_n &= \tilde r_n + \gamma\, \hat v_w(x'_n)\, (1 - \mathrm{terminated}_n)
                - \hat v_w(x_n) \\
            z^w_n &\leftarrow \gamma\lambda\, z^w_n + \nabla_w \hat v_w(x_n) \\
            z^\theta_n &\leftarrow \gamma\lambda\, z^\theta_n + \nabla_\theta \bigl[\ln\pi_\theta(a_n
                \mid x_n) + \beta\, \mathrm{sign}(\delta_n)\, H(\pi_\theta(\cdot \mid x_n))\bigr] \\
            w &\leftarrow w + \alpha_w\, \mathrm{combine}_n\bigl(s^w_n\, \delta_n\, z^w_n\bigr), \qquad
            \theta \leftarrow \theta + \alpha_\theta\, \mathrm{combine}_n\bigl(s^\theta_n\, \delta_n\,
                z^\theta_n\bigr)
        \end{aligned}

    where :math:`s_n = \min(1, 1/(\max(|\delta_n|, 1)\, \kappa\, \alpha\, \lVert z_n \rVert_1))` is
    ObGD's bound (1 without ``kappa``) and ``combine`` the mean or the sum over environments. Where
    an episode was truncated, :math:`x'_n` is its final observation (the run loop passes it as
    ``next_obs``) and the critic bootstraps from it; where it terminated, it does not. An ended
    episode's traces are zeroed after its last step, and its reward-scaling return restarts.

    The recipe, each part an option (``None`` / ``False`` / 0 switches it off):

    ==================  ==========================================================================
    option              what it does
    ==================  ==========================================================================
    ``obs_norm``        observations minus their running mean, over their running standard
                        deviation (per feature, every observation seen so far, :class:`RunningMeanVar`)
    ``reward_scale``    rewards divided by the running standard deviation of the discounted return
                        :math:`u_n \leftarrow \gamma u_n + r_n` (over every environment and step)
    ``sparsity``        :func:`sparse_init_`: that fraction of each unit's input weights zero at start
    ``layer_norm``      a layer norm without affine after each hidden linear layer
    ``entropy_coef``    :math:`\beta` above
    ``kappa_*``         ObGD's bound (actor 3, critic 2 in the paper); ``adaptive`` its AdaptiveObGD
    ==================  ==========================================================================

    Args:
        obs_dim: the observation's length.
        num_envs: ``N``.
        num_actions: the number of discrete actions (a categorical actor), or ``None`` with
            ``action_dim`` (a Gaussian actor with softplus standard deviations).
        action_dim: the length of a continuous action.
        hidden_sizes: the hidden layers of both networks (``()``: linear in the observation; the
            paper's are ``(128, 128)``, slower to learn CartPole here: docs/guides/stream_ac.md).
        actor_lr, critic_lr: :math:`\alpha_\theta`, :math:`\alpha_w`.
        gamma, lambda_: the discount and the trace parameter.
        kappa_actor, kappa_critic: ObGD's :math:`\kappa` (``None``: no bound).
        adaptive: AdaptiveObGD (the traces normalized by a second moment of :math:`\delta z`).
        entropy_coef: :math:`\beta \ge 0`.
        obs_norm, reward_scale, layer_norm: the recipe's switches; ``sparsity`` in ``[0, 1)``.
        combine: ``"mean"`` or ``"sum"`` of the environments' updates (:data:`COMBINE`).
        init_seed: seeds the networks' initial weights; ``seed``: the per-environment streams of
            the action draws (``None``: fresh entropy); ``first_index``: the global index of
            environment 0.
        device, dtype: of the networks.

    Differences from the paper's code: one process steps ``N`` environments with one set of
    weights (their code: one environment); observations and the rewards' returns of all ``N``
    environments enter one running statistic, a step's rows at once; the sparse initialization
    keeps one input per unit (:func:`sparse_init_`).
    """

    @property
    def num_envs(self) -> int:
        """``N``, the environments the one actor and critic act in."""
        return self._num_envs

    def __init__(self, obs_dim: int, num_envs: int, *, num_actions: int | None = None, action_dim: int | None = None,
                 hidden_sizes: tuple[int, ...] = (32, 32), actor_lr: float = 1.0, critic_lr: float = 1.0,
                 gamma: float = 0.99, lambda_: float = 0.8, kappa_actor: float | None = 3.0,
                 kappa_critic: float | None = 2.0, adaptive: bool = False, entropy_coef: float = 0.01,
                 obs_norm: bool = True, reward_scale: bool = True, layer_norm: bool = True, sparsity: float = 0.9,
                 combine: str = "sum", init_seed: int | None = None, seed: int | None = None, first_index: int = 0,
                 device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> None:
        self.obs_dim = check_positive_int(obs_dim, "obs_dim")
        self._num_envs = N = check_positive_int(num_envs, "num_envs")
        if (num_actions is None) == (action_dim is None):
            raise ValueError(f"Invalid num_actions/action_dim: {num_actions!r}/{action_dim!r} (expected exactly one: "
                             "num_actions for discrete actions, action_dim for continuous ones)")
        self.num_actions = None if num_actions is None else check_positive_int(num_actions, "num_actions")
        self.action_dim = None if action_dim is None else check_positive_int(action_dim, "action_dim")
        hidden = tuple(check_int_list(list(hidden_sizes), "hidden_sizes", min=1)) if len(hidden_sizes) else ()
        self.gamma = check_float(gamma, "gamma", min=0.0, max=1.0)
        self.entropy_coef = check_float(entropy_coef, "entropy_coef", min=0.0)
        self.obs_norm = check_bool(obs_norm, "obs_norm")
        self.reward_scale = check_bool(reward_scale, "reward_scale")
        self.combine = check_choice(combine, "combine", COMBINE)
        sparsity = check_float(sparsity, "sparsity", min=0.0, max=1.0)
        if sparsity >= 1.0:
            raise ValueError(f"Invalid sparsity value: {sparsity!r} (expected a number in [0, 1))")
        dtype = torch.get_default_dtype() if dtype is None else dtype
        g = torch.Generator(device=device if device is not None else "cpu")
        if init_seed is not None:
            g.manual_seed(init_seed)
        else:
            g.seed()
        mlp = dict(hidden=hidden, layer_norm=check_bool(layer_norm, "layer_norm"), sparsity=sparsity, generator=g,
                   device=device, dtype=dtype)
        self.actor = _Actor(self.obs_dim, self.num_actions, self.action_dim, **mlp)
        self.critic = StreamMLP(self.obs_dim, out_features=1, **mlp)
        # the sum of N updates is the mean at N times the step size, with the bound's kappa * lr kept
        scale = N if self.combine == "sum" else 1
        td = dict(gamma=self.gamma, lambda_=lambda_, adaptive=adaptive, num_envs=N)
        self.actor_opt = TDLambda(self.actor.parameters(), lr=check_float(actor_lr, "actor_lr", min=0.0) * scale,
                                  kappa=_kappa(kappa_actor, "kappa_actor", scale), **td)
        self.critic_opt = TDLambda(self.critic.parameters(), lr=check_float(critic_lr, "critic_lr", min=0.0) * scale,
                                   kappa=_kappa(kappa_critic, "kappa_critic", scale), **td)
        p0 = next(self.actor.parameters())
        self.device, self.dtype = p0.device, p0.dtype
        self.obs_stats = RunningMeanVar((self.obs_dim,), device=self.device)
        self.return_stats = RunningMeanVar((), device=self.device)
        self.returns = torch.zeros(N, dtype=torch.float64, device=self.device)  # u_n, for reward scaling
        self.fresh = torch.ones(N, dtype=torch.bool, device=self.device)  # rows whose obs starts an episode
        self.streams = make_streams(seed, N, first_index, dtype=p0.dtype, device=p0.device)
        self._x: Tensor | None = None
        self._action: Tensor | None = None
        self._actor_pass: tuple[Tensor, list[Any]] | None = None
        self.last_delta: Tensor | None = None

    # ---- the step --------------------------------------------------------------------------------
    def _input(self, obs: Tensor, update: Tensor | None) -> Tensor:
        """``obs`` as the networks see it: after adding the rows selected by ``update`` (all: None)
        to the running statistics, normalized (where ``obs_norm``)."""
        x = obs.to(device=self.device, dtype=self.dtype)
        if not self.obs_norm:
            return x
        self.obs_stats.update(x if update is None else x[update])
        return self.obs_stats.normalize(x)

    def act(self, obs: Tensor) -> Tensor:
        check_obs(obs, self.num_envs, self.obs_dim, "StreamACLearner")
        x = self._input(obs, self.fresh if not bool(self.fresh.all()) else None)
        self.fresh = torch.zeros_like(self.fresh)
        with torch.no_grad():
            y, cache = self.actor.mlp.forward_cached(x)  # the actor is unchanged until learn(): kept for it
            action = sample(self.actor.distribution(y), self.streams)
        self._x, self._action, self._actor_pass = x, action, (y, cache)
        return action

    def learn(self, reward: Tensor, next_obs: Tensor, terminated: Tensor | None = None,
              truncated: Tensor | None = None) -> None:
        if self._x is None:
            raise RuntimeError("StreamACLearner.learn() called before act()")
        N = self.num_envs
        check_obs(next_obs, N, self.obs_dim, "StreamACLearner (next_obs)")
        term = _flags(terminated, N, self.device, "terminated")
        done = term | _flags(truncated, N, self.device, "truncated")
        x, action = self._x, self._action
        x_next = self._input(next_obs, None)
        r = reward.detach().to(device=self.device, dtype=torch.float64).reshape(N)
        if self.reward_scale:
            self.returns = self.returns * self.gamma + r
            self.return_stats.update(self.returns)
            r = r / torch.sqrt(self.return_stats.var + 1e-8)
            self.returns = self.returns.masked_fill(done, 0.0)
        with torch.no_grad():
            values, critic_cache = self.critic.forward_cached(torch.cat([x, x_next]))
            v, v_next = values.squeeze(-1).to(torch.float64).split(N)
            delta = r + self.gamma * v_next * (~term) - v
            self.last_delta = delta
            ones = torch.ones_like(values[:N])
            critic_grads = self.critic.row_grads(_rows(critic_cache, N), ones)
            coef = (self.entropy_coef * torch.sign(delta)).to(x.dtype) if self.entropy_coef else None
            y, actor_cache = self._actor_pass
            actor_grads = self.actor.mlp.row_grads(actor_cache, self.actor.output_grad(y, action, coef))
        d = delta.to(x.dtype)
        self.critic_opt.step(delta=d, grads=critic_grads, reset=done)
        self.actor_opt.step(delta=d, grads=actor_grads, reset=done)
        self.fresh = done
        self._x = self._action = self._actor_pass = None

    # ---- the interface ---------------------------------------------------------------------------
    def action_probs(self, obs: Tensor) -> Tensor:
        if self.num_actions is None:
            raise TypeError("action_probs needs a categorical policy: this StreamACLearner's actor is Gaussian")
        with torch.no_grad():
            return self.actor(self._normalized(obs)).probs

    def _normalized(self, obs: Tensor) -> Tensor:
        x = obs.to(device=self.device, dtype=self.dtype)
        return self.obs_stats.normalize(x) if self.obs_norm else x

    def value(self, obs: Tensor) -> Tensor:
        """The critic's :math:`\\hat v` at (raw) observations ``obs`` ``[B, obs_dim]``, in the scaled
        rewards' units; the statistics are not updated."""
        with torch.no_grad():
            return self.critic(self._normalized(obs)).squeeze(-1)

    def metrics(self, obs: Tensor) -> dict[str, Tensor]:
        with torch.no_grad():
            x = self._normalized(obs)
            out = {"entropy": self.actor(x).entropy(), "value": self.critic(x).squeeze(-1)}
            for name, net in (("actor", self.actor), ("critic", self.critic)):
                out[f"{name}_weight_norm"] = torch.sqrt(sum(p.double().pow(2).sum() for p in net.parameters()))
        if self.last_delta is not None:
            out["td_error_abs"] = self.last_delta.abs()
        if self.reward_scale:
            out["reward_scale"] = torch.sqrt(self.return_stats.var + 1e-8).reshape(1)
        return out

    def episode_reset(self) -> None:
        self.actor_opt.reset_traces()
        self.critic_opt.reset_traces()
        self.returns = torch.zeros_like(self.returns)
        self.fresh = torch.ones_like(self.fresh)
        self._x = self._action = self._actor_pass = None

    def parameters_per_trial(self) -> dict[str, Tensor]:
        return {f"{who}.{name}": p.detach().unsqueeze(0) for who, net in (("actor", self.actor), ("critic", self.critic))
                for name, p in net.named_parameters()}

    def policy_module(self) -> StreamPolicy:
        """The actor as a :class:`~torchsga.policies.stream.StreamPolicy`: a copy of its network
        behind the observation normalization with the running statistics of now, frozen (where
        ``obs_norm``); ``policy(obs)`` is the distribution :meth:`act` would sample at raw ``obs``
        if the statistics did not move."""
        mlp = self.actor.mlp
        policy = StreamPolicy(self.obs_dim, tuple(layer.out_features for layer in mlp.layers[:-1]),
                              num_actions=self.num_actions, action_dim=self.action_dim, layer_norm=mlp.layer_norm,
                              obs_norm=self.obs_norm, generator=torch.Generator(device=self.device),
                              device=self.device, dtype=self.dtype)
        with torch.no_grad():
            policy.mlp.load_state_dict(mlp.state_dict())
            if self.obs_norm:
                policy.normalizer.mean.copy_(self.obs_stats.mean)
                policy.normalizer.var.copy_(self.obs_stats.var)
        return policy

    def state_dict(self) -> dict[str, Any]:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                "obs_stats": self.obs_stats.state_dict(), "return_stats": self.return_stats.state_dict(),
                "returns": self.returns.clone(), "fresh": self.fresh.clone(), "streams": self.streams.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output; checked before anything changes where the parts allow
        (the statistics, returns and mask here; the networks, optimizers and streams by their own
        loaders)."""
        keys = {"actor", "critic", "actor_opt", "critic_opt", "obs_stats", "return_stats", "returns", "fresh", "streams"}
        if not isinstance(state, dict) or set(state) != keys:
            got = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"Invalid state_dict: expected the keys {sorted(keys)} of a StreamACLearner, got {got}")
        N = self.num_envs
        for key, dtype in (("returns", torch.float64), ("fresh", torch.bool)):
            t = state[key]
            if not isinstance(t, Tensor) or t.dtype != dtype or tuple(t.shape) != (N,):
                got = f"a {t.dtype} tensor of shape {tuple(t.shape)}" if isinstance(t, Tensor) else repr(t)
                raise ValueError(f"Invalid state_dict: {key} is {got}, expected a {dtype} tensor of shape ({N},)")
        if not bool(torch.isfinite(state["returns"]).all()):
            raise ValueError("Invalid state_dict: returns is not finite")
        obs_stats, return_stats = RunningMeanVar((self.obs_dim,), device=self.device), RunningMeanVar((), device=self.device)
        obs_stats.load_state_dict(state["obs_stats"], "obs_stats")
        return_stats.load_state_dict(state["return_stats"], "return_stats")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.streams.load_state_dict(state["streams"])
        self.obs_stats, self.return_stats = obs_stats, return_stats
        self.returns = state["returns"].to(self.device, copy=True)
        self.fresh = state["fresh"].to(self.device, copy=True)
        self._x = self._action = self._actor_pass = None


def _kappa(value: float | None, name: str, scale: int) -> float | None:
    """``kappa`` for the optimizer: ``None`` (no bound), or the value over ``scale`` (see ``combine``)."""
    if value is None:
        return None
    value = check_float(value, name, min=0.0, expected="None (no bound) or a finite number > 0")
    if value == 0:
        raise ValueError(f"Invalid {name} value: 0.0 (expected None (no bound) or a finite number > 0)")
    return value / scale


def _rows(cache: list[Any], n: int) -> list[Any]:
    """The first ``n`` rows of a :meth:`StreamMLP.forward_cached` cache."""
    return [tuple(t[:n] if t is not None else None for t in c) if isinstance(c, tuple) else c[:n] for c in cache]


def _flags(flags: Tensor | None, n: int, device: torch.device, name: str) -> Tensor:
    if flags is None:
        return torch.zeros(n, dtype=torch.bool, device=device)
    if not isinstance(flags, Tensor) or flags.shape != (n,):
        got = tuple(flags.shape) if isinstance(flags, Tensor) else type(flags).__name__
        raise ValueError(f"Invalid {name} for StreamACLearner: expected a [{n}] bool tensor, got {got}")
    return flags.to(device=device, dtype=torch.bool)


# ---- registration: the learner "stream_ac" in shared mode (torchsga.learners.registry) -------------------------
@dataclass
class StreamACConfig:
    """[stream_ac]: Stream AC(lambda) (Elsayed, Vasan & Mahmood 2024): its recipe, each part switchable."""

    actor_lr: float = setting(1.0, "the actor's step size (ObGD's 1.0 with its bound)", number_range(0, None))
    critic_lr: float = setting(1.0, "the critic's step size (ObGD's 1.0 with its bound)", number_range(0, None))
    gamma: float = setting(0.99, "discount of the TD error, the traces and the reward scaling", number_range(0, 1))
    lambda_: float = setting(0.8, "trace parameter lambda (traces decay by gamma * lambda)", number_range(0, 1))
    hidden_sizes: str = setting("32,32", "hidden layer sizes of the actor and of the critic, comma-separated (the "
                                "paper's networks: 128,128)")
    kappa_actor: float = setting(3.0, "ObGD's overshooting bound kappa of the actor (0: no bound)",
                                 number_range(0, None))
    kappa_critic: float = setting(2.0, "ObGD's overshooting bound kappa of the critic (0: no bound)",
                                  number_range(0, None))
    adaptive: bool = setting(False, "AdaptiveObGD: normalize the traces by a running second moment of delta * z")
    entropy_coef: float = setting(0.01, "weight of the actor's entropy term, signed by the TD error (0: none)",
                                  number_range(0, None))
    obs_norm: bool = setting(True, "normalize observations by their running mean and standard deviation")
    reward_scale: bool = setting(True, "divide rewards by the running standard deviation of the discounted return")
    layer_norm: bool = setting(True, "a layer norm without affine after each hidden layer")
    sparsity: float = setting(0.9, "sparse initialization: fraction of each unit's input weights zero at start "
                              "(0: dense)", number_range(0, 1, high_open=True))
    combine: str = setting("sum", "how the environments' updates combine, each bounded on its own: their sum (as N "
                           "single-environment steps from the same weights) or their mean", choices=COMBINE)


def _hidden(config: Any) -> tuple[int, ...]:
    text = config.stream_ac.hidden_sizes
    try:
        sizes = tuple(int(x) for x in text.replace(" ", "").split(",") if x)
    except ValueError:
        sizes = ()
    if not sizes or min(sizes) < 1:
        raise ValueError(f"Invalid stream_ac.hidden_sizes value: {text!r} (expected positive integers separated by "
                         "commas, e.g. '128,128')")
    return sizes


def _build(config: Any, env: Any, ctx: BuildContext) -> StreamACLearner:
    """One actor and critic over the envs (``shared.num_envs``): the initial weights from the ``init``
    seed, the actions from per-env streams of the ``action`` seed."""
    s = config.stream_ac
    return StreamACLearner(
        env.obs_dim, env.num_envs, num_actions=env.num_actions,
        action_dim=None if env.num_actions is not None else env.action_dim, hidden_sizes=_hidden(config),
        actor_lr=s.actor_lr, critic_lr=s.critic_lr, gamma=s.gamma, lambda_=s.lambda_,
        kappa_actor=s.kappa_actor or None, kappa_critic=s.kappa_critic or None, adaptive=s.adaptive,
        entropy_coef=s.entropy_coef, obs_norm=s.obs_norm, reward_scale=s.reward_scale, layer_norm=s.layer_norm,
        sparsity=s.sparsity, combine=s.combine, init_seed=ctx.seeds["init"], seed=ctx.seeds["action"],
        first_index=ctx.first_index, device=ctx.device, dtype=ctx.dtype)


def _parameters(config: Any, obs_dim: int, num_actions: int | None, action_dim: int | None) -> int:
    """The weights of the actor plus the critic that a config builds for an env of these sizes."""
    hidden = _hidden(config)
    out = num_actions if num_actions is not None else 2 * action_dim

    def mlp(o: int) -> int:
        dims = [obs_dim, *hidden, o]
        return sum(a * b + b for a, b in zip(dims, dims[1:]))

    return mlp(out) + mlp(1)


def _memory(config: Any, obs_dim: int, num_actions: int | None, action_dim: int | None) -> int:
    """Per env: its traces of every actor and critic weight."""
    return _parameters(config, obs_dim, num_actions, action_dim) * (8 if config.run.dtype == "float64" else 4)


def _check(config: Any) -> str | None:
    sh = config.shared
    for name in ("max_grad_norm", "entropy_coef"):
        if getattr(sh, name):
            return (f"Invalid shared.{name} value: {getattr(sh, name)!r} (learner stream_ac steps TDLambda itself and "
                    f"takes no shared.{name}; its entropy term is stream_ac.entropy_coef)")
    try:
        _hidden(config)
    except ValueError as e:
        return str(e)
    return None


register_learner("stream_ac", _build, mode="shared", sections={"stream_ac": StreamACConfig},
                 step_size="stream_ac.critic_lr", memory=_memory, check=_check,
                 description="stream_ac (Stream AC(lambda): MLP actor and critic, TDLambda with ObGD's bound)")
