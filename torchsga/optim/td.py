r"""Eligibility traces stepped by a TD error: TD(lambda) critics and actors of actor-critic methods,
with the overshooting bound of ObGD and its adaptive variant (Elsayed, Vasan & Mahmood, 2024)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor
from torch.optim import Optimizer

from torchsga._per_agent import PerAgent, check_agent_dim, check_per_agent, finite, per_agent
from torchsga.checks import check_bool, check_int, is_real
from torchsga.optim._core import agent_view, check_saved_groups, zero_traces_
from torchsga.optim.sga import _check_params_iterable, _is_numpy_array, _setting_key

__all__ = ["TDLambda", "td_lambda"]

Delta = float | int | Tensor


class TDLambda(Optimizer):
    r"""Semi-gradient TD(:math:`\lambda`) with accumulating eligibility traces, as a torch optimizer
    whose step takes the TD error.

    The optimizer reads ``p.grad`` as the gradient of the function the caller backpropagated (the
    critic's value :math:`\hat v(S_t, w)`, or the actor's :math:`\ln \pi(A_t \mid S_t, \theta)`;
    not a loss), folds it into a trace kept in ``self.state[p]["trace"]``, and moves the weights
    along the trace scaled by the TD error :math:`\delta_t` given to :meth:`step`:

    .. math::
        \begin{aligned}
            z &\leftarrow \gamma \lambda\, z + \nabla \qquad
                (\nabla \text{ read from } \texttt{p.grad}) \\
            u &= z && \text{(} \texttt{adaptive=False} \text{)} \\
            v &\leftarrow \beta_2 v + (1 - \beta_2)(\delta z)^2, \quad
                u = z / \bigl(\sqrt{v / (1 - \beta_2^{\,t})} + \epsilon\bigr)
                && \text{(} \texttt{adaptive=True} \text{)} \\
            M &= \bar\delta\, \textstyle\sum_{g} \kappa_g\, \mathrm{lr}_g\, \lVert u_g \rVert_1, \quad
                \bar\delta = \max(|\delta|, 1), \quad s = \min(1, 1/M)
                && \text{(groups with a } \kappa \text{; else } s = 1\text{)} \\
            w &\leftarrow w + \mathrm{lr}\, s\, \delta\, u \\
            z &\leftarrow 0 \quad \text{where the episode ended (} \texttt{reset} \text{)}
        \end{aligned}

    With ``kappa=None`` and ``adaptive=False`` this is the semi-gradient TD(:math:`\lambda`) of
    R. S. Sutton and A. G. Barto, *Reinforcement Learning: An Introduction*, 2nd ed., 2018,
    section 12.2, and, with one optimizer for the critic and one for the actor sharing
    :math:`\delta`, their actor-critic with eligibility traces (section 13.5). With ``kappa`` it is
    ObGD and with ``adaptive=True`` too, AdaptiveObGD, of M. Elsayed, G. Vasan and A. R. Mahmood,
    "Streaming Deep Reinforcement Learning Finally Works", 2024: the step size shrinks when the
    update would overshoot the TD target (:math:`M > 1`), and is ``lr`` otherwise.

    A critic's step is::

        value = critic(obs)
        with torch.no_grad():
            delta = reward + gamma * (1 - terminated) * critic(next_obs) - value
        opt.zero_grad()
        value.sum().backward()                          # p.grad = grad of v(S_t)
        opt.step(delta=delta, reset=terminated or truncated)

    Args:
        params: an iterable of parameters (a ``set`` is refused: no fixed order), of
            ``(name, parameter)`` pairs (``module.named_parameters()``: the per-environment
            gradients may then come as a dict by name), or of dicts defining parameter groups;
            every setting below but ``num_envs`` may differ per group.
        lr: the step size :math:`\ge 0` (ObGD takes 1.0 with its bound); a number, or a ``[K]``
            tensor for ``K`` agents stacked on the first dimension of every parameter of the group
            (agent ``k`` uses ``lr[k]``).
        gamma: the discount :math:`\gamma \in [0, 1]`, a number or ``[K]``.
        lambda_: the trace parameter :math:`\lambda \in [0, 1]`, a number or ``[K]``; the trace
            decays by ``gamma * lambda_`` (formed in float64) at each step.
        kappa: ``None`` (default: no bound) or the bound's :math:`\kappa > 0` (ObGD's 2.0 for a
            critic, 3.0 for an actor), a number or ``[K]``.
        adaptive: normalize the trace by the second moment of :math:`\delta z` (AdaptiveObGD).
        beta2: the second moment's decay in ``[0, 1)`` (a number); ``adaptive=True`` only.
        eps: the term added to the second moment's square root, a finite number ``> 0``.
        num_envs: ``None``, or ``N`` environments sharing the parameters (section "Per-environment
            traces").
        allow_nonfinite: ``False`` (default) refuses a TD error holding NaN or infinity before
            anything changes (a tensor's check reads it on the host: one synchronization); ``True``
            skips the check.

    The TD error (the keyword-only ``delta`` of :meth:`step`):
        * a number or 0-d tensor: one agent; the bound's :math:`\lVert u \rVert_1` is taken over
          every parameter of the optimizer;
        * a ``[K]`` tensor: ``K`` independent agents stacked on the first dimension of every
          parameter; agent ``k``'s slices are scaled by ``delta[k]`` and bounded by their own
          :math:`M_k` (so are they whenever a setting of some group is a ``[K]`` tensor);
        * with ``num_envs=N``, a ``[N]`` tensor (section "Per-environment traces").

    Episode ends (``reset`` of :meth:`step`): ``True`` zeroes every trace *after* the step (the
    final transition is still credited, as ObGD does); a bool ``[K]`` (or ``[N]``) tensor zeroes
    those agents' (environments') traces. The second moment of ``adaptive`` is kept.

    Per-environment traces (``num_envs=N``): one set of parameters acts in ``N`` environments,
    each with its own trace :math:`z_n` (``state[p]["trace"]`` has shape ``[N, *p.shape]``). The
    per-environment gradients come through ``step(grads=...)`` (from
    :func:`torchsga.func.per_env_grads`, or ``torch.func.vmap(torch.func.grad(...))``): a dict by
    parameter name or a list in parameter order, each ``[N, *p.shape]``. The update is the mean
    over environments, so ``lr`` means the same for every ``N``, and each environment is bounded on
    its own (with one environment, the single-environment update):

    .. math::
        \begin{aligned}
            z_n &\leftarrow \gamma\lambda\, z_n + \nabla_n, \qquad
            v \leftarrow \beta_2 v + (1 - \beta_2)\, \tfrac{1}{N}\textstyle\sum_n (\delta_n z_n)^2 \\
            s_n &= \min\bigl(1, 1 / (\bar\delta_n \textstyle\sum_g \kappa_g \mathrm{lr}_g
                \lVert u_{g,n} \rVert_1)\bigr), \qquad
            w \leftarrow w + \mathrm{lr}\, \tfrac{1}{N} \textstyle\sum_n s_n\, \delta_n\, u_n
        \end{aligned}

    ``valid`` (a bool ``[N]`` tensor) marks the environments whose step is their own: with
    Gymnasium's next-step autoreset, the step after an episode ended only resets, and is
    ``valid=False``: its gradient is not folded in and its TD error counts as 0 (0 in the mean over
    environments; left out of the mean of :math:`v`). ``[K]`` settings are refused with ``num_envs``.

    Notes:
        * A parameter whose ``grad`` is ``None`` adds no gradient at that step; its trace still
          decays and it still steps along it.
        * The bound is one scale for the whole optimizer (every group with a ``kappa``), as ObGD's
          :math:`M` sums the traces of the whole network. Give the actor and the critic optimizers
          of their own. ObGD's code uses the last group's ``lr`` and ``kappa`` for the sum; this
          weighs each group's norm by its own (the same with one group, or equal settings).
        * ObGD's code backpropagates :math:`-\hat v` and descends; this backpropagates
          :math:`\hat v` and ascends: the same numbers. Sutton and Barto's actor multiplies the
          gradient by :math:`\gamma^t`; as in the stream-x algorithms, that factor is left out (a
          caller who wants it scales ``p.grad``).
        * State: ``trace``; with ``adaptive``, ``second_moment`` (shaped like the parameter) and
          ``step`` (an ``int``, for the bias correction). Only tensors and Python numbers, so a
          :meth:`state_dict` loads with ``torch.load(weights_only=True)``; :meth:`load_state_dict`
          checks the state before anything changes.
        * ``step(closure)`` returns what the closure returns; LR schedulers work on ``lr``.
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[tuple[str, Tensor]] | Iterable[dict[str, Any]],
        lr: PerAgent = 0.01,
        gamma: PerAgent = 0.99,
        lambda_: PerAgent = 0.8,
        *,
        kappa: PerAgent | None = None,
        adaptive: bool = False,
        beta2: float = 0.999,
        eps: float = 1e-8,
        num_envs: int | None = None,
        allow_nonfinite: bool = False,
    ) -> None:
        defaults = _check_hyperparameters(lr=lr, gamma=gamma, lambda_=lambda_, kappa=kappa, adaptive=adaptive,
                                          beta2=beta2, eps=eps, allow_nonfinite=allow_nonfinite)
        self.num_envs = None if num_envs is None else check_int(num_envs, "num_envs", min=1,
                                                                expected="None or an int >= 1")
        if self.num_envs is not None:
            _refuse_per_agent(defaults)
        _check_params_iterable(params, "params")
        params = list(params)
        if not params:
            raise ValueError("TDLambda got an empty parameter list (params=[]): pass module.parameters()")
        self._checked: dict[int, Any] = {}  # group index -> the key of the settings last checked
        super().__init__(params, defaults)

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["num_envs"] = self.num_envs  # the traces' shape: kept by deepcopy and pickle
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        self.__dict__.setdefault("num_envs", None)
        self._checked = {}
        for group in self.param_groups:
            for key, value in _DEFAULTS.items():
                group.setdefault(key, value)

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        if not isinstance(param_group, dict):
            raise TypeError(f"Invalid param_group: a {type(param_group).__name__} (expected a dict)")
        gi = len(self.param_groups)
        param_group.update(_check_hyperparameters(**{k: v for k, v in param_group.items() if k in _DEFAULTS}))
        if self.num_envs is not None:
            _refuse_per_agent(param_group)
        params = param_group.get("params")
        if isinstance(params, Tensor):
            params = [params]
        elif params is not None:
            _check_params_iterable(params, f"the params of group {gi}")
            params = list(params)
        param_group["params"] = params
        seen = {id(p) for group in self.param_groups for p in group["params"]}
        for pi, p in enumerate(params or ()):
            tensor = p[1] if isinstance(p, tuple) and len(p) == 2 else p  # (name, tensor) pairs
            if not isinstance(tensor, Tensor) or not tensor.is_floating_point():
                got = f"dtype {tensor.dtype}" if isinstance(tensor, Tensor) else f"a {type(tensor).__name__}"
                raise TypeError(f"Invalid params: parameter {pi} of group {gi} is {got} (expected a floating-point "
                                "tensor)")
            if id(tensor) in seen:
                raise ValueError(f"Invalid params: parameter {pi} of group {gi} appears twice (each parameter may "
                                 "appear once, or its trace would be stepped once per appearance)")
            seen.add(id(tensor))
            for arg in _PER_AGENT:
                check_agent_dim(arg, param_group.get(arg, self.defaults.get(arg)), tensor,
                                f"parameter {pi} of group {gi}")
        super().add_param_group(param_group)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Load :meth:`state_dict`'s output, checked first (its groups' settings, the state's keys
        and shapes): the state of another optimizer, or of other parameters or ``num_envs``, raises
        ``ValueError`` before anything changes."""
        _check_td_state(state_dict, self.param_groups, self.num_envs)
        super().load_state_dict(state_dict)
        for group in self.param_groups:  # [K] settings: float64 copies on the parameters' device
            device = group["params"][0].device if group["params"] else None
            for arg in _PER_AGENT:
                if isinstance(group.get(arg), Tensor):
                    group[arg] = group[arg].to(device=device, dtype=torch.float64, copy=True)
        self._checked.clear()

    @torch.no_grad()
    def step(self, closure: Callable[[], Any] | None = None, *, delta: Delta | None = None,
             reset: bool | Tensor = False, grads: Mapping[str, Tensor] | Sequence[Tensor | None] | None = None,
             valid: Tensor | None = None) -> Any:
        """Fold the gradients into the traces and step the weights along them by ``delta``.

        Args:
            closure: optional callable that re-evaluates the model; its return value is returned.
            delta: the TD error :math:`\\delta_t` (keyword-only): a number, a 0-d tensor, a ``[K]``
                tensor for ``K`` stacked agents, or with ``num_envs=N`` a ``[N]`` tensor.
            reset: ``True`` to zero every trace after the step (the episode ended), or a bool
                ``[K]`` / ``[N]`` tensor selecting the agents / environments whose traces are zeroed.
            grads: the gradients to fold in, instead of ``p.grad``: a list in parameter order
                (every group's parameters in turn) or a dict by parameter name; required with
                ``num_envs``, each then ``[N, *p.shape]``.
            valid: with ``num_envs``, a bool ``[N]`` tensor, ``False`` for an environment whose step is
                not one of its own (Gymnasium's next-step autoreset: the step after an episode ended
                only resets). Its gradient is not folded in and its TD error counts as 0 (so it adds
                0 to the mean over environments, and stays out of the second moment's mean).
        """
        if closure is not None and not callable(closure):
            raise TypeError(f"TDLambda.step() takes the TD error as a keyword argument: write "
                            f"opt.step(delta={closure!r}) instead of opt.step({closure!r})")
        if delta is None:
            raise TypeError("TDLambda.step() needs the TD error as a keyword argument: write opt.step(delta=d)")
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        self._update(delta, reset, grads, valid)
        return loss

    def _update(self, delta: Delta, reset: bool | Tensor, grads: Any, valid: Tensor | None) -> Tensor | None:
        # Check and gather everything first, so that a bad call changes no state.
        for gi, group in enumerate(self.param_groups):
            self._check_group(gi, group)
        check = not all(group["allow_nonfinite"] for group in self.param_groups)
        delta = _check_delta(delta, check_finite=check)
        params = [p for group in self.param_groups for p in group["params"]]
        eligibilities = self._eligibilities(grads, params)
        agents = any(isinstance(group[a], Tensor) for group in self.param_groups for a in _PER_AGENT)
        lead = _check_lead(delta, params, self.num_envs, agents)
        reset = _check_reset(reset, lead)
        valid = _check_valid(valid, self.num_envs)
        plans, at = [], 0
        for group in self.param_groups:
            ps = group["params"]
            states = [self.state[p] for p in ps]
            for p, s in zip(ps, states):
                if "trace" not in s:
                    shape = p.shape if self.num_envs is None else (self.num_envs, *p.shape)
                    s["trace"] = torch.zeros(shape, dtype=p.dtype, device=p.device)
                if group["adaptive"] and "second_moment" not in s:
                    s["second_moment"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    s["step"] = 0
            moments = None
            if group["adaptive"]:
                for s in states:
                    s["step"] += 1
                moments = [(s["second_moment"], s["step"]) for s in states]
            plans.append((group, ps, eligibilities[at:at + len(ps)], [s["trace"] for s in states], moments))
            at += len(ps)
        return _step_groups(plans, delta, per_env=self.num_envs is not None, lead=lead, reset=reset, valid=valid)

    def _check_group(self, gi: int, group: dict[str, Any]) -> None:
        """Check group ``gi``'s settings when they changed since its last step (a scheduler, a
        write into ``param_groups``, a load); a ``[K]`` tensor is found by identity and version."""
        key = [_setting_key(group.get(k), False) for k in _DEFAULTS] + [len(group["params"])]
        if self._checked.get(gi) == key:
            return
        missing = [k for k in _DEFAULTS if k not in group]
        if missing:
            raise ValueError(f"Invalid param_groups: group {gi} has no {', '.join(missing)}")
        group.update(_check_hyperparameters(**{k: group[k] for k in _DEFAULTS}))
        if self.num_envs is not None:
            _refuse_per_agent(group)
        for pi, p in enumerate(group["params"]):
            for arg in _PER_AGENT:
                check_agent_dim(arg, group[arg], p, f"parameter {pi} of group {gi}")
        self._checked[gi] = [_setting_key(group.get(k), False) for k in _DEFAULTS] + [len(group["params"])]

    def _eligibilities(self, grads: Any, params: list[Tensor]) -> list[Tensor | None]:
        lead = () if self.num_envs is None else (self.num_envs,)
        if grads is None:
            if self.num_envs is not None:
                raise ValueError(f"Invalid grads: with num_envs={self.num_envs} pass the per-environment gradients, "
                                 "step(delta=..., grads=torchsga.func.per_env_grads(...)) or a list in parameter "
                                 "order")
            out = [p.grad for p in params]
            for i, g in enumerate(out):
                if g is not None and g.is_sparse:
                    raise RuntimeError(f"TDLambda does not support sparse gradients (parameter {i})")
            return out
        names = [n for group in self.param_groups for n in group.get("param_names", [None] * len(group["params"]))]
        if isinstance(grads, Mapping):
            if any(n is None for n in names):
                raise ValueError("Invalid grads: a dict by name needs the optimizer built on named parameters "
                                 "(TDLambda(module.named_parameters(), ...)); else pass a list in parameter order")
            missing = [n for n in names if n not in grads]
            if missing:
                raise ValueError(f"Invalid grads: no entry for parameter(s) {missing}")
            out = [grads[n] for n in names]
        elif isinstance(grads, (list, tuple)):
            out = list(grads)
            if len(out) != len(params):
                raise ValueError(f"Invalid grads: {len(out)} tensors for {len(params)} parameters")
        else:
            raise TypeError(f"Invalid grads: a {type(grads).__name__} (expected None, a list of tensors in parameter "
                            "order or a dict by parameter name)")
        for i, (g, p) in enumerate(zip(out, params)):
            want = (*lead, *p.shape)
            if g is not None and (not isinstance(g, Tensor) or tuple(g.shape) != want):
                got = tuple(g.shape) if isinstance(g, Tensor) else type(g).__name__
                label = names[i] if names[i] is not None else i
                raise ValueError(f"Invalid grads for parameter {label}: shape {got}, expected {want}")
        return out

    @torch.no_grad()
    def reset_traces(self, mask: Tensor | None = None) -> None:
        """Zero every trace, or those of the agents (environments) where the bool ``[K]`` (``[N]``)
        ``mask`` is True. The second moments of ``adaptive`` are kept."""
        zero_traces_([s["trace"] for s in self.state.values() if "trace" in s], mask, "[K] or [N]")


def td_lambda(
    params: Sequence[Tensor],
    grads: Sequence[Tensor | None],
    traces: Sequence[Tensor],
    *,
    delta: Delta,
    lr: PerAgent,
    gamma: PerAgent,
    lambda_: PerAgent,
    kappa: PerAgent | None = None,
    second_moments: Sequence[Tensor] | None = None,
    step: int | None = None,
    beta2: float = 0.999,
    eps: float = 1e-8,
    reset: bool | Tensor = False,
    valid: Tensor | None = None,
    allow_nonfinite: bool = False,
) -> Tensor | None:
    r"""Functional form of :class:`TDLambda` (one group): one in-place step on ``params`` and
    ``traces`` (and ``second_moments``); returns the bound's scale :math:`s` (a float64 tensor:
    0-d, ``[K]`` or ``[N]``), or ``None`` without ``kappa``.

    ``traces`` shaped like ``params`` (start from ``torch.zeros_like``) read ``grads`` shaped like
    them, and ``delta`` a number or a ``[K]`` tensor for ``K`` stacked agents; ``traces`` of shape
    ``[N, *p.shape]`` are per-environment traces, read ``grads`` of that shape and a ``[N]``
    ``delta``. A ``None`` grad adds nothing. ``second_moments`` (tensors shaped like ``params``,
    from zeros) make it the adaptive variant, with ``step`` the number of this step (1 at the
    first; the bias correction is :math:`1 - \beta_2^{\,\mathrm{step}}`). ``reset``: as in
    :meth:`TDLambda.step`, after the update; ``valid`` (per-environment traces only): as in
    :meth:`TDLambda.step`.
    """
    hyper = _check_hyperparameters(lr=lr, gamma=gamma, lambda_=lambda_, kappa=kappa, adaptive=second_moments is not None,
                                   beta2=beta2, eps=eps, allow_nonfinite=allow_nonfinite)
    params, grads, traces = list(params), list(grads), list(traces)
    if not (len(params) == len(grads) == len(traces)):
        raise ValueError(f"params, grads and traces must have equal lengths, got {len(params)}, {len(grads)}, "
                         f"{len(traces)}")
    if not params:
        raise ValueError("Invalid params: an empty list (expected the tensors to step)")
    per_env = traces[0].ndim == params[0].ndim + 1
    n = traces[0].shape[0] if per_env else None
    for i, (p, g, t) in enumerate(zip(params, grads, traces)):
        want = (n, *p.shape) if per_env else tuple(p.shape)
        if tuple(t.shape) != want:
            raise ValueError(f"Invalid traces[{i}]: shape {tuple(t.shape)}, expected {want} "
                             f"({'per-environment traces [N, *p.shape] like traces[0]' if per_env else 'like params'})")
        if g is not None and tuple(g.shape) != want:
            raise ValueError(f"Invalid grads[{i}]: shape {tuple(g.shape)}, expected {want} like traces[{i}]")
        for arg in _PER_AGENT:
            check_agent_dim(arg, hyper[arg], p, f"params[{i}]")
    if per_env:
        _refuse_per_agent(hyper)
    moments = None
    if second_moments is not None:
        second_moments = list(second_moments)
        step = check_int(step, "step", min=1, expected="the number of this step, an int >= 1 (with second_moments)")
        if len(second_moments) != len(params) or any(m.shape != p.shape for m, p in zip(second_moments, params)):
            raise ValueError("Invalid second_moments: expected one tensor shaped like each parameter")
        moments = [(m, step) for m in second_moments]
    delta = _check_delta(delta, check_finite=not hyper["allow_nonfinite"])
    agents = any(isinstance(hyper[a], Tensor) for a in _PER_AGENT)
    lead = _check_lead(delta, params, n, agents)
    reset = _check_reset(reset, lead)
    valid = _check_valid(valid, n)
    with torch.no_grad():
        return _step_groups([(hyper, params, grads, traces, moments)], delta, per_env=per_env, lead=lead, reset=reset,
                            valid=valid)


# --- the step, written once for the optimizer and the functional form ----------------------------


def _step_groups(plans: list[Any], delta: Delta, *, per_env: bool, lead: int | None,
                 reset: bool | Tensor, valid: Tensor | None = None) -> Tensor | None:
    """One step of every group: ``plans`` holds ``(settings, params, grads, traces, moments)`` with
    ``moments`` ``None`` or ``[(second_moment, step), ...]``. Phase one folds the gradients and
    forms the directions (and each bounded group's share of :math:`M`); phase two steps. ``lead``:
    the number of agents (environments) along the first dimension, ``None`` for one agent. ``valid``:
    a bool ``[N]`` tensor (per-environment traces); ``False`` adds no gradient and zeroes the TD error."""
    device = plans[0][1][0].device
    d64 = torch.as_tensor(delta, dtype=torch.float64, device=device) if isinstance(delta, Tensor) else float(delta)
    if valid is not None:
        d64 = torch.where(valid.to(device), d64, 0.0)
    bound: Tensor | None = None
    phases = []
    for group, params, grads, traces, moments in plans:
        decay = group["gamma"] * group["lambda_"]  # float64, a number or [K]
        for z, g in zip(traces, grads):
            z.mul_(per_agent(decay, z))
            if g is not None:
                z.add_(g if valid is None else g * agent_view(valid.to(device=g.device, dtype=g.dtype), g))
        directions = list(traces)
        if moments is not None:
            directions = [_normalized(z, v, step, d64, group["beta2"], group["eps"], per_env, valid)
                          for z, (v, step) in zip(traces, moments)]
        if group["kappa"] is not None:
            norm = sum(_l1(u, lead) for u in directions)  # float64: 0-d, or [K] / [N]
            share = group["kappa"] * group["lr"] * norm
            bound = share if bound is None else bound + share
        phases.append((group, params, directions))
    scale = None
    if bound is not None:
        delta_bar = d64.abs().clamp_min(1.0) if isinstance(d64, Tensor) else max(abs(d64), 1.0)
        scale = 1.0 / (delta_bar * bound).clamp_min(1.0)  # min(1, 1 / M)
    for group, params, directions in phases:
        factor = group["lr"] * d64  # float64: a number, 0-d, or [K] / [N]
        if group["kappa"] is not None:
            factor = factor * scale
        for p, u in zip(params, directions):
            if per_env:
                f = agent_view(torch.as_tensor(factor, dtype=torch.float64, device=p.device).to(p.dtype), u)
                p.add_((u * f).mean(0))
            elif isinstance(factor, Tensor):
                f = factor.to(device=p.device, dtype=p.dtype)
                p.add_(u * agent_view(f, u))
            else:
                p.add_(u, alpha=factor)
    for _, _, traces, _ in (plan[1:] for plan in plans):
        _reset_(traces, reset)
    return scale


def _normalized(z: Tensor, v: Tensor, step: int, d64: float | Tensor, beta2: float, eps: float,
                per_env: bool, valid: Tensor | None = None) -> Tensor:
    r""":math:`v \leftarrow \beta_2 v + (1-\beta_2)(\delta z)^2` (the mean over environments where
    ``per_env``), in place; returns :math:`z / (\sqrt{v / (1 - \beta_2^{step})} + \epsilon)`."""
    d = d64.to(device=z.device, dtype=z.dtype) if isinstance(d64, Tensor) else d64
    u = z * (agent_view(d, z) if isinstance(d, Tensor) else d)
    sq = u * u
    if per_env:  # the mean over the valid environments (their TD errors are 0 elsewhere)
        sq = sq.mean(0) if valid is None else sq.sum(0) / valid.sum().clamp_min(1).to(device=sq.device, dtype=sq.dtype)
    v.mul_(beta2).add_(sq, alpha=1.0 - beta2)
    denom = (v / (1.0 - beta2 ** step)).sqrt_().add_(eps)
    return z / denom


def _l1(u: Tensor, lead: int | None) -> Tensor:
    """:math:`\\lVert u \\rVert_1` in float64: over the whole tensor, or per slice of its first dimension."""
    if lead is None:
        return torch.linalg.vector_norm(u, 1, dtype=torch.float64)
    return torch.linalg.vector_norm(u.reshape(u.shape[0], -1), 1, dim=1, dtype=torch.float64)


def _reset_(traces: list[Tensor], reset: bool | Tensor) -> None:
    if reset is True:
        for t in traces:
            t.zero_()
    elif isinstance(reset, Tensor):
        for t in traces:
            t.masked_fill_(agent_view(reset.to(t.device), t), 0)


# --- checks --------------------------------------------------------------------------------------

_DEFAULTS = dict(lr=0.01, gamma=0.99, lambda_=0.8, kappa=None, adaptive=False, beta2=0.999, eps=1e-8,
                 allow_nonfinite=False)
_PER_AGENT = ("lr", "gamma", "lambda_", "kappa")
_STATE_KEYS = frozenset({"trace", "second_moment", "step"})


def _check_hyperparameters(**kwargs: Any) -> dict[str, Any]:
    """The settings given, checked; each ``[K]`` tensor as a checked float64 copy."""
    out = dict(kwargs)
    if "lr" in kwargs:
        out["lr"] = check_per_agent("lr", kwargs["lr"], lambda v: finite(v) & (v >= 0), "a finite number >= 0")
    for arg in ("gamma", "lambda_"):
        if arg in kwargs:
            out[arg] = check_per_agent(arg, kwargs[arg], lambda v: (v >= 0) & (v <= 1), "a number in [0, 1]")
    if kwargs.get("kappa") is not None:
        out["kappa"] = check_per_agent("kappa", kwargs["kappa"], lambda v: finite(v) & (v > 0),
                                       "None or a finite number > 0")
    if "beta2" in kwargs:
        b = kwargs["beta2"]
        if not is_real(b) or not 0 <= float(b) < 1:
            raise ValueError(f"Invalid beta2 value: {b!r} (expected a number in [0, 1))")
        out["beta2"] = float(b)
    if "eps" in kwargs:
        e = kwargs["eps"]
        if not is_real(e) or not (math.isfinite(float(e)) and float(e) > 0):
            raise ValueError(f"Invalid eps value: {e!r} (expected a finite number > 0)")
        out["eps"] = float(e)
    for flag in ("adaptive", "allow_nonfinite"):
        if flag in kwargs:
            out[flag] = check_bool(kwargs[flag], flag)
    return out


def _refuse_per_agent(settings: Mapping[str, Any]) -> None:
    for arg in _PER_AGENT:
        if isinstance(settings.get(arg), Tensor):
            raise ValueError(f"Invalid {arg} value: a [K] tensor with num_envs (per-environment traces share one "
                             "setting; for K agents with their own settings, stack them without num_envs)")


def _check_delta(delta: Any, *, check_finite: bool) -> Delta:
    """The TD error as a float or a floating 0-d / 1-d tensor (NumPy scalars as numbers, arrays as
    tensors); checked finite on the host unless ``check_finite`` is False."""
    if _is_numpy_array(delta):
        delta = torch.as_tensor(delta)
    if isinstance(delta, Tensor):
        if delta.ndim > 1:
            raise ValueError(f"Invalid delta shape {tuple(delta.shape)}: expected a number, a 0-d tensor, or a 1-d "
                             "tensor with one TD error per agent [K] or environment [N]")
        if delta.dtype == torch.bool or delta.is_complex():
            raise TypeError(f"Invalid delta dtype {delta.dtype}: expected a real floating tensor")
        if not delta.is_floating_point():
            delta = delta.to(torch.get_default_dtype())
        delta = delta.detach()
        if check_finite and not bool(torch.isfinite(delta).all()):
            raise ValueError(f"Invalid delta value: {delta} is not finite (pass allow_nonfinite=True to skip this "
                             "check; in training, a sign that the critic diverged: lower the learning rate)")
        return delta
    if not is_real(delta):
        raise TypeError(f"Invalid delta type {type(delta).__name__} ({delta!r}): expected a number, a 0-d tensor or "
                        "a 1-d tensor")
    value = float(delta)
    if check_finite and not math.isfinite(value):
        raise ValueError(f"Invalid delta value: {value} is not finite (pass allow_nonfinite=True to skip this check; "
                         "in training, a sign that the critic diverged: lower the learning rate)")
    return value


def _check_lead(delta: Delta, params: list[Tensor], num_envs: int | None, agents: bool) -> int | None:
    """The length of the first dimension that ``delta`` (and the bound, the resets) runs along:
    ``N`` environments, ``K`` agents, or ``None`` for one agent."""
    vector = isinstance(delta, Tensor) and delta.ndim == 1
    if num_envs is not None:
        if not vector or delta.shape[0] != num_envs:
            got = tuple(delta.shape) if isinstance(delta, Tensor) else type(delta).__name__
            raise ValueError(f"Invalid delta: with num_envs={num_envs} expected a [{num_envs}] tensor, got {got}")
        return num_envs
    if not vector and not agents:
        return None
    k = delta.shape[0] if vector else next(p.shape[0] for p in params if p.ndim > 0)
    for i, p in enumerate(params):
        if p.ndim == 0 or p.shape[0] != k:
            raise ValueError(f"Invalid delta shape {tuple(getattr(delta, 'shape', ()))}: [K] TD errors (or [K] "
                             f"settings) need K={k} agents on the first dimension of every parameter, but parameter "
                             f"{i} has shape {tuple(p.shape)}")
    return k


def _check_reset(reset: Any, lead: int | None) -> bool | Tensor:
    if isinstance(reset, Tensor) and reset.ndim == 0 and reset.dtype == torch.bool:
        return bool(reset)
    if isinstance(reset, Tensor):
        if reset.dtype != torch.bool or lead is None or reset.shape != (lead,):
            want = f"[{lead}] bool tensor" if lead is not None else "bool (one agent: no mask)"
            raise ValueError(f"Invalid reset value: a {reset.dtype} tensor of shape {tuple(reset.shape)} (expected "
                             f"True, False or a {want})")
        return reset
    return check_bool(reset, "reset")


def _check_valid(valid: Any, num_envs: int | None) -> Tensor | None:
    if valid is None:
        return None
    if num_envs is None:
        raise ValueError("Invalid valid: masks of environments need per-environment traces (num_envs=N)")
    if not isinstance(valid, Tensor) or valid.dtype != torch.bool or valid.shape != (num_envs,):
        got = f"a {valid.dtype} tensor of shape {tuple(valid.shape)}" if isinstance(valid, Tensor) else repr(valid)
        raise ValueError(f"Invalid valid value: {got} (expected None or a [{num_envs}] bool tensor)")
    return valid


def _check_td_state(state_dict: Any, groups: list[dict[str, Any]], num_envs: int | None) -> None:
    def check_group(gi: int, group: dict[str, Any], mine: dict[str, Any]) -> None:
        checked = _check_hyperparameters(**{k: v for k, v in group.items() if k in _DEFAULTS})
        if num_envs is not None:
            _refuse_per_agent(checked)
        for arg in _PER_AGENT:
            value = checked.get(arg)
            for pi, p in enumerate(mine["params"] if isinstance(value, Tensor) else ()):
                check_agent_dim(arg, value.to(p.device), p, f"parameter {pi} of group {gi}")

    shapes = check_saved_groups(state_dict, groups, owner="TDLambda", article="a", required=("lr", "gamma", "lambda_"),
                                check_group=check_group, state_keys=_STATE_KEYS, state_owner="TDLambda")
    lead = () if num_envs is None else (num_envs,)
    for pid, state in state_dict["state"].items():
        if pid not in shapes:
            raise ValueError(f"Invalid state_dict: state for parameter {pid!r}, which no parameter group lists")
        expected = {"trace": (*lead, *shapes[pid]), "second_moment": shapes[pid]}
        for key, want in expected.items():
            t = state.get(key)
            if t is not None and (not isinstance(t, Tensor) or not t.is_floating_point() or tuple(t.shape) != want):
                got = f"shape {tuple(t.shape)}" if isinstance(t, Tensor) else f"a {type(t).__name__}"
                raise ValueError(f"Invalid state_dict: the {key} of parameter {pid} has {got}, expected a floating "
                                 f"tensor of shape {want}" + (f" (num_envs={num_envs})" if key == "trace" and lead
                                                              else ""))
        if ("second_moment" in state) != ("step" in state):
            raise ValueError(f"Invalid state_dict: the state of parameter {pid} needs both 'second_moment' and 'step'")
        if "step" in state and not (type(state["step"]) is int and state["step"] >= 0):
            raise ValueError(f"Invalid state_dict: the step of parameter {pid} is {state['step']!r} (expected an int "
                             ">= 0)")
