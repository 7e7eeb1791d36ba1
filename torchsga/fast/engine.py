"""The fused fast path: crawler + the paper's SGA agent (and Q-learning, JSJ, actor-critic), stepped by a
compiled C kernel.

:class:`FusedSGACrawler` advances an :class:`~torchsga.learners.SGALearner` (a
:class:`~torchsga.policies.BernoulliPolicy` with two outputs and an
:class:`~torchsga.SGAOptimizer`) on an :class:`torchsga.envs.Crawler` many steps per call, in place on the
very tensors the general path uses (policy weights, optimizer traces and running baseline, env
state), so checkpoints, metrics and TensorBoard work unchanged. It computes what the general
path computes (tested on identical draws), but draws its random numbers from per-trial
xoshiro256++ streams seeded from the learner's per-trial streams (trial k's from ``(seed, first
index + k)`` alone, :meth:`~torchsga._primitives.TrialStreams.row_seeds`), so its runs are reproducible and
resumable for a seed without being bit-identical to the general path's.

The learners' hyperparameters reach the kernels per trial: each a number or a ``[K]`` tensor on the
Python side (``SGAOptimizer``'s lr, gamma and constant baseline; Q-learning's alpha, gamma and
``BoltzmannSchedule`` numerator; JSJ's gamma_t and increment; actor-critic's two step sizes, gamma
and two lambdas), always a ``[K]`` float64 array
(``Common.hp_*``) on the C side, so a sweep of settings runs as one batch.

The kernel's argument structs (``Params``, ``Common``) are generated here in ctypes from the layout
the compiled kernel exports (:func:`kernel_structs`: each field's name, offset, size and kind), and
filled from values that must name their fields one for one (:func:`fill_struct`); a difference is a
:class:`StructLayoutError` (a :class:`NotApplicable`: the runner then takes the general path and
says why), never a call with a wrong layout.
"""

from __future__ import annotations

import ctypes
import math
import time
from typing import Any

import numpy as np
import torch
from torch import Tensor

import torchsga.fast._build as _build
from torchsga.envs import Crawler
from torchsga.envs.history import HistoryWindow
from torchsga.learners import ACLearner, BoltzmannSchedule, JSJLearner, LinearQLearner, SGALearner, TabularQLearner
from torchsga.learners.registry import learner_spec, register_kernel, registered_learners
from torchsga.optim import SGAOptimizer, TDLambda
from torchsga.policies import AgentLinear, BernoulliPolicy

__all__ = ["FusedSGACrawler", "FusedQCrawler", "FusedJSJCrawler", "FusedACCrawler", "NotApplicable", "StructLayoutError", "fused_engine",
           "check_struct_layout", "check_rng_state", "kernel_struct", "kernel_structs", "fill_struct", "struct_layout"]


class NotApplicable(RuntimeError):
    """The fast path cannot run this combination (the reason says why); use the general path."""


_P = ctypes.c_void_p
_I = ctypes.c_int64


#: the per-trial hyperparameter arrays of ``Common`` ([K] float64 each), in the struct's order
HYPERPARAMETERS = ("lr", "gamma", "baseline", "q_alpha", "q_gamma", "temp_numerator", "gamma_t", "increment",
                   "critic_lr", "actor_lambda", "critic_lambda")


class StructLayoutError(NotApplicable):
    """A kernel struct as ctypes lays it out disagrees with the compiled kernel's export, or the
    engine's values do not name its fields one for one."""


#: ctypes types of the exported field kinds ('f' floating, 'i' integer, 'p' pointer) by size in bytes
_KINDS = {("f", 8): ctypes.c_double, ("f", 4): ctypes.c_float, ("i", 8): ctypes.c_int64, ("i", 4): ctypes.c_int32,
          ("p", ctypes.sizeof(ctypes.c_void_p)): ctypes.c_void_p}


def struct_layout(lib: Any, suffix: str, c_name: str) -> tuple[int, list[tuple[str, int, int, str]]]:
    """The layout of struct ``c_name`` (``"Params"``, ``"Common"``) that the kernel variant ``suffix``
    (``"_f32"``, ``"_f64"``) exports (``torchsga_struct_layout``): its size and, in declaration
    order, each field's name, offset, size and kind (``"f"``, ``"i"``, ``"p"``)."""
    where = f"struct {c_name} (sga_crawler.c, {suffix[1:]} kernel)"
    try:
        fn = getattr(lib, f"torchsga_struct_layout{suffix}")
    except AttributeError:
        raise StructLayoutError(f"{where}: the kernel library exports no torchsga_struct_layout{suffix}") from None
    fn.argtypes = [ctypes.c_char_p, ctypes.POINTER(_I), ctypes.POINTER(ctypes.c_char_p), ctypes.POINTER(_I),
                   ctypes.POINTER(_I), ctypes.POINTER(_I), _I]
    fn.restype = _I
    cap = 64
    size, names, offsets, sizes, kinds = _I(), (ctypes.c_char_p * cap)(), (_I * cap)(), (_I * cap)(), (_I * cap)()
    n = fn(c_name.encode(), ctypes.byref(size), names, offsets, sizes, kinds, cap)
    if n < 0:
        raise StructLayoutError(f"{where}: the kernel exports no layout of a struct {c_name} (it has Params, Common)")
    if n > cap:
        raise StructLayoutError(f"{where}: the kernel reports {n} fields (expected at most {cap})")
    return size.value, [(names[j].decode(), offsets[j], sizes[j], chr(kinds[j])) for j in range(n)]


def kernel_struct(lib: Any, suffix: str, c_name: str) -> type[ctypes.Structure]:
    """A ctypes struct generated from the kernel's export of ``c_name`` (:func:`struct_layout`):
    its fields, in order, with the ctypes type of each field's kind and size; checked to lay out as
    the C struct does (:func:`check_struct_layout`)."""
    _, fields = struct_layout(lib, suffix, c_name)
    where = f"struct {c_name} (sga_crawler.c, {suffix[1:]} kernel)"
    ctypes_fields = []
    for name, _offset, nbytes, kind in fields:
        if (kind, nbytes) not in _KINDS:
            raise StructLayoutError(f"{where}: field {name} is of kind {kind!r} with {nbytes} bytes, which has no "
                                    "ctypes type here")
        ctypes_fields.append((name, _KINDS[kind, nbytes]))
    cls = type(c_name, (ctypes.Structure,), {"_fields_": ctypes_fields, "__doc__": f"sga_crawler.c's {c_name}."})
    check_struct_layout(lib, suffix, c_name, cls)
    return cls


def fill_struct(cls: type[ctypes.Structure], values: dict[str, Any]) -> ctypes.Structure:
    """An instance of ``cls`` with every field set from ``values``, which must name its fields one
    for one: a field without a value, or a value for no field, is a :class:`StructLayoutError`
    (a struct changed on one side only), never a silent zero or a dropped setting."""
    names = [f[0] for f in cls._fields_]
    missing = [n for n in names if n not in values]
    extra = [n for n in values if n not in names]
    if missing or extra:
        parts = ([f"no value for {', '.join(missing)}"] if missing else []) + (
            [f"values for fields the C struct lacks: {', '.join(extra)}"] if extra else [])
        raise StructLayoutError(f"struct {cls.__name__} (sga_crawler.c) vs the engine's values: {'; '.join(parts)}")
    return cls(**values)


def check_struct_layout(lib: Any, suffix: str, c_name: str, mirror: type[ctypes.Structure]) -> None:
    """Compare the ctypes struct ``mirror`` with the layout of struct ``c_name`` that the kernel
    variant ``suffix`` (``"_f32"``, ``"_f64"``) exports: the same field names in the same order,
    each at the same offset with the same size, and the same total size. Raises
    :class:`StructLayoutError` naming the struct, the field and both offsets."""
    where = f"struct {c_name} (sga_crawler.c, {suffix[1:]} kernel) vs ctypes {mirror.__name__}"
    size, c_fields = struct_layout(lib, suffix, c_name)
    n = len(c_fields)
    ours = [f[0] for cls in reversed(mirror.__mro__) for f in cls.__dict__.get("_fields_", ())]
    for j, (name, offset, nbytes, _kind) in enumerate(c_fields):
        if name not in ours:
            raise StructLayoutError(f"{where}: field {name} (C offset {offset}) is missing from the ctypes struct")
        field = getattr(mirror, name)
        if field.offset != offset or field.size != nbytes:
            raise StructLayoutError(
                f"{where}: field {name} is at offset {offset} ({nbytes} bytes) in C but at offset "
                f"{field.offset} ({field.size} bytes) in ctypes")
        if ours[j] != name:
            raise StructLayoutError(f"{where}: field {j} is {name} in C but {ours[j]} in ctypes")
    if len(ours) != n:
        raise StructLayoutError(f"{where}: ctypes has fields the C struct lacks: {', '.join(ours[n:])}")
    if ctypes.sizeof(mirror) != size:
        raise StructLayoutError(f"{where}: sizeof is {size} in C but {ctypes.sizeof(mirror)} in ctypes")


_STRUCTS: dict[tuple[int, str], tuple[type[ctypes.Structure], type[ctypes.Structure]]] = {}  # (id(lib), suffix)


def kernel_structs(lib: Any, suffix: str) -> tuple[type[ctypes.Structure], type[ctypes.Structure]]:
    """``(Params, Common)`` generated from kernel variant ``suffix`` (:func:`kernel_struct`), once per
    loaded library (which ``_build.load`` keeps alive)."""
    key = (id(lib), suffix)
    if key not in _STRUCTS:
        _STRUCTS[key] = (kernel_struct(lib, suffix, "Params"), kernel_struct(lib, suffix, "Common"))
    return _STRUCTS[key]


_ARGTYPES = {  # (Params *, K, n, threads, the learner's arrays and counters, Common *)
    "sga": [_P, _I, _I, _I, _P, _P, _P, _I, _P],
    "q": [_P, _I, _I, _I, _P, _I, _P],
    "jsj": [_P, _I, _I, _I, _P, _P, _P, _P, _P, _P, _P, _P, _I, _P],
    "ac": [_P, _I, _I, _I, _P, _P, _P, _P, _P, _P],
}
#: each kernel's C name, before the build's suffix (_f32, _f64_avx2, ...)
_SYMBOLS = {"sga": "sga_simd_crawler_run", "q": "q_crawler_run", "jsj": "jsj_crawler_run", "ac": "ac_crawler_run"}
#: the kernels that return a status (0, or -1 where their lane buffers could not be allocated)
_RETURNS_STATUS = ("sga", "ac")


def _asin_bound(ratio: float) -> float:
    if ratio <= -1:
        return -math.inf
    if ratio >= 1:
        return math.inf
    return math.degrees(math.asin(ratio)) + 1e-6  # a margin against rounding at the boundary


def _contact_bounds(ep: Any) -> tuple[float, float]:
    """Angles (degrees) above which the tip cannot touch the ground, whatever the other angle is.

    ty = joint_y + upper_arm sin(theta1) + forearm sin(theta1 + theta2) > 0 when
    sin(theta1) > (forearm - joint_y) / upper_arm, or when
    sin(theta1 + theta2) > -(joint_y + upper_arm sin(theta1_min)) / forearm. Used only where sin is
    increasing over the angles' ranges ([-90, 90] for theta1; theta1 + theta2 below 90 + the bound).
    """
    if ep.theta1_min < -90 or ep.theta1_max > 90:
        return math.inf, math.inf
    b1 = _asin_bound((ep.forearm - ep.joint_y) / ep.upper_arm)
    b12 = _asin_bound(-(ep.joint_y + ep.upper_arm * math.sin(math.radians(ep.theta1_min))) / ep.forearm)
    if ep.theta1_max + ep.theta2_max > 180 - b12:
        b12 = math.inf
    return b1, b12


def _splitmix64(seeds: np.ndarray, n: int) -> np.ndarray:
    out = np.empty((seeds.shape[0], n), dtype=np.uint64)
    x = seeds.astype(np.uint64)
    with np.errstate(over="ignore"):
        for j in range(n):
            x = x + np.uint64(0x9E3779B97F4A7C15)
            z = x
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            out[:, j] = z ^ (z >> np.uint64(31))
    return out


SIMD_ISAS = ("generic", "avx2", "avx512")  # narrowest first; "generic": the compiler's default target


def _simd_isa(lib: Any, suffix: str, simd: bool | str) -> str:
    """Which build of a kernel to call: the widest this CPU runs and the library has
    (``simd=True``), the one named (one of :data:`SIMD_ISAS`), or the one-lane build
    (``simd=False``: ``"one"``). A named build the CPU or the library lacks is a ValueError."""
    if simd is False:
        return "one"
    isa_fn = getattr(lib, f"torchsga_simd_isa{suffix}")
    isa_fn.restype = _I
    runs = SIMD_ISAS[: int(isa_fn()) + 1]
    available = [isa for isa in runs if isa == "generic" or hasattr(lib, f"sga_simd_crawler_run{suffix}_{isa}")]
    if simd is True:
        return available[-1]
    if simd not in available:
        raise ValueError(f"Invalid simd value: {simd!r} (expected True, False or one of {', '.join(available)}: "
                         "the instruction sets this CPU runs and the kernel library was built for)")
    return simd


class _FusedCrawler:
    """What every fused kernel shares: the crawler's state, the per-trial random streams, the curve
    and logging accumulators. Subclasses add the learner's tensors (:meth:`_learner_args`)."""

    kind: str

    #: history windows (torchsga.envs.history.HistoryWindow of cells) this kernel runs
    supports_history = False

    def __init__(self, env: Any, learner: Any, *, threads: int | None = None, flush_subnormals: bool = True,
                 simd: bool | str = True) -> None:
        self.window = env if isinstance(env, HistoryWindow) else None
        self.hist = 1
        if self.window is not None:
            if not self.supports_history or self.window.include_action or env.params.cells_per_joint is None:
                raise NotApplicable("the fused kernels run history windows of cells (without actions) for SGA and ac only")
            if not 1 <= self.window.m <= 16:
                raise NotApplicable("the fused kernel runs history windows of at most 16 observations")
            self.hist = self.window.m
        base = env.env if self.window is not None else env
        if not isinstance(base, Crawler):
            raise NotApplicable("the fast path runs envs.Crawler only")
        if env.params.max_steps is not None:
            raise NotApplicable("the fast path runs the continuing crawler (max_steps=None)")
        if env.device.type != "cpu":
            raise NotApplicable("the fused C kernel runs on the CPU")
        if env.dtype not in (torch.float32, torch.float64):
            raise NotApplicable("the fast path runs float32 or float64")
        if env.num_envs != learner.n_trials:
            raise NotApplicable("env and learner disagree on the number of trials")
        self._check_learner(env, learner)
        lib = _build.load()
        if lib is None:
            raise NotApplicable(_build.load_error or "the fused kernel could not be built")
        suffix = "_f32" if env.dtype == torch.float32 else "_f64"
        self._Params, self._Common = kernel_structs(lib, suffix)
        #: the kernel's build: "one" (one lane), "generic" (the compiler's default target), "avx2", "avx512"
        self.isa = _simd_isa(lib, suffix, simd)
        self.simd = self.isa != "one"
        variant = suffix + ("" if self.isa == "generic" else f"_{self.isa}")
        self._fn = getattr(lib, f"{_SYMBOLS[self.kind]}{variant}")
        lanes = getattr(lib, f"torchsga_lanes{variant}")
        lanes.restype = _I
        #: trials per group of the kernel's build (the crawler runs them side by side in vector lanes)
        self.lanes = int(lanes())
        self._fn.argtypes = _ARGTYPES[self.kind]
        self._fn.restype = _I if self.kind in _RETURNS_STATUS else None
        self.env, self.learner = env, learner
        self.threads = threads
        self.flush_subnormals = flush_subnormals
        seeds = learner.streams.row_seeds()  # trial k's stream: fixed by (seed, its global index) alone
        self.rng = torch.from_numpy(_splitmix64(seeds.numpy().view(np.uint64), 4).view(np.int64)).contiguous()
        self._chunk = 1  # steps in the next call of the kernel (advance)
        self._params()  # both structs filled once here: a field named on one side only stops the engine now
        self._common(None, None, None, None, None, None, None, {})

    def _check_learner(self, env: Any, learner: Any) -> None:
        raise NotImplementedError

    def _learner_args(self, n: int) -> tuple[list[Any], list[Tensor]]:
        """The kernel arguments before the common ones, and the tensors among them."""
        raise NotImplementedError

    def _params(self) -> ctypes.Structure:
        """The kernel's ``Params``: the crawler's constants and the learner's (:meth:`_learner_params`)."""
        ep = self.env.params
        b1, b12 = _contact_bounds(ep)
        values = dict(
            joint_x=ep.joint_x, joint_y=ep.joint_y, upper_arm=ep.upper_arm, forearm=ep.forearm,
            lo1=ep.theta1_min, hi1=ep.theta1_max, lo2=ep.theta2_min, hi2=ep.theta2_max,
            motor_low=ep.motor_low, motor_high=ep.motor_high, noise_std=ep.noise_std,
            contact_theta1=b1, contact_theta12=b12, substeps=ep.substeps, k=ep.cells_per_joint or 0,
            obs_dim=self.env.obs_dim, flush_subnormals=int(self.flush_subnormals), hist=self.hist,
            running_baseline=0, temp_offset=0.0, n_actions=0)  # the learner's, where it has them:
        return fill_struct(self._Params, {**values, **self._learner_params()})

    def _common(self, st: Any, obs: Tensor | None, draws: Tensor | None, curve: Any, bins: Tensor | None,
                log_acc: Tensor | None, rewards: Tensor | None, hyper: dict[str, Tensor]) -> ctypes.Structure:
        """The kernel's ``Common``: pointers to the tensors (which the caller keeps alive for the call;
        ``None`` a null pointer), ``st`` the env's state."""
        ptr = lambda t: None if t is None else t.data_ptr()  # noqa: E731
        return fill_struct(self._Common, dict(
            theta=ptr(st and st.theta), body_x=ptr(st and st.body_x), env_steps=ptr(st and st.steps), obs=ptr(obs),
            rng=ptr(self.rng),
            draws=ptr(draws), curve_acc=ptr(None if curve is None else curve.accumulator),
            curve_count=0 if curve is None else curve.pending_count, bin_size=1 if curve is None else curve.bin_size,
            bins_out=ptr(bins), log_acc=ptr(log_acc), rewards=ptr(rewards),
            **{f"hp_{name}": ptr(hyper.get(name)) for name in HYPERPARAMETERS}))

    def _learner_params(self) -> dict[str, Any]:
        return {}

    def _hyperparameters(self) -> dict[str, Any]:
        """The learner's settings the kernel reads per trial, by :data:`HYPERPARAMETERS` name: each a
        number (for every trial) or a ``[K]`` tensor."""
        return {}

    def _hyperparameter_arrays(self) -> dict[str, Tensor]:
        """:meth:`_hyperparameters` as ``[K]`` contiguous float64 CPU tensors (numbers expanded)."""
        K = self.learner.n_trials
        out = {}
        for name, value in self._hyperparameters().items():
            if isinstance(value, Tensor):
                if value.shape != (K,):
                    raise ValueError(f"Invalid {name}: a tensor of shape {tuple(value.shape)} for {K} trials "
                                     f"(expected a number or a [{K}] tensor)")
                out[name] = value.detach().to(device="cpu", dtype=torch.float64).contiguous()
            else:
                out[name] = torch.full((K,), float(value), dtype=torch.float64)
        return out

    #: the longest one call of the C kernel should take (seconds): :meth:`advance` splits ``n`` steps
    #: into calls of about this length at the rate measured so far, so that the interpreter gets
    #: control back, and runs its signal handlers (SIGINT, SIGTERM), several times a second
    call_seconds = 0.2

    def advance(self, n: int, obs: Tensor, curve: Any, log_acc: Tensor, *, draws: Tensor | None = None,
                return_rewards: bool = False) -> Tensor | None:
        """Run ``n`` steps. ``obs`` (the current observation, updated in place), ``curve`` (a
        :class:`~torchsga.experiment.curve.BinnedCurve`) and ``log_acc`` receive what the general
        path would record. ``draws`` ``[n, K, 6]`` (policy u1, u2, motor u1, u2, sensor z1, z2;
        Q-learning and JSJ read u1 only) replace the internal random streams. Returns the rewards
        ``[n, K]`` if asked.

        The steps run in several calls of the kernel, each about :attr:`call_seconds` long at the
        rate of the calls so far (starting from one step and at most doubling a call): every
        trial's state lives in the tensors between calls, so the result is bit-identical to one
        call of ``n`` steps."""
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise ValueError(f"Invalid n value: {n!r} (expected an int >= 0)")
        K, dtype = self.learner.n_trials, self.env.dtype
        if draws is not None:
            if draws.shape != (n, K, 6) or draws.dtype != dtype:
                raise ValueError(f"Invalid draws: expected [{n}, {K}, 6] {dtype}, got {tuple(draws.shape)} {draws.dtype}")
            draws = draws.contiguous()
        else:
            check_rng_state(self.rng, K, "the fast path's rng")
        parts = []
        done = 0
        while done < n:
            size = min(n - done, self._chunk)
            start = time.perf_counter()
            part = self._advance_once(size, obs, curve, log_acc, None if draws is None else draws[done:done + size],
                                      return_rewards)
            elapsed = time.perf_counter() - start
            self._chunk = max(1, min(2 * self._chunk, int(size * self.call_seconds / max(elapsed, 1e-9))))
            done += size
            parts.append(part)
        if not return_rewards:
            return None
        return torch.cat(parts) if parts else torch.empty(0, K, dtype=dtype)

    def _advance_once(self, n: int, obs: Tensor, curve: Any, log_acc: Tensor, draws: Tensor | None,
                      return_rewards: bool) -> Tensor | None:
        """One call of the kernel: ``n`` steps (:meth:`advance` has checked the arguments)."""
        env = self.env
        K, dtype = self.learner.n_trials, env.dtype
        head, learner_tensors = self._learner_args(n)
        st = env.state
        caller_obs = obs
        if self.window is not None:  # the window's own buffer [K, m, X0] is the observation [K, m * X0]
            obs = self.window.window
        tensors = [*learner_tensors, st.theta, st.body_x, st.steps, obs, self.rng, log_acc, curve.accumulator]
        if any(not t.is_contiguous() or t.device.type != "cpu" for t in tensors):
            raise NotApplicable("the fast path needs contiguous CPU tensors")
        nbins = (curve.pending_count + n) // curve.bin_size
        bins = torch.empty(max(nbins, 1), K, dtype=torch.float64)
        rewards = torch.empty(n, K, dtype=dtype) if return_rewards else None
        params = self._params()
        hyper = self._hyperparameter_arrays()  # kept alive until the call returns
        threads = self.threads or torch.get_num_threads()
        common = self._common(st, obs, draws, curve, bins, log_acc, rewards, hyper)
        with torch.no_grad():
            status = self._fn(ctypes.addressof(params), K, n, threads,
                              *[a.data_ptr() if isinstance(a, Tensor) else a for a in head], ctypes.addressof(common))
        if status:  # the SIMD kernel changes nothing when it cannot allocate its lane buffers
            raise MemoryError(f"the fused {self.kind} kernel could not allocate its buffers for obs_dim {self.env.obs_dim}")
        self.learner.after_external_steps(n)
        if self.window is not None:  # the kernel wrote the window; the caller's tensor (which may be the
            caller_obs.copy_(obs.view(K, -1))  # window's own view, a harmless self-copy) gets the new observation
        curve.extend_from_sums(bins[:nbins], (curve.pending_count + n) % curve.bin_size)
        return rewards

    def state_dict(self) -> dict[str, Any]:
        """The per-trial xoshiro256++ states: ``{"rng": int64 [K, 4]}``."""
        return {"rng": self.rng.clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output, checked first (a ``ValueError`` naming the field,
        nothing changed): a dict with exactly the key ``rng``, an int64 ``[K, 4]`` CPU tensor in
        which no trial's four words are all zero (the one state xoshiro256++ never leaves)."""
        if not isinstance(state, dict):
            raise ValueError(f"Invalid fast-path state: a {type(state).__name__}, expected a dict with the key 'rng'")
        if set(state) != {"rng"}:
            raise ValueError(f"Invalid fast-path state: keys {sorted(map(str, state))}, expected exactly ['rng']")
        check_rng_state(state["rng"], self.learner.n_trials, "fast.rng")
        self.rng.copy_(state["rng"])


def check_rng_state(rng: Any, n_trials: int, name: str = "rng") -> None:
    """Raise ``ValueError`` (naming ``name``) unless ``rng`` holds ``n_trials`` usable xoshiro256++
    states: an int64 CPU tensor ``[n_trials, 4]`` (each row a trial's four state words, as two's
    complement) with no row all zero. Every 256-bit value but zero is a state of the generator;
    from zero it draws only zeros, and the polar method's rejection loop would never accept."""
    if not isinstance(rng, Tensor):
        raise ValueError(f"Invalid {name}: a {type(rng).__name__}, expected an int64 tensor [{n_trials}, 4]")
    if rng.dtype != torch.int64 or rng.shape != (n_trials, 4) or rng.device.type != "cpu":
        raise ValueError(f"Invalid {name}: a {rng.dtype} tensor of shape {tuple(rng.shape)} on {rng.device}, "
                         f"expected int64 [{n_trials}, 4] on the CPU (the fast path's rng state for {n_trials} trials)")
    zero = (rng.numpy() == 0).all(axis=1)  # NumPy: no trip through torch's thread pool on every call
    if zero.any():
        rows = np.flatnonzero(zero).tolist()
        shown = ", ".join(map(str, rows[:5])) + (", ..." if len(rows) > 5 else "")
        raise ValueError(f"Invalid {name}: the xoshiro256++ state of trial(s) {shown} is all zero, a state the "
                         "generator never leaves (a damaged or crafted checkpoint); expected at least one nonzero "
                         "word per trial")


class FusedSGACrawler(_FusedCrawler):
    """SGA (a :class:`~torchsga.policies.BernoulliPolicy` with two outputs and one
    :class:`~torchsga.SGAOptimizer` group) on the crawler through the C kernel.

    Args:
        env: an :class:`torchsga.envs.Crawler` (after ``reset``), ``max_steps=None``.
        learner: an :class:`~torchsga.learners.SGALearner` built by ``SGALearner.bernoulli``.
        threads: the kernel's threads (default ``torch.get_num_threads()``), started for each call
            and joined at its end (a waiting thread sleeps, it never spins).
        simd: ``True`` (default): the SIMD kernel, several trials per vector register, in the widest
            build this CPU runs (``"avx512"``, ``"avx2"`` or ``"generic"``; :attr:`isa`, with
            :attr:`lanes` trials per group); a name: that build; ``False``: the same kernel with
            one lane (one trial at a time, :attr:`isa` ``"one"``). Every build gives the same bits
            (tests/unit/fast/test_fast_simd.py), and a trial's numbers depend on its own stream only, never
            on K or on the lane it lands in.
        flush_subnormals: run the kernel with flush-to-zero / denormals-are-zero (x86 MXCSR, set on
            entry and restored on exit, so nothing outside the call changes). Traces of cells left
            unvisited decay geometrically into float32 subnormals after about 830 steps, which
            makes CPU arithmetic several times slower; flushing them changes no weight (their
            contribution is far below float32 resolution; tests/integration/test_fast_path.py checks it).
    """

    kind = "sga"
    supports_history = True

    def _check_learner(self, env: Any, learner: Any) -> None:
        if not isinstance(learner, SGALearner):
            raise NotApplicable("FusedSGACrawler runs an SGALearner")
        policy, opt = learner.policy, learner.optimizer
        if type(policy) is not BernoulliPolicy or policy.weight.shape[-1] != 2:
            raise NotApplicable("the fast path needs a BernoulliPolicy with two outputs")
        if not isinstance(opt, SGAOptimizer) or len(opt.param_groups) != 1 or opt.param_groups[0]["params"] != [policy.weight]:
            raise NotApplicable("the fast path needs one SGAOptimizer group holding the policy weight")
        if policy.weight.dtype != env.dtype or policy.weight.shape[1] != env.obs_dim:
            raise NotApplicable("env and policy disagree on dtype or observation size")

    def _learner_params(self) -> dict[str, Any]:
        return dict(running_baseline=int(isinstance(self.learner.optimizer.param_groups[0]["baseline"], str)))

    def _hyperparameters(self) -> dict[str, Any]:
        group = self.learner.optimizer.param_groups[0]
        baseline = group["baseline"]
        return dict(lr=group["lr"], gamma=group["gamma"], baseline=0.0 if isinstance(baseline, str) else baseline)

    def _learner_args(self, n: int) -> tuple[list[Any], list[Tensor]]:
        weight = self.learner.policy.weight
        trace, mean, count = self.learner.external_step_buffers(weight)
        if mean is None:  # a constant baseline: the kernel reads no mean
            mean = torch.zeros(self.learner.n_trials, dtype=weight.dtype)
        return [weight.data, trace, mean, count], [weight.data, trace, mean]


class FusedQCrawler(_FusedCrawler):
    """Tabular (cells) or linear (continuous) Q-learning with the paper's Boltzmann schedule on the
    crawler through the C kernel: the crawler and the Boltzmann probabilities in vector lanes, the
    table's updates lane by lane. Arguments as :class:`FusedSGACrawler`'s."""

    kind = "q"

    def _check_learner(self, env: Any, learner: Any) -> None:
        cls = LinearQLearner if env.params.cells_per_joint is None else TabularQLearner
        if type(learner) is not cls:
            raise NotApplicable(f"FusedQCrawler runs a {cls.__name__} on this observation")
        if not isinstance(learner.temperature, BoltzmannSchedule):
            raise NotApplicable("the fast path runs the BoltzmannSchedule temperature only")
        if learner.num_actions != 4 or learner.obs_dim != env.obs_dim or learner.table.dtype != env.dtype:
            raise NotApplicable("the fast path needs 4 actions and the env's observation size and dtype")

    def _learner_params(self) -> dict[str, Any]:
        return dict(temp_offset=self.learner.temperature.offset, n_actions=self.learner.num_actions)

    def _hyperparameters(self) -> dict[str, Any]:
        L = self.learner
        return dict(q_alpha=L.alpha, q_gamma=L.gamma, temp_numerator=L.temperature.numerator)

    def _learner_args(self, n: int) -> tuple[list[Any], list[Tensor]]:
        return [self.learner.table, self.learner.step], [self.learner.table]


class FusedJSJCrawler(_FusedCrawler):
    """The JSJ method on the crawler's cells through the C kernel: the crawler and the action draw in
    vector lanes, the evaluation and improvement lane by lane. Arguments as :class:`FusedSGACrawler`'s."""

    kind = "jsj"

    def _check_learner(self, env: Any, learner: Any) -> None:
        if type(learner) is not JSJLearner or env.params.cells_per_joint is None:
            raise NotApplicable("FusedJSJCrawler runs a JSJLearner on cells")
        if learner.num_actions != 4 or learner.obs_dim != env.obs_dim or learner.q.dtype != env.dtype:
            raise NotApplicable("the fast path needs 4 actions and the env's observation size and dtype")

    def _learner_params(self) -> dict[str, Any]:
        return dict(n_actions=self.learner.num_actions)

    def _hyperparameters(self) -> dict[str, Any]:
        return dict(gamma_t=self.learner.gamma_t, increment=self.learner.increment)

    def _learner_args(self, n: int) -> tuple[list[Any], list[Tensor]]:
        L = self.learner
        tensors = [L.k_xa, L.k_x, L.beta_xa, L.beta_x, L.q, L.v, L.weights, L.reward_mean]
        return [*tensors, L.step], tensors


class FusedACCrawler(_FusedCrawler):
    """Actor-critic with eligibility traces (an :class:`~torchsga.learners.ACLearner` built by
    ``ACLearner.bernoulli``: the paper's :class:`~torchsga.policies.BernoulliPolicy` with two outputs
    and a linear critic, each stepped by a :class:`~torchsga.optim.TDLambda` of one group without
    a bound) on the crawler through the C kernel, all in vector lanes: cells, history windows of
    cells, and continuous input. Arguments as :class:`FusedSGACrawler`'s."""

    kind = "ac"
    supports_history = True

    def _check_learner(self, env: Any, learner: Any) -> None:
        if type(learner) is not ACLearner:
            raise NotApplicable("FusedACCrawler runs an ACLearner")
        policy, critic = learner.policy, learner.critic
        if type(policy) is not BernoulliPolicy or policy.weight.shape[-1] != 2 or list(policy.parameters()) != [
                policy.weight]:
            raise NotApplicable("the ac kernel needs a BernoulliPolicy with two outputs (its weight only)")
        if type(critic) is not AgentLinear or critic.bias is not None or list(critic.parameters()) != [critic.weight]:
            raise NotApplicable("the ac kernel needs a linear critic without bias (AgentLinear(obs_dim, 1, K))")
        for w in (policy.weight, critic.weight):
            if w.dtype != env.dtype or w.shape[1] != env.obs_dim or not w.is_contiguous():
                raise NotApplicable("env, actor and critic disagree on dtype or observation size")
        for name, opt, w in (("actor", learner.actor_optimizer, policy.weight),
                             ("critic", learner.critic_optimizer, critic.weight)):
            if type(opt) is not TDLambda or len(opt.param_groups) != 1 or opt.param_groups[0]["params"] != [w]:
                raise NotApplicable(f"the ac kernel needs one TDLambda group holding the {name}'s weight")
            group = opt.param_groups[0]
            if group["kappa"] is not None or group["adaptive"] or opt.num_envs is not None:
                raise NotApplicable("the ac kernel runs TDLambda without the overshooting bound (kappa), "
                                    "adaptive=False, one trace per trial")
        if not _same_setting(learner.actor_optimizer.param_groups[0]["gamma"],
                             learner.critic_optimizer.param_groups[0]["gamma"]):
            raise NotApplicable("the ac kernel needs the actor's and the critic's gamma equal")

    def _hyperparameters(self) -> dict[str, Any]:
        a, c = self.learner.actor_optimizer.param_groups[0], self.learner.critic_optimizer.param_groups[0]
        return dict(lr=a["lr"], gamma=c["gamma"], critic_lr=c["lr"], actor_lambda=a["lambda_"],
                    critic_lambda=c["lambda_"])

    def _learner_args(self, n: int) -> tuple[list[Any], list[Tensor]]:
        L = self.learner
        w, u = L.policy.weight, L.critic.weight
        zw, zu = _trace(L.actor_optimizer, w), _trace(L.critic_optimizer, u)
        if L.delta is None or L.delta.shape != (L.n_trials,) or L.delta.dtype != w.dtype or not L.delta.is_contiguous():
            L.delta = torch.zeros(L.n_trials, dtype=w.dtype)
        tensors = [w.data, zw, u.data, zu, L.delta]
        return tensors, tensors


def _trace(opt: Any, p: Tensor) -> Tensor:
    """TDLambda's trace of ``p``, created as its first step creates it (zeros) where it has none."""
    state = opt.state[p]
    if "trace" not in state:
        state["trace"] = torch.zeros(p.shape, dtype=p.dtype, device=p.device)
    return state["trace"]


def _same_setting(a: Any, b: Any) -> bool:
    """Two settings (numbers or [K] tensors) hold the same values."""
    if isinstance(a, Tensor) or isinstance(b, Tensor):
        a, b = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
        return bool(torch.equal(*torch.broadcast_tensors(a, b)))
    return float(a) == float(b)


def fused_engine(env: Any, learner: Any, learner_name: str | None = None, **kwargs: Any) -> _FusedCrawler:
    """The fused engine for ``learner`` on ``env``: the kernel registered for learner ``learner_name``
    (:func:`torchsga.learners.register_kernel`), or without a name the first registered kernel that
    runs it; raises :class:`NotApplicable` where none fits."""
    names = [learner_name] if learner_name is not None else registered_learners()
    kernels = [k for k in (learner_spec(n).kernel for n in names) if k is not None]
    reasons = []
    for kernel in kernels:
        try:
            return kernel(env, learner, **kwargs)
        except NotApplicable as e:
            reasons.append(str(e))
    if not reasons:
        raise NotApplicable(f"no fused kernel for {learner_name or type(learner).__name__}")
    raise NotApplicable("; ".join(dict.fromkeys(reasons)))


# the kernels of the shipped learners (torchsga.learners.registry): their learners cannot name them, this layer
# sits above theirs
for _name, _kernel in (("sga", FusedSGACrawler), ("q", FusedQCrawler), ("jsj", FusedJSJCrawler),
                       ("ac", FusedACCrawler)):
    register_kernel(_name, _kernel)
