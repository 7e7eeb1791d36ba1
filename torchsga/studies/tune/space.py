"""The search space of ``train.py --experiment tune``: one ``--search`` spec per setting.

======================================  =====================================================================
spec                                    what Optuna draws
======================================  =====================================================================
``sga.gamma=0.8:0.99``                  uniform in [0.8, 0.99] (an integer setting: integers, both ends in)
``sga.lr=log:0.01:1.0``                 log-uniform in [0.01, 1.0] (low > 0)
``policy.hidden_sizes=choice:32,64``    one of the values, each read as the setting's type; values that hold
                                        commas are separated by ``|``: ``choice:32|64,64``
======================================  =====================================================================

Names are the registered settings (:func:`~torchsga.experiment.config.settings_table`), dotted or
by their short flag (``lr``); both ends of a range and every choice pass the setting's own checks.
The settings that make a trial's figure comparable are not searched: the seeds (``--seeds`` sets
them), the trials and steps of a run, where it runs, and the ``log`` section (``log.report`` is
the figure itself).
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import dataclass
from typing import Any, Sequence

from torchsga.experiment.config import ConfigError, canonical, check_setting, sections, settings_table

__all__ = ["Dimension", "parse_search", "NOT_SEARCHED"]

#: settings a search may not vary, with the reason
NOT_SEARCHED = {
    "run.seed": "the seeds of a trial are --seeds",
    "run.first_trial": "the seeds of a trial are --seeds",
    "run.trials": "the trials of a run are --seeds in trials mode",
    "run.sweep": "a search replaces the grid",
    "run.resume": "every trial starts afresh",
    "run.steps": "every trial runs the same steps, so that their figures compare",
    "run.threads": "it changes no figure",
    "run.device": "it changes no figure",
}


@dataclass(frozen=True)
class Dimension:
    """One searched setting: ``kind`` ``float``, ``int`` (a range, ``log`` or not) or ``choice``."""

    name: str
    kind: str
    spec: str
    low: float = 0.0
    high: float = 0.0
    log: bool = False
    choices: tuple[Any, ...] = ()

    def suggest(self, trial: Any) -> Any:
        """The value Optuna's ``trial`` draws for this setting."""
        if self.kind == "choice":
            return trial.suggest_categorical(self.name, list(self.choices))
        if self.kind == "int":
            return trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log)
        return trial.suggest_float(self.name, self.low, self.high, log=self.log)

    @property
    def first(self) -> Any:
        """A value of the dimension (its low end, or its first choice), to check the config with."""
        return self.choices[0] if self.kind == "choice" else int(self.low) if self.kind == "int" else self.low


def _error(spec: str, why: str) -> ConfigError:
    return ConfigError(f"Invalid search value: {spec!r} ({why})")


def _types(name: str) -> tuple[type, ...]:
    s = settings_table()[name]
    hint = typing.get_type_hints(sections()[s.section])[s.field.name]
    return tuple(typing.get_args(hint)) if isinstance(hint, types.UnionType) else (hint,)


def _value(text: str, name: str, spec: str) -> Any:
    """``text`` as a value of setting ``name`` (the first of its types that reads it), checked."""
    allowed = _types(name)
    value: Any = None
    for t in allowed:
        if t is bool:
            if text.lower() in ("true", "false"):
                value = text.lower() == "true"
                break
            continue
        if t in (int, float):
            try:
                value = t(text)
            except ValueError:
                continue
            if t is float and not math.isfinite(value):
                raise _error(spec, f"{text!r} is not a finite number")
            break
        if t is str:
            value = text
            break
    if value is None:
        raise _error(spec, f"{text!r} is not a value of {name}, which takes {' or '.join(t.__name__ for t in allowed)}")
    try:
        check_setting(name, value)
    except ConfigError as e:
        raise _error(spec, str(e)) from None
    return value


def _dimension(spec: str) -> Dimension:
    if not isinstance(spec, str):
        raise ConfigError(f"Invalid search value: {spec!r} (expected a str such as 'sga.lr=log:0.01:1')")
    key, eq, body = spec.partition("=")
    key, body = key.strip(), body.strip()
    if not eq or not key or not body:
        raise _error(spec, "expected NAME=LOW:HIGH, NAME=log:LOW:HIGH or NAME=choice:A,B,...")
    name = canonical(key)
    if name not in settings_table():
        raise _error(spec, f"{key} is not a setting; expected a dotted name such as sga.lr or a short flag's name "
                     "such as lr (train.py --help lists them)")
    if name in NOT_SEARCHED or name.startswith("log."):
        why = NOT_SEARCHED.get(name, "the log section sets the figure and the files")
        raise _error(spec, f"{name} is not searched: {why}")
    if body.startswith("choice:"):
        text = body[len("choice:"):]
        parts = text.split("|") if "|" in text else text.split(",")
        if not text or any(not p.strip() for p in parts):
            raise _error(spec, "expected choice:A,B,... (or choice:A|B|... for values holding commas), no empty value")
        choices = tuple(_value(p.strip(), name, spec) for p in parts)
        if len(set(choices)) != len(choices):
            raise _error(spec, "a choice repeats")
        return Dimension(name, "choice", spec, choices=choices)
    log = body.startswith("log:")
    ends = (body[len("log:"):] if log else body).split(":")
    if len(ends) != 2 or not all(ends):
        raise _error(spec, "expected a range LOW:HIGH or log:LOW:HIGH, or choice:A,B,...")
    allowed = _types(name)
    if int not in allowed and float not in allowed:
        raise _error(spec, f"{name} takes {' or '.join(t.__name__ for t in allowed)}, not a number: use choice:A,B,...")
    kind = "float" if float in allowed else "int"
    try:
        low, high = (float(e) if kind == "float" else int(e) for e in ends)
    except ValueError:
        raise _error(spec, f"expected two {'numbers' if kind == 'float' else 'integers'} for {name}") from None
    if not (math.isfinite(low) and math.isfinite(high)) or not low < high:
        raise _error(spec, f"expected finite LOW < HIGH, got {low!r} and {high!r}")
    if log and low <= 0:
        raise _error(spec, f"a log range needs LOW > 0, got {low!r}")
    for end in (low, high):
        try:
            check_setting(name, end)
        except ConfigError as e:
            raise _error(spec, str(e)) from None
    return Dimension(name, kind, spec, float(low), float(high), log)


def parse_search(specs: Sequence[str]) -> list[Dimension]:
    """The dimensions of ``specs`` (the ``--search`` values, see the module docs), in the order given;
    a ConfigError naming the spec for anything else."""
    if isinstance(specs, str) or not specs:
        raise ConfigError(f"Invalid search value: {specs!r} (expected one or more specs, e.g. --search "
                          "'sga.lr=log:0.01:1' --search 'sga.gamma=0.8:0.99')")
    out: dict[str, Dimension] = {}
    for spec in specs:
        d = _dimension(spec)
        if d.name in out:
            raise _error(spec, f"{d.name} is searched twice (also by {out[d.name].spec!r})")
        out[d.name] = d
    return list(out.values())
