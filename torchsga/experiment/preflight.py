"""Checks made before a run writes or allocates anything: the output folder can be written, and the
run's buffers fit in the machine's memory. Each failure is a :class:`ConfigError` naming the
setting, so ``train.py`` exits with status 2 and leaves no files behind."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from torchsga.experiment.config import Config, ConfigError

__all__ = ["check_run", "check_folder", "estimate_bytes", "available_bytes"]


def check_run(config: Config, *, log: bool = True) -> None:
    """Everything :func:`~torchsga.experiment.run` can check before it builds the env: the log
    folder (when it writes one) and the memory the run needs."""
    if log:
        folder = Path(config.run.resume).resolve().parent if config.run.resume else Path(config.log.logdir)
        check_folder(folder, "resume" if config.run.resume else "logdir")
    check_memory(config)


def check_folder(path: str | Path, name: str) -> None:
    """``path`` is a folder that can be written, or can be made (its nearest existing ancestor is
    a writable folder): tested with ``os.access`` and a real write (permission bits do not stop
    root), which leaves nothing behind."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"Invalid {name} value: {str(path)!r} is a file, not a folder")
    existing = path
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"Invalid {name} value: {str(path)!r} lies under {str(existing)!r}, which is a file")
    ok = os.access(existing, os.W_OK | os.X_OK)
    if ok:
        try:
            os.rmdir(tempfile.mkdtemp(prefix=".torchsga-write-test-", dir=existing))
        except OSError:
            ok = False
    if not ok:
        where = "" if existing == path else f" (its folder {str(existing)!r} cannot be written)"
        raise ConfigError(f"Invalid {name} value: {str(path)!r} cannot be written{where}")


def available_bytes() -> int | None:
    """The memory this machine can give a new allocation: ``MemAvailable`` of ``/proc/meminfo``,
    else free pages from ``os.sysconf``; None where neither exists."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def estimate_bytes(config: Config) -> dict[str, int]:
    """A lower bound on the bytes the run's largest buffers take, by part: the per-trial (per-env)
    learner state (weights, traces and gradients, on the crawler, whose observation size the
    config sets), the environment state and observations, and the binned curve (as
    :class:`~torchsga.experiment.runner.Runner` sizes it)."""
    n = config.run.trials if config.mode == "trials" else config.shared.num_envs
    item = 8 if config.run.dtype == "float64" else 4
    parts: dict[str, int] = {}
    if config.env.id == "crawler":
        obs = config.crawler.observation
        cells = 3 if obs == "continuous" else int(obs) ** 2
        obs_dim = cells * config.env.history + (2 * (config.env.history - 1) if config.env.history_action else 0)
        learner = config.run.learner
        # sga: weight, trace and grad of [obs_dim, 2] motor bits; q: one [obs_dim, 4] table; jsj: 7 tables of it
        per_agent = {"sga": 3 * 2, "q": 4, "jsj": 7 * 4}[learner] * obs_dim * item
        parts["learner state"] = n * per_agent if config.mode == "trials" else per_agent
        parts["environment state and observations"] = n * (64 + 2 * obs_dim * item)
    unit = 1 if config.mode == "trials" else n
    target = -(-config.run.steps // unit)
    bin_size = max(1, config.log.curve_bin // unit)
    bins = min(target // bin_size + 1, max(64, 2**24 // n))
    parts["curve buffer"] = bins * n * 8
    if config.run.device != "cpu":  # the learner and the env may live on a GPU: only the curve is surely here
        from torchsga.experiment.factory import resolve_device

        if resolve_device(config.run.device).type != "cpu":
            parts = {"curve buffer": parts["curve buffer"]}
    return parts


def check_memory(config: Config) -> None:
    """Refuse a run whose buffers (:func:`estimate_bytes`) exceed the memory available, naming the sizes."""
    parts = estimate_bytes(config)
    need, have = sum(parts.values()), available_bytes()
    if have is None or need <= have:
        return
    trials = config.mode == "trials"
    n = config.run.trials if trials else config.shared.num_envs
    detail = ", ".join(f"{k} {_size(v)}" for k, v in parts.items() if v)
    flags = ["--trials" if trials else "--num-envs"] + (["--observation"] if "learner state" in parts else [])
    raise ConfigError(f"This run needs at least {_size(need)} of memory ({detail}; {n:,} {'trials' if trials else 'envs'}) "
                      f"but the machine has {_size(have)} available: lower {', '.join(flags)} or --steps")


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:,.1f} TB"
