"""``train.py --experiment export --export-run RUN_DIR [--export-format onnx|torchscript] [--export-trial K]``.

Loads the run's ``policy.pt`` (:func:`torchsga.policies.artifacts.load_policy`), exports its graph
from observations to distribution parameters (:mod:`torchsga.policies.export`) into the run folder
(``policy.onnx`` or ``policy.ts``; with ``--export-trial K``, ``policy.trialK.onnx`` ...), runs the
exported file (onnxruntime, or ``torch.jit.load``) on observations of another batch size than the
example's and prints the largest difference from torch's outputs. It fails (status 1) where that
exceeds :data:`TOLERANCE` of the policy's dtype.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Callable

import torch

from torchsga.policies.artifacts import load_policy, policy_info
from torchsga.policies.export import DistributionParameters, check_onnx, export_onnx, export_torchscript
from torchsga.studies.registry import StudyCall

__all__ = ["TOLERANCE", "add_arguments", "export_run", "from_command_line"]

#: the largest absolute difference accepted between the exported graph's outputs and torch's, by dtype
TOLERANCE = {torch.float32: 1e-5, torch.float64: 1e-10}
#: the example batch the graph is exported with, and the batch it is checked on (another size: the axis is dynamic)
EXAMPLE_BATCH, CHECK_BATCH = 4, 7


def add_arguments(group: argparse._ArgumentGroup) -> None:
    group.add_argument("--export-run", dest="export_run", metavar="RUN_DIR", default=None,
                       help="the run folder (or its policy.pt or checkpoint.pt) whose policy to export")
    group.add_argument("--export-format", dest="export_format", choices=("onnx", "torchscript"), default="onnx",
                       help="onnx (policy.onnx, needs the export extra) or torchscript (policy.ts); default onnx")
    group.add_argument("--export-trial", dest="export_trial", type=int, default=None, metavar="K",
                       help="trials mode: export trial K alone (default: all trials, observations [K, B, obs_dim])")


def _observations(policy: torch.nn.Module, info: dict[str, Any], batch: int, seed: int) -> torch.Tensor:
    """``batch`` observations ([K, batch, obs_dim] for a K-agent policy): one-hot cells where the
    policy's input is the env's one-hot cells, standard normal readings otherwise."""
    p0 = next(iter(policy.state_dict().values()))
    obs_dim = policy.export_settings()["in_features"]
    lead = () if getattr(policy, "n_agents", None) is None else (policy.n_agents,)
    g = torch.Generator().manual_seed(seed)
    config = info.get("config") or {}
    if info.get("env_id") == "crawler" and config.get("crawler.observation") != "continuous":
        cells = torch.randint(0, obs_dim, (*lead, batch), generator=g)
        return torch.nn.functional.one_hot(cells, obs_dim).to(p0.dtype)
    return torch.randn(*lead, batch, obs_dim, generator=g, dtype=p0.dtype)


def export_run(run: str | Path, fmt: str = "onnx", trial: int | None = None,
               log: Callable[[str], None] = print) -> tuple[Path, float, float]:
    """Export the policy of ``run`` (a run folder, its policy.pt or checkpoint.pt) as ``fmt`` into
    the policy file's folder; returns the file, the largest difference from torch's outputs and
    the tolerance of the policy's dtype (:data:`TOLERANCE`)."""
    policy, info = load_policy(run, trial=trial), policy_info(run)
    folder = Path(info["path"]).parent
    name = "policy" if trial is None else f"policy.trial{trial}"
    example = _observations(policy, info, EXAMPLE_BATCH, 0)
    check = _observations(policy, info, CHECK_BATCH, 1)
    if fmt == "onnx":
        path = export_onnx(policy, folder / f"{name}.onnx", example)
        diff, by = check_onnx(policy, path, check), "onnxruntime"
    else:
        path = export_torchscript(policy, folder / f"{name}.ts", example)
        with torch.no_grad():
            got, expected = torch.jit.load(str(path))(check), DistributionParameters(policy)(check)
        diff, by = max(float((g - e).abs().max()) for g, e in zip(got, expected)), "torch.jit.load"
    outputs = ", ".join(DistributionParameters(policy).output_names)
    log(f"wrote {path} ({type(policy).__name__} -> {outputs}); max |{by} - torch| = {diff:.3g} on "
        f"{CHECK_BATCH} observations")
    return path, diff, TOLERANCE.get(example.dtype, 1e-5)


def from_command_line(call: StudyCall) -> int:
    """``train.py --experiment export``: exports ``--export-run``'s policy; status 1 if the check fails."""
    ns = call.args
    if ns.export_run is None:
        raise ValueError("--experiment export needs --export-run RUN_DIR (a run folder, its policy.pt or checkpoint.pt)")
    if call.given:
        raise ValueError(f"--experiment export takes its settings from the run's policy file: remove "
                         f"{', '.join(call.given)}")
    try:
        path, diff, tol = export_run(ns.export_run, ns.export_format, ns.export_trial, call.log)
    except ImportError as e:  # the export extra is not installed: one line naming it
        raise ValueError(str(e)) from None
    if not diff <= tol:
        call.log(f"error: {path.name} differs from torch by {diff:.3g}, more than the tolerance {tol:g}")
        return 1
    return 0
