"""Sampling from the policies' distributions with an explicit ``torch.Generator``.

``torch.distributions`` samples from the global RNG. Learners that own their randomness (so a
run is reproducible and checkpointable without touching global state) sample through
:func:`sample`, which draws the same distribution with the given generator.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.distributions import Bernoulli, Categorical, Distribution, Independent, Normal

from torchsga._primitives import Randomness, categorical_sample, normal, uniform

__all__ = ["sample"]


def sample(dist: Distribution, generator: Randomness | None = None) -> Tensor:
    """Draw one sample of ``dist`` using ``generator``.

    Bernoulli, Categorical and Normal (plain or wrapped in ``Independent``) are drawn by
    inverse-CDF / reparameterized draws from ``generator``: a ``torch.Generator`` or a draw source
    (an object with ``uniform(shape)`` / ``normal(shape)``, see :mod:`torchsga._primitives`); any
    other distribution falls back to ``dist.sample()`` (the global RNG). With ``generator=None``
    this is ``dist.sample()``.
    """
    if generator is None:
        return dist.sample()
    base = dist.base_dist if isinstance(dist, Independent) else dist
    with torch.no_grad():
        if isinstance(base, Bernoulli):
            p = base.probs
            u = uniform(p.shape, generator, dtype=p.dtype, device=p.device)
            return (u < p).to(p.dtype)
        if isinstance(base, Categorical):
            return categorical_sample(base.probs, generator)
        if isinstance(base, Normal):
            loc, scale = base.loc, base.scale
            eps = normal(loc.shape, generator, dtype=loc.dtype, device=loc.device)
            return loc + scale * eps
    return dist.sample()
