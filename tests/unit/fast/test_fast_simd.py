"""The kernels in lanes: each trial's numbers depend on its own state and stream only, whatever K,
lane, group, lane count (one lane included) or instruction set (SGA, sga_simd_crawler_run), and
whatever K, lane or group (Q-learning and JSJ, which step the crawler with the same vector code);
nothing is written past the K trials. (tests/integration/test_fast_path.py compares every kernel
with the general path on identical draws.)"""

import pytest
import torch

from torchsga.envs import Crawler
from torchsga.envs._crawler_core import CrawlerState
from torchsga.envs.history import HistoryWindow
from torchsga.experiment import Config
from torchsga.experiment.curve import BinnedCurve
from torchsga.experiment.factory import make_learner
from torchsga.fast import FusedSGACrawler
from torchsga.fast.engine import SIMD_ISAS, _simd_isa
from torchsga.fast import _build

F64 = torch.float64
# (observation, history, baseline): cells, a history window of cells, continuous input
SETTINGS = [(4, 1, 0.01), (3, 3, "running"), ("continuous", 1, "running")]


def _setup(K, observation=4, m=1, baseline=0.01, dtype=torch.float32, seed=3, simd=True):
    cfg = Config.from_flat(learner="sga", observation=observation, trials=K, dtype=str(dtype).split(".")[-1],
                           history=m, baseline=baseline, init_scale=1.0, seed=seed)
    env = Crawler(K, observation=observation, dtype=dtype, seed=seed)
    env = HistoryWindow(env, m) if m > 1 else env
    obs, _ = env.reset()
    learner = make_learner(cfg, env, torch.device("cpu"))
    return env, learner, obs, FusedSGACrawler(env, learner, simd=simd)


def _base(env):
    return env.env if isinstance(env, HistoryWindow) else env


def _everything(env, learner, engine, obs, curve, log_acc, rewards):
    """Every per-trial tensor the kernel reads or writes, trial dimension first."""
    w = learner.policy.weight
    state = learner.optimizer.state[w]
    st = _base(env).state
    out = {"weight": w.detach(), "trace": state["trace"], "theta": st.theta, "body_x": st.body_x, "steps": st.steps,
           "rng": engine.rng, "obs": obs, "log_acc": log_acc, "curve": curve.values()[1].T,
           "curve_acc": curve.accumulator, "rewards": rewards.T}
    if "reward_mean" in state:
        out["reward_mean"] = state["reward_mean"]
    return {k: v.clone() for k, v in out.items()}


def _run(env, learner, obs, engine, chunks=(150, 130)):
    K = learner.n_trials
    curve, log_acc = BinnedCurve(40, K), torch.zeros(K, dtype=F64)
    rewards = torch.cat([engine.advance(n, obs, curve, log_acc, return_rewards=True) for n in chunks])
    return _everything(env, learner, engine, obs, curve, log_acc, rewards)


def _copy_rows(dst, src, rows):
    """Trial rows ``rows`` of ``src``'s (env, learner, engine) state into ``dst``'s, in that order."""
    (env_d, l_d, o_d, e_d), (env_s, l_s, o_s, e_s) = dst, src
    b_d, b_s = _base(env_d), _base(env_s)
    b_d._state = CrawlerState(*(t[rows].clone() for t in b_s.state))
    if isinstance(env_d, HistoryWindow):
        env_d.window.copy_(env_s.window[rows])
    o_d.copy_(o_s[rows])
    l_d.policy.weight.data.copy_(l_s.policy.weight.data[rows])
    e_d.rng.copy_(e_s.rng[rows])


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("observation, m, baseline", SETTINGS)
def test_trials_0_to_49_of_100_equal_a_50_trial_run_bit_for_bit(observation, m, baseline, dtype):
    """The same per-trial rows (state, weights, xoshiro state) in a K = 100 run and a K = 50 run
    (with 4, 8 or 16 lanes, 50 is no multiple of the lane count, so its last group has idle
    lanes): equal bits for trials 0..49 in every output, on the kernel's own streams."""
    big = _setup(100, observation, m, baseline, dtype)
    small = _setup(50, observation, m, baseline, dtype, seed=99)  # other seed: every row is overwritten
    assert big[3].simd and big[3].lanes > 1
    _copy_rows(small, big, torch.arange(50))
    out_big, out_small = _run(*big), _run(*small)
    assert (out_big["rewards"] != 0).float().mean() > 0.1, "the trajectories include contact"
    for key, value in out_small.items():
        assert torch.equal(value, out_big[key][:50]), key


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_a_trial_gets_the_same_bits_in_any_lane_and_group(dtype):
    """Trials in reverse order (each lands in another lane and group; 37 trials leave idle lanes
    for any lane count): the outputs reversed."""
    a = _setup(37, 3, 2, "running", dtype)
    b = _setup(37, 3, 2, "running", dtype, seed=8)
    rows = torch.arange(36, -1, -1)
    _copy_rows(b, a, rows)
    out_a, out_b = _run(*a), _run(*b)
    for key, value in out_b.items():
        assert torch.equal(value, out_a[key][rows]), key


def _isas(dtype):
    lib = _build.load()
    suffix = "_f32" if dtype == torch.float32 else "_f64"
    return [isa for isa in SIMD_ISAS if _can(lib, suffix, isa)]


def _can(lib, suffix, isa):
    try:
        return _simd_isa(lib, suffix, isa) == isa
    except ValueError:
        return False


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("observation, m, baseline", SETTINGS)
def test_every_instruction_set_build_gives_the_same_bits(observation, m, baseline, dtype):
    """The one-lane build (simd=False, one trial at a time), the generic, AVX2 and AVX-512 builds
    (those this CPU runs), with their different lane counts: identical outputs."""
    isas = _isas(dtype)
    assert "generic" in isas
    outs = {}
    for isa in [False, *isas]:
        setup = _setup(21, observation, m, baseline, dtype, simd=isa)
        assert setup[3].isa == (isa or "one") and (setup[3].lanes == 1) == (isa is False)
        outs[isa] = _run(*setup)
    isas = [False, *isas]
    for isa in isas[1:]:
        for key, value in outs[isa].items():
            assert torch.equal(value, outs["generic"][key]), (isa, key)


def test_idle_lanes_write_nothing_past_the_trials():
    """K = 5 trials (a group mostly of idle lanes) held in the first rows of larger buffers filled
    with a sentinel: after the call the rows past K still hold the sentinel."""
    K, pad, sentinel = 5, 40, -12345.0
    env, learner, obs, engine = _setup(K, 4, 1, "running")
    w = learner.policy.weight
    trace, mean, _ = learner.external_step_buffers(w)

    def padded(t):
        big = torch.full((K + pad, *t.shape[1:]), sentinel, dtype=t.dtype)
        big[:K] = t
        return big, big[:K]

    bufs = {}
    for name, t in (("weight", w.data), ("trace", trace), ("mean", mean), ("theta", env.state.theta),
                    ("body_x", env.state.body_x), ("steps", env.state.steps), ("rng", engine.rng), ("obs", obs)):
        bufs[name] = padded(t)
    w.data = bufs["weight"][1]
    state = learner.optimizer.state[w]
    state["trace"], state["reward_mean"] = bufs["trace"][1], bufs["mean"][1]
    env._state = CrawlerState(bufs["theta"][1], bufs["body_x"][1], bufs["steps"][1])
    engine.rng = bufs["rng"][1]
    obs = bufs["obs"][1]
    curve_big, log_big = torch.full((K + pad,), sentinel, dtype=F64), torch.full((K + pad,), sentinel, dtype=F64)
    curve = BinnedCurve(40, K)
    curve._acc = curve_big[:K].zero_()  # the bin sums [K], in place as the kernel writes them
    log_acc = log_big[:K].zero_()
    before = w.detach().clone()
    engine.advance(200, obs, curve, log_acc)
    assert not torch.equal(w.detach(), before), "the kernel ran"
    for name, (big, _) in bufs.items():
        assert torch.all(big[K:] == sentinel), name
    assert torch.all(curve_big[K:] == sentinel) and torch.all(log_big[K:] == sentinel)


def test_a_simd_build_the_cpu_lacks_is_refused_by_name():
    lib = _build.load()
    with pytest.raises(ValueError, match=r"Invalid simd value: 'neon' \(expected True, False or one of generic"):
        _simd_isa(lib, "_f32", "neon")


# Q-learning and JSJ: the crawler in lanes (the same vector code as SGA's), the table learners lane by lane
TABLE_LEARNERS = {"q": ("table",), "jsj": ("k_xa", "k_x", "beta_xa", "beta_x", "q", "v", "weights", "reward_mean")}
TABLE_SETTINGS = [("q", 4), ("q", "continuous"), ("jsj", 3)]


def _table_setup(learner, K, observation, dtype, seed, simd=True):
    cfg = Config.from_flat(learner=learner, observation=observation, trials=K, dtype=str(dtype).split(".")[-1],
                           seed=seed)
    env = Crawler(K, observation=observation, dtype=dtype, seed=seed)
    obs, _ = env.reset()
    l = make_learner(cfg, env, torch.device("cpu"))
    from torchsga.fast import fused_engine

    return env, l, obs, fused_engine(env, l, simd=simd)


def _table_run(learner, setup, n):
    env, l, obs, engine = setup
    K = l.n_trials
    curve, log_acc = BinnedCurve(40, K), torch.zeros(K, dtype=F64)
    rewards = engine.advance(n, obs, curve, log_acc, return_rewards=True)
    st = env.state
    out = {"theta": st.theta, "body_x": st.body_x, "steps": st.steps, "rng": engine.rng, "obs": obs,
           "log_acc": log_acc, "curve": curve.values()[1].T, "curve_acc": curve.accumulator, "rewards": rewards.T,
           **{name: getattr(l, name) for name in TABLE_LEARNERS[learner]}}
    return {k: v.clone() for k, v in out.items()}


def _table_copy_rows(learner, dst, src, rows):
    (env_d, l_d, o_d, e_d), (env_s, l_s, o_s, e_s) = dst, src
    env_d._state = CrawlerState(*(t[rows].clone() for t in env_s.state))
    o_d.copy_(o_s[rows])
    e_d.rng.copy_(e_s.rng[rows])
    for name in TABLE_LEARNERS[learner]:
        getattr(l_d, name).copy_(getattr(l_s, name)[rows])


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("learner, observation", TABLE_SETTINGS)
def test_q_and_jsj_trials_get_the_same_bits_in_any_lane_group_and_k(learner, observation, dtype):
    """Q-learning and JSJ kernels (groups of lanes, the last one partly idle): a 37-trial run that
    has learned for 150 steps, its rows copied into a 20-trial run in reverse order (each trial in
    another lane and group, K no multiple of the lane count): equal bits in every output and every
    table row for the next 250 steps."""
    big = _table_setup(learner, 37, observation, dtype, seed=3)
    assert big[3].lanes > 1
    _table_run(learner, big, 150)  # tables, angles and streams away from their start
    small = _table_setup(learner, 20, observation, dtype, seed=99)  # other seed: every row is overwritten
    rows = torch.arange(36, 16, -1)
    _table_copy_rows(learner, small, big, rows)
    small[1].step = big[1].step  # the schedules' step count (temperature, rbar)
    out_big, out_small = _table_run(learner, big, 250), _table_run(learner, small, 250)
    assert (out_big["rewards"] != 0).float().mean() > 0.1, "the trajectories include contact"
    for key, value in out_small.items():
        assert torch.equal(value, out_big[key][rows]), key


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("learner, observation", TABLE_SETTINGS)
def test_q_and_jsj_give_the_same_bits_in_every_instruction_set_build(learner, observation, dtype):
    """Q-learning and JSJ on the one-lane, generic, AVX2 and AVX-512 builds (those this CPU runs):
    identical outputs and tables."""
    outs = {}
    for isa in [False, *_isas(dtype)]:
        setup = _table_setup(learner, 21, observation, dtype, seed=3, simd=isa)
        assert setup[3].isa == (isa or "one") and (setup[3].lanes == 1) == (isa is False)
        outs[isa] = _table_run(learner, setup, 280)
    assert (outs[False]["rewards"] != 0).float().mean() > 0.1, "the trajectories include contact"
    for isa, out in outs.items():
        for key, value in out.items():
            assert torch.equal(value, outs[False][key]), (isa, key)
