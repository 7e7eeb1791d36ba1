"""A run mirrored to Weights & Biases (``train.py --track``; the ``track`` extra).

:class:`WandbTracker` opens a W&B run when training starts, named as the run folder and kept in it
(``<run folder>/wandb/``), with the run's settings (dotted names) as its config; logs every record's
scalars at the record's step, under the names TensorBoard shows
(:func:`~torchsga.experiment.callbacks.tensorboard.shown_scalars`); and at the end puts the final
figure in the run's summary, logs the learning-curve figure and the videos of the run folder's
``videos/`` folder, saves the TensorBoard event files with the run, and finishes it, also when a
signal, a KeyboardInterrupt or an error ended the training (its exit code then 128 + the signal's
number, or 1). W&B's own environment variables apply: ``WANDB_MODE=offline`` keeps everything on
disk (``wandb sync <run folder>/wandb/offline-run-*`` uploads it later), ``WANDB_PROJECT``,
``WANDB_ENTITY``, ``WANDB_API_KEY``.

A resumed run goes on in the same W&B run. Under torchrun only the process that writes the run
folder tracks. The tracker leaves the process as
it found it: no W&B run open after the training ends (a run the caller had opened with
``wandb.init`` is logged into and left open) and the environment variables as they were.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from torchsga.experiment.callbacks.base import Callback
from torchsga.experiment.callbacks.tensorboard import shown_scalars
from torchsga.experiment.config import ConfigError

__all__ = ["WandbError", "WandbMissing", "WandbTracker", "import_wandb", "tracked_id"]


class WandbMissing(ConfigError, ImportError):
    """``--track`` (or a :class:`WandbTracker`) where wandb is not installed: the message names the
    extra that installs it. A :class:`~torchsga.experiment.config.ConfigError` (``train.py`` prints it
    as a one-line error) and an ImportError."""


class WandbError(ConfigError):
    """``wandb.init`` refused to start a run (not logged in, no network online, a bad project or
    entity); the message says how to log in or to run offline."""


def import_wandb() -> Any:
    """The ``wandb`` module, or :class:`WandbMissing` naming the extra to install."""
    try:
        import wandb
    except ImportError as e:
        raise WandbMissing('--track mirrors the run to Weights & Biases, which is not installed: '
                           'pip install "torchsga[track]" (or pip install wandb)') from e
    return wandb


#: the folders that W&B keeps a run in, ``<dir>/wandb/[offline-]run-<date>_<time>-<id>[-<n>]``
_RUN_FOLDER = re.compile(r"^(?:offline-)?run-(\d{8}_\d{6})-([a-z0-9]{1,64})(?:-(\d+))?$")


def tracked_id(run_dir: Path) -> str | None:
    """The id of the W&B run that a tracked run folder's latest part went to (read from the names of
    the folders W&B keeps in ``<run_dir>/wandb``), or None if the run was not tracked."""
    found = []
    for path in (run_dir / "wandb").glob("*run-*"):
        m = _RUN_FOLDER.match(path.name)
        if m and path.is_dir():
            found.append((m.group(1), int(m.group(3) or 0), m.group(2)))
    return max(found)[2] if found else None


class WandbTracker(Callback):
    """Mirrors a run to Weights & Biases (what ``train.py --track`` adds to a run's callbacks).

    ``project``, ``entity``: the W&B project and entity (None: W&B's defaults, which read
    ``WANDB_PROJECT`` and ``WANDB_ENTITY``); ``init_kwargs`` go to ``wandb.init`` over the tracker's
    own (``name``: the run folder's name, ``dir``: the run folder, ``config``: the run's settings as
    dotted names, ``mode`` from ``WANDB_MODE``), e.g. ``tags=["cartpole"]`` or ``group="lr-sweep"``.

    A resumed run (``--resume``) goes on in the W&B run of the run folder's first part
    (:func:`tracked_id`; ``resume="allow"``), so its charts continue; offline, W&B keeps each part in
    a folder of its own, and ``wandb sync`` puts them together.

    ``run``: the W&B run while training runs (None before and after, and in a torchrun process other
    than rank 0's). Example, on the command line ``WANDB_MODE=offline python train.py --env
    CartPole-v1 --track``, or in Python::

        from torchsga.experiment import Config, run
        from torchsga.experiment.callbacks import WandbTracker

        config = Config.for_env("CartPole-v1", steps=20_000, progress=False)
        run(config, callbacks=[WandbTracker(project="cartpole", tags=["sga"])])
    """

    reads_runner = False

    def __init__(self, project: str | None = None, entity: str | None = None, **init_kwargs: Any) -> None:
        for name, value in (("project", project), ("entity", entity)):
            if value is not None and (not isinstance(value, str) or not value.strip()):
                raise ValueError(f"Invalid {name} value: {value!r} (expected a W&B {name} name, or None for W&B's "
                                 "default)")
        self.project, self.entity, self.init_kwargs = project, entity, init_kwargs
        self.run: Any = None
        self._owned = False  # whether this tracker opened the run (and so finishes it)
        # the variables W&B set: each one's value before (None: unset) and the value W&B gave it
        self._set_by_wandb: dict[str, tuple[str | None, str | None]] = {}

    def on_training_start(self, runner: Any) -> None:
        if not runner.primary:
            return
        wandb = import_wandb()
        loop = self.loop
        settings = loop.config.flat()
        if wandb.run is not None:  # the caller's own run: log into it, leave it open
            self.run, self._owned = wandb.run, False
            self.run.config.update(settings, allow_val_change=True)
            return
        # W&B reads its variables once per process, when first used: read them here, at each run
        kwargs: dict[str, Any] = {"project": self.project or os.environ.get("WANDB_PROJECT"),
                                  "entity": self.entity or os.environ.get("WANDB_ENTITY"), "config": settings}
        if os.environ.get("WANDB_MODE"):
            kwargs["mode"] = os.environ["WANDB_MODE"]
        if loop.run_dir is not None:
            kwargs.update(name=loop.run_dir.name, dir=str(loop.run_dir))
            earlier = tracked_id(loop.run_dir) if loop.resumed else None
            if earlier is not None:  # a resumed run goes on in the W&B run of its first part
                kwargs.update(id=earlier, resume="allow")
        kwargs.update(self.init_kwargs)
        self._set_by_wandb = {}
        try:
            with self._noting_environ():
                self.run, self._owned = wandb.init(**kwargs), True
        except wandb.errors.Error as e:  # not logged in, no network, a bad project or entity
            self._restore_environ()
            raise WandbError(f"--track: W&B could not start a run ({type(e).__name__}: {e}); log in with 'wandb "
                             "login', or set WANDB_MODE=offline to keep the run on disk and upload it later with "
                             "'wandb sync'") from e
        except BaseException:
            self._restore_environ()
            raise

    def on_interval(self, runner: Any, record: dict[str, float]) -> None:
        if self.run is not None:
            self.run.log(shown_scalars(record, self.loop.config.log.report), step=int(record["step"]))

    def on_training_end(self, runner: Any, result: Any) -> None:
        if self.run is None:
            return
        try:
            if result is not None:
                self._final(runner, result)
        finally:
            run, self.run = self.run, None
            if self._owned:
                try:
                    with self._noting_environ():
                        run.finish(exit_code=self._exit_code(result))
                finally:
                    self._restore_environ()

    def _final(self, runner: Any, result: Any) -> None:
        """The final figure in the summary; the figure, the videos and the TensorBoard events."""
        import wandb

        tag = (f"final/mean_{result.config.log.report}_100" if result.episodic else "final/mean_reward")
        self.run.summary.update({tag: result.final_mean, f"{tag}_ci95": result.final_ci})
        run_dir = self.loop.run_dir
        if run_dir is None:
            return
        media: dict[str, Any] = {}
        figure = result.files.get("learning_curve")
        if figure is not None and Path(figure).is_file():
            media["charts/learning_curve"] = wandb.Image(str(figure))
        for video in sorted((run_dir / "videos").glob("*.mp4")):
            media[f"videos/{video.stem}"] = wandb.Video(str(video), format="mp4")
        if media:
            self.run.log(media, step=runner.steps_done)
        if self.loop.logger is not None:
            self.loop.logger.flush()  # every event so far on disk before the files are taken
        # copies in the W&B run's own folder (wandb.save of a file elsewhere links to it by its absolute
        # path, which a run folder moved to another machine before `wandb sync` would break)
        files = Path(self.run.dir)
        for events in sorted(run_dir.glob("events.out.tfevents.*")):
            shutil.copy2(events, files / events.name)
            self.run.save(str(files / events.name), base_path=str(files), policy="now")

    def _exit_code(self, result: Any) -> int:
        if result is not None:
            return 0
        return 128 + (self.loop.signum or signal.SIGINT) if self.loop.interrupted else 1

    @contextlib.contextmanager
    def _noting_environ(self) -> Iterator[None]:
        """Note the environment variables that the W&B call inside sets or removes (and nothing
        else: a variable the user or a callback sets during the run is theirs)."""
        before = dict(os.environ)
        try:
            yield
        finally:
            after = dict(os.environ)
            for key in before.keys() | after.keys():
                if before.get(key) != after.get(key):
                    first = self._set_by_wandb.get(key, (before.get(key), None))[0]
                    self._set_by_wandb[key] = (first, after.get(key))

    def _restore_environ(self) -> None:
        """Undo what W&B did to the environment variables (``wandb.init`` sets some of its own):
        each one W&B set goes back to its value before, unless something else changed it since."""
        changed, self._set_by_wandb = self._set_by_wandb, {}
        for key, (before, set_to) in changed.items():
            if os.environ.get(key) != set_to:
                continue  # changed again since W&B set it: not W&B's to undo
            if before is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = before
