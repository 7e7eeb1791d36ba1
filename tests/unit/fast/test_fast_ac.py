"""The actor-critic kernel (ac_crawler_run) in lanes: each trial's numbers depend on its own state and
stream only, whatever K, lane, group, lane count or instruction set. (tests/integration/test_fast_path.py
compares it with ACLearner on identical draws; tests/unit/learners/test_ac.py resumes a run through it
from a checkpoint bit for bit.)"""

import pytest
import torch

from torchsga.envs import Crawler
from torchsga.envs._crawler_core import CrawlerState
from torchsga.envs.history import HistoryWindow
from torchsga.experiment import Config
from torchsga.experiment.curve import BinnedCurve
from torchsga.experiment.factory import make_learner
from torchsga.fast import fused_engine
from torchsga.fast import _build
from torchsga.fast.engine import SIMD_ISAS, FusedACCrawler, NotApplicable, _simd_isa

F64 = torch.float64
SETTINGS = [(4, 1), ("continuous", 1), (3, 2)]  # cells, continuous input, a history window of cells


def _setup(K, observation, m, dtype, seed, simd=True):
    cfg = Config.from_flat(learner="ac", observation=observation, trials=K, dtype=str(dtype).split(".")[-1],
                           history=m, seed=seed)
    env = Crawler(K, observation=observation, dtype=dtype, seed=seed)
    env = HistoryWindow(env, m) if m > 1 else env
    obs, _ = env.reset()
    learner = make_learner(cfg, env, torch.device("cpu"))
    engine = fused_engine(env, learner, "ac", simd=simd)
    assert isinstance(engine, FusedACCrawler)
    return env, learner, obs, engine


def _isas(dtype):
    """The instruction-set builds this CPU runs and the library holds."""
    lib, suffix = _build.load(), "_f32" if dtype == torch.float32 else "_f64"
    out = []
    for isa in SIMD_ISAS:
        try:
            if _simd_isa(lib, suffix, isa) == isa:
                out.append(isa)
        except ValueError:
            pass
    return out


def _base(env):
    return env.env if isinstance(env, HistoryWindow) else env


def _learner_tensors(learner):
    w, u = learner.policy.weight, learner.critic.weight
    return {"weight": w.data, "trace": learner.actor_optimizer.state[w]["trace"], "critic": u.data,
            "critic_trace": learner.critic_optimizer.state[u]["trace"], "delta": learner.delta}


def _run(setup, n):
    env, learner, obs, engine = setup
    K = learner.n_trials
    curve, log_acc = BinnedCurve(40, K), torch.zeros(K, dtype=F64)
    rewards = engine.advance(n, obs, curve, log_acc, return_rewards=True)
    st = _base(env).state
    out = {"theta": st.theta, "body_x": st.body_x, "steps": st.steps, "rng": engine.rng, "obs": obs,
           "log_acc": log_acc, "curve": curve.values()[1].T, "curve_acc": curve.accumulator, "rewards": rewards.T,
           **_learner_tensors(learner)}
    return {k: v.clone() for k, v in out.items()}


def _copy_rows(dst, src, rows):
    (env_d, l_d, o_d, e_d), (env_s, l_s, o_s, e_s) = dst, src
    _base(env_d)._state = CrawlerState(*(t[rows].clone() for t in _base(env_s).state))
    if isinstance(env_d, HistoryWindow):
        env_d.window.copy_(env_s.window[rows])
    o_d.copy_(o_s[rows])
    e_d.rng.copy_(e_s.rng[rows])
    e_d._learner_args(0)  # the traces and the TD error, created as the first call creates them
    for name, t in _learner_tensors(l_d).items():
        t.copy_(_learner_tensors(l_s)[name][rows])


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("observation, m", SETTINGS)
def test_ac_trials_get_the_same_bits_in_any_lane_group_and_k(observation, m, dtype):
    """A 37-trial run that has learned for 150 steps, its rows copied into a 20-trial run in reverse
    order (each trial in another lane and group, K no multiple of the lane count): equal bits in
    every output, weight, trace and TD error for the next 250 steps."""
    big = _setup(37, observation, m, dtype, seed=3)
    assert big[3].lanes > 1
    _run(big, 150)  # weights, traces, angles and streams away from their start
    small = _setup(20, observation, m, dtype, seed=99)  # other seed: every row is overwritten
    rows = torch.arange(36, 16, -1)
    _copy_rows(small, big, rows)
    out_big, out_small = _run(big, 250), _run(small, 250)
    assert (out_big["rewards"] != 0).float().mean() > 0.1, "the trajectories include contact"
    assert (out_big["critic"] != 0).float().mean() > 0.1, "the critic learned"
    for key, value in out_small.items():
        assert torch.equal(value, out_big[key][rows]), key


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("observation, m", SETTINGS)
def test_ac_gives_the_same_bits_in_every_instruction_set_build(observation, m, dtype):
    """The one-lane, generic, AVX2 and AVX-512 builds (those this CPU runs): identical outputs."""
    outs = {}
    for isa in [False, *_isas(dtype)]:
        setup = _setup(21, observation, m, dtype, seed=3, simd=isa)
        assert setup[3].isa == (isa or "one") and (setup[3].lanes == 1) == (isa is False)
        outs[isa] = _run(setup, 280)
    assert (outs[False]["rewards"] != 0).float().mean() > 0.1, "the trajectories include contact"
    for isa, out in outs.items():
        for key, value in out.items():
            assert torch.equal(value, outs[False][key]), (isa, key)


def test_ac_kernel_refuses_what_it_does_not_run():
    env = Crawler(4, observation=4, seed=0)
    env.reset()
    learner = make_learner(Config.from_flat(learner="ac", observation=4, trials=4, **{"ac.kappa": 2.0}), env, torch.device("cpu"))
    with pytest.raises(NotApplicable, match=r"without the overshooting bound"):
        FusedACCrawler(env, learner)
    learner = make_learner(Config.from_flat(learner="ac", observation=4, trials=4), env, torch.device("cpu"))
    learner.actor_optimizer.param_groups[0]["gamma"] = 0.5
    with pytest.raises(NotApplicable, match=r"actor's and the critic's gamma equal"):
        FusedACCrawler(env, learner)
