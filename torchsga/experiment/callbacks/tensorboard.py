"""The run's TensorBoard scalars and weight histograms, written through the loop's logger."""

from __future__ import annotations

from typing import Any

from torchsga.experiment.callbacks.base import Callback

__all__ = ["Histograms", "TensorBoardScalars", "TRAIN_RETURN_TAGS", "shown_scalars"]

#: a record's tags of the training return, and their names where the run reports another figure
#: (``log.report = "length"``): then the return is the reward the learner trains on (CartPole's
#: Sutton-Barto reward, -1 at a fall), not the task's figure, and is shown under its own name
TRAIN_RETURN_TAGS = {"charts/episodic_return": "charts/episodic_train_return",
                     "charts/mean_return_100": "charts/mean_train_return_100"}


def shown_scalars(record: dict[str, float], report: str) -> dict[str, float]:
    """A record's scalars as TensorBoard and the trackers show them: without ``step``, and with
    ``report`` other than ``"return"`` the training return's tags renamed (:data:`TRAIN_RETURN_TAGS`),
    so that no chart called *return* shows a reward that is not the task's; the report figure
    (``charts/mean_length_100``, ``charts/episodic_length``) keeps its name. The run's records
    (``result.history``, what callbacks get) keep the names the loop gives them."""
    rename = TRAIN_RETURN_TAGS if report != "return" else {}
    return {rename.get(k, k): v for k, v in record.items() if k != "step"}


class TensorBoardScalars(Callback):
    """The config (as text and hparams) at the start, every record's scalars (:func:`shown_scalars`:
    with ``log.report = "length"`` the training return as ``charts/mean_train_return_100`` and
    ``charts/episodic_train_return``), and the final figure with its CI at the end
    (``final/mean_reward`` or ``final/mean_<report>_100``).

    The records of a chunk of steps wait until the chunk's end; then they are queued at once, and the
    logger's thread (which computes each event's CRC in Python) writes them while the next steps run
    in C without the GIL. A checkpoint writes them first."""

    reads_runner = False

    def __init__(self) -> None:
        self._pending: list[dict[str, float]] = []

    def _tags(self) -> tuple[str, list[str]]:
        episodic = f"final/mean_{self.loop.config.log.report}_100"  # episodic tasks: the mean of 100 episodes'
        return episodic, ["final/mean_reward", "final/mean_reward_ci95", episodic]

    def on_training_start(self, runner: Any) -> None:
        self.loop.before_checkpoint(self._emit)
        if not self.loop.resumed:
            self.loop.logger.config(self.loop.config.flat(), self._tags()[1])

    def on_interval(self, runner: Any, record: dict[str, float]) -> None:
        self._pending.append(record)

    def on_step(self, runner: Any) -> None:
        self._emit()

    def _emit(self) -> None:
        report = self.loop.config.log.report
        for rec in self._pending:
            self.loop.logger.scalars(int(rec["step"]), shown_scalars(rec, report))
        self._pending.clear()

    def on_training_end(self, runner: Any, result: Any) -> None:
        self._emit()
        if result is not None:
            tag = self._tags()[0]
            final = ({tag: result.final_mean, f"{tag}_ci95": result.final_ci} if result.episodic
                     else {"final/mean_reward": result.final_mean, "final/mean_reward_ci95": result.final_ci})
            self.loop.logger.scalars(runner.steps_done, final)


class Histograms(Callback):
    """The learner's weights per trial (per env) as TensorBoard histograms (``weights/<name>``)
    every ``log.hist_interval`` steps (0: none)."""

    reads_runner = False

    def step_interval(self, runner: Any) -> int:
        every = self.loop.config.log.hist_interval
        return runner.vector_steps(every) if every else 0

    def on_step(self, runner: Any) -> None:
        every = self.step_interval(runner)
        if every and runner.step % every == 0:  # on torchrun a collective: every rank is here at the same step
            self.loop.logger.histograms(runner.steps_done,
                                        {f"weights/{k}": v for k, v in runner.parameters_per_trial().items()})
