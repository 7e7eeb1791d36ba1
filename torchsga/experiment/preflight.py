"""Checks made before a run writes or allocates anything: the output folder can be written, and the
run's buffers fit in the machine's memory. Each failure is a :class:`ConfigError` naming the
setting, so ``train.py`` exits with status 2 and leaves no files behind."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import torch

from torchsga.experiment.config import Config, ConfigError, parse_sweep
from torchsga.learners.registry import learner_spec

__all__ = ["check_run", "check_folder", "estimate_bytes", "available_bytes", "resolve_device"]

#: a lower bound on the memory of one Gymnasium env in a vector env (its Python objects and wrappers;
#: CartPole-v1 takes about 2.8 kB)
GYM_ENV_BYTES = 2_000
#: lower bounds on the Python objects of a sweep: a row's entries in the row tables, a setting's dict
SWEEP_ROW_BYTES, SWEEP_SETTING_BYTES = 16, 200
#: the crawler's actions (two motors, each up or down), for the learner's memory before the env is built
CRAWLER_ACTIONS = 4


def check_run(config: Config, *, log: bool = True) -> None:
    """Everything :func:`~torchsga.experiment.run` can check before it builds the env: the thread
    count, the log folder (when it writes one) and the memory the run needs."""
    check_threads(config)
    if log:
        folder = Path(config.run.resume).resolve().parent if config.run.resume else Path(config.log.logdir)
        check_folder(folder, "resume" if config.run.resume else "logdir")
    check_memory(config)


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def check_threads(config: Config) -> None:
    """``run.threads`` is at most the CPUs this process may use: more threads than CPUs only contend,
    and a huge count makes torch or OpenMP fail to start its threads (a crash, not an error)."""
    threads, cpus = config.run.threads, usable_cpus()
    if threads > cpus:
        raise ConfigError(f"Invalid threads value: {threads!r} (expected 0 for torch's default, or at most {cpus}, "
                          "the CPUs this process may use)")


def resolve_device(name: str) -> torch.device:
    """The torch device of ``run.device``; a device this machine lacks is a :class:`ConfigError`."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ConfigError(f"Invalid device value: {name!r} (expected cpu, cuda, cuda:N or auto)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"Invalid device value: {name!r} (CUDA is not available on this machine; use cpu or auto)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            last = torch.cuda.device_count() - 1
            raise ConfigError(f"Invalid device value: {name!r} (expected cuda:0 to cuda:{last}, cpu or auto)")
    return device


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
    """The memory a new allocation of this process can get: the least of the machine's
    (``MemAvailable`` of ``/proc/meminfo``, else free pages from ``os.sysconf``), what the
    process's address-space limit (``RLIMIT_AS``, ``ulimit -v``) leaves above its current size, and
    what its cgroup's memory limit leaves above the cgroup's use; None where none is known."""
    known = [x for x in (_machine_bytes(), _address_space_bytes(), _cgroup_bytes()) if x is not None]
    return min(known) if known else None


def _machine_bytes() -> int | None:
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


def _address_space_bytes() -> int | None:
    """``RLIMIT_AS`` less the process's virtual size now (``VmSize``); None without a limit."""
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
    except (ImportError, AttributeError, OSError, ValueError):
        return None
    if soft == resource.RLIM_INFINITY or soft < 0:
        return None
    return max(0, soft - (_status_bytes("VmSize") or 0))


def _status_bytes(key: str) -> int | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


#: a cgroup limit at or above this is "no limit" (cgroup v1 writes 2**63 rounded down to a page)
_NO_LIMIT = 2**60


def _cgroup_bytes() -> int | None:
    """The limit of this process's memory cgroup less its use: cgroup v2's ``memory.max`` and
    ``memory.current``, or v1's ``memory.limit_in_bytes`` and ``memory.usage_in_bytes``."""
    for limit_file, use_file in _cgroup_files():
        limit = _read_int(limit_file)
        if limit is None or limit >= _NO_LIMIT:
            continue
        return max(0, limit - (_read_int(use_file) or 0))
    return None


def _cgroup_files() -> list[tuple[Path, Path]]:
    root = Path("/sys/fs/cgroup")
    folders = [root]
    try:  # cgroup v2: "0::/path" names this process's cgroup under the root
        for line in Path("/proc/self/cgroup").read_text().splitlines():
            if line.startswith("0::/") and line != "0::/":
                folders.insert(0, root / line[4:])
    except OSError:
        pass
    v2 = [(d / "memory.max", d / "memory.current") for d in folders]
    return [*v2, (root / "memory" / "memory.limit_in_bytes", root / "memory" / "memory.usage_in_bytes")]


def _read_int(path: Path) -> int | None:
    try:
        return int(path.read_text().split()[0])  # "max" (no limit) is not a number
    except (OSError, ValueError, IndexError):
        return None


def estimate_bytes(config: Config) -> dict[str, int]:
    """A lower bound on the bytes the run's largest buffers take, by part: the per-trial (per-env)
    learner state (weights, traces and gradients, on the crawler, whose observation size the
    config sets), the environment state and observations, and the binned curve (as
    :class:`~torchsga.experiment.runner.Runner` sizes it)."""
    settings = sweep_size(config) if config.mode == "trials" else 1
    n = config.run.trials * settings if config.mode == "trials" else config.shared.num_envs
    item = 8 if config.run.dtype == "float64" else 4
    parts: dict[str, int] = {}
    if settings > 1:
        parts["sweep tables"] = n * SWEEP_ROW_BYTES + settings * SWEEP_SETTING_BYTES
    if config.gymnasium:
        parts["Gymnasium envs"] = n * GYM_ENV_BYTES
    if config.env.id == "crawler":
        obs = config.crawler.observation
        cells = 3 if obs == "continuous" else int(obs) ** 2
        obs_dim = cells * config.env.history + (2 * (config.env.history - 1) if config.env.history_action else 0)
        per_agent = learner_bytes(config, obs_dim, CRAWLER_ACTIONS, None)
        parts["learner state"] = n * per_agent
        parts["environment state and observations"] = n * (64 + 2 * obs_dim * item)
    unit = 1 if config.mode == "trials" else n
    target = -(-config.run.steps // unit)
    bin_size = max(1, config.log.curve_bin // unit)
    bins = min(target // bin_size + 1, max(64, 2**24 // n))
    parts["curve buffer"] = bins * n * 8
    if config.run.device != "cpu":  # the learner and the env may live on a GPU: only the curve is surely here
        if resolve_device(config.run.device).type != "cpu":
            parts = {"curve buffer": parts["curve buffer"]}
    return parts


def check_memory(config: Config) -> None:
    """Refuse a run whose buffers (:func:`estimate_bytes`) exceed the memory available, naming the sizes."""
    parts = estimate_bytes(config)
    trials = config.mode == "trials"
    settings = sweep_size(config) if trials else 1
    n = config.run.trials if trials else config.shared.num_envs
    count = f"{n:,} {'trials' if trials else 'envs'}"
    if settings > 1:
        count = f"{settings:,} sweep settings x {count} = {settings * n:,} agents"
    flags = ["--trials" if trials else "--num-envs"] + (["--observation"] if "learner state" in parts else [])
    if settings > 1:
        flags.insert(1, "the --sweep grid")
    _refuse_beyond(parts, count, [*flags, "--steps"])


def _refuse_beyond(parts: dict[str, int], count: str, flags: list[str], what: str = "This run") -> None:
    """A ConfigError when the ``parts`` (bytes by name) exceed :func:`available_bytes`, naming them,
    ``count`` (the sizes that made them) and the ``flags`` that lower them."""
    need, have = sum(parts.values()), available_bytes()
    if have is None or need <= have:
        return
    detail = ", ".join(f"{k} {_size(v)}" for k, v in parts.items() if v)
    raise ConfigError(f"{what} needs at least {_size(need)} of memory ({detail}; {count}) but the machine has "
                      f"{_size(have)} available: lower {', '.join(flags[:-1])} or {flags[-1]}")


def sweep_size(config: Config) -> int:
    """The number of settings of ``config.run.sweep`` (1 without a sweep), counted without listing them."""
    if not config.run.sweep:
        return 1
    return math.prod(len(v) for v in parse_sweep(config.run.sweep, config.run.learner, config.mode).values())


def learner_bytes(config: Config, obs_dim: int, num_actions: int | None, action_dim: int | None) -> int:
    """The learner's state per trial (per env in shared mode), as its registration estimates it
    (``memory``; 0 where it gives none)."""
    memory = learner_spec(config.run.learner).memory
    return 0 if memory is None else int(memory(config, obs_dim, num_actions, action_dim))


def check_learner_memory(config: Config, obs_dim: int, num_actions: int | None, action_dim: int | None) -> None:
    """Refuse a learner whose state (:func:`learner_bytes`, for an env of these sizes) exceeds the
    memory available, naming its sizes."""
    per_row = learner_bytes(config, obs_dim, num_actions, action_dim)
    trials = config.mode == "trials"
    rows = config.run.trials * sweep_size(config) if trials else config.shared.num_envs
    actions = f"{num_actions} actions" if num_actions is not None else f"{action_dim}-dimensional actions"
    batch = f"{rows:,} {'trials' if trials else 'envs'} x {_size(per_row)}"
    flags = [f"the {config.run.learner} learner's sizes", "--trials" if trials else "--num-envs"]
    _refuse_beyond({"learner state": rows * per_row}, f"{batch} ({config.run.learner} on {obs_dim} inputs, {actions})",
                   flags, what="This run's learner")


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:,.1f} TB"
