r"""The stream-x networks of Elsayed, Vasan & Mahmood (2024) and the policy a run of them saves.

:class:`StreamMLP` is their network (``Linear -> [LayerNorm] -> LeakyReLU`` per hidden layer, the
layer norms without affine, a sparse initialization by :func:`sparse_init_`), with each row's
gradient in closed form for a learner that steps per-environment traces
(:class:`torchsga.learners.stream_ac.StreamACLearner`). :class:`StreamPolicy` is such an actor
network with the observation normalization it was trained behind, its statistics frozen: what a
run of ``stream_ac`` writes as ``policy.pt`` and :func:`~torchsga.policies.artifacts.load_policy`
gives back.

=====================  ===============================  ===========================================
symbol                 shape                            meaning
=====================  ===============================  ===========================================
``obs``                ``[*B, in_features]``            raw observation(s), as the env gives them
``normalizer.mean``    ``[in_features]`` (float64)      the running mean when the policy was taken
``normalizer.var``     ``[in_features]`` (float64)      the running (sample) variance then
``action``             ``[*B]`` / ``[*B, action_dim]``  an index (categorical) / real (Gaussian)
=====================  ===============================  ===========================================
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn
from torch.distributions import Categorical, Independent, Normal
from torch.nn import functional as F

from torchsga.checks import check_bool, check_float, check_positive_int
from torchsga.policies._layers import AgentLinear
from torchsga.policies.artifacts import register_policy

__all__ = ["StreamMLP", "StreamPolicy", "FrozenStandardize", "sparse_init_", "standardize", "stream_distribution"]

#: the epsilon under the square root of the observation normalization (as in the stream-x code)
NORM_EPS = 1e-8


def standardize(x: Tensor, mean: Tensor, var: Tensor, eps: float = NORM_EPS) -> Tensor:
    """``(x - mean) / sqrt(var + eps)``, computed in float64 (``mean`` and ``var``'s dtype), returned
    in ``x``'s dtype: the stream-x observation normalization, shared by the learner's running
    statistics and the saved policy's frozen ones."""
    return ((x.to(torch.float64) - mean) / torch.sqrt(var + eps)).to(x.dtype)


def stream_distribution(y: Tensor, continuous: bool) -> Categorical | Independent:
    """The actor's distribution at its network's output ``y``: ``Categorical(logits=y)``, or, for
    continuous actions, a diagonal Gaussian whose mean is the first half of ``y`` and whose
    standard deviation is ``softplus`` of the second half."""
    if not continuous:
        return Categorical(logits=y, validate_args=False)
    mean, pre_std = y.chunk(2, -1)
    return Independent(Normal(mean, F.softplus(pre_std), validate_args=False), 1, validate_args=False)


def sparse_init_(layer: AgentLinear, sparsity: float, generator: torch.Generator) -> None:
    r"""Elsayed et al.'s sparse initialization of ``layer`` in place: weights uniform in
    :math:`\pm 1/\sqrt{\text{in}}`, then for each output unit ``ceil(sparsity * in)`` of its inputs,
    chosen at random, set to zero; the bias zero.

    Unlike theirs, every unit keeps at least one input: on a small input (CartPole's 4 features)
    theirs zeroes the first layer whole at 90%.
    """
    sparsity = check_float(sparsity, "sparsity", min=0.0, max=1.0, expected="a number in [0, 1)")
    if sparsity >= 1.0:
        raise ValueError(f"Invalid sparsity value: {sparsity!r} (expected a number in [0, 1))")
    w = layer.weight  # [in, out]
    fan_in = w.shape[0]
    zeros = min(math.ceil(sparsity * fan_in), fan_in - 1)
    with torch.no_grad():
        bound = 1.0 / math.sqrt(fan_in)
        w.uniform_(-bound, bound, generator=generator)
        if zeros:
            keys = torch.rand(w.shape, generator=generator, dtype=torch.float64, device=w.device)
            ranks = keys.argsort(0).argsort(0)  # each column: a random permutation of 0..in-1
            w.masked_fill_(ranks < zeros, 0.0)
        if layer.bias is not None:
            layer.bias.zero_()


class StreamMLP(nn.Module):
    r"""``Linear -> [LayerNorm] -> LeakyReLU`` per hidden layer, then a linear output layer, with
    the gradient of each row's output taken by hand.

    The layer norms have no learnable affine (as in the stream-x networks). :meth:`row_grads`
    gives, for a batch of ``N`` rows and the gradient :math:`g_n` of some per-row function at the
    output, each row's gradient with respect to every parameter (``[N, *p.shape]``): one forward
    and one backward pass of the batch, without autograd, as :func:`torchsga.func.per_env_grads`'
    closed form does for torchsga's policies (tests check it against one autograd pass per row).
    """

    #: the layer norms' epsilon and the leaky ReLU's negative slope (torch's defaults)
    LN_EPS, SLOPE = 1e-5, 0.01

    def __init__(self, in_features: int, hidden: tuple[int, ...], out_features: int, *, layer_norm: bool = True,
                 sparsity: float = 0.0, generator: torch.Generator, device: Any = None, dtype: Any = None) -> None:
        super().__init__()
        dims = [in_features, *hidden, out_features]
        self.layers = nn.ModuleList(AgentLinear(a, b, generator=generator, device=device, dtype=dtype)
                                    for a, b in zip(dims, dims[1:]))
        self.layer_norm = layer_norm
        if sparsity > 0:
            for layer in self.layers:
                sparse_init_(layer, sparsity, generator)

    def forward(self, x: Tensor) -> Tensor:
        return self.forward_cached(x)[0]

    def forward_cached(self, x: Tensor) -> tuple[Tensor, list[Any]]:
        """The output for ``x`` ``[N, in]`` and what :meth:`row_grads` needs of the pass."""
        cache = []
        h = x
        for layer in self.layers[:-1]:
            pre = torch.addmm(layer.bias, h, layer.weight)
            rstd = None
            if self.layer_norm:
                centred = pre - pre.mean(-1, keepdim=True)
                rstd = torch.rsqrt((centred * centred).mean(-1, keepdim=True) + self.LN_EPS)
                pre = centred * rstd
            cache.append((h, pre, rstd))
            h = F.leaky_relu(pre, self.SLOPE)
        last = self.layers[-1]
        cache.append(h)
        return torch.addmm(last.bias, h, last.weight), cache

    @torch.no_grad()
    def row_grads(self, cache: list[Any], g: Tensor) -> list[Tensor]:
        r"""Per row ``n``, the gradient of :math:`\sum_j g_{nj} y_{nj}` (``g``: ``[N, out]``, the
        per-row function's gradient at the output ``y``) with respect to every parameter, in
        :meth:`parameters` order, each ``[N, *p.shape]``."""
        out: list[Tensor] = []
        h = cache[-1]
        last = self.layers[-1]
        out += [g, h.unsqueeze(-1) * g.unsqueeze(-2)]  # bias, weight (reversed below)
        g = g @ last.weight.T
        for i in range(len(self.layers) - 2, -1, -1):
            h_in, normed, rstd = cache[i]
            g = torch.where(normed > 0, g, g * self.SLOPE)
            if rstd is not None:  # the layer norm's backward, per row
                g = rstd * (g - g.mean(-1, keepdim=True) - normed * (g * normed).mean(-1, keepdim=True))
            out += [g, h_in.unsqueeze(-1) * g.unsqueeze(-2)]
            if i > 0:
                g = g @ self.layers[i].weight.T
        return out[::-1]  # weight, bias of layer 0, then layer 1, ...



class FrozenStandardize(nn.Module):
    """:func:`standardize` by fixed statistics: the buffers ``mean`` and ``var`` ``[features]``
    (float64; zeros and ones at construction)."""

    def __init__(self, features: int, *, device: torch.device | str | None = None) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(check_positive_int(features, "features"), dtype=torch.float64,
                                                 device=device))
        self.register_buffer("var", torch.ones(features, dtype=torch.float64, device=device))

    def forward(self, x: Tensor) -> Tensor:
        return standardize(x, self.mean, self.var)


class StreamPolicy(nn.Module):
    r"""A stream-x actor as a standalone policy: raw observations, normalized by frozen statistics
    (where ``obs_norm``), into a :class:`StreamMLP`, whose output gives the distribution
    (:func:`stream_distribution`): categorical over ``num_actions``, or a Gaussian over
    ``action_dim`` with softplus standard deviations. ``forward(obs)`` returns exactly the
    distribution the learner samples from at the statistics it had when the policy was taken.

    Args:
        in_features: the observation's length.
        hidden_sizes: the hidden layers of the network (``()``: linear).
        num_actions: the number of discrete actions, or ``None`` with ``action_dim``.
        action_dim: the length of a continuous action, or ``None`` with ``num_actions``.
        layer_norm: a layer norm without affine after each hidden layer.
        obs_norm: whether observations are normalized, by :attr:`normalizer` (a
            :class:`FrozenStandardize`, ``None`` without ``obs_norm``), whose buffers ``mean`` and
            ``var`` (float64) hold the statistics; they come after the network's weights in the
            ``state_dict``, whose first entry is thus of the network's dtype.
        generator: draws the initial weights (a policy is usually loaded, overwriting them); a
            fresh ``torch.Generator`` (never the global RNG) when ``None``.
        device, dtype: of the network (the statistics are float64).
    """

    #: a policy of one agent (no leading agent dimension)
    n_agents = None

    def __init__(self, in_features: int, hidden_sizes: Sequence[int] = (), num_actions: int | None = None,
                 action_dim: int | None = None, *, layer_norm: bool = True, obs_norm: bool = True,
                 generator: torch.Generator | None = None, device: torch.device | str | None = None,
                 dtype: torch.dtype | None = None) -> None:
        super().__init__()
        if (num_actions is None) == (action_dim is None):
            raise ValueError(f"Invalid num_actions/action_dim: {num_actions!r}/{action_dim!r} (expected exactly one: "
                             "num_actions for discrete actions, action_dim for continuous ones)")
        self.in_features = check_positive_int(in_features, "in_features")
        self.num_actions = None if num_actions is None else check_positive_int(num_actions, "num_actions")
        self.action_dim = None if action_dim is None else check_positive_int(action_dim, "action_dim")
        hidden = tuple(check_positive_int(h, "hidden_sizes entry") for h in hidden_sizes)
        self.continuous = self.num_actions is None
        self.obs_norm = check_bool(obs_norm, "obs_norm")
        if generator is None and torch.device(device if device is not None else "cpu").type != "meta":
            generator = torch.Generator(device=device if device is not None else "cpu")
        out = 2 * self.action_dim if self.continuous else self.num_actions
        self.mlp = StreamMLP(self.in_features, hidden, out, layer_norm=check_bool(layer_norm, "layer_norm"),
                             generator=generator, device=device, dtype=dtype)
        self.normalizer = FrozenStandardize(self.in_features, device=device) if self.obs_norm else None
        self._settings = {"in_features": self.in_features, "hidden_sizes": hidden, "num_actions": self.num_actions,
                          "action_dim": self.action_dim, "layer_norm": self.mlp.layer_norm, "obs_norm": self.obs_norm}

    def export_settings(self) -> dict[str, Any]:
        """The constructor's settings, typed (what :func:`~torchsga.policies.artifacts.save_policy` stores)."""
        return dict(self._settings, dtype=str(self.mlp.layers[0].weight.dtype).removeprefix("torch."))

    @staticmethod
    def check_state_dict(state_dict: dict[str, Tensor]) -> str | None:
        """What is wrong with a loaded ``state_dict`` beyond its keys, shapes and finiteness (a
        negative variance), or ``None``."""
        var = state_dict.get("normalizer.var")
        if var is not None and bool((var < 0).any()):
            return "normalizer.var is negative somewhere (expected variances >= 0)"
        return None

    def output(self, obs: Tensor) -> Tensor:
        """The network's output at ``obs`` ``[*B, in_features]``: ``obs`` in the network's dtype (as the
        learner takes it), normalized, through the network."""
        if obs.ndim < 1 or obs.shape[-1] != self.in_features:
            raise ValueError(f"Invalid obs shape {tuple(obs.shape)}: expected [*B, {self.in_features}] (the last "
                             f"dimension in_features={self.in_features})")
        x = obs.to(self.mlp.layers[0].weight.dtype)
        x = self.normalizer(x) if self.normalizer is not None else x
        if x.ndim == 2:
            return self.mlp(x)
        return self.mlp(x.reshape(-1, self.in_features)).reshape(*x.shape[:-1], -1)

    def forward(self, obs: Tensor) -> Categorical | Independent:
        return stream_distribution(self.output(obs), self.continuous)

    @property
    def distribution_parameter_names(self) -> tuple[str, ...]:
        """The names of :meth:`distribution_parameters`' outputs."""
        return ("mean", "log_std") if self.continuous else ("logits",)

    def distribution_parameters(self, obs: Tensor) -> tuple[Tensor, ...]:
        """What the distribution at ``obs`` holds, as tensors (the graph
        :class:`torchsga.policies.export.DistributionParameters` exports): the normalized logits
        (log-probabilities), or the Gaussian's mean and log standard deviation."""
        y = self.output(obs)
        if not self.continuous:
            return (F.log_softmax(y, -1),)
        mean, pre_std = y.chunk(2, -1)
        return mean, F.softplus(pre_std).log()


register_policy(StreamPolicy, {"in_features": "size", "hidden_sizes": "sizes", "num_actions": "optional_size",
                               "action_dim": "optional_size", "layer_norm": "bool", "obs_norm": "bool",
                               "dtype": "dtype"})
