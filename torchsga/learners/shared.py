"""Shared-policy mode: one policy acting in ``N`` environments, exact per-environment traces, and
any torch optimizer taking the SGA direction."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from torchsga.learners.base import Learner, episode_ends, make_streams
from torchsga.optim import EligibilityTraces
from torchsga.policies import sample

__all__ = ["SharedPolicyLearner"]


class SharedPolicyLearner(Learner):
    r"""One ``policy`` (no agent dimension) over ``N`` environments.

    Each step: :meth:`act` samples an action per environment and takes each environment's
    eligibility :math:`e_n = \nabla_W \ln \pi(a_n, W, X_n)` with
    :func:`torchsga.func.per_env_grads`; :meth:`learn` folds them into per-environment traces
    (:class:`~torchsga.optim.EligibilityTraces`), writes the direction
    :math:`(1-\gamma)\,\mathrm{mean}_n[(r_n - b_n) D_n]` into ``.grad`` (negated, for descent
    optimizers), clips its norm if asked, and steps ``optimizer``. Where an episode ended
    (``terminated | truncated``) the environment's trace is cleared after its final reward.

    Args:
        policy: an ``nn.Module`` returning a distribution for observations ``[N, obs_dim]``.
        optimizer: any ``torch.optim.Optimizer`` over ``policy.parameters()`` (``SGD(lr)`` is SGA).
        num_envs: ``N``.
        gamma, baseline: the traces' discount and baseline (a number or ``"running"``).
        max_grad_norm: clip the direction's norm to this before the step (0: no clipping).
        seed: seeds the per-environment streams of the action draws (``None``: fresh entropy).
        first_index: the global index of environment 0 (its action stream is that index's, so
            environments sharded across processes draw what one process would).
    """

    name = "sga"
    mode = "shared"

    def __init__(self, policy: nn.Module, optimizer: torch.optim.Optimizer, num_envs: int, *, gamma: float = 0.9,
                 baseline: float | str = 0.0, max_grad_norm: float = 0.0, seed: int | None = None,
                 first_index: int = 0) -> None:
        if getattr(policy, "n_agents", None) is not None:
            raise ValueError(f"Invalid policy: a shared policy has no agent dimension, got n_agents={policy.n_agents}")
        if not isinstance(optimizer, torch.optim.Optimizer):
            raise TypeError(f"Invalid optimizer: expected a torch.optim.Optimizer, got {type(optimizer).__name__}")
        if not max_grad_norm >= 0:
            raise ValueError(f"Invalid max_grad_norm value: {max_grad_norm!r} (expected a number >= 0)")
        self.policy, self.optimizer = policy, optimizer
        self.n_trials = int(num_envs)  # the batch it acts on: N environments, one policy
        self.traces = EligibilityTraces(policy.named_parameters(), n_envs=self.n_trials, gamma=gamma, baseline=baseline)
        self.max_grad_norm = float(max_grad_norm)
        p0 = next(policy.parameters())
        self.streams = make_streams(seed, self.n_trials, first_index, dtype=p0.dtype, device=p0.device)
        self._elig: dict[str, Tensor] | None = None
        self.last_grad_norm: float | None = None

    def act(self, obs: Tensor) -> Tensor:
        from torchsga.func import per_env_grads

        dist = self.policy(obs)
        action = sample(dist, self.streams)
        self._elig = per_env_grads(self.policy, obs, action)
        return action

    def learn(self, reward: Tensor, next_obs: Tensor, terminated: Tensor | None = None,
              truncated: Tensor | None = None) -> None:
        if self._elig is None:
            raise RuntimeError("SharedPolicyLearner.learn() called before act()")
        done = episode_ends(terminated, truncated)
        self.traces.step(reward.to(self.traces.traces[0].dtype), self._elig, done=done)
        self._elig = None
        if self.max_grad_norm > 0:
            self.last_grad_norm = float(torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm))
        self.optimizer.step()

    def action_probs(self, obs: Tensor) -> Tensor:
        with torch.no_grad():
            dist = self.policy(obs)
        if not hasattr(dist, "probs") or dist.probs.shape[-1:] != dist.logits.shape[-1:]:
            raise TypeError(f"action_probs needs a categorical policy, got {type(dist).__name__}")
        return dist.probs

    def metrics(self, obs: Tensor) -> dict[str, Tensor]:
        with torch.no_grad():
            out = {"entropy": self.policy(obs).entropy()}
            out["weight_norm"] = torch.sqrt(sum(p.double().pow(2).sum() for p in self.policy.parameters()))
            out["trace_norm"] = torch.sqrt(sum(t.double().pow(2).sum() for t in self.traces.traces) / self.n_trials)
        if self.last_grad_norm is not None:
            out["grad_norm"] = torch.tensor(self.last_grad_norm)
        return out

    def episode_reset(self) -> None:
        self.traces.reset()

    def parameters_per_trial(self) -> dict[str, Tensor]:
        return {name: p.detach().unsqueeze(0) for name, p in self.policy.named_parameters()}

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                "traces": self.traces.state_dict(), "streams": self.streams.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.traces.load_state_dict(state["traces"])
        self.streams.load_state_dict(state["streams"])

