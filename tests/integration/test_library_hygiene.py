"""Library code leaves the process alone: it never switches matplotlib's backend nor leaves pyplot
figures open, and `import torchsga` / `import torchsga.envs` need neither matplotlib nor gymnasium."""

from __future__ import annotations

import io
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _python(code: str, tmp_path: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, cwd=tmp_path,
                          env=env, timeout=300)


def test_plotting_and_logging_leave_the_backend_and_pyplot_alone(tmp_path):
    pytest.importorskip("matplotlib")
    out = _python(r"""
        import sys
        import matplotlib
        matplotlib.rcParams["backend"] = "svg"  # a user's choice (not Agg), set before the library runs
        backend = lambda: dict.__getitem__(matplotlib.rcParams, "backend")  # read without resolving anything
        import torch
        from torchsga.envs import Crawler, CrawlerParams
        from torchsga.envs.plotting import plot_contact_map, plot_state, plot_trajectory, render_rgb
        from torchsga.experiment import Config, run
        from torchsga.logging import TensorBoardLogger
        from torchsga.plots import plot_learning_curves

        curve = torch.rand(5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        figs = [plot_learning_curves({"a": (torch.arange(1, 6) * 10, curve)}, "curve.png", title="t"),
                plot_state(CrawlerParams(), (0.0, -90.0), path="state.png"),
                plot_trajectory(CrawlerParams(), [[0.0, -90.0], [10.0, -80.0]], [0.0, 1.0]),
                plot_contact_map(CrawlerParams(), 4, resolution=20)]
        render_rgb(CrawlerParams(), (0.0, -90.0))
        logger = TensorBoardLogger("tb")
        for i, fig in enumerate(figs):
            logger.figure(f"fig{i}", fig, 0)
        logger.close()
        result = run(Config.from_flat(trials=2, steps=100, curve_bin=50, summary_window=100, logdir="runs", run_name="r",
                            progress=False))
        assert result.files["learning_curve"].exists()
        assert backend() == "svg", backend()
        plt = sys.modules.get("matplotlib.pyplot")
        assert plt is None or plt.get_fignums() == [], plt.get_fignums()
        print("pyplot imported:", plt is not None)
    """, tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert (tmp_path / "curve.png").read_bytes()[:4] == b"\x89PNG"


def test_the_logged_figure_is_the_figures_own_pixels_and_pyplot_never_owns_it(tmp_path):
    pytest.importorskip("matplotlib")
    from PIL import Image
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torchsga.logging import TensorBoardLogger
    from torchsga.plots import agg_figure, figure_rgb

    fig = agg_figure((2.0, 1.5), dpi=50)
    ax = fig.subplots()
    ax.fill_between([0, 1], 0, 1, color="red")
    canvas = fig.canvas
    rgb = figure_rgb(fig)
    assert rgb.shape == (75, 100, 3) and rgb.dtype == np.uint8
    assert (rgb == [255, 0, 0]).all(-1).mean() > 0.2  # the red fill is in the picture
    logger = TensorBoardLogger(tmp_path)
    logger.figure("charts/fig", fig, 7)
    logger.close()
    acc = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
    acc.Reload()
    (event,) = acc.Images("charts/fig")
    assert event.step == 7 and (event.height, event.width) == (75, 100)
    logged = np.asarray(Image.open(io.BytesIO(event.encoded_image_string)).convert("RGB"))
    np.testing.assert_array_equal(logged, rgb)
    assert fig.canvas is canvas  # the figure keeps its canvas (and stays usable)


def test_a_figure_on_another_canvas_gets_it_back():
    pytest.importorskip("matplotlib")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.backend_bases import FigureCanvasBase
    from matplotlib.figure import Figure

    from torchsga.plots import figure_rgb

    fig = Figure(figsize=(1, 1), dpi=20)  # on the base canvas, as a figure from another backend would be
    canvas = fig.canvas
    assert type(canvas) is FigureCanvasBase and not isinstance(canvas, FigureCanvasAgg)
    assert figure_rgb(fig).shape == (20, 20, 3)
    assert fig.canvas is canvas


#: ``import torchsga.envs`` first, in a fresh interpreter where ``import gymnasium`` fails (matplotlib
#: importable, so that a guarded import of it would be seen): neither is loaded, nor any torchsga module
#: beyond the torch-only leaves (torchsga/__init__: optim and policies)
ENVS_FIRST = r"""
    import sys
    sys.modules["gymnasium"] = None  # makes `import gymnasium` fail
    import torchsga.envs as envs, torchsga.envs.plotting, torch
    assert "torchsga.envs.gym_adapters" not in sys.modules
    assert not [m for m in sys.modules if m.split(".")[0] == "matplotlib"]
    heavy = ("torchsga.experiment", "torchsga.learners", "torchsga.fast", "torchsga.plots", "torchsga.logging")
    assert not [m for m in sys.modules if m.startswith(heavy)], sorted(m for m in sys.modules if m.startswith("torchsga"))
    env = envs.Crawler(2, seed=0); env.reset(); env.step(torch.zeros(2, dtype=torch.long))
    print("envs alone")
"""

BLOCKER = r"""
    import importlib.abc, sys

    class Missing(importlib.abc.MetaPathFinder):  # as if matplotlib and gymnasium were not installed
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("matplotlib", "gymnasium"):
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None

    sys.meta_path.insert(0, Missing())
    for name in [m for m in sys.modules if m.split(".")[0] in ("matplotlib", "gymnasium")]:
        del sys.modules[name]
"""


def test_envs_imports_only_the_torch_only_part_of_torchsga():
    """envs imports three modules of torchsga, the leaves torchsga.checks, torchsga._primitives (which
    import torch and the standard library) and torchsga._atomic (the standard library only); importing
    it runs torchsga/__init__ (optim and policies, torch only), nothing of experiment, learners, fast,
    plots or logging (that part is checked in a fresh interpreter by the test below)."""
    import ast

    stdlib = ("numbers", "operator", "collections", "typing", "math", "os", "__future__")
    leaves = {"checks.py": ("torch", "importlib", *stdlib), "_primitives.py": ("torch", *stdlib, "torchsga.checks"),
              "_atomic.py": ("__future__", "contextlib", "errno", "os", "uuid", "pathlib", "typing")}
    for path in [*(ROOT / "envs").glob("*.py"), *(ROOT / "torchsga" / leaf for leaf in leaves)]:
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            for name in names:
                if path.name in leaves and path.parent.name == "torchsga":
                    assert name.split(".")[0] in leaves[path.name] or name in leaves[path.name], (path, name)
                elif name.split(".")[0] == "torchsga" and not name.startswith("torchsga.envs"):
                    assert name in ("torchsga.checks", "torchsga._primitives", "torchsga._atomic"), (path, name)


def test_torchsga_and_envs_import_without_matplotlib_and_gymnasium(tmp_path):
    """One fresh interpreter: ``import torchsga.envs`` alone first (ENVS_FIRST), then every package with
    matplotlib and gymnasium missing (BLOCKER)."""
    out = _python(ENVS_FIRST + BLOCKER + r"""
    import importlib
    modules = ["torchsga", "torchsga.optim", "torchsga.policies", "torchsga.learners", "torchsga.experiment",
               "torchsga.fast", "torchsga.plots", "torchsga.logging", "torchsga.stats", "envs", "torchsga.envs.history",
               "torchsga.envs.pomdp", "torchsga.envs.plotting"]
    for name in modules:
        importlib.import_module(name)
    try:
        import matplotlib
    except ModuleNotFoundError:
        pass
    else:
        raise AssertionError("the blocker let matplotlib through")
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("matplotlib", "gymnasium"))
    assert not loaded, loaded
    print("imported", len(modules))
    """, tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["envs", "alone", "imported", "13"]
