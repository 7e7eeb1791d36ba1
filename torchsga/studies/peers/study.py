"""This library's learners beside what a user would pick instead: Stable-Baselines3 PPO and A2C, on
the same tasks and the same env-step budgets (``python train.py --experiment peers``; the ``peers`` extra).

Tasks (:data:`TASKS`): the crawler at 16 cells and with continuous input, through its Gymnasium id
``torchsga/Crawler-v1`` (``action_type="discrete"``, the four motor commands, as an SB3 user would
run it), ``CartPole-v1`` at a fixed budget and to a 100-episode mean of 475 (every run stopped
there), ``Acrobot-v1`` and ``Pendulum-v1``. Methods (:data:`METHODS`): SGA, Stream AC and, on the
crawler, the actor-critic ``ac``, each with this library's defaults (``train.py``'s), SB3 PPO at
its library defaults and at the RL Zoo's published hyperparameters for CartPole-v1 and
Pendulum-v1, SB3 A2C at its defaults, a uniform random policy and, on the crawler, the scripted
gait (:func:`torchsga.envs.scripted_gait`) as a reference point.

Every (task, method, seed) is one run in a fresh process (``spawn``, one torch thread), so its
peak memory is its own; each run's record is written atomically to ``<cache>/<task>/<method>/``
as soon as it ends, so an interrupted experiment loses at most the runs in flight and a rerun
takes the finished ones from the cache (keyed by the run's full settings). The report
(:func:`write_report`, statistics in :mod:`torchsga.studies.peers.stats`) goes to
``reports/peers/``: REPORT.md, figures, ``runs.csv`` and ``curves.csv``.
"""

from __future__ import annotations

import os
import resource
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from torchsga.envs import Crawler, scripted_gait  # the import registers torchsga/Crawler-v1 with Gymnasium
from torchsga.experiment.config import Config
from torchsga.experiment.preflight import check_folder
from torchsga.experiment.runner import run
from torchsga.studies.cache import JobCache, job_key, sources_hash, versions
from torchsga.studies.peers.protocol import (CURVE_BIN, EPISODE_GRID, FINAL_WINDOW, METHODS, REPORTED_SEEDS,
                                             SB3_METHODS, TASKS, TORCHSGA_METHODS, TUNING_SEEDS, VERSIONS,
                                             PeerMethod, PeerTask)
from torchsga.studies.peers.report import write_report
from torchsga.studies.registry import StudyCall

#: the protocol (TASKS, METHODS, seeds, PeerTask, ...) is torchsga.studies.peers.protocol's, imported here
__all__ = ["run_record", "run_peers", "parse_budgets", "steps_to_target"]


# ---- one run ------------------------------------------------------------------------------------------
class _Log:
    """What the recording wrapper writes: every env step's reward, and every episode's end."""

    def __init__(self) -> None:
        self.steps = 0
        self.rewards: list[float] = []
        self.episodes: list[tuple[int, float]] = []  # (env steps when it ended, return)
        self.stopped = False  # ended early, at its target


def _recorder(env: Any, log: _Log, keep_rewards: bool) -> Any:
    import gymnasium

    class Recorder(gymnasium.Wrapper):
        def __init__(self, env: Any) -> None:
            super().__init__(env)
            self._ret = 0.0

        def reset(self, **kwargs: Any) -> Any:
            self._ret = 0.0
            return self.env.reset(**kwargs)

        def step(self, action: Any) -> Any:
            obs, r, terminated, truncated, info = self.env.step(action)
            log.steps += 1
            self._ret += float(r)
            if keep_rewards:
                log.rewards.append(float(r))
            if terminated or truncated:
                log.episodes.append((log.steps, self._ret))
                self._ret = 0.0
            return obs, r, terminated, truncated, info

    return Recorder(env)


def _linear(start: float) -> Callable[[float], float]:
    return lambda progress_remaining: progress_remaining * start


def _reached(log: _Log, target: float, window: int = 100) -> bool:
    """Whether the mean return of the last ``window`` episodes of ``log`` is at least ``target``."""
    if len(log.episodes) < window:
        return False
    return sum(g for _, g in log.episodes[-window:]) / window >= target


def _stop_callback(log: _Log, target: float) -> Any:
    """An SB3 callback that ends training at the first env step after which the last 100 episodes'
    mean return is at least ``target`` (checked once per new episode)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class StopAtTarget(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self._seen = 0

        def _on_step(self) -> bool:
            if len(log.episodes) == self._seen:
                return True
            self._seen = len(log.episodes)
            log.stopped = _reached(log, target)
            return not log.stopped

    return StopAtTarget()


def _sb3_run(task: PeerTask, method: PeerMethod, seed: int) -> _Log:
    import gymnasium
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env

    settings = dict(method.settings)
    n_envs = int(settings.pop("n_envs", 1))
    for name in ("learning_rate", "clip_range"):
        if isinstance(settings.get(name), str) and settings[name].startswith("lin_"):
            settings[name] = _linear(float(settings[name][4:]))
    log = _Log()
    env = make_vec_env(lambda: _recorder(gymnasium.make(task.env_id, **task.env_kwargs), log, not task.episodic),
                       n_envs=n_envs, seed=seed)
    algo = sb3.A2C if method.key == "a2c" else sb3.PPO
    model = algo("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **settings)
    stop = _stop_callback(log, task.target) if task.stop_at_target else None
    model.learn(total_timesteps=task.budget, callback=stop)
    env.close()
    return log


def _torchsga_config(task: PeerTask, method: PeerMethod, seed: int) -> Any:
    """The config a run of this library's ``method`` on ``task`` uses: ``train.py``'s defaults for the
    env and the method's learner (``method.settings``), at the budget; a task stopped at its target
    adds ``log.stop_at_target``."""
    if task.episodic:
        extra: dict[str, Any] = dict(method.settings)
        if task.stop_at_target:
            extra.update({"log.target_return": task.target, "log.stop_at_target": True})
        return Config.for_env(task.env_id, seed=seed, steps=task.budget, progress=False, threads=1, **extra)
    return Config.for_env("crawler", observation=task.observation, trials=1, seed=seed, steps=task.budget,
                          progress=False, threads=1, curve_bin=CURVE_BIN, **method.settings)


def _torchsga_run(task: PeerTask, method: PeerMethod, seed: int) -> _Log:
    log = _Log()
    cfg = _torchsga_config(task, method, seed)
    result = run(cfg, log=False)
    log.steps = int(result.runner.steps_done)  # env steps, all environments together
    log.stopped = result.stopped_by == "StopOnTarget"
    if task.episodic:
        eps = result.runner.episodes.episodes
        # the figure of log.report: on CartPole the episode length, its standard return (the preset
        # trains on sutton_barto_reward=True); elsewhere the return
        column = cfg.log.report
        if len(eps):
            log.episodes = [(int(s), float(g)) for s, g in zip(eps.column("step").tolist(),
                                                               eps.column(column).tolist())]
    else:
        bins = result.curve[:, 0].double().tolist()  # mean reward per step of each 100-step bin
        log.rewards = [r for r in bins for _ in range(CURVE_BIN)]
    return log


def _tensor_crawler_run(task: PeerTask, method: PeerMethod, seed: int) -> _Log:
    """The random policy and the scripted gait on the crawler's tensor env (the model behind the
    Gymnasium id, without its numpy round trip)."""
    import torch

    env = Crawler(1, observation=task.observation)
    env.reset(seed=seed)
    gen = torch.Generator().manual_seed(seed)
    log = _Log()
    for _ in range(task.budget):
        if method.key == "gait":
            bits = scripted_gait(env.theta)
            action = (2 * bits[:, 0] + bits[:, 1]).long()
        else:
            action = torch.randint(0, 4, (1,), generator=gen)
        _, reward, _, _, _ = env.step(action)
        log.rewards.append(float(reward[0]))
    log.steps = task.budget
    env.close()
    return log


def _random_gym_run(task: PeerTask, seed: int) -> _Log:
    import gymnasium

    log = _Log()
    env = _recorder(gymnasium.make(task.env_id, **task.env_kwargs), log, not task.episodic)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    while log.steps < task.budget:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    env.close()
    return log


def steps_to_target(log: _Log, target: float, budget: int, window: int = 100) -> int | None:
    """The env steps at the end of the episode with which the mean return of the last ``window``
    episodes (of those ended by ``budget``) first reaches ``target``; None if it never does. Read from
    the episodes, so a run that went on past that step, or was stopped there, gives the same number."""
    returns = np.asarray([g for s, g in log.episodes if s <= budget], dtype=np.float64)
    ends = np.asarray([s for s, _ in log.episodes if s <= budget], dtype=np.int64)
    if returns.size < window:
        return None
    means = np.convolve(returns, np.ones(window) / window, mode="valid")
    reached = np.flatnonzero(means >= target)
    return int(ends[window - 1 + reached[0]]) if reached.size else None


def _measures(task: PeerTask, log: _Log) -> dict[str, Any]:
    """The run's figures, from what it recorded up to the budget."""
    if not task.episodic:
        r = np.asarray(log.rewards[:task.budget], dtype=np.float64)
        if r.size < task.budget:
            raise RuntimeError(f"the run recorded {r.size} steps, fewer than its budget {task.budget}")
        out: dict[str, Any] = {f"final_{b}": float(r[max(0, b - FINAL_WINDOW):b].mean()) for b in task.measure_at}
        out["curve"] = r[: task.budget - task.budget % CURVE_BIN].reshape(-1, CURVE_BIN).mean(axis=1).tolist()
        return out
    eps = [(s, g) for s, g in log.episodes if s <= task.budget]
    returns = np.asarray([g for _, g in eps], dtype=np.float64)
    ends = np.asarray([s for s, _ in eps], dtype=np.int64)
    grid = np.arange(EPISODE_GRID, task.budget + 1, EPISODE_GRID)
    curve = []
    for g in grid:
        k = int(np.searchsorted(ends, g, side="right"))
        # past a stopped run's last step its curve is not known: NaN
        known = g <= log.steps or not task.stop_at_target
        curve.append(float(returns[max(0, k - 100):k].mean()) if k and known else float("nan"))
    out = {"last100": float(returns[-100:].mean()) if returns.size else float("nan"),
           "episodes": int(returns.size), "curve": curve}
    if task.target is not None:
        hit = steps_to_target(log, task.target, task.budget)
        out.update(steps_to_target=hit, reached=hit is not None)
    if task.stop_at_target:
        # the engine's stop reads the mean of the last episodes at the end of a logging interval (of
        # fewer than 100 before 100 have ended): a stop the episodes do not bear out is refused
        if log.stopped and (hit is None or hit > log.steps):
            raise RuntimeError(f"the run stopped at its target after {log.steps:,} env steps, but the mean of its "
                               f"last 100 episodes reaches {task.target:g} at {hit}")
        out["stopped"] = log.stopped
    return out


def run_record(task: PeerTask, method: PeerMethod, seed: int) -> dict[str, Any]:
    """Run ``method`` on ``task`` with ``seed`` in this process; its measures and costs. The
    process's torch thread count and global RNGs (Python's, NumPy's, torch's: SB3's ``seed=``
    reseeds all three) are restored afterwards."""
    import random

    import torch

    threads_before = torch.get_num_threads()
    rngs = random.getstate(), np.random.get_state(), torch.get_rng_state()
    torch.set_num_threads(1)
    try:
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0, c0 = time.perf_counter(), time.process_time()
        if method.key in TORCHSGA_METHODS:
            log = _torchsga_run(task, method, seed)
        elif method.key in SB3_METHODS:
            log = _sb3_run(task, method, seed)
        elif not task.episodic:
            log = _tensor_crawler_run(task, method, seed)
        else:
            log = _random_gym_run(task, seed)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        threads = torch.get_num_threads()
    finally:
        torch.set_num_threads(threads_before)
        random.setstate(rngs[0])
        np.random.set_state(rngs[1])
        torch.set_rng_state(rngs[2])
    rec = {"task": task.key, "method": method.key, "seed": seed, "budget": task.budget, "env_steps": log.steps,
           "wall_s": wall, "cpu_s": cpu, "threads": threads, "peak_rss_mb": rss / 1024, "start_rss_mb": rss0 / 1024}
    rec.update(_measures(task, log))
    return rec


# ---- the experiment -----------------------------------------------------------------------------------
#: sources that only summarize runs: a change to them reruns nothing
_REPORT_ONLY = ("torchsga/studies/peers/report.py", "torchsga/studies/peers/stats.py")

#: the version of a run's record (its measures' code); a change makes every run of this library's
#: methods, and SB3's on the crawler, run again (SB3's CartPole runs keep the key they were made with)
RECORD_VERSION = 1


def _run_key(task: PeerTask, method: PeerMethod, seed: int) -> str:
    # what changes the run's numbers, not the words around it: titles and notes may change
    spec: dict[str, Any] = {"env": [task.env_id, task.env_kwargs, task.budget, list(task.measure_at)],
                            "method": [method.key, method.settings], "seed": seed, "versions": versions(VERSIONS)}
    if task.stop_at_target:  # (the spec of a task without it is what it was before stopping existed)
        spec["stop_at_target"] = task.target
    if method.key in (*TORCHSGA_METHODS, "random", "gait"):  # this library's code and its measures make the numbers
        spec["code"] = [RECORD_VERSION, sources_hash("torchsga", "envs", exclude=_REPORT_ONLY)]
        if method.key in TORCHSGA_METHODS:
            spec["config"] = _torchsga_config(task, method, seed).to_dict()
    elif task.env_id.startswith("torchsga/"):  # SB3 on the crawler: the env's code
        spec["code"] = [RECORD_VERSION, sources_hash("envs")]
    return job_key(spec)


def _job(job: tuple[PeerTask, PeerMethod, int, str]) -> dict[str, Any]:
    task, method, seed, path = job
    try:
        rec = run_record(task, method, seed)
    except Exception as e:
        raise RuntimeError(f"the run of {method.key} on {task.key} with seed {seed} failed: "
                           f"{type(e).__name__}: {e}") from e
    JobCache.write(path, rec)
    return rec


def _check_seeds(seeds: tuple[int, ...]) -> tuple[int, ...]:
    seeds = tuple(seeds)
    if len(seeds) < 2 or len(set(seeds)) != len(seeds) or not all(isinstance(s, int) and s >= 0 for s in seeds):
        raise ValueError(f"Invalid seeds value: {seeds!r} (expected at least 2 distinct non-negative ints)")
    used = sorted({s for ss in TUNING_SEEDS.values() for s in ss} & set(seeds))
    if used:
        raise ValueError(f"Invalid seeds value: {used} were used to choose defaults (TUNING_SEEDS); "
                         "reported seeds must be held out")
    return seeds


def parse_budgets(text: str) -> dict[str, int]:
    """``"cartpole=600, crawler16=300"`` -> ``{"cartpole": 600, "crawler16": 300}`` (``--peer-budgets``)."""
    out: dict[str, int] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, eq, value = part.partition("=")
        key, value = key.strip(), value.strip().replace("_", "")
        if not eq or key not in TASKS or not value.isdigit() or int(value) < 1:
            raise ValueError(f"Invalid budgets value: {part!r} (expected TASK=STEPS with TASK one of "
                             f"{sorted(TASKS)} and STEPS an int >= 1)")
        out[key] = int(value)
    return out


def run_peers(
    out: str | Path = "reports/peers",
    *,
    seeds: tuple[int, ...] | None = None,
    budgets: dict[str, int] | None = None,
    tasks: tuple[str, ...] | None = None,
    methods: tuple[str, ...] | None = None,
    workers: int = 2,
    cache: str | Path | None = None,
    settings: dict[str, dict[str, Any]] | None = None,
    report: bool = True,
    cached_only: bool = False,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run every (task, method, seed) not already in ``cache`` (default ``runs/peers-cache``, a
    :class:`~torchsga.studies.cache.JobCache`) on
    ``workers`` processes (0: in this process, one after another; peak memory is then not per
    run), then write the report into ``out`` (``report=False``: only fill the cache; returns the
    records). ``seeds``: the reported seeds of every task (None: each task's own, ``task.seeds``, else
    :data:`REPORTED_SEEDS`). ``budgets`` changes tasks' budgets (``{key: steps}``); ``settings`` changes SB3 methods'
    settings (``{"ppo": {"n_steps": 128}}``: a smoke test's tiny rollouts; the report lists them).
    ``cached_only``: run nothing; report the runs already in the cache (the report names the rows
    that are missing), e.g. while another invocation is still filling it."""
    if seeds is not None:
        seeds = _check_seeds(seeds)
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 0:
        raise ValueError(f"Invalid workers value: {workers!r} (expected an int >= 0)")
    chosen = _check_tasks(tasks, budgets)
    task_seeds = {k: seeds if seeds is not None else _check_seeds(t.seeds or REPORTED_SEEDS) for k, t in chosen.items()}
    ms = tuple(methods or METHODS)
    if any(m not in METHODS for m in ms) or len(set(ms)) != len(ms):
        raise ValueError(f"Invalid methods value: {ms!r} (expected distinct keys of METHODS: {sorted(METHODS)})")
    for task in chosen.values():
        if not any(task.key in METHODS[m].tasks for m in ms):
            raise ValueError(f"Invalid methods value: {ms!r}: none of them runs on task {task.key!r}")
    chosen_methods = _check_settings(settings)
    out = Path(out)
    check_folder(out, "out")
    jobs = JobCache(cache if cache is not None else Path("runs") / "peers-cache", name="cache")
    if cached_only:  # reads only (each record is written atomically): no lock
        records, info = _run_jobs(chosen, ms, chosen_methods, task_seeds, workers, jobs, log, cached_only=True)
        return write_report(out, records, chosen, ms, info) if report else {"records": records, **info}
    with jobs.locked():  # one experiment at a time writes a cache (a second is refused, naming the first)
        previous = signal.getsignal(signal.SIGTERM) if _main_thread() else None
        if previous is not None:
            signal.signal(signal.SIGTERM, _terminate)  # SIGTERM as Ctrl-C: the pool is torn down, finished runs kept
        try:
            records, info = _run_jobs(chosen, ms, chosen_methods, task_seeds, workers, jobs, log)
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
    if not report:
        return {"records": records, **info}
    return write_report(out, records, chosen, ms, info)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _terminate(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


#: the smallest budgets a task takes: the crawler's curves are 100-step bins; CartPole's SGA runs
#: 32 environments, whose first episodes end after about 300 env steps
_MIN_BUDGET = {False: CURVE_BIN, True: 1_000}


def _check_tasks(tasks: tuple[str, ...] | None, budgets: dict[str, int] | None) -> dict[str, PeerTask]:
    keys = tuple(tasks or TASKS)
    if not keys or any(k not in TASKS for k in keys) or len(set(keys)) != len(keys):
        raise ValueError(f"Invalid tasks value: {tasks!r} (expected distinct keys of TASKS: {sorted(TASKS)})")
    chosen = {k: TASKS[k] for k in keys}
    for k, b in (budgets or {}).items():
        if k not in chosen or not isinstance(b, int) or isinstance(b, bool):
            raise ValueError(f"Invalid budgets value: {k!r}: {b!r} (expected a task of {sorted(chosen)}: an int)")
        task = chosen[k].scaled(b)
        lo = _MIN_BUDGET[task.episodic]
        if b < lo or (not task.episodic and any(m % CURVE_BIN for m in task.measure_at)):
            raise ValueError(f"Invalid budgets value: {k!r}: {b!r} (expected at least {lo:,}"
                             + ("" if task.episodic else f", with measure points {task.measure_at} multiples of "
                                f"{CURVE_BIN}") + ")")
        chosen[k] = task
    return chosen


def _check_settings(settings: dict[str, dict[str, Any]] | None) -> dict[str, PeerMethod]:
    chosen = dict(METHODS)
    for mk, extra in (settings or {}).items():
        if mk not in SB3_METHODS or not isinstance(extra, dict):
            raise ValueError(f"Invalid settings value: {mk!r}: {extra!r} (expected a dict of keyword arguments "
                             f"for one of {', '.join(map(repr, SB3_METHODS))})")
        import inspect

        import stable_baselines3 as sb3

        known = set(inspect.signature(sb3.A2C if mk == "a2c" else sb3.PPO).parameters) | {"n_envs"}
        unknown = sorted(set(extra) - known)
        if unknown:
            raise ValueError(f"Invalid settings value: {mk!r}: {unknown} are not arguments of "
                             f"{'A2C' if mk == 'a2c' else 'PPO'} (expected some of {sorted(known)})")
        m = METHODS[mk]
        chosen[mk] = PeerMethod(m.key, m.title, m.tasks, {**m.settings, **extra}, m.source)
    return chosen


def _run_jobs(chosen: dict[str, PeerTask], ms: tuple[str, ...], methods: dict[str, PeerMethod],
              seeds: dict[str, tuple[int, ...]], workers: int, cache: JobCache, log: Callable[[str], None],
              cached_only: bool = False) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    t_all = time.perf_counter()
    jobs, records = [], []
    for task in chosen.values():
        for mk in ms:
            method = methods[mk]
            if task.key not in method.tasks:
                continue
            for seed in seeds[task.key]:
                path = cache.path(task.key, mk, f"seed{seed}", key=_run_key(task, method, seed))
                rec = cache.read(path, {"task": task.key, "method": mk, "seed": seed, "budget": task.budget})
                if rec is not None:
                    records.append(rec)
                else:
                    jobs.append((task, method, seed, str(path)))
    if cached_only:
        log(f"peers: {len(records)} runs from {cache.root}, {len(jobs)} not there (not run: cached_only)")
        jobs = []
    else:
        log(f"peers: {len(records)} runs from {cache.root}, {len(jobs)} to run on {max(workers, 1)} process(es)")
    # the longest first, so that the workers end together
    jobs.sort(key=lambda j: -j[0].budget * (3 if j[1].key in SB3_METHODS else 1))
    loads: list[float] = []
    done = 0
    if workers == 0:
        stream = map(_job, jobs)
        pool = None
    else:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(workers, maxtasksperchild=1)
        stream = pool.imap_unordered(_job, jobs)
    try:
        for rec in stream:
            done += 1
            loads.append(os.getloadavg()[0])
            records.append(rec)
            log(f"[{done}/{len(jobs)}] {rec['task']:18s} {rec['method']:8s} seed {rec['seed']}: {_headline(rec)} "
                f"({rec['wall_s']:.1f} s)")
    except KeyboardInterrupt:
        log(f"peers: interrupted; {done} of {len(jobs)} new runs are in {cache.root}: the same command goes on from "
            "there")
        raise
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    info = {"wall_s": time.perf_counter() - t_all, "new_runs": len(jobs), "cached_runs": len(records) - len(jobs),
            "workers": workers, "load": loads, "seeds": sorted({s for ss in seeds.values() for s in ss}),
            "task_seeds": {k: list(v) for k, v in seeds.items()}, "methods": methods}
    return records, info


def _headline(rec: dict[str, Any]) -> str:
    if "last100" in rec:
        hit = rec.get("steps_to_target")
        return (f"last 100 episodes {rec['last100']:.1f}, target at {hit:,} env steps" if hit
                else f"last 100 episodes {rec['last100']:.1f}") + f", {rec['env_steps']:,} env steps run"
    finals = [k for k in rec if k.startswith("final_")]
    return ", ".join(f"{k[6:]}: {rec[k]:+.3f}" for k in finals)



# ---- the command line ------------------------------------------------------------------------------
def add_arguments(group: Any) -> None:
    """The options of ``train.py --experiment peers``."""
    group.add_argument("--workers", type=int, default=2, help="runs at a time, each in its own process (default: 2)")
    group.add_argument("--peer-seeds", type=int, nargs="+", default=None, metavar="SEED",
                       help="the reported seeds of every task (default: each task's own, 2001-2010 but for "
                            "cartpole-475's 2001-2020; seeds used for tuning are refused)")
    group.add_argument("--peer-tasks", nargs="+", default=None, metavar="TASK",
                       help=f"run and report only these tasks (default: all of {', '.join(TASKS)})")
    group.add_argument("--peer-methods", nargs="+", default=None, metavar="METHOD",
                       help=f"run and report only these methods (default: all of {', '.join(METHODS)})")
    group.add_argument("--peer-budgets", default="", metavar="TASK=STEPS,...",
                       help="other env-step budgets, e.g. 'cartpole=600' (default: each task's own)")
    group.add_argument("--peer-report-only", action="store_true",
                       help="run nothing: report the runs already in --peer-cache, naming the rows missing")
    group.add_argument("--peer-cache", default="runs/peers-cache",
                       help="folder of finished runs, reused by a rerun (default: runs/peers-cache)")


def from_command_line(call: StudyCall) -> int:
    """``train.py --experiment peers``: its methods run with their own settings, so a run setting given
    on the command line is refused rather than ignored."""
    if call.given:
        raise ValueError(f"{', '.join(call.given)} does not apply to --experiment peers: its methods run with their "
                         "own defaults (change budgets with --peer-budgets, seeds with --peer-seeds)")
    args = call.args
    budgets = parse_budgets(args.peer_budgets)
    try:
        result = run_peers(call.out, seeds=tuple(args.peer_seeds) if args.peer_seeds else None, budgets=budgets,
                           tasks=tuple(args.peer_tasks) if args.peer_tasks else None,
                           methods=tuple(args.peer_methods) if args.peer_methods else None,
                           workers=args.workers, cache=args.peer_cache, cached_only=args.peer_report_only,
                           log=call.log)
    except KeyboardInterrupt:
        print(f"train.py: interrupted; the finished runs are kept in {args.peer_cache}: the same command goes on",
              file=sys.stderr)
        return 130
    call.log(f"report: {result['path']}")
    return 0
