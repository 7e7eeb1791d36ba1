"""Evaluation during training (torchsga.experiment.callbacks.evaluate): the records and eval.csv at
the expected steps, training bit-identical with and without it, reproducible and resumable
evaluations, greedy actions, bad settings."""

from __future__ import annotations

import csv
import math

import pytest
import torch

from torchsga._primitives import TrialStreams
from torchsga.experiment import Config, ConfigError, run
from torchsga.experiment.callbacks import Evaluate
from torchsga.experiment.callbacks.evaluate import (EVAL_CSV_COLUMNS, choose_action, learner_actor, learner_policy,
                                                    play_episodes, policy_actor)
from torchsga.envs import Crawler
from torchsga.policies import BernoulliPolicy

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

CRAWLER = dict(trials=3, steps=200, log_interval=100, curve_bin=100, summary_window=100, hist_interval=0,
               progress=False, threads=1)
EVAL = {"eval.every": 100, "eval.episodes": 2, "eval.steps": 20}


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


@pytest.mark.parametrize("settings", [dict(CRAWLER), dict(CRAWLER, fast=False),
                                      dict(env="aliased-cycle", mode="shared", num_envs=4, steps=400,
                                           log_interval=100, progress=False)],
                         ids=["fused", "general", "shared"])
def test_training_is_bit_identical_with_and_without_evaluation(settings):
    config = Config.from_flat(**settings)
    ev = Evaluate(every=100, episodes=2, steps=20)
    with_eval = run(config, log=False, callbacks=[ev])
    without = run(config, log=False)
    assert len(ev.records) == 2 if config.mode == "trials" else len(ev.records) == 4
    assert torch.equal(with_eval.curve, without.curve)
    a, b = with_eval.runner.parameters_per_trial(), without.runner.parameters_per_trial()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert [h["charts/mean_reward"] for h in with_eval.history] == [h["charts/mean_reward"] for h in without.history]


@pytest.mark.parametrize("deterministic", [False, True])
def test_an_evaluation_depends_on_the_seed_and_step_alone(deterministic):
    """Two runs give the same numbers, and the evaluation at step 200 is the same whether the run also
    evaluated at step 100 or not (what a resumed run relies on)."""
    config = Config.from_flat(**CRAWLER)
    a, b, c = (Evaluate(every=e, episodes=2, steps=20, deterministic=deterministic) for e in (100, 100, 200))
    for ev in (a, b, c):
        run(config, log=False, callbacks=[ev])
    assert a.records == b.records and len(a.records) == 2
    assert c.records == a.records[1:]
    other = Evaluate(every=100, episodes=2, steps=20, deterministic=deterministic)
    run(config.replace(seed=2), log=False, callbacks=[other])
    assert other.records != a.records


def _config(**settings):
    return Config.from_flat(**{**CRAWLER, **EVAL, **settings})


@pytest.mark.slow  # three runs that write their folders (TensorBoard events, figures)
def test_eval_csv_and_scalars_at_the_multiples_and_a_resumed_run_evaluates_at_the_same_steps(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    full = run(_config(steps=300, logdir=str(tmp_path / "full"), run_name="a"))
    rows = _rows(tmp_path / "full" / "a" / "eval.csv")
    assert full.files["eval_csv"] == tmp_path / "full" / "a" / "eval.csv"
    assert tuple(rows[0]) == EVAL_CSV_COLUMNS
    assert [(int(r[0]), int(r[1])) for r in rows[1:]] == [(100, 6), (200, 6), (300, 6)]  # 3 trials x 2 episodes
    assert all(float(r[4]) == 20.0 for r in rows[1:])  # the crawler never ends an episode: each is cut at 20 steps
    for r in rows[1:]:  # a continuing task's return over its window is the reward per step times the window
        assert float(r[2]) == pytest.approx(20 * float(r[5]), rel=1e-6)
    acc = EventAccumulator(str(tmp_path / "full" / "a"), size_guidance={"scalars": 0})
    acc.Reload()
    events = acc.Scalars("eval/mean_return")
    assert [e.step for e in events] == [100, 200, 300]
    assert [e.value for e in events] == pytest.approx([float(r[2]) for r in rows[1:]], rel=1e-6)
    assert {"eval/mean_length", "eval/mean_reward", "eval/mean_return_ci95"} <= set(acc.Tags()["scalars"])

    part = run(_config(steps=200, logdir=str(tmp_path / "part"), run_name="b"))
    with open(part.files["eval_csv"], "a") as fh:  # a row written after the checkpoint, by a run killed then
        fh.write("250,6,1,0,20,0.05,0\n")
    resumed = run(_config(steps=300, logdir=str(tmp_path / "part"), resume=str(part.files["checkpoint"])))
    assert _rows(resumed.files["eval_csv"]) == rows


class _Probs:
    """A learner stub: a policy module of fixed action probabilities per row."""

    def __init__(self, probs):
        self.probs = probs

    def policy_module(self):
        probs = self.probs
        return lambda obs: torch.distributions.Categorical(probs=probs)


def test_deterministic_acts_greedily_and_sampling_follows_the_probabilities():
    probs = torch.tensor([[0.1, 0.2, 0.6, 0.1], [0.7, 0.1, 0.1, 0.1]])
    greedy = learner_actor(_Probs(probs), True, None)
    assert greedy(torch.zeros(2, 16)).tolist() == [2, 0]
    sampled = learner_actor(_Probs(probs.expand(2, 4)), False, TrialStreams(0, 2))
    draws = torch.stack([sampled(None) for _ in range(2_000)])
    share = (draws[:, 0] == 2).double().mean()
    assert abs(float(share) - 0.6) < 4 * (0.6 * 0.4 / 2_000) ** 0.5  # a 4-sigma band around 0.6
    # a Bernoulli policy (the crawler's bits): each bit's more probable value
    policy = BernoulliPolicy(16, 2, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        policy.weight.copy_(torch.tensor([[1.0, -1.0]] * 16))  # bit 1 likely on, bit 2 likely off
    obs = torch.eye(16)[:2]
    assert policy_actor(policy, True, None)(obs).tolist() == [[1.0, 0.0], [1.0, 0.0]]


def test_play_episodes_counts_episodes_per_row_and_cuts_them_at_the_horizon():
    env = Crawler(3, seed=0)
    act = learner_actor(_Probs(torch.full((3, 4), 0.25)), False, TrialStreams(1, 3))
    result = play_episodes(env, act, 2, 7, seed=5, rows=2)
    assert result.returns.shape == (2, 2) and result.lengths.tolist() == [[7, 7], [7, 7]]
    assert bool(result.cut.all())
    assert torch.allclose(result.reward_per_step, result.returns.sum(1) / 14)


def test_bad_evaluation_settings_are_refused_naming_them():
    with pytest.raises(ConfigError, match=r"Invalid eval_every value: -1"):
        Config.from_flat(eval_every=-1)
    with pytest.raises(ConfigError, match=r"Invalid eval_episodes value: 0"):
        Config.from_flat(eval_episodes=0)
    with pytest.raises(ValueError, match=r"Invalid every value: 0"):
        Evaluate(every=0)
    with pytest.raises(ConfigError, match=r"Invalid eval_every value: 0"):
        run(Config.from_flat(**CRAWLER), log=False, callbacks=[Evaluate()])  # eval.every is 0 and none given
    assert Config.from_flat(deterministic=True).eval.deterministic is True  # the short flag's name


def test_a_continuous_action_learner_without_a_policy_attribute_is_evaluated_through_its_policy_module():
    """stream_ac keeps its Gaussian actor as .actor (no .policy): evaluation acts through policy_module()."""
    pytest.importorskip("gymnasium")
    ev = Evaluate(every=32, episodes=1, steps=5)
    result = run(Config.for_env("Pendulum-v1", learner="stream_ac", steps=64, progress=False, threads=1), log=False,
                 callbacks=[ev])
    assert [r["step"] for r in ev.records] == [32, 64] and result.runner.steps_done == 64
    assert all(r["mean_length"] == 5.0 and math.isfinite(r["mean_return"]) for r in ev.records)


def test_whether_a_run_can_be_evaluated_is_checked_before_it_steps():
    class _NoPolicy:
        def policy_module(self):
            raise NotImplementedError

    with pytest.raises(ConfigError, match=r"Invalid eval_every value: learner _NoPolicy gives no policy module"):
        learner_policy(_NoPolicy())
    with pytest.raises(ConfigError, match=r"Invalid eval_every value: 100 with sweep 'sga.lr=0.01,0.03'"):
        Config.from_flat(eval_every=100, sweep="sga.lr=0.01,0.03").validate()


def test_the_greedy_action_is_one_rule_for_learners_and_policy_modules():
    """A tie is broken the same way by an evaluation (learner_actor) and a watch (policy_actor)."""
    probs = torch.tensor([[0.4, 0.4, 0.2], [0.1, 0.45, 0.45]])
    learner = _Probs(probs)
    a = learner_actor(learner, True, None)(torch.zeros(2, 1))
    b = policy_actor(learner.policy_module(), True, None)(torch.zeros(2, 1))
    assert a.tolist() == b.tolist() == [0, 1]
    drawn = learner_actor(learner, False, TrialStreams(3, 2))(None)
    assert torch.equal(drawn, choose_action(torch.distributions.Categorical(probs=probs), False, TrialStreams(3, 2)))
