"""SGAOptimizer's fused CPU step (fused=None|True|False): the bits of the per-tensor torch path, when
it is taken, the errors of fused=True, and its C library (torchsga/optim/_sga_step.c)."""

import copy
import shutil
import sys

import pytest
import torch
from torch import nn

from torchsga import SGAOptimizer
from torchsga.optim import EligibilityTraces, NonFiniteRewardError
from torchsga.optim import _fused, _step_build

sga_mod = sys.modules["torchsga.optim.sga"]  # the module (torchsga.optim.sga is the function)

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

SIZES = (1, 7, 33, 1000, 70_001)  # none a multiple of the vector width but 1000


@pytest.fixture
def fused_here():
    """Skip where the machine has no fused step (no library, or a CPU without AVX2 and FMA); a library
    whose bits differ from torch's fails the tests instead (its probe refuses it)."""
    fns, why = _fused._library()
    if fns is None:
        pytest.skip(f"no fused step on this machine: {why}")


@pytest.fixture
def c_calls(monkeypatch):
    """The fused step's C calls, one entry (the number of tensors) per call (the probes run before)."""
    _fused.unavailable(torch.float32), _fused.unavailable(torch.float64)
    calls = []
    real = _fused.GroupPlan.run

    def run(self, factor, traces):
        calls.append(self.n)
        return real(self, factor, traces)

    monkeypatch.setattr(_fused.GroupPlan, "run", run)
    return calls


def _params(dtype, sizes=SIZES, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [nn.Parameter(torch.randn(n, generator=g, dtype=torch.float64).to(dtype)) for n in sizes]


def _bits(x):
    return x.detach().view(torch.int32 if x.dtype == torch.float32 else torch.int64)


def _same(a, b):
    return all(torch.equal(_bits(x), _bits(y)) for x, y in zip(a, b))


def _grads(params, t, dtype):
    """Step t's gradients: some None; every 7th step tiny, so that float32 traces decay into the
    subnormal range (and are flushed) while the eligibilities still add subnormal values."""
    g = torch.Generator().manual_seed(1000 + t)
    scale = 1e-40 if dtype == torch.float32 else 1e-310
    out = []
    for i, p in enumerate(params):
        e = torch.randn(p.shape, generator=g, dtype=torch.float64).to(dtype)
        if t % 7 == 3:
            e = (e.double() * scale).to(dtype)
        out.append(None if (i + t) % 4 == 0 else e)
    return out


def _run(dtype, fused, *, case, steps=80, save_at=None):
    """``steps`` steps of the optimizer (fused, or the per-tensor torch path): the snapshots of its
    weights, traces and running means every 20 steps, and the steps whose error was raised."""
    params = _params(dtype)
    path = dict(fused=None) if fused else dict(fused=False, foreach=False)
    baseline = "running" if case == "running" else 0.01
    if case == "groups":
        opt = SGAOptimizer([{"params": params[:2], "lr": 0.05, "gamma": 0.5},
                            {"params": params[2:4], "flush_subnormals": False},
                            {"params": params[4:], "lr": 0.3, "gamma": 0.99}], lr=0.4, **path)
    else:
        opt = SGAOptimizer(params, lr=0.4, baseline=baseline, flush_subnormals=case != "no_flush", **path)
    snapshots, raised = [], []
    for t in range(steps):
        for p, e in zip(params, _grads(params, t, dtype)):
            p.grad = e
        r = float(torch.randn((), generator=torch.Generator().manual_seed(t))) * 3
        if case in ("tensor", "nonfinite", "running"):
            r = torch.tensor(r, dtype=dtype)
            if case == "nonfinite" and t in (10, 11, 40):
                r = torch.tensor([float("nan"), float("inf"), -float("inf")][t % 3], dtype=dtype)
        try:
            opt.step(reward=r)
            if case == "nonfinite" and t % 5 == 4:
                opt.check_nonfinite()
        except NonFiniteRewardError:
            raised.append(t)
        if save_at is not None and t == save_at:  # the rest of the run on a loaded copy
            state = opt.state_dict()
            params = [nn.Parameter(p.detach().clone()) for p in params]
            opt = SGAOptimizer(params, lr=0.4, baseline=baseline, **path)
            opt.load_state_dict(copy.deepcopy(state))
        if t % 20 == 19:
            snapshots.append([p.detach().clone() for p in params] + [opt.state[p]["trace"].clone() for p in params]
                             + [opt.state[p]["reward_mean"].clone() for p in params if "reward_mean" in opt.state[p]])
    return snapshots, raised, params


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("case", ["float", "tensor", "running", "no_flush", "groups", "nonfinite"])
def test_fused_gives_the_bits_of_the_per_tensor_torch_path(fused_here, c_calls, dtype, case):
    """80 steps over tensors of 1, 7, 33, 1000 and 70,001 entries, with missing gradients, traces
    decaying into the subnormal range, NaN and infinite tensor rewards (each refused, the error at
    the next check), a running baseline, several groups: the fused step (one C call per group and
    step) and the per-tensor path give the same bits at every 20th step, and raise at the same steps."""
    fused, raised_f, params = _run(dtype, True, case=case)
    groups = 3 if case == "groups" else 1
    assert len(c_calls) == 80 * groups and sum(c_calls) == 80 * len(SIZES)
    c_calls.clear()
    torch_path, raised_t, _ = _run(dtype, False, case=case)
    assert c_calls == []
    assert raised_f == raised_t == ([14, 44] if case == "nonfinite" else [])
    for a, b in zip(fused, torch_path):
        assert _same(a, b)
    assert not torch.equal(fused[-1][0], _params(dtype)[0])  # the weights moved


@pytest.mark.parametrize("flush", [True, False])
def test_the_flush_is_hardshrinks_subnormals_to_plus_zero_nan_and_inf_pass(fused_here, c_calls, flush):
    """Decayed float32 trace entries at or below the smallest normal become +0 (a negative one and
    -0 too, as hardshrink gives), NaN and infinities pass, normal values stay; without the flush the
    subnormals stay. The same bits as the torch path, and the step's weights with them."""
    tiny = torch.finfo(torch.float32).tiny
    start = torch.tensor([tiny, -tiny, 0.5 * tiny, -0.0, float("nan"), float("inf"), -1.0, 1.2 * tiny])
    runs = []
    for path in (dict(fused=True), dict(fused=False, foreach=False)):
        w = nn.Parameter(torch.ones(8))
        opt = SGAOptimizer([w], gamma=0.9, flush_subnormals=flush, allow_nonfinite=True, **path)
        opt.state[w]["trace"] = start.clone()
        opt.step(reward=1.0)  # no grad: the trace only decays
        runs.append([w.detach().clone(), opt.state[w]["trace"].clone()])
    assert _same(*runs) and len(c_calls) == 1
    trace = runs[0][1]
    decayed = start * torch.scalar_tensor(0.9)
    flushed = decayed.abs() <= tiny
    assert flushed[:4].all() and not flushed[4:].any() and flushed.sum() == 4
    if flush:
        assert torch.equal(_bits(trace[:4]), torch.zeros(4, dtype=torch.int32))  # +0, never -0
    else:
        assert torch.equal(_bits(trace[:4]), _bits(decayed[:4])) and (trace[:3] != 0).all()
    assert trace[4].isnan() and torch.equal(trace[5:], decayed[5:])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("baseline", [0.01, "running"])
def test_a_state_dict_round_trip_mid_run_continues_in_lockstep(fused_here, c_calls, dtype, baseline):
    """A run saved at step 30 and loaded into a fresh optimizer on copies of the weights goes on, on
    the fused path, with the bits of the uninterrupted run of the torch path."""
    case = "running" if baseline == "running" else "tensor"
    resumed, _, _ = _run(dtype, True, case=case, save_at=30)
    assert len(c_calls) == 80
    whole, _, _ = _run(dtype, False, case=case)
    assert all(_same(a, b) for a, b in zip(resumed, whole))


def test_a_refused_tensor_reward_changes_no_weight_on_the_fused_path(fused_here, c_calls):
    """The deferred contract: from a NaN reward on, the weights stay those before it (the traces still
    fold the gradients in); the error comes at check_nonfinite, once; then the steps move them again."""
    params = _params(torch.float32, sizes=(5, 9))
    opt = SGAOptimizer(params, lr=0.4)
    for p in params:
        p.grad = torch.ones_like(p)
    opt.step(reward=torch.tensor(1.0))
    before = [p.detach().clone() for p in params]
    trace_before = opt.state[params[0]]["trace"].clone()
    opt.step(reward=torch.tensor(float("nan")))
    opt.step(reward=torch.tensor(2.0))  # after a refused reward: still refused until the check
    assert _same(params, before) and not torch.equal(opt.state[params[0]]["trace"], trace_before)
    with pytest.raises(NonFiniteRewardError, match=r"^Invalid reward value: a tensor reward held NaN or infinity"):
        opt.check_nonfinite()
    opt.check_nonfinite()  # cleared
    opt.step(reward=torch.tensor(2.0))
    assert not torch.equal(params[0], before[0]) and len(c_calls) == 4


@pytest.mark.parametrize("baseline", [0.01, "running"])
def test_fused_equals_eligibility_traces_with_sgd(fused_here, c_calls, baseline):
    """SGAOptimizer's fused step adds lr * d in one FMA; EligibilityTraces + SGD(lr) adds (-lr) * (-d):
    the same bits over 300 float32 steps, a grad-less parameter among them."""
    a = _params(torch.float32, sizes=(6, 33, 3))
    b = [nn.Parameter(p.detach().clone()) for p in a]
    opt_a = SGAOptimizer(a, lr=0.4, gamma=0.9, baseline=baseline)
    traces = EligibilityTraces(b, gamma=0.9, baseline=baseline)
    opt_b = torch.optim.SGD(b, lr=0.4)
    for t in range(300):
        grads = _grads(a, t, torch.float32)
        grads[2] = torch.ones(3) if t == 0 else None
        for pa, pb, e in zip(a, b, grads):
            pa.grad, pb.grad = e, None if e is None else e.clone()
        r = float(torch.randn((), generator=torch.Generator().manual_seed(t))) * 3 + 1
        opt_a.step(reward=r)
        traces.step(r)
        opt_b.step()
    assert len(c_calls) == 300
    assert _same(a, b) and _same([opt_a.state[p]["trace"] for p in a], traces.traces)
    assert not torch.equal(a[2], torch.ones(3) * 0) and not torch.equal(a[0], _params(torch.float32, sizes=(6,))[0])


def test_a_huge_number_reward_and_a_zero_lr_give_the_torch_paths_bits(fused_here):
    """Factors beyond float32's range (read as infinity by both paths) and lr = 0."""
    for reward, lr in ((1e39, 1e-3), (-1e300, 1e-3), (2.5, 0.0)):
        runs = []
        for path in (dict(fused=True), dict(fused=False, foreach=False)):
            params = _params(torch.float32, sizes=(7, 1))
            params[0].data[3] = 0.0
            opt = SGAOptimizer(params, lr=lr, **path)
            for p in params:
                p.grad = torch.full_like(p, 0.5)
            params[0].grad[3] = 0.0
            opt.step(reward=reward)
            runs.append([p.detach().clone() for p in params])
        assert _same(*runs), (reward, lr)
    assert runs[0][0].isfinite().all()


def test_fused_none_takes_the_fused_step_where_it_applies_and_the_torch_path_elsewhere(fused_here, c_calls):
    """fused=None (default) on CPU float32/float64 groups: fused. With foreach given, fused=False, a
    float16 group, a [K] lr, a [K] reward, check_weights or a non-contiguous gradient: the torch path,
    silently; a group of mixed dtypes likewise."""
    def steps(opt, params, reward=1.0, grad=None):
        for p in params:
            p.grad = torch.ones_like(p) if grad is None else grad(p)
        opt.step(reward=reward)
        return len(c_calls)

    p = _params(torch.float32, sizes=(4, 6))
    assert steps(SGAOptimizer(p), p) == 1
    p64 = _params(torch.float64)
    assert steps(SGAOptimizer(p64, lr=0.1), p64) == 2
    c_calls.clear()
    for kwargs in (dict(foreach=False), dict(foreach=True), dict(fused=False), dict(check_weights=True)):
        assert steps(SGAOptimizer(p, **kwargs), p) == 0, kwargs
    half = _params(torch.float16, sizes=(3,))
    assert steps(SGAOptimizer(half), half) == 0
    mixed = _params(torch.float32, sizes=(2,)) + _params(torch.float64, sizes=(2,))
    assert steps(SGAOptimizer(mixed), mixed) == 0
    k = [nn.Parameter(torch.zeros(3, 2))]
    assert steps(SGAOptimizer(k, lr=torch.full((3,), 0.1)), k) == 0
    opt = SGAOptimizer(k)
    assert steps(opt, k, reward=torch.ones(3)) == 0
    assert steps(opt, k, reward=1.0) == 1  # a number reward again: fused again
    w = [nn.Parameter(torch.zeros(3, 4))]
    opt = SGAOptimizer(w)
    assert steps(opt, w, grad=lambda p: torch.ones(4, 3).t()) == 1  # a transposed grad: the torch path this step
    assert steps(opt, w) == 2


def _refused(match, build, step=None):
    with pytest.raises(ValueError, match=match):
        opt = build()
        if step is not None:
            step(opt)


def test_fused_true_names_why_it_cannot_apply(fused_here):
    """fused=True where the fused step cannot run: a ValueError naming the reason, at construction
    where it is known then, else at the step, before anything changes."""
    half = _params(torch.float16, sizes=(3,))
    with pytest.raises(ValueError, match=r"^Invalid fused value: True, but parameter 0 of group 0 has dtype "
                                         r"torch\.float16 \(the fused step takes float32 and float64\); pass fused=None"):
        SGAOptimizer(half, fused=True)
    strided = nn.Parameter(torch.zeros(4, 3).t())
    with pytest.raises(ValueError, match=r"^Invalid fused value: True, but parameter 1 of group 0 is not contiguous"):
        SGAOptimizer([nn.Parameter(torch.zeros(2)), strided], fused=True)
    with pytest.raises(ValueError, match=r"^Invalid fused value: True, but lr is a \[3\] tensor"):
        SGAOptimizer([nn.Parameter(torch.zeros(3, 2))], lr=torch.full((3,), 0.1), fused=True)
    with pytest.raises(ValueError, match=r"^Invalid fused value: True, but check_weights=True"):
        SGAOptimizer(_params(torch.float32, sizes=(3,)), check_weights=True, fused=True)
    with pytest.raises(ValueError, match=r"^Invalid fused value: True with foreach=True"):
        SGAOptimizer(_params(torch.float32, sizes=(3,)), foreach=True, fused=True)
    with pytest.raises(ValueError, match=r"^Invalid fused value: True, but the parameters of group 1 have dtypes "
                                         r"torch\.float32 and torch\.float64"):
        SGAOptimizer([{"params": _params(torch.float32, sizes=(2,))},
                      {"params": _params(torch.float32, sizes=(2,)) + _params(torch.float64, sizes=(2,))}], fused=True)
    with pytest.raises(ValueError, match=r"^Invalid fused value: True, but lr = 1e\+39 does not fit in float32"):
        SGAOptimizer(_params(torch.float32, sizes=(2,)), lr=1e39, fused=True)
    # known at the step only: the step raises before anything changes
    w = nn.Parameter(torch.zeros(3, 4))
    opt = SGAOptimizer([w], fused=True)
    w.grad = torch.ones(3, 4)
    opt.step(reward=1.0)
    before, trace = w.detach().clone(), opt.state[w]["trace"].clone()
    w.grad = torch.ones(4, 3).t()
    with pytest.raises(ValueError, match=r"^Invalid fused value: True, but in group 0 the grad of parameter 0 is not "
                                         r"a dense contiguous torch\.float32 CPU tensor of its size"):
        opt.step(reward=1.0)
    w.grad = torch.ones(3, 4)
    with pytest.raises(ValueError, match=r"^Invalid fused value: True, but the reward is a \(3,\) tensor on cpu"):
        opt.step(reward=torch.ones(3))
    assert torch.equal(w.detach(), before) and torch.equal(opt.state[w]["trace"], trace)
    with pytest.raises(TypeError, match=r"^Invalid fused value: 'yes' \(expected None, True or False\)$"):
        SGAOptimizer(_params(torch.float32, sizes=(2,)), fused="yes")


def test_the_fused_step_bumps_version_counters_as_an_in_place_op_would(fused_here, c_calls):
    """A weight saved for a backward pass and then stepped: autograd sees the in-place change."""
    w = nn.Parameter(torch.ones(5))
    opt = SGAOptimizer([w])
    w.grad = torch.ones(5)
    loss = (w * w).sum()  # saves w
    v = w._version
    opt.step(reward=1.0)
    assert len(c_calls) == 1 and w._version > v and opt.state[w]["trace"]._version > 0
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        loss.backward()


def test_old_checkpoints_without_the_fused_setting_load(fused_here):
    params = _params(torch.float32, sizes=(3,))
    opt = SGAOptimizer(params)
    params[0].grad = torch.ones(3)
    opt.step(reward=1.0)
    state = opt.state_dict()
    for group in state["param_groups"]:
        del group["fused"]
    again = SGAOptimizer([nn.Parameter(params[0].detach().clone())])
    again.load_state_dict(state)
    assert again.param_groups[0]["fused"] is None
    again.param_groups[0]["params"][0].grad = torch.ones(3)
    again.step(reward=1.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
def test_the_probe_tells_one_fma_from_a_multiply_then_an_add(fused_here, dtype):
    """The probe that decides whether the fused step is used holds entries whose p + lr * d rounds
    differently as one FMA and as a multiply then an add; the library agrees with torch on it."""
    params, traces, eligibilities = _fused.probe_tensors(dtype)
    gamma, factor, lr = _fused.PROBE
    ops = [torch.scalar_tensor(x, dtype=dtype) for x in (gamma, factor, lr)]
    differ = 0
    for p, t, e in zip(params, traces, eligibilities):
        d = t * ops[0] + (0 if e is None else e)
        d = d * ops[1]
        differ += int((p.add(d, alpha=lr) != p + d * ops[2]).sum())  # torch's FMA against two roundings
    assert differ > 0
    assert _fused.unavailable(dtype) is None
    assert _fused.unavailable(torch.float16) == "its dtype is torch.float16 (the fused step takes float32 and float64)"


def test_the_library_is_built_from_this_source_at_install_or_in_the_cache(fused_here, tmp_path, monkeypatch):
    """The loaded library carries this source's key; a copy of it in a folder is taken as installed,
    and refused under another key; with no installed one, load() compiles into $TORCHSGA_CACHE once
    (a copy here: the test compiles nothing) and takes it from there afterwards."""
    lib = _step_build.load()
    assert lib is not None
    monkeypatch.setattr(_step_build, "origin", _step_build.origin)  # restored after the uncached loads below
    shutil.copyfile(lib._name, tmp_path / f"{_step_build.LIBRARY}.so")
    found, why = _step_build.installed_library(tmp_path)
    assert found is not None and why == ""
    monkeypatch.setattr(_step_build, "build_key", lambda: "0123456789abcdef")
    assert _step_build.installed_library(tmp_path)[1].endswith("(key " + _step_build._native.key_of(lib)
                                                                + ", expected 0123456789abcdef)")
    monkeypatch.undo()
    monkeypatch.setattr(_step_build, "installed_library", lambda folder=None: (None, "none installed"))
    monkeypatch.setenv("TORCHSGA_CACHE", str(tmp_path / "cache"))
    compiled = []
    monkeypatch.setattr(_step_build, "compile_library",
                        lambda out, cc=None: (compiled.append(out), out.parent.mkdir(parents=True, exist_ok=True),
                                              shutil.copyfile(lib._name, out)))
    load = _step_build.load.__wrapped__  # uncached
    assert load() is not None and _step_build.origin == "compiled" and len(compiled) == 1
    assert load() is not None and _step_build.origin == "cache" and len(compiled) == 1


@pytest.mark.slow
def test_the_source_compiles_with_warnings_as_errors(tmp_path):
    """The install-time build, run here: -Wall -Werror, and the library reports this source's key."""
    if _step_build._native.compiler() is None:
        pytest.skip("no C compiler")
    out = tmp_path / "lib.so"
    _step_build.compile_library(out)
    assert "-Werror" in _step_build.FLAGS and "-ffp-contract=off" in _step_build.FLAGS
    assert _step_build._native.key_of(_step_build._native.open_library(out)) == _step_build.build_key()


# ---- the step's own wrapper: torch's step hooks, the profiler's range only while a profiler runs ----------


def test_step_hooks_global_and_own_fire_once_in_torchs_order_and_may_change_the_arguments():
    """As torch.optim.Optimizer's wrapper runs them: global pre-hooks, then the optimizer's; the
    step; the optimizer's post-hooks, then the global ones. A pre-hook's (args, kwargs) replace the
    call's; any other non-None return is refused."""
    from torch.optim.optimizer import register_optimizer_step_post_hook, register_optimizer_step_pre_hook

    w = nn.Parameter(torch.zeros(2))
    opt = SGAOptimizer([w], lr=1.0, gamma=0.0, baseline=0.0)
    calls = []
    handles = [register_optimizer_step_pre_hook(lambda o, a, k: calls.append("global pre")),
               opt.register_step_pre_hook(lambda o, a, k: (calls.append("pre"), (a, {"reward": 2.0}))[1]),
               opt.register_step_post_hook(lambda o, a, k: calls.append(("post", k["reward"]))),
               register_optimizer_step_post_hook(lambda o, a, k: calls.append("global post"))]
    try:
        w.grad = torch.ones(2)
        opt.step(reward=1.0)
        assert calls == ["global pre", "pre", ("post", 2.0), "global post"]
        assert torch.equal(w.detach(), torch.full((2,), 2.0))  # lr (1 - gamma) * 2.0 * 1
        opt.register_step_pre_hook(lambda o, a, k: 3)
        with pytest.raises(RuntimeError, match=r"must return None or a tuple of \(new_args, new_kwargs\), but got 3"):
            opt.step(reward=1.0)
    finally:
        for h in handles:
            h.remove()


def test_the_step_runs_without_grad_the_closure_with_it_and_restores_the_mode():
    w = nn.Parameter(torch.ones(2))
    opt = SGAOptimizer([w])
    seen = []

    def closure():
        seen.append(torch.is_grad_enabled())
        w.grad = torch.ones(2)
        return 7

    for mode in (True, False):
        with torch.set_grad_enabled(mode):
            assert opt.step(closure, reward=1.0) == 7
            assert torch.is_grad_enabled() is mode
    assert seen == [True, True]
    opt.register_step_pre_hook(lambda o, a, k: seen.append(("pre", torch.is_grad_enabled())))
    opt.step(reward=1.0)
    assert seen[-1] == ("pre", True)  # hooks run outside the no-grad step, as torch's wrapper runs them
    with pytest.raises(TypeError):  # an error inside the step: the mode is restored all the same
        opt.step(reward="x")
    assert torch.is_grad_enabled()


def test_a_profiler_sees_the_step_range_and_torch_does_not_wrap_the_step_again():
    w = nn.Parameter(torch.ones(2))
    opt = SGAOptimizer([w])
    w.grad = torch.ones(2)
    assert SGAOptimizer.step.hooked  # torch's Optimizer leaves it as it is
    assert SGAOptimizer.step.__code__ is sga_mod._step_hooks(lambda *a, **k: None).__code__
    with torch.profiler.profile() as prof:
        opt.step(reward=1.0)
    assert [e.name for e in prof.events() if e.name.startswith("Optimizer.step")] == ["Optimizer.step#SGAOptimizer.step"]

    class Sub(SGAOptimizer):  # a subclass that keeps the step: its hooks fire once
        pass

    sub = Sub([nn.Parameter(torch.ones(2))])
    calls = []
    sub.register_step_post_hook(lambda o, a, k: calls.append(1))
    sub.step(reward=1.0)
    assert calls == [1]


def test_without_the_library_fused_none_runs_the_torch_path_and_fused_true_says_why(monkeypatch, c_calls):
    why = "its C library is not available (no C compiler found (set CC), and no _sga_step_lib library built)"
    monkeypatch.setattr(_fused, "unavailable", lambda dtype: why)
    w = nn.Parameter(torch.ones(3))
    opt = SGAOptimizer([w])
    w.grad = torch.ones(3)
    opt.step(reward=1.0)
    assert c_calls == [] and not torch.equal(w.detach(), torch.ones(3))
    with pytest.raises(ValueError, match=r"^Invalid fused value: True, but its C library is not available \(no C "
                                         r"compiler found"):
        SGAOptimizer([w], fused=True)


def test_a_guard_in_another_group_keeps_every_group_off_the_fused_step(fused_here, c_calls):
    """check_weights commits every group's step or none: a refused step leaves the fused-eligible
    group's weights and traces as they were too; fused=True there names the other group's guard."""
    a, b = nn.Parameter(torch.ones(3)), nn.Parameter(torch.ones(3))
    opt = SGAOptimizer([{"params": [a]}, {"params": [b], "check_weights": True}], lr=0.1, baseline=0.0)
    a.grad, b.grad = torch.ones(3), torch.tensor([1.0, float("inf"), 1.0])
    from torchsga.optim import NonFiniteWeightsError
    with pytest.raises(NonFiniteWeightsError):
        opt.step(reward=1.0)
        opt.check_nonfinite()
    assert torch.equal(a.detach(), torch.ones(3)) and torch.equal(opt.state[a]["trace"], torch.zeros(3))
    assert c_calls == []
    strict = SGAOptimizer([{"params": [nn.Parameter(torch.ones(3))], "fused": True},
                           {"params": [nn.Parameter(torch.ones(3))], "check_weights": True}], lr=0.1)
    for p in strict.param_groups[0]["params"] + strict.param_groups[1]["params"]:
        p.grad = torch.ones(3)
    with pytest.raises(ValueError, match=r"Invalid fused value: True, but group 0 shares a step with a group that has check_weights=True"):
        strict.step(reward=1.0)


def test_a_trace_whose_storage_is_replaced_is_read_again(fused_here, c_calls):
    """A trace given new storage under the same object (``trace.data = ...``) is the one the next
    step writes: the fused step's bits equal the torch path's after the swap."""
    runs = []
    for fused in (None, False):
        w = nn.Parameter(torch.linspace(-1, 1, 5))
        opt = SGAOptimizer([w], lr=0.5, baseline=0.0, fused=fused, foreach=None if fused is None else False)
        w.grad = torch.ones(5)
        opt.step(reward=1.0)
        trace = opt.state[w]["trace"]
        trace.data = torch.full((5,), 2.0)  # new storage; the old one is freed
        w.grad = torch.full((5,), 0.5)
        opt.step(reward=-1.0)
        runs.append((w.detach().clone(), opt.state[w]["trace"].clone()))
    assert c_calls == [1, 1]
    assert _same(runs[0], runs[1])
    assert torch.equal(runs[0][1], torch.full((5,), 2.0 * 0.9 + 0.5, dtype=torch.float32))


def test_a_subclass_overriding_step_runs_the_hooks_once():
    """torch's Optimizer wraps a subclass's own step (hooks and profiler range); the base step it calls
    then runs no hooks of its own."""

    class Logged(SGAOptimizer):
        def step(self, closure=None, *, reward=None):
            return super().step(closure, reward=reward)

    w = nn.Parameter(torch.zeros(2))
    opt = Logged([w], lr=1.0)
    calls = []
    opt.register_step_pre_hook(lambda o, a, k: calls.append("pre"))
    opt.register_step_post_hook(lambda o, a, k: calls.append("post"))
    w.grad = torch.ones(2)
    opt.step(reward=1.0)
    assert calls == ["pre", "post"]
    assert not torch.equal(w.detach(), torch.zeros(2))


def test_fused_none_leaves_large_tensors_to_torchs_threads_beyond_max_threads(fused_here, c_calls):
    """With more intra-op threads than _fused.MAX_THREADS, a group holding a tensor of GRAIN entries or
    more takes the torch path under fused=None (torch splits it over its threads); small groups and
    fused=True stay fused."""
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(_fused.MAX_THREADS + 1)
        big, small = nn.Parameter(torch.zeros(_fused.GRAIN)), nn.Parameter(torch.zeros(10))
        forced = nn.Parameter(torch.zeros(_fused.GRAIN))
        opts = [SGAOptimizer([big], lr=0.1), SGAOptimizer([small], lr=0.1), SGAOptimizer([forced], lr=0.1, fused=True)]
        for opt, p in zip(opts, (big, small, forced)):
            p.grad = torch.ones_like(p)
            opt.step(reward=1.0)
        assert c_calls == [1, 1]  # small and forced
    finally:
        torch.set_num_threads(before)
