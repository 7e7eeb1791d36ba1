"""The fused fast path computes what the general path computes."""

import pytest
import torch

from _helpers import ReplayPolicyUniforms

from torchsga.envs import Crawler
from torchsga.envs._crawler_core import env_step
from torchsga._primitives import index_to_bits
from torchsga.experiment import Config, Runner, run
from torchsga.experiment.curve import BinnedCurve
from torchsga.fast import FusedSGACrawler, NotApplicable, fused_engine
from torchsga.learners import ACLearner, SGALearner
from torchsga.stats import welch_ci

# small [K, ...] tensors: one intra-op thread, so that a busy machine does not stall each op on a
# descheduled worker (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

F64 = torch.float64


def _draws(n, K, seed, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, K, 4, generator=g, dtype=dtype)
    z = torch.randn(n, K, 2, generator=g, dtype=dtype)
    return torch.cat([u, z], dim=-1)  # policy u1, u2, motor u1, u2, sensor z1, z2


class _CoreCrawler:
    """The crawler stepped by its pure core, torchsga.envs._crawler_core.env_step, on the kernel's motor and
    sensor columns (2..3, 4..5) of the same draws; the state starts as ``env``'s."""

    def __init__(self, env, draws):
        self.params, self.state, self.draws, self.t = env.params, env.state, draws, 0

    def step(self, action):
        bits = action if action.ndim == 2 else index_to_bits(action, 2)
        d = self.draws[self.t]
        self.state, obs, reward, terminated, truncated, info = env_step(self.params, self.state, bits, d[:, 2:4], d[:, 4:6])
        self.t += 1
        return obs, reward, terminated, truncated, info


def _general_path(env, learner, obs, draws, steps=None):
    """The library's own learner (act / learn, its action draws replayed from ``draws``) on the
    crawler's core fed the same draws; ``env`` is a _CoreCrawler or a HistoryWindow around one.
    Returns the last observation and the rewards [steps, K]."""
    learner.draws = ReplayPolicyUniforms(draws)
    rewards = []
    for _ in range(draws.shape[0] if steps is None else steps):
        action = learner.act(obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        learner.learn(reward, obs, terminated, truncated)
        rewards.append(reward)
    return obs, torch.stack(rewards)


def _pair(learner, observation, K, dtype, m=1, **overrides):
    """Two identical (crawler, learner, obs) triples: one for the general path, one for the kernel."""
    from torchsga.envs.history import HistoryWindow
    from torchsga.experiment.factory import make_learner

    scale = {"init_scale": 1.0} if learner == "sga" else {}
    cfg = Config.from_flat(learner=learner, observation=observation, trials=K, dtype=str(dtype).split(".")[-1],
                           history=m, **scale, **overrides)
    out = []
    for _ in range(2):
        env = Crawler(K, observation=observation, dtype=dtype, seed=3)
        env = HistoryWindow(env, m) if m > 1 else env
        o, _ = env.reset()
        out.append((env, make_learner(cfg, env, torch.device("cpu")), o))
    return out


def _core(env, draws):
    """``env`` with its crawler replaced by the core-driven one (a window keeps its own bookkeeping)."""
    from torchsga.envs.history import HistoryWindow

    if isinstance(env, HistoryWindow):
        env.env = _CoreCrawler(env.env, draws)
        return env, env.env
    core = _CoreCrawler(env, draws)
    return core, core


def _learned(learner):
    """Every learned or running quantity of a learner, by name (as float64 for comparing)."""
    if isinstance(learner, SGALearner):
        w = learner.policy.weight
        state = learner.optimizer.state[w]
        out = {"weight": w.detach(), "trace": state.get("trace", torch.zeros_like(w))}
        if "reward_mean" in state:
            out["reward_mean"] = state["reward_mean"]
        return {k: v.to(F64, copy=True) for k, v in out.items()}
    out = dict(learner.parameters_per_trial())
    if isinstance(learner, ACLearner):  # the two traces, and the last TD error
        for name, opt, p in (("actor", learner.actor_optimizer, learner.policy.weight),
                             ("critic", learner.critic_optimizer, learner.critic.weight)):
            out[f"{name}.trace"] = opt.state[p].get("trace", torch.zeros_like(p))
        out["delta"] = learner.delta if learner.delta is not None else torch.zeros(learner.n_trials)
    for key in ("k_xa", "k_x", "beta_xa", "beta_x", "reward_mean"):
        if hasattr(learner, key):
            out[key] = getattr(learner, key)
    return {k: v.to(F64, copy=True) for k, v in out.items()}


CASES = [("sga", 4, 1, 0.01), ("sga", 8, 1, "running"), ("sga", "continuous", 1, 0.01),
         ("sga", "continuous", 1, "running"), ("sga", 3, 2, 0.01), ("sga", 3, 3, "running"),
         ("q", 4, 1, None), ("q", "continuous", 1, None), ("jsj", 3, 1, None), ("jsj", 8, 1, None)]


# every kernel runs on its widest build (the default) and on its one-lane build (simd=False)
CASES_KERNELS = [(*case, True) for case in CASES] + [(*case, False) for case in CASES]
# actor-critic: cells, continuous input, a history window of cells (the one-lane build on cells only, and
# float32 on the widest build: every build gives the same bits, tests/unit/fast/test_fast_ac.py)
AC_CASES = [("ac", 4, 1, None), ("ac", "continuous", 1, None), ("ac", 3, 2, None)]
AC_F64 = [(*case, True) for case in AC_CASES] + [(*AC_CASES[0], False)]
AC_F32 = [(*case, True) for case in AC_CASES[:2]]


@pytest.mark.parametrize("learner, observation, m, baseline, simd", CASES_KERNELS + AC_F64)
def test_fused_kernel_equals_the_librarys_learner_on_the_same_draws_in_float64(learner, observation, m, baseline,
                                                                                simd):
    """SGALearner / TabularQLearner / LinearQLearner / JSJLearner / ACLearner through their own act and learn,
    their action draws replayed from the kernel's draws, against the fused kernel: to 1e-9."""
    K, n = 12, 400
    extra = {} if baseline is None else {"baseline": baseline}
    (env_g, l_g, o_g), (env_f, l_f, o_f) = _pair(learner, observation, K, F64, m, **extra)
    draws = _draws(n, K, seed=5)
    before = _learned(l_g)
    driven, core = _core(env_g, draws)
    obs_g, rewards_g = _general_path(driven, l_g, o_g, draws)
    engine = fused_engine(env_f, l_f, simd=simd)
    assert engine.simd == simd and (engine.lanes == 1) == (not simd)
    curve, log_acc = BinnedCurve(50, K), torch.zeros(K, dtype=F64)
    rewards_f = engine.advance(n, o_f, curve, log_acc, draws=draws, return_rewards=True)
    tol = dict(atol=1e-9, rtol=0)
    assert (rewards_g != 0).float().mean() > 0.1, "the trajectories include contact"
    assert torch.allclose(rewards_f, rewards_g, **tol)
    st_f = env_f.env.state if m > 1 else env_f.state
    assert torch.allclose(st_f.theta, core.state.theta, **tol) and torch.allclose(st_f.body_x, core.state.body_x, **tol)
    assert torch.equal(st_f.steps, core.state.steps) and torch.allclose(o_f, obs_g, **tol)
    learned_g, learned_f = _learned(l_g), _learned(l_f)
    assert learned_g.keys() == learned_f.keys()
    for key, value in learned_g.items():
        assert torch.allclose(learned_f[key], value, **tol), key
    key = "weight" if learner == "sga" else next(iter(l_g.parameters_per_trial()))
    assert (learned_g[key] - before[key]).abs().max() > 0.01, "the learner learned something"
    if learner in ("q", "jsj"):
        assert l_f.step == l_g.step == n
    elif learner == "ac":
        assert (learned_g["critic.weight"] - before["critic.weight"]).abs().max() > 0.01, "the critic learned"
    elif baseline == "running":
        w_f = l_f.policy.weight
        assert l_f.optimizer.state[w_f]["reward_count"] == l_g.optimizer.state[l_g.policy.weight]["reward_count"] == n
    ends, bins = curve.values()  # curves: bins of 50 steps, and the log accumulator
    assert ends.tolist() == list(range(50, n + 1, 50))
    assert torch.allclose(bins, rewards_g.view(n // 50, 50, K).mean(1), atol=1e-9)
    assert torch.allclose(log_acc, rewards_g.sum(0), atol=1e-9)
    # the learner goes on through its general act / learn from the state the kernel left
    l_f.draws = ReplayPolicyUniforms(draws)
    a = l_f.act(o_f)
    l_f.learn(torch.zeros(K, dtype=F64), o_f)
    assert a.shape[0] == K


def _float32_worst(learner, observation, m, baseline, *, wrong=1.0, K=12, n=400, simd=True):
    """Both paths in float32 on the same draws, one step at a time. Returns the largest
    |kernel - general| / bound over every learned quantity and the rewards, on the steps before
    each trial's first differing action, and the share of trial-steps compared.

    The bound. Until a trial's actions differ, both paths do the same operations on the same
    float32 inputs, up to the association of some products and the kernel's exp, log, sin and cos
    polynomials (torch has its own): the joint angles agree exactly (asserted: same expression,
    same order), and a reward, a sum of S = substeps differences of tip coordinates no larger
    than X = joint_x + upper_arm + forearm (86), differs
    by at most 2 S u X, u = 2**-24 (one rounding per coordinate and path). Each learned quantity Q
    changes every step by a step size <= 1 (lr, alpha, 1/k) times terms built from rewards and Q;
    a discounted recursion carries each step's rounding on for 1 / (1 - gamma) steps (SGA's trace,
    Q-learning's bootstrap; JSJ's beta <= 1 carries nothing). Adding the per-step errors (a first-
    order bound, before any action flip) gives |Q_kernel - Q_general| <= 2 S A u (t + 1) max(X, |Q|)
    after t + 1 steps, A = 1 / (1 - gamma) (SGA, Q) or 1 (JSJ). A differing action is seen as
    angles more than 1 degree apart (a flipped bit turns a joint the other way, >= motor_low = 8
    degrees apart); from then on that trial is not compared.
    """
    u = 2.0**-24
    extra = {} if baseline is None else {"baseline": baseline}
    (env_g, l_g, o_g), (env_f, l_f, o_f) = _pair(learner, observation, K, torch.float32, m, **extra)
    if learner == "sga":
        l_f.optimizer.param_groups[0]["lr"] *= wrong
        A = 1 / (1 - l_g.optimizer.param_groups[0]["gamma"])
    elif learner == "q":
        l_f.alpha *= wrong
        A = 1 / (1 - l_g.gamma)
    elif learner == "ac":  # the traces carry each rounding on for up to 1 / (1 - gamma) steps
        l_f.actor_optimizer.param_groups[0]["lr"] *= wrong
        A = 1 / (1 - l_g.gamma)
    else:
        l_f.increment *= wrong
        A = 1.0
    p = env_g.params
    S, X = p.substeps, abs(p.joint_x) + p.upper_arm + p.forearm
    draws = _draws(n, K, seed=5, dtype=torch.float32)
    driven, core = _core(env_g, draws)
    l_g.draws = ReplayPolicyUniforms(draws)
    engine = fused_engine(env_f, l_f, simd=simd)
    curve, log_acc = BinnedCurve(50, K), torch.zeros(K, dtype=F64)
    same = torch.ones(K, dtype=torch.bool)  # no differing action yet
    worst, compared = 0.0, 0
    for t in range(n):
        action = l_g.act(o_g)
        o_g, reward_g, terminated, truncated, _ = driven.step(action)
        l_g.learn(reward_g, o_g, terminated, truncated)
        reward_f = engine.advance(1, o_f, curve, log_acc, draws=draws[t : t + 1], return_rewards=True)[0]
        theta_f = (env_f.env.state if m > 1 else env_f.state).theta
        same &= (theta_f - core.state.theta).abs().amax(-1) <= 1.0
        if not same.any():
            break
        assert torch.equal(theta_f[same], core.state.theta[same])
        compared += int(same.sum())
        ratios = [(reward_f - reward_g).abs()[same] / (2 * S * u * X)]
        for key, q_g in _learned(l_g).items():
            q_f = _learned(l_f)[key]
            diff = (q_f - q_g).reshape(K, -1).abs().amax(-1)
            scale = q_g.reshape(K, -1).abs().amax(-1).clamp_min(X)
            ratios.append((diff / (2 * S * A * u * (t + 1) * scale))[same])
        worst = max(worst, float(torch.cat(ratios).max()))
    return worst, compared / (K * n)


@pytest.mark.parametrize("learner, observation, m, baseline, simd", CASES_KERNELS + AC_F32)
def test_fused_kernel_equals_the_librarys_learner_in_float32_within_a_derived_bound(learner, observation, m, baseline,
                                                                                   simd):
    worst, share = _float32_worst(learner, observation, m, baseline, simd=simd)
    assert share > 0.5, "most trial-steps come before a differing action"
    assert worst <= 1.0, worst


@pytest.mark.parametrize("learner, observation", [("sga", 4), ("q", 4), ("jsj", 3), ("ac", 4)])
def test_the_float32_bound_rejects_a_kernel_with_a_step_size_10_percent_off(learner, observation):
    """lr (SGA), alpha (Q-learning), increment (JSJ) or the actor's lr (actor-critic) 10% off in the kernel only: the bound of the
    float32 comparison is exceeded."""
    worst, _ = _float32_worst(learner, observation, 1, 0.01 if learner == "sga" else None, wrong=1.1)
    assert worst > 1.0, worst


def test_fused_kernel_is_deterministic_across_thread_counts_and_chunkings():
    results = []
    for threads, chunks in ((1, [500]), (2, [123, 377]), (2, [500])):
        env = Crawler(64, observation=4, seed=1)
        obs, _ = env.reset()
        learner = SGALearner.bernoulli(16, 64, seed=2)
        engine = FusedSGACrawler(env, learner, threads=threads)
        curve, acc = BinnedCurve(100, 64), torch.zeros(64, dtype=F64)
        for n in chunks:
            engine.advance(n, obs, curve, acc)
        results.append((learner.policy.weight.clone(), curve.values()[1], env.state.body_x.clone()))
    for w, c, x in results[1:]:
        assert torch.equal(w, results[0][0]) and torch.equal(c, results[0][1]) and torch.equal(x, results[0][2])


def test_fast_and_general_paths_learn_the_same_curves_across_seeds():
    """Independent seeds: the two paths' final and early levels agree within a CI from the
    sample; the same test rejects a fast path with a wrong discount."""
    common = dict(observation=4, trials=64, steps=2000, curve_bin=100, summary_window=500, progress=False)
    general = run(Config.from_flat(**common, seed=11, fast=False), log=False)
    fast = run(Config.from_flat(**common, seed=12, fast=True), log=False)
    wrong = run(Config.from_flat(**common, seed=13, fast=True, gamma=0.5), log=False)
    assert general.runner.path == "general" and fast.runner.path == "fused"

    def levels(r):
        return {"early": r.curve[:5].mean(0), "final": r.curve[-5:].mean(0), "whole": r.curve.mean(0)}

    g, f, w = levels(general), levels(fast), levels(wrong)
    rejected = False
    for key in g:
        d, h = welch_ci(f[key], g[key])
        assert abs(d) < 1.7 * h, (key, d, h)  # 1.7 x the 95% half-width: about 3.4 standard errors
        dw, hw = welch_ci(w[key], g[key])
        rejected |= abs(dw) > 1.7 * hw
    assert rejected, "a fast path with gamma=0.5 must be told apart"


def test_flush_to_zero_changes_nothing_but_subnormal_traces():
    """Traces of unvisited cells decay below float32's normal range after ~830 steps; the kernel
    flushes them to zero. The same float32 run with and without flushing gives bit-identical
    weights, rewards and curves; the traces differ only where the unflushed one is subnormal."""
    runs = []
    for flush in (True, False):
        env = Crawler(32, observation=8, seed=1)
        obs, _ = env.reset()
        learner = SGALearner.bernoulli(64, 32, seed=2)
        engine = FusedSGACrawler(env, learner, flush_subnormals=flush)
        curve = BinnedCurve(100, 32)
        rewards = engine.advance(3000, obs, curve, torch.zeros(32, dtype=F64),
                                 draws=_draws(3000, 32, 7, torch.float32), return_rewards=True)
        w = learner.policy.weight.detach()
        runs.append((w, learner.optimizer.state[learner.policy.weight]["trace"], rewards, curve.values()[1]))
    (w1, d1, r1, c1), (w0, d0, r0, c0) = runs
    subnormal = (d0 != 0) & (d0.abs() < torch.finfo(torch.float32).tiny)
    assert subnormal.sum() > 100, "without flushing, many traces are subnormal"
    assert torch.equal(w1, w0) and torch.equal(r1, r0) and torch.equal(c1, c0)
    assert torch.equal(d1[~subnormal], d0[~subnormal]) and torch.count_nonzero(d1[subnormal]) == 0


def test_not_applicable_cases_and_clean_fallback(monkeypatch):
    env = Crawler(4, observation=2, max_steps=50, seed=0)
    env.reset()
    with pytest.raises(NotApplicable, match=r"continuing crawler"):
        FusedSGACrawler(env, SGALearner.bernoulli(4, 4, seed=0))
    env = Crawler(4, observation=2, seed=0)
    env.reset()
    with pytest.raises(NotApplicable, match=r"disagree on the number of trials"):
        FusedSGACrawler(env, SGALearner.bernoulli(4, 3, seed=0))
    # no compiler: the runner warns and runs the general path, with the general path's numbers
    from torchsga.fast import _build

    monkeypatch.setattr(_build, "load", lambda: None)
    monkeypatch.setattr(_build, "load_error", "no C compiler found (set CC)")
    with pytest.warns(UserWarning, match=r"fast path not used: no C compiler found"):
        runner = Runner(Config.from_flat(trials=3, steps=100, fast=True, summary_window=100))
    assert runner.path == "general"
    runner.advance(100)
    ref = Runner(Config.from_flat(trials=3, steps=100, fast=False, summary_window=100))
    ref.advance(100)
    assert torch.equal(runner.curve.values()[1], ref.curve.values()[1])


def _engine(learner="sga", K=5, observation=4, dtype=F64, seed=3, **kwargs):
    """A fused engine on a fresh crawler and learner (the factory's, as the runner builds them)."""
    from torchsga.experiment.factory import make_learner

    cfg = Config.from_flat(learner=learner, observation=observation, trials=K, dtype=str(dtype).split(".")[-1],
                           seed=seed, **({"baseline": "running"} if learner == "sga" else {}))
    env = Crawler(K, observation=observation, dtype=dtype, seed=seed)
    obs, _ = env.reset()
    learner_ = make_learner(cfg, env, torch.device("cpu"))
    return env, learner_, obs, fused_engine(env, learner_, **kwargs)


BAD_FAST_STATES = {
    "an all-zero generator state": (lambda rng: {"rng": rng.clone().index_fill_(0, torch.tensor([2]), 0)},
                                    r"^Invalid fast\.rng: the xoshiro256\+\+ state of trial\(s\) 2 is all zero"),
    "float words": (lambda rng: {"rng": rng.double()}, r"^Invalid fast\.rng: a torch\.float64 tensor of shape \(5, 4\)"),
    "too few trials": (lambda rng: {"rng": rng[:4].clone()}, r"^Invalid fast\.rng: .* shape \(4, 4\) .* int64 \[5, 4\]"),
    "three words": (lambda rng: {"rng": rng[:, :3].clone()}, r"^Invalid fast\.rng: .* shape \(5, 3\)"),
    "not a tensor": (lambda rng: {"rng": rng.tolist()}, r"^Invalid fast\.rng: a list, expected an int64 tensor"),
    "a missing key": (lambda rng: {}, r"^Invalid fast-path state: keys \[\], expected exactly \['rng'\]"),
    "an extra key": (lambda rng: {"rng": rng, "x": 1}, r"^Invalid fast-path state: keys \['rng', 'x'\]"),
    "not a dict": (lambda rng: [rng], r"^Invalid fast-path state: a list, expected a dict"),
}


@pytest.mark.parametrize("case", list(BAD_FAST_STATES))
def test_load_state_dict_refuses_a_degenerate_or_malformed_generator_state_and_changes_nothing(case):
    """An all-zero xoshiro256++ state (the generator's fixed point: every draw 0, the polar
    method's loop never accepting) and every malformed field get a ValueError naming the field;
    the engine's state is untouched."""
    make, message = BAD_FAST_STATES[case]
    *_, engine = _engine()
    before = engine.rng.clone()
    with pytest.raises(ValueError, match=message):
        engine.load_state_dict(make(engine.rng))
    assert torch.equal(engine.rng, before)
    engine.load_state_dict({"rng": before.flip(0)})  # a valid state loads
    assert torch.equal(engine.rng, before.flip(0))


def test_advance_refuses_a_zero_generator_state_set_directly():
    env, learner, obs, engine = _engine()
    engine.rng[1] = 0
    weight = learner.policy.weight.detach().clone()
    with pytest.raises(ValueError, match=r"Invalid the fast path's rng: the xoshiro256\+\+ state of trial\(s\) 1"):
        engine.advance(10, obs, BinnedCurve(5, 5), torch.zeros(5, dtype=F64))
    assert torch.equal(learner.policy.weight.detach(), weight)


_ZERO_STATE_RUN = """
import sys, torch
sys.path.insert(0, sys.argv[1])
import test_fast_path as t
from torchsga.experiment.curve import BinnedCurve
from torchsga.fast import engine as fast_engine

fast_engine.check_rng_state = lambda *args, **kwargs: None  # the engine's check off: the C kernels alone
for learner, observation, dtype, simd in (("sga", 4, torch.float32, True), ("sga", "continuous", torch.float64, True),
                                          ("sga", 4, torch.float64, False), ("q", 4, torch.float64, True),
                                          ("jsj", 3, torch.float32, True), ("q", "continuous", torch.float32, False)):
    env, l, obs, e = t._engine(learner, K=5, observation=observation, dtype=dtype, simd=simd)
    e.rng.zero_()
    e.advance(300, obs, BinnedCurve(50, 5), torch.zeros(5, dtype=torch.float64))
    assert torch.count_nonzero(e.rng) == 0 and torch.isfinite(env.state.theta).all()
    print(learner, observation, dtype, simd, "returned", flush=True)
"""


def _python(code, *args, **kwargs):
    import os
    import subprocess
    import sys
    from pathlib import Path

    here = Path(__file__).resolve().parent
    env = {**os.environ, "PYTHONPATH": f"{here.parent}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-c", code, str(here), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kwargs)


def test_a_zero_generator_state_cannot_hang_the_c_kernels():
    """The C kernels called with all-zero xoshiro256++ states (the engine's own check switched off,
    in a subprocess with a timeout): each returns, its bounded rejection loop giving the documented
    (0, 0) pair, for the SGA, Q-learning and JSJ kernels in both precisions and one-lane builds."""
    import subprocess

    from torchsga.fast import _build

    _build.load()  # built (or found) here, not in the subprocess under its timeout
    proc = _python(_ZERO_STATE_RUN)
    try:
        out, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"the kernel did not return on an all-zero generator state; it got through: {out!r}")
    assert proc.returncode == 0, err
    assert out.count("returned") == 6, out


_LONG_CALL = """
import sys, torch
sys.path.insert(0, sys.argv[1])
import test_fast_path as t
from torchsga.experiment.curve import BinnedCurve

env, l, obs, e = t._engine("sga", K=8)
print("ready", flush=True)
try:
    e.advance(10**10, obs, BinnedCurve(1000, 8), torch.zeros(8, dtype=torch.float64))  # hours in one C call
except KeyboardInterrupt:
    print("stopped", flush=True)
"""


def test_sigint_stops_a_long_advance_within_a_second_or_so():
    """advance(10**10) (hours of steps) in a subprocess: SIGINT, sent once it is running, raises
    KeyboardInterrupt there within a second or so (the engine returns to the interpreter every
    call_seconds), timed to the moment the subprocess reports it. The bound (5 s) is loose for a
    loaded machine; a call that does not return to Python never reports."""
    import select
    import signal
    import time

    from torchsga.fast import _build

    _build.load()
    proc = _python(_LONG_CALL)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(1.0)  # into the call
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        readable, _, _ = select.select([proc.stdout], [], [], 30)
        waited = time.monotonic() - sent
        assert readable, "SIGINT did not stop a long advance within 30 s"
        assert proc.stdout.readline().strip() == "stopped"
        assert waited < 5, waited
    finally:
        proc.kill()
        proc.communicate()


class _CountingKernel:
    def __init__(self, fn):
        self.fn, self.calls = fn, []

    def __call__(self, *args):
        self.calls.append(args[2])  # n, the steps of this call
        return self.fn(*args)


@pytest.mark.parametrize("learner, observation, simd", [("sga", 4, True), ("sga", "continuous", False), ("q", 4, True),
                                                        ("q", "continuous", True), ("jsj", 3, True), ("ac", 4, True),
                                                        ("ac", "continuous", False)])
def test_advance_in_many_short_kernel_calls_equals_one_call_bit_for_bit(learner, observation, simd):
    """The same run as one kernel call of 300 steps and as calls of one step (call_seconds tiny):
    torch.equal on every output and every piece of state, in float32 where rounding would show."""
    outs = []
    for call_seconds in (1e-12, None):
        env, l, obs, e = _engine(learner, K=7, observation=observation, dtype=torch.float32, simd=simd)
        e._fn = counting = _CountingKernel(e._fn)
        if call_seconds is None:
            e._chunk = 300  # one call
        else:
            e.call_seconds = call_seconds
        curve, log_acc = BinnedCurve(40, 7), torch.zeros(7, dtype=F64)
        rewards = e.advance(300, obs, curve, log_acc, return_rewards=True)
        assert counting.calls == ([300] if call_seconds is None else [1] * 300)
        state = {"rewards": rewards, "obs": obs, "log_acc": log_acc, "curve": curve.values()[1], "acc": curve.accumulator,
                 "theta": env.state.theta, "body_x": env.state.body_x, "steps": env.state.steps, "rng": e.rng,
                 **{f"learner.{k}": v for k, v in _learned(l).items()}}
        if learner in ("q", "jsj"):
            state["step"] = torch.tensor(l.step)
        outs.append({k: v.clone() for k, v in state.items()})
    assert (outs[0]["rewards"] != 0).float().mean() > 0.1, "the trajectories include contact"
    for key, value in outs[1].items():
        assert torch.equal(outs[0][key], value), key
