r"""The SGA update written once: trace decay, subnormal flush, baseline and direction.

:class:`~torchsga.SGAOptimizer` (through :func:`torchsga.optim.sga`) and
:class:`~torchsga.optim.EligibilityTraces` both call these functions, and the fused C kernel
(torchsga/fast/sga_crawler.c) ports them line for line, so the three compute the same numbers;
the optimizer's fused CPU step (torchsga/optim/_sga_step.c, :mod:`torchsga.optim._fused`) ports
:func:`decay_and_fold_`, :func:`flush_subnormals_` and :func:`ascend_along_` element by element,
with the factor formed here, and is checked against them (tests/unit/optim/test_fused.py):

* :func:`advantage` / :func:`running_advantage`: :math:`r - b`, with :math:`b` a constant or the
  mean of the *earlier* rewards. The mean is kept in the parameter's dtype, the count is an
  integer (a Python ``int``, or an int64 tensor of per-environment counts where steps can be
  masked out), and one step is ``mean += (r - mean) * (1 / count)`` with ``1 / count`` formed in
  float64 and rounded to the mean's dtype: the kernel's rule.
* :func:`sga_direction`: :math:`D \leftarrow \gamma D` (entries below the dtype's smallest normal
  flushed to 0), :math:`D \leftarrow D + e`, and the direction :math:`D\,((1-\gamma)(r-b))`, formed
  once; the optimizer ascends ``p.add_(d, alpha=lr)`` (:func:`ascend_`), ``EligibilityTraces``
  writes ``p.grad = -d`` and ``SGD(lr)`` does ``p.add_(-d, alpha=-lr)``: the same bits.
  :func:`decay_and_fold_`, :func:`scale_directions` and :func:`ascend_along_` are its steps over
  a list of tensors, per tensor or with torch's multi-tensor kernels (``foreach``), the same ops
  and so the same bits; :func:`sga_direction` is their one-tensor form.

``lr``, ``gamma`` and a constant ``baseline`` are each a number or a float64 ``[K]`` tensor, one
value per agent along the first dimension of every parameter (:mod:`torchsga._per_agent`); the
same expressions serve both, and agent ``k`` of a ``[K]`` setting gets the bits of a run with the
numbers ``lr[k]``, ``gamma[k]``, ``baseline[k]``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from torchsga._per_agent import PerAgent, add_scaled_, per_agent

Reward = float | int | Tensor

#: dtypes whose traces are flushed to zero below the smallest normal number
FLUSHED = (torch.float32, torch.float16, torch.bfloat16)
_TINY = {dtype: torch.finfo(dtype).tiny for dtype in FLUSHED}


def agent_view(x: Tensor, like: Tensor) -> Tensor:
    """View a 0-d or [K] tensor so that it broadcasts along the first dimension of ``like``."""
    if x.ndim == 0:
        return x
    return x.view(x.shape[0], *([1] * (like.ndim - 1)))


def advantage(reward: Reward, baseline: PerAgent, like: Tensor, valid: Tensor | None = None) -> float | Tensor:
    """``reward - baseline`` for a constant baseline: in float64 for a number reward (a Python float,
    or a float64 ``[K]`` tensor for a ``[K]`` baseline), else a tensor shaped like the reward (and
    the baseline) in ``like``'s dtype; 0 where ``valid`` is False."""
    if not isinstance(reward, Tensor) and valid is None:
        return reward - baseline
    if (valid is None and reward.dtype == like.dtype and like.dtype in (torch.float32, torch.float64)
            and reward.device == like.device
            and (not isinstance(baseline, Tensor) or (baseline.ndim == 0 and baseline.dtype == like.dtype))):
        # torch reads a number (or a 0-d operand() of it) in the reward's dtype: the same bits, one op
        return reward - baseline
    adv = torch.as_tensor(reward, dtype=like.dtype, device=like.device) - torch.as_tensor(
        baseline, dtype=like.dtype, device=like.device
    )
    if valid is not None:
        adv = adv * valid.to(adv.dtype)
    return adv


def running_advantage(state: dict[str, Any], reward: Reward, like: Tensor, valid: Tensor | None = None) -> Tensor:
    """``reward - mean`` of the earlier rewards (shaped like the reward); then the reward enters the mean. The state dict holds ``reward_mean`` (a tensor shaped like the reward, in
    ``like``'s dtype) and ``reward_count``, created here on the first call (0 before the first reward).

    ``valid`` (a bool tensor shaped like the reward) marks the entries whose reward counts; the
    others get advantage 0 and leave their mean and count alone. With ``valid`` the count must be
    an int64 tensor of per-entry counts (put one in the state before the first call); without it,
    an ``int`` or such a tensor. The same rule either way: with every entry valid, both give the
    same bits.
    """
    r = torch.as_tensor(reward, dtype=like.dtype, device=like.device)
    if "reward_mean" not in state:
        state["reward_mean"] = torch.zeros_like(r)
    state.setdefault("reward_count", 0)
    mean, count = state["reward_mean"], state["reward_count"]
    adv = r - mean  # the baseline is the mean of earlier rewards only
    if valid is None:
        count = count + 1
        step = 1.0 / count if not isinstance(count, Tensor) else (1.0 / count.double()).to(mean.dtype)
        mean.add_(adv * step)
    else:
        if not isinstance(count, Tensor):
            raise TypeError("running_advantage with valid= needs per-entry counts: an int64 tensor reward_count")
        count = count + valid.long()
        step = (1.0 / count.clamp_min(1).double()).to(mean.dtype)
        mean.add_(torch.where(valid, adv * step, torch.zeros_like(adv)))
        adv = adv * valid.to(adv.dtype)
    state["reward_count"] = count
    return adv


def flush_subnormals_(traces: list[Tensor]) -> None:
    """Set the entries with magnitude <= the dtype's smallest normal to 0, in place, in every trace
    of float32, float16 or bfloat16 (others are left alone; NaN and inf pass through).

    Eagerly one in-place pass per tensor (``hardshrink(out=)``); under ``torch.compile``,
    ``torch.func.vmap`` or ``torch.func.grad``, whose tracing and batching rules do not cover that
    ``out=`` form, the same values through ``copy_(hardshrink(trace))``."""
    functional = torch.compiler.is_compiling() or any(map(torch._C._functorch.is_functorch_wrapped_tensor, traces))
    for trace in traces:
        tiny = _TINY.get(trace.dtype)
        if tiny is not None:
            if functional:
                trace.copy_(torch.hardshrink(trace, tiny))
            else:
                torch.hardshrink(trace, tiny, out=trace)


def direction_factor(adv: float | Tensor, gamma: PerAgent, dtype: torch.dtype,
                     one_minus_gamma: Tensor | None = None) -> float | Tensor:
    r""":math:`(1-\gamma)\,\mathrm{adv}`, formed in ``adv``'s dtype (float64 for numbers), a tensor
    rounded to ``dtype``; 0-d or ``[K]`` (view it with :func:`agent_view` for each trace).
    ``one_minus_gamma``: :math:`1-\gamma` for a number ``gamma``, made by :func:`operand` for
    ``adv`` once (the same bits as the number)."""
    if not isinstance(adv, Tensor):
        factor = (1.0 - gamma) * adv
        return factor.to(dtype) if isinstance(factor, Tensor) else factor
    factor = adv * (per_agent(1.0 - gamma, adv) if one_minus_gamma is None else one_minus_gamma)
    return factor if factor.dtype == dtype else factor.to(dtype)


def operand(x: float | Tensor, like: Tensor) -> float | Tensor:
    """``x`` as the second operand of an elementwise op on ``like``: a ``[K]`` tensor viewed along
    its first dimension; a number, eagerly, as a 0-d CPU tensor in the op's compute dtype (float32
    for float32/16/bfloat16, float64 for float64). torch reads a CPU scalar operand in that
    dtype either way, so the bits are those of the number; the tensor skips the conversion that
    torch makes of a Python number at every call."""
    if isinstance(x, Tensor):
        return agent_view(x, like)
    dtype = _OPMATH.get(like.dtype)
    if dtype is None or torch.compiler.is_compiling() or (dtype == torch.float32 and abs(x) > _F32_MAX):
        return x  # beyond float32's range: torch's own conversion (to inf), which a 0-d tensor refuses
    return torch.scalar_tensor(x, dtype=dtype)


_OPMATH = {torch.float32: torch.float32, torch.float16: torch.float32, torch.bfloat16: torch.float32,
           torch.float64: torch.float64}
_F32_MAX = torch.finfo(torch.float32).max


def decay_and_fold_(traces: list[Tensor], eligibilities: list[Tensor | None], *, gamma: PerAgent,
                    flush_subnormals: bool = True, foreach: bool = False) -> None:
    r""":math:`D \leftarrow \gamma D` (flushed where subnormal), then :math:`D \leftarrow D + e` for
    every trace, in place; an eligibility ``None`` adds nothing. ``foreach`` does the same ops with
    torch's multi-tensor kernels (the same bits: each op is exact per element and per tensor)."""
    if foreach and not isinstance(gamma, Tensor):
        torch._foreach_mul_(traces, gamma)
    elif isinstance(gamma, Tensor) and gamma.ndim == 0:  # an operand made by operand()
        for trace in traces:
            trace.mul_(gamma)
    elif isinstance(gamma, Tensor):  # [K]
        for trace in traces:
            trace.mul_(per_agent(gamma, trace))
    else:
        ops: dict[torch.dtype, Any] = {}
        for trace in traces:
            g = ops.get(trace.dtype)
            if g is None:
                g = ops[trace.dtype] = operand(gamma, trace)
            trace.mul_(g)
    if flush_subnormals:
        flush_subnormals_(traces)
    pairs = [(t, e) for t, e in zip(traces, eligibilities) if e is not None]
    if foreach and pairs:
        torch._foreach_add_([t for t, _ in pairs], [e for _, e in pairs])
    else:
        for trace, e in pairs:
            trace.add_(e)


def scale_directions(traces: list[Tensor], factor: float | Tensor, *, foreach: bool = False) -> list[Tensor]:
    """``D * factor`` for every trace (new tensors): ``factor`` a number, a 0-d tensor or a ``[K]``
    tensor along the traces' first dimension, in the traces' dtype (:func:`direction_factor`)."""
    if isinstance(factor, Tensor) and factor.ndim == 1:
        factors = [agent_view(factor, t) for t in traces]
        return torch._foreach_mul(traces, factors) if foreach else [t * f for t, f in zip(traces, factors)]
    if foreach:
        return torch._foreach_mul(traces, factor)
    f = operand(factor, traces[0]) if traces else factor
    return [t * f for t in traces]


def ascend_along_(params: list[Tensor], traces: list[Tensor], factor: float | Tensor, lr: PerAgent, *,
                  foreach: bool = False, scratch: Tensor | None = None) -> None:
    """``p += lr * (D * factor)`` for every parameter and its trace: :func:`scale_directions`, then
    :func:`ascend_`, the same bits. Per tensor, each direction is formed and used in turn, in
    ``scratch`` (a flat buffer of the traces' dtype and device, at least as long as the largest
    contiguous trace) where given, so that no step allocates."""
    if foreach:
        ascend_all_(params, scale_directions(traces, factor, foreach=True), lr, foreach=True)
        return
    per_agent_factor = isinstance(factor, Tensor) and factor.ndim == 1
    f = factor if per_agent_factor or not traces else operand(factor, traces[0])
    for p, trace in zip(params, traces):
        fp = agent_view(f, trace) if per_agent_factor else f
        n = trace.numel()
        if scratch is not None and n >= _SCRATCH_FROM and n <= scratch.numel() and trace.is_contiguous():
            d = torch.mul(trace, fp, out=scratch[:n].view(trace.shape))
        else:
            d = trace * fp
        add_scaled_(p, d, lr)


#: tensors from this many entries form their direction in the scratch buffer (a fresh allocation of
#: that size costs more than the view; below it, the view costs more)
_SCRATCH_FROM = 1 << 16


def sga_direction(trace: Tensor, eligibility: Tensor | None, adv: float | Tensor, *, gamma: PerAgent,
                  flush_subnormals: bool = True, valid: Tensor | None = None) -> Tensor:
    r"""Fold one eligibility into ``trace`` in place and return the ascent direction
    :math:`D\,((1-\gamma)\,\mathrm{adv})` (without ``lr``); a ``[K]`` ``adv`` or ``gamma`` scales the
    trace's first dimension (agents or environments). The factor :math:`(1-\gamma)\,\mathrm{adv}` is
    formed in ``adv``'s dtype (float64 for numbers), then rounded to the trace's.

    :math:`D \leftarrow \gamma D`, flushed where subnormal (float32/16, bfloat16; NaN and inf pass
    through); then :math:`D \leftarrow D + e`, with ``e`` 0 where it is ``None`` and, with ``valid``
    (a bool tensor along the trace's first dimension), 0 in the entries that are not valid. The
    one-tensor form of :func:`decay_and_fold_` and :func:`scale_directions`.
    """
    if eligibility is not None and valid is not None:
        eligibility = eligibility * agent_view(valid.to(eligibility.dtype), eligibility)
    decay_and_fold_([trace], [eligibility], gamma=gamma, flush_subnormals=flush_subnormals)
    return scale_directions([trace], direction_factor(adv, gamma, trace.dtype))[0]


def ascend_(p: Tensor, direction: Tensor, lr: PerAgent) -> None:
    """``p += lr * direction`` in place, ``lr`` a number or ``[K]`` (:func:`torchsga._per_agent.add_scaled_`)."""
    add_scaled_(p, direction, lr)


def ascend_all_(params: list[Tensor], directions: list[Tensor], lr: PerAgent, *, foreach: bool = False) -> None:
    """:func:`ascend_` for every parameter; ``foreach``: torch's multi-tensor ``add_`` (a number ``lr``)."""
    if foreach and not isinstance(lr, Tensor):
        torch._foreach_add_(params, directions, alpha=lr)
    else:
        for p, d in zip(params, directions):
            add_scaled_(p, d, lr)


def zero_traces_(traces: list[Tensor], mask: Any, lead: str = "[K]") -> None:
    """Zero every trace (``mask`` None), or those rows of each trace (its first dimension: agents or
    environments) where the 1-d bool ``mask`` is True, after checking ``mask`` against every trace."""
    if mask is None:
        for trace in traces:
            trace.zero_()
        return
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool or mask.ndim != 1:
        got = f"a {mask.dtype} tensor of shape {tuple(mask.shape)}" if isinstance(mask, Tensor) else repr(mask)
        raise TypeError(f"Invalid mask: expected None or a 1-d bool tensor of shape {lead}, got {got}")
    for trace in traces:
        if trace.ndim == 0 or trace.shape[0] != mask.shape[0]:
            raise ValueError(f"Invalid mask of shape {tuple(mask.shape)}: a trace has shape {tuple(trace.shape)}, "
                             f"whose first dimension is not {mask.shape[0]}")
    for trace in traces:
        trace.masked_fill_(agent_view(mask.to(trace.device), trace), 0)


def check_saved_groups(state_dict: Any, groups: list[dict[str, Any]], *, owner: str, article: str,
                       required: tuple[str, ...], check_group: Callable[[int, dict[str, Any], dict[str, Any]], None],
                       state_keys: frozenset[str], state_owner: str) -> dict[Any, tuple[int, ...]]:
    """The checks of a trace optimizer's ``load_state_dict`` argument that every one of them makes,
    before anything is loaded: an optimizer state (``state`` and ``param_groups``) with as many
    groups as ``groups``, each holding the ``required`` settings, passing ``check_group(gi, saved,
    mine)`` (its TypeError or ValueError reported as the group's) and listing as many parameters;
    ``state`` a dict whose entries hold only ``state_keys``. ``owner`` names the optimizer class
    (``article`` is "a" or "an"), ``state_owner`` the owner of ``state_keys`` in the messages. Returns
    each saved parameter id's shape, that of the parameter it is loaded into."""
    if not isinstance(state_dict, dict) or not {"state", "param_groups"} <= set(state_dict):
        got = sorted(state_dict) if isinstance(state_dict, dict) else type(state_dict).__name__
        raise ValueError(f"Invalid state_dict: expected an optimizer state with 'state' and 'param_groups', got {got}")
    saved = state_dict["param_groups"]
    if not isinstance(saved, list) or len(saved) != len(groups):
        n = len(saved) if isinstance(saved, list) else type(saved).__name__
        raise ValueError(f"Invalid state_dict: {n} parameter groups, this {owner} has {len(groups)}")
    shapes = {}
    for gi, (group, mine) in enumerate(zip(saved, groups)):
        missing = [k for k in required if not isinstance(group, dict) or k not in group]
        if missing:
            keys = ", ".join(sorted(group)) if isinstance(group, dict) else type(group).__name__
            raise ValueError(f"Invalid state_dict: parameter group {gi} has no {' or '.join(map(repr, missing))} "
                             f"(its keys: {keys}): not the state of {article} {owner}")
        try:
            check_group(gi, group, mine)
        except (TypeError, ValueError) as e:
            raise ValueError(f"Invalid state_dict: parameter group {gi}: {e}") from None
        ids = group.get("params", [])
        if len(ids) != len(mine["params"]):
            raise ValueError(f"Invalid state_dict: parameter group {gi} has {len(ids)} parameters, this {owner}'s "
                             f"has {len(mine['params'])}")
        shapes.update({pid: tuple(p.shape) for pid, p in zip(ids, mine["params"])})
    if not isinstance(state_dict["state"], dict):
        raise ValueError(f"Invalid state_dict: 'state' is a {type(state_dict['state']).__name__}, expected a dict")
    for pid, state in state_dict["state"].items():
        foreign = sorted(set(state) - state_keys) if isinstance(state, dict) else [type(state).__name__]
        if foreign:
            raise ValueError(f"Invalid state_dict: the state of parameter {pid} holds {', '.join(map(str, foreign))}, "
                             f"not {state_owner}'s {', '.join(sorted(state_keys))}: the state of another optimizer")
    return shapes

