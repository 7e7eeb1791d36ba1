"""An Optuna study over :func:`torchsga.experiment.run` (``train.py --experiment tune``; the ``tune`` extra).

::

    python train.py --experiment tune --env CartPole-v1 --steps 100000 \\
        --search "sga.lr=log:0.003:0.03" --search "sga.gamma=0.9:0.995" \\
        --tune-trials 20 --seeds 3 --sampler tpe --pruner median --storage sqlite:///tune.db

The run flags (``--env``, ``--steps``, the env's preset, ``--config``) give the base config; each
Optuna trial runs it with the searched settings (:mod:`~torchsga.studies.tune.space`) for
``--seeds`` seeds and returns the mean of the seeds' final figures (:class:`~torchsga.experiment.loop.RunResult`'s
per-run figure: the mean of the last 100 episodes' ``log.report`` figure, or the mean reward per step
over the last ``log.summary_window`` steps), which the study maximizes.

Seeds. Trials mode: seed ``i`` is trial index ``first_trial + i`` of the config's seed (its own random
streams). Where every searched setting is one the learner takes per agent (its registration's
``sweepable``), a trial's seeds run as one batch, ``--trials`` = seeds in one run; otherwise one
run per seed (``--trials 1 --first-trial first_trial + i``), which computes the same numbers. Shared
mode: one run per seed, seed ``run.seed + i``.

Pruning (``--pruner median``, Optuna's ``MedianPruner`` as the RL Zoo sets it: no trial is pruned
before five have finished, nor in the first third of its first run): at each logging interval the
interval record's counterpart of the final figure (``charts/mean_<report>_100`` where episodes have
ended, else ``charts/mean_reward``) goes to ``trial.report``; a run the pruner stops ends there and
the trial is pruned. Seed ``i`` of a trial run one after another reports at steps ``i * steps +
step``, so the pruner compares trials at the same seed and step. A run that diverges prunes its
trial too (the user attribute ``diverged`` says so).

Storage. The study lives in an Optuna RDB storage (``--storage``, default
``sqlite:///<out>/study.db``) under ``--study-name``: rerunning the command resumes it, and several
processes may run it at once. ``--tune-trials N`` is the number of finished (complete or pruned)
trials the study holds when it is done: a process stops once the storage holds N (so a resumed
study runs only the rest; processes working together may finish a few more). A trial interrupted
(Ctrl-C, a kill) is left failed in the storage and not counted. Each run writes its own folder,
``<out>/runs/trial<number>__seed<i>`` (``__seeds<a>-<b>`` for a batch): trial numbers come from the
storage, so two processes never write the same folder. Each trial draws from a sampler seeded by
``run.seed`` and its number: the same command on a fresh storage draws the same trials, and
processes working on one study draw different ones.

At the end (under a lock of the out folder, so that one process writes at a time): ``best.toml``, the
base config with the best trial's settings, which ``train.py --config best.toml`` runs, and
``trials.csv``, every trial's number, state, figure and settings.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from torchsga._atomic import write_text
from torchsga.experiment.callbacks import Callback
from torchsga.experiment.config import Config, ConfigError, settings_table, sweepable
from torchsga.experiment.loop import RunDiverged, RunResult
from torchsga.experiment.rundir import RunFolderError, RunLock
from torchsga.experiment.runner import run
from torchsga.optim import NonFiniteRewardError
from torchsga.stats import mean_ci
from torchsga.studies.registry import StudyCall
from torchsga.studies.tune.space import Dimension, parse_search
from torchsga.studies.writing import markdown_table, write_csv

__all__ = ["tune", "TuneResult", "ReportToTrial", "batched", "trial_configs", "toml_text", "SAMPLERS", "PRUNERS"]

SAMPLERS = ("tpe", "random")
PRUNERS = ("median", "none")


def _optuna() -> Any:
    try:
        import optuna
    except ModuleNotFoundError:
        raise ModuleNotFoundError('--experiment tune needs Optuna, which is not installed: pip install '
                                  '"torchsga[tune]"') from None
    return optuna


class ReportToTrial(Callback):
    """Reports each interval record's figure to an Optuna ``trial`` (``trial.report(value, offset +
    step)``) and stops the run (returns False) when ``trial.should_prune()``; ``pruned_at`` is then
    the step reported. The figure: ``charts/mean_<report>_100`` where the record has it, else (no
    episode has ended: a continuing task) ``charts/mean_reward``, but for an ``episodic`` task (a
    Gymnasium id), whose records before the first episode's end report nothing."""

    reads_runner = False  # the record alone: the fused kernel may run many intervals per call

    def __init__(self, trial: Any, report: str = "return", offset: int = 0, episodic: bool = False) -> None:
        self.trial, self.key, self.offset, self.episodic = trial, f"charts/mean_{report}_100", offset, episodic
        self.pruned_at: int | None = None

    def on_interval(self, runner: Any, record: dict[str, float]) -> bool:
        value = record.get(self.key)
        if value is None and not self.episodic and "charts/episodes" not in record:
            value = record.get("charts/mean_reward")
        if value is None or not math.isfinite(value):
            return True
        step = self.offset + int(record["step"])
        self.trial.report(float(value), step)
        if self.trial.should_prune():
            self.pruned_at = step
            return False
        return True


def batched(config: Config, space: Sequence[Dimension]) -> bool:
    """Whether a trial's seeds run as one batch: trials mode, every searched setting taken per agent."""
    return config.mode == "trials" and all(d.name in sweepable(config.run.learner) for d in space)


def trial_configs(base: Config, params: dict[str, Any], seeds: int, number: int, runs: Path | None,
                  batch: bool) -> list[tuple[Config, int]]:
    """The runs of trial ``number`` with ``params``: ``(config, first seed index)`` each (one
    config for a batch of ``seeds``, else one per seed; see the module docs). ``runs``: the folder of
    the run folders (None: no logging)."""
    out = []
    mode = base.mode
    for i in [0] if batch else range(seeds):
        if mode == "trials":
            settings: dict[str, Any] = {"run.trials": seeds if batch else 1,
                                        "run.first_trial": base.run.first_trial + i}
        else:
            settings = {"run.seed": base.run.seed + i}
        name = f"trial{number:04d}__" + (f"seeds0-{seeds - 1}" if batch else f"seed{i}")
        if runs is not None:
            settings.update({"log.logdir": str(runs), "log.run_name": name})
        out.append((base.replace(**params, **settings), i))
    return out


def _figures(result: RunResult) -> list[float]:
    """The per-seed final figures of one run: trials mode, each trial's; shared mode, the run's."""
    if result.config.mode == "trials":
        return [float(x) for x in result.final_per_trial.double().tolist()]
    return [result.final_mean]


class TuneResult:
    """What :func:`tune` leaves: the Optuna ``study``, the ``best.toml`` and ``trials.csv`` paths."""

    def __init__(self, study: Any, files: dict[str, Path], ran: int) -> None:
        self.study, self.files, self.ran = study, files, ran

    def summary(self) -> str:
        optuna = _optuna()
        states = [t.state for t in self.study.trials]
        count = {s.name.lower(): states.count(s) for s in (optuna.trial.TrialState.COMPLETE,
                                                           optuna.trial.TrialState.PRUNED,
                                                           optuna.trial.TrialState.FAIL)}
        done = ", ".join(f"{n} {k}" for k, n in count.items() if n)
        try:
            best = self.study.best_trial
        except ValueError:
            return f"study {self.study.study_name}: {len(states)} trials ({done}), none complete"
        params = _params(best.params)
        ci, seeds = best.user_attrs.get("ci95", math.nan), best.user_attrs.get("seeds")
        # one seed has no interval: its figure alone
        figure = (f"{best.value:.3f} (one seed)" if seeds == 1 or not math.isfinite(ci)
                  else f"{best.value:.3f} +- {ci:.3f} (mean of {seeds} seeds, 95% CI)")
        return (f"study {self.study.study_name}: {len(states)} trials ({done}; {self.ran} run by this process): best "
                f"trial {best.number}: {params}: {figure} | {', '.join(str(p) for p in self.files.values())}")


def _sampler(optuna: Any, name: str, seed: int) -> Any:
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    raise ConfigError(f"Invalid sampler value: {name!r} (expected one of {', '.join(SAMPLERS)})")


def _pruner(optuna: Any, pruner: Any, steps: int) -> Any:
    if pruner == "median":  # as the RL Zoo's: five trials first, and none pruned in its first third
        return optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=steps // 3)
    if pruner == "none":
        return optuna.pruners.NopPruner()
    if isinstance(pruner, optuna.pruners.BasePruner):
        return pruner
    raise ConfigError(f"Invalid pruner value: {pruner!r} (expected one of {', '.join(PRUNERS)} or an optuna pruner)")


def _rdb_storage(optuna: Any, url: str) -> Any:
    """Optuna's RDB storage at ``url``. Processes started together on a new SQLite file race to create
    its tables and stamp its schema's version, and the loser's statement fails (the table exists, the
    version row is there): it tries again, finding them made."""
    import sqlalchemy.exc

    for attempt in range(5):
        try:
            return optuna.storages.RDBStorage(url)
        except (sqlalchemy.exc.OperationalError, sqlalchemy.exc.IntegrityError):
            if attempt == 4:
                raise
            time.sleep(0.1 * (attempt + 1))
    raise AssertionError("unreachable")


def _identity(base: Config, space: Sequence[Dimension], seeds: int) -> dict[str, str]:
    """What a study is: the searched specs, the seeds and the base settings (user attributes that a
    resumed study must match)."""
    flat = {k: v for k, v in base.flat().items() if not k.startswith("log.") and k != "run.threads"}
    return {"search": json.dumps([d.spec for d in space]), "seeds": str(seeds),
            "base": json.dumps(flat, sort_keys=True, default=str)}


def tune(config: Config, search: Sequence[str], *, trials: int = 20, seeds: int = 1, sampler: str = "tpe",
         pruner: Any = "median", storage: Any = None, study_name: str = "tune", out: str | Path = "reports/tune",
         log: bool = True, callbacks: Sequence[Callback] = (), echo: Any = print) -> TuneResult:
    """Run (or resume) the Optuna study of ``config`` over ``search`` (see the module docs) until its
    storage holds ``trials`` finished trials; write ``best.toml`` and ``trials.csv`` to ``out``.
    ``storage``: an RDB URL (default ``sqlite:///<out>/study.db``) or an Optuna storage; ``pruner``: a name of
    :data:`PRUNERS` or an Optuna pruner; ``log``: each run writes its folder under ``<out>/runs``;
    ``callbacks``: given to every run, after the pruning one."""
    optuna = _optuna()
    config.validate()
    space = parse_search(search)
    for name, value in (("trials", trials), ("seeds", seeds)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"Invalid {name} value: {value!r} (expected an integer >= 1)")
    if sampler not in SAMPLERS:
        raise ConfigError(f"Invalid sampler value: {sampler!r} (expected one of {', '.join(SAMPLERS)})")
    if config.run.sweep or config.run.resume:
        raise ConfigError("Invalid sweep/resume value: --experiment tune runs its own trials from fresh runs "
                          "(leave out --sweep and --resume)")
    for d in space:  # each dimension applies to this config (a crawler setting on CartPole, say)
        try:
            config.replace(**{d.name: d.first})
        except ConfigError as e:
            raise ConfigError(f"Invalid search value: {d.spec!r} ({e})") from None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    storage = storage or f"sqlite:///{(out / 'study.db').resolve()}"
    if isinstance(storage, optuna.storages.BaseStorage):
        rdb = storage
    elif isinstance(storage, str) and "://" in storage:
        rdb = _rdb_storage(optuna, storage)
    else:
        raise ConfigError(f"Invalid storage value: {storage!r} (expected a database URL such as sqlite:///tune.db, "
                          "or an optuna storage)")
    where = storage if isinstance(storage, str) else f"the {type(storage).__name__}"
    identity = _identity(config, space, seeds)
    existing = [s for s in optuna.study.get_all_study_summaries(rdb) if s.study_name == study_name]
    study = optuna.create_study(storage=rdb, study_name=study_name, direction="maximize", load_if_exists=True,
                                sampler=_sampler(optuna, sampler, config.run.seed),
                                pruner=_pruner(optuna, pruner, config.run.steps))
    if existing:
        differ = [k for k, v in identity.items() if study.user_attrs.get(k) != v]
        if differ:
            raise ConfigError(f"Invalid study_name value: {study_name!r} (the study in {where} was made with other "
                              f"{' and '.join(differ)}: choose another --study-name, or the same settings to "
                              "resume it)")
    else:
        for k, v in identity.items():
            study.set_user_attr(k, v)
    finished = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    left = trials - len(study.get_trials(deepcopy=False, states=finished))
    batch = batched(config, space)
    runs = out / "runs" if log else None
    ran = 0

    def objective(trial: Any) -> float:
        params = {d.name: d.suggest(trial) for d in space}
        figures: list[float] = []
        dirs = []
        for cfg, i in trial_configs(config, params, seeds, trial.number, runs, batch):
            reporter = ReportToTrial(trial, cfg.log.report, offset=i * cfg.run.steps, episodic=cfg.gymnasium)
            try:
                result = run(cfg, log=log, callbacks=[reporter, *callbacks])
            except (RunDiverged, NonFiniteRewardError) as e:
                trial.set_user_attr("diverged", str(e).splitlines()[0])
                raise optuna.TrialPruned(f"diverged: {e}") from None
            if result.run_dir is not None:
                dirs.append(result.run_dir.name)
            trial.set_user_attr("run_dirs", dirs)
            if reporter.pruned_at is not None:
                raise optuna.TrialPruned(f"pruned at step {reporter.pruned_at}")
            figures += _figures(result)
        seen = torch.tensor([f for f in figures if not math.isnan(f)], dtype=torch.float64)
        if not seen.numel():  # no episode ended in any seed: a figure Optuna cannot rank
            raise optuna.TrialPruned("no figure: no episode ended")
        mean, half = mean_ci(seen)  # the mean over seeds, with its 95% t-interval (NaN for one seed)
        trial.set_user_attr("figures", figures)
        trial.set_user_attr("seeds", int(seen.numel()))
        trial.set_user_attr("ci95", half)
        return mean

    if left > 0:
        how = f"one batch of {seeds} seeds" if batch else f"one run per seed, {seeds} seed{'s' * (seeds > 1)}"
        echo(f"study {study_name} in {where}: {left} of {trials} trials to run ({how} per trial)")
    # ask and tell: each trial's draws come from a sampler seeded by (run.seed, trial number), so that a
    # study is reproducible and processes working on one study draw different settings
    while len(study.get_trials(deepcopy=False, states=finished)) < trials:
        trial = study.ask()
        study.sampler = _sampler(optuna, sampler, int(np.random.SeedSequence([config.run.seed, trial.number])
                                                      .generate_state(1)[0]))
        ran += 1
        try:
            value = objective(trial)
        except optuna.TrialPruned as e:
            study.tell(trial, state=optuna.trial.TrialState.PRUNED)
            echo(f"trial {trial.number}: {_params(trial.params)}: pruned ({e})")
            continue
        except BaseException:  # an error, Ctrl-C: the trial is stored as failed, and the study stops
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
            raise
        study.tell(trial, value)
        echo(f"trial {trial.number}: {_params(trial.params)}: {value:.4g}")
    return TuneResult(study, _write_results(study, config, out, echo, [d.name for d in space]), ran)


def _params(params: dict[str, Any]) -> str:
    return " ".join(f"{k}={_shown(v)}" for k, v in params.items())


def _setting_value(name: str, value: Any, searched: Sequence[str]) -> Any:
    """An Optuna parameter as the setting's value (an integer setting's float, if any, made int).
    ``name`` comes from the study's storage (a database anyone may have written): it must be one of
    the ``searched`` settings."""
    if name not in searched:
        raise ConfigError(f"Invalid parameter name in the study's storage: {name!r} (expected one of the searched "
                          f"settings: {', '.join(searched)})")
    default = settings_table()[name].field.default
    return int(value) if isinstance(default, int) and not isinstance(default, bool) and float(value).is_integer() \
        else value


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"Invalid value: {value!r} (TOML settings are finite numbers)")
        return repr(value)
    return json.dumps(str(value))  # a TOML basic string: JSON's escapes are TOML's


def toml_text(config: Config, header: Sequence[str] = ()) -> str:
    """``config`` as a TOML file for ``--config``: the settings that differ from the defaults, by table
    (``run.resume`` and ``log.run_name`` left out: a new run of these settings), after ``header``
    comment lines."""
    table = settings_table()
    tables: dict[str, list[str]] = {}
    for name, value in config.flat().items():
        s = table[name]
        if value == s.field.default or name in ("run.resume", "log.run_name"):
            continue
        tables.setdefault(s.section, []).append(f"{s.field.name} = {_toml_value(value)}")
    lines = [f"# {h}" for h in header]
    for section, items in tables.items():
        lines += ["", f"[{section}]", *items]
    return "\n".join(lines).lstrip("\n") + "\n"


def _write_results(study: Any, config: Config, out: Path, echo: Any, searched: Sequence[str]) -> dict[str, Path]:
    """``best.toml`` and ``trials.csv``, written by one process at a time (the out folder's lock);
    ``searched``: the names of the searched settings (the only parameter names a trial may hold)."""
    lock = RunLock(out)
    for _ in range(200):
        try:
            lock.acquire()
            break
        except RunFolderError:
            time.sleep(0.05)
    else:
        raise RunFolderError(f"{out} stays locked by another process: best.toml and trials.csv are not written")
    try:
        trials = study.get_trials(deepcopy=False)
        names = list(dict.fromkeys(k for t in trials for k in t.params))
        files = {"trials_csv": write_csv(out / "trials.csv", ["trial", "state", "value", *names, "run_dirs"],
                                         [[t.number, t.state.name.lower(), "" if t.value is None else f"{t.value:.6g}",
                                           *(t.params.get(n, "") for n in names),
                                           " ".join(t.user_attrs.get("run_dirs", []))] for t in trials])}
        complete = [t for t in trials if t.value is not None and t.state.name == "COMPLETE"]
        if complete:
            best = max(complete, key=lambda t: t.value)  # the first of equals, as study.best_trial
            settings = {k: _setting_value(k, v, searched) for k, v in best.params.items()}
            text = toml_text(config.replace(**settings), [
                f"the best trial ({best.number}) of the Optuna study {study.study_name}: {best.value:.6g}, the mean "
                f"final figure of {best.user_attrs.get('seeds', '?')} seeds",
                "run it: python train.py --config best.toml"])
            files["best_toml"] = write_text(out / "best.toml", text)
            rows = sorted(complete, key=lambda t: -t.value)[:10]
            for line in markdown_table(["trial", "value", *names], "r" * (len(names) + 2),
                                       [[t.number, f"{t.value:.3f}", *(_shown(t.params.get(n)) for n in names)]
                                        for t in rows]):
                echo(line)
    finally:
        lock.release()
    return files


def _shown(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


# ---- the command line ------------------------------------------------------------------------------
#: the run flags a tuner sets itself, with what to use instead
_REFUSED = {"--trials": "--seeds N sets the trials of each run in trials mode",
            "--run-name": "the runs are named trial<number>__seed<i>",
            "--logdir": "the runs go in <--out>/runs", "--resume": "the study resumes from --storage",
            "--sweep": "--search replaces the grid"}


def add_arguments(group: Any) -> None:
    """The options of ``--experiment tune``."""
    group.add_argument("--search", action="append", default=None, metavar="SPEC",
                       help="a searched setting (repeat for each): NAME=LOW:HIGH, NAME=log:LOW:HIGH or "
                       "NAME=choice:A,B (torchsga.studies.tune.space)")
    group.add_argument("--tune-trials", type=int, default=20, metavar="N",
                       help="finished trials the study holds when done (default: 20)")
    group.add_argument("--seeds", type=int, default=1, metavar="N", help="seeds per trial, their figures averaged "
                       "(default: 1; trials mode: one batched run where every searched setting is per agent)")
    group.add_argument("--sampler", choices=SAMPLERS, default="tpe", help="Optuna sampler (default: tpe)")
    group.add_argument("--pruner", choices=PRUNERS, default="median", help="Optuna pruner (default: median)")
    group.add_argument("--storage", default=None, metavar="URL",
                       help="Optuna storage, e.g. sqlite:///tune.db (default: sqlite:///<--out>/study.db)")
    group.add_argument("--study-name", default="tune", metavar="NAME", help="the study's name in the storage "
                       "(default: tune)")


def from_command_line(call: StudyCall) -> int:
    """``train.py --experiment tune``: :func:`tune` with the parsed options."""
    a = call.args
    if not a.search:
        raise ConfigError("--experiment tune needs at least one --search SPEC, e.g. --search 'sga.lr=log:0.01:1'")
    for flag in call.given:
        if flag in _REFUSED:
            raise ConfigError(f"{flag} does not apply to --experiment tune: {_REFUSED[flag]}")
    try:
        result = tune(call.config, a.search, trials=a.tune_trials, seeds=a.seeds, sampler=a.sampler, pruner=a.pruner,
                      storage=a.storage, study_name=a.study_name, out=call.out, echo=call.log)
    except ModuleNotFoundError as e:
        call.log(f"train.py: error: {e}")
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C in a run (its checkpoint saved): the trial is left failed in the storage
        call.log("\ninterrupted: the study keeps its finished trials; rerun the same command to resume it")
        return getattr(e, "exit_status", 130)  # 128 + the signal's number, as train.py exits on one
    call.log(result.summary())
    return 0
