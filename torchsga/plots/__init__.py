"""Learning-curve figures (matplotlib, from the ``plot`` extra, imported on use)."""

from torchsga.plots.curves import curve_band, plot_learning_curves
from torchsga.plots.figures import agg_figure, figure_rgb

__all__ = ["agg_figure", "curve_band", "figure_rgb", "plot_learning_curves"]
