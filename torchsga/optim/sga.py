r"""Stochastic gradient ascent with a discounted eligibility trace (Kimura et al., 1997)."""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Callable, Iterable, Mapping, Sequence
from itertools import chain
from typing import Any, NamedTuple

import torch
from torch import Tensor
from torch.optim import Optimizer
from torch.optim.optimizer import _default_to_fused_or_foreach, _global_optimizer_post_hooks, _global_optimizer_pre_hooks

from torchsga._per_agent import PerAgent, check_agent_dim, check_per_agent, finite
from torchsga.checks import InvalidTypeError, check_bool, is_real
import torchsga.optim._fused as _fused
from torchsga.optim._core import (_SCRATCH_FROM, advantage, ascend_along_, decay_and_fold_,
                                  check_saved_groups, direction_factor, operand, running_advantage,
                                  zero_traces_)

__all__ = ["SGAOptimizer", "sga", "NonFiniteRewardError", "NonFiniteWeightsError"]

Reward = float | int | Tensor

#: what the finite-reward check of SGAOptimizer and sga() suggests
_SKIP_HINT = "pass allow_nonfinite=True to the optimizer to skip this check"


def _step_hooks(func: Callable[..., Any]) -> Callable[..., Any]:
    """``func`` (a ``step``) run as :class:`torch.optim.Optimizer`'s ``profile_hook_step`` runs it, the
    step hooks (global and the optimizer's, pre and post) in the same order and with the same
    arguments, and ``func`` itself without gradients, as ``@torch.no_grad()`` would: at a cost
    that fits a step of a few microseconds. The profiler's ``Optimizer.step#<class>.step`` range
    is opened only while a profiler runs (``torch.autograd.profiler._is_profiler_enabled``, torch's
    own fast check) or under ``torch.compile``; entering it costs more than the fused step of a
    small network. ``hooked`` tells torch's ``Optimizer`` not to wrap the step a second time."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        self = args[0]
        if type(self).step is not wrapper:  # a subclass's own step, which torch's wrapper (and its hooks) ran
            with torch.no_grad():
                return func(*args, **kwargs)
        if getattr(torch.autograd.profiler, "_is_profiler_enabled", True) or torch.compiler.is_compiling():
            with torch.autograd.profiler.record_function(f"Optimizer.step#{type(self).__name__}.step"):
                return _run_with_hooks(func, self, args, kwargs, functional=True)
        return _run_with_hooks(func, self, args, kwargs, functional=False)

    wrapper.hooked = True  # type: ignore[attr-defined]
    return wrapper


def _run_with_hooks(func: Callable[..., Any], self: Optimizer, args: tuple[Any, ...], kwargs: dict[str, Any],
                    functional: bool) -> Any:
    pre = self._optimizer_step_pre_hooks
    if pre or _global_optimizer_pre_hooks:
        for pre_hook in chain(_global_optimizer_pre_hooks.values(), pre.values()):
            result = pre_hook(self, args, kwargs)
            if result is not None:
                if isinstance(result, tuple) and len(result) == 2:
                    args, kwargs = result
                else:
                    raise RuntimeError(f"{func} must return None or a tuple of (new_args, new_kwargs), but got {result}.")
    if functional:  # traced: the context manager dynamo knows
        with torch.no_grad():
            out = func(*args, **kwargs)
    else:
        enabled = torch.is_grad_enabled()
        torch._C._set_grad_enabled(False)
        try:
            out = func(*args, **kwargs)
        finally:
            torch._C._set_grad_enabled(enabled)
    self._optimizer_step_code()
    post = self._optimizer_step_post_hooks
    if post or _global_optimizer_post_hooks:
        for post_hook in chain(post.values(), _global_optimizer_post_hooks.values()):
            post_hook(self, args, kwargs)
    return out


class NonFiniteRewardError(ValueError):
    """A reward holding NaN or infinity, refused before it reaches the weights (in a training run:
    usually a sign that the policy diverged, its weights or actions overflowed)."""


class NonFiniteWeightsError(ValueError):
    """A step of :class:`SGAOptimizer` with ``check_weights=True`` refused because its update would
    have made a weight NaN or infinite; the weights are those before it."""


class SGAOptimizer(Optimizer):
    r"""Online policy-gradient ascent with discounted eligibility traces.

    The optimizer reads ``p.grad`` as the *eligibility* of the action just taken, the gradient
    of the summed log-probability :math:`\ln \pi(a_t, W, X_t)` (not of a loss), folds it into a
    discounted trace kept in ``self.state[p]["trace"]``, and moves the weights along the trace
    scaled by the reward:

    .. math::
        \begin{aligned}
            e(t) &= \nabla_W \ln \pi(a_t, W, X_t)
                && \text{(read from } \texttt{p.grad}\text{)} \\
            D(t) &= e(t) + \gamma\, D(t-1), \qquad D(-1) = 0 \\
            W &\leftarrow W + \mathrm{lr}\,(1 - \gamma)\,(r_t - b)\, D(t)
        \end{aligned}

    This is Figure 5 of H. Kimura, K. Miyazaki and S. Kobayashi, "Reinforcement Learning in
    POMDPs with Function Approximation", ICML 1997, with :math:`\alpha` = ``lr`` and the
    reinforcement baseline :math:`b` = ``baseline``. Their Theorem 1: with the policy held fixed,
    the time average of :math:`(r_t - b) D(t) / (1 - \gamma)` converges to
    :math:`\sum_s U^\pi(s)\, \partial V^\pi_\gamma(s) / \partial W`.

    A training step is::

        dist = policy(obs)
        action = dist.sample()
        opt.zero_grad()
        dist.log_prob(action).sum().backward()   # p.grad = e(t)
        obs, reward, *_ = env.step(action)
        opt.step(reward=reward)                   # D <- e + gamma D; W <- W + ...

    Args:
        params: an iterable of parameters (in a fixed order: a ``set`` is refused) or of dicts
            defining parameter groups; every setting below may differ per group. Parameters must
            be floating-point tensors.
        lr: learning rate :math:`\alpha \ge 0` (the paper's 0.4); a number, or a ``[K]`` tensor
            for ``K`` agents stacked on the first dimension of every parameter of the group (agent
            ``k`` uses ``lr[k]``: a whole sweep of settings as one batch).
        gamma: trace discount :math:`0 \le \gamma < 1`; also the discount of the values whose
            gradient the update follows (Theorem 1). A number or a ``[K]`` tensor, as ``lr``.
        baseline: the reinforcement baseline :math:`b`, a finite number (the paper's 0.01), a
            ``[K]`` tensor of them (one per agent, as ``lr``), or ``"running"``: :math:`b` is then
            the mean of the rewards of all *earlier* steps (0 before the first reward), one mean
            per agent when rewards come as a ``[K]`` tensor.
            It lives in ``self.state[p]["reward_mean"]`` (in the parameter's dtype) and
            ``["reward_count"]`` (an ``int``); the rule, shared with
            :class:`~torchsga.optim.EligibilityTraces` and the fused C kernel, is
            :func:`torchsga.optim._core.running_advantage`.
        allow_nonfinite: if ``False`` (default), a reward holding NaN or infinity is refused
            (section "Refused steps"). ``True`` skips the check; a non-finite reward then
            propagates into the weights.
        check_weights: if ``True``, a step whose update would make any weight NaN or infinite (a
            huge finite reward or lr, a NaN or infinite gradient) is refused: no weight, trace or
            running mean of any group changes, and :class:`NonFiniteWeightsError` follows
            (section "Refused steps"). Off by default: it forms the new weights in copies and
            reads them once more (about twice the memory traffic of a step).
        flush_subnormals: if ``True`` (default), trace entries of a float32, float16 or bfloat16
            parameter whose magnitude falls below the dtype's smallest normal number are set to
            zero after each decay. Traces of inputs an agent stops seeing decay geometrically and
            reach float32's subnormal range after about 830 steps at ``gamma = 0.9``; CPU arithmetic
            on subnormals is several times slower. The flush changes no weight: the dropped
            contributions lie far below the weights' float32 resolution (tests/unit/optim/test_sga.py
            checks bit-identical weights with and without it). float64 traces are not touched.
        foreach: ``None`` (default) runs torch's multi-tensor (``torch._foreach_*``) kernels where
            torch's own optimizers would (every parameter of the group on CUDA or a similar
            device, :func:`torch.optim.optimizer._default_to_fused_or_foreach`), else the
            per-tensor loop; ``True`` / ``False`` choose. Both give the same bits (each op is
            exact per element; tests/unit/optim/test_foreach.py compares them).
        fused: the fused CPU step, as torch's ``Adam(fused=)``: one C call per group and one pass
            per element (decay, subnormal flush, fold, ascent) where the per-tensor loop makes
            five, with the same bits (tests/unit/optim/test_fused.py compares them over many
            steps). ``None`` (default) takes it where it applies and ``foreach`` is ``None``: a
            group of dense contiguous float32 or float64 CPU parameters (one dtype), number ``lr``
            and ``gamma``, a number or ``"running"`` baseline, a number or 0-d CPU reward,
            ``check_weights`` off in every group, not under ``torch.compile`` or functorch, at most
            four intra-op threads where a tensor has 32,768 entries or more (torch splits those over
            its threads; ``_fused.MAX_THREADS``), and a C library built
            at install (or at first use) on a CPU with AVX2 and FMA whose torch kernels round as
            it does (checked once on a probe); elsewhere the torch path runs. ``True`` raises a
            ``ValueError`` naming what does not fit (at construction where that is known then,
            else at the step, before anything changes); ``False`` never fuses. The fused step
            runs on one thread.

    Rewards (the keyword-only ``reward`` of :meth:`step`):
        * a Python number or 0-d tensor: one agent, or one reward shared by all parameters;
        * a tensor of shape ``[K]``: ``K`` independent agents stacked on the first dimension of
          every parameter (e.g. :class:`torchsga.policies.BernoulliPolicy` with ``n_agents=K``);
          agent ``k``'s slice of every parameter is scaled by ``reward[k]``;
        * NumPy scalars (``np.float32(1.0)``) count as numbers, and NumPy arrays (0-d, or a
          vector env's ``[K]`` rewards) as tensors of their dtype: the step is the one that
          ``float(r)`` or ``torch.tensor(r)`` gives, to the bit. Under ``torch.compile`` pass
          tensors: a Python number is a constant of the graph, and a new value recompiles it.

    Refused steps (non-finite rewards, and the weights with ``check_weights``):
        * A number reward, and a NumPy scalar or array (its values are on the host already), is
          checked on the host: NaN, infinity or an integer too large for a float raises
          :class:`NonFiniteRewardError` at once, before anything changes.
        * A tensor reward is checked on its device, without a host synchronization (no
          ``.item()``, no ``bool()``): a verdict flag (a 0-d bool tensor) is ANDed with "every
          entry is finite", and while it is ``False`` each step's advantage is 0 and the running
          mean keeps its value, so the weights stay those before the first refused reward (the
          traces still fold in the gradients; with ``check_weights`` they are kept too; a running
          baseline's ``reward_count``, a Python ``int``, still counts the step). One non-finite
          entry of a ``[K]`` reward refuses the step for every agent.
        * The verdicts are read, and the error raised once and cleared, at :meth:`check_nonfinite`
          (call it at your sync points), at :meth:`state_dict` (no checkpoint follows a refused
          step silently), at the next step with a number reward, and eagerly every 64th step with
          a tensor reward (one sync amortized over 64 steps; none inside ``torch.compile``).
        * With ``check_weights=True`` and a number reward, the step reads its verdict at its end
          (one synchronization per step) and raises :class:`NonFiniteWeightsError` at once.

    Per-agent hyperparameters (``[K]`` tensors):
        * each entry is checked like a number (the message names the index: ``Invalid lr value:
          lr[3] = -0.1 (expected a finite number >= 0)``); the tensor must be 1-d and floating, on
          the device of the group's parameters, and every parameter of the group must have ``K``
          on its first dimension. The group keeps a float64 copy, so ``state_dict()`` holds
          tensors (``torch.load(weights_only=True)`` reads it) and :meth:`load_state_dict` checks
          them again and moves them to the parameters' device.
        * agent ``k`` of a ``[K]`` setting computes the same bits as agent ``k`` of a run whose
          setting is the number ``lr[k]`` (``gamma[k]``, ``baseline[k]``): the entries are rounded
          to the parameter's dtype as torch rounds a number (:mod:`torchsga._per_agent`).
        * settings are checked when they are set: at construction, :meth:`add_param_group` and
          :meth:`load_state_dict`, and at the first :meth:`step` after a change in
          ``param_groups`` (a scheduler's, or a write; a tensor replaced or written in place is
          checked entry by entry again, found by its identity and version counter), not at every
          step. Under ``torch.compile``, numbers are checked when the graph is traced.

    Notes:
        * A parameter whose ``grad`` is ``None`` contributes zero eligibility at that step: its
          trace still decays (:math:`D \leftarrow \gamma D`) and its update along the decayed
          trace is still applied. Call ``zero_grad()`` before each ``backward()``, as with any
          torch optimizer; gradients that accumulate over steps are read as one eligibility.
        * Each parameter may appear once (``ValueError`` otherwise, naming the group and index);
          :meth:`load_state_dict` refuses the state of another optimizer, or groups without
          ``lr`` and ``gamma``, before anything changes.
        * ``step(closure)`` returns what the closure returns, as :class:`torch.optim.Optimizer`
          prescribes; the closure runs with gradients enabled before the update.
        * Differences from the paper: none in the update. The running baseline, per-group and
          per-agent hyperparameters are additions; the paper uses a constant :math:`b`.
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        lr: PerAgent = 0.4,
        gamma: PerAgent = 0.9,
        baseline: PerAgent | str = 0.01,
        *,
        allow_nonfinite: bool = False,
        check_weights: bool = False,
        flush_subnormals: bool = True,
        foreach: bool | None = None,
        fused: bool | None = None,
    ) -> None:
        checked = _check_hyperparameters(lr=lr, gamma=gamma, baseline=baseline, allow_nonfinite=allow_nonfinite,
                                         check_weights=check_weights, flush_subnormals=flush_subnormals,
                                         foreach=foreach, fused=fused)
        lr, gamma, baseline = checked["lr"], checked["gamma"], checked["baseline"]
        allow_nonfinite, check_weights = checked["allow_nonfinite"], checked["check_weights"]
        flush_subnormals, foreach, fused = checked["flush_subnormals"], checked["foreach"], checked["fused"]
        _check_params_iterable(params, "params")
        params = list(params)
        if len(params) == 0:
            raise ValueError("SGAOptimizer got an empty parameter list (params=[]): pass module.parameters()")
        for group in params:
            if isinstance(group, dict):
                group.update(_check_hyperparameters(**{k: v for k, v in group.items() if k in _HYPERPARAMETERS}))
        defaults = dict(lr=lr, gamma=gamma, baseline=baseline, allow_nonfinite=allow_nonfinite,
                        check_weights=check_weights, flush_subnormals=flush_subnormals, foreach=foreach, fused=fused)
        self._init_runtime()
        super().__init__(params, defaults)

    def _init_runtime(self) -> None:
        """What the optimizer keeps between steps that is not state: the groups' checked settings
        (cache keys) and the flags of refused steps (a pending error, see :meth:`check_nonfinite`)."""
        self._checked: dict[int, _Checked] = {}  # group index -> its last check
        self._ok: dict[tuple[str, torch.device], Tensor] = {}  # ("reward" | "weights", device) -> 0-d bool
        self._unread = 0  # steps whose flags were updated on the device and not read since
        self._scratch: dict[Any, Tensor] = {}  # (device, dtype) -> a flat buffer the directions are formed in

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        self._init_runtime()
        for group in self.param_groups:
            group.setdefault("baseline", 0.01)
            group.setdefault("allow_nonfinite", False)
            group.setdefault("check_weights", False)
            group.setdefault("flush_subnormals", True)
            group.setdefault("foreach", None)
            group.setdefault("fused", None)

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        if isinstance(param_group, dict):
            param_group.update(_check_hyperparameters(**{k: v for k, v in param_group.items() if k in _HYPERPARAMETERS}))
        params = param_group.get("params") if isinstance(param_group, dict) else None
        if params is not None:
            if not isinstance(params, Tensor):
                _check_params_iterable(params, f"the params of group {len(self.param_groups)}")
            param_group["params"] = params = [params] if isinstance(params, Tensor) else list(params)  # read once
            _check_unique(self.param_groups, params)
            gi = len(self.param_groups)
            for pi, p in enumerate(params):
                tensor = p[1] if isinstance(p, tuple) and len(p) == 2 else p  # (name, tensor) pairs
                if isinstance(tensor, Tensor) and not tensor.is_floating_point():
                    raise TypeError(f"Invalid params: parameter {pi} of group {gi} has dtype {tensor.dtype} (expected "
                                    "a floating-point tensor: SGA moves the weights by fractional steps)")
            for arg in ("lr", "gamma", "baseline"):
                value = param_group.get(arg, self.defaults.get(arg))
                for pi, p in enumerate(params):
                    tensor = p[1] if isinstance(p, tuple) and len(p) == 2 else p
                    if isinstance(tensor, Tensor):
                        check_agent_dim(arg, value, tensor, f"parameter {pi} of group {gi}")
            merged = {k: param_group.get(k, self.defaults.get(k)) for k in _HYPERPARAMETERS}
            if merged["fused"] is True:
                _check_hyperparameters(fused=True, foreach=merged["foreach"])
                tensors = [p[1] if isinstance(p, tuple) and len(p) == 2 else p for p in params]
                why = _fused.refusal([t for t in tensors if isinstance(t, Tensor)], lr=merged["lr"],
                                     gamma=merged["gamma"], baseline=merged["baseline"],
                                     check_weights=merged["check_weights"], name=f"group {gi}")
                if why is not None:
                    raise _fused_refused(why)
        super().add_param_group(param_group)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Load :meth:`state_dict`'s output; a state of another optimizer (Adam's ``exp_avg``, ...),
        groups without SGA's hyperparameters or traces of the wrong shape raise ``ValueError`` here,
        before anything changes, not at the next step. The loaded settings are checked again at the
        next step's cache check; verdicts of refused steps not yet read are dropped with the old
        state (read them first with :meth:`check_nonfinite`)."""
        _check_sga_state(state_dict, self.param_groups)
        super().load_state_dict(state_dict)
        for group in self.param_groups:  # tensor hyperparameters: float64 copies on the parameters' device
            device = group["params"][0].device if group["params"] else None
            for arg in ("lr", "gamma", "baseline"):
                if isinstance(group.get(arg), Tensor):
                    group[arg] = group[arg].to(device=device, dtype=torch.float64, copy=True)
        self._checked.clear()

    def state_dict(self) -> dict[str, Any]:
        """The optimizer's state (:meth:`torch.optim.Optimizer.state_dict`), after
        :meth:`check_nonfinite`: a state that followed a refused step is not saved silently."""
        self.check_nonfinite()
        return super().state_dict()

    def check_nonfinite(self) -> None:
        """Raise the error of a step refused since the last check, if there was one.

        The checks that need no host synchronization (a tensor reward, ``check_weights``) leave
        their verdict on the device; this reads it (one synchronization) and raises
        :class:`NonFiniteRewardError` or :class:`NonFiniteWeightsError`, then clears it, so the
        optimizer steps again. :meth:`step` calls it by itself (class docstring: "Refused steps");
        call it at your own sync points (after a ``torch.compile``-d loop, before logging).
        """
        self._unread = 0
        if not self._ok or torch.compiler.is_compiling():
            return
        failed = sorted({kind for (kind, _), ok in self._ok.items() if not bool(ok)})
        for ok in self._ok.values():
            ok.fill_(True)
        if "reward" in failed:
            raise NonFiniteRewardError(
                "Invalid reward value: a tensor reward held NaN or infinity; the step that received it and any "
                f"later steps until this check changed no weight (the weights are those before it); {_SKIP_HINT}")
        if "weights" in failed:
            raise NonFiniteWeightsError(
                "Invalid step: its update would have made a weight NaN or infinite (a NaN or infinite gradient, "
                "or a reward or lr too large); it and any later steps until this check changed no weight or "
                "trace (the weights are those before it): lower the learning rate or check the gradients")

    @_step_hooks
    def step(self, closure: Callable[[], Any] | None = None, *, reward: Reward | None = None) -> Any:
        """Fold the current gradients into the traces and take one ascent step.

        Args:
            closure: optional callable that re-evaluates the model (and typically calls
                ``backward``); its return value is returned.
            reward: the reward :math:`r_t` of the action whose eligibility is in ``p.grad``; a
                number, a 0-d tensor, or a ``[K]`` tensor for ``K`` stacked agents (keyword-only;
                NumPy scalars and arrays are taken as numbers and tensors).
        """
        if closure is not None and not callable(closure):
            raise TypeError(
                "SGAOptimizer.step() takes the reward as a keyword argument: write "
                f"opt.step(reward={closure!r}) instead of opt.step({closure!r}) "
                "(the first positional argument is the closure)"
            )
        if reward is None:
            raise TypeError("SGAOptimizer.step() needs the reward as a keyword argument: write opt.step(reward=r)")
        check_reward = not all(g["allow_nonfinite"] for g in self.param_groups)
        compiling = torch.compiler.is_compiling()
        if compiling and not isinstance(reward, Tensor):  # traced as a graph input: checked on the device
            reward = torch.as_tensor(reward, dtype=torch.float64)
        on_host = True  # the reward's values are on the host: checked at once (a number, a NumPy array)
        if type(reward) is float:  # the common case, checked inline
            if check_reward and not math.isfinite(reward):
                raise NonFiniteRewardError(f"Invalid reward value: {reward} is not finite; {_SKIP_HINT}")
        else:
            on_host = not isinstance(reward, Tensor)
            reward = _check_reward(reward, check_finite=check_reward, on_host=False)
        if not compiling and (self._unread >= _READ_EVERY or (self._unread and on_host)):
            self.check_nonfinite()  # earlier steps' verdicts: before this step changes anything
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        deferred = self._update(reward, check_reward and not on_host, compiling)
        if deferred and not compiling:
            self._unread += 1
            if on_host:  # a number or NumPy reward: the host synchronizes here anyway
                self.check_nonfinite()
        return loss

    def _flag(self, kind: str, device: torch.device) -> Tensor:
        ok = self._ok.get((kind, device))
        if ok is None:
            ok = self._ok[(kind, device)] = torch.ones((), dtype=torch.bool, device=device)
        return ok

    def _update(self, reward: Reward, check_reward: bool, compiling: bool) -> bool:
        """One step of every group; returns whether a device-side verdict was updated."""
        # Check and gather everything first, so that a bad call changes no state.
        plans = []
        state = self.state
        guard = any(group["check_weights"] for group in self.param_groups)
        for gi, group in enumerate(self.param_groups):
            foreach, constants, fused = self._check_group(gi, group, reward, compiling)
            if fused is not None and guard:  # the guard commits every group or none: all on the torch path
                if group["fused"]:
                    raise _fused_refused(f"group {gi} shares a step with a group that has check_weights=True (the "
                                         "divergence guard forms every group's new weights in copies, which the "
                                         "fused step does not)")
                fused = None
            if fused is not None and group["fused"] is None and fused.largest >= _fused.GRAIN \
                    and torch.get_num_threads() > _fused.MAX_THREADS:
                fused = None  # torch's path splits tensors this large over its many threads; the fused step runs on one
            params = group["params"]
            grads = [p.grad for p in params]
            for pi, g in enumerate(grads):
                if g is not None and g.is_sparse:
                    raise RuntimeError(f"SGAOptimizer does not support sparse gradients (parameter {pi} of group {gi})")
            states = [state[p] for p in params]
            if fused is not None:  # this step's tensors into its C arrays (or, where one does not fit, the torch path)
                why = fused.gather(params, grads, states)
                if why is not None:
                    if group["fused"]:
                        raise _fused_refused(f"in group {gi} {why}")
                    fused = None
            plans.append((group, params, grads, states, foreach, constants, fused))
        ok = None
        if check_reward:  # a tensor reward: its verdict stays on the device (no host sync)
            ok = self._flag("reward", reward.device)
            ok.logical_and_(_all_finite(reward))
        commits = []
        for group, params, grads, states, foreach, constants, fused in plans:
            traces = [s.get("trace") for s in states]
            if any(t is None for t in traces):
                for i, (p, s) in enumerate(zip(params, states)):
                    if traces[i] is None:
                        traces[i] = s["trace"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            running = isinstance(group["baseline"], str)  # "running"
            if fused is not None:  # (never with the guard: see above)
                _fused_step(fused, params, traces, reward=reward, gamma=group["gamma"], baseline=group["baseline"],
                            running_states=states if running else None,
                            ok=None if ok is None or group["allow_nonfinite"] else ok, constants=constants)
                continue
            if guard:  # the new weights, traces and means in copies; committed below if all are finite
                saved = [t.clone() for t in traces]
                means = [s["reward_mean"].clone() if running and "reward_mean" in s else None for s in states]
                targets = [p.clone() for p in params]
            else:
                targets = params
            _step_tensors(targets, grads, traces, reward=reward, lr=group["lr"], gamma=group["gamma"],
                          baseline=group["baseline"], running_states=states if running else None,
                          flush_subnormals=group["flush_subnormals"], foreach=foreach,
                          ok=None if ok is None or group["allow_nonfinite"] else ok,
                          scratch=None if compiling else self._scratch, constants=constants)
            if guard:
                commits.append((params, targets, traces, saved, states, means))
        if guard:
            self._commit(commits, ok)
        return ok is not None or guard

    def _commit(self, commits: list[Any], ok_reward: Tensor | None) -> None:
        """The divergence guard: write the new weights (and traces, means) only where every new
        weight of every group is finite; else leave all as they were, and note it on the device."""
        finite = [t.isfinite().all() for _, targets, *_ in commits for t in targets]
        device = commits[0][0][0].device
        ok = self._flag("weights", device)
        ok.logical_and_(torch.stack([f.to(device) for f in finite]).all())
        keep = ok if ok_reward is None else ok & ok_reward.to(device)
        for params, targets, traces, saved, states, means in commits:
            for p, new, trace, old in zip(params, targets, traces, saved):
                k = keep.to(p.device)
                p.copy_(torch.where(k, new, p))
                trace.copy_(torch.where(k, trace, old))
            for state, old_mean in zip(states, means):
                if old_mean is not None:
                    state["reward_mean"].copy_(torch.where(keep.to(old_mean.device), state["reward_mean"], old_mean))

    def _check_group(self, gi: int, group: dict[str, Any], reward: Reward,
                     compiling: bool) -> tuple[bool, Any, _fused.GroupPlan | None]:
        """Check group ``gi``'s settings when they changed since its last step (a scheduler, a
        write into ``param_groups``, a load), and the reward's fit to its parameters when the
        reward's shape changed; returns whether the group runs the multi-tensor path, its
        constant operands (:func:`_group_constants`) and its fused plan (``None``: the torch path).

        Eagerly, a step whose settings are the very objects of the last check (and whose tensor
        settings have the same version counters) skips building the key: numbers and strings do
        not change in place, and a new object of an equal value is found equal by the key."""
        params = group["params"]
        reward_key = (reward.shape, reward.device) if isinstance(reward, Tensor) else None
        cached = self._checked.get(gi)
        values = None if compiling else _SETTINGS(group)  # (itemgetter: not traced by dynamo)
        if (values is not None and cached is not None and cached.values is not None and cached.reward_key == reward_key
                and all(map(operator.is_, values, cached.values)) and len(params) == cached.n_params
                and (not params or params[0].device == cached.device)
                and all(v._version == version for v, version in cached.versions)):
            return cached.foreach, cached.constants, cached.fits
        key = [_setting_key(group[k], compiling) for k in _HYPERPARAMETERS]
        key.append(len(params))
        key.append(params[0].device if params else None)
        if cached is not None and cached.key == key and cached.reward_key == reward_key:
            self._checked[gi] = cached._replace(values=values, versions=_versions(values))
            return cached.foreach, cached.constants, cached.fits
        if cached is None or cached.key != key:
            if compiling:  # numbers only: tensors were checked entry by entry when they were set
                _check_hyperparameters(**{k: group[k] for k in _HYPERPARAMETERS if not isinstance(group[k], Tensor)})
            else:
                group.update(_check_hyperparameters(**{k: group[k] for k in _HYPERPARAMETERS}))
                key = [_setting_key(group[k], compiling) for k in _HYPERPARAMETERS] + key[len(_HYPERPARAMETERS):]
                values = _SETTINGS(group)  # the checked copies
            for pi, p in enumerate(params):
                _check_per_agent_fits(group, p, f"parameter {pi} of group {gi}")
        for pi, p in enumerate(params):
            _check_agent_dim(reward, p, f"parameter {pi} of group {gi}")
            mean = self.state[p].get("reward_mean") if isinstance(group["baseline"], str) else None
            shape = reward.shape if isinstance(reward, Tensor) else torch.Size()
            if mean is not None and mean.shape != shape:
                raise ValueError(
                    f"reward shape changed from {tuple(mean.shape)} to {tuple(shape)} for "
                    f"parameter {pi} of group {gi}: a running baseline needs the same "
                    "number of agents at every step"
                )
        foreach = group["foreach"]
        if foreach is None:
            foreach = _default_to_fused_or_foreach(params, differentiable=False, use_fused=False)[1]
        constants = None if compiling else _group_constants(group, params)
        # the plan of these settings (kept while only the reward's shape changes), then its fit to this reward
        plan = cached.plan if cached is not None and cached.key == key else self._fused_plan(gi, group, compiling)
        fits = plan if plan is None or _fused_takes(reward, gi, group["fused"]) else None
        self._checked[gi] = _Checked(key, reward_key, foreach, constants, fits, values, _versions(values), len(params),
                                     params[0].device if params else None, plan)
        return foreach, constants, fits

    def _fused_plan(self, gi: int, group: dict[str, Any], compiling: bool) -> _fused.GroupPlan | None:
        """Group ``gi``'s fused step where its settings and parameters allow it and it is asked for
        (``fused`` True, or None with ``foreach`` None), else None; ``fused=True`` where it does not
        apply raises, naming why."""
        if group["fused"] is False or (group["fused"] is None and group["foreach"] is not None):
            return None
        params = group["params"]
        if compiling:
            why = "the step runs under torch.compile"
        else:
            why = _fused.refusal(params, lr=group["lr"], gamma=group["gamma"], baseline=group["baseline"],
                                 check_weights=group["check_weights"], name=f"group {gi}")
        if why is None:
            return _fused.GroupPlan(params, params[0].dtype, gamma=group["gamma"], lr=group["lr"],
                                    flush=group["flush_subnormals"])
        if group["fused"]:
            raise _fused_refused(why)
        return None


    @torch.no_grad()
    def reset_traces(self, mask: Tensor | None = None) -> None:
        """Zero the eligibility traces: all of them, or those of the agents where ``mask`` is True.

        Args:
            mask: ``None`` to clear every trace, or a boolean tensor of shape ``[K]`` selecting the
                agents (the first dimension of every parameter) whose traces are cleared, e.g. the
                environments whose episode just ended (a NumPy bool array also does). The running
                baseline is kept.
        """
        if _is_numpy_array(mask) and mask.dtype.kind == "b":
            mask = torch.tensor(mask)  # a copy on the host; moved to each trace's device below
        zero_traces_([s["trace"] for s in self.state.values() if "trace" in s], mask)


def sga(
    params: Sequence[Tensor],
    grads: Sequence[Tensor | None],
    traces: Sequence[Tensor],
    *,
    reward: Reward,
    lr: PerAgent,
    gamma: PerAgent,
    baseline: PerAgent | str = 0.0,
    running_states: Sequence[dict[str, Any]] | None = None,
    flush_subnormals: bool = True,
    allow_nonfinite: bool = False,
    foreach: bool | None = None,
    reward_ok: Tensor | None = None,
) -> None:
    r"""Functional form of :class:`SGAOptimizer`: one in-place step on ``params`` and ``traces``.

    For each tensor, :math:`D \leftarrow g + \gamma D` (``g`` = 0 where the grad is ``None``) and
    :math:`W \leftarrow W + \mathrm{lr}(1-\gamma)(r - b) D`. ``reward`` may be a ``[K]`` tensor
    applied along the first dimension of every parameter, and so may ``lr``, ``gamma`` and a
    constant ``baseline`` (one value per agent; each entry is checked, every parameter must have
    ``K`` on its first dimension). ``traces`` must be tensors shaped like ``params`` (start from
    ``torch.zeros_like``).

    ``baseline="running"``: :math:`b` is the mean of the earlier rewards, kept in
    ``running_states``, one dict per parameter (``SGAOptimizer`` passes ``self.state[p]``; start
    from ``{}``), updated in place: ``"reward_mean"``, a tensor shaped like the reward in the
    parameter's dtype, and ``"reward_count"``, an ``int``.

    A reward that is not finite: a number (or a NumPy scalar or array, read as in
    :class:`SGAOptimizer`) raises :class:`NonFiniteRewardError` before anything changes. A tensor
    is checked on the host (one synchronization) and raises likewise, unless ``reward_ok`` is
    given: a 0-d bool tensor that the step ANDs with "the reward is finite", on the device; where
    it ends ``False``, the step leaves the weights and the running mean unchanged (the traces still
    fold in the gradients) and the caller reads the flag when it syncs. ``allow_nonfinite=True`` skips both (a non-finite reward then reaches the weights).
    Under :func:`torch.func.vmap` over a batched reward, pass ``allow_nonfinite=True`` (a host
    check cannot read a batched value).

    ``foreach``: torch's multi-tensor kernels (``None``: where torch's optimizers would use them,
    i.e. all tensors on CUDA and similar devices); the same bits as the per-tensor loop.
    """
    checked = _check_hyperparameters(lr=lr, gamma=gamma, baseline=baseline, allow_nonfinite=allow_nonfinite,
                                     flush_subnormals=flush_subnormals, foreach=foreach)
    lr, gamma, baseline = checked["lr"], checked["gamma"], checked["baseline"]
    allow_nonfinite, flush_subnormals, foreach = checked["allow_nonfinite"], checked["flush_subnormals"], checked["foreach"]
    if not (len(params) == len(grads) == len(traces)):
        raise ValueError(
            f"params, grads and traces must have equal lengths, got {len(params)}, {len(grads)}, {len(traces)}"
        )
    running = isinstance(baseline, str)
    if running and (running_states is None or len(running_states) != len(params)):
        got = "None" if running_states is None else f"{len(running_states)} dicts"
        raise ValueError(f"Invalid running_states: baseline='running' needs one dict per parameter "
                         f"({len(params)}), got {got}")
    if reward_ok is not None and (not isinstance(reward_ok, Tensor) or reward_ok.dtype != torch.bool
                                  or reward_ok.ndim != 0):
        got = f"a {reward_ok.dtype} tensor of shape {tuple(reward_ok.shape)}" if isinstance(reward_ok, Tensor) \
            else repr(reward_ok)
        raise TypeError(f"Invalid reward_ok: {got} (expected None or a 0-d bool tensor)")
    reward = _check_reward(reward, check_finite=not allow_nonfinite, on_host=reward_ok is None)
    hyper = {"lr": lr, "gamma": gamma, "baseline": baseline}
    for i, (p, trace) in enumerate(zip(params, traces)):
        _check_agent_dim(reward, p, f"params[{i}]")
        _check_per_agent_fits(hyper, p, f"params[{i}]")
        if trace.shape != p.shape:
            raise ValueError(f"traces[{i}] has shape {tuple(trace.shape)}, expected {tuple(p.shape)} like params[{i}]")
    if foreach is None:
        foreach = _default_to_fused_or_foreach(list(params), differentiable=False, use_fused=False)[1]
    ok = None
    if reward_ok is not None and not allow_nonfinite and isinstance(reward, Tensor):
        ok = reward_ok.logical_and_(_all_finite(reward).to(reward_ok.device))
    with torch.no_grad():
        _step_tensors(list(params), list(grads), list(traces), reward=reward, lr=lr, gamma=gamma, baseline=baseline,
                      running_states=running_states, flush_subnormals=flush_subnormals, foreach=foreach, ok=ok)


def _step_tensors(params: list[Tensor], grads: list[Tensor | None], traces: list[Tensor], *, reward: Reward,
                  lr: PerAgent, gamma: PerAgent, baseline: PerAgent | str,
                  running_states: Sequence[dict[str, Any]] | None, flush_subnormals: bool, foreach: bool,
                  ok: Tensor | None, scratch: dict[Any, Tensor] | None = None,
                  constants: dict[torch.dtype, Any] | None = None) -> None:
    """The checked step of :func:`sga` and :class:`SGAOptimizer`: the tensors of one group, in
    buckets of one device and dtype (one advantage each), per tensor or multi-tensor. ``ok`` (a
    0-d bool tensor, or ``None``): where ``False``, the advantage is 0 and the running means keep
    their value. ``scratch``: flat buffers by (device, dtype), grown here, that the per-tensor
    path forms each direction in (:func:`torchsga.optim._core.ascend_along_`); ``constants``:
    ``gamma`` as an operand per dtype (:func:`_group_constants`)."""
    if running_states is None and len({p.dtype for p in params}) == 1 and len({p.device for p in params}) == 1:
        buckets = [(params, grads, traces, 0)]  # the common case: one device, one dtype
    else:
        groups: dict[Any, tuple[list[Tensor], list[Tensor | None], list[Tensor], Any]] = {}
        for i, (p, grad, trace) in enumerate(zip(params, grads, traces)):
            key = i if running_states is not None else (p.device, p.dtype)  # a running mean per parameter
            bucket = groups.setdefault(key, ([], [], [], i))
            bucket[0].append(p), bucket[1].append(grad), bucket[2].append(trace)
        buckets = list(groups.values())
    for ps, gs, ts, i in buckets:  # i: the index of the bucket's first tensor
        p = ps[0]
        ops = constants.get(p.dtype) if constants is not None else None
        factor = _direction_factor(p, reward, gamma=gamma, baseline=baseline,
                                   running_state=running_states[i] if running_states is not None else None,
                                   ok=ok, ops=ops)
        g = ops[0] if ops is not None and not foreach else gamma
        decay_and_fold_(ts, gs, gamma=g, flush_subnormals=flush_subnormals, foreach=foreach)
        buffer = None
        if scratch is not None and not foreach:
            n = max(t.numel() for t in ts)
            if n >= _SCRATCH_FROM:
                buffer = scratch.get((p.device, p.dtype))
                if buffer is None or buffer.numel() < n:
                    buffer = scratch[(p.device, p.dtype)] = torch.empty(n, dtype=p.dtype, device=p.device)
        ascend_along_(ps, ts, factor, lr, foreach=foreach, scratch=buffer)


class _Checked(NamedTuple):
    """A group's last check (:meth:`SGAOptimizer._check_group`): the key of its settings and of the
    reward's shape and device; what the step runs (foreach, the constant operands, the fused plan
    that fits this reward or None); the settings objects checked and their tensors' version counters
    (a step with the very same objects skips building the key); the parameter count and device; the
    fused plan of these settings, kept while only the reward changes."""

    key: list[Any]
    reward_key: Any
    foreach: bool
    constants: Any
    fits: _fused.GroupPlan | None
    values: tuple[Any, ...] | None
    versions: Any
    n_params: int
    device: torch.device | None
    plan: _fused.GroupPlan | None


def _fused_refused(why: str) -> ValueError:
    """The error of ``fused=True`` where the fused step cannot apply, ``why`` saying what does not fit."""
    return ValueError(f"Invalid fused value: True, but {why}; pass fused=None to take the fused step only where it "
                      "applies")


def _fused_takes(reward: Reward, gi: int, fused: bool | None) -> bool:
    """Whether the fused step takes ``reward`` (a number, or a 0-d CPU tensor); ``fused=True`` raises where not."""
    if not isinstance(reward, Tensor) or (reward.ndim == 0 and reward.device.type == "cpu"):
        return True
    if fused:
        raise _fused_refused(f"the reward is a {tuple(reward.shape)} tensor on {reward.device} (the fused step of "
                             f"group {gi} takes a number or a 0-d CPU tensor)")
    return False


def _versions(values: tuple[Any, ...] | None) -> tuple[tuple[Tensor, int], ...]:
    """The tensors among a group's settings, each with its version counter (none under torch.compile)."""
    return () if values is None else tuple((v, v._version) for v in values if isinstance(v, Tensor))


def _direction_factor(p: Tensor, reward: Reward, *, gamma: PerAgent, baseline: PerAgent | str,
                      running_state: dict[str, Any] | None, ok: Tensor | None, ops: Any) -> float | Tensor:
    r"""The direction factor :math:`(1-\gamma)(r-b)` of the tensors of one bucket (``p`` its first)
    in ``p``'s dtype, for both paths of the step: a number for a number reward and baseline, else a
    tensor (0-d or ``[K]``). ``running_state``: the bucket's running mean (one parameter's state),
    updated here; ``ok`` where ``False``: the factor is 0 and the running mean keeps its value;
    ``ops``: the group's operands for ``p``'s dtype (:func:`_group_constants`) or None."""
    if running_state is not None:
        r = torch.as_tensor(reward, dtype=p.dtype, device=p.device)
        if ok is not None:
            if "reward_mean" not in running_state:
                running_state["reward_mean"] = torch.zeros_like(r)
            r = torch.where(ok.to(p.device), r, running_state["reward_mean"])  # a refused reward: advantage 0
        adv: float | Tensor = running_advantage(running_state, r, p)
    else:
        # a tensor reward meets a number baseline made an operand once: the same bits, fewer conversions
        b = ops[1] if ops is not None and ops[1] is not None and isinstance(reward, Tensor) else baseline
        adv = advantage(reward, b, p)
    factor = direction_factor(adv, gamma, p.dtype, ops[2] if ops is not None else None)
    if ok is not None and isinstance(factor, Tensor):
        zero = _ZERO if factor.dtype == torch.float32 and factor.device.type == "cpu" else 0
        factor = torch.where(ok.to(p.device), factor, zero)
    return factor


def _fused_step(plan: _fused.GroupPlan, params: list[Tensor], traces: list[Tensor], *, reward: Reward,
                gamma: float, baseline: float | str, running_states: Sequence[dict[str, Any]] | None,
                ok: Tensor | None, constants: dict[torch.dtype, Any]) -> None:
    """The step of one group on the fused path (after ``plan.gather``): the direction factors as the
    torch path forms them (:func:`_direction_factor`, the same functions; a tensor factor read as a
    number), then one C call for every tensor of the group."""
    ops = constants[params[0].dtype]
    if running_states is None:
        factor = _direction_factor(params[0], reward, gamma=gamma, baseline=baseline, running_state=None, ok=ok,
                                   ops=ops)
        plan.run(factor.item() if isinstance(factor, Tensor) else factor, traces)
    else:  # one running mean, and so one factor, per parameter
        plan.run([_direction_factor(p, reward, gamma=gamma, baseline=baseline, running_state=state, ok=ok,
                                    ops=ops).item() for p, state in zip(params, running_states)], traces)


def _check_per_agent_fits(hyper: dict[str, Any], p: Tensor, name: str) -> None:
    """The ``[K]`` values among ``hyper``'s lr, gamma and baseline fit parameter ``p``: 1-d floating
    tensors, ``K`` on its first dimension, on its device (no entry is read: no device sync)."""
    for arg in ("lr", "gamma", "baseline"):
        value = hyper.get(arg)
        if isinstance(value, Tensor):
            if value.ndim != 1 or not value.is_floating_point():
                raise ValueError(f"Invalid {arg} value: a {value.dtype} tensor of shape {tuple(value.shape)} (expected "
                                 "a number or a 1-d floating tensor [K] with one value per agent)")
            check_agent_dim(arg, value, p, name)


_HYPERPARAMETERS = ("lr", "gamma", "baseline", "allow_nonfinite", "check_weights", "flush_subnormals", "foreach",
                    "fused")
_SETTINGS = operator.itemgetter(*_HYPERPARAMETERS)  # a group's settings as one tuple

_ZERO = torch.zeros((), dtype=torch.float32)  # the factor of a refused step (a CPU scalar operand)

#: steps after which the device-side verdicts of refused steps are read (amortized: one sync in so many steps)
_READ_EVERY = 64
_STATE_KEYS = frozenset({"trace", "reward_mean", "reward_count"})


def _check_unique(groups: list[dict[str, Any]], params: list[Any]) -> None:
    """Refuse a parameter given twice (in this new group, or in an earlier one): SGA would fold its
    eligibility into its trace and step it once per appearance."""
    gi = len(groups)
    seen = {id(p): (g, i) for g, group in enumerate(groups) for i, p in enumerate(group["params"])}
    for i, p in enumerate(params):
        tensor = p[1] if isinstance(p, tuple) and len(p) == 2 else p  # (name, tensor) pairs
        if id(tensor) in seen:
            g, j = seen[id(tensor)]
            raise ValueError(f"Invalid params: parameter {i} of group {gi} is the same tensor as parameter {j} of "
                             f"group {g} (each parameter may appear once, or SGA steps it once per appearance)")
        seen[id(tensor)] = (gi, i)


def _check_sga_state(state_dict: Any, groups: list[dict[str, Any]]) -> None:
    def check_group(gi: int, group: dict[str, Any], mine: dict[str, Any]) -> None:
        _check_hyperparameters(**{k: v for k, v in group.items() if k in _HYPERPARAMETERS})
        for arg in ("lr", "gamma", "baseline"):  # [K] settings: K agents on every parameter's first dimension
            value = group.get(arg)
            for pi, p in enumerate(mine["params"] if isinstance(value, Tensor) else ()):
                check_agent_dim(arg, value.to(p.device), p, f"parameter {pi} of group {gi}")

    shapes = check_saved_groups(state_dict, groups, owner="SGAOptimizer", article="an", required=("lr", "gamma"),
                                check_group=check_group, state_keys=_STATE_KEYS, state_owner="SGA")
    for pid, state in state_dict["state"].items():
        trace = state.get("trace")
        if trace is not None and (not isinstance(trace, Tensor) or tuple(trace.shape) != shapes.get(pid, trace.shape)):
            got = tuple(trace.shape) if isinstance(trace, Tensor) else type(trace).__name__
            raise ValueError(f"Invalid state_dict: the trace of parameter {pid} has shape {got}, expected "
                             f"{shapes[pid]} like the parameter")


def _check_hyperparameters(**kwargs: Any) -> dict[str, Any]:
    """Check the hyperparameters given; return them, each ``[K]`` tensor as a checked float64 copy."""
    out = dict(kwargs)
    if "lr" in kwargs:
        out["lr"] = check_per_agent("lr", kwargs["lr"], lambda v: finite(v) & (v >= 0), "a finite number >= 0")
    if "gamma" in kwargs:
        out["gamma"] = check_per_agent("gamma", kwargs["gamma"], lambda v: (v >= 0) & (v < 1), "a number in [0, 1)")
    if "baseline" in kwargs:
        b = kwargs["baseline"]
        if isinstance(b, str):
            if b != "running":
                raise ValueError(f"Invalid baseline value: {b!r} (expected a finite number or 'running')")
        else:
            out["baseline"] = check_per_agent("baseline", b, lambda v: finite(v),
                                              "a finite number or 'running'")
    for flag in ("allow_nonfinite", "check_weights", "flush_subnormals"):
        if flag in kwargs:
            out[flag] = check_bool(kwargs[flag], flag)
    for flag in ("foreach", "fused"):
        if kwargs.get(flag) is not None:
            try:
                out[flag] = check_bool(kwargs[flag], flag)
            except TypeError:
                raise InvalidTypeError(f"Invalid {flag} value: {kwargs[flag]!r} (expected None, True or False)") from None
    if out.get("fused") is True and out.get("foreach") is True:
        raise ValueError("Invalid fused value: True with foreach=True (fused and foreach cannot both be True: "
                         "choose one path)")
    return out


def _all_finite(x: Tensor) -> Tensor:
    """Whether every entry of ``x`` is finite, as a 0-d bool tensor on its device (no host sync):
    ``x - x`` is 0 exactly where ``x`` is finite (inf - inf and NaN - NaN are NaN); two ops where
    ``torch.isfinite`` takes several."""
    ok = torch.eq(torch.sub(x, x), _ZERO if x.device.type == "cpu" else 0)  # a CPU scalar operand: no conversion
    return ok if ok.ndim == 0 else ok.all()


def _group_constants(group: dict[str, Any], params: list[Tensor]) -> dict[torch.dtype, tuple[Any, Any, Any]]:
    """The group's number settings as operands for each parameter dtype (:func:`torchsga.optim._core.operand`):
    ``gamma``, the ``baseline`` and ``1 - gamma``, made once per change of the settings rather than
    at every step. ``None`` where a setting is a tensor or ``"running"``, and the baseline and
    ``1 - gamma`` only for float32 and float64 (whose compute dtype is their own)."""
    gamma, baseline = group["gamma"], group["baseline"]
    out = {}
    for p in params:
        if p.dtype not in out:
            own = p.dtype in (torch.float32, torch.float64) and not isinstance(gamma, Tensor)
            out[p.dtype] = (operand(gamma, p),
                            operand(baseline, p) if own and not isinstance(baseline, (Tensor, str)) else None,
                            operand(1.0 - gamma, p) if own else None)
    return out


def _setting_key(value: Any, compiling: bool) -> Any:
    """What identifies a setting for the cache of checked groups: a number by type and value, a
    tensor by identity and (eagerly) its version counter, so an in-place write is checked again."""
    if isinstance(value, Tensor):
        return (id(value),) if compiling else (id(value), value._version)
    return (type(value), value)


def _check_params_iterable(params: Any, name: str) -> None:
    """Refuse what torch would refuse with a less helpful message, or take in no fixed order."""
    if isinstance(params, Tensor):
        raise TypeError(
            f"{name} argument given to SGAOptimizer should be an iterable of Tensors or dicts, "
            f"but got a {torch.typename(params)}: pass [tensor] or module.parameters()"
        )
    if isinstance(params, (set, frozenset)):
        raise TypeError(f"Invalid {name}: a {type(params).__name__} has no order, so the parameters would meet their "
                        "state in a different order from run to run; pass a list or module.parameters()")
    if isinstance(params, (str, bytes, Mapping)) or not isinstance(params, Iterable):
        raise TypeError(f"Invalid {name}: a {type(params).__name__} (expected an iterable of tensors or of dicts, "
                        "e.g. module.parameters())")


def _check_reward(reward: Any, *, check_finite: bool, on_host: bool = True, hint: str = _SKIP_HINT) -> Reward:
    """The reward as a float or a floating 0-d / ``[K]`` tensor (NumPy scalars as numbers, NumPy
    arrays as tensors: a CPU copy, in the array's dtype). A number is checked for finiteness here,
    on the host; a tensor too if ``on_host`` (a synchronization), else its check is the caller's, on
    the device. A NumPy array is checked here whatever ``on_host`` says: its values are on the host
    already, so the check synchronizes nothing, and a non-finite one is refused at once, as a number is."""
    what = "tensor"
    if _is_numpy_array(reward):
        what, on_host = f"NumPy {reward.dtype} array", True
        try:
            if not reward.dtype.isnative:  # big-endian data, which torch does not read
                reward = reward.astype(reward.dtype.newbyteorder("="))
            reward = torch.tensor(reward)  # a copy: a vector env may reuse its reward buffer
        except (TypeError, ValueError, RuntimeError) as e:
            raise TypeError(f"Invalid reward: a NumPy array of dtype {getattr(reward, 'dtype', '?')} that torch "
                            f"cannot read ({e}); expected numbers") from None
    if isinstance(reward, Tensor):
        if reward.layout != torch.strided:
            raise TypeError(f"Invalid reward layout {reward.layout}: expected a dense tensor (call .to_dense())")
        if reward.device.type == "meta":
            raise ValueError("Invalid reward: a tensor on the meta device holds no values; pass the reward itself "
                             "(a number or a tensor on the parameters' device)")
        if reward.ndim > 1:
            raise ValueError(
                f"Invalid reward shape {tuple(reward.shape)} (a {what}): expected a number, a 0-d tensor, "
                "or a 1-d tensor [K] with one reward per agent"
            )
        if reward.dtype == torch.bool or reward.is_complex():
            raise TypeError(f"Invalid reward dtype {reward.dtype} (a {what}): expected a real floating or "
                            "integer tensor")
        if not reward.is_floating_point():
            reward = reward.to(torch.get_default_dtype())
        if check_finite and on_host and not bool(torch.isfinite(reward).all()):
            raise NonFiniteRewardError(f"Invalid reward value: {reward} is not finite; {hint}")
        return reward
    if not is_real(reward):
        raise TypeError(
            f"Invalid reward type {type(reward).__name__} ({reward!r}): expected a Python number, "
            "a 0-d tensor, or a [K] tensor (convert arrays with torch.as_tensor)"
        )
    try:
        value = float(reward)
    except OverflowError:
        if check_finite:
            raise NonFiniteRewardError(f"Invalid reward value: an integer of {len(str(abs(int(reward))))} digits "
                                       f"is too large for a float (it would be infinite); {hint}") from None
        value = math.copysign(math.inf, reward)
    if check_finite and not math.isfinite(value):
        raise NonFiniteRewardError(f"Invalid reward value: {value} is not finite; {hint}")
    return value


def _is_numpy_array(x: Any) -> bool:
    """Whether ``x`` is a NumPy array or a NumPy scalar that is not a real number (``numpy.bool_``,
    a complex or a string scalar): what :func:`_check_reward` reads as a tensor. NumPy is not
    imported: a value of its types means the caller has it."""
    return type(x).__module__ == "numpy" and not is_real(x) and hasattr(x, "__array__")


def _check_agent_dim(reward: Reward, p: Tensor, name: str) -> None:
    if isinstance(reward, Tensor) and reward.ndim == 1:
        if p.ndim == 0 or p.shape[0] != reward.shape[0]:
            raise ValueError(
                f"Invalid reward shape {tuple(reward.shape)}: a [K] reward needs K agents on the "
                f"first dimension of every parameter, but {name} has shape {tuple(p.shape)}"
            )
