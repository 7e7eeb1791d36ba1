"""One run in one process: :class:`Runner` steps any learner (trials or shared mode) on any
environment of :mod:`torchsga.envs`; :func:`run` drives it through the run loop
(:mod:`~torchsga.experiment.loop`) with its callbacks (:mod:`~torchsga.experiment.callbacks`:
progress bar, TensorBoard, checkpoints, signal handling, the final files, and the user's), or
over the processes of torchrun (:mod:`~torchsga.experiment.distributed`).

From Python::

    from torchsga.experiment import Config, run
    result = run(Config.from_flat(learner="sga", observation=4, trials=100, steps=10_000))
    print(result.summary())

``train.py`` is this, with the CLI generated from :class:`Config`. A user's own tensor env goes in
as ``run(config, env=my_env)`` (its ``num_envs`` equal to the trials or ``num_envs`` of the config),
or through :func:`torchsga.envs.register` and ``config.env.id``.

Steps: in trials mode ``run.steps`` and every ``log.*`` interval count the steps of one trial; in
shared mode they count environment steps in total (a vector step of ``N`` envs is ``N`` of them).
"""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import torch
from torch import Tensor

from torchsga.envs import Crawler
from torchsga.envs.protocol import next_obs_seen
from torchsga.experiment.callbacks import Callback, OnInterval, check_callbacks
from torchsga.experiment.checkpoint import check_like, check_progress, load_checkpoint
from torchsga.experiment.config import Config, ConfigError
from torchsga.experiment.curve import BinnedCurve
from torchsga.experiment.distributed import run_sharded
from torchsga.experiment.episodes import EpisodeLog
from torchsga.experiment.factory import default_threads, make_env, make_learner, resolve_device, rows, seeds
from torchsga.experiment.loop import (
    Decision,
    RunResult,
    diverged,
    drive,
    interval_scalars,
    restored_history,
)
from torchsga.experiment.preflight import check_run
from torchsga.experiment.rundir import RunLock, claim_run_dir
from torchsga.experiment.sweep import SweepResult, setting_folders, sweep_settings, write_shared_sweep_csv
from torchsga.fast import NotApplicable, fused_engine
from torchsga.learners.registry import learner_spec

__all__ = ["PAD_ROWS", "Runner", "run", "run_sweep"]

#: trials mode, general path, tensor envs the runner builds: the batch is padded to a multiple of this
#: many rows (extra trials that are stepped but never reported), so that no trial's numbers fall in
#: the scalar tail of a vectorized torch kernel, whose transcendental functions (exp, sin) can round
#: differently from the vector body: a trial's run is then bit-identical whatever the batch's size.
PAD_ROWS = 32


class Runner:
    """Steps one learner on one environment batch (see the module docstring).

    Holds the env, the learner, the vector-step count, the binned per-env reward curve, the
    episodes and the accumulators of the current logging interval; :meth:`state_dict` captures
    all of it. ``env``: a ready environment following :mod:`torchsga.envs.protocol` to use instead of
    ``config.env.id`` (after :meth:`reset`; its ``num_envs`` must match the config).

    :attr:`n` is the number of trials (environments) reported. In trials mode on the general path
    with a tensor env the runner builds itself, env and learner hold ``n`` rounded up to a multiple
    of :data:`PAD_ROWS` rows; the extra trials (the next global trial indices) are stepped and
    never reported, so trial ``k`` computes exactly what it computes in a batch of any other size.

    ``first``, ``total``: this runner is one block of a run sharded over processes
    (:mod:`~torchsga.experiment.distributed`): its row 0 is global index ``first`` (default: the
    config's first trial, or environment 0), and the run has ``total`` environments in all, which
    sets the shared-mode step count (a vector step is ``total`` environment steps).

    It keeps the run loop's contract, :class:`~torchsga.experiment.loop.RunnerProtocol`.
    """

    #: whether this process writes the run folder (one process: yes; torchrun: rank 0 only,
    #: :class:`~torchsga.experiment.distributed.ShardedRunner`)
    primary = True
    #: :meth:`records` takes many interval ends at once (from the curve's bins)
    batches = True

    def __init__(self, config: Config, env: Any = None, *, first: int | None = None, total: int | None = None) -> None:
        config.validate()
        self.config, self.mode = config, config.mode
        self.device = torch.device("cpu") if config.gymnasium else resolve_device(config.run.device)
        #: trials mode: what each row of the batch is (trial index, sweep setting); None in shared mode
        self.layout = rows(config) if self.mode == "trials" else None
        n = self.layout.reported if self.layout is not None else config.shared.num_envs
        self.n = n
        # shared mode, a block of a run sharded over processes: row 0 is global env `first`, of `total` in all
        # (trials mode shards by first_trial, which the layout holds)
        self.first, self.total = first, n if total is None else total
        self.env = make_env(config, self.device, first, layout=self.layout) if env is None else env
        self._given_env = env is not None
        try:
            self._build(config, env, n)
        except BaseException:
            if env is None:  # ours to close
                self.env.close()
            raise

    def _fuse(self, config: Config) -> None:
        """Take the compiled kernel registered for the learner where it fits (``run.kernel`` auto or
        fused; fused: a ConfigError where it does not). A crawler run whose kernel does not fit warns."""

        has_kernel = learner_spec(config.run.learner).kernel is not None
        if config.run.kernel == "auto" and not (self.crawler and has_kernel):
            return
        try:
            if not self.crawler:
                raise NotApplicable("the fused kernels run the crawler")
            if not has_kernel:
                raise NotApplicable(f"no kernel is registered for learner {config.run.learner!r}")
            self.engine = fused_engine(self.env, self.learner, config.run.learner, threads=config.run.threads or None)
            self.path, self.path_note = "fused", "C kernel"
        except NotApplicable as e:
            if config.run.kernel == "fused":
                raise ConfigError(f"Invalid kernel value: 'fused' ({e}; use kernel auto or general)") from None
            self.path_note = f"fast path not used: {e}"
            warnings.warn(f"torchsga: {self.path_note}; running the general path", stacklevel=4)

    def _build(self, config: Config, env: Any, n: int) -> None:
        if self.env.num_envs != n:
            what = "trials" if self.mode == "trials" else "num_envs"
            if self.layout is not None and len(self.layout.settings) > 1:
                what = f"trials x sweep settings ({len(self.layout.settings)})"
            raise ConfigError(f"Invalid {what} value: {n} (the environment has num_envs={self.env.num_envs})")
        if env is not None:
            self.device = torch.device(env.device)
        self.learner = make_learner(config, self.env, self.device, self.first, layout=self.layout)
        self.engine = None
        self.path = "general"
        self.path_note = f"the {config.run.learner} learner's own act and learn"
        if self.mode == "trials" and config.run.kernel != "general":
            self._fuse(config)
        if self.engine is None and self.mode == "trials" and env is None and not config.gymnasium and n % PAD_ROWS:
            self.env.close()  # the same env and learner, with the extra rows
            self.layout = rows(config, PAD_ROWS)
            self.env = make_env(config, self.device, layout=self.layout)
            self.learner = make_learner(config, self.env, self.device, layout=self.layout)
        self.obs, _ = self.env.reset()
        self.step = 0  # vector steps: every environment steps once in each
        N = self.n
        #: run steps (config.run.steps units) per vector step (shared mode: of every process's envs)
        self.unit = 1 if self.mode == "trials" else self.total
        self.target = -(-config.run.steps // self.unit)
        self.bin = max(1, config.log.curve_bin // self.unit)
        bins = min(self.target // self.bin + 1, max(64, 2**24 // N))  # room for the whole run (<= 2**24 values)
        self.curve = BinnedCurve(self.bin, N, self.device, capacity=bins)
        self.episodes = EpisodeLog(N, self.device)
        self._log_acc = torch.zeros(N, dtype=torch.float64, device=self.device)
        self._log_count = 0
        self._episodes_logged = 0

    @property
    def crawler(self) -> bool:
        """Whether the environment is the crawler (or a history window over it)."""
        return isinstance(getattr(self.env, "env", self.env), Crawler)

    @property
    def label(self) -> str:
        """What the summary calls the environment: ``the crawler, cells16``, an id, or a user env's class."""
        if self.crawler:
            return f"the crawler, {self.config.obs_label}"
        if self._given_env:
            return str(getattr(self.env, "id", None) or type(self.env).__name__)
        return self.config.obs_label

    @property
    def padded(self) -> bool:
        """Whether env and learner hold more rows than the :attr:`n` reported (see the class docs)."""
        return self.env.num_envs != self.n

    def parameters_per_trial(self) -> dict[str, Tensor]:
        """The learner's :meth:`~torchsga.learners.Learner.parameters_per_trial`, of the reported trials."""
        params = self.learner.parameters_per_trial()
        return {k: v[:self.n] for k, v in params.items()} if self.padded and self.mode == "trials" else params

    @property
    def steps_done(self) -> int:
        """Steps in the unit of ``config.run.steps`` (per trial, or env steps in total)."""
        return self.step * self.unit

    def vector_steps(self, interval: int) -> int:
        """An interval of ``config`` (run-step units) in vector steps (at least 1)."""
        return max(1, interval // self.unit)

    def advance(self, n: int) -> None:
        """Run ``n`` vector steps: act, step the env, learn, record rewards and episodes."""
        if self.engine is not None:
            self.engine.advance(n, self.obs, self.curve, self._log_acc)
            self.step += n
            self._log_count += n
            return
        env, learner, curve, acc, episodes = self.env, self.learner, self.curve, self._log_acc, self.episodes
        obs = self.obs
        K = self.n if self.padded else None  # the reported rows
        for _ in range(n):
            action = learner.act(obs)
            next_obs, reward, terminated, truncated, info = env.step(action)
            learner.learn(reward, next_obs_seen(next_obs, terminated, truncated, info), terminated, truncated)
            # the protocol puts final_obs in info whenever an episode ended: no device sync on other steps
            done = (terminated | truncated) if "final_obs" in info else None
            if K is not None:
                reward, done = reward[:K], None if done is None else done[:K]
            curve.add(reward)
            acc.add_(reward)
            self.step += 1
            episodes.add(reward, done, self.steps_done)
            obs = next_obs
        self.obs = obs
        self._log_count += n

    def interval_record(self, state: bool = True) -> dict[str, float]:
        """Scalars for the steps since the last record (then restarts the interval); with ``state``
        also those of the learner's and the env's state now."""
        rec = interval_scalars(self.interval_values(state), self.episodes, self._episodes_logged)
        self._episodes_logged = len(self.episodes)
        return rec

    def interval_values(self, state: bool = True) -> dict[str, Any]:
        """The per-trial (per-env) numbers behind :meth:`interval_record`, of the reported rows, and
        restarts the interval: ``reward`` (each row's mean reward per step since the last record);
        with ``state`` also ``body_x`` (the crawler's) and ``metrics`` (the learner's, ``[n]`` or 0-d;
        else empty)."""
        out: dict[str, Any] = {"reward": self._log_acc / max(self._log_count, 1), "metrics": {}}
        if state:
            out.update(self._state_values())
        self._log_acc.zero_()
        self._log_count = 0
        return out

    def _state_values(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        body_x = getattr(self.env, "body_x", None)
        if isinstance(body_x, Tensor):
            out["body_x"] = body_x[:self.n]
        out["metrics"] = {name: value[:self.n] if self.padded and value.ndim else value
                          for name, value in self.learner.metrics(self.obs).items()}
        return out

    def batch_records(self, ends: list[int], state: bool) -> list[dict[str, float]]:
        """The records of the logging intervals that ended at vector steps ``ends`` (ascending)
        during the :meth:`advance` calls since the last record, for a run whose logging interval is
        one curve bin (:func:`state_interval`); with ``state`` the last one, which ends at the current
        step, also carries the state figures. An interval's rewards are its bin's means: the same
        additions in the same order as the interval's own sums, so the same bits as
        :meth:`interval_record` gives. Leaves the interval's sums as :meth:`advance` would have."""
        _, bins = self.curve.values(include_partial=False)  # a view: no copy of the run's bins
        acc, count = self.curve.accumulator, self.curve.pending_count
        out = []
        for j, end in enumerate(ends):
            # the run's last interval may be partial, as its bin is: the sums of the bin in progress
            values: dict[str, Any] = {"reward": bins[end // self.bin - 1] if end % self.bin == 0 else acc / count,
                                      "metrics": {}}
            if state and j == len(ends) - 1:
                values.update(self._state_values())
            out.append(interval_scalars(values, self.episodes, self._episodes_logged))
            self._episodes_logged = len(self.episodes)
        self._log_acc.copy_(acc)
        self._log_count = count
        return out

    def records(self, ends: list[int], state: bool) -> list[dict[str, float]]:
        """The records of the logging intervals that ended at vector steps ``ends`` since the last
        record: :meth:`interval_record` for one interval ending now, else :meth:`batch_records`."""
        if len(ends) == 1 and ends[0] == self.step:
            return [self.interval_record(state)]
        return self.batch_records(ends, state) if ends else []

    def diverged_parameters(self) -> list[str]:
        """The names of the learner's parameters (:meth:`parameters_per_trial`, the reported rows)
        that have diverged (:func:`~torchsga.experiment.loop.diverged`)."""
        return [name for name, p in self.parameters_per_trial().items() if diverged(p)]

    def sync(self, decision: Decision) -> Decision:
        """The loop's decision after each chunk of steps: one process decides alone."""
        return decision

    def finish(self) -> None:
        """Called once when the loop ends, before the result is read (nothing to gather in one process)."""

    def close(self) -> None:
        """Close the environment if the runner built it (one given to it stays open)."""
        if not self._given_env:
            self.env.close()

    def state_dict(self) -> dict[str, Any]:
        restores = self.env.restores_state
        return {
            "step": self.step,
            "steps_done": self.steps_done,
            "env_id": self.config.env.id,
            "mode": self.mode,
            # the learner and env hold `batch` rows, of which the first `reported` are the run's (PAD_ROWS)
            "rows": {"reported": self.n, "batch": self.env.num_envs},
            "learner": self.learner.state_dict(),
            "env": self.env.state_dict(),
            "obs": self.obs.clone() if restores else torch.zeros(0),
            "curve": self.curve.state_dict(),
            "episodes": self.episodes.state_dict(),
            "log_acc": self._log_acc.clone(),
            "log_count": self._log_count,
            "episodes_logged": self._episodes_logged,
            "fast": self.engine.state_dict() if self.engine is not None else {},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        check_like(state, {k: v for k, v in self.state_dict().items() if k in ("learner", "env", "obs", "log_acc", "fast")})
        check_progress(state, rows={"reported": self.n, "batch": self.env.num_envs}, bin_size=self.bin,
                       optimizer=getattr(self.learner, "optimizer", None))
        for name, part in (("learner", self.learner), ("env", self.env)):
            try:
                part.load_state_dict(state[name])
            except ValueError as e:  # say which part: both hold random streams
                raise ValueError(f"{name}: {e}") from None
        self.curve.load_state_dict(state["curve"])
        self.episodes.load_state_dict(state["episodes"])
        if state["episodes_logged"] > len(self.episodes):
            raise ValueError(f"episodes_logged is {state['episodes_logged']}, expected at most the {len(self.episodes)} "
                             "episodes the checkpoint holds")
        self._log_acc.copy_(state["log_acc"])
        self._log_count = int(state["log_count"])
        self._episodes_logged = int(state["episodes_logged"])
        self.step = int(state["step"])
        if self.env.restores_state:
            self.obs = state["obs"].to(self.device)
        else:  # fresh episodes from a seed of their own, and nothing tying the learner to the old ones
            self.obs, _ = self.env.reset(seed=seeds(self.config)["env"] + self.step)
            self.learner.episode_reset()
            self.episodes.restart()
        if self.engine is not None:
            self.engine.load_state_dict(state["fast"])


def run(
    config: Config,
    *,
    env: Any = None,
    log: bool = True,
    progress: bool | None = None,
    callbacks: Sequence[Callback] = (),
    on_interval: Callable[[Any, dict[str, float]], Any] | None = None,
    group: Any = None,
) -> RunResult:
    """Run ``config`` to ``config.run.steps`` (resuming from ``config.run.resume`` if set).

    With ``log=True`` a folder ``<logdir>/<run name>`` receives the TensorBoard events, the
    checkpoint (``checkpoint.pt``), the learning curve (``learning_curve.png``), the per-bin curve
    (``curve.csv``) and, for episodic tasks, ``episodes.csv``. Every check happens before anything
    is written; the folder is then claimed atomically and locked while the run writes it (see
    :mod:`~torchsga.experiment.rundir`). A checkpoint is written every ``log.checkpoint_seconds`` of
    wall time and ``log.checkpoint_interval`` steps; SIGINT (Ctrl-C), SIGTERM or SIGHUP saves one at
    the next step boundary and raises :class:`RunInterrupted` (a second signal: at once, saving
    nothing). ``env``: a ready
    environment to train on instead of ``config.env.id`` (see :class:`Runner`); an environment that
    ``run`` built itself is closed when it returns (``result.runner.env`` keeps its final state).

    ``callbacks``: :class:`~torchsga.experiment.callbacks.Callback` objects called after the
    run's own (:func:`~torchsga.experiment.callbacks.builtin_callbacks`); one whose ``on_interval``
    or ``on_step`` returns False ends the run there, cleanly (checkpoint, files, result;
    ``result.stopped_by`` names it). ``on_interval``: a plain function ``fn(runner, record)``
    called at each logging interval (:class:`~torchsga.experiment.callbacks.OnInterval`; its
    return value is ignored). For example, stop once the mean reward per step reaches 0.5::

        from torchsga.experiment import Config, run
        from torchsga.experiment.callbacks import StopOnTarget

        result = run(Config.from_flat(env="aliased-cycle", trials=20, steps=5_000), log=False,
                     callbacks=[StopOnTarget(0.5, key="charts/mean_reward")])

    ``group``: a :class:`~torchsga.experiment.distributed.Group` (``distributed.init_from_env()``
    under torchrun): this process runs its block of the trials or environments, rank 0 writes the
    run folder, and every rank returns the merged result (see :mod:`~torchsga.experiment.distributed`).
    """
    config.validate()
    if config.run.sweep and config.mode == "shared":
        raise ConfigError(f"Invalid sweep value: {config.run.sweep!r} in shared mode (a shared-mode sweep is one run "
                          "per setting: call torchsga.experiment.runner.run_sweep(config), which returns every "
                          "setting's result)")
    check_run(config, log=log)  # the log folder can be written, the buffers fit in memory
    if config.log.stop_at_target and not config.log.target_return:
        raise ConfigError("Invalid stop_at_target value: True (expected a target: set target_return, "
                          "--target-return, to the figure at which to stop)")
    callbacks = [*check_callbacks(callbacks), *([OnInterval(on_interval)] if on_interval is not None else [])]
    if group is not None:
        if env is not None:
            raise ConfigError("Invalid env: a run over several processes builds each rank's block of environments "
                              "itself (register the env and set config.env.id instead of passing env=)")
        return run_sharded(config, group, Runner, log=log, progress=progress, callbacks=callbacks)
    resume = config.run.resume
    ckpt = load_checkpoint(resume, config) if resume else None
    with _torch_threads(config):
        runner = Runner(config, env)
        try:
            return _run(config, runner, ckpt, log, progress, callbacks)
        finally:
            runner.close()


def run_sweep(config: Config, *, log: bool = True, progress: bool | None = None, callbacks: Sequence[Callback] = (),
              group: Any = None) -> Any:
    """Run the grid of ``config.run.sweep``. Trials mode: one batched run (:func:`run`; its
    :class:`~torchsga.experiment.loop.RunResult` has ``sweep``). Shared mode: one run per setting, one
    after another in this process, each with the config's seed, so that setting ``s`` computes exactly
    what ``run(config.replace(sweep="", **setting))`` computes; returns a
    :class:`~torchsga.experiment.sweep.SweepResult`. With ``log`` the runs go in one folder,
    ``<logdir>/<run name>`` (claimed as a run folder is), each in ``<setting>``
    (:func:`~torchsga.experiment.sweep.setting_folder`), beside ``sweep.csv``. ``callbacks`` are
    called in every setting's run.
    """
    config.validate()
    if not config.run.sweep:
        raise ConfigError("Invalid sweep value: '' (expected a grid, e.g. sga.lr=0.01,0.03)")
    if config.mode == "trials":
        return run(config, log=log, progress=progress, callbacks=callbacks, group=group)
    if group is not None:
        raise ConfigError("Invalid sweep in shared mode under torchrun: a shared-mode sweep runs its settings one "
                          "after another in one process (start it without torchrun, or run each setting as its "
                          "own torchrun job)")
    if config.run.resume:
        raise ConfigError(f"Invalid resume value: {config.run.resume!r} with a shared-mode sweep (each setting is a "
                          "run of its own: resume the setting's checkpoint without --sweep)")
    settings = sweep_settings(config)
    configs = [config.replace(sweep="", **setting) for setting in settings]  # every check before any work
    for c in configs:
        check_run(c, log=log)
    names = setting_folders(settings)  # no two settings share a run folder, checked before any run
    if not log:
        results = [run(c, log=False, progress=progress, callbacks=callbacks) for c in configs]
        return SweepResult(config, settings, results)
    folder, lock = claim_run_dir(config)
    try:
        results = [run(c.replace(**{"log.logdir": str(folder), "log.run_name": name}),
                       progress=progress, callbacks=callbacks) for c, name in zip(configs, names)]
        result = SweepResult(config, settings, results, folder)
        result.files["sweep_csv"] = write_shared_sweep_csv(folder / "sweep.csv", result)
    finally:
        lock.release()
    return result


def _run(config: Config, runner: Runner, ckpt: dict[str, Any] | None, log: bool, progress: bool | None,
         callbacks: Sequence[Callback]) -> RunResult:
    resume = config.run.resume
    history = restored_history(runner, ckpt, resume)
    resumed = ckpt is not None
    if not log:
        return drive(config, runner, history, None, resumed, progress, callbacks)
    if ckpt is None:  # every check is done: claim the folder (atomically; locked while the run writes it)
        run_dir, lock = claim_run_dir(config)
    else:
        run_dir = Path(resume).resolve().parent
        lock = RunLock(run_dir)
        lock.acquire()
    try:
        return drive(config, runner, history, run_dir, resumed, progress, callbacks)
    finally:
        lock.release()


@contextlib.contextmanager
def _torch_threads(config: Config) -> Iterator[None]:
    """torch's intra-op threads for the run: ``run.threads``, or where it is 0 the default of
    :func:`~torchsga.experiment.factory.default_threads`; the caller's count is restored after."""
    before = torch.get_num_threads()
    threads = config.run.threads or default_threads(config)
    if threads != before:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


