r"""Stochastic policies as ``nn.Module``\ s whose ``forward`` returns a ``torch.distributions`` object.

Every policy's ``forward(obs).log_prob(action)`` is the log-probability of the *whole* action
(summed over its components), so ``log_prob(action).sum().backward()`` leaves the eligibility
:math:`\nabla_W \ln \pi(a, W, X)` in ``p.grad`` for :class:`torchsga.SGAOptimizer`.

With ``n_agents=K`` every parameter gains a leading dimension ``K``: ``K`` independent agents (the
paper's 100 trials) in one module. Summing the log-probabilities over agents and calling
``backward`` then gives each agent exactly its own eligibility, because agent ``k``'s
log-probability depends on agent ``k``'s slice of the weights only.

================  ==========================================  ==================================
symbol            shape (one agent / ``n_agents=K``)          meaning
================  ==========================================  ==================================
``obs``           ``[*B, in]`` / ``[K, *B, in]``              observation(s), float
``action``        see each policy                             sampled from ``forward(obs)``
``log_prob``      ``[*B]`` / ``[K, *B]``                      summed over action components
================  ==========================================  ==================================
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn
from torch.distributions import Bernoulli, Categorical, Distribution, Independent, Normal

from torchsga._primitives import Randomness
from torchsga.checks import check_positive_int
from torchsga.policies._layers import AgentLinear, AgentMLP
from torchsga.policies.artifacts import register_policy

__all__ = ["BernoulliPolicy", "CategoricalPolicy", "GaussianPolicy"]


class BernoulliPolicy(nn.Module):
    r"""The paper's policy: sigmoid units with Bernoulli outputs and no hidden layer.

    :math:`f_j = \sigma(\sum_i x_i w_{ij})`, :math:`y_j \sim \mathrm{Bernoulli}(f_j)`; the
    eligibility is :math:`\partial \ln \pi / \partial w_{ij} = x_i (y_j - f_j)` (the paper's
    Equation 3). For the crawler, ``n_outputs=2`` gives the two motor commands ``(y1, y2)``.

    ==========  ==============================================  =================================
    symbol      shape (one agent / ``n_agents=K``)              meaning
    ==========  ==============================================  =================================
    ``weight``  ``[in, n_outputs]`` / ``[K, in, n_outputs]``    :math:`w_{ij}`, uniform
                                                                in ``+-init_scale`` at start
    ``obs``     ``[*B, in]`` / ``[K, *B, in]``                  :math:`x_i` (one-hot cells or
                                                                continuous readings)
    ``action``  ``[*B, n_outputs]`` / ``[K, *B, n_outputs]``    :math:`y_j \in \{0, 1\}`, float
    ==========  ==============================================  =================================

    ``forward`` returns ``Independent(Bernoulli(logits=x W), 1)``.
    """

    def __init__(
        self,
        in_features: int,
        n_outputs: int = 2,
        n_agents: int | None = None,
        init_scale: float = 0.05,
        *,
        generator: Randomness | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        validate_args: bool | None = None,
    ) -> None:
        super().__init__()
        self.linear = AgentLinear(
            in_features, n_outputs, n_agents, bias=False, init_scale=init_scale,
            generator=generator, device=device, dtype=dtype,
        )
        self.validate_args = validate_args
        self._settings = {"in_features": self.linear.in_features, "n_outputs": self.linear.out_features,
                          "n_agents": self.linear.n_agents, "init_scale": float(init_scale)}

    def export_settings(self) -> dict:
        """The constructor's settings, typed (what :func:`~torchsga.policies.artifacts.save_policy` stores)."""
        return dict(self._settings, dtype=str(self.weight.dtype).removeprefix("torch."))

    @property
    def weight(self) -> nn.Parameter:
        """The weights :math:`w_{ij}`, ``[in, n_outputs]`` or ``[K, in, n_outputs]``."""
        return self.linear.weight

    @property
    def n_agents(self) -> int | None:
        return self.linear.n_agents

    def logits(self, obs: Tensor) -> Tensor:
        return self.linear(obs)

    def forward(self, obs: Tensor) -> Distribution:
        return Independent(Bernoulli(logits=self.linear(obs), validate_args=self.validate_args), 1)


class CategoricalPolicy(nn.Module):
    r"""A categorical policy over ``num_actions`` discrete actions, with linear or MLP logits.

    ==========  ================================================  =================================
    symbol      shape (one agent / ``n_agents=K``)                meaning
    ==========  ================================================  =================================
    ``obs``     ``[*B, in]`` / ``[K, *B, in]``                    observation
    ``logits``  ``[*B, num_actions]`` / ``[K, *B, num_actions]``  unnormalized log-probabilities
    ``action``  ``[*B]`` / ``[K, *B]``                            integer action index
    ==========  ================================================  =================================

    ``hidden_sizes=()`` gives linear logits :math:`x W + b`; ``(64, 64)`` an MLP with ``activation``
    between layers. The output layer starts uniform in ``+-init_scale`` (a near-uniform policy).
    """

    def __init__(
        self,
        in_features: int,
        num_actions: int,
        hidden_sizes: Sequence[int] = (),
        n_agents: int | None = None,
        *,
        activation: Callable[[], nn.Module] = nn.Tanh,
        bias: bool = True,
        init_scale: float = 0.05,
        generator: Randomness | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        validate_args: bool | None = None,
    ) -> None:
        super().__init__()
        num_actions = check_positive_int(num_actions, "num_actions")
        self.n_agents = None if n_agents is None else check_positive_int(n_agents, "n_agents")
        self.net = AgentMLP(
            in_features, num_actions, hidden_sizes, n_agents, activation=activation, bias=bias,
            out_init_scale=init_scale, generator=generator, device=device, dtype=dtype,
        )
        self.validate_args = validate_args
        self._settings = {"in_features": self.net[0].in_features, "num_actions": num_actions,
                          "hidden_sizes": tuple(int(h) for h in hidden_sizes), "n_agents": self.n_agents,
                          "activation": activation, "bias": bool(bias), "init_scale": float(init_scale)}

    def export_settings(self) -> dict:
        """The constructor's settings, typed (what :func:`~torchsga.policies.artifacts.save_policy` stores)."""
        return dict(self._settings, dtype=str(self.net[0].weight.dtype).removeprefix("torch."))

    def forward(self, obs: Tensor) -> Distribution:
        return Categorical(logits=self.net(obs), validate_args=self.validate_args)


class GaussianPolicy(nn.Module):
    r"""A diagonal Gaussian policy for continuous actions: mean from a linear map or an MLP, and a
    learned, state-independent log standard deviation.

    The paper (Section 5) notes that SGA handles continuous actions by taking :math:`\pi` as a
    density; ``log_prob`` is then the log-density summed over action components.

    ===========  ==============================================  ===================================
    symbol       shape (one agent / ``n_agents=K``)              meaning
    ===========  ==============================================  ===================================
    ``obs``      ``[*B, in]`` / ``[K, *B, in]``                  observation
    ``log_std``  ``[action_dim]`` / ``[K, action_dim]``          learned, starts at ``init_log_std``
    ``action``   ``[*B, action_dim]`` / ``[K, *B, action_dim]``  real-valued
    ===========  ==============================================  ===================================
    """

    #: parameters used by broadcasting over the batch; torchsga.func.per_env_grads replaces them
    #: by one copy per environment to get per-environment gradients in one backward pass
    per_env_broadcast_params = ("log_std",)

    def __init__(
        self,
        in_features: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (),
        n_agents: int | None = None,
        *,
        init_log_std: float = 0.0,
        activation: Callable[[], nn.Module] = nn.Tanh,
        bias: bool = True,
        init_scale: float = 0.05,
        generator: Randomness | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        validate_args: bool | None = None,
    ) -> None:
        super().__init__()
        action_dim = check_positive_int(action_dim, "action_dim")
        self.n_agents = None if n_agents is None else check_positive_int(n_agents, "n_agents")
        self.net = AgentMLP(
            in_features, action_dim, hidden_sizes, n_agents, activation=activation, bias=bias,
            out_init_scale=init_scale, generator=generator, device=device, dtype=dtype,
        )
        lead = () if n_agents is None else (n_agents,)
        self.log_std = nn.Parameter(torch.full((*lead, action_dim), float(init_log_std), device=device, dtype=dtype))
        self.validate_args = validate_args
        self._settings = {"in_features": self.net[0].in_features, "action_dim": action_dim,
                          "hidden_sizes": tuple(int(h) for h in hidden_sizes), "n_agents": self.n_agents,
                          "init_log_std": float(init_log_std), "activation": activation, "bias": bool(bias),
                          "init_scale": float(init_scale)}

    def export_settings(self) -> dict:
        """The constructor's settings, typed (what :func:`~torchsga.policies.artifacts.save_policy` stores)."""
        return dict(self._settings, dtype=str(self.log_std.dtype).removeprefix("torch."))

    def forward(self, obs: Tensor) -> Distribution:
        mean = self.net(obs)
        log_std = self.log_std
        if self.n_agents is not None:
            log_std = log_std.view(self.n_agents, *([1] * (mean.ndim - 2)), -1)
        std = log_std.exp().expand_as(mean)
        return Independent(Normal(mean, std, validate_args=self.validate_args), 1)


register_policy(BernoulliPolicy, {"in_features": "size", "n_outputs": "size", "n_agents": "agents",
                                  "init_scale": "scale", "dtype": "dtype"})
register_policy(CategoricalPolicy, {"in_features": "size", "num_actions": "size", "hidden_sizes": "sizes",
                                    "n_agents": "agents", "activation": "activation", "bias": "bool",
                                    "init_scale": "scale", "dtype": "dtype"})
register_policy(GaussianPolicy, {"in_features": "size", "action_dim": "size", "hidden_sizes": "sizes",
                                 "n_agents": "agents", "init_log_std": "number", "activation": "activation",
                                 "bias": "bool", "init_scale": "scale", "dtype": "dtype"})
