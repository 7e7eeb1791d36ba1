"""A thin TensorBoard writer for runs: grouped scalars, config as text and hparams, histograms."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import Tensor

__all__ = ["TensorBoardLogger"]


class TensorBoardLogger:
    """Writes one run's event file under ``log_dir`` (``runs/<run name>``)."""

    def __init__(self, log_dir: str | Path) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(log_dir))

    def config(self, config: dict[str, Any], metric_tags: list[str]) -> None:
        """The configuration as a markdown table (``config``) and as TensorBoard hparams."""
        from torch.utils.tensorboard.summary import hparams

        rows = "\n".join(f"|{k}|{v}|" for k, v in config.items())
        self.writer.add_text("config", f"|parameter|value|\n|-|-|\n{rows}", 0)
        hp = {k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in config.items()}
        for summary in hparams(hp, {tag: 0.0 for tag in metric_tags}):
            self.writer.file_writer.add_summary(summary)

    def scalars(self, step: int, values: dict[str, float]) -> None:
        for tag, value in values.items():
            self.writer.add_scalar(tag, value, step)

    def histograms(self, step: int, tensors: dict[str, Tensor]) -> None:
        for tag, t in tensors.items():
            self.writer.add_histogram(tag, t.detach().float().cpu(), step)

    def figure(self, tag: str, figure: Any, step: int) -> None:
        """``figure`` (a matplotlib ``Figure``, whether pyplot knows it or not) as an image, rendered
        by Agg; the figure is neither closed nor given to pyplot."""
        from torchsga.plots.figures import figure_rgb

        self.writer.add_image(tag, figure_rgb(figure), step, dataformats="HWC")

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()
