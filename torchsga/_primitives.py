r"""Small concepts that envs, learners and policies share, each written once; imports torch only.

This is a leaf: it imports nothing else of torchsga (and nothing of ``envs``). The environments
package ``envs`` imports nothing from torchsga except this one module, the accepted exception, so
that an action index, a sampled index and a number check mean the same thing on both sides.

* :func:`is_real`: the check for a plain real number (not ``bool``); infinity and NaN *are* real
  numbers here, callers that need a finite value check :func:`math.isfinite` as well.
* :func:`bits_to_index` / :func:`index_to_bits`: one action encoding, bits :math:`(y_1, \dots,
  y_m)` <-> index :math:`a = \sum_j y_j 2^{m-1-j}` (the crawler's ``a = 2 y_1 + y_2``).
* :func:`uniform` / :func:`normal`: draws from an explicit ``torch.Generator`` or from a *draw
  source*, any object with ``uniform(shape)`` and ``normal(shape)`` returning tensors of that
  shape (tests replay fixed draws through one); never from the global RNG.
* :func:`categorical_sample`: an index by inverse CDF, ``#{j : u >= p_0 + ... + p_j}`` clipped to
  ``A - 1``, from one uniform per row (the fused C kernel's ``inverse_cdf`` ports it).
"""

from __future__ import annotations

import numbers
from typing import Any, Protocol, Union

import torch
from torch import Tensor

__all__ = ["DrawSource", "Randomness", "is_real", "bits_to_index", "index_to_bits", "uniform", "normal",
           "categorical_sample"]


def is_real(x: Any) -> bool:
    """True for a real number that is not a ``bool`` (``int``, ``float``, NumPy scalars, ...).

    ``inf``, ``-inf`` and ``nan`` count as real numbers (a type check); where a finite value is
    required, the caller also checks ``math.isfinite(x)``. Tensors are not numbers here.
    """
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def bits_to_index(bits: Tensor) -> Tensor:
    r"""Action bits ``[..., m]`` (0/1, any dtype) -> index :math:`\sum_j y_j 2^{m-1-j}`, int64 ``[...]``."""
    m = bits.shape[-1]
    weights = 2 ** torch.arange(m - 1, -1, -1, device=bits.device)
    return (bits.long() * weights).sum(-1)


def index_to_bits(index: Tensor, m: int) -> Tensor:
    """Action index ``[...]`` (an integer tensor) -> its ``m`` bits ``[..., m]``, first bit most
    significant, in the index's dtype: the inverse of :func:`bits_to_index`."""
    shifts = torch.arange(m - 1, -1, -1, device=index.device, dtype=index.dtype)
    return (index.unsqueeze(-1) >> shifts) & 1


class DrawSource(Protocol):
    """Anything that hands out the random numbers a generator would: tensors of exactly ``shape``."""

    def uniform(self, shape: tuple[int, ...]) -> Tensor: ...  # U[0, 1)

    def normal(self, shape: tuple[int, ...]) -> Tensor: ...  # N(0, 1)


Randomness = Union[torch.Generator, DrawSource]


def uniform(shape: tuple[int, ...], source: Randomness, *, dtype: torch.dtype, device: torch.device | str) -> Tensor:
    """U[0, 1) draws of ``shape``: ``torch.rand`` with the generator ``source``, or ``source.uniform(shape)``."""
    return _draw("uniform", shape, source, dtype, device)


def normal(shape: tuple[int, ...], source: Randomness, *, dtype: torch.dtype, device: torch.device | str) -> Tensor:
    """N(0, 1) draws of ``shape``: ``torch.randn`` with the generator ``source``, or ``source.normal(shape)``."""
    return _draw("normal", shape, source, dtype, device)


def _draw(kind: str, shape: tuple[int, ...], source: Randomness, dtype: torch.dtype, device: Any) -> Tensor:
    shape = tuple(shape)
    if isinstance(source, torch.Generator):
        fn = torch.rand if kind == "uniform" else torch.randn
        return fn(*(shape or ((),)), generator=source, dtype=dtype, device=device)  # rand(K, 1), as callers wrote it
    if source is None or not callable(getattr(source, kind, None)):
        raise TypeError(
            f"Invalid source of random numbers: {source!r} (expected a torch.Generator or an object with "
            "uniform(shape) and normal(shape) methods); the global RNG is never used"
        )
    x = getattr(source, kind)(shape)
    if not isinstance(x, Tensor) or tuple(x.shape) != shape:
        got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"Invalid draws from {type(source).__name__}.{kind}: expected a tensor of shape {shape}, got {got}")
    return x.to(dtype=dtype, device=device)


def categorical_sample(probs: Tensor, source: Randomness | None = None, *, u: Tensor | None = None,
                       cumulative: bool = False) -> Tensor:
    """An index per row of ``probs`` ``[..., A]`` by inverse CDF, int64 ``[...]``.

    The uniform ``u`` (shape ``[..., 1]``) is drawn from ``source`` as ``uniform(probs.shape[:-1] +
    (1,))``, one per row, or given. The index is the number of cumulative sums ``p_0 + ... + p_j``
    that ``u`` reaches, clipped to ``A - 1`` (so rounding in the sums never gives ``A``). With
    ``cumulative=True``, ``probs`` already holds the cumulative sums (a precomputed CDF).
    """
    if u is None:
        if source is None:
            raise TypeError("categorical_sample needs a source of random numbers (a torch.Generator) or u")
        u = uniform(probs.shape[:-1] + (1,), source, dtype=probs.dtype, device=probs.device)
    cdf = probs if cumulative else probs.cumsum(-1)
    return (u >= cdf).sum(-1).clamp_(max=probs.shape[-1] - 1)
