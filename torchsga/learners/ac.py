r"""Actor-critic with eligibility traces behind the learner interface: K independent agents, each an
actor (the paper's policy) and a linear TD(lambda) critic, both stepped by TDLambda on one TD error."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from torchsga._per_agent import PerAgent, per_agent
from torchsga._primitives import DrawSource, TrialStreams
from torchsga.checks import check_positive_int
from torchsga.learners.base import Learner, check_draws, check_obs, episode_ends, make_streams
from torchsga.learners.registry import BuildContext, number_range, register_learner, setting
from torchsga.learners.sga import SGALearner, _per_trial_norm, detached_copy, policy_metrics
from torchsga.optim import TDLambda
from torchsga.policies import AgentLinear, BernoulliPolicy, CategoricalPolicy, GaussianPolicy, sample

__all__ = ["ACLearner"]


class ACLearner(Learner):
    r"""Actor-critic with eligibility traces, ``K`` independent agents stepped together.

    Each agent has an actor :math:`\pi(a \mid x, \theta)` (a ``policy`` returning a distribution,
    its parameters stacked ``[K, ...]``) and a linear critic :math:`v(x) = x \cdot u` on the same
    input. After each action the TD error of the critic replaces SGA's :math:`r - b`:

    .. math::
        \begin{aligned}
            e_t &= \nabla_\theta \ln \pi(a_t \mid x_t, \theta)
                \qquad (x_i (y_j - f_j) \text{ for the paper's Bernoulli units}) \\
            \delta_t &= r_t + \gamma\, v(x_{t+1}) (1 - \mathrm{terminated}_t) - v(x_t) \\
            z^u &\leftarrow \gamma \lambda_c\, z^u + x_t, \qquad
                u \leftarrow u + \alpha_c\, \delta_t\, z^u \\
            z^\theta &\leftarrow \gamma \lambda\, z^\theta + e_t, \qquad
                \theta \leftarrow \theta + \alpha_a\, \delta_t\, z^\theta \\
            z^u, z^\theta &\leftarrow 0 \quad \text{where the episode ended (terminated or truncated)}
        \end{aligned}

    with :math:`\alpha_a` = ``actor_lr``, :math:`\alpha_c` = ``critic_lr``, :math:`\lambda` =
    ``actor_lambda`` and :math:`\lambda_c` = ``critic_lambda``. This is the actor-critic of H. Kimura
    and S. Kobayashi, "An analysis of actor/critic algorithms using eligibility traces:
    reinforcement learning with imperfect value functions", ICML 1998 (the SGA actor of Kimura,
    Miyazaki & Kobayashi 1997 with its eligibility trace, and a TD(:math:`\lambda`) critic), in the
    form of R. S. Sutton and A. G. Barto, *Reinforcement Learning: An Introduction*, 2nd ed., 2018,
    section 13.5, without its :math:`\gamma^t` factor on the actor's gradient. Both updates are
    :class:`~torchsga.optim.TDLambda` steps on the same :math:`\delta_t`, computed before either
    moves. A truncated episode bootstraps from its final observation (``next_obs`` of
    :meth:`learn`, as the runner passes it); a terminated one does not.

    With ``actor_lambda=1`` (the default) the actor's trace decays by :math:`\gamma`, as SGA's
    does, and the sum of its updates telescopes: :math:`\sum_t \delta_t z^\theta_t = \sum_s e_s
    (G_s - v(x_s))` over an episode, with :math:`G_s` the discounted return from :math:`s` (up to
    the critic's change within it), so the critic enters only as a baseline and an imperfect one
    biases nothing (Kimura and Kobayashi's analysis). With ``actor_lambda=0`` the actor follows the
    one-step TD error: lower variance, but biased wherever the linear critic is wrong (on the
    crawler's continuous input it stood still in every run of the actor-critic guide).

    =================  ======================  ====================================================
    symbol             shape                   meaning
    =================  ======================  ====================================================
    ``critic.weight``  ``[K, obs_dim, 1]``     :math:`u`, zero at the start
    ``obs``            ``[K, obs_dim]``        :math:`x_t`, one row per agent
    ``delta``          ``[K]``                 :math:`\delta_t` of the last :meth:`learn`
    =================  ======================  ====================================================

    Args:
        policy: the actor, an ``nn.Module`` returning a distribution, with ``n_agents == n_trials``.
        critic: an :class:`~torchsga.policies.AgentLinear` ``(obs_dim, 1, n_trials,
            bias=False)``: :math:`v(x) = x \cdot u` per agent.
        n_trials: ``K``.
        actor_lr, critic_lr: the step sizes, each a number or a ``[K]`` tensor.
        gamma: the discount of the TD error and of both traces' decay, in ``[0, 1]``, or ``[K]``.
        actor_lambda, critic_lambda: the actor's and the critic's trace parameters in ``[0, 1]``,
            or ``[K]`` (the traces decay by ``gamma * actor_lambda`` and ``gamma * critic_lambda``).
        kappa: ``None`` (default) or the overshooting bound of ObGD for both optimizers
            (:class:`~torchsga.optim.TDLambda`'s ``kappa``).
        seed, first_index, streams, draws: the action draws, as for
            :class:`~torchsga.learners.SGALearner`.
    """

    def __init__(self, policy: nn.Module, critic: AgentLinear, n_trials: int, *, actor_lr: PerAgent = 0.02,
                 critic_lr: PerAgent = 0.03, gamma: PerAgent = 0.95, actor_lambda: PerAgent = 1.0,
                 critic_lambda: PerAgent = 0.9, kappa: PerAgent | None = None, seed: int | None = None,
                 draws: DrawSource | None = None, first_index: int = 0, streams: TrialStreams | None = None) -> None:
        n_trials = check_positive_int(n_trials, "n_trials")
        if getattr(policy, "n_agents", None) != n_trials:
            raise ValueError(
                f"Invalid policy: ACLearner needs one agent per trial (policy.n_agents == n_trials == {n_trials}), "
                f"got n_agents={getattr(policy, 'n_agents', None)}"
            )
        if not (isinstance(critic, AgentLinear) and critic.n_agents == n_trials and critic.out_features == 1
                and critic.bias is None):
            raise ValueError(f"Invalid critic: expected AgentLinear(obs_dim, 1, n_agents={n_trials}, bias=False), "
                             f"got {critic!r}")
        self.policy, self.critic, self.n_trials = policy, critic, n_trials
        self.obs_dim = critic.in_features
        # a critic that diverges makes the TD error NaN and then the weights: the run loop's check of the
        # weights reports it, naming them (no per-step check of the TD error on the host)
        self.actor_optimizer = TDLambda(policy.parameters(), lr=actor_lr, gamma=gamma, lambda_=actor_lambda,
                                        kappa=kappa, allow_nonfinite=True)
        self.critic_optimizer = TDLambda(critic.parameters(), lr=critic_lr, gamma=gamma, lambda_=critic_lambda,
                                         kappa=kappa, allow_nonfinite=True)
        self.gamma = self.critic_optimizer.param_groups[0]["gamma"]  # checked: a number or a float64 [K] copy
        p0 = next(policy.parameters())
        self.streams = streams if streams is not None else make_streams(seed, n_trials, first_index, dtype=p0.dtype,
                                                                        device=p0.device)
        self.draws = check_draws(draws, "ACLearner")
        self._obs: Tensor | None = None  # x_t, left by act() for learn()
        self.delta: Tensor | None = None

    @classmethod
    def bernoulli(cls, obs_dim: int, n_trials: int, *, n_outputs: int = 2, init_scale: float = 0.05,
                  seed: int | None = None, device: torch.device | str | None = None, dtype: torch.dtype | None = None,
                  draws: DrawSource | None = None, first_index: int = 0, **settings: Any) -> ACLearner:
        """The paper's actor (``BernoulliPolicy``, initial weights from the per-trial streams as
        :meth:`SGALearner.bernoulli` draws them) with a zero linear critic; ``settings`` are the
        step sizes, ``gamma``, the lambdas and ``kappa``."""
        n_trials = check_positive_int(n_trials, "n_trials")
        streams = make_streams(seed, n_trials, first_index, dtype=dtype, device=device)
        policy = BernoulliPolicy(obs_dim, n_outputs, n_agents=n_trials, init_scale=init_scale,
                                 generator=streams, device=device, dtype=dtype, validate_args=False)
        return cls(policy, zero_critic(obs_dim, n_trials, device=device, dtype=dtype), n_trials, draws=draws,
                   streams=streams, **settings)

    def values(self, obs: Tensor) -> Tensor:
        """The critic's :math:`v(x)` per agent, ``[K]``."""
        return self.critic(obs).squeeze(-1)

    def act(self, obs: Tensor) -> Tensor:
        check_obs(obs, self.n_trials, self.obs_dim, "ACLearner")
        dist = self.policy(obs)
        action = sample(dist, self.randomness)
        self.actor_optimizer.zero_grad()
        dist.log_prob(action).sum().backward()  # p.grad = e_t for every agent
        self._obs = obs
        return action

    @torch.no_grad()
    def learn(self, reward: Tensor, next_obs: Tensor, terminated: Tensor | None = None,
              truncated: Tensor | None = None) -> None:
        if self._obs is None:
            raise RuntimeError("ACLearner.learn() called without act(): the TD error needs the observation acted on")
        obs, self._obs = self._obs, None
        check_obs(next_obs, self.n_trials, self.obs_dim, "ACLearner")
        v, v_next = self.critic(torch.stack((obs, next_obs), 1)).squeeze(-1).unbind(1)  # one product for both
        if terminated is not None:
            v_next = torch.where(terminated.to(v.device), torch.zeros_like(v_next), v_next)
        reward = torch.as_tensor(reward, dtype=v.dtype, device=v.device)
        delta = reward + per_agent(self.gamma, v) * v_next - v
        done = episode_ends(terminated, truncated)
        reset = done.to(v.device) if done is not None else False
        # the critic's gradient is its input: no backward pass; both steps use the same delta
        self.critic_optimizer.step(delta=delta, reset=reset, grads=[obs.unsqueeze(-1)])
        self.actor_optimizer.step(delta=delta, reset=reset)
        self.delta = delta

    def after_external_steps(self, n: int) -> None:
        """The fused kernel stepped the weights, traces and :attr:`delta` in place: drop what
        :meth:`act` left for :meth:`learn`."""
        self._obs = None

    def episode_reset(self) -> None:
        self.actor_optimizer.reset_traces()
        self.critic_optimizer.reset_traces()

    def action_probs(self, obs: Tensor) -> Tensor:
        return SGALearner.action_probs(self, obs)  # type: ignore[arg-type]  (reads self.policy only)

    def metrics(self, obs: Tensor) -> dict[str, Tensor]:
        out = policy_metrics(self.policy, self.actor_optimizer, obs, self.n_trials)
        with torch.no_grad():
            return {**out, "critic_norm": _per_trial_norm(list(self.critic.parameters()), self.n_trials),
                    "value": self.values(obs)}

    def parameters_per_trial(self) -> dict[str, Tensor]:
        out = {f"actor.{name}": p.detach() for name, p in self.policy.named_parameters()}
        out.update({f"critic.{name}": p.detach() for name, p in self.critic.named_parameters()})
        return out

    def policy_module(self) -> nn.Module:
        """A copy of the actor :attr:`policy` (``n_agents=K``), without gradients; the critic is not
        part of the policy."""
        return detached_copy(self.policy)

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict(), "critic": self.critic.state_dict(),
                "actor_optimizer": self.actor_optimizer.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict(), "streams": self.streams.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        missing = sorted({"policy", "critic", "actor_optimizer", "critic_optimizer", "streams"} - set(state))
        if missing:
            raise ValueError(f"Invalid state for ACLearner: no {', '.join(missing)} (keys: {', '.join(sorted(state))})")
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.gamma = self.critic_optimizer.param_groups[0]["gamma"]
        self.streams.load_state_dict(state["streams"])
        self._obs = None


def zero_critic(obs_dim: int, n_trials: int, *, device: torch.device | str | None = None,
                dtype: torch.dtype | None = None) -> AgentLinear:
    """``K`` linear critics :math:`v(x) = x \\cdot u` with :math:`u = 0`."""
    return AgentLinear(obs_dim, 1, n_trials, bias=False, init_scale=0.0, device=device, dtype=dtype)


# ---- registration: the learner "ac" in trials mode (torchsga.learners.registry) --------------------------------

@dataclass
class ACConfig:
    """[ac]: actor-critic with eligibility traces (Kimura & Kobayashi 1998); applies to learner 'ac'."""

    # the step sizes: the best mean over 4, 16 and 64 cells and continuous input of the final level relative to
    # each condition's best, in sweeps on the paper study's tuning seed 1001 (docs/guides/actor_critic.md)
    actor_lr: float = setting(0.02, "the actor's step size alpha_a (times the TD error and the actor's trace)",
                              number_range(0, None))
    critic_lr: float = setting(0.03, "the linear critic's step size alpha_c", number_range(0, None))
    gamma: float = setting(0.95, "discount gamma of the TD error (and of both traces' decay)", number_range(0, 1))
    actor_lambda: float = setting(1.0, "the actor's trace parameter lambda: its trace decays by gamma * lambda",
                                  number_range(0, 1))
    critic_lambda: float = setting(0.9, "the critic's TD(lambda) trace parameter", number_range(0, 1))
    kappa: float = setting(0.0, "ObGD's overshooting bound kappa for both step sizes (0: off)",
                           number_range(0, None))
    init_scale: float = setting(0.05, "initial actor weights uniform in +-init_scale", number_range(0, None))


def _build(config: Any, env: Any, ctx: BuildContext) -> ACLearner:
    """``K`` actors and critics: linear actors, the paper's Bernoulli units for ``2**m`` actions,
    categorical for other discrete actions, Gaussian for Box actions."""
    K, A, c = env.num_envs, env.num_actions, config.ac
    settings = {k: ctx.value(f"ac.{k}") for k in ("actor_lr", "critic_lr", "gamma", "actor_lambda", "critic_lambda")}
    settings["kappa"] = c.kappa if c.kappa > 0 else None
    common = dict(device=ctx.device, dtype=ctx.dtype)
    if A is not None and A >= 2 and A & (A - 1) == 0:
        return ACLearner.bernoulli(env.obs_dim, K, n_outputs=A.bit_length() - 1, init_scale=c.init_scale,
                                   seed=ctx.seeds["learner"], first_index=ctx.first_index, **common, **settings)
    streams = make_streams(ctx.seeds["learner"], K, ctx.first_index, **common)
    net = dict(n_agents=K, init_scale=c.init_scale, generator=streams, validate_args=False, **common)
    policy = (CategoricalPolicy(env.obs_dim, A, (), **net) if A is not None
              else GaussianPolicy(env.obs_dim, env.action_dim, (), **net))
    return ACLearner(policy, zero_critic(env.obs_dim, K, **common), K, streams=streams, **settings)


def _memory(config: Any, obs_dim: int, num_actions: int | None, action_dim: int | None) -> int:
    """Per trial: each actor weight's value, gradient and trace, each critic weight's value and trace."""
    if num_actions is None:
        outputs = action_dim  # the Gaussian's mean (its log standard deviations are a few numbers more)
    elif num_actions >= 2 and num_actions & (num_actions - 1) == 0:
        outputs = num_actions.bit_length() - 1  # the paper's Bernoulli units, log2(A) of them
    else:
        outputs = num_actions  # a categorical policy's logits
    itemsize = 8 if config.run.dtype == "float64" else 4
    return (3 * obs_dim * outputs + 2 * obs_dim) * itemsize


register_learner("ac", _build, sections={"ac": ACConfig},
                 sweepable=("ac.actor_lr", "ac.critic_lr", "ac.gamma", "ac.actor_lambda", "ac.critic_lambda"),
                 step_size="ac.actor_lr", memory=_memory,
                 description="ac (actor + linear TD(lambda) critic, TDLambda)")
