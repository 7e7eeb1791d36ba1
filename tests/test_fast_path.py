"""The fused fast path computes what the general path computes."""

import math

import pytest
import torch

from envs import Crawler
from envs._crawler_core import CrawlerState, env_step
from torchsga import BernoulliPolicy, SGAOptimizer
from torchsga.experiment import Config, Runner, run
from torchsga.experiment.curve import BinnedCurve
from torchsga.fast import FusedSGACrawler, NotApplicable
from torchsga.learners import SGALearner
from torchsga.stats import welch_ci

F64 = torch.float64


def _draws(n, K, seed, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, K, 4, generator=g, dtype=dtype)
    z = torch.randn(n, K, 2, generator=g, dtype=dtype)
    return torch.cat([u, z], dim=-1)  # policy u1, u2, motor u1, u2, sensor z1, z2


def _general_path_on_draws(env, learner, obs, draws):
    """The general path, fed the given draws: BernoulliPolicy + autograd + SGAOptimizer on the
    env's pure functional core."""
    policy, opt = learner.policy, learner.optimizer
    state, rewards = env.state, []
    for t in range(draws.shape[0]):
        dist = policy(obs)
        y = (draws[t, :, 0:2] < dist.base_dist.probs).to(obs.dtype)
        opt.zero_grad()
        dist.log_prob(y).sum().backward()
        state, obs, reward, *_ = env_step(env.params, state, y, draws[t, :, 2:4], draws[t, :, 4:6])
        opt.step(reward=reward)
        rewards.append(reward)
    return state, obs, torch.stack(rewards)


@pytest.mark.parametrize("observation, baseline", [(4, 0.01), (8, "running"), ("continuous", 0.01),
                                                   ("continuous", "running")])
def test_fused_kernel_equals_general_path_on_the_same_draws(observation, baseline):
    K, n = 16, 400
    envs_, learners, obs = [], [], []
    for _ in range(2):
        env = Crawler(K, observation=observation, dtype=F64, seed=3)
        o, _ = env.reset()
        learner = SGALearner.bernoulli(env.obs_dim, K, baseline=baseline, init_scale=1.0, seed=4, dtype=F64)
        envs_.append(env), learners.append(learner), obs.append(o)
    draws = _draws(n, K, seed=5)
    state_g, obs_g, rewards_g = _general_path_on_draws(envs_[0], learners[0], obs[0], draws)
    engine = FusedSGACrawler(envs_[1], learners[1])
    curve, log_acc = BinnedCurve(50, K), torch.zeros(K, dtype=F64)
    rewards_f = engine.advance(n, obs[1], curve, log_acc, draws=draws, return_rewards=True)
    tol = dict(atol=1e-9, rtol=0)
    assert (rewards_g != 0).float().mean() > 0.1, "the trajectories include contact"
    assert torch.allclose(rewards_f, rewards_g, **tol)
    assert torch.allclose(envs_[1].state.theta, state_g.theta, **tol)
    assert torch.allclose(envs_[1].state.body_x, state_g.body_x, **tol)
    assert torch.equal(envs_[1].state.steps, state_g.steps)
    assert torch.allclose(obs[1], obs_g, **tol)
    w_g, w_f = learners[0].policy.weight, learners[1].policy.weight
    assert torch.allclose(w_f, w_g, **tol) and not torch.allclose(w_g, w_g.new_zeros(()).expand_as(w_g), atol=0.1)
    d_g = learners[0].optimizer.state[w_g]["trace"]
    assert torch.allclose(learners[1].optimizer.state[w_f]["trace"], d_g, **tol)
    if baseline == "running":
        s_g, s_f = learners[0].optimizer.state[w_g], learners[1].optimizer.state[w_f]
        assert torch.allclose(s_f["reward_mean"], s_g["reward_mean"], **tol) and s_f["reward_count"] == n
    # curves: bins of 50 steps, and the log accumulator
    ends, bins = curve.values()
    assert ends.tolist() == list(range(50, n + 1, 50))
    assert torch.allclose(bins, rewards_g.view(n // 50, 50, K).mean(1), atol=1e-9)
    assert torch.allclose(log_acc, rewards_g.sum(0), atol=1e-9)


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
        engine = FusedSGACrawler(env, learner, flush_denormals=flush)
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


def _general_baseline_on_draws(env, learner, obs, draws):
    """Q-learning or JSJ through their general learn/act, fed the given draws (the action uniform
    replaces the learner's generator) on the env's pure functional core."""
    state, rewards = env.state, []
    for t in range(draws.shape[0]):
        probs = learner.action_probs(obs)
        a = (draws[t, :, :1] >= probs.cumsum(-1)).sum(-1).clamp(max=3)
        # what act() stores for learn(), with the action from the given uniform
        learner._last = (learner._features(obs), a) if hasattr(learner, "_features") else (learner._cells(obs), a)
        bits = torch.stack((a >> 1, a & 1), -1)
        state, obs, reward, *_ = env_step(env.params, state, bits, draws[t, :, 2:4], draws[t, :, 4:6])
        learner.learn(reward, obs)
        rewards.append(reward)
    return state, obs, torch.stack(rewards)


@pytest.mark.parametrize("learner, observation", [("q", 4), ("q", "continuous"), ("jsj", 3), ("jsj", 8)])
def test_fused_baselines_equal_their_general_path_on_the_same_draws(learner, observation):
    from torchsga.experiment.factory import make_learner
    from torchsga.fast import fused_engine

    K, n = 12, 400
    cfg = Config.from_flat(learner=learner, observation=observation, trials=K, dtype="float64")
    pairs = []
    for _ in range(2):
        env = Crawler(K, observation=observation, dtype=F64, seed=3)
        o, _ = env.reset()
        pairs.append((env, make_learner(cfg, env, torch.device("cpu")), o))
    draws = _draws(n, K, seed=6)
    (env_g, l_g, o_g), (env_f, l_f, o_f) = pairs
    state_g, obs_g, rewards_g = _general_baseline_on_draws(env_g, l_g, o_g, draws)
    engine = fused_engine(env_f, l_f)
    curve = BinnedCurve(100, K)
    rewards_f = engine.advance(n, o_f, curve, torch.zeros(K, dtype=F64), draws=draws, return_rewards=True)
    tol = dict(atol=1e-9, rtol=0)
    assert (rewards_g != 0).float().mean() > 0.1
    assert torch.allclose(rewards_f, rewards_g, **tol)
    assert torch.allclose(env_f.state.theta, state_g.theta, **tol) and torch.allclose(o_f, obs_g, **tol)
    assert l_f.step == l_g.step == n
    for key, value in l_g.parameters_per_trial().items():
        assert torch.allclose(l_f.parameters_per_trial()[key], value, **tol), key
    if learner == "jsj":
        for key in ("k_xa", "k_x", "beta_xa", "beta_x", "reward_mean"):
            assert torch.allclose(getattr(l_f, key).double(), getattr(l_g, key).double(), **tol), key
    # the learner goes on through its general act/learn from the state the kernel left
    l_f.act(o_f)
    l_f.learn(torch.zeros(K, dtype=F64), o_f)
    assert l_f.step == n + 1


@pytest.mark.parametrize("m", [2, 3])
def test_fused_kernel_with_a_history_window_equals_the_general_path(m):
    from envs.history import HistoryWindow

    K, n = 10, 300
    pairs = []
    for _ in range(2):
        env = HistoryWindow(Crawler(K, observation=3, dtype=F64, seed=3), m)
        o, _ = env.reset()
        pairs.append((env, SGALearner.bernoulli(env.obs_dim, K, init_scale=1.0, seed=4, dtype=F64), o))
    (env_g, l_g, o_g), (env_f, l_f, o_f) = pairs
    assert o_g.shape == (K, 9 * m) and torch.equal(o_g.sum(-1), torch.full((K,), float(m), dtype=F64))
    draws = _draws(n, K, seed=8)
    # the general path on the same draws, through the window's own bookkeeping
    rewards_g = []
    for t in range(n):
        dist = l_g.policy(o_g)
        y = (draws[t, :, 0:2] < dist.base_dist.probs).to(F64)
        l_g.optimizer.zero_grad()
        dist.log_prob(y).sum().backward()
        state, obs1, reward, *_ = env_step(env_g.params, env_g.env.state, y, draws[t, :, 2:4], draws[t, :, 4:6])
        env_g.env._state = state
        env_g._window = torch.cat([obs1.unsqueeze(1), env_g._window[:, :-1]], dim=1)
        o_g = env_g._obs()
        l_g.optimizer.step(reward=reward)
        rewards_g.append(reward)
    engine = FusedSGACrawler(env_f, l_f)
    rewards_f = engine.advance(n, o_f, BinnedCurve(100, K), torch.zeros(K, dtype=F64), draws=draws, return_rewards=True)
    assert torch.allclose(rewards_f, torch.stack(rewards_g), atol=1e-9, rtol=0)
    assert torch.allclose(l_f.policy.weight, l_g.policy.weight, atol=1e-9, rtol=0)
    assert torch.equal(o_f, o_g) and torch.equal(env_f._window, env_g._window)
