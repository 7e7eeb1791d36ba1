"""Small helpers shared by several test files (imported as ``_helpers``: pytest puts tests/ on the path)."""

from __future__ import annotations

import torch


def same_state(a, b) -> bool:
    """Two nested state dicts (tensors, numbers, dicts) hold equal values."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    return a == b


class ReplayPolicyUniforms:
    """A draw source (torchsga._primitives.DrawSource) for the library's own learners: step t's
    policy uniforms of the fused kernel's draws [n, K, 6], columns 0..w-1 for a [K, w] request
    (SGA asks for u1, u2; Q-learning and JSJ for u1, as the kernel reads them)."""

    def __init__(self, draws):
        self.draws, self.t = draws, 0

    def uniform(self, shape):
        u = self.draws[self.t, :, : shape[-1]]
        self.t += 1
        return u.reshape(shape)

    def normal(self, shape):
        raise AssertionError("the learners draw no normals")
