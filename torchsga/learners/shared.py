"""Shared-policy mode: one policy acting in ``N`` environments, exact per-environment traces, and
any torch optimizer taking the SGA direction."""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import Tensor, nn

from torchsga.checks import check_float, check_positive_int
from torchsga.func import per_env_grads
from torchsga.learners.base import Learner, episode_ends, make_streams
from torchsga.learners.registry import BuildContext, register_learner
from torchsga.learners.sga import detached_copy, hidden_sizes, make_policy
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

    With ``entropy_coef`` :math:`\beta > 0` the direction also climbs the policy's mean entropy at
    the observations it acted on:

    .. math::
        \Delta = (1-\gamma)\,\mathrm{mean}_n[(r_n - b_n) D_n]
                 + \beta\, \nabla_W \mathrm{mean}_n H(\pi(\cdot, W, X_n))

    (not in the paper: a common remedy against a policy turning near-deterministic before it is
    good). The entropy gradient is taken by autograd in :meth:`act`, at the weights that chose the
    actions. On CartPole-v1 (benchmarks/cartpole_collapse.py) it stopped the collapse of
    tuning seed 9 but, at 1e-4 to 1e-3, held the entropy so high that 475 was not reached within
    300,000 steps; the defaults use Adam's ``eps`` instead and leave it at 0.

    Args:
        policy: an ``nn.Module`` returning a distribution for observations ``[N, obs_dim]``.
        optimizer: any ``torch.optim.Optimizer`` over ``policy.parameters()`` (``SGD(lr)`` is SGA).
        num_envs: ``N``.
        gamma, baseline: the traces' discount and baseline (a number or ``"running"``).
        max_grad_norm: clip the direction's norm to this before the step (0: no clipping).
        entropy_coef: :math:`\beta`, the weight of the entropy term in the direction (0: none, SGA).
        seed: seeds the per-environment streams of the action draws (``None``: fresh entropy).
        first_index: the global index of environment 0 (its action stream is that index's, so
            environments sharded across processes draw what one process would).
    """

    @property
    def num_envs(self) -> int:
        """``N``, the environments the one policy acts in (a shared-policy learner has no trials)."""
        return self._num_envs

    def __init__(self, policy: nn.Module, optimizer: torch.optim.Optimizer, num_envs: int, *, gamma: float = 0.9,
                 baseline: float | str = 0.0, max_grad_norm: float = 0.0, entropy_coef: float = 0.0,
                 seed: int | None = None, first_index: int = 0) -> None:
        if getattr(policy, "n_agents", None) is not None:
            raise ValueError(f"Invalid policy: a shared policy has no agent dimension, got n_agents={policy.n_agents}")
        if not isinstance(optimizer, torch.optim.Optimizer):
            raise TypeError(f"Invalid optimizer: expected a torch.optim.Optimizer, got {type(optimizer).__name__}")
        self._num_envs = check_positive_int(num_envs, "num_envs")
        self.max_grad_norm = check_float(max_grad_norm, "max_grad_norm", min=0.0, finite=False,
                                         expected="a number >= 0")
        self.entropy_coef = check_float(entropy_coef, "entropy_coef", min=0.0)
        self.policy, self.optimizer = policy, optimizer
        self.traces = EligibilityTraces(policy.named_parameters(), num_envs=self.num_envs, gamma=gamma, baseline=baseline)
        p0 = next(policy.parameters())
        self.streams = make_streams(seed, self.num_envs, first_index, dtype=p0.dtype, device=p0.device)
        self._elig: dict[str, Tensor] | None = None
        self._entropy_grad: list[Tensor] | None = None
        self.last_grad_norm: float | None = None
        #: called with this learner once the direction of its environments is in ``.grad``, before
        #: clipping and the step: a run sharded over processes puts the mean over every process's
        #: environments there (:mod:`torchsga.experiment.distributed`); None: these envs are all
        self.direction_hook: Callable[[SharedPolicyLearner], None] | None = None

    def act(self, obs: Tensor) -> Tensor:
        if self.entropy_coef:
            with torch.enable_grad():
                dist = self.policy(obs)
                params = [p for p in self.policy.parameters() if p.requires_grad]
                grads = torch.autograd.grad(dist.entropy().mean(), params, allow_unused=True)
            self._entropy_grad = [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)]
        else:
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
        if self._entropy_grad is not None:  # .grad = -direction (descent optimizers)
            params = [p for p in self.policy.parameters() if p.requires_grad]
            for p, g in zip(params, self._entropy_grad):
                p.grad.sub_(g, alpha=self.entropy_coef)
            self._entropy_grad = None
        if self.direction_hook is not None:
            self.direction_hook(self)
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
            out["trace_norm"] = torch.sqrt(sum(t.double().pow(2).sum() for t in self.traces.traces) / self.num_envs)
        if self.last_grad_norm is not None:
            out["grad_norm"] = torch.tensor(self.last_grad_norm)
        return out

    def episode_reset(self) -> None:
        self.traces.reset()

    def parameters_per_trial(self) -> dict[str, Tensor]:
        return {name: p.detach().unsqueeze(0) for name, p in self.policy.named_parameters()}

    def policy_module(self) -> nn.Module:
        """A copy of :attr:`policy` (one policy, no agent dimension), without gradients."""
        return detached_copy(self.policy)

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                "traces": self.traces.state_dict(), "streams": self.streams.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.traces.load_state_dict(state["traces"])
        self.streams.load_state_dict(state["streams"])



# ---- registration: the learner "sga" in shared mode (torchsga.learners.registry) --------------------------------

#: the torch optimizers of ``shared.optimizer`` ("sga": plain SGD on the SGA direction, no options)
OPTIMIZERS = {"sga": torch.optim.SGD, "sgd": torch.optim.SGD, "adam": torch.optim.Adam, "rmsprop": torch.optim.RMSprop}


def _optimizer(config: Any, policy: nn.Module, ctx: BuildContext) -> torch.optim.Optimizer:
    name, text = config.shared.optimizer, config.shared.optim_kwargs
    kwargs = ctx.parse_kwargs(text, "optim_kwargs")
    if name == "sga" and kwargs:
        raise ValueError(f"Invalid optim_kwargs value: {text!r} (optimizer 'sga' is plain SGD on the SGA direction "
                         "and takes no options; use optimizer 'sgd' for momentum)")
    try:
        return OPTIMIZERS[name](policy.parameters(), lr=config.sga.lr, **kwargs)
    except (TypeError, ValueError) as e:
        raise ValueError(f"Invalid optim_kwargs value: {text!r} for {name} ({e})") from None


def _build(config: Any, env: Any, ctx: BuildContext) -> SharedPolicyLearner:
    """One policy over the envs (``shared.num_envs``), its initial weights from the ``init`` seed and
    the actions from per-env streams of the ``action`` seed."""
    g = torch.Generator(device=ctx.device).manual_seed(ctx.seeds["init"])
    policy = make_policy(config, env, hidden_sizes(config), init_scale=config.sga.init_scale, generator=g,
                         device=ctx.device, dtype=ctx.dtype, validate_args=False)
    s = config.sga
    return SharedPolicyLearner(policy, _optimizer(config, policy, ctx), env.num_envs, gamma=s.gamma,
                               baseline=s.baseline, max_grad_norm=config.shared.max_grad_norm,
                               entropy_coef=config.shared.entropy_coef, seed=ctx.seeds["action"],
                               first_index=ctx.first_index)


register_learner("sga", _build, mode="shared")
