"""The progress bar of a run (tqdm)."""

from __future__ import annotations

from typing import Any

from torchsga.experiment.callbacks.base import Callback

__all__ = ["ProgressBar", "headline"]


def headline(record: dict[str, float], report: str) -> tuple[str, float]:
    """``(name, value)``: the figure of ``record`` that a run reports (``log.report``): the mean
    ``report`` (return or episode length) of the last 100 episodes once an episode has ended
    (``mean_length_100`` on CartPole, whose training reward is -1 at a fall), else the interval's mean
    reward per step (``mean_reward``; a continuing task)."""
    key = f"charts/mean_{report}_100"
    if key not in record:
        key = "charts/mean_reward"
    return key.split("/", 1)[1], float(record[key])


class ProgressBar(Callback):
    """A tqdm bar of the run steps, updated after each chunk of steps that ended a logging interval,
    with the run's report figure of the last record (:func:`headline`) and its name, e.g.
    ``mean_length_100=212.4``."""

    reads_runner = False

    def __init__(self) -> None:
        self.bar: Any = None
        self._last: dict[str, float] | None = None

    def on_training_start(self, runner: Any) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=self.loop.config.run.steps, initial=runner.steps_done, unit="step", dynamic_ncols=True,
                        smoothing=0.1)

    def on_interval(self, runner: Any, record: dict[str, float]) -> None:
        self._last = record

    def on_step(self, runner: Any) -> None:
        rec, self._last = self._last, None
        if rec is not None and self.bar is not None:
            name, value = headline(rec, self.loop.config.log.report)
            self.bar.set_postfix({name: f"{value:.4g}"}, refresh=False)  # drawn with the update: once
            self.bar.update(min(runner.steps_done, self.loop.config.run.steps) - self.bar.n)

    def on_training_end(self, runner: Any, result: Any) -> None:
        if self.bar is not None:
            self.bar.close()
