r"""The fused CPU step of :class:`~torchsga.SGAOptimizer` (``fused=``): one pass per element, one C
call per parameter group, the bits of the per-tensor torch path.

The torch path makes five passes over each tensor (decay ``mul_``, subnormal flush, fold ``add_``,
direction ``mul``, ascent ``add_(alpha=lr)``, :mod:`torchsga.optim._core`); the library built from
_sga_step.c (:mod:`torchsga.optim._step_build`) makes one, per element

.. code-block:: text

    t = t * g;  if flush and |t| <= tiny: t = +0 (NaN passes);  t = t + e;  p = fma(t * f, lr, p)

with ``g``, ``f`` and ``lr`` rounded to the tensor's dtype as torch rounds a number there. Each
operation is exact per element in both (IEEE arithmetic in the tensor's dtype, and torch's CPU
``add_(alpha=)``, one fused multiply-add, :func:`torchsga._per_agent.add_scaled_`), so the two
give the same bits. That holds where torch's own kernels round so: before the fused step is used
for a dtype, :func:`unavailable` runs both on a probe of values (subnormal traces, signed zeros, a
missing gradient, lengths that are not a multiple of the vector width, and entries where an FMA and
a multiply-then-add round apart) and takes the fused step only where every bit agrees.

Where the fused step applies (:func:`refusal` says why not): a CPU, float32 or float64, number
``lr`` and ``gamma``, a number or running baseline, a number or 0-d reward, dense contiguous
tensors, not under ``torch.compile`` or functorch, ``check_weights`` off, the library loaded and
the CPU with AVX2 and FMA.
"""

from __future__ import annotations

import ctypes
import math
from functools import lru_cache
from typing import Any

import torch
from torch import Tensor

import torchsga.optim._step_build as _step_build
from torchsga.optim._core import ascend_along_, decay_and_fold_, operand

__all__ = ["unavailable", "refusal", "GroupPlan"]

#: dtype -> (its C type, the library's function)
_TYPES = {torch.float32: (ctypes.c_float, "torchsga_sga_step_f32"), torch.float64: (ctypes.c_double, "torchsga_sga_step_f64")}
_F32_MAX = torch.finfo(torch.float32).max
_STRIDED = torch.strided


@lru_cache(maxsize=1)
def _library() -> tuple[dict[torch.dtype, Any] | None, str]:
    """The library's step functions by dtype, with their argument types, or ``(None, why not)``."""
    lib = _step_build.load()
    if lib is None:
        return None, f"its C library is not available ({_step_build.load_error})"
    lib.torchsga_sga_step_supported.restype = ctypes.c_int
    lib.torchsga_sga_step_supported.argtypes = []
    if not lib.torchsga_sga_step_supported():
        return None, ("this CPU lacks AVX2 and FMA, which the fused step needs (torch's own kernels do not round "
                      "p + lr * d as one fused multiply-add there either)")
    fns = {}
    for dtype, (ctype, name) in _TYPES.items():
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int
        pointers = ctypes.POINTER(ctypes.c_void_p)
        fn.argtypes = [ctypes.c_int64, pointers, pointers, pointers, ctypes.POINTER(ctypes.c_int64), ctype,
                       ctypes.POINTER(ctype), ctypes.c_int64, ctype] + ([ctypes.c_int] if dtype == torch.float32 else [])
        fns[dtype] = fn
    return fns, ""


@lru_cache(maxsize=None)
def unavailable(dtype: torch.dtype) -> str | None:
    """Why the fused step cannot run on this machine for ``dtype`` (None: it can): no library, a CPU
    without FMA, or a probe on which it and the torch path differ in a bit."""
    if dtype not in _TYPES:
        return f"its dtype is {dtype} (the fused step takes float32 and float64)"
    fns, why = _library()
    if fns is None:
        return why
    return _probe(dtype)


def probe_tensors(dtype: torch.dtype) -> tuple[list[Tensor], list[Tensor], list[Tensor | None]]:
    """The probe of :func:`unavailable`: parameters, traces and eligibilities (one ``None``) of lengths
    1, 7, 33 and 67, with traces that decay into the subnormal range, signed zeros, and values whose
    ``p + lr * d`` rounds differently as one FMA and as a multiply then an add."""
    gen = torch.Generator().manual_seed(2024)
    tiny = torch.finfo(dtype).tiny
    params, traces, eligibilities = [], [], []
    for i, n in enumerate((1, 7, 33, 67)):
        params.append(torch.randn(n, generator=gen, dtype=torch.float64).to(dtype))
        t = torch.randn(n, generator=gen, dtype=torch.float64).to(dtype)
        if n > 7:
            t[:4] = torch.tensor([tiny, -tiny, 0.5 * tiny, -0.0], dtype=dtype)  # subnormal after the decay; -0
            t[4:6] = _decays_to_tiny(dtype) * torch.tensor([1.0, -1.0], dtype=dtype)  # exactly +-tiny after it
        traces.append(t)
        e = torch.randn(n, generator=gen, dtype=torch.float64).to(dtype)
        if n > 7:
            e[3:5] = -0.0
        eligibilities.append(None if i == 1 else e)
    return params, traces, eligibilities


#: the probe's settings: gamma, the direction factor and lr
PROBE = (0.9, 0.3, 0.37)


def _decays_to_tiny(dtype: torch.dtype) -> Tensor:
    """A value whose product with the probe's gamma is the dtype's smallest normal number (the flush's
    boundary, which it flushes), found among the neighbours of tiny / gamma."""
    g = torch.scalar_tensor(PROBE[0], dtype=dtype)
    tiny = torch.scalar_tensor(torch.finfo(dtype).tiny, dtype=dtype)
    x = tiny / g
    for _ in range(4):
        if torch.equal(x * g, tiny):
            return x
        x = torch.nextafter(x, tiny if x * g > tiny else 2 * x)
    return tiny / g  # none: a value close to the boundary


def _probe(dtype: torch.dtype) -> str | None:
    params, traces, eligibilities = probe_tensors(dtype)
    gamma, factor, lr = PROBE
    want_p, want_t = [p.clone() for p in params], [t.clone() for t in traces]
    decay_and_fold_(want_t, eligibilities, gamma=operand(gamma, want_t[0]), flush_subnormals=True)
    ascend_along_(want_p, want_t, factor, lr)
    plan = GroupPlan(params, dtype, gamma=gamma, lr=lr, flush=True)
    assert plan.gather(params, eligibilities, [{"trace": t} for t in traces]) is None
    plan.run(factor, traces)
    for got, want in zip(params + traces, want_p + want_t):
        if not torch.equal(_bits(got), _bits(want)):
            return ("on this machine the fused step and torch's CPU kernels differ in a bit on a probe (is torch's "
                    "add_(alpha=lr) not one fused multiply-add here?)")
    return None


def _bits(x: Tensor) -> Tensor:
    return x.view(torch.int32 if x.dtype == torch.float32 else torch.int64)


def refusal(params: list[Tensor], *, lr: Any, gamma: Any, baseline: Any, check_weights: bool,
            name: str) -> str | None:
    """Why the fused step cannot take the parameters ``params`` of a group (called ``name``) with these
    settings, from what is known before a step; None where it can. A number ``lr`` beyond float32's
    range on float32 parameters is refused (torch's ``add_`` refuses it too)."""
    if check_weights:
        return "check_weights=True (the fused step does not form the new weights in copies)"
    for arg, value in (("lr", lr), ("gamma", gamma), ("baseline", baseline)):
        if isinstance(value, Tensor):
            return f"{arg} is a [{value.shape[0]}] tensor (the fused step takes numbers)"
    if not params:
        return f"{name} has no parameters"
    dtype = params[0].dtype
    for pi, p in enumerate(params):
        if p.device.type != "cpu":
            return f"parameter {pi} of {name} is on {p.device} (the fused step runs on the CPU)"
        if p.dtype not in _TYPES:
            return f"parameter {pi} of {name} has dtype {p.dtype} (the fused step takes float32 and float64)"
        if p.dtype != dtype:
            return (f"the parameters of {name} have dtypes {dtype} and {p.dtype} (the fused step takes one dtype per "
                    "group: put them in groups of their own)")
        if p.layout != torch.strided or not p.is_contiguous():
            return f"parameter {pi} of {name} is not contiguous (the fused step needs dense contiguous tensors)"
        if torch._C._functorch.is_functorch_wrapped_tensor(p):
            return f"parameter {pi} of {name} is a functorch tensor"
    if dtype == torch.float32 and lr > _F32_MAX:
        return f"lr = {lr} does not fit in float32"
    return unavailable(dtype)


#: torch's grain size of elementwise CPU kernels: tensors this large are split over its threads
GRAIN = 32_768
#: with more intra-op threads than this, ``fused=None`` leaves groups holding a tensor of GRAIN or more
#: entries to the torch path, whose five passes torch splits over its threads while the fused step's
#: one pass runs on one. Measured at 1 and 2 threads (1,062,916 parameters, wall time: fused 284 and
#: 280 us, the torch path 978 and 606 us); the crossover above 2 is estimated from the passes, not measured.
MAX_THREADS = 4


def _bump_versions(tensors: list[Tensor]) -> None:
    """Increment the autograd version counter of each tensor (torch < 2.5 takes one tensor a call)."""
    try:
        torch.autograd.graph.increment_version(tensors)
    except TypeError:
        for t in tensors:
            torch.autograd.graph.increment_version(t)


class GroupPlan:
    """The fused step of one parameter group: C arrays of its tensors' pointers and sizes, made when
    the group's settings are checked and refilled at each step (:meth:`gather`, then :meth:`run`)."""

    __slots__ = ("n", "dtype", "fn", "ctype", "params", "traces", "eligibilities", "sizes", "factors", "gamma", "lr",
                 "flush", "known", "parameters", "largest")

    def __init__(self, params: list[Tensor], dtype: torch.dtype, *, gamma: float, lr: float, flush: bool) -> None:
        fns, why = _library()
        if fns is None:
            raise RuntimeError(why)
        n = self.n = len(params)
        self.dtype = dtype
        self.fn = fns[dtype]
        self.ctype = ctype = _TYPES[dtype][0]
        self.params = (ctypes.c_void_p * n)()
        self.traces = (ctypes.c_void_p * n)()
        self.eligibilities = (ctypes.c_void_p * n)()
        self.sizes = (ctypes.c_int64 * n)(*(p.numel() for p in params))
        self.largest = max(self.sizes, default=0)
        self.factors = (ctype * n)()
        # numbers as torch reads them for the tensor's dtype (C's conversion, round to nearest)
        self.gamma, self.lr = ctype(gamma), ctype(lr)
        self.flush = (int(flush),) if dtype == torch.float32 else ()  # float64 traces are never flushed
        self.known: list[Tensor | None] = [None] * n  # the trace objects whose pointers are in self.traces
        self.parameters: list[Tensor] = []  # this step's parameters and traces (their version counters)

    def gather(self, params: list[Tensor], grads: list[Tensor | None], states: list[dict[str, Any]]) -> str | None:
        """Take this step's tensors: their pointers into the arrays; the reason where one no longer fits
        (a parameter or trace replaced by one of another size, dtype, device or layout, a gradient
        that is not a dense contiguous CPU tensor of its parameter's size and dtype). A trace not
        yet created is left to :meth:`run`."""
        dtype, sizes, ptrs, elig, known = self.dtype, self.sizes, self.params, self.eligibilities, self.known
        for i, p in enumerate(params):
            n = sizes[i]
            if p.dtype is not dtype or not p.is_cpu or p.numel() != n or not p.is_contiguous():
                return f"parameter {i} changed dtype, size, device or layout since the group was checked"
            ptrs[i] = p.data_ptr()
            g = grads[i]
            if g is None:
                elig[i] = None
            elif g.layout is _STRIDED and g.dtype is dtype and g.is_cpu and g.numel() == n and g.is_contiguous():
                elig[i] = g.data_ptr()
            else:
                return f"the grad of parameter {i} is not a dense contiguous {dtype} CPU tensor of its size"
            t = states[i].get("trace")
            if t is not None:  # read every step: a trace's storage can change under the same object (t.data = ...)
                if (t.layout is not _STRIDED or t.dtype is not dtype or not t.is_cpu or t.numel() != n
                        or not t.is_contiguous()):
                    return f"the trace of parameter {i} is not a dense contiguous {dtype} CPU tensor of its size"
                known[i], self.traces[i] = t, t.data_ptr()
        self.parameters = params
        return None

    def run(self, factor: float | list[float], traces: list[Tensor]) -> None:
        """The step, on the tensors of the last :meth:`gather`: ``factor`` the direction factor
        :math:`(1-\\gamma)(r-b)` (a number, read as torch reads it for the dtype), or one per tensor
        (a running baseline); ``traces``: this step's traces (one created since the gather is taken here)."""
        for i, t in enumerate(traces):
            if t is not self.known[i]:
                self.known[i], self.traces[i] = t, t.data_ptr()
        if isinstance(factor, list):
            self.factors[:] = factor
            stride = 1
        else:
            self.factors[0] = factor
            stride = 0
        rc = self.fn(self.n, self.params, self.traces, self.eligibilities, self.sizes, self.gamma, self.factors,
                     stride, self.lr, *self.flush)
        if rc != 0:
            raise RuntimeError(f"the fused SGA step failed (code {rc}): the CPU lacks AVX2 or FMA")
        _bump_versions(self.parameters + self.known)  # as an in-place op would
