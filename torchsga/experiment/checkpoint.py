"""Atomic, validated checkpoints of a whole run (learner, env, RNGs, step, curves)."""

from __future__ import annotations

import math
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from torchsga.experiment.config import RESUMABLE, Config, ConfigError, flatten

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "check_like", "FORMAT", "VERSION"]

FORMAT = "torchsga-run-checkpoint"
VERSION = 3  # 2: sectioned config, one runner for every env and mode; 3: per-trial streams, padded rows

#: the fields of a run checkpoint (Runner.state_dict, the config and the history)
FIELDS = ("config", "history", "step", "steps_done", "env_id", "mode", "learner", "env", "obs", "curve", "episodes",
          "log_acc", "log_count", "episodes_logged", "fast")
#: the fields whose numbers must all be finite (the history and the episodes hold NaN gaps by design)
FINITE = ("learner", "env", "obs", "curve", "log_acc", "fast")


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt, or from a different configuration."""


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically: a temporary file of a unique name in the same folder
    (``.checkpoint.pt.<pid>.<random>.tmp``), then a rename over ``path``. A failed or interrupted
    write (a full disk, say: an OSError naming ``path``) leaves ``path`` as it was and no temporary file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "xb") as fh:
            torch.save({"format": FORMAT, "version": VERSION, **payload}, fh)
        os.replace(tmp, path)
    except BaseException as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, OSError):
            why = f"Could not write the checkpoint {path} ({e.strerror or e}); the previous checkpoint, if any, is intact"
            raise (OSError(e.errno, why) if e.errno else OSError(why)) from e
        raise
    return path


def load_checkpoint(path: str | Path, config: Config | None = None) -> dict[str, Any]:
    """Read a checkpoint with ``torch.load(weights_only=True)``; check its format and, given
    ``config``, that it was written by the same configuration (fields in ``RESUMABLE_FIELDS``
    may differ)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"Checkpoint not found: {path}")
    try:
        data = torch.load(path, weights_only=True)
    except Exception as e:  # torch raises many kinds (pickle, zip, EOF, unpickling policy)
        raise CheckpointError(f"Checkpoint {path} is corrupt or not a torchsga checkpoint ({type(e).__name__}: {str(e)[:200]})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"Checkpoint {path} is not a torchsga run checkpoint (no '{FORMAT}' marker)")
    if data.get("version") != VERSION:
        raise CheckpointError(f"Checkpoint {path} has format version {data.get('version')!r}; this torchsga reads {VERSION}")
    for key, value in _leaves({k: data[k] for k in FINITE if k in data}):
        if not _finite(value):
            raise CheckpointError(f"Checkpoint {path}: {key} has a non-finite value (NaN or infinity): the checkpoint "
                                  "was edited or written by a run that diverged")
    if config is not None:
        missing = [k for k in FIELDS if k not in data]
        if missing:
            raise CheckpointError(f"Checkpoint {path} lacks the field(s) {', '.join(missing)} of a run checkpoint "
                                  "(written by torchsga's run(), not by hand?)")
        saved = saved_config(data, path)
        current = config.flat()
        if saved.get("env") != current["env"] or data.get("mode") != config.mode:
            raise CheckpointError(
                f"Checkpoint {path} is of env {saved.get('env')!r} in {data.get('mode')} mode; this run is of env "
                f"{current['env']!r} in {config.mode} mode (resume it with the env and mode it was written with)")
        diff = [k for k in current if k not in RESUMABLE and saved.get(k, current[k]) != current[k]]
        if diff:
            detail = ", ".join(f"{k}: checkpoint {saved.get(k)!r} vs now {current[k]!r}" for k in diff)
            raise CheckpointError(f"Checkpoint {path} was written by a different configuration ({detail})")
        done = data.get("steps_done")
        if not isinstance(done, int) or done > config.run.steps:
            raise CheckpointError(f"Checkpoint {path} is at step {done!r}, beyond steps={config.run.steps}")
    return data


def saved_config(data: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """The flat settings of a loaded checkpoint (CheckpointError if it holds none that are valid)."""
    if "config" not in data:
        raise CheckpointError(f"Checkpoint {path} has no 'config' field: not a run checkpoint written by torchsga's run()")
    try:
        return flatten(data["config"], source=f"checkpoint {path}")
    except (ConfigError, KeyError, TypeError, AttributeError) as e:
        raise CheckpointError(f"Checkpoint {path} holds no valid configuration ({e})") from None


def check_like(state: Any, reference: Any, prefix: str = "") -> None:
    """Raise ValueError naming the first entry of ``state`` missing from ``reference``'s layout or
    whose tensor shape or dtype differs (``reference``: the state of the object about to load it)."""
    if isinstance(reference, dict):
        if not isinstance(state, dict):
            raise ValueError(f"{prefix or 'state'} is a {type(state).__name__}, expected a dict")
        for key, ref in reference.items():
            name = f"{prefix}.{key}" if prefix else str(key)
            if key not in state:
                raise ValueError(f"{name} is missing")
            check_like(state[key], ref, name)
    elif isinstance(reference, (list, tuple)):
        if not isinstance(state, (list, tuple)) or len(state) != len(reference):
            raise ValueError(f"{prefix} has {len(state) if isinstance(state, (list, tuple)) else type(state).__name__} "
                             f"entries, expected {len(reference)}")
        for i, (s, ref) in enumerate(zip(state, reference)):
            check_like(s, ref, f"{prefix}.{i}")
    elif isinstance(reference, torch.Tensor):
        if not isinstance(state, torch.Tensor):
            raise ValueError(f"{prefix} is a {type(state).__name__}, expected a tensor")
        if state.shape != reference.shape or state.dtype != reference.dtype:
            raise ValueError(f"{prefix} is a {state.dtype} tensor of shape {tuple(state.shape)}, expected "
                             f"{reference.dtype} of shape {tuple(reference.shape)} for this configuration")


def _leaves(tree: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``(dotted name, value)`` for every tensor and number in nested dicts, lists and tuples."""
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from _leaves(value, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(tree, (list, tuple)):
        for i, value in enumerate(tree):
            yield from _leaves(value, f"{prefix}.{i}")
    else:
        yield prefix, tree


def _finite(value: Any) -> bool:
    if isinstance(value, torch.Tensor):
        return not (value.is_floating_point() or value.is_complex()) or bool(torch.isfinite(value).all())
    return not isinstance(value, float) or math.isfinite(value)
