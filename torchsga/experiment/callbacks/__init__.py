"""Callbacks of the run loop (:func:`torchsga.experiment.run`), in the shape SB3 users know.

A run's own progress bar, TensorBoard scalars, histograms, checkpoints, final files and signal
handling are callbacks (:func:`builtin_callbacks`); ``run(config, callbacks=[...])`` adds the
user's after them. A hook that returns False stops the run cleanly. See :class:`Callback` for when
each hook is called, and docs/guides/callbacks.md for an example.
"""

from torchsga.experiment.callbacks.base import Callback, CallbackList, OnInterval, check_callbacks
from torchsga.experiment.callbacks.checkpoints import Checkpoints
from torchsga.experiment.callbacks.defaults import builtin_callbacks
from torchsga.experiment.callbacks.evaluate import Evaluate
from torchsga.experiment.callbacks.files import RunFiles
from torchsga.experiment.callbacks.progress import ProgressBar
from torchsga.experiment.callbacks.signals import SignalHandler
from torchsga.experiment.callbacks.stop import StopOnTarget
from torchsga.experiment.callbacks.tensorboard import Histograms, TensorBoardScalars
from torchsga.experiment.callbacks.wandb import WandbTracker

__all__ = ["Callback", "CallbackList", "Checkpoints", "Histograms", "OnInterval", "ProgressBar", "RunFiles",
           "SignalHandler", "StopOnTarget", "TensorBoardScalars", "builtin_callbacks",
           "check_callbacks", "Evaluate", "WandbTracker"]
