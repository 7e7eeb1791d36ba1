"""The peers study's stop at the target (torchsga.studies.peers.study): the env steps to the target
are read from the episodes, not from where the run stopped; the SB3 callback stops at the first
step at which the last 100 episodes' mean reaches the target; the ratio of two IQMs."""

import numpy as np
import pytest

pytest.importorskip("scipy")

from torchsga.studies.peers import stats as peer_stats  # noqa: E402
from torchsga.studies.peers.protocol import TASKS  # noqa: E402
from torchsga.studies.peers.study import _Log, _measures, steps_to_target  # noqa: E402


def _log(returns, every=50, steps=None, stopped=False):
    log = _Log()
    log.episodes = [((i + 1) * every, float(g)) for i, g in enumerate(returns)]
    log.steps = steps if steps is not None else len(returns) * every
    log.stopped = stopped
    return log


def test_steps_to_target_is_the_end_of_the_100th_episode_of_the_first_window_at_the_target():
    # 100 episodes of 400, then 500s: the mean of the last 100 is 400 + k after k episodes of 500, so it
    # first reaches 475 with the 75th episode of 500, the 175th episode, which ends at 175 * 50 steps
    log = _log([400] * 100 + [500] * 100)
    assert steps_to_target(log, 475.0, budget=10**9) == 175 * 50
    assert steps_to_target(log, 475.0, budget=175 * 50 - 1) is None  # that episode ended past the budget
    assert steps_to_target(_log([500] * 99), 475.0, budget=10**9) is None  # fewer than 100 episodes: no mean of 100


def test_where_a_run_stopped_does_not_change_its_steps_to_target():
    task = TASKS["cartpole-475"]
    returns = [400] * 100 + [500] * 75  # reaches 475 with its last episode, at 8,750 env steps
    stopped_late = _measures(task, _log(returns, steps=10_750, stopped=True))  # as the engine: an interval later
    ran_on = _measures(task, _log(returns + [500] * 500))  # not stopped: 500 more episodes
    assert stopped_late["steps_to_target"] == ran_on["steps_to_target"] == 175 * 50
    assert stopped_late["stopped"] and not ran_on["stopped"] and stopped_late["reached"]
    # the curve of a stopped run ends where the run did (NaN after), one that ran on goes on
    grid = np.arange(1, len(stopped_late["curve"]) + 1) * 1_000
    assert np.isnan(np.asarray(stopped_late["curve"])[grid > 10_750]).all()
    assert not np.isnan(np.asarray(stopped_late["curve"])[grid <= 10_750][1:]).any()


def test_a_stop_that_the_episodes_do_not_bear_out_is_refused():
    # the engine's stop reads the mean of fewer than 100 episodes early on; a run stopped before 100
    # episodes reach the target has no steps to it, and is refused rather than recorded as censored
    with pytest.raises(RuntimeError, match="stopped at its target after 5,000 env steps, but"):
        _measures(TASKS["cartpole-475"], _log([480] * 50, every=100, stopped=True))


def test_the_sb3_callback_stops_at_the_first_step_with_the_target():
    pytest.importorskip("stable_baselines3")
    from torchsga.studies.peers.study import _stop_callback

    log = _Log()
    cb = _stop_callback(log, 475.0)
    for i in range(100):
        log.episodes.append((i, 470.0))
        assert cb._on_step()  # mean 470: go on
    for i in range(4):
        log.episodes.append((100 + i, 500.0))
        assert cb._on_step() and not log.stopped
    log.episodes.append((104, 500.0))  # mean of the last 100: 470 + 5 * 30 / 100 = 471.5
    assert cb._on_step()
    for i in range(12):  # the 17th episode of 500: 470 + 17 * 0.3 = 475.1
        log.episodes.append((105 + i, 500.0))
        assert cb._on_step() == (i < 11)
    assert log.stopped and steps_to_target(log, 475.0, budget=10**9) == 116


def test_the_ratio_of_two_iqms_and_its_interval():
    rng = np.random.default_rng(3)
    x, y = rng.normal(50, 5, 20), rng.normal(100, 10, 20)
    r = peer_stats.iqm_ratio(x, y)
    assert r.value == pytest.approx(peer_stats.iqm(x) / peer_stats.iqm(y))
    assert r.low < 0.5 < r.high and r.high - r.low < 0.2  # the true ratio, 0.5, within a narrow interval
    same = peer_stats.iqm_ratio(y, y)
    assert same.value == 1.0 and same.low < 1 < same.high
    with pytest.raises(ValueError, match="Invalid y: expected positive scores"):
        peer_stats.iqm_ratio(x, np.array([0.0, 1.0]))
