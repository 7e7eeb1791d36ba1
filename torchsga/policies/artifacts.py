r"""Policies as files: save a trained policy, load it back as the ``nn.Module`` it was.

A policy file (``policy.pt``; a run writes one beside each ``checkpoint.pt``) is data only, a dict
that ``torch.load(path, weights_only=True)`` reads::

    {"format": "torchsga-policy", "version": 1,
     "class": "CategoricalPolicy",                 # a name in the registry, never imported
     "settings": {"in_features": 4, "num_actions": 2, "hidden_sizes": (64,), "n_agents": None,
                  "activation": "Tanh", "bias": True, "init_scale": 0.05, "dtype": "float32"},
     "state_dict": {"net.0.weight": tensor, ...},
     "meta": {"learner": "sga", "mode": "shared", "env_id": "CartPole-v1", "config": {...}, ...}}

::

    from torchsga import load_policy
    policy = load_policy("runs/CartPole-v1__sga__shared__seed1__1700000000")  # the run folder
    action = policy(obs).sample()

A policy file is untrusted input. :func:`load_policy` refuses, naming the field, the value and what
was expected: another format or version, a class that is not registered (:func:`register_policy`),
settings of the wrong type or out of range (``hidden_sizes`` is a tuple of ints ``>= 1``, an
activation one of :data:`ACTIVATIONS` by name), a ``state_dict`` whose keys, shapes or dtypes are
not those the settings give (checked on a module built on the ``meta`` device, so that crafted
sizes allocate nothing), non-finite weights, and meta data other than plain numbers, strings and
containers of them.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from torchsga._atomic import atomic_open

__all__ = ["ACTIVATIONS", "FORMAT", "VERSION", "PolicyFileError", "register_policy", "registered_policies",
           "policy_settings", "policy_from_state", "select_agents", "save_policy", "load_policy", "policy_info"]

FORMAT = "torchsga-policy"
VERSION = 1
#: the name of the policy file in a run folder
POLICY_FILE = "policy.pt"
#: the activations a policy file may name (by class name); nothing else is built from a file
ACTIVATIONS: dict[str, type[nn.Module]] = {"Tanh": nn.Tanh, "ReLU": nn.ReLU, "ELU": nn.ELU, "Identity": nn.Identity,
                                           "Sigmoid": nn.Sigmoid, "LeakyReLU": nn.LeakyReLU, "GELU": nn.GELU,
                                           "SiLU": nn.SiLU}
#: the dtypes a policy file may name
DTYPES = {"float32": torch.float32, "float64": torch.float64}
#: the largest size (an input width, a layer, a number of agents) a policy file may give
MAX_SIZE = 2**24
#: the deepest nesting of the meta data read
MAX_DEPTH = 16
#: the kinds of setting a registered policy declares, and what each accepts
KINDS = {"size": f"an int in [1, {MAX_SIZE}]", "agents": f"None or an int in [1, {MAX_SIZE}]",
         "sizes": f"a tuple of ints in [1, {MAX_SIZE}] (may be empty)", "scale": "a finite number >= 0",
         "number": "a finite number", "bool": "True or False", "activation": f"one of {', '.join(ACTIVATIONS)}",
         "dtype": f"one of {', '.join(DTYPES)}", "optional_size": f"None or an int in [1, {MAX_SIZE}]"}

_REGISTRY: dict[str, tuple[type[nn.Module], dict[str, str]]] = {}


class PolicyFileError(ValueError):
    """A policy file that is missing, corrupt, or not what a policy file holds."""


def register_policy(cls: type[nn.Module], settings: dict[str, str]) -> type[nn.Module]:
    """Make instances of ``cls`` saveable: ``settings`` maps each constructor argument that a file
    stores to its kind (a key of :data:`KINDS`). ``cls`` must have ``export_settings()`` returning
    those arguments, and ``cls(**settings)`` must rebuild the module (with ``device=`` and ``dtype=``
    keywords). A policy file names the class by ``cls.__name__``; returns ``cls``. Optionally,
    ``cls.check_state_dict(state_dict)`` returns what is wrong with a file's tensors beyond their
    keys, shapes, dtypes and finiteness (e.g. a negative variance), or ``None``."""
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
        raise TypeError(f"Invalid cls value: {cls!r} (expected an nn.Module subclass)")
    if not callable(getattr(cls, "export_settings", None)):
        raise TypeError(f"Invalid cls value: {cls.__name__} has no export_settings() method")
    bad = {k: v for k, v in settings.items() if v not in KINDS or not isinstance(k, str)}
    if bad:
        raise ValueError(f"Invalid settings value: {bad!r} (expected kinds among {', '.join(KINDS)})")
    name = cls.__name__
    if name in _REGISTRY and _REGISTRY[name][0] is not cls:
        raise ValueError(f"Invalid cls value: a policy class named {name!r} is registered already "
                         f"({_REGISTRY[name][0].__module__}.{name})")
    _REGISTRY[name] = (cls, dict(settings))
    return cls


def registered_policies() -> tuple[str, ...]:
    """The names of the saveable policy classes."""
    return tuple(_REGISTRY)


# ---- settings ---------------------------------------------------------------------------------------------------

def _check_setting(cls_name: str, key: str, kind: str, value: Any) -> Any:
    """``value`` of setting ``key`` (of kind ``kind``) as its constructor takes it; PolicyFileError if invalid."""
    def fail() -> None:
        raise PolicyFileError(f"Invalid settings.{key} value for {cls_name}: {value!r} (expected {KINDS[kind]})")

    def size(v: Any) -> int:
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= MAX_SIZE:
            fail()
        return int(v)

    if kind == "size":
        return size(value)
    if kind in ("agents", "optional_size"):
        return None if value is None else size(value)
    if kind == "sizes":
        if not isinstance(value, (tuple, list)) or len(value) > 64:
            fail()
        return tuple(size(v) for v in value)
    if kind in ("scale", "number"):
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            fail()
        if kind == "scale" and value < 0:
            fail()
        return float(value)
    if kind == "bool":
        if not isinstance(value, bool):
            fail()
        return value
    if kind == "activation":
        if not isinstance(value, str) or value not in ACTIVATIONS:
            fail()
        return ACTIVATIONS[value]
    if kind == "dtype":
        if not isinstance(value, str) or value not in DTYPES:
            fail()
        return DTYPES[value]
    raise AssertionError(kind)


def _spec(name: Any) -> tuple[type[nn.Module], dict[str, str]]:
    if not isinstance(name, str) or name not in _REGISTRY:
        raise PolicyFileError(f"Invalid class value: {name!r} (expected a registered policy class: "
                              f"{', '.join(_REGISTRY)}; nothing a file names is imported)")
    return _REGISTRY[name]


def _constructor_args(cls_name: str, settings: Any) -> dict[str, Any]:
    """The file's ``settings`` checked and converted to constructor arguments (activation classes, dtypes)."""
    _, kinds = _spec(cls_name)
    if not isinstance(settings, dict):
        raise PolicyFileError(f"Invalid settings value: a {type(settings).__name__} (expected a dict)")
    unknown = [str(k) for k in settings if k not in kinds]
    missing = [k for k in kinds if k not in settings]
    if unknown or missing:
        what = (f"unknown setting(s) {', '.join(map(repr, unknown))}" if unknown
                else f"no setting(s) {', '.join(map(repr, missing))}")
        raise PolicyFileError(f"Invalid settings value for {cls_name}: {what} (expected exactly {', '.join(kinds)})")
    return {k: _check_setting(cls_name, k, kind, settings[k]) for k, kind in kinds.items()}


def policy_settings(policy: nn.Module) -> tuple[str, dict[str, Any]]:
    """``(class name, settings)`` of a registered policy, the settings as a file stores them (an
    activation by name, the dtype by name). TypeError for an unregistered class or an activation
    outside :data:`ACTIVATIONS`."""
    name = type(policy).__name__
    if name not in _REGISTRY or _REGISTRY[name][0] is not type(policy):
        raise TypeError(f"Invalid policy: a {type(policy).__name__} is not a saveable policy (register its class with "
                        f"torchsga.policies.artifacts.register_policy; registered: {', '.join(_REGISTRY)})")
    kinds = _REGISTRY[name][1]
    raw = policy.export_settings()
    out: dict[str, Any] = {}
    for key, kind in kinds.items():
        value = raw[key]
        if kind == "activation":
            found = [n for n, c in ACTIVATIONS.items() if value is c]
            if not found:
                raise TypeError(f"Invalid policy: its activation {value!r} cannot be saved (expected one of "
                                f"{', '.join(ACTIVATIONS)})")
            value = found[0]
        elif kind == "sizes":
            value = tuple(int(v) for v in value)
        out[key] = value
    _constructor_args(name, out)  # what is written can be read back
    return name, out


# ---- building ---------------------------------------------------------------------------------------------------

def _is_finite(t: Tensor) -> bool:
    return not t.is_floating_point() or bool(torch.isfinite(t).all())


def policy_from_state(cls_name: str, settings: dict[str, Any], state_dict: Any, *,
                      device: torch.device | str = "cpu") -> nn.Module:
    """A registered policy built from file-form ``settings`` and loaded with ``state_dict``, after
    checking both (PolicyFileError naming the field): the keys, shapes and dtypes must be those of
    the module the settings give, and every weight finite."""
    cls, _ = _spec(cls_name)
    args = _constructor_args(cls_name, settings)
    try:
        reference = cls(**args, device="meta").state_dict()  # allocates nothing
    except (TypeError, ValueError) as e:
        raise PolicyFileError(f"Invalid settings value for {cls_name}: {e}") from None
    if not isinstance(state_dict, dict):
        raise PolicyFileError(f"Invalid state_dict value: a {type(state_dict).__name__} (expected a dict of tensors)")
    unknown = [str(k) for k in state_dict if k not in reference]
    missing = [k for k in reference if k not in state_dict]
    if unknown or missing:
        what = f"unexpected key(s) {unknown}" if unknown else f"missing key(s) {missing}"
        raise PolicyFileError(f"Invalid state_dict for {cls_name}: {what} (expected {list(reference)})")
    for key, ref in reference.items():
        t = state_dict[key]
        if not isinstance(t, Tensor) or t.layout != torch.strided:
            raise PolicyFileError(f"Invalid state_dict.{key}: a {type(t).__name__} (expected a dense tensor)")
        if tuple(t.shape) != tuple(ref.shape) or t.dtype != ref.dtype:
            raise PolicyFileError(f"Invalid state_dict.{key}: a {t.dtype} tensor of shape {tuple(t.shape)} (expected "
                                  f"{ref.dtype} of shape {tuple(ref.shape)}, as the settings give)")
        if not _is_finite(t):
            raise PolicyFileError(f"Invalid state_dict.{key}: it holds a non-finite value (NaN or infinity)")
    # a class may check more of its tensors (a variance >= 0) with check_state_dict(state_dict) -> message or None
    check = getattr(cls, "check_state_dict", None)
    problem = check(state_dict) if callable(check) else None
    if problem:
        raise PolicyFileError(f"Invalid state_dict for {cls_name}: {problem}")
    # the initial draws are overwritten at once; a generator of our own leaves the global RNG alone
    policy = cls(**args, device=device, generator=torch.Generator(device=device))
    with torch.no_grad():
        policy.load_state_dict({k: v.to(device) for k, v in state_dict.items()})
    return policy


def select_agents(policy: nn.Module, agents: int | Sequence[int] | range) -> nn.Module:
    """A copy of a ``K``-agent policy (``n_agents=K``) holding some of its agents: an int ``k`` gives
    a single-agent module (``n_agents=None``) with agent ``k``'s weights, a sequence of indices a
    module of that many agents, in that order."""
    name, settings = policy_settings(policy)
    K = settings.get("n_agents")
    if K is None:
        raise ValueError(f"Invalid policy: a single-agent {name} (n_agents=None) has no agents to select")
    single = isinstance(agents, int) and not isinstance(agents, bool)
    index = [agents] if single else list(agents)
    if not index or not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < K for i in index):
        raise ValueError(f"Invalid trial value: {agents!r} (expected an int in [0, {K}) or a non-empty sequence of "
                         f"them: the policy holds {K} trials)")
    p0 = next(iter(policy.state_dict().values()))
    idx = torch.tensor(index, dtype=torch.long, device=p0.device)
    state = {k: (v.detach()[index[0]] if single else v.detach().index_select(0, idx)).clone()
             for k, v in policy.state_dict().items()}
    return policy_from_state(name, {**settings, "n_agents": None if single else len(index)}, state, device=p0.device)


# ---- files ------------------------------------------------------------------------------------------------------

def _check_meta(value: Any, where: str = "meta", depth: int = 0) -> None:
    """Plain data only: dicts with str keys, lists, tuples, str, int, float, bool, None."""
    if depth > MAX_DEPTH:
        raise PolicyFileError(f"Invalid {where}: nested deeper than {MAX_DEPTH} levels")
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise PolicyFileError(f"Invalid {where}: a key of type {type(k).__name__} (expected str keys)")
            _check_meta(v, f"{where}.{k}", depth + 1)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_meta(v, f"{where}.{i}", depth + 1)
    elif value is not None and not isinstance(value, (str, int, float, bool)):
        raise PolicyFileError(f"Invalid {where}: a {type(value).__name__} (expected a number, a string, a bool, "
                              "None, or a dict or list of them)")


def save_policy(policy: nn.Module, path: str | os.PathLike[str], *, meta: dict[str, Any] | None = None) -> Path:
    """Write ``policy`` (a registered policy class, e.g. :class:`~torchsga.CategoricalPolicy`) to
    ``path`` as a policy file (see the module docstring), atomically. ``meta``: plain data stored
    beside it (a run stores its learner, mode, env and flat config). Returns ``path``."""
    name, settings = policy_settings(policy)
    meta = {} if meta is None else meta
    if not isinstance(meta, dict):
        raise TypeError(f"Invalid meta value: {meta!r} (expected None or a dict)")
    try:
        _check_meta(meta)
    except PolicyFileError as e:
        raise ValueError(str(e)) from None
    state = {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()}
    bad = [k for k, v in state.items() if not _is_finite(v)]
    if bad:
        raise ValueError(f"Invalid policy: {bad[0]} holds a non-finite value (NaN or infinity); not saved")
    body = {"format": FORMAT, "version": VERSION, "class": name, "settings": settings, "state_dict": state,
            "meta": meta}
    path = Path(path)
    with atomic_open(path, "wb") as fh:
        torch.save(body, fh)
    return path


def _policy_path(path: str | os.PathLike[str]) -> Path:
    """The policy file that ``path`` (a run folder, a policy file, a checkpoint) means."""
    p = Path(path)
    if p.is_dir():
        found = p / POLICY_FILE
        if not found.is_file():
            why = (" (it has a checkpoint.pt: the run was written before runs saved policy files, or by a learner "
                   "without Learner.policy_module)" if (p / "checkpoint.pt").is_file() else "")
            raise PolicyFileError(f"No policy file in the run folder {p}: {found} does not exist{why}")
        return found
    if not p.is_file():
        raise PolicyFileError(f"Policy file not found: {p} (expected a run folder, its policy.pt or its checkpoint.pt)")
    if p.name == "checkpoint.pt":
        found = p.with_name(POLICY_FILE)
        if not found.is_file():
            raise PolicyFileError(f"No policy file beside the checkpoint {p}: {found} does not exist (runs write it "
                                  "with each checkpoint)")
        return found
    return p


def _read(path: str | os.PathLike[str]) -> tuple[Path, dict[str, Any]]:
    p = _policy_path(path)
    try:
        data = torch.load(p, weights_only=True, map_location="cpu")
    except Exception as e:  # torch raises many kinds (pickle, zip, EOF, unpickling policy)
        raise PolicyFileError(f"Policy file {p} is corrupt or not a policy file ({type(e).__name__}: "
                              f"{str(e)[:200]})") from None
    if isinstance(data, dict) and data.get("format") == "torchsga-run-checkpoint":
        return _read(p.with_name(POLICY_FILE)) if p.name != POLICY_FILE else (p, data)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise PolicyFileError(f"{p} is not a torchsga policy file (format {got!r}, expected {FORMAT!r})")
    version = data.get("version")
    if version != VERSION or isinstance(version, bool):
        raise PolicyFileError(f"Policy file {p} has version {version!r}; this torchsga reads version {VERSION}")
    expected = {"format", "version", "class", "settings", "state_dict", "meta"}
    if set(data) != expected:
        extra, lack = sorted(map(str, set(data) - expected)), sorted(expected - set(data))
        raise PolicyFileError(f"Policy file {p}: " + (f"unexpected field(s) {extra}" if extra else f"no field(s) {lack}"))
    return p, data


def load_policy(path: str | os.PathLike[str], *, trial: int | None = None,
                device: torch.device | str = "cpu") -> nn.Module:
    """The policy saved at ``path`` as the ``nn.Module`` it was (``forward(obs)`` returns a
    ``torch.distributions`` object), on ``device``.

    ``path``: a run folder (its ``policy.pt``), a policy file, or a ``checkpoint.pt`` (the
    ``policy.pt`` beside it). A policy of ``K`` trials (``n_agents=K``, trials mode) comes back
    whole with ``trial=None``; ``trial=k`` gives trial ``k`` alone, as a single-agent module
    (observations ``[*B, obs_dim]``). Every refusal is a :class:`PolicyFileError` (a ValueError)
    naming the file and the field."""
    p, data = _read(path)
    try:
        _check_meta(data["meta"])
        policy = policy_from_state(data["class"], data["settings"], data["state_dict"],
                                   device=device if trial is None else "cpu")
        if trial is not None:
            if policy_settings(policy)[1].get("n_agents") is None:
                raise PolicyFileError(f"Invalid trial value: {trial!r} (the policy has one agent, not trials; use "
                                      "trial=None)")
            policy = select_agents(policy, trial).to(device)
    except PolicyFileError as e:
        raise PolicyFileError(f"Policy file {p}: {e}") from None
    return policy


def policy_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What a policy file says about its run: its ``meta`` (a run's: ``learner``, ``mode``,
    ``env_id``, ``obs_dim``, ``num_actions``, ``action_dim``, ``trials`` (None in shared mode),
    ``num_envs``, ``step``, ``config``: the flat dotted settings that ``Config.from_flat`` takes),
    with ``class``, ``settings`` (checked) and ``path`` (the policy file read) added."""
    p, data = _read(path)
    try:
        _check_meta(data["meta"])
        _constructor_args(data["class"], data["settings"])
    except PolicyFileError as e:
        raise PolicyFileError(f"Policy file {p}: {e}") from None
    info = {"learner": None, "mode": None, "env_id": None, "config": {}, "trials": None, "obs_dim": None,
            **data["meta"]}
    info.update({"class": data["class"], "settings": dict(data["settings"]), "path": str(p)})
    return info
