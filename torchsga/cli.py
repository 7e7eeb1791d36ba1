"""The command line of ``train.py``, generated from the settings of
:class:`~torchsga.experiment.config.Config`: one flag per setting, its dotted name (``--sga.lr``),
with the short flag of the shipped settings beside it (``--lr``), grouped by section. The learners'
sections come from their registry, so a learner registered before :func:`main` runs has its flags."""

from __future__ import annotations

import argparse
import sys
import types
import typing
from pathlib import Path
from typing import Any

import torch

from torchsga.experiment.checkpoint import CheckpointError, CheckpointWriteError, load_checkpoint, saved_config
from torchsga.experiment.config import (
    Config,
    ConfigError,
    blame_preset,
    check_flat,
    preset_settings,
    read_toml,
    resolve_mode,
    sections,
    settings_table,
)
from torchsga.experiment.distributed import RankFailure, init_from_env
from torchsga.experiment.loop import RunDiverged, RunInterrupted, step_size
from torchsga.experiment.preflight import check_threads
from torchsga.experiment.runner import run, run_sweep
from torchsga.learners.registry import learner_spec, registered_learners
from torchsga.optim import NonFiniteRewardError
from torchsga.studies.registry import (
    StudyCall,
    add_study_arguments,
    chosen_study,
    import_named_studies,
    study_options,
)

__all__ = ["build_parser", "parse_config", "main"]


def _value_parser(name: str, hint: Any) -> Any:
    args = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    if args == (int,):
        return int
    if args == (float,):
        return float
    if args == (str,):
        return str

    def parse(text: str) -> Any:  # a union such as int | str: try the number first
        for t in args:
            if t is str:
                continue
            try:
                return t(text)
            except ValueError:
                pass
        if str in args:
            return text
        raise argparse.ArgumentTypeError(f"invalid value {text!r} for --{name}")

    parse.__name__ = " or ".join(t.__name__ for t in args)
    return parse


def build_parser(shown: tuple[Config, dict[str, Any]] | None = None, *, exit_on_error: bool = True
                 ) -> argparse.ArgumentParser:
    """The parser of ``train.py``; ``shown`` (the config a run would use and the preset values in it)
    makes ``--help`` show those values beside the defaults."""
    description = ("Train SGA, Q-learning or JSJ on any environment: the paper's crawler (default: the paper's "
                   "SGA at 16 cells, 100 trials x 10,000 steps), a shipped POMDP, a user's registered tensor env or a "
                   "Gymnasium id; as K independent trials or one shared policy. Settings come from the defaults, then "
                   "the env's preset, then --config FILE, then the flags.")
    config, preset = shown if shown is not None else (None, {})
    if config is not None:
        values = ", ".join(f"--{k.replace('_', '-')} {v!r}" for k, v in preset.items()) or "none that applies"
        description += (f" This run: env {config.env.id} in {config.mode} mode, learner {config.run.learner}; "
                        f"the env's preset sets {values} (each flag overrides its value); 'this run:' below marks "
                        "every value that differs from the default.")
    parser = argparse.ArgumentParser(prog="train.py", description=description, exit_on_error=exit_on_error)
    parser.add_argument("--config", metavar="FILE", help="TOML file with the tables below ([run], [sga], ...)")
    add_study_arguments(parser)  # --experiment, --out and each study's own options, from the study registry
    groups = {name: parser.add_argument_group(f"[{name}]", (cls.__doc__ or "").strip())
              for name, cls in sections().items()}
    for name, setting in settings_table().items():
        f, group = setting.field, groups[setting.section]
        flag = f"--{name.replace('_', '-')}"
        alias = f"--{setting.alias.replace('_', '-')}" if setting.alias else None
        text = f.metadata["help"]
        if name == "run.learner":
            text += ": " + "; ".join(learner_spec(n).description or n for n in registered_learners())
        help_text = (f"{f'(or {alias}) ' if alias else ''}{text} (default: {f.default!r}"
                     f"{_shown(config, preset, name, f.default)})")
        hint = typing.get_type_hints(sections()[setting.section])[f.name]
        # the short flag is an action of its own, left out of the help, so that an error names the flag typed
        for option, shown in ((flag, help_text), *([(alias, argparse.SUPPRESS)] if alias else [])):
            if hint is bool:
                group.add_argument(option, dest=name, action=argparse.BooleanOptionalAction,
                                   default=argparse.SUPPRESS, help=shown)
                continue
            choices = registered_learners() if name == "run.learner" else f.metadata.get("choices")
            group.add_argument(option, dest=name, type=_value_parser(option[2:], hint), default=argparse.SUPPRESS,
                               choices=choices, help=shown, metavar=f.name.upper())
    groups["run"].add_argument("--fast", dest="fast", action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                               help=argparse.SUPPRESS)  # --fast: --run.kernel auto; --no-fast: general
    return parser


def _shown(config: Config | None, preset: dict[str, Any], key: str, default: Any) -> str:
    if config is None or (value := config.flat()[key]) == default:
        return ""
    return f"; this run: {value!r}" + (" from the env's preset" if key in preset else "")


def _help_values(argv: list[str]) -> tuple[Config, dict[str, Any]] | None:
    """For ``--help``: the config the rest of ``argv`` would run and the preset values in it; None for a
    resumed run or arguments that do not parse (the plain help is shown then)."""
    rest = [a for a in argv if a not in ("-h", "--help")]
    if not rest:
        return None
    try:
        ns, _ = build_parser(exit_on_error=False).parse_known_args(rest)
        merged = _settings(ns)
        if merged.get("run.resume"):
            return None
        preset = preset_settings(merged)
        return Config().replace(**{**preset, **merged}), preset
    except (argparse.ArgumentError, ValueError, OSError):
        return None


#: the options that are not Config fields but the studies' (:func:`study_options`), and ``preset`` (the
#: preset values parse_config took)
_RESERVED = frozenset({"config", "preset"})


def parse_config(argv: list[str] | None = None) -> tuple[Config, argparse.Namespace]:
    """Defaults (or, with ``--resume``, the checkpoint's settings), then the preset of the env and
    mode for the settings not given, then the TOML file, then the flags; raises ConfigError on a
    bad setting."""
    argv = sys.argv[1:] if argv is None else list(argv)
    import_named_studies(argv)  # a user's --experiment module:name adds its options to the parser
    parser = build_parser(_help_values(argv) if {"-h", "--help"} & set(argv) else None)
    ns = parser.parse_args(argv)
    merged = _settings(ns)
    resume = merged.get("run.resume", "")
    if resume:  # a setting that conflicts with the checkpoint's is refused when it is loaded
        saved = load_checkpoint(resume)
        base = saved_config(saved, resume)
        base.pop("run.resume", None)
        was = base.get("env.id", Config().env.id)
        env = merged.get("env.id", was)  # checked first: the other settings of another env would not apply
        _check_module_asked(resume, was, merged.get("env.id"))
        mode = resolve_mode(env, merged.get("run.mode", base.get("run.mode", "auto")))
        if env != was or mode != saved.get("mode", mode):
            raise CheckpointError(f"Checkpoint {resume} is of env {was!r} in {saved.get('mode')} mode, "
                                  f"not of env {env!r} in {mode} mode: it resumes only as the run that wrote it "
                                  "(leave out --env and --mode)")
        _check_resume_folder(resume, merged)
    else:
        base = preset_settings(merged)
    ns.preset = base if not resume else {}
    try:
        return Config().replace(**{**base, **merged}), ns
    except ConfigError as e:
        raise blame_preset(e, ns.preset, merged) from None


def _settings(ns: argparse.Namespace) -> dict[str, Any]:
    """The settings that parsed arguments give: the TOML file's (``--config``), then the flags'."""
    reserved = _RESERVED | study_options()
    given = check_flat({k: v for k, v in vars(ns).items() if k not in reserved}, source="the command line")
    return {**(read_toml(ns.config) if ns.config else {}), **given}


def _check_module_asked(resume: str, saved_env: Any, given_env: Any) -> None:
    """A checkpoint's env ``module:id`` names a module that resolving it would import: that is done
    only when the command line (or its TOML file) gives the same id, never on the file's word."""
    if isinstance(saved_env, str) and ":" in saved_env and given_env is None:
        module = saved_env.partition(":")[0]
        raise CheckpointError(f"Checkpoint {resume} is of env {saved_env!r}, which imports the module {module!r}; "
                              "torchsga does not import a module named inside a checkpoint: if you trust it, resume "
                              f"with --resume {resume} --env {saved_env}")


def _check_resume_folder(resume: str, merged: dict[str, Any]) -> None:
    """A resumed run continues in its checkpoint's folder: a --logdir or --run-name naming another is an
    error rather than silently ignored."""
    folder = Path(resume).resolve().parent
    logdir, name = merged.get("log.logdir"), merged.get("log.run_name")
    if (logdir is not None and Path(logdir).resolve() != folder.parent) or (name and name != folder.name):
        given = " and ".join(f"--{k} {v!r}" for k, v in (("logdir", logdir), ("run-name", name)) if v)
        raise ConfigError(f"Invalid resume value: {resume!r} continues the run in its own folder {folder}; {given} "
                          "would not be used: leave it out")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        config, ns = parse_config(argv)
    except (ConfigError, CheckpointError) as e:
        parser.error(str(e))  # exits with status 2
    if config.run.threads:
        try:
            check_threads(config)
        except ConfigError as e:
            parser.error(str(e))

        torch.set_num_threads(config.run.threads)  # the script's choice for this process, not the library's

    try:
        group = init_from_env(config.run.device)  # torchrun's WORLD_SIZE > 1: this process runs one block
    except ConfigError as e:
        parser.error(str(e))
    try:
        return _main(parser, config, ns, group)
    except RankFailure as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return 1
    finally:
        if group is not None:
            import torch.distributed as dist

            dist.destroy_process_group()


def _main(parser: argparse.ArgumentParser, config: Config, ns: argparse.Namespace, group: Any) -> int:
    try:
        study = chosen_study(ns)
    except ValueError as e:
        parser.error(str(e))
    if study is not None:
        if group is not None:
            parser.error(f"--experiment {study.name} runs in one process (it starts its own runs): start it without "
                         "torchrun")
        table = settings_table()  # the flags as typed: a setting's short flag where it has one
        given = [table[k].flag if k in table else f"--{k.replace('_', '-')}" for k in vars(ns)
                 if k not in _RESERVED | study_options()]
        call = StudyCall(config, ns, Path(ns.out or study.default_out), tuple(given + (["--config"] if ns.config else [])))
        try:
            return study.run(call)
        except ValueError as e:  # ConfigError among them
            parser.error(str(e))
    try:
        # a shared-mode sweep is one run per setting (run_sweep); a trials-mode one is one batched run
        result = (run_sweep if config.run.sweep and config.mode == "shared" else run)(config, group=group)
    except RunInterrupted as e:  # the resumed run's settings come from the checkpoint
        how = "python train.py" if group is None else f"torchrun --nproc-per-node {group.world} train.py"
        resume = f"; resume with: {how} --resume {e.checkpoint}" if e.checkpoint is not None else ""
        print(f"\n{e}{resume}", file=sys.stderr)
        return e.exit_status  # 128 + the signal's number, as if the signal had ended the process
    except (ConfigError, CheckpointError) as e:
        if isinstance(e, ConfigError):
            e = blame_preset(e, ns.preset, config.flat())
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return 2
    except CheckpointWriteError as e:  # a full disk, a read-only file system: one line, the resume command
        how = "python train.py" if group is None else f"torchrun --nproc-per-node {group.world} train.py"
        resume = f"; once the folder can be written again, resume with: {how} --resume {e.path}" if e.path.is_file() \
            else ""
        print(f"{parser.prog}: error: {e}{resume}", file=sys.stderr)
        return 2
    except RunDiverged as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return 2
    except NonFiniteRewardError:
        print(f"{parser.prog}: error: the run diverged: a reward is NaN or infinite (the policy's weights or actions "
              f"overflowed); lower {step_size(config)}", file=sys.stderr)
        return 2
    if group is None or group.primary:
        print(result.summary() + ("" if group is None else f" | {group.world} processes ({group.backend})"))
    return 0


