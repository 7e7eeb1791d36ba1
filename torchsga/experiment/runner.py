"""The experiment runner: a learner x the crawler, with curves, TensorBoard, checkpoints, reports.

From Python::

    from torchsga.experiment import Config, run
    result = run(Config(learner="sga", observation=4, trials=100, steps=10_000))
    print(result.summary())

``train.py`` is this, with the CLI generated from :class:`Config`.
"""

from __future__ import annotations

import csv
import signal
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, NoReturn

import torch
from torch import Tensor

from torchsga.experiment.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchsga.experiment.config import Config, ConfigError
from torchsga.experiment.curve import BinnedCurve, ScalarHistory
from torchsga.experiment.factory import make_env, make_learner, resolve_device
from torchsga.stats import mean_ci

__all__ = ["Runner", "RunResult", "RunInterrupted", "run", "HISTORY_RECORDS"]

#: At most this many logged records stay in :attr:`RunResult.history` (one per ``log_interval``,
#: thinned to every 2nd, 4th, ... record on longer runs, so memory stays flat); TensorBoard gets them all.
HISTORY_RECORDS = 1024


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`run`: a checkpoint was saved at ``step`` to ``checkpoint``."""

    def __init__(self, step: int, checkpoint: Path) -> None:
        super().__init__(f"interrupted at step {step}; checkpoint saved to {checkpoint}")
        self.step, self.checkpoint = step, checkpoint


class Runner:
    """Steps ``config.trials`` independent trials of one learner on the crawler.

    Holds the env, the learner, the step count, the binned per-trial reward curve and the
    accumulators of the current logging interval; :meth:`state_dict` captures all of it.
    """

    def __init__(self, config: Config) -> None:
        config.validate()
        self.config = config
        self.device = resolve_device(config.device)
        self.env = make_env(config, self.device)
        self.learner = make_learner(config, self.env.obs_dim, self.device)
        self.obs, _ = self.env.reset()
        self.step = 0
        # room for the whole run's bins up front (at most 2**24 values; the curve grows past that)
        bins = min(config.steps // config.curve_bin + 1, max(64, 2**24 // config.trials))
        self.curve = BinnedCurve(config.curve_bin, config.trials, self.device, capacity=bins)
        self._log_acc = torch.zeros(config.trials, dtype=torch.float64, device=self.device)
        self._log_count = 0
        self.engine = None
        self.path, self.path_note = "general", "autograd policy + SGAOptimizer" if config.learner == "sga" else "tensor ops"
        if config.fast:
            from torchsga.fast import NotApplicable, fused_engine

            try:
                self.engine = fused_engine(self.env, self.learner, threads=config.threads or None)
                self.path, self.path_note = "fused", "C kernel" + (" + OpenMP" if self.engine.openmp else "")
            except NotApplicable as e:
                self.path_note = f"fast path not used: {e}"
                warnings.warn(f"torchsga: {self.path_note}; running the general path", stacklevel=2)

    def advance(self, n: int) -> None:
        """Run ``n`` steps: act, step the env, learn, record the reward."""
        if self.engine is not None:
            self.engine.advance(n, self.obs, self.curve, self._log_acc)
            self.step += n
            self._log_count += n
            return
        env, learner, curve, acc = self.env, self.learner, self.curve, self._log_acc
        obs = self.obs
        for _ in range(n):
            action = learner.act(obs)
            next_obs, reward, terminated, truncated, info = env.step(action)
            final = info.get("final_obs")
            seen = next_obs if final is None else torch.where((terminated | truncated)[:, None], final, next_obs)
            learner.learn(reward, seen, terminated, truncated)
            curve.add(reward)
            acc.add_(reward)
            obs = next_obs
        self.obs = obs
        self.step += n
        self._log_count += n

    def interval_record(self) -> dict[str, float]:
        """Scalars for the steps since the last record (then restarts the interval)."""
        per_trial = self._log_acc / max(self._log_count, 1)
        mean, half = mean_ci(per_trial)
        rec = {"charts/mean_reward": mean, "charts/mean_reward_ci95": half}
        body_x = getattr(self.env, "body_x", None)
        if body_x is not None:
            rec["charts/body_x_mean"] = float(body_x.double().mean())
        for name, value in self.learner.metrics(self.obs).items():
            rec[f"policy/{name}"] = float(value.double().mean())
        self._log_acc.zero_()
        self._log_count = 0
        return rec

    def state_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "learner": self.learner.state_dict(),
            "env": self.env.state_dict(),
            "obs": self.obs.clone(),
            "curve": self.curve.state_dict(),
            "log_acc": self._log_acc.clone(),
            "log_count": self._log_count,
            "torch_rng": torch.get_rng_state(),
            "fast": self.engine.state_dict() if self.engine is not None else {},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.learner.load_state_dict(state["learner"])
        self.env.load_state_dict(state["env"])
        self.obs = state["obs"].to(self.device)
        self.curve.load_state_dict(state["curve"])
        self._log_acc.copy_(state["log_acc"])
        self._log_count = int(state["log_count"])
        self.step = int(state["step"])
        torch.set_rng_state(state["torch_rng"])
        if self.engine is not None:
            self.engine.load_state_dict(state["fast"])


@dataclass
class RunResult:
    """What a run produced: per-trial curves, the final figure with its CI, files, timings."""

    config: Config
    runner: Runner
    steps: Tensor  # [n_bins] step at the end of each bin
    curve: Tensor  # [n_bins, K] per-trial mean reward per step in each bin
    final_per_trial: Tensor  # [K] mean reward per step over the last summary_window steps
    final_mean: float
    final_ci: float
    wall_time: float
    run_dir: Path | None
    history: ScalarHistory = field(default_factory=ScalarHistory)  # logged scalars, thinned past HISTORY_RECORDS
    files: dict[str, Path] = field(default_factory=dict)

    def summary(self) -> str:
        c = self.config
        where = f" | {self.run_dir}" if self.run_dir is not None else ""
        if self.files:
            where += " (" + ", ".join(p.name for p in self.files.values()) + ")"
        return (
            f"{c.learner} on the crawler, {c.obs_label}, {c.trials} trials x {self.runner.step:,} steps: "
            f"final mean reward per step {self.final_mean:.3f} +- {self.final_ci:.3f} "
            f"(95% CI, last {min(c.summary_window, self.runner.step):,} steps) | {self.wall_time:.1f} s, "
            f"{self.runner.path} path{where}"
        )


def run(
    config: Config,
    *,
    log: bool = True,
    progress: bool | None = None,
    on_interval: Callable[[Runner, dict[str, float]], None] | None = None,
) -> RunResult:
    """Run ``config`` to ``config.steps`` (resuming from ``config.resume`` if set).

    With ``log=True`` a folder ``<logdir>/<run name>`` receives the TensorBoard events, the
    checkpoint (``checkpoint.pt``), the learning curve (``learning_curve.png``) and the per-bin
    curve (``curve.csv``). Every check happens before anything is written. Ctrl-C saves a
    checkpoint and raises :class:`RunInterrupted`.
    """
    config.validate()
    ckpt = load_checkpoint(config.resume, config) if config.resume else None
    runner = Runner(config)
    run_dir = None
    if log:
        if ckpt is not None:
            run_dir = Path(config.resume).resolve().parent
        else:
            run_dir = _new_run_dir(config)
    history = ScalarHistory(max_records=HISTORY_RECORDS)
    if ckpt is not None:
        try:
            runner.load_state_dict(ckpt)
            history.load_state_dict(ckpt["history"])
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise CheckpointError(f"Checkpoint {config.resume} does not fit this run ({type(e).__name__}: {e})") from None

    logger = None
    if run_dir is not None:
        from torchsga.logging import TensorBoardLogger

        run_dir.mkdir(parents=True, exist_ok=True)
        logger = TensorBoardLogger(run_dir)
        if ckpt is None:
            logger.config(config.to_dict(), ["final/mean_reward", "final/mean_reward_ci95"])
    ckpt_path = run_dir / "checkpoint.pt" if run_dir is not None else None

    def checkpoint() -> None:
        if ckpt_path is not None:
            save_checkpoint(ckpt_path, {"config": config.to_dict(), "history": history.state_dict(), **runner.state_dict()})

    show = config.progress if progress is None else progress
    bar = _progress_bar(show, config.steps, runner.step)
    t_start = time.perf_counter()
    t_last, step_last = t_start, runner.step
    sigint = _DeferredSigint()
    try:
        with sigint:
            while runner.step < config.steps:
                stops = [config.steps, _next_multiple(runner.step, config.log_interval)]
                if config.checkpoint_interval:
                    stops.append(_next_multiple(runner.step, config.checkpoint_interval))
                if config.hist_interval and logger is not None:
                    stops.append(_next_multiple(runner.step, config.hist_interval))
                runner.advance(min(stops) - runner.step)
                step = runner.step
                if step % config.log_interval == 0 or step == config.steps:
                    now = time.perf_counter()
                    rec = runner.interval_record()
                    rec["charts/steps_per_second"] = (step - step_last) / max(now - t_last, 1e-9)
                    rec["charts/agent_steps_per_second"] = rec["charts/steps_per_second"] * config.trials
                    t_last, step_last = now, step
                    history.append({"step": step, **rec})
                    if logger is not None:
                        logger.scalars(step, rec)
                    if bar is not None:
                        bar.update(step - bar.n)
                        bar.set_postfix(reward=f"{rec['charts/mean_reward']:.3f}")
                    if on_interval is not None:
                        on_interval(runner, rec)
                if logger is not None and config.hist_interval and step % config.hist_interval == 0:
                    logger.histograms(step, {f"weights/{k}": v for k, v in runner.learner.parameters_per_trial().items()})
                if config.checkpoint_interval and step % config.checkpoint_interval == 0 and step < config.steps:
                    checkpoint()
                if sigint.requested:
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        _interrupted(runner.step, ckpt_path, sigint, checkpoint, bar, logger)
    wall = time.perf_counter() - t_start
    if bar is not None:
        bar.close()

    steps, curve = runner.curve.values()
    final = runner.curve.window_mean(config.summary_window)
    mean, half = mean_ci(final)
    result = RunResult(config, runner, steps, curve, final, mean, half, wall, run_dir, history)
    if logger is not None:
        logger.scalars(runner.step, {"final/mean_reward": mean, "final/mean_reward_ci95": half})
        checkpoint()
        result.files["checkpoint"] = ckpt_path
        result.files["curve_csv"] = _write_curve_csv(run_dir / "curve.csv", steps, curve)
        _log_learning_curve(_plot(result, run_dir / "learning_curve.png"), run_dir, runner.step, logger, result.files)
        logger.close()
    return result


class _DeferredSigint:
    """Turn Ctrl-C into a request honoured between chunks of steps, so a checkpoint never catches
    the learner, the env and the curves in the middle of a step. A second Ctrl-C interrupts at once
    (and saves nothing)."""

    def __init__(self) -> None:
        self.requested = self.hard = False
        self._previous: Any = None

    def _handler(self, signum: int, frame: Any) -> None:
        if self.requested:
            self.hard = True
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self) -> "_DeferredSigint":
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _interrupted(step: int, ckpt_path: Path | None, sigint: _DeferredSigint, checkpoint: Callable[[], None],
                 bar: Any, logger: Any) -> NoReturn:
    """Called while a KeyboardInterrupt is handled: close the progress bar; without a run folder, or
    on a second Ctrl-C, let the interrupt through; otherwise save a checkpoint, close the logger
    and raise RunInterrupted."""
    if bar is not None:
        bar.close()
    if ckpt_path is None or sigint.hard:
        raise  # the KeyboardInterrupt being handled
    checkpoint()
    if logger is not None:
        logger.close()
    raise RunInterrupted(step, ckpt_path) from None


def _log_learning_curve(fig: Any, run_dir: Path, step: int, logger: Any, files: dict[str, Path]) -> None:
    """The learning-curve figure saved as ``run_dir/learning_curve.png`` (None: matplotlib is
    missing): list the file, log the figure to TensorBoard."""
    if fig is None:
        return
    files["learning_curve"] = run_dir / "learning_curve.png"
    logger.figure("charts/learning_curve", fig, step)


def _next_multiple(step: int, k: int) -> int:
    return (step // k + 1) * k


def _new_run_dir(config: Config) -> Path:
    root = Path(config.logdir)
    if config.run_name:
        path = root / config.run_name
        if path.exists():
            raise ConfigError(f"Run folder {path} already exists: choose another --run-name, or --resume {path}/checkpoint.pt")
        return path
    base = config.default_run_name()
    path, i = root / base, 1
    while path.exists():
        i += 1
        path = root / f"{base}-{i}"
    return path


def _progress_bar(show: bool, total: int, initial: int) -> Any:
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, smoothing=0.1)


def _write_curve_csv(path: Path, steps: Tensor, curve: Tensor) -> Path:
    from torchsga.plots.curves import curve_band

    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "mean_reward", "ci95_low", "ci95_high"])
        for start in range(0, steps.numel(), 512):  # in chunks: no column of every bin at once
            part = slice(start, start + 512)
            mean, lo, hi = curve_band(curve[part])
            for row in zip(steps[part].tolist(), mean.tolist(), lo.tolist(), hi.tolist()):
                w.writerow([row[0], *(f"{v:.6g}" for v in row[1:])])
    return path


def _plot(result: RunResult, path: Path) -> Any:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        import warnings

        warnings.warn("matplotlib is not installed (pip install 'torchsga[plot]'): no learning-curve PNG", stacklevel=3)
        return None
    from torchsga.plots import plot_learning_curves

    c = result.config
    return plot_learning_curves(
        {f"{c.learner}, {c.obs_label}": (result.steps, result.curve)}, path,
        title=f"crawler: {c.learner}, {c.obs_label}, seed {c.seed} (mean over trials, 95% band)",
    )
