"""The experiment configuration: one dataclass whose fields carry their help text.

The CLI (``train.py``) is generated from it, and a TOML file (``--config``) may set any field.
"""

from __future__ import annotations

import dataclasses
import math
import time
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

__all__ = ["Config", "ConfigError", "ENV_PRESETS", "load_toml", "config_from_dict", "RESUMABLE_FIELDS"]


class ConfigError(ValueError):
    """A configuration that cannot run: unknown key, wrong type or invalid value."""


def _f(default: Any, help: str, **kw: Any) -> Any:
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class Config:
    """Everything that defines a crawler run (defaults: the paper's SGA at 16 cells)."""

    # what to run
    env: str = _f("crawler", "'crawler' (the paper's robot, batched trials) or a Gymnasium id with a Discrete or Box "
                  "action space, e.g. CartPole-v1 (one shared MLP policy on --num-envs envs)")
    learner: str = _f("sga", "learning method: sga (Bernoulli policy + SGAOptimizer), q (Q-learning: tabular on "
                      "cells, linear on continuous input) or jsj (Jaakkola-Singh-Jordan)", choices=("sga", "q", "jsj"))
    observation: int | str = _f(4, "cells per joint k (k*k grid cells, one-hot) or 'continuous' for (u1, u2, 1)")
    trials: int = _f(100, "independent trials, batched in one run (crawler)")
    steps: int = _f(10_000, "environment steps per trial (crawler); in total over all envs (Gymnasium)")
    seed: int = _f(1, "seed: the learner's generator gets seed, the environment's seed + 1")
    # SGA (section 4.2.1)
    lr: float = _f(0.4, "SGA learning rate alpha")
    gamma: float = _f(0.9, "SGA trace discount gamma")
    baseline: float | str = _f(0.01, "SGA reinforcement baseline b, or 'running' (mean of earlier rewards)")
    init_scale: float = _f(0.05, "SGA initial weights uniform in +-init_scale")
    # Q-learning (section 4.2.2)
    q_alpha: float = _f(0.4, "Q-learning rate alpha")
    q_gamma: float = _f(0.9, "Q-learning discount gamma")
    q_temp_numerator: float = _f(1000.0, "Boltzmann temperature temp = numerator / (offset + step)")
    q_temp_offset: float = _f(100.0, "Boltzmann temperature offset (see --q-temp-numerator)")
    # JSJ (section 4.2.3)
    jsj_gamma: float = _f(0.95, "JSJ evaluation discount gamma_t (fixed)")
    jsj_increment: float = _f(0.005, "JSJ policy-improvement increment added to the best action's weight")
    # Gymnasium tasks (--env ID): one MLP policy shared by num_envs envs, per-environment traces
    num_envs: int = _f(16, "Gymnasium: parallel environments sharing the policy")
    hidden_sizes: str = _f("64", "Gymnasium: hidden layer sizes of the MLP policy, e.g. 64,64 ('' for linear)")
    optimizer: str = _f("sgd", "Gymnasium: the torch optimizer taking the SGA direction as .grad: sga (plain SGA: "
                        "SGD, no options), sgd (takes --optim-kwargs, e.g. momentum=0.9), adam, rmsprop",
                        choices=("sga", "sgd", "adam", "rmsprop"))
    max_grad_norm: float = _f(0.0, "Gymnasium: clip the gradient norm to this (0: no clipping)")
    init_log_std: float = _f(0.0, "Gymnasium, Box actions: the Gaussian policy's initial log standard deviation")
    optim_kwargs: str = _f("", "Gymnasium: keyword arguments of the torch optimizer, e.g. betas=(0.9, 0.99)")
    env_kwargs: str = _f("", "Gymnasium: keyword arguments of gymnasium.make, e.g. sutton_barto_reward=True")
    target_return: float = _f(0.0, "Gymnasium: report the env step at which the mean of the last 100 episodes' "
                              "figure (--report) first reaches this (0: none)")
    report: str = _f("return", "Gymnasium: the per-episode figure of the summary and --target-return: the env's "
                     "return, or the episode length (CartPole's standard return when training on another reward)",
                     choices=("return", "length"))
    # the paper's future work: finite history windows
    history: int = _f(1, "observation = the last H observations concatenated (1: memory-less, the paper's setting)")
    history_action: bool = _f(False, "also append the previous action to the observation")
    # the crawler (docs/crawler.md)
    noise_std: float = _f(1.0, "sensor noise standard deviation, degrees")
    substeps: int = _f(8, "contact-integration substeps per step")
    # where and how
    device: str = _f("cpu", "torch device: cpu, cuda, cuda:1, ... or auto (cuda when available)")
    dtype: str = _f("float32", "floating dtype: float32 or float64", choices=("float32", "float64"))
    logdir: str = _f("runs", "directory holding one folder per run (TensorBoard, checkpoint, curve)")
    run_name: str = _f("", "run folder name; empty: crawler__<learner>__<obs>__seed<seed>__<unix time>")
    log_interval: int = _f(100, "steps between TensorBoard scalar records")
    hist_interval: int = _f(2_000, "steps between weight histograms (0: none)")
    checkpoint_interval: int = _f(0, "steps between checkpoints (0: only at the end and on Ctrl-C)")
    curve_bin: int = _f(100, "steps per bin of the stored per-trial learning curves")
    summary_window: int = _f(1_000, "final steps averaged for the summary's mean reward per step")
    fast: bool = _f(True, "on the CPU, step learner and crawler through the fused C kernel (torchsga.fast) when "
                    "it applies; --no-fast forces the general path (autograd for SGA)")
    threads: int = _f(0, "torch (and fused-kernel) threads for the run; 0 keeps torch's default")
    progress: bool = _f(True, "show a progress bar")
    resume: str = _f("", "checkpoint to resume from (same configuration; --steps may grow)")

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------------------------------
    def validate(self) -> None:
        for f in dataclasses.fields(self):
            _check_type(f, getattr(self, f.name))
            choices = f.metadata.get("choices")
            if choices and getattr(self, f.name) not in choices:
                raise ConfigError(f"Invalid {f.name} value: {getattr(self, f.name)!r} (expected one of {', '.join(choices)})")
        obs = self.observation
        if isinstance(obs, str) and obs != "continuous":
            raise ConfigError(f"Invalid observation value: {obs!r} (expected a cells-per-joint integer >= 1 or 'continuous')")
        if isinstance(obs, int) and obs < 1:
            raise ConfigError(f"Invalid observation value: {obs!r} (expected a cells-per-joint integer >= 1 or 'continuous')")
        if self.env != "crawler" and self.learner != "sga":
            raise ConfigError(f"Invalid learner value: {self.learner!r} on a Gymnasium env (only sga runs there)")
        defaults = Config.__dataclass_fields__
        unused = GYM_ONLY_FIELDS if self.env == "crawler" else CRAWLER_ONLY_FIELDS
        for name in unused:
            if getattr(self, name) != defaults[name].default:
                where = "a Gymnasium setting" if self.env == "crawler" else "a crawler setting"
                raise ConfigError(f"Invalid {name} value: {getattr(self, name)!r} ({where}; it has no effect with "
                                  f"env={self.env!r}: leave it at its default {defaults[name].default!r})")
        for name in ("init_log_std", "target_return"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"Invalid {name} value: {getattr(self, name)!r} (expected a finite number)")
        try:
            self.hidden_tuple
        except ValueError:
            raise ConfigError(f"Invalid hidden_sizes value: {self.hidden_sizes!r} (expected sizes separated by commas)") from None
        if self.learner == "jsj" and (self.history > 1 or self.history_action):
            raise ConfigError("Invalid learner value: 'jsj' needs one cell per observation, not a history window")
        if self.learner == "jsj" and obs == "continuous":
            raise ConfigError("Invalid learner value: 'jsj' needs grid-cell observations, not observation='continuous'")
        for name in ("trials", "steps", "log_interval", "curve_bin", "summary_window", "substeps", "num_envs", "history"):
            if getattr(self, name) < 1:
                raise ConfigError(f"Invalid {name} value: {getattr(self, name)!r} (expected an integer >= 1)")
        for name in ("hist_interval", "checkpoint_interval", "seed", "threads"):
            if getattr(self, name) < 0:
                raise ConfigError(f"Invalid {name} value: {getattr(self, name)!r} (expected an integer >= 0)")
        for name in ("lr", "q_alpha", "jsj_increment", "noise_std", "init_scale", "max_grad_norm"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise ConfigError(f"Invalid {name} value: {v!r} (expected a finite number >= 0)")
        for name in ("gamma", "q_gamma"):
            v = getattr(self, name)
            if not 0 <= v < 1:
                raise ConfigError(f"Invalid {name} value: {v!r} (expected a number in [0, 1))")
        if not 0 <= self.jsj_gamma <= 1:  # JSJLearner's range: 1 keeps undiscounted Monte-Carlo traces
            raise ConfigError(f"Invalid jsj_gamma value: {self.jsj_gamma!r} (expected a number in [0, 1])")
        for name in ("q_temp_numerator", "q_temp_offset"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise ConfigError(f"Invalid {name} value: {v!r} (expected a finite number > 0)")
        if self.summary_window % self.curve_bin:
            raise ConfigError(
                f"Invalid summary_window value: {self.summary_window!r} (expected a multiple of curve_bin={self.curve_bin})"
            )
        if isinstance(self.baseline, str) and self.baseline != "running":
            raise ConfigError(f"Invalid baseline value: {self.baseline!r} (expected a number or 'running')")
        if not (self.device in ("cpu", "auto") or self.device.startswith("cuda")):
            raise ConfigError(f"Invalid device value: {self.device!r} (expected cpu, cuda, cuda:N or auto)")

    # ------------------------------------------------------------------------------------------
    @property
    def obs_label(self) -> str:
        label = "continuous" if self.observation == "continuous" else f"cells{int(self.observation) ** 2}"
        if self.history > 1:
            label += f"_hist{self.history}"
        return label + "_act" if self.history_action else label

    @property
    def hidden_tuple(self) -> tuple[int, ...]:
        sizes = tuple(int(x) for x in self.hidden_sizes.replace(" ", "").split(",") if x)
        if any(h < 1 for h in sizes):
            raise ValueError(self.hidden_sizes)
        return sizes

    def default_run_name(self) -> str:
        if self.env != "crawler":
            return f"{self.env.replace('/', '_')}__sga__seed{self.seed}__{int(time.time())}"
        return f"crawler__{self.learner}__{self.obs_label}__seed{self.seed}__{int(time.time())}"

    @classmethod
    def for_env(cls, env: str, **overrides: Any) -> Config:
        """The config ``train.py --env ENV`` uses: the defaults, then the preset for ``env`` (see
        ``ENV_PRESETS``), then ``overrides``."""
        return cls(env=env, **{**ENV_PRESETS.get(env, {}), **overrides})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> Config:
        return dataclasses.replace(self, **changes)


#: defaults ``train.py --env ID`` uses for these Gymnasium ids (any flag overrides them); chosen by
#: benchmarks/cartpole.py and benchmarks/pendulum.py, documented in README.md
ENV_PRESETS: dict[str, dict[str, Any]] = {
    "CartPole-v1": dict(num_envs=32, hidden_sizes="32", optimizer="adam", optim_kwargs="betas=(0.9, 0.99)",
                        lr=0.01, gamma=0.99, baseline=0.0, env_kwargs="sutton_barto_reward=True", steps=300_000,
                        target_return=475.0, report="length", log_interval=2_000),
    "Pendulum-v1": dict(num_envs=16, hidden_sizes="32", optimizer="sga", lr=0.003, gamma=0.95, baseline="running",
                        init_log_std=0.0, steps=500_000, log_interval=4_000),
}

#: settings that only the Gymnasium runner reads, and those that only the crawler runs read: giving one
#: in the other mode is an error rather than a silent no-op
GYM_ONLY_FIELDS = ("num_envs", "hidden_sizes", "optimizer", "max_grad_norm", "init_log_std", "optim_kwargs",
                   "env_kwargs", "target_return", "report")
CRAWLER_ONLY_FIELDS = ("observation", "trials", "q_alpha", "q_gamma", "q_temp_numerator", "q_temp_offset",
                       "jsj_gamma", "jsj_increment", "noise_std", "substeps", "device", "curve_bin", "fast",
                       "summary_window", "hist_interval")

#: fields that may differ between a checkpoint and the run resuming it (they do not change the numbers)
RESUMABLE_FIELDS = frozenset(
    {"steps", "logdir", "run_name", "log_interval", "hist_interval", "checkpoint_interval", "progress", "resume",
     "threads"}
)


def _allowed_types(f: dataclasses.Field) -> tuple[type, ...]:
    hint = typing.get_type_hints(Config)[f.name]
    args = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    return tuple(args)


def _check_type(f: dataclasses.Field, value: Any) -> None:
    allowed = _allowed_types(f)
    ok = any(
        (isinstance(value, t) and not (t in (int, float) and isinstance(value, bool)))
        or (t is float and isinstance(value, int) and not isinstance(value, bool))
        for t in allowed
    )
    if not ok:
        names = " or ".join(t.__name__ for t in allowed)
        raise ConfigError(f"Invalid {f.name} value: {value!r} of type {type(value).__name__} (expected {names})")


def check_values(values: dict[str, Any], *, source: str = "config") -> dict[str, Any]:
    """``values`` with unknown keys and wrong types refused (ConfigError naming ``source``) and ints
    of float fields made floats; the combination is checked when a :class:`Config` is built."""
    names = {f.name: f for f in dataclasses.fields(Config)}
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(f"Unknown key(s) {unknown} in {source}; valid keys: {', '.join(names)}")
    for k, v in values.items():
        _check_type(names[k], v)
    return {k: (float(v) if float in _allowed_types(names[k]) and int not in _allowed_types(names[k])
                and isinstance(v, int) else v) for k, v in values.items()}


def config_from_dict(values: dict[str, Any], base: Config | None = None, *, source: str = "config") -> Config:
    """``base`` (default: the defaults) with ``values`` applied; unknown keys and wrong types raise."""
    return dataclasses.replace(base or Config(), **check_values(values, source=source))


def read_toml(path: str | Path) -> dict[str, Any]:
    """The top-level keys of a TOML file, checked by :func:`check_values`."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            values = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"Config file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"Config file {path} is not valid TOML: {e}") from None
    return check_values(values, source=f"config file {path}")


def load_toml(path: str | Path, base: Config | None = None) -> Config:
    """Read a TOML file whose top-level keys are :class:`Config` field names."""
    return config_from_dict(read_toml(path), base, source=f"config file {path}")
