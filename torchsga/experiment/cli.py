"""The command line of ``train.py``, generated from :class:`~torchsga.experiment.config.Config`."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from typing import Any

from torchsga.experiment.checkpoint import CheckpointError, load_checkpoint
from torchsga.experiment.config import ENV_PRESETS, Config, ConfigError, check_values, read_toml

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="train.py",
        description="Train SGA, Q-learning or JSJ on the crawler (Kimura, Miyazaki & Kobayashi 1997). "
        "Defaults: the paper's SGA at 16 cells, 100 trials x 10,000 steps. Settings come from the "
        "defaults, then --config FILE, then the flags.",
    )
    parser.add_argument("--config", metavar="FILE", help="TOML file whose keys are the option names below (with _)")
    parser.add_argument("--experiment", choices=["paper"], default=None,
                        help="run a preset experiment instead: 'paper' reproduces section 4.3 into reports/paper/")
    parser.add_argument("--out", default="reports/paper", help="output folder of --experiment paper")
    hints = typing.get_type_hints(Config)
    for f in dataclasses.fields(Config):
        flag = "--" + f.name.replace("_", "-")
        help_text = f"{f.metadata['help']} (default: {f.default!r})"
        if hints[f.name] is bool:
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS, help=help_text)
            continue
        parser.add_argument(
            flag, dest=f.name, type=_value_parser(f.name, hints[f.name]), default=argparse.SUPPRESS,
            choices=f.metadata.get("choices"), help=help_text, metavar=f.name.upper(),
        )
    return parser


def parse_config(argv: list[str] | None = None) -> tuple[Config, argparse.Namespace]:
    """Defaults (or, with ``--resume``, the checkpoint's settings), then the env's preset for the
    settings not given, then the TOML file, then the flags; raises ConfigError on a bad setting."""
    parser = build_parser()
    ns = parser.parse_args(argv)
    names = {f.name for f in dataclasses.fields(Config)}
    given = check_values({k: v for k, v in vars(ns).items() if k in names}, source="the command line")
    file_values = read_toml(ns.config) if ns.config else {}
    resume = given.get("resume", file_values.get("resume", ""))
    if resume:  # a setting that conflicts with the checkpoint's is refused when it is loaded
        base = {k: v for k, v in load_checkpoint(resume)["config"].items() if k in names and k != "resume"}
        base = check_values(base, source=f"checkpoint {resume}")
    else:
        env = given.get("env", file_values.get("env", Config.env))
        base = {k: v for k, v in ENV_PRESETS.get(env, {}).items() if k not in given and k not in file_values}
    return Config(**{**base, **file_values, **given}), ns


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        config, ns = parse_config(argv)
    except (ConfigError, CheckpointError) as e:
        parser.error(str(e))  # exits with status 2
    if config.threads:
        import torch

        torch.set_num_threads(config.threads)  # the script's choice for this process, not the library's
    if ns.experiment == "paper":
        from torchsga.experiment.paper import run_paper

        run_paper(ns.out, base=config)
        return 0
    from torchsga.experiment.runner import RunInterrupted, run

    try:
        if config.env != "crawler":
            from torchsga.experiment.gym_runner import run_gym

            result = run_gym(config)
        else:
            result = run(config)
    except RunInterrupted as e:
        print(f"\n{e}; resume with: python train.py --resume {e.checkpoint}", file=sys.stderr)  # its settings come from the checkpoint
        return 130
    except (ConfigError, CheckpointError) as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return 2
    print(result.summary())
    return 0
