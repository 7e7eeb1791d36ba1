"""The progress bar and TensorBoard show a run's report figure (``log.report``): on CartPole, trained on
the Sutton-Barto reward (0 a step, -1 at a fall), the mean episode length, with the training return
under its own name, not a chart of "return" stuck near -1."""

from __future__ import annotations

import re

import pytest

from torchsga.experiment import Config, run
from torchsga.experiment.callbacks.progress import headline
from torchsga.experiment.callbacks.tensorboard import TRAIN_RETURN_TAGS, shown_scalars

pytest.importorskip("gymnasium")

RECORD = {"step": 400, "charts/mean_reward": -0.05, "charts/episodic_return": -1.0, "charts/episodic_length": 19.0,
          "charts/mean_return_100": -1.0, "charts/mean_length_100": 21.5, "policy/entropy": 0.69}


def test_the_headline_is_the_report_figure_and_the_return_is_renamed_only_when_not_reported():
    assert headline(RECORD, "length") == ("mean_length_100", 21.5)
    assert headline(RECORD, "return") == ("mean_return_100", -1.0)
    before_any_episode = {"step": 100, "charts/mean_reward": 0.25}
    assert headline(before_any_episode, "length") == ("mean_reward", 0.25)
    shown = shown_scalars(RECORD, "length")
    assert "step" not in shown and not {"charts/episodic_return", "charts/mean_return_100"} & set(shown)
    assert shown["charts/mean_train_return_100"] == -1.0 and shown["charts/episodic_train_return"] == -1.0
    assert shown["charts/mean_length_100"] == 21.5 and shown["policy/entropy"] == 0.69
    assert shown_scalars(RECORD, "return") == {k: v for k, v in RECORD.items() if k != "step"}
    assert RECORD["charts/mean_return_100"] == -1.0  # the record itself is left as it was
    assert set(TRAIN_RETURN_TAGS.values()) == {"charts/mean_train_return_100", "charts/episodic_train_return"}


@pytest.mark.slow  # a Gymnasium vector env, TensorBoard and the figure: about 3-5 s
def test_a_cartpole_run_shows_the_mean_length_in_the_bar_and_in_tensorboard(tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    config = Config.for_env("CartPole-v1", steps=1_600, log_interval=320, num_envs=16, logdir=str(tmp_path),
                            run_name="cp", hist_interval=0, threads=1)
    assert config.log.report == "length" and config.env.kwargs == "sutton_barto_reward=True"  # the preset
    result = run(config)
    records = [r for r in result.history if "charts/mean_length_100" in r]
    assert len(records) >= 3
    # the bar: the last record's mean length, by name (tqdm writes each refresh to stderr)
    shown = re.findall(r"mean_length_100=([-0-9.e+]+)", capsys.readouterr().err)
    assert shown and shown[-1] == f"{records[-1]['charts/mean_length_100']:.4g}"
    assert float(shown[-1]) > 5  # an episode lasts at least 8 steps; the training return is -1 or 0
    acc = EventAccumulator(str(tmp_path / "cp"), size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"charts/mean_length_100", "charts/episodic_length", "charts/mean_train_return_100",
            "charts/episodic_train_return", "final/mean_length_100"} <= tags
    assert not {"charts/mean_return_100", "charts/episodic_return"} & tags
    lengths = {e.step: e.value for e in acc.Scalars("charts/mean_length_100")}
    assert lengths == {r["step"]: pytest.approx(r["charts/mean_length_100"], rel=1e-6) for r in records}
    returns = [e.value for e in acc.Scalars("charts/mean_train_return_100")]
    assert returns == [pytest.approx(r["charts/mean_return_100"], rel=1e-6) for r in records]
    assert all(-1.0 <= v <= 0.0 for v in returns)  # the Sutton-Barto return, under its own name
    # the records (what callbacks and result.history get) keep the loop's names
    assert "charts/mean_return_100" in records[-1] and "charts/mean_train_return_100" not in records[-1]
