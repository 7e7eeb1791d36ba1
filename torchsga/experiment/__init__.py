"""The experiment runner: one run loop for any learner (trials or shared mode) on any environment,
with curves, TensorBoard, checkpoints and reports."""

from torchsga.experiment.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchsga.experiment.config import Config, ConfigError, load_toml
from torchsga.experiment.runner import RunDiverged, RunInterrupted, RunResult, Runner, run

__all__ = [
    "CheckpointError", "Config", "ConfigError", "RunDiverged", "RunInterrupted", "RunResult", "Runner",
    "load_checkpoint", "load_toml", "run", "save_checkpoint",
]
