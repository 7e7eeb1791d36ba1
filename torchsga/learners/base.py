"""One small interface for every learning method: K independent trials acting on batched tensors."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import torch
from torch import Tensor

from torchsga._primitives import DrawSource, Randomness, TrialStreams, row_streams

__all__ = ["Learner", "make_streams"]


class Learner(ABC):
    """``K`` independent trials of one learning method, stepped together.

    Every quantity is a tensor with the trial dimension ``K`` first, so the paper's "average of
    100 trials" is one batched run. The experiment runner drives any learner the same way::

        obs, info = env.reset(seed=seed)
        for t in range(steps):
            action = learner.act(obs)                                # X_t -> a_t
            next_obs, reward, terminated, truncated, info = env.step(action)
            learner.learn(reward, next_obs, terminated, truncated)  # r_t, X_{t+1}
            obs = next_obs

    ``next_obs`` given to :meth:`learn` is the observation that followed the action; where an
    episode ended and the environment reset itself, pass the final observation of the ended
    episode (the runner does). Randomness comes from the learner's own ``streams`` (one stream per
    trial, fixed by the seed and the trial's index, :class:`torchsga._primitives.TrialStreams`), or, where
    ``draws`` is set, from that draw source (an object with ``uniform(shape)`` and
    ``normal(shape)``, :class:`torchsga._primitives.DrawSource`): tests replay fixed draws through
    it, e.g. the fused kernel's, so that the library's own learner and the kernel see the same
    numbers. The draw source is not part of :meth:`state_dict`.

    ================  ===========================  ===============================================
    method            shapes                       meaning
    ================  ===========================  ===============================================
    ``act``           ``[K, obs_dim]`` ->          an action per trial: ``[K, m]`` bits or ``[K]``
                                                   indices (the crawler accepts both)
    ``learn``         ``[K]``, ``[K, obs_dim]``,   reward, next observation, terminated,
                      ``[K]``, ``[K]`` -> None     truncated
    ``action_probs``  ``[K, obs_dim]`` ->          ``[K, num_actions]`` over action indices
    ``metrics``       -> ``{name: [K]}``           per-trial diagnostics (entropy, norms)
    ================  ===========================  ===============================================
    """

    #: the K trials (agents with their own parameters, one environment each); a shared-policy
    #: learner has none and overrides :attr:`num_envs`
    n_trials: int
    #: the per-trial (shared mode: per-environment) random streams of the action draws
    streams: TrialStreams
    #: ``None`` (draw from ``streams``) or a draw source that replaces it for the action draws
    draws: DrawSource | None = None

    @property
    def randomness(self) -> Randomness:
        """Where the next action's random numbers come from: ``draws`` if set, else ``streams``."""
        return self.streams if self.draws is None else self.draws

    @property
    def num_envs(self) -> int:
        """The number of environments the learner acts in: one per trial (``n_trials``)."""
        return self.n_trials

    def episode_reset(self) -> None:
        """Every environment restarted without a final step (a resume on envs that cannot save their
        state): forget what ties the learner to the old episodes (traces). Default: nothing."""

    @abstractmethod
    def act(self, obs: Tensor) -> Tensor:
        """Choose the action of every trial for observations ``obs`` ``[K, obs_dim]``."""

    @abstractmethod
    def learn(
        self, reward: Tensor, next_obs: Tensor, terminated: Tensor | None = None, truncated: Tensor | None = None
    ) -> None:
        """Learn from the reward of the last action and the observation that followed it."""

    @abstractmethod
    def action_probs(self, obs: Tensor) -> Tensor:
        """Probabilities of the action indices ``0..num_actions-1`` for ``obs``, ``[K, num_actions]``."""

    def metrics(self, obs: Tensor) -> dict[str, Tensor]:
        """Per-trial diagnostics at observations ``obs``: ``{name: [K]}``; entropy by default."""
        p = self.action_probs(obs)
        return {"entropy": -(p * p.clamp_min(1e-30).log()).sum(-1)}

    @abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically (tensors and Python scalars only)."""

    @abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""

    @abstractmethod
    def parameters_per_trial(self) -> dict[str, Tensor]:
        """The learned quantities, each ``[K, ...]`` (policy weights, Q table, ...)."""

    def policy_module(self) -> torch.nn.Module:
        """The policy the learner acts with now, as a policy module (``forward(obs)`` returns a
        ``torch.distributions`` object; trials mode: ``n_agents=K``, one agent per trial): a
        detached copy, not the learner's own tensors. Runs save it as ``policy.pt``
        (:mod:`torchsga.policies.artifacts`). A learner without one raises NotImplementedError."""
        raise NotImplementedError(f"{type(self).__name__} does not give its policy as a module (it does not define "
                                  "Learner.policy_module)")

    def after_external_steps(self, n: int) -> None:
        """Told that code outside :meth:`act` / :meth:`learn` (the fused fast path) advanced this
        learner ``n`` steps by writing its tensors in place: bring the Python-side counters up to
        date and drop what ``act`` left for ``learn`` and any cache of the last observation."""
        raise NotImplementedError(f"{type(self).__name__} cannot be advanced outside act() and learn()")


def episode_ends(terminated: Tensor | None, truncated: Tensor | None) -> Tensor | None:
    """``terminated | truncated`` where either may be ``None`` (``None`` when both are)."""
    if terminated is None or truncated is None:
        return terminated if truncated is None else truncated
    return terminated | truncated


def make_streams(seed: int | None, n: int, first_index: Any = 0, *, dtype: torch.dtype | None = None,
                 device: torch.device | str | None = None) -> TrialStreams:
    """The learner's streams: row ``i`` (trial or environment ``first_index + i``, or
    ``first_index[i]`` for a sequence) under ``seed``
    (fresh entropy when ``None``), drawing in ``dtype`` (the default dtype if ``None``) on ``device``."""
    dtype = torch.get_default_dtype() if dtype is None else dtype
    return row_streams(seed, n, first_index, dtype=dtype, device=device)


def check_draws(draws: object, who: str) -> DrawSource | None:
    """``draws`` as given, after checking it is ``None`` or has ``uniform`` and ``normal`` methods."""
    if draws is not None and not all(callable(getattr(draws, m, None)) for m in ("uniform", "normal")):
        raise TypeError(
            f"Invalid draws value for {who}: {draws!r} (expected None or an object with uniform(shape) "
            "and normal(shape) methods returning tensors)"
        )
    return draws


def check_obs(obs: Tensor, n_trials: int, obs_dim: int, who: str) -> None:
    if not isinstance(obs, Tensor) or obs.shape != (n_trials, obs_dim):
        got = tuple(obs.shape) if isinstance(obs, Tensor) else type(obs).__name__
        raise ValueError(f"Invalid obs for {who}: expected shape [{n_trials}, {obs_dim}] (trials, obs_dim), got {got}")
