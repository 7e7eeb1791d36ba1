"""The run loop and its contract: what a runner promises (:class:`RunnerProtocol`), the loop that
drives one (:func:`drive`), its callbacks' context (:class:`Loop`) and what a run returns
(:class:`RunResult`).

Two runners implement the protocol: the one-process :class:`~torchsga.experiment.runner.Runner` and
the torchrun :class:`~torchsga.experiment.distributed.ShardedRunner`. The loop is the same for both;
what differs (gathering every rank's rows, agreeing on when to stop) lives behind the protocol.

One pass of the loop::

    runner.advance(n)                        # n vector steps, n chosen to end at the next stop
    runner.diverged_parameters()             # a diverged learner raises RunDiverged before anything is logged
    runner.records(ends, state)              # one record per logging interval that ended
    callbacks.on_interval(runner, record)    # for each record, in order
    callbacks.on_step(runner)                # once per chunk of steps
    runner.sync(Decision(...))               # every process agrees: stop? checkpoint?
"""

from __future__ import annotations

import math
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, NamedTuple, NoReturn, Protocol, Sequence, runtime_checkable

import torch
from torch import Tensor

from torchsga.experiment.callbacks import Callback, CallbackList, builtin_callbacks
from torchsga.experiment.checkpoint import CheckpointError, save_checkpoint
from torchsga.experiment.config import Config, settings_table
from torchsga.experiment.curve import BinnedCurve, ScalarHistory
from torchsga.experiment.episodes import EpisodeLog, first_step_reaching, per_env_curve
from torchsga.experiment.sweep import SweepTable, sweep_table
from torchsga.learners.registry import learner_spec
from torchsga.logging import TensorBoardLogger
from torchsga.stats import mean_ci

__all__ = ["Decision", "Loop", "RunDiverged", "RunInterrupted", "RunResult", "RunnerProtocol", "drive",
           "interval_scalars", "restored_history", "state_interval", "step_size", "HISTORY_RECORDS",
           "STATE_AGENT_STEPS"]

#: At most this many logged records stay in :attr:`RunResult.history` (one per ``log_interval``,
#: thinned to every 2nd, 4th, ... record on longer runs, so memory stays flat); TensorBoard gets them all.
HISTORY_RECORDS = 1024

#: on the fused path with a logging interval of one curve bin (the defaults), the records that carry the
#: figures of the learner's and the env's state at the interval's end (``policy/*``,
#: ``charts/body_x_mean``) are at least this many agent-steps (steps x trials) apart, so that the kernel
#: runs many intervals per call; the reward figures are in every record (:func:`state_interval`)
STATE_AGENT_STEPS = 200_000


class RunInterrupted(KeyboardInterrupt):
    """A signal during :func:`~torchsga.experiment.run` (SIGINT: Ctrl-C, SIGTERM, SIGHUP; or a
    KeyboardInterrupt raised by a callback): the run stopped at the next step boundary, ``step``
    (run-step units), and saved a checkpoint there to ``checkpoint`` (``saved``). A second signal
    stops it at once and saves nothing (``saved`` False): ``checkpoint`` is then the run's last
    checkpoint, or None if it has none (as without a run folder). ``exit_status``: 128 + the
    signal's number, the status of a process that the signal ended (130 for SIGINT, 143 for
    SIGTERM, 129 for SIGHUP). A callback that returns False stops a run without this: the run ends
    as if it had reached its last step."""

    def __init__(self, step: int, checkpoint: Path | None, signum: int = signal.SIGINT, *, saved: bool = True,
                 hard: bool = False) -> None:
        name = signal.Signals(signum).name
        if saved:
            text = f"interrupted by {name} at step {step:,}; checkpoint saved to {checkpoint}"
        else:
            at_once = " and at once by a second signal" if hard else ""
            last = f"; the last checkpoint is {checkpoint}" if checkpoint is not None else ""
            text = f"interrupted by {name}{at_once} at step {step:,}: no checkpoint saved{last}"
        super().__init__(text)
        self.step, self.checkpoint, self.signum, self.saved = step, checkpoint, signum, saved
        self.exit_status = 128 + signum


class RunDiverged(RuntimeError):
    """The learner's weights diverged during :func:`~torchsga.experiment.run`: some are NaN,
    infinite, or so large that their squares overflow their dtype (:func:`diverged`). Found at
    ``step`` (run-step units; checked after every chunk of steps, so within at most a logging
    interval or a fraction of a second of it), in the parameters named in ``parameters``.
    ``setting`` is the learner's step size (e.g. ``sga.lr``), the usual cause; ``checkpoint`` the
    run's last checkpoint, written while the weights were still good (none is written after), or
    None if it has none."""

    def __init__(self, step: int, parameters: list[str], setting: str, checkpoint: Path | None) -> None:
        last = (f"the last good checkpoint, {checkpoint}, is kept" if checkpoint is not None
                else "no checkpoint had been written")
        super().__init__(f"the run diverged by step {step:,}: the learner's weights ({', '.join(parameters)}) are NaN, "
                         f"infinite or too large to square in their dtype; lower the step size {setting} and start "
                         f"again; {last}")
        self.step, self.parameters, self.setting, self.checkpoint = step, parameters, setting, checkpoint


def step_size(config: Config) -> str:
    """The learner's step-size setting (its registration's ``step_size``) with its value, as the API
    and the command line name it."""
    name = learner_spec(config.run.learner).step_size
    if name is None:
        return "the learner's step size"
    setting = settings_table()[name]
    value = getattr(getattr(config, setting.section), setting.field.name)
    return f"{name} (--{(setting.alias or name).replace('_', '-')}; now {value:g})"


class Decision(NamedTuple):
    """What the loop decides after each chunk of steps, and what :meth:`RunnerProtocol.sync` makes
    every process agree on: the next chunk's size (vector steps), whether to stop because a signal
    came (``interrupt``: a checkpoint, then :class:`RunInterrupted`), whether to stop because a
    callback returned False (``halt``: the run ends cleanly, with its result and final files), and
    whether a checkpoint is due (asked for by the clock or a step count)."""

    chunk: int
    interrupt: bool = False
    halt: bool = False
    checkpoint: bool = False


@runtime_checkable
class RunnerProtocol(Protocol):
    """What the run loop, the callbacks and :class:`RunResult` read of a runner: the contract that
    the one-process :class:`~torchsga.experiment.runner.Runner` and the torchrun
    :class:`~torchsga.experiment.distributed.ShardedRunner` both keep.

    Counters: a *vector step* steps every environment of the run once. :attr:`step` counts them
    (from 0, or from a checkpoint's), :attr:`target` is the run's last, :attr:`unit` is the run steps
    (``config.run.steps`` units) per vector step: 1 in trials mode, the number of environments in
    shared mode. :attr:`steps_done` is ``step * unit``.

    Whole-run view: :attr:`n` (the trials or envs reported), :attr:`curve` (the binned per-row
    reward curve, :attr:`bin` vector steps per bin; a sharded runner's is complete after
    :meth:`finish`), :attr:`episodes` (every row's, in one process's order), :attr:`layout` (trials
    mode: what each row is; None in shared mode), :attr:`label` (the environment as the summary names
    it), :attr:`path` (``"fused"`` or ``"general"``), :attr:`primary` (whether this process writes
    the run folder: one process, or rank 0 of torchrun). :attr:`env` and :attr:`learner` are this
    process's.

    On a sharded runner, :meth:`records`, :meth:`sync`, :meth:`parameters_per_trial`,
    :meth:`state_dict`, :meth:`finish` (and in shared mode :meth:`advance`) are collectives: every
    process calls them in the same order, as :func:`drive` does.
    """

    config: Config
    mode: str
    primary: bool
    n: int
    unit: int
    bin: int
    target: int
    step: int
    layout: Any
    episodes: EpisodeLog
    #: whether :meth:`records` takes several interval ends at once (the fused kernel then runs many
    #: intervals per call); False: the loop ends a chunk at every interval
    batches: bool

    # read by the loop, never set by it (properties in the implementations)
    curve: BinnedCurve
    steps_done: int
    env: Any
    learner: Any
    label: str
    path: str

    def vector_steps(self, interval: int) -> int:
        """An interval in run steps as vector steps (at least 1)."""

    def advance(self, n: int) -> None:
        """Run ``n`` vector steps: act, step the env, learn, add the rewards to the curve and the
        interval's sums, log the episodes that ended. Nothing is logged or written."""

    def records(self, ends: list[int], state: bool) -> list[dict[str, float]]:
        """One record (``charts/*``, ``policy/*``, ... scalars; :func:`interval_scalars`) per
        logging interval that ended at the vector steps ``ends`` (ascending, the last at most
        :attr:`step`) since the previous record, and the interval restarts. With ``state`` the last
        record also carries the figures of the learner's and the env's state now."""

    def sync(self, decision: Decision) -> Decision:
        """The decision every process of the run takes: one process returns its own; torchrun's
        ranks take the smallest chunk and stop or checkpoint where any rank asks."""

    def diverged_parameters(self) -> list[str] | None:
        """The names of the learner's parameters that are NaN, infinite or too large
        (:func:`diverged`); None where the runner cannot tell without a collective (the loop then
        reads the records' ``policy/*`` figures)."""

    def parameters_per_trial(self) -> dict[str, Tensor]:
        """The learner's weights of every reported row (for histograms and the result)."""

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to go on bit for bit: the checkpoint's fields (on a sharded runner,
        rank 0 gets every rank's; the others an empty dict)."""

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s fields; a state that does not fit raises ValueError (or
        KeyError, TypeError, RuntimeError) before anything is changed that matters."""

    def finish(self) -> None:
        """Called once when the loop ends, before the result is read."""

    def close(self) -> None:
        """Release the environment the runner built (an env given to it stays open)."""


# ---- records -------------------------------------------------------------------------------------
def interval_scalars(values: dict[str, Any], episodes: EpisodeLog, logged: int) -> dict[str, float]:
    """The scalars of one logging interval from :meth:`Runner.interval_values
    <torchsga.experiment.runner.Runner.interval_values>` (of one process, or gathered from every
    rank) and the episodes so far (``logged`` of them were in earlier records)."""
    mean, half = mean_ci(values["reward"])
    rec = {"charts/mean_reward": mean, "charts/mean_reward_ci95": half}
    if "body_x" in values:
        rec["charts/body_x_mean"] = float(values["body_x"].double().mean())
    n = len(episodes)
    if n:
        rec["charts/episodes"] = float(n)
        if n > logged:
            new = episodes.episodes
            rec["charts/episodic_return"] = float(new.column("return")[logged:].mean())
            rec["charts/episodic_length"] = float(new.column("length")[logged:].mean())
        rec["charts/mean_return_100"] = float(episodes.recent("return").mean())
        rec["charts/mean_length_100"] = float(episodes.recent("length").mean())
    for name, value in values["metrics"].items():
        group = "losses" if name == "grad_norm" else "policy"
        rec[f"{group}/{name}"] = float(value.double().mean())
    return rec


def state_interval(runner: RunnerProtocol, log_every: int) -> int:
    """The vector steps between the records that carry the figures of the state (``policy/*``,
    ``charts/body_x_mean``; the run's last record carries them too): on the fused path with a
    logging interval of one curve bin, the smallest multiple of ``log_every`` holding
    :data:`STATE_AGENT_STEPS` agent-steps; elsewhere every record (``log_every``)."""
    if runner.path != "fused" or log_every != runner.bin:
        return log_every
    return log_every * max(1, -(-STATE_AGENT_STEPS // (log_every * runner.n)))


def diverged(t: Tensor) -> bool:
    """Whether floating tensor ``t`` holds NaN, infinity, or a value beyond the square root of its
    dtype's largest (1.8e19 in float32), whose square (in a norm, a variance, a product with
    another such weight) overflows: far past what a learning policy's weights reach."""
    if not t.is_floating_point() or not t.numel():
        return False
    return not bool(t.abs().amax() <= math.sqrt(torch.finfo(t.dtype).max))


def restored_history(runner: RunnerProtocol, ckpt: dict[str, Any] | None, resume: str) -> ScalarHistory:
    """A run's scalar history, with ``runner`` and the history restored from ``ckpt`` if given (a
    checkpoint that does not fit is a :class:`CheckpointError` naming ``resume``)."""
    history = ScalarHistory(max_records=HISTORY_RECORDS)
    if ckpt is not None:
        try:
            runner.load_state_dict(ckpt)
            history.load_state_dict(ckpt["history"])
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise CheckpointError(f"Checkpoint {resume} does not fit this run ({type(e).__name__}: {e})") from None
    return history


# ---- the loop ------------------------------------------------------------------------------------
class _NoLogger:
    """The logger of a process that writes no files (a torchrun rank other than 0): every call does nothing."""

    def __getattr__(self, name: str) -> Callable[..., None]:
        return lambda *args, **kwargs: None


class Loop:
    """What a callback sees of the run it is in (``callback.loop``, set before
    ``on_training_start``): ``config``, ``runner``, ``history`` (the records so far, thinned past
    :data:`HISTORY_RECORDS`), ``run_dir`` and ``checkpoint_path`` (None without a run folder),
    ``logger`` (the run's :class:`~torchsga.logging.TensorBoardLogger`; None without a run folder;
    one that writes nothing on a torchrun rank other than 0), ``resumed``.

    A callback asks for things through it: :meth:`request_checkpoint` (saved after the chunk, on
    every process at the same step), :meth:`request_interrupt` (a signal's: a checkpoint, then
    :class:`RunInterrupted`). ``interrupted`` is True while the loop ends because of an interrupt,
    ``hard`` if a second one came (nothing more is saved)."""

    def __init__(self, config: Config, runner: RunnerProtocol, history: ScalarHistory, run_dir: Path | None,
                 resumed: bool) -> None:
        self.config, self.runner, self.history, self.run_dir, self.resumed = config, runner, history, run_dir, resumed
        self.checkpoint_path = run_dir / "checkpoint.pt" if run_dir is not None else None
        self.logger: Any = None
        if run_dir is not None:
            # resumed: the events a killed run wrote after its checkpoint are hidden (the checkpoint's
            # own step was logged before it was saved); a rank other than 0 of a sharded run writes nothing
            self.logger = (TensorBoardLogger(run_dir, purge_step=runner.steps_done + 1 if resumed else None)
                           if runner.primary else _NoLogger())
        self.signum: int | None = None
        self.hard = False
        self.interrupted = False
        self.saved = False  # whether the checkpoint of an interrupt was written
        self.saved_at = time.perf_counter()  # when the last checkpoint was written (or the loop started)
        self._checkpoint_due = False
        self._before_checkpoint: list[Callable[[], None]] = []
        self._after_checkpoint: list[Callable[[], None]] = []

    def request_checkpoint(self) -> None:
        """Save a checkpoint after the current chunk of steps (unless the run ends there, which saves one)."""
        self._checkpoint_due = True

    def request_interrupt(self, signum: int = signal.SIGINT) -> None:
        """Stop at the end of the current chunk of steps, as a signal ``signum`` does."""
        if self.signum is None:
            self.signum = signum

    def before_checkpoint(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` before each checkpoint is saved (a logger writes what it holds, so that its
        files are on disk up to the checkpoint's step before the checkpoint is)."""
        self._before_checkpoint.append(fn)

    def after_checkpoint(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` after each checkpoint has been saved (not if writing it failed), on every rank;
        ``fn`` takes no part in a collective (gather what it needs in a :meth:`before_checkpoint` hook)."""
        self._after_checkpoint.append(fn)

    def save_checkpoint(self) -> None:
        """Write the run's checkpoint now (nothing without a run folder). On torchrun every rank
        calls it at the same step; rank 0 writes."""
        if self.checkpoint_path is None:
            return
        for fn in self._before_checkpoint:
            fn()
        self.logger.flush()  # the events up to the checkpoint are on disk before it is
        state = self.runner.state_dict()  # a sharded run: every rank's, gathered on rank 0
        if self.runner.primary:
            save_checkpoint(self.checkpoint_path,
                            {"config": self.config.to_dict(), "history": self.history.state_dict(), **state})
        self.saved_at = time.perf_counter()
        for fn in self._after_checkpoint:
            fn()

    def last_checkpoint(self) -> Path | None:
        """The checkpoint file if one has been written, else None."""
        path = self.checkpoint_path
        return path if path is not None and path.is_file() else None


def drive(config: Config, runner: RunnerProtocol, history: ScalarHistory, run_dir: Path | None, resumed: bool,
          progress: bool | None, callbacks: Sequence[Callback] = ()) -> RunResult:
    """Run ``runner`` to its target step with the built-in callbacks
    (:func:`~torchsga.experiment.callbacks.builtin_callbacks`: signals, progress bar, TensorBoard,
    histograms, checkpoints, the final files; those that need a run folder only with one) and then
    ``callbacks``; return the result. A callback returning False ends the run cleanly at that
    point; a signal (or a KeyboardInterrupt) raises :class:`RunInterrupted` after a checkpoint."""
    loop = Loop(config, runner, history, run_dir, resumed)
    cbs = CallbackList([*builtin_callbacks(config, run_dir is not None, progress, runner.primary), *callbacks])
    lg = config.log
    log_every = runner.vector_steps(lg.log_interval)
    state_every = state_interval(runner, log_every)
    # many intervals per call of the kernel, unless a callback is to see the runner at each interval's end
    batched = state_every > log_every and runner.batches and not cbs.reads_runner
    record_every = state_every if batched else log_every
    chunks = _Chunks()
    halt = False
    cbs.init_callback(loop)
    try:
        cbs.on_training_start(runner)
        every = [k for k in cbs.step_intervals(runner) if k]
        t_start = time.perf_counter()  # the result's wall time: the steps and the records, not the set-up
        t_last, step_last = t_start, runner.steps_done
        while runner.step < runner.target:
            stops = [runner.target, _next_multiple(runner.step, record_every)]
            stops += [_next_multiple(runner.step, k) for k in every]
            start = runner.step
            n = min(min(stops) - start, chunks.size)
            t0 = time.perf_counter()
            runner.advance(n)
            now = time.perf_counter()
            chunks.took(n, now - t0)
            step, done = runner.step, runner.steps_done
            bad = runner.diverged_parameters()  # before anything is logged or saved
            if bad is not None:
                _check_finite(bad, config, done, loop)
            ends = _interval_ends(start, step, log_every, runner.target)
            state = bool(ends) and ends[-1] == step and (step % state_every == 0 or step == runner.target)
            recs = runner.records(ends, state) if ends else []
            rate = (done - step_last) / max(now - t_last, 1e-9)  # every record of a chunk: the chunk's rate
            for end, rec in zip(ends, recs):
                if bad is None:  # a run over several processes: its records
                    _check_finite([k for k, v in rec.items() if k.startswith("policy/") and not math.isfinite(v)],
                                  config, done, loop)
                rec["charts/steps_per_second"] = rate
                if runner.mode == "trials":
                    rec["charts/agent_steps_per_second"] = rate * runner.n
                record = {"step": end * runner.unit, **rec}
                history.append(record)
                halt = not cbs.on_interval(runner, record) or halt
            if recs:
                t_last, step_last = now, done
            halt = not cbs.on_step(runner) or halt  # every callback, every chunk: on torchrun some are collectives
            decision = runner.sync(Decision(chunks.size, loop.signum is not None, halt, loop._checkpoint_due))
            chunks.size, loop._checkpoint_due = decision.chunk, False
            if decision.interrupt:
                raise KeyboardInterrupt
            if decision.halt:
                break
            if decision.checkpoint and step < runner.target:
                loop.save_checkpoint()
        runner.finish()
        result = _result(config, runner, time.perf_counter() - t_start, run_dir, history)
        if runner.step < runner.target:  # only a callback's False ends the loop early
            result.stopped_by = cbs.stopped_by or "a callback of another process"
    except KeyboardInterrupt:  # a signal at a step boundary, a second one at once, or a callback's
        _interrupted(loop, cbs)
    except BaseException:  # any other error (a diverged run, an env's): what was logged is flushed and kept
        try:
            cbs.on_training_end(runner, None)
        finally:
            if loop.logger is not None:
                loop.logger.close()
        raise
    try:
        cbs.on_training_end(runner, result)
    finally:
        if loop.logger is not None:
            loop.logger.close()
    return result


def _interrupted(loop: Loop, cbs: CallbackList) -> NoReturn:
    """Called while a KeyboardInterrupt is handled, the signal handlers still installed: the
    callbacks end (the checkpoint callback saves one, unless there is no run folder or a second
    signal came before or during the save), the logger is closed; raise RunInterrupted."""
    loop.interrupted = True
    try:
        cbs.on_training_end(loop.runner, None)
        if loop.logger is not None:
            loop.logger.close()
    except KeyboardInterrupt:  # a second signal during the save: at once
        loop.hard = True
    raise RunInterrupted(loop.runner.steps_done, loop.last_checkpoint(), loop.signum or signal.SIGINT,
                         saved=loop.saved, hard=loop.hard) from None


class _Chunks:
    """The most vector steps one call of :meth:`RunnerProtocol.advance` takes between the loop's
    stops: about ``seconds`` of wall time at the rate of the chunks so far (from 1, growing at most
    twofold a chunk), so that the loop looks at the clock and at signals at least that often."""

    def __init__(self, seconds: float = 0.2) -> None:
        self.seconds, self.size = seconds, 1

    def took(self, n: int, elapsed: float) -> None:
        self.size = max(1, min(2 * self.size, int(n * self.seconds / max(elapsed, 1e-9))))


def _next_multiple(step: int, k: int) -> int:
    return (step // k + 1) * k


def _interval_ends(start: int, stop: int, every: int, target: int) -> list[int]:
    """The vector steps in ``(start, stop]`` at which a logging interval ends: the multiples of
    ``every`` and the run's last step ``target``."""
    ends = list(range(_next_multiple(start, every), stop + 1, every))
    if stop == target and (not ends or ends[-1] != target):
        ends.append(target)
    return ends


def _check_finite(bad: list[str], config: Config, step: int, loop: Loop) -> None:
    """Raise :class:`RunDiverged` if ``bad`` names any parameter (or figure) that has diverged."""
    if bad:
        raise RunDiverged(step, bad, step_size(config), loop.last_checkpoint())


# ---- the result ----------------------------------------------------------------------------------
@dataclass
class RunResult:
    """What a run produced: per-trial (per-env) curves, the final figure with its CI, files, timings.

    Continuing tasks: ``final_per_trial`` is each trial's (env's) mean reward per step over the last
    ``summary_window`` steps. Episodic tasks: in trials mode each trial's mean ``report`` figure over
    its last 100 episodes (NaN: none ended); in shared mode the last 100 episodes' figures.
    """

    config: Config
    runner: RunnerProtocol
    steps: Tensor  # [n_bins] run steps at the end of each bin
    curve: Tensor  # [n_bins, N] per-trial (per-env) mean reward per step in each bin
    final_per_trial: Tensor
    final_mean: float
    final_ci: float
    wall_time: float
    run_dir: Path | None
    history: ScalarHistory = field(default_factory=ScalarHistory)  # logged scalars, thinned past HISTORY_RECORDS
    files: dict[str, Path] = field(default_factory=dict)
    episodic: bool = False
    window: int = 0  # continuing tasks: the run steps the final figure averages
    first_hit: int | None = None  # shared mode: the step at which the mean of 100 episodes reached target_return
    trials_reaching: int | None = None  # trials mode: how many trials' mean of 100 reached target_return
    sweep: SweepTable | None = None  # a sweep: every setting's figures (torchsga.experiment.sweep)
    stopped_by: str | None = None  # the callback that ended the run before its last step (its name), if one did

    def summary(self) -> str:
        c, r = self.config, self.runner
        where = f" | {self.run_dir}" if self.run_dir is not None else ""
        if self.files:
            where += " (" + ", ".join(p.name for p in self.files.values()) + ")"
        on = r.label
        N = r.n
        size = (f"{N} trials x {r.steps_done:,} steps" if r.mode == "trials"
                else f"{N} envs x {r.steps_done:,} env steps (shared policy)")
        stopped = f" | stopped at step {r.steps_done:,} by {self.stopped_by}" if self.stopped_by else ""
        tail = f"{stopped} | {self.wall_time:.1f} s, {r.path} path{where}"
        if self.sweep is not None:
            size = f"{len(self.sweep.settings)} settings x {self.sweep.trials} trials x {r.steps_done:,} steps"
            what = (f"last {self.window:,} steps" if not self.episodic
                    else f"{c.log.report} of each trial's last 100 episodes")
            return f"{c.run.learner} sweep on {on}, {size}: {self.sweep.summary()} ({what}){tail}"
        if not self.episodic:
            across = "" if r.mode == "trials" else " across envs"
            return (f"{c.run.learner} on {on}, {size}: final mean reward per step {self.final_mean:.3f} +- "
                    f"{self.final_ci:.3f} (95% CI{across}, last {self.window:,} steps)"
                    f"{tail}")
        what = "return" if c.log.report == "return" else "episode length"
        target = c.log.target_return
        if r.mode == "shared":
            n = min(100, len(r.episodes))
            hit = ""
            if target:
                hit = (f" | mean of 100 reached {target:g} at env step {self.first_hit:,}" if self.first_hit is not None
                       else f" | mean of 100 did not reach {target:g}")
            return (f"{c.run.learner} on {on}, {size}, {len(r.episodes):,} episodes: mean {what} of the last {n} "
                    f"episodes {self.final_mean:.1f} +- {self.final_ci:.1f} (95% CI){hit}{tail}")
        hit = f" | {self.trials_reaching} of {N} trials reached {target:g}" if target else ""
        return (f"{c.run.learner} on {on}, {size}, {len(r.episodes):,} episodes: mean {what} of each trial's last "
                f"100 episodes {self.final_mean:.1f} +- {self.final_ci:.1f} (95% CI across trials){hit}{tail}")


def _result(config: Config, runner: RunnerProtocol, wall: float, run_dir: Path | None,
            history: ScalarHistory) -> RunResult:
    steps, curve = runner.curve.values()
    steps = steps * runner.unit
    episodic = len(runner.episodes) > 0
    first_hit = reaching = None
    bins = max(1, config.log.summary_window // runner.unit // runner.bin)  # whole bins, as window_mean takes them
    whole = runner.step // runner.bin  # without a whole bin, window_mean averages the partial one: the whole run
    window = (min(bins, whole) * runner.bin if whole else runner.step) * runner.unit
    if not episodic:
        final = runner.curve.window_mean(bins * runner.bin)
        mean, half = mean_ci(final)
    elif runner.mode == "shared":
        final = runner.episodes.recent(config.log.report)
        mean, half = mean_ci(final)
        if config.log.target_return:
            first_hit = first_step_reaching(runner.episodes.episodes, config.log.target_return, column=config.log.report)
    else:
        final = runner.episodes.per_env_recent(config.log.report)
        seen = final[~final.isnan()]
        mean, half = mean_ci(seen) if seen.numel() else (float("nan"), float("nan"))
        if config.log.target_return:
            means = per_env_curve(runner.episodes, config.log.report, steps.double(), min_count=100)  # as shared mode
            reached = means >= config.log.target_return
            reaching = int(reached.any(0).sum())
    table = None
    if runner.layout is not None and config.run.sweep:
        table = sweep_table(list(runner.layout.settings), final, curve)
    return RunResult(config, runner, steps, curve, final, mean, half, wall, run_dir, history, episodic=episodic,
                     window=window, first_hit=first_hit, trials_reaching=reaching, sweep=table)
