"""The callbacks every run has."""

from __future__ import annotations

from torchsga.experiment.callbacks.base import Callback
from torchsga.experiment.callbacks.checkpoints import Checkpoints
from torchsga.experiment.callbacks.evaluate import Evaluate
from torchsga.experiment.callbacks.files import RunFiles
from torchsga.experiment.callbacks.progress import ProgressBar
from torchsga.experiment.callbacks.signals import SignalHandler
from torchsga.experiment.callbacks.stop import StopOnTarget
from torchsga.experiment.callbacks.tensorboard import Histograms, TensorBoardScalars
from torchsga.experiment.callbacks.wandb import WandbTracker
from torchsga.experiment.config import Config

__all__ = ["builtin_callbacks"]


def builtin_callbacks(config: Config, run_folder: bool, progress: bool | None = None,
                      primary: bool = True) -> list[Callback]:
    """The callbacks a run of ``config`` has before the user's, in the order they are called: the
    progress bar (``log.progress``, or ``progress`` if given; the process that writes the run folder
    only), :class:`Evaluate` with ``eval.every`` above 0, with a run folder TensorBoard scalars,
    histograms, checkpoints and the final files, :class:`StopOnTarget` with ``log.stop_at_target``,
    :class:`WandbTracker` with ``log.track`` (the process that writes the run folder only), and last
    the signal handler (so that it is still installed while the others end: a second signal during
    the last checkpoint is seen)."""
    show = config.log.progress if progress is None else progress
    out: list[Callback] = [ProgressBar()] if show and primary else []
    if config.eval.every:
        out.append(Evaluate())
    if run_folder:
        out += [TensorBoardScalars(), Histograms(), Checkpoints(), RunFiles()]
    if config.log.stop_at_target:
        out.append(StopOnTarget(config.log.target_return, key=f"charts/mean_{config.log.report}_100"))
    if config.log.track and primary:  # after the final files, whose figure it logs
        out.append(WandbTracker(config.log.wandb_project or None, config.log.wandb_entity or None))
    out.append(SignalHandler())
    return out
