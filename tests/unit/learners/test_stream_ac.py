"""Stream AC(lambda) in shared mode: TD errors and updates against hand computations in float64
(termination, truncation, per-environment trace resets), each part of the recipe switched on and
off, resume bit-exactness, and a short CartPole run against a random policy."""

import io
import math

import numpy as np
import pytest
import torch
from torch.distributions import Categorical

from torchsga.learners import StreamACLearner
from torchsga.learners.stream_ac import RunningMeanVar, sparse_init_
from torchsga.policies import AgentLinear

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

F64 = torch.float64
PLAIN = dict(obs_norm=False, reward_scale=False, layer_norm=False, sparsity=0.0, entropy_coef=0.0,
             kappa_actor=None, kappa_critic=None, combine="mean")


def _linear(N=3, obs_dim=2, num_actions=3, **kw):
    """A linear actor and critic (no hidden layer), float64, the recipe off unless ``kw`` turns it on."""
    opts = {**PLAIN, "hidden_sizes": (), "gamma": 0.9, "lambda_": 0.5, "actor_lr": 0.3, "critic_lr": 0.2, **kw}
    return StreamACLearner(obs_dim, N, num_actions=num_actions, init_seed=1, seed=2, dtype=F64, **opts)


def _layers(net):
    return [m for m in net.modules() if isinstance(m, AgentLinear)]


def _v(learner, x):
    (layer,) = _layers(learner.critic)
    return x @ layer.weight.squeeze(-1) + layer.bias


def test_td_errors_and_the_first_update_equal_hand_computations_with_termination_and_truncation():
    """env 0 continues, env 1 terminates (no bootstrap), env 2 is truncated (bootstrap from its
    final observation): delta, the critic's and the actor's mean updates, by hand."""
    gamma, ac_lr, cr_lr = 0.9, 0.3, 0.2
    learner = _linear()
    crit, act = _layers(learner.critic)[0], _layers(learner.actor)[0]
    with torch.no_grad():
        crit.weight.copy_(torch.tensor([[0.5], [-1.0]], dtype=F64))
        crit.bias.fill_(0.25)
    obs = torch.tensor([[1.0, 2.0], [0.5, -1.0], [-2.0, 0.0]], dtype=F64)
    nxt = torch.tensor([[3.0, 1.0], [4.0, 4.0], [1.0, -3.0]], dtype=F64)
    reward = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    term, trunc = torch.tensor([False, True, False]), torch.tensor([False, False, True])
    w0, b0, aw0, ab0 = (t.detach().clone() for t in (crit.weight, crit.bias, act.weight, act.bias))
    action = learner.act(obs)
    probs = torch.softmax(obs @ aw0 + ab0, -1)
    learner.learn(reward, nxt, term, trunc)

    v = lambda x: float(x @ w0.squeeze(-1) + b0)  # noqa: E731
    want = torch.tensor([1.0 + gamma * v(nxt[0]) - v(obs[0]),
                         -2.0 - v(obs[1]),  # terminated: no bootstrap
                         0.5 + gamma * v(nxt[2]) - v(obs[2])], dtype=F64)  # truncated: bootstraps from final obs
    assert torch.allclose(learner.last_delta, want, atol=1e-12, rtol=0)
    assert want[2] != 0.5 - v(obs[2])  # the bootstrap term matters in this case
    # critic: z_n = grad v(x_n) = (x_n, 1); w += lr * mean_n delta_n z_n
    assert torch.allclose(crit.weight.squeeze(-1), w0.squeeze(-1) + cr_lr * (want[:, None] * obs).mean(0), atol=1e-12)
    assert torch.allclose(crit.bias, b0 + cr_lr * want.mean(), atol=1e-12)
    # actor: z_n = x_n (onehot(a_n) - softmax(x_n W + b))
    score = torch.nn.functional.one_hot(action, 3).to(F64) - probs
    step = (want[:, None, None] * obs[:, :, None] * score[:, None, :]).mean(0)
    assert torch.allclose(act.weight, aw0 + ac_lr * step, atol=1e-12)
    assert torch.allclose(act.bias, ab0 + ac_lr * (want[:, None] * score).mean(0), atol=1e-12)


def test_traces_reset_per_environment_at_episode_ends_and_decay_by_gamma_lambda_elsewhere():
    learner = _linear(critic_lr=0.0, actor_lr=0.0)  # weights fixed: the traces are sums of known gradients
    gl = 0.9 * 0.5
    obs = [torch.randn(3, 2, dtype=F64, generator=torch.Generator().manual_seed(s)) for s in range(3)]
    learner.act(obs[0])
    learner.learn(torch.zeros(3, dtype=F64), obs[1], torch.tensor([False, True, False]), torch.tensor([False, False, True]))
    crit = _layers(learner.critic)[0]
    trace = learner.critic_opt.state[crit.weight]["trace"]  # [N, in, 1]
    assert torch.equal(trace[1:], torch.zeros_like(trace[1:]))  # envs 1 and 2 ended: zeroed after the step
    assert torch.allclose(trace[0].squeeze(-1), obs[0][0], atol=1e-15)
    learner.act(obs[1])
    learner.learn(torch.zeros(3, dtype=F64), obs[2], torch.tensor([False, False, False]), None)
    want = torch.stack([gl * obs[0][0] + obs[1][0], obs[1][1], obs[1][2]])
    assert torch.allclose(trace.squeeze(-1), want, atol=1e-14)
    assert torch.allclose(learner.critic_opt.state[crit.bias]["trace"].squeeze(-1), torch.tensor([1 + gl, 1.0, 1.0], dtype=F64))


def test_the_entropy_term_adds_beta_sign_delta_times_the_entropy_gradient():
    beta, lr = 0.07, 0.3
    obs = torch.tensor([[1.0, 2.0], [0.5, -1.0], [-2.0, 0.0]], dtype=F64)
    nxt = obs.flip(0)
    reward = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    runs = {}
    for coef in (0.0, beta):
        learner = _linear(entropy_coef=coef)
        act = _layers(learner.actor)[0]
        w0 = act.weight.clone()
        learner.act(obs)
        learner.learn(reward, nxt)
        runs[coef] = (act.weight - w0, learner.last_delta, w0, act.bias.detach().clone())
    diff = runs[beta][0] - runs[0.0][0]
    delta, w0 = runs[beta][1], runs[beta][2]
    w = w0.clone().requires_grad_(True)
    grads = []
    for n in range(3):
        (g,) = torch.autograd.grad(Categorical(logits=obs[n] @ w + _layers(_linear().actor)[0].bias).entropy(), w)
        grads.append(g)
    want = lr * torch.stack([delta[n] * beta * torch.sign(delta[n]) * grads[n] for n in range(3)]).mean(0)
    assert diff.abs().max() > 1e-4
    assert torch.allclose(diff, want, atol=1e-12)


def test_the_bound_of_obgd_scales_each_environment_by_its_own_overshoot_and_sum_is_n_times_mean():
    kappa, lr = 2.0, 0.2
    obs = torch.tensor([[1.0, 2.0], [0.5, -1.0], [-2.0, 0.0]], dtype=F64)
    nxt = torch.tensor([[3.0, 1.0], [4.0, 4.0], [1.0, -3.0]], dtype=F64)
    reward = torch.tensor([5.0, -2.0, 0.5], dtype=F64)
    steps = {}
    for combine in ("mean", "sum"):
        learner = _linear(kappa_critic=kappa, critic_lr=lr, combine=combine)
        crit = _layers(learner.critic)[0]
        w0 = crit.weight.clone().squeeze(-1)
        learner.act(obs)
        learner.learn(reward, nxt)
        delta = learner.last_delta
        z = torch.cat([obs, torch.ones(3, 1, dtype=F64)], 1)  # grad of v: (x, 1)
        s = 1 / (delta.abs().clamp_min(1) * kappa * lr * z.abs().sum(1)).clamp_min(1)
        assert (s < 1).any() and (s == 1).any() or (s < 1).all()  # the bound acts on this case
        per_env = lr * (s * delta)[:, None] * obs
        want = per_env.mean(0) if combine == "mean" else per_env.sum(0)
        steps[combine] = crit.weight.squeeze(-1) - w0
        assert torch.allclose(steps[combine], want, atol=1e-12), combine
    assert torch.allclose(steps["sum"], 3 * steps["mean"], atol=1e-12)


def test_adaptive_switches_both_optimizers_to_adaptive_obgd():
    plain, adaptive = _linear(), _linear(adaptive=True)
    obs, nxt, r = torch.ones(3, 2, dtype=F64), torch.zeros(3, 2, dtype=F64), torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    for learner in (plain, adaptive):
        learner.act(obs)
        learner.learn(r, nxt)
    crit = _layers(adaptive.critic)[0]
    assert "second_moment" in adaptive.critic_opt.state[crit.weight]
    assert "second_moment" not in plain.critic_opt.state[_layers(plain.critic)[0].weight]
    assert all(g["adaptive"] for opt in (adaptive.actor_opt, adaptive.critic_opt) for g in opt.param_groups)


def test_running_mean_var_equals_numpys_on_the_same_data_in_any_batching():
    rng = np.random.default_rng(0)
    data = rng.normal(3.0, 2.0, size=(37, 4))
    stats = RunningMeanVar((4,))
    assert torch.equal(stats.var, torch.ones(4, dtype=F64))  # before two samples
    for lo, hi in ((0, 1), (1, 1), (1, 9), (9, 10), (10, 37)):
        stats.update(torch.from_numpy(data[lo:hi]))
    assert stats.count == 37
    np.testing.assert_allclose(stats.mean.numpy(), data.mean(0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(stats.var.numpy(), data.var(0, ddof=1), rtol=1e-12)


def test_observation_normalization_uses_every_observation_seen_and_is_off_when_switched_off():
    g = torch.Generator().manual_seed(3)
    seen = []
    on, off = _linear(obs_norm=True), _linear(obs_norm=False)
    obs = torch.randn(3, 2, dtype=F64, generator=g) * 5 + 2
    seen.append(obs)
    for t in range(4):
        on.act(obs), off.act(obs)
        assert torch.equal(off._x, obs)
        stats = torch.cat(seen).numpy()
        want = (obs.numpy() - stats.mean(0)) / np.sqrt((stats.var(0, ddof=1) if len(stats) > 1 else 1.0) + 1e-8)
        np.testing.assert_allclose(on._x.numpy(), want, atol=1e-12)
        nxt = torch.randn(3, 2, dtype=F64, generator=g) * 5 + 2
        done = torch.tensor([t == 1, False, t == 2])
        for learner in (on, off):
            learner.learn(torch.ones(3, dtype=F64), nxt, done, None)
        seen.append(nxt)
        obs = nxt.clone()
        obs[done] = torch.randn(int(done.sum()), 2, dtype=F64, generator=g)  # the reset observations
        seen.append(obs[done])
    assert off.obs_stats.count == 0
    assert on.obs_stats.count == sum(len(s) for s in seen) == 3 * 5 + 2  # 5 steps' rows and 2 resets


def test_reward_scaling_divides_by_the_running_std_of_the_discounted_return():
    """With the critic at zero, delta is the scaled reward: r / sqrt(var(u) + 1e-8), u_n <- gamma
    u_n + r_n over every environment and step, restarted where an episode ended."""
    gamma = 0.9
    learner = _linear(reward_scale=True)
    with torch.no_grad():
        for p in learner.critic.parameters():
            p.zero_()
    off = _linear(reward_scale=False, critic_lr=0.0)
    with torch.no_grad():
        for p in off.critic.parameters():
            p.zero_()
    learner.critic_opt.param_groups[0]["lr"] = 0.0  # the critic stays at zero
    g = torch.Generator().manual_seed(5)
    u, us = np.zeros(3), []
    for t in range(6):
        r = torch.randn(3, dtype=F64, generator=g) * 3
        done = torch.tensor([t == 2, t == 4, False])
        for lr_ in (learner, off):
            lr_.act(torch.zeros(3, 2, dtype=F64))
            lr_.learn(r, torch.zeros(3, 2, dtype=F64), done, None)
        u = gamma * u + r.numpy()
        us.extend(u)
        var = np.var(us, ddof=1) if len(us) > 1 else 1.0
        np.testing.assert_allclose(learner.last_delta.numpy(), r.numpy() / np.sqrt(var + 1e-8), rtol=1e-12)
        assert torch.equal(off.last_delta, r)  # off: the raw reward
        u[done.numpy()] = 0.0


def test_sparse_initialization_zeroes_that_fraction_of_each_units_inputs_and_the_biases():
    g = torch.Generator().manual_seed(0)
    layer = AgentLinear(40, 16, generator=g, dtype=F64)
    sparse_init_(layer, 0.9, g)
    zeros = (layer.weight == 0).sum(0)
    assert torch.equal(zeros, torch.full((16,), 36))  # ceil(0.9 * 40) of each unit's 40 inputs
    assert torch.equal(layer.bias, torch.zeros(16, dtype=F64))
    assert layer.weight.abs().max() <= 1 / math.sqrt(40)
    small = AgentLinear(4, 8, generator=g, dtype=F64)
    sparse_init_(small, 0.9, g)
    assert torch.equal((small.weight != 0).sum(0), torch.ones(8, dtype=torch.int64))  # one input kept per unit
    dense = StreamACLearner(4, 2, num_actions=2, sparsity=0.0, init_seed=0, dtype=F64)
    sparse = StreamACLearner(4, 2, num_actions=2, sparsity=0.9, init_seed=0, dtype=F64)
    frac = lambda net: sum(int((m.weight == 0).sum()) for m in _layers(net)) / sum(m.weight.numel() for m in _layers(net))  # noqa: E731,E501
    assert frac(dense.critic) == 0.0 and 0.85 < frac(sparse.critic) < 0.91


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_layer_norm_normalizes_each_hidden_layer_and_the_hand_written_row_grads_equal_autograd(kind):
    """The per-environment gradients of ln pi + c_n H (the actor) and of v (the critic), taken by
    hand through the layer norms and leaky ReLUs, equal one autograd pass per row."""
    space = dict(num_actions=3) if kind == "discrete" else dict(action_dim=2)
    with_ln = StreamACLearner(3, 4, hidden_sizes=(8, 8), layer_norm=True, init_seed=0, dtype=F64, sparsity=0.5,
                              **space)
    without = StreamACLearner(3, 4, hidden_sizes=(8, 8), layer_norm=False, init_seed=0, dtype=F64, **space)
    x = torch.randn(5, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    layer0 = _layers(with_ln.critic)[0]
    _, cache = with_ln.critic.forward_cached(x)
    h = cache[0][1]  # the first hidden layer after its norm, before the activation
    assert torch.allclose(h, torch.nn.functional.layer_norm(x @ layer0.weight + layer0.bias, (8,)), atol=1e-12)
    _, cache_off = without.critic.forward_cached(x)
    assert torch.equal(cache_off[0][1], x @ _layers(without.critic)[0].weight + _layers(without.critic)[0].bias)
    assert sum(p.numel() for p in with_ln.critic.parameters()) == sum(p.numel() for p in without.critic.parameters())
    action = with_ln.actor(x).sample()
    coef = torch.tensor([0.3, -0.3, 0.0, 0.3, -0.3], dtype=F64)
    for net, out_grad, fn in (
        (with_ln.actor.mlp, lambda y: with_ln.actor.output_grad(y, action, coef),
         lambda n: (lambda d: d.log_prob(action[n:n + 1]) + coef[n] * d.entropy())(with_ln.actor(x[n:n + 1]))),
        (with_ln.critic, lambda y: torch.ones_like(y), lambda n: with_ln.critic(x[n:n + 1])),
    ):
        y, cache = net.forward_cached(x)
        got = net.row_grads(cache, out_grad(y))
        for n in range(5):
            params = list(net.parameters())
            want = torch.autograd.grad(fn(n).sum(), params)
            for i, (g, w) in enumerate(zip(got, want)):
                assert torch.allclose(g[n], w, atol=1e-12), (kind, i, n)


def _drive(learner, start, steps, seed):
    """``steps`` act/learn rounds on a synthetic stream: observations, rewards and episode ends drawn
    from ``seed``; returns the actions."""
    g = torch.Generator().manual_seed(seed)
    actions, obs = [], start
    for _ in range(steps):
        actions.append(learner.act(obs))
        nxt = torch.randn(learner.num_envs, learner.obs_dim, generator=g)
        r = torch.randn(learner.num_envs, generator=g)
        term, trunc = torch.rand(learner.num_envs, generator=g) < 0.1, torch.rand(learner.num_envs, generator=g) < 0.05
        learner.learn(r, nxt, term, trunc)
        obs = torch.where((term | trunc)[:, None], torch.randn(nxt.shape, generator=g), nxt)
    return torch.stack(actions), obs


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_resume_from_a_state_dict_is_bit_exact(kind):
    space = dict(num_actions=3) if kind == "discrete" else dict(action_dim=2)
    make = lambda s: StreamACLearner(5, 4, hidden_sizes=(16, 16), init_seed=s, seed=s + 1, adaptive=kind == "continuous",  # noqa: E731,E501
                                     **space)
    ref = make(0)
    start = torch.randn(4, 5, generator=torch.Generator().manual_seed(9))
    a1, obs = _drive(ref, start, 30, seed=1)
    buf = io.BytesIO()
    torch.save(ref.state_dict(), buf)
    buf.seek(0)
    resumed = make(7)  # other weights and streams: the load replaces them all
    resumed.load_state_dict(torch.load(buf, weights_only=True))
    a_ref, _ = _drive(ref, obs, 30, seed=2)
    a_res, _ = _drive(resumed, obs, 30, seed=2)
    assert torch.equal(a_ref, a_res)
    for (name, p), q in zip(ref.parameters_per_trial().items(), resumed.parameters_per_trial().values()):
        assert torch.equal(p, q), name
    assert torch.equal(ref.obs_stats.m2, resumed.obs_stats.m2) and ref.return_stats.count == resumed.return_stats.count
    with pytest.raises(ValueError, match=r"Invalid state_dict: obs_stats mean"):
        bad = ref.state_dict()
        bad["obs_stats"]["mean"] = torch.zeros(3, dtype=F64)
        resumed.load_state_dict(bad)


def test_bad_arguments_are_refused_with_the_name_and_value():
    with pytest.raises(ValueError, match=r"num_actions/action_dim"):
        StreamACLearner(3, 2)
    with pytest.raises(ValueError, match=r"Invalid sparsity value: 1.0"):
        StreamACLearner(3, 2, num_actions=2, sparsity=1.0)
    with pytest.raises(ValueError, match=r"Invalid kappa_actor value: 0"):
        StreamACLearner(3, 2, num_actions=2, kappa_actor=0)
    with pytest.raises(ValueError, match=r"combine"):
        StreamACLearner(3, 2, num_actions=2, combine="max")
    learner = StreamACLearner(3, 2, num_actions=2)
    with pytest.raises(RuntimeError, match=r"learn\(\) called before act\(\)"):
        learner.learn(torch.zeros(2), torch.zeros(2, 3))


def _random_lengths(episodes, seed):
    """Episode lengths of a uniformly random policy on CartPole-v1 (the reference the learner must beat)."""
    gym = pytest.importorskip("gymnasium")
    env, rng, out = gym.make("CartPole-v1"), np.random.default_rng(seed), []
    for e in range(episodes):
        env.reset(seed=seed * 10_000 + e)
        n, done = 0, False
        while not done:
            _, _, term, trunc, _ = env.step(int(rng.integers(2)))
            n, done = n + 1, term or trunc
        out.append(n)
    return np.array(out, dtype=float)


@pytest.mark.slow
def test_a_short_cartpole_run_beats_a_random_policy_by_a_margin_derived_from_the_samples(tmp_path):
    """10,000 env steps with the defaults: the mean length of the last
    (up to 100) episodes exceeds a random policy's by more than 4 standard errors of the difference."""
    pytest.importorskip("gymnasium")
    from torchsga.experiment import Config, run

    cfg = Config.for_env("CartPole-v1", learner="stream_ac", steps=10_000, progress=False, logdir=str(tmp_path),
                         threads=1)
    result = run(cfg, log=False)
    learned = result.final_per_trial.double().numpy()
    rand = _random_lengths(200, seed=1)
    se = math.sqrt(learned.var(ddof=1) / len(learned) + rand.var(ddof=1) / len(rand))
    assert len(learned) >= 20 and 15 < rand.mean() < 30
    assert learned.mean() - rand.mean() > 4 * se, (learned.mean(), rand.mean(), se)


def test_the_registration_estimates_the_traces_memory_and_refuses_sga_only_shared_settings():
    from torchsga.experiment import Config, ConfigError
    from torchsga.learners import learner_spec

    spec = learner_spec("stream_ac")
    assert spec.modes == ("shared",) and spec.step_size == "stream_ac.critic_lr"
    cfg = Config.from_flat(env="CartPole-v1", learner="stream_ac", **{"stream_ac.hidden_sizes": "8,5"})
    built = StreamACLearner(4, 1, num_actions=2, hidden_sizes=(8, 5))
    weights = sum(p.numel() for net in (built.actor, built.critic) for p in net.parameters())
    assert spec.memory(cfg, 4, 2, None) == 4 * weights  # one float32 trace per weight and environment
    with pytest.raises(ConfigError, match=r"Invalid shared.entropy_coef value: 0.1 \(learner stream_ac"):
        Config.from_flat(env="CartPole-v1", learner="stream_ac", entropy_coef=0.1).validate()
