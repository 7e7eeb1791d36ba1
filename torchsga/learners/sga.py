"""SGA behind the learner interface: a thin composition of a policy module and SGAOptimizer."""

from __future__ import annotations

import copy as _copy
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.distributions import Bernoulli, Categorical, Independent
from torch.nn import functional as F

from torchsga._primitives import DrawSource, TrialStreams, index_to_bits
from torchsga.checks import check_positive_int
from torchsga.learners.base import Learner, check_draws, episode_ends, make_streams
from torchsga.learners.registry import BuildContext, number_range, register_learner, setting
from torchsga.optim import SGAOptimizer
from torchsga.policies import BernoulliPolicy, CategoricalPolicy, GaussianPolicy, sample

__all__ = ["SGALearner"]


class SGALearner(Learner):
    """Kimura et al.'s SGA: ``act`` samples from ``policy`` and leaves the eligibility in
    ``p.grad``; ``learn`` calls ``optimizer.step(reward=reward)``.

    The policy must stack the ``K`` trials on the first dimension of every parameter
    (``n_agents=K``), so each trial keeps its own weights and traces. Traces of trials whose
    episode ended (``terminated | truncated``) are cleared after the final reward is credited.

    Args:
        policy: an ``nn.Module`` returning a distribution, with ``n_agents == n_trials``.
        optimizer: an :class:`~torchsga.SGAOptimizer` over ``policy.parameters()``.
        n_trials: ``K``.
        seed: seeds the learner's per-trial streams (action sampling); ``None`` draws fresh entropy.
        first_index: the global index of trial 0 (its stream is that index's, see
            :class:`~torchsga._primitives.TrialStreams`).
        streams: streams to draw from instead of new ones from ``seed`` and ``first_index`` (those
            that drew the policy's initial weights, as :meth:`bernoulli` passes).
        draws: ``None``, or a draw source that replaces the streams for the action draws
            (:class:`~torchsga.learners.Learner`).
    """

    def __init__(self, policy: nn.Module, optimizer: SGAOptimizer, n_trials: int, *, seed: int | None = None,
                 draws: DrawSource | None = None, first_index: int = 0, streams: TrialStreams | None = None) -> None:
        n_trials = check_positive_int(n_trials, "n_trials")
        if getattr(policy, "n_agents", None) != n_trials:
            raise ValueError(
                f"Invalid policy: SGALearner needs one agent per trial (policy.n_agents == n_trials == {n_trials}), "
                f"got n_agents={getattr(policy, 'n_agents', None)}"
            )
        if not isinstance(optimizer, SGAOptimizer):
            raise TypeError(f"Invalid optimizer: expected a torchsga.SGAOptimizer, got {type(optimizer).__name__}")
        self.policy, self.optimizer, self.n_trials = policy, optimizer, n_trials
        p0 = next(policy.parameters())
        self.streams = streams if streams is not None else make_streams(seed, n_trials, first_index, dtype=p0.dtype,
                                                                        device=p0.device)
        self.draws = check_draws(draws, "SGALearner")

    @classmethod
    def bernoulli(
        cls, obs_dim: int, n_trials: int, *, n_outputs: int = 2, lr: float = 0.4, gamma: float = 0.9,
        baseline: float | str = 0.01, init_scale: float = 0.05, seed: int | None = None,
        device: torch.device | str | None = None, dtype: torch.dtype | None = None,
        draws: DrawSource | None = None, first_index: int = 0,
    ) -> SGALearner:
        """The paper's agent (Figure 8): ``BernoulliPolicy`` + ``SGAOptimizer``, ``K`` trials.

        Initial weights are drawn from the learner's per-trial streams, so ``seed`` and the trial's
        index fix its whole run.
        """
        n_trials = check_positive_int(n_trials, "n_trials")
        streams = make_streams(seed, n_trials, first_index, dtype=dtype, device=device)
        policy = BernoulliPolicy(obs_dim, n_outputs, n_agents=n_trials, init_scale=init_scale,
                                 generator=streams, device=device, dtype=dtype, validate_args=False)
        return cls(policy, SGAOptimizer(policy.parameters(), lr=lr, gamma=gamma, baseline=baseline), n_trials,
                   draws=draws, streams=streams)

    def act(self, obs: Tensor) -> Tensor:
        dist = self.policy(obs)  # the policy checks the observation shape
        action = sample(dist, self.randomness)
        self.optimizer.zero_grad()
        dist.log_prob(action).sum().backward()  # p.grad = e(t) for every trial
        return action

    def learn(self, reward: Tensor, next_obs: Tensor, terminated: Tensor | None = None,
              truncated: Tensor | None = None) -> None:
        self.optimizer.step(reward=reward)
        done = episode_ends(terminated, truncated)
        if done is not None and bool(done.any()):
            self.optimizer.reset_traces(done)

    def episode_reset(self) -> None:
        self.optimizer.reset_traces()

    def action_probs(self, obs: Tensor) -> Tensor:
        """Over action indices; independent bits ``(y1, ..., ym)`` map to ``a = sum_j y_j 2**(m-1-j)``."""
        with torch.no_grad():
            dist = self.policy(obs)
            base = dist.base_dist if isinstance(dist, Independent) else dist
            if isinstance(base, Categorical):
                return base.probs
            if not isinstance(base, Bernoulli):
                raise TypeError(f"action_probs needs a discrete policy, got {type(base).__name__}")
            p = base.probs.unsqueeze(-2)  # [K, 1, m]
            m = p.shape[-1]
            bits = index_to_bits(torch.arange(2**m, device=p.device), m).to(p.dtype)  # [2**m, m]
            return (bits * p + (1 - bits) * (1 - p)).prod(-1)

    def metrics(self, obs: Tensor) -> dict[str, Tensor]:
        return policy_metrics(self.policy, self.optimizer, obs, self.n_trials)

    def parameters_per_trial(self) -> dict[str, Tensor]:
        return {name: p.detach() for name, p in self.policy.named_parameters()}

    def policy_module(self) -> nn.Module:
        """A copy of :attr:`policy` (``n_agents=K``), without gradients."""
        return detached_copy(self.policy)

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                "streams": self.streams.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.streams.load_state_dict(state["streams"])

    def external_step_buffers(self, p: Tensor) -> tuple[Tensor, Tensor | None, int]:
        """For code that runs SGA steps itself (the fused fast path): the optimizer's buffers of
        parameter ``p``, created as the optimizer would create them: its trace, and with
        ``baseline="running"`` the per-trial reward mean ``[K]`` and the number of rewards in it
        (``None, 0`` with a constant baseline). Write them in place, then call
        :meth:`after_external_steps`."""
        group = next((g for g in self.optimizer.param_groups if any(q is p for q in g["params"])), None)
        if group is None:
            raise ValueError(f"Invalid p: a tensor of shape {tuple(p.shape)} that the optimizer does not hold")
        state = self.optimizer.state[p]
        if "trace" not in state:
            state["trace"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        if group["baseline"] != "running":
            return state["trace"], None, 0
        if "reward_mean" not in state:
            state["reward_mean"] = torch.zeros(self.n_trials, dtype=p.dtype, device=p.device)
            state["reward_count"] = 0
        return state["trace"], state["reward_mean"], state["reward_count"]

    def after_external_steps(self, n: int) -> None:
        for group in self.optimizer.param_groups:
            if group["baseline"] == "running":
                for p in group["params"]:
                    if "reward_count" in self.optimizer.state[p]:
                        self.optimizer.state[p]["reward_count"] += n


def _per_trial_norm(tensors: list[Tensor], n_trials: int) -> Tensor:
    return torch.sqrt(sum(t.reshape(n_trials, -1).pow(2).sum(-1) for t in tensors))


def policy_metrics(policy: nn.Module, optimizer: torch.optim.Optimizer, obs: Tensor, n_trials: int
                   ) -> dict[str, Tensor]:
    """Per trial, ``[K]`` each: the entropy of a K-agent ``policy`` at ``obs``, the norm of its weights
    and that of the traces ``optimizer`` keeps for them (``state[p]["trace"]``; zero before the first step)."""
    with torch.no_grad():
        if type(policy) is BernoulliPolicy:  # the distribution's own formula, without building it
            z = policy.logits(obs)
            entropy = F.binary_cross_entropy_with_logits(z, torch.sigmoid(z), reduction="none").sum(-1)
        else:
            entropy = policy(obs).entropy()
        params = list(policy.parameters())
        traces = [optimizer.state[p].get("trace", torch.zeros_like(p)) for p in params]
        return {"entropy": entropy, "weight_norm": _per_trial_norm(params, n_trials),
                "trace_norm": _per_trial_norm(traces, n_trials)}


# ---- registration: the learner "sga" in trials mode (torchsga.learners.registry) --------------------------------

@dataclass
class SGAConfig:
    """[sga]: the SGA update (section 4.2.1); applies to learner 'sga'."""

    lr: float = setting(0.4, "learning rate alpha (shared mode: the torch optimizer's lr)", number_range(0, None),
                        alias="lr")
    gamma: float = setting(0.9, "trace discount gamma", number_range(0, 1, high_open=True), alias="gamma")
    baseline: float | str = setting(0.01, "reinforcement baseline b, or 'running' (mean of earlier rewards)",
                                    alias="baseline")
    init_scale: float = setting(0.05, "initial output weights uniform in +-init_scale", number_range(0, None),
                                alias="init_scale")

    def validate(self) -> None:
        b = self.baseline
        if (isinstance(b, str) and b != "running") or (not isinstance(b, str) and not math.isfinite(b)):
            raise ValueError(f"Invalid baseline value: {b!r} (expected a finite number or 'running')")


@dataclass
class PolicyConfig:
    """[policy]: SGA's policy; applies to learner 'sga'."""

    hidden_sizes: str = setting("auto", "hidden layer sizes of the policy, e.g. 64,64 ('' for linear; auto: linear in "
                                "trials mode, 64 in shared mode). Linear policies of 2**m actions are the paper's m "
                                "Bernoulli units in trials mode", alias="hidden_sizes")
    init_log_std: float = setting(0.0, "Box actions: the Gaussian policy's initial log standard deviation",
                                  number_range(), alias="init_log_std")

    def validate(self) -> None:
        text = self.hidden_sizes
        if text != "auto":
            try:
                sizes = [int(x) for x in text.replace(" ", "").split(",") if x]
            except ValueError:
                sizes = [0]
            if any(h < 1 for h in sizes):
                raise ValueError(f"Invalid hidden_sizes value: {text!r} (expected sizes separated by commas, '' or auto)")


def detached_copy(policy: nn.Module) -> nn.Module:
    """A deep copy of ``policy`` that shares no tensor with it and holds no gradients."""
    copy = _copy.deepcopy(policy)
    for p in copy.parameters():
        p.grad = None
    return copy


def hidden_sizes(config: Any) -> tuple[int, ...]:
    """The hidden layer sizes of a config's SGA policy (``policy.hidden_sizes``, with ``auto``
    resolved: linear in trials mode, one layer of 64 in shared mode)."""
    text = config.policy.hidden_sizes
    if text == "auto":
        return (64,) if config.mode == "shared" else ()
    return tuple(int(x) for x in text.replace(" ", "").split(",") if x)


def policy_parameters(config: Any, obs_dim: int, num_actions: int | None, action_dim: int | None) -> int:
    """The weights of the SGA policy a config builds for an env of these sizes (a lower bound: ``A``
    actions take at least ``log2(A)`` outputs, the paper's Bernoulli units)."""
    out = max(1, num_actions.bit_length() - 1) if num_actions is not None else action_dim
    dims = [obs_dim, *hidden_sizes(config), out]
    return sum(a * b for a, b in zip(dims, dims[1:]))


def make_policy(config: Any, env: Any, hidden: tuple[int, ...], **net: Any) -> nn.Module:
    """A categorical policy for discrete actions, a Gaussian one for Box actions."""
    if env.num_actions is not None:
        return CategoricalPolicy(env.obs_dim, env.num_actions, hidden, **net)
    return GaussianPolicy(env.obs_dim, env.action_dim, hidden, init_log_std=config.policy.init_log_std, **net)


def _build(config: Any, env: Any, ctx: BuildContext) -> SGALearner:
    """Trials mode: ``K`` policies and traces; linear policies of ``2**m`` actions are the paper's m
    Bernoulli units, others categorical or Gaussian."""
    K, A, hidden = env.num_envs, env.num_actions, hidden_sizes(config)
    opt = dict(lr=ctx.value("sga.lr"), gamma=ctx.value("sga.gamma"), baseline=ctx.value("sga.baseline"))
    common = dict(seed=ctx.seeds["learner"], device=ctx.device, dtype=ctx.dtype, first_index=ctx.first_index)
    if A is not None and not hidden and A >= 2 and A & (A - 1) == 0:
        return SGALearner.bernoulli(env.obs_dim, K, n_outputs=A.bit_length() - 1, init_scale=config.sga.init_scale,
                                    **opt, **common)
    streams = make_streams(ctx.seeds["learner"], K, ctx.first_index, dtype=ctx.dtype, device=ctx.device)
    policy = make_policy(config, env, hidden, n_agents=K, init_scale=config.sga.init_scale, generator=streams,
                         device=ctx.device, dtype=ctx.dtype, validate_args=False)
    return SGALearner(policy, SGAOptimizer(policy.parameters(), **opt), K, streams=streams)


def _memory(config: Any, obs_dim: int, num_actions: int | None, action_dim: int | None) -> int:
    """Per trial: every weight's value, gradient and trace; per env in shared mode: its trace."""
    per_weight = 3 if config.mode == "trials" else 1
    return per_weight * policy_parameters(config, obs_dim, num_actions, action_dim) * _itemsize(config)


def _itemsize(config: Any) -> int:
    return 8 if config.run.dtype == "float64" else 4


register_learner("sga", _build, sections={"sga": SGAConfig, "policy": PolicyConfig},
                 sweepable=("sga.lr", "sga.gamma", "sga.baseline"), step_size="sga.lr", memory=_memory,
                 description="sga (policy + SGAOptimizer)")
