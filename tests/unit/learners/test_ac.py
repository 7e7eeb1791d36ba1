"""The actor-critic learner ``ac``: its TD errors, traces and actor update against hand computations in
float64, per-agent settings, an exact resume, and a short crawler run that beats a random policy."""

import math

import pytest
import torch

from torchsga import envs
from torchsga.experiment import Config, RunInterrupted, run
from torchsga.learners import ACLearner
from torchsga.learners.registry import learner_spec

F64 = torch.float64

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")


class _Bits:
    """A draw source whose uniforms are 0 or 1 by a fixed script, so every Bernoulli bit is known:
    ``u = 0`` draws ``y = 1`` and ``u = 1`` draws ``y = 0``."""

    def __init__(self, bits):
        self.bits, self.t = bits, 0

    def uniform(self, shape):
        y = torch.tensor(self.bits[self.t], dtype=F64)
        self.t += 1
        assert tuple(y.shape) == tuple(shape)
        return 1.0 - y

    def normal(self, shape):
        raise AssertionError("no normal draws expected")


def _one_hot(rows, n=3):
    x = torch.zeros(len(rows), n, dtype=F64)
    x[torch.arange(len(rows)), torch.tensor(rows)] = 1.0
    return x


def _dot(a, b):
    return sum(x * y for x, y in zip(a, b))


GAMMA, LAM_C, LAM_A, LR_C, LR_A = 0.9, 0.5, 0.8, 0.25, 0.5


def _learner(bits):
    learner = ACLearner.bernoulli(3, 2, n_outputs=2, seed=0, dtype=F64, draws=_Bits(bits), actor_lr=LR_A,
                                  critic_lr=LR_C, gamma=GAMMA, actor_lambda=LAM_A, critic_lambda=LAM_C)
    with torch.no_grad():
        learner.critic.weight.copy_(torch.tensor([[0.1, -0.2, 0.3], [0.4, 0.0, -0.5]], dtype=F64).unsqueeze(-1))
    return learner


def test_td_errors_critic_and_traces_equal_hand_computations_with_termination_and_truncation():
    # three steps of two agents on one-hot inputs; step 2 ends agent 0's episode by termination
    # (no bootstrap) and agent 1's by truncation (bootstrap from the final observation, cell 0, whose
    # value is nonzero then: dropping the bootstrap on truncation fails this test)
    cells = [[0, 1], [1, 2], [2, 0], [0, 0]]  # x_t per agent; row 2's next for agent 1 is its final obs
    rewards = [[1.0, 0.5], [-1.0, 2.0], [0.25, 0.0]]
    terminated = [[False, False], [True, False], [False, False]]
    truncated = [[False, False], [False, True], [False, False]]
    learner = _learner([[[0, 1], [1, 1]], [[1, 0], [0, 0]], [[1, 1], [0, 1]]])
    u = [[0.1, -0.2, 0.3], [0.4, 0.0, -0.5]]
    z = [[0.0] * 3, [0.0] * 3]
    for t in range(3):
        x, x_next = _one_hot(cells[t]), _one_hot(cells[t + 1])
        learner.act(x)
        learner.learn(torch.tensor(rewards[t], dtype=F64), x_next, torch.tensor(terminated[t]),
                      torch.tensor(truncated[t]))
        for k in range(2):
            xk, nk = x[k].tolist(), x_next[k].tolist()
            boot = 0.0 if terminated[t][k] else GAMMA * _dot(u[k], nk)
            delta = rewards[t][k] + boot - _dot(u[k], xk)
            assert learner.delta[k].item() == pytest.approx(delta, abs=1e-14), (t, k)
            z[k] = [GAMMA * LAM_C * zi + xi for zi, xi in zip(z[k], xk)]
            u[k] = [ui + LR_C * delta * zi for ui, zi in zip(u[k], z[k])]
            if terminated[t][k] or truncated[t][k]:
                z[k] = [0.0] * 3
        trace = learner.critic_optimizer.state[learner.critic.weight]["trace"].squeeze(-1)
        assert torch.allclose(trace, torch.tensor(z, dtype=F64), rtol=0, atol=1e-14), t
        assert torch.allclose(learner.critic.weight.squeeze(-1), torch.tensor(u, dtype=F64), rtol=0, atol=1e-14), t
        actor_trace = learner.actor_optimizer.state[learner.policy.weight]["trace"]
        assert (actor_trace.abs().sum() == 0) == (t == 1), t  # both episodes ended at step 2: both traces reset


def test_the_actors_update_is_x_i_times_y_j_minus_f_j_in_its_trace_times_delta():
    bits = [[[1, 0], [0, 1]], [[1, 1], [0, 0]]]
    learner = _learner(bits)
    w = learner.policy.weight.detach().clone()  # [K, 3, 2]
    z = torch.zeros_like(w)
    cells = [[0, 2], [1, 2], [2, 1]]
    for t in range(2):
        x, x_next = _one_hot(cells[t]), _one_hot(cells[t + 1])
        f = torch.sigmoid(torch.einsum("ki,kij->kj", x, w))
        y = torch.tensor(bits[t], dtype=F64)
        action = learner.act(x)
        assert torch.equal(action, y)
        learner.learn(torch.tensor([1.0, -0.5], dtype=F64), x_next)
        e = x.unsqueeze(-1) * (y - f).unsqueeze(1)  # x_i (y_j - f_j)
        z = GAMMA * LAM_A * z + e
        w = w + LR_A * learner.delta.view(2, 1, 1) * z
        assert torch.allclose(learner.policy.weight, w, rtol=0, atol=1e-14), t
        trace = learner.actor_optimizer.state[learner.policy.weight]["trace"]
        assert torch.allclose(trace, z, rtol=0, atol=1e-14), t
    assert float(z.abs().sum()) > 0.1  # the actor moved


def _crawl(learner, steps, seed, first_index=0):
    """Drive ``learner`` on the crawler at 4 cells (env ``i`` is trial ``first_index + i``, the same
    in any batch); its weights afterwards."""
    env = envs.make("crawler", learner.n_trials, seed=seed, observation=2, dtype=F64, first_index=first_index)
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        obs_next, reward, terminated, truncated, _ = env.step(learner.act(obs))
        learner.learn(reward, obs_next, terminated, truncated)
        obs = obs_next
    return learner.parameters_per_trial()


def test_per_agent_settings_row_k_equals_a_run_with_that_setting_alone():
    values = dict(actor_lr=[0.2, 0.6, 1.0], critic_lr=[0.05, 0.1, 0.3], gamma=[0.8, 0.9, 0.95],
                  actor_lambda=[0.0, 0.5, 0.9], critic_lambda=[0.3, 0.0, 0.7])
    batch = ACLearner.bernoulli(4, 3, seed=5, dtype=F64, **{k: torch.tensor(v, dtype=F64) for k, v in values.items()})
    together = _crawl(batch, 60, seed=7)
    for k in range(3):
        alone = ACLearner.bernoulli(4, 1, seed=5, first_index=k, dtype=F64, **{n: v[k] for n, v in values.items()})
        one = _crawl(alone, 60, seed=7, first_index=k)
        for name, p in together.items():
            assert torch.allclose(p[k], one[name][0], rtol=0, atol=1e-12), (name, k)
    assert not torch.allclose(together["critic.weight"][0], together["critic.weight"][1])


@pytest.mark.parametrize("observation, trials, steps, cut", [(2, 2, 400, 200), ("continuous", 4, 600, 300)])
def test_a_resumed_run_equals_the_uninterrupted_one(tmp_path, observation, trials, steps, cut):
    """Both runs take ac's C kernel on the crawler; the resumed one ends with the same curve, weights,
    traces, body positions and final level, from a checkpoint cut at step ``cut``."""
    common = dict(learner="ac", observation=observation, trials=trials, steps=steps, log_interval=100,
                  curve_bin=100, summary_window=100, progress=False, hist_interval=0)
    full = run(Config.from_flat(**common, logdir=str(tmp_path / "full"), run_name="a"))
    assert full.runner.path == "fused"

    def stop_at_cut(runner, rec):
        if runner.step == cut:
            raise KeyboardInterrupt

    with pytest.raises(RunInterrupted) as info:
        run(Config.from_flat(**common, logdir=str(tmp_path / "part"), run_name="b"), on_interval=stop_at_cut)
    assert info.value.step == cut and info.value.checkpoint.is_file()
    resumed = run(Config.from_flat(**common, logdir=str(tmp_path / "part"), resume=str(info.value.checkpoint)))
    assert resumed.runner.path == "fused"
    assert torch.equal(full.curve, resumed.curve)
    a, b = full.runner.learner, resumed.runner.learner
    pa, pb = a.parameters_per_trial(), b.parameters_per_trial()
    assert pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)
    for opt_a, opt_b, p_a, p_b in ((a.actor_optimizer, b.actor_optimizer, a.policy.weight, b.policy.weight),
                                   (a.critic_optimizer, b.critic_optimizer, a.critic.weight, b.critic.weight)):
        assert torch.equal(opt_a.state[p_a]["trace"], opt_b.state[p_b]["trace"])
    assert torch.equal(full.runner.env.body_x, resumed.runner.env.body_x)
    assert full.final_mean == resumed.final_mean


def test_a_short_crawler_run_beats_a_random_policy_by_its_confidence_intervals():
    # actor_lr=0 keeps the initial, near-uniform policy: the random baseline, in the same batch
    cfg = Config.from_flat(learner="ac", trials=8, steps=1500, seed=3, sweep="ac.actor_lr=0,0.1", progress=False,
                           log_interval=1500, summary_window=500, hist_interval=0)
    table = run(cfg, log=False).sweep
    (random, learned), (ci_random, ci_learned) = table.final.tolist(), table.final_ci.tolist()
    assert abs(random) < ci_random + 0.1  # a random policy crawls nowhere on average
    assert learned - ci_learned > random + ci_random, (learned, ci_learned, random, ci_random)
    assert math.isfinite(learned)


def test_the_memory_estimate_counts_a_categorical_policys_logits():
    memory = learner_spec("ac").memory
    config = Config.from_flat(learner="ac")
    four, three = memory(config, 10, 4, None), memory(config, 10, 3, None)
    assert four == (3 * 10 * 2 + 2 * 10) * 4  # 4 actions: the paper's 2 Bernoulli units
    assert three == (3 * 10 * 3 + 2 * 10) * 4  # 3 actions: a categorical policy's 3 logits
