"""The command line of ``train.py``, generated from :class:`~torchsga.experiment.config.Config`."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from typing import Any

from torchsga.experiment.checkpoint import CheckpointError
from torchsga.experiment.config import ENV_PRESETS, Config, ConfigError, config_from_dict, load_toml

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
    """Defaults, then the TOML file, then the flags; raises ConfigError on a bad setting."""
    parser = build_parser()
    ns = parser.parse_args(argv)
    names = {f.name for f in dataclasses.fields(Config)}
    given = {k: v for k, v in vars(ns).items() if k in names}
    file_values: dict[str, Any] = {}
    if ns.config:
        file_values = load_toml(ns.config).to_dict()
        file_keys = _toml_keys(ns.config)
        file_values = {k: v for k, v in file_values.items() if k in file_keys}
    env = given.get("env", file_values.get("env", Config.env))
    preset = {k: v for k, v in ENV_PRESETS.get(env, {}).items() if k not in given and k not in file_values}
    config = config_from_dict({**preset, **file_values}, Config(), source=f"config file {ns.config}" if ns.config else "defaults")
    return config_from_dict(given, config, source="the command line"), ns


def _toml_keys(path: str) -> set[str]:
    from torchsga.experiment.config import tomllib

    with open(path, "rb") as fh:
        return set(tomllib.load(fh))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        config, ns = parse_config(argv)
    except ConfigError as e:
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
        print(f"\n{e}; resume with: python train.py --resume {e.checkpoint}", file=sys.stderr)
        return 130
    except (ConfigError, CheckpointError) as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return 2
    print(result.summary())
    return 0
