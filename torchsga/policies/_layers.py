"""Linear layers and MLP trunks with an optional leading agent dimension."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from torchsga._primitives import Randomness, uniform
from torchsga.checks import check_float, check_positive_int


class AgentLinear(nn.Module):
    r"""``y = x W + b`` for one agent, or for ``K`` independent agents stacked on dimension 0.

    ===========  ====================================  =========================================
    symbol       shape                                 meaning
    ===========  ====================================  =========================================
    ``weight``   ``[in, out]`` or ``[K, in, out]``     ``w_ij`` joins input ``i`` to unit ``j``
    ``bias``     ``[out]`` or ``[K, out]``             optional
    ``x``        ``[*B, in]`` or ``[K, *B, in]``       any batch shape ``B`` (per agent)
    ``y``        ``[*B, out]`` or ``[K, *B, out]``
    ===========  ====================================  =========================================

    The weight is stored ``[in, out]`` (not ``nn.Linear``'s ``[out, in]``) so that it reads as the
    paper's :math:`w_{ij}`. Weights (and bias) start uniform in ``[-init_scale, init_scale]``;
    ``init_scale=None`` uses ``1/sqrt(in_features)`` like ``nn.Linear``. ``generator`` (a
    ``torch.Generator``, or a draw source such as :class:`~torchsga._primitives.TrialStreams` with
    one row per agent, so that agent ``k``'s weights depend on its own stream only) draws them.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        n_agents: int | None = None,
        *,
        bias: bool = True,
        init_scale: float | None = None,
        generator: Randomness | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        in_features, out_features = check_positive_int(in_features, "in_features"), check_positive_int(out_features, "out_features")
        if n_agents is not None:
            n_agents = check_positive_int(n_agents, "n_agents")
        if init_scale is None:
            init_scale = 1.0 / math.sqrt(in_features)
        else:
            init_scale = check_float(init_scale, "init_scale", min=0.0, finite=False, expected="a number >= 0")
        self.in_features, self.out_features, self.n_agents = in_features, out_features, n_agents
        lead = () if n_agents is None else (n_agents,)
        kw = dict(device=device, dtype=dtype)
        self.weight = nn.Parameter(self._empty((*lead, in_features, out_features), kw))
        self.bias = nn.Parameter(self._empty((*lead, out_features), kw)) if bias else None
        with torch.no_grad():
            for p in (self.weight, self.bias):
                if p is not None:
                    if generator is None or isinstance(generator, torch.Generator):
                        p.uniform_(-init_scale, init_scale, generator=generator)
                    else:  # a draw source, e.g. per-agent TrialStreams (rows = agents)
                        u = uniform(tuple(p.shape), generator, dtype=p.dtype, device=p.device)
                        p.copy_(u * (2 * init_scale) - init_scale)

    def _empty(self, shape: tuple[int, ...], kw: dict) -> Tensor:
        """An uninitialized parameter tensor; one that cannot be allocated (a huge size) is a
        ValueError naming the layer's sizes, not the allocator's RuntimeError."""
        try:
            return torch.empty(*shape, **kw)
        except RuntimeError as e:  # CPU "can't allocate memory", torch.OutOfMemoryError, a size overflow
            item = torch.empty((), dtype=kw["dtype"]).element_size()
            reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ValueError(f"Invalid size: AgentLinear(in_features={self.in_features}, out_features="
                             f"{self.out_features}, n_agents={self.n_agents}) needs a {list(shape)} tensor of "
                             f"{math.prod(shape) * item:,} bytes, which cannot be allocated ({reason}): lower "
                             "the sizes") from None

    def forward(self, x: Tensor) -> Tensor:
        if x.ndim < 1 or x.shape[-1] != self.in_features:
            raise ValueError(
                f"Invalid input shape {tuple(x.shape)}: expected the last dimension to be "
                f"in_features={self.in_features}"
            )
        if self.n_agents is None:
            if self.bias is None:
                return x @ self.weight
            if x.ndim == 2:
                return torch.addmm(self.bias, x, self.weight)
            return x @ self.weight + self.bias
        K = self.n_agents
        if x.ndim < 2 or x.shape[0] != K:
            raise ValueError(
                f"Invalid input shape {tuple(x.shape)}: with n_agents={K} the input must be "
                f"[K, ..., {self.in_features}] with K={K} first"
            )
        batch = x.shape[1:-1]
        rows = x.reshape(K, -1, self.in_features)
        if not torch.compiler.is_exporting() and rows.shape[1] * self.in_features * self.out_features <= 512:
            # Many tiny per-agent products (the paper's 16 x 2 weights): a broadcast multiply-sum is
            # several times faster than bmm's per-batch GEMM calls, forward and backward. (Not under
            # torch.export, ONNX's exporter: a choice by the batch size would fix the batch axis.)
            y = (rows.unsqueeze(-1) * self.weight.unsqueeze(1)).sum(-2)
        else:
            y = torch.bmm(rows, self.weight)
        y = y.reshape(K, *batch, self.out_features)
        if self.bias is not None:
            y = y + self.bias.view(K, *([1] * len(batch)), self.out_features)
        return y

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, "
            f"n_agents={self.n_agents}, bias={self.bias is not None}"
        )


class AgentMLP(nn.Sequential):
    """A stack of :class:`AgentLinear` layers with an activation between them (none after the last).

    ``hidden_sizes=()`` gives a single linear layer. Hidden layers use ``nn.Linear``'s default
    scale; the output layer starts uniform in ``[-out_init_scale, out_init_scale]`` (small, so the
    initial policy is near-uniform).
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        hidden_sizes: Sequence[int] = (),
        n_agents: int | None = None,
        *,
        activation: Callable[[], nn.Module] = nn.Tanh,
        bias: bool = True,
        out_init_scale: float | None = 0.05,
        generator: Randomness | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        sizes = [in_features, *hidden_sizes, out_features]
        for h in hidden_sizes:
            check_positive_int(h, "hidden_sizes entry")
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            last = i == len(sizes) - 2
            layers.append(
                AgentLinear(
                    a, b, n_agents, bias=bias, init_scale=out_init_scale if last else None,
                    generator=generator, device=device, dtype=dtype,
                )
            )
            if not last:
                layers.append(activation())
        super().__init__(*layers)
