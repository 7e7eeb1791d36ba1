"""Atomic, validated checkpoints of a whole run (learner, env, RNGs, step, curves)."""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Any

import torch

from torchsga.experiment.config import RESUMABLE, Config, ConfigError, flatten

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "FORMAT", "VERSION"]

FORMAT = "torchsga-run-checkpoint"
VERSION = 2  # 2: sectioned config, one runner for every env and mode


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
    if config is not None:
        try:
            saved = flatten(data["config"], source=f"checkpoint {path}")
        except (ConfigError, KeyError, TypeError, AttributeError) as e:
            raise CheckpointError(f"Checkpoint {path} holds no valid configuration ({e})") from None
        current = config.flat()
        if saved.get("env") != current["env"] or data.get("mode") != config.mode:
            raise CheckpointError(
                f"Checkpoint {path} is of env {saved.get('env')!r} in {data.get('mode')} mode, not of env "
                f"{current['env']!r} in {config.mode} mode")
        diff = [k for k in current if k not in RESUMABLE and saved.get(k, current[k]) != current[k]]
        if diff:
            detail = ", ".join(f"{k}: checkpoint {saved.get(k)!r} vs now {current[k]!r}" for k in diff)
            raise CheckpointError(f"Checkpoint {path} was written by a different configuration ({detail})")
        done = data.get("steps_done")
        if not isinstance(done, int) or done > config.run.steps:
            raise CheckpointError(f"Checkpoint {path} is at step {done!r}, beyond steps={config.run.steps}")
    return data
