r"""Eligibility traces and the SGA direction, kept apart from the step: SGA with any torch optimizer,
and one shared policy acting in ``N`` environments with exact per-environment traces."""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from torch.optim.optimizer import _default_to_fused_or_foreach

from torchsga.checks import check_int, is_int
from torchsga.optim._core import (advantage, agent_view, decay_and_fold_, direction_factor, running_advantage,
                                  scale_directions)
from torchsga.optim.sga import (_check_agent_dim, _check_hyperparameters, _check_params_iterable, _check_reward,
                                _is_numpy_array)

__all__ = ["EligibilityTraces"]


class EligibilityTraces:
    r"""Discounted eligibility traces whose SGA direction goes into ``.grad`` for any optimizer.

    Each :meth:`step` folds the eligibilities into the traces, forms the lr-free ascent direction
    and (by default) writes its negative into ``p.grad``, so that a descent optimizer (``SGD``,
    ``Adam``, ``RMSprop``, with ``clip_grad_norm_`` if wanted) moves the weights *up* the SGA
    direction:

    .. math::
        \begin{aligned}
            D_n &\leftarrow e_n + \gamma\, D_n \\
            \Delta &= (1 - \gamma)\, \tfrac{1}{N} \textstyle\sum_n (r_n - b_n)\, D_n
                && \text{(the direction; } \texttt{p.grad} = -\Delta\text{)} \\
            D_n &\leftarrow 0 \quad \text{where the episode of environment } n \text{ ended}
        \end{aligned}

    With ``torch.optim.SGD(params, lr)`` this is ``W += lr * Delta``: with ``num_envs=None`` exactly
    :class:`~torchsga.SGAOptimizer`, to the bit (both call ``torchsga.optim._core``; tested in
    float32 over 1,000 steps), with ``num_envs=N`` the per-environment update
    :math:`W \leftarrow W + \mathrm{lr}\,(1-\gamma)\,\mathrm{mean}_n[(r_n - b_n) D_n]`.

    Two modes:

    * ``num_envs=None``: one trace per parameter, read from ``p.grad`` (or given), rewards a number or
      a ``[K]`` tensor for ``K`` agents stacked on every parameter's first dimension, exactly as
      :class:`~torchsga.SGAOptimizer`; ``done`` (``[K]``) clears those agents' traces.
    * ``num_envs=N``: one shared policy, ``N`` environments. The traces are ``[N, *p.shape]``; the
      eligibilities come from :func:`torchsga.func.per_env_grads` (``{name: [N, *p.shape]}``, or a
      list in parameter order); rewards are ``[N]``.

    **Mean, not sum**: the direction averages over the ``N`` environments, so ``lr`` means the
    same whatever ``N`` is; environments masked out by ``valid`` count as zero in that mean.

    **Episode ends**: ``done[n]`` (termination *or* truncation) clears environment ``n``'s trace
    *after* its final reward has been credited. ``valid[n] = False`` marks a step that is not one of
    the environment's own (Gymnasium's NEXT_STEP autoreset: the step after an episode ends only
    resets; its action is ignored): that environment's eligibility is not added, its reward is not
    credited and does not enter the running baseline.

    Args:
        params: the parameters (an iterable of tensors, or ``module.named_parameters()`` pairs).
        num_envs: ``None`` or the number of environments ``N`` sharing the policy.
        gamma: the trace discount in ``[0, 1)``.
        baseline: a number ``b``, or ``"running"``: the mean of each environment's (or agent's)
            earlier valid rewards, :func:`torchsga.optim._core.running_advantage`: ``reward_mean`` in
            the parameters' dtype (their promoted dtype if they differ), ``reward_count`` an ``int``
            (``num_envs=None``) or an int64 ``[N]`` tensor of per-environment counts.
        flush_subnormals: as in :class:`~torchsga.SGAOptimizer` (no effect on results).
        foreach: torch's multi-tensor kernels for the traces (``None``: where torch's optimizers
            would use them, i.e. every parameter on CUDA or a similar device); the same bits as the
            per-tensor loop.

    Rewards are checked on the host before anything changes (a non-finite one raises
    :class:`~torchsga.optim.NonFiniteRewardError`): the direction goes to another optimizer, which
    would step on it whatever it holds, so the check cannot be deferred as
    :class:`~torchsga.SGAOptimizer` defers it.
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[tuple[str, Tensor]],
        *,
        num_envs: int | None = None,
        gamma: float = 0.9,
        baseline: float | str = 0.0,
        flush_subnormals: bool = True,
        foreach: bool | None = None,
    ) -> None:
        for arg, value in (("gamma", gamma), ("baseline", baseline)):
            if isinstance(value, Tensor):  # per-agent [K] values are SGAOptimizer's (and sga()'s)
                raise TypeError(f"Invalid {arg} value: a tensor; EligibilityTraces takes a number (for one value per "
                                "agent, use torchsga.SGAOptimizer)")
        checked = _check_hyperparameters(gamma=gamma, baseline=baseline, flush_subnormals=flush_subnormals,
                                         foreach=foreach)
        gamma, baseline = checked["gamma"], checked["baseline"]
        flush_subnormals, foreach = checked["flush_subnormals"], checked["foreach"]
        if num_envs is not None:
            num_envs = check_int(num_envs, "num_envs", min=1, expected="None or an int >= 1")
        _check_params_iterable(params, "params")
        items = list(params)
        if not items:
            raise ValueError("EligibilityTraces got an empty parameter list (params=[])")
        if isinstance(items[0], tuple):
            self.names = [name for name, _ in items]
            self.params = [p for _, p in items]
        else:
            self.params = list(items)
            self.names = [str(i) for i in range(len(self.params))]
        for name, p in zip(self.names, self.params):
            if not isinstance(p, Tensor) or not p.is_floating_point():
                got = f"dtype {p.dtype}" if isinstance(p, Tensor) else f"a {type(p).__name__}"
                raise TypeError(f"Invalid params: parameter {name} is {got} (expected a floating-point tensor)")
        self.foreach = _default_to_fused_or_foreach(self.params, False, False)[1] if foreach is None else foreach
        self.num_envs, self.gamma, self.baseline, self.flush_subnormals = num_envs, gamma, baseline, flush_subnormals
        lead = () if num_envs is None else (num_envs,)
        self.traces = [torch.zeros(*lead, *p.shape, dtype=p.dtype, device=p.device) for p in self.params]
        dtype = functools.reduce(torch.promote_types, [p.dtype for p in self.params])
        self._like = torch.empty(0, dtype=dtype, device=self.params[0].device)  # the running mean's dtype
        self._baseline: dict[str, Any] = {}  # reward_mean, reward_count (running baseline)

    @property
    def reward_mean(self) -> Tensor | None:
        """The running baseline's mean of the earlier (valid) rewards, ``None`` before the first step."""
        return self._baseline.get("reward_mean")

    @property
    def reward_count(self) -> int | Tensor | None:
        """How many rewards entered the running mean (per environment with ``num_envs=N``)."""
        return self._baseline.get("reward_count")

    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def step(
        self,
        reward: Any,
        eligibility: Mapping[str, Tensor] | Sequence[Tensor] | None = None,
        *,
        done: Tensor | None = None,
        valid: Tensor | None = None,
        write_grad: bool = True,
    ) -> list[Tensor]:
        """Fold in one step's eligibilities and reward; return the direction (one tensor per
        parameter) and, with ``write_grad``, set ``p.grad = -direction``.

        Args:
            reward: a number / 0-d / ``[K]`` tensor (``num_envs=None``) or a ``[N]`` tensor; NumPy
                scalars count as numbers and NumPy arrays as tensors (a vector env's rewards go in
                as they come, with the same bits as ``torch.tensor(reward)``).
            eligibility: per-environment gradients (``num_envs=N``: required), or ``None`` to read
                ``p.grad`` (``num_envs=None``; a ``None`` grad is zero eligibility).
            done: ``[N]`` (or ``[K]``) bool: episodes that ended at this step; their traces are
                cleared after the reward is credited.
            valid: ``[N]`` bool: ``False`` for a step that is not the environment's own (see the
                class docstring). ``num_envs=N`` only.

        ``done`` and ``valid`` are bool tensors or NumPy bool arrays (``terminated | truncated``
        as a vector env returns them), the latter copied to the traces' device.
        """
        given = f"a NumPy {reward.dtype} array" if _is_numpy_array(reward) else None
        reward = _check_reward(reward, check_finite=True, hint="EligibilityTraces takes finite rewards only (in "
                               "training, a sign that the policy diverged: lower the learning rate)")
        elig = self._eligibilities(eligibility)
        lead = self.num_envs
        if lead is not None:
            if not isinstance(reward, Tensor) or reward.shape != (lead,):
                got = tuple(reward.shape) if isinstance(reward, Tensor) else type(reward).__name__
                raise ValueError(f"Invalid reward: with num_envs={lead} expected a [{lead}] tensor, got {got}"
                                 f"{f' ({given})' if given else ''}: one reward per environment, a tensor "
                                 "or a NumPy array")
        else:
            if valid is not None:
                raise ValueError("Invalid valid: masks of environments need num_envs=N")
            for i, p in enumerate(self.params):
                _check_agent_dim(reward, p, f"parameter {self.names[i]}")
        device = self.traces[0].device
        mask = _check_mask("valid", valid, lead, device)
        agents = reward.shape[0] if isinstance(reward, Tensor) and reward.ndim == 1 else None
        done = _check_mask("done", done, lead if lead is not None else agents, device)
        advantages = self._advantages(reward, mask)  # one per dtype and device; the last check that can refuse
        if mask is not None:  # an invalid step adds no eligibility
            elig = [e if e is None else e * agent_view(mask.to(e.dtype), e) for e in elig]
        decay_and_fold_(self.traces, elig, gamma=self.gamma, flush_subnormals=self.flush_subnormals,
                        foreach=self.foreach)
        directions: list[Tensor] = [None] * len(self.traces)  # type: ignore[list-item]
        for indices, adv in advantages:
            ts = [self.traces[i] for i in indices]
            for i, d in zip(indices, scale_directions(ts, direction_factor(adv, self.gamma, ts[0].dtype),
                                                      foreach=self.foreach)):
                directions[i] = d.mean(0) if lead is not None else d  # one shared parameter: the mean
        if write_grad:
            grads = torch._foreach_neg(directions) if self.foreach else [-d for d in directions]
            for p, g in zip(self.params, grads):
                p.grad = g
        if done is not None:
            self.reset(done)
        return directions

    def reset(self, mask: Tensor | None = None) -> None:
        """Zero every trace, or those of the environments (agents) where ``mask`` (a bool tensor or
        NumPy array) is True."""
        if _is_numpy_array(mask):
            if mask.dtype.kind != "b":
                raise ValueError(f"Invalid mask: a NumPy {mask.dtype} array (expected bool)")
            mask = torch.tensor(mask, device=self.traces[0].device)
        if mask is None:
            for t in self.traces:
                t.zero_()
            return
        for t in self.traces:
            if t.ndim == 0 or t.shape[0] != mask.shape[0]:
                raise ValueError(f"Invalid mask of shape {tuple(mask.shape)} for a trace of shape {tuple(t.shape)}")
            t.masked_fill_(agent_view(mask.to(t.device), t), 0)

    # ------------------------------------------------------------------------------------------
    def _eligibilities(self, eligibility: Any) -> list[Tensor | None]:
        if eligibility is None:
            if self.num_envs is not None:
                raise ValueError("Invalid eligibility: with num_envs=N pass the per-environment gradients "
                                 "(torchsga.func.per_env_grads(policy, obs, action))")
            return [p.grad for p in self.params]
        if isinstance(eligibility, Mapping):
            missing = [n for n in self.names if n not in eligibility]
            if missing:
                raise ValueError(f"Invalid eligibility: no entry for parameter(s) {missing}; pass "
                                 "named_parameters() to EligibilityTraces to match by name")
            elig = [eligibility[n] for n in self.names]
        else:
            elig = list(eligibility)
            if len(elig) != len(self.params):
                raise ValueError(f"Invalid eligibility: {len(elig)} tensors for {len(self.params)} parameters")
        for name, e, t in zip(self.names, elig, self.traces):
            if e is not None and e.shape != t.shape:
                raise ValueError(f"Invalid eligibility for parameter {name}: shape {tuple(e.shape)}, expected {tuple(t.shape)}")
        return elig

    def _advantages(self, reward: Any, mask: Tensor | None) -> list[tuple[list[int], Any]]:
        """The advantage for the traces of each dtype and device: ``[(indices, adv), ...]``."""
        buckets: dict[Any, list[int]] = {}
        for i, t in enumerate(self.traces):
            buckets.setdefault((t.device, t.dtype), []).append(i)
        if self.baseline != "running":
            return [(idx, advantage(reward, self.baseline, self.traces[idx[0]], mask)) for idx in buckets.values()]
        state = self._baseline
        mean = state.get("reward_mean")
        shape = reward.shape if isinstance(reward, Tensor) else torch.Size()
        if mean is not None and mean.shape != shape:
            raise ValueError(f"reward shape changed from {tuple(mean.shape)} to {tuple(shape)}")
        if self.num_envs is not None and "reward_count" not in state:  # per-environment counts
            state["reward_count"] = torch.zeros(self.num_envs, dtype=torch.int64, device=self._like.device)
        adv = running_advantage(state, reward, self._like, mask)  # one mean, in the promoted dtype
        return [(idx, adv) for idx in buckets.values()]

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {"traces": [t.clone() for t in self.traces], "names": list(self.names)}
        if "reward_mean" in self._baseline:
            count = self._baseline["reward_count"]
            state["reward_mean"] = self._baseline["reward_mean"].clone()
            state["reward_count"] = count.clone() if isinstance(count, Tensor) else count
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`: checked first (its keys, the traces' shapes, dtypes and
        devices, the running baseline's mean and counts), so that a foreign or edited state raises
        ``ValueError`` before anything changes."""
        _check_traces_state(state, self)
        for t, s in zip(self.traces, state["traces"]):
            t.copy_(s)
        self._baseline = {}
        if "reward_mean" in state:
            count = state["reward_count"]
            self._baseline = {"reward_mean": state["reward_mean"].to(self._like.dtype, copy=True),
                              "reward_count": count.clone() if isinstance(count, Tensor) else count}


def _check_traces_state(state: Any, traces: EligibilityTraces) -> None:
    """Refuse anything but a :meth:`EligibilityTraces.state_dict` of these parameters."""
    if not isinstance(state, Mapping) or not isinstance(state.get("traces"), (list, tuple)):
        got = f"keys {sorted(map(str, state))}" if isinstance(state, Mapping) else f"a {type(state).__name__}"
        raise ValueError(f"Invalid state_dict: expected the state of an EligibilityTraces (a dict with a list of "
                         f"'traces' and their 'names'), got {got}")
    saved = state["traces"]
    if len(saved) != len(traces.traces) or not all(
            isinstance(s, Tensor) and s.shape == t.shape and s.is_floating_point() for s, t in zip(saved, traces.traces)):
        got = [(tuple(s.shape), str(s.dtype)) if isinstance(s, Tensor) else type(s).__name__ for s in saved]
        want = [(tuple(t.shape), str(t.dtype)) for t in traces.traces]
        raise ValueError(f"Invalid state_dict: the traces (shape, dtype) {got} do not fit these parameters' {want} "
                         "(the same shapes, floating dtypes)")
    if ("reward_mean" in state) != ("reward_count" in state):
        raise ValueError("Invalid state_dict: a running baseline needs both 'reward_mean' and 'reward_count'")
    if "reward_mean" not in state:
        return
    mean, count = state["reward_mean"], state["reward_count"]
    if traces.baseline != "running":
        raise ValueError(f"Invalid state_dict: it holds a running baseline, these traces have baseline="
                         f"{traces.baseline!r}")
    if not isinstance(mean, Tensor) or not mean.is_floating_point():
        raise ValueError(f"Invalid state_dict: reward_mean is {type(mean).__name__}, expected a floating tensor")
    if traces.num_envs is None:
        ok = is_int(count) and count >= 0
        expected = "an int >= 0"
    else:
        ok = (isinstance(count, Tensor) and count.dtype == torch.int64 and count.shape == (traces.num_envs,)
              and mean.shape == (traces.num_envs,) and bool((count >= 0).all()))
        expected = f"an int64 [{traces.num_envs}] tensor of counts >= 0, with a [{traces.num_envs}] reward_mean"
    if not ok:
        got = f"a {count.dtype} tensor of shape {tuple(count.shape)}" if isinstance(count, Tensor) else repr(count)
        raise ValueError(f"Invalid state_dict: reward_count is {got} (expected {expected})")


def _check_mask(arg: str, mask: Any, n: int | None, device: torch.device) -> Tensor | None:
    """``mask`` as a ``[n]`` bool tensor; a NumPy bool array (a vector env's ``terminated |
    truncated``) becomes one on ``device``, the traces' device."""
    if mask is None:
        return None
    numpy = _is_numpy_array(mask)
    ok = n is not None and tuple(getattr(mask, "shape", ())) == (n,)
    if numpy and ok and mask.dtype.kind == "b":
        return torch.tensor(mask, device=device)  # a copy: the array may be read-only or reused
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool or not ok:
        if numpy:
            got = f"a NumPy {mask.dtype} array of shape {tuple(mask.shape)}"
        else:
            got = f"{mask.dtype} {tuple(mask.shape)}" if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(f"Invalid {arg}: expected a [{n if n is not None else 'K'}] bool tensor, got {got} (a "
                         "NumPy bool array also does)")
    return mask
