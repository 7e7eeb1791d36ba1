"""Pictures of the crawler (the ``plot`` extra; matplotlib is imported inside the functions only).

- :func:`draw_crawler`: the robot (body, arm, tip) in one state onto a matplotlib ``Axes``;
- :func:`plot_state`: one state as a picture (body, arm and ground, the angles labelled), saved
  as PNG on request;
- :func:`plot_trajectory`: successive arm poses of one env along the ground over a window of
  steps, in the style of the paper's Figures 11 and 17;
- :func:`plot_contact_map`: the joint-angle plane with the contact region (``ty <= 0``) and a
  ``k x k`` observation grid over it (cf. the paper's Figure 3);
- :func:`render_rgb`: one state as an RGB array (for ``render_mode="rgb_array"``);
- :func:`gait_frames` and :func:`animate_gait`: successive states as frames of a view that follows
  the body over a marked ground, and those frames as an animated GIF (a learned gait:
  ``train.py --experiment watch``).

The pictures in ``docs/img/`` come from::

    python -m torchsga.envs.plotting --out docs/img/crawler_gait.png --contact-out docs/img/crawler_contact.png \
        --state-out docs/img/crawler_state.png

Body size is not part of the model (only the joint's position on it is); pictures draw a
``body_size = (32, 24)`` box with the joint on its front face.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchsga._atomic import save_figure, write_with
from torchsga.checks import check_float, check_int
from torchsga.envs._crawler_core import CrawlerParams, elbow_position, in_contact, tip_position
from torchsga.envs.crawler import Crawler, scripted_gait

__all__ = [
    "draw_crawler", "plot_state", "plot_trajectory", "plot_contact_map", "record_trajectory", "render_rgb",
    "gait_frames", "animate_gait", "main",
]

BODY_SIZE = (32.0, 24.0)


def _figure(figsize: tuple[float, float]) -> Any:
    """A ``Figure`` on its own Agg canvas: never pyplot's (nothing to close), never a backend switch."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _points(params: CrawlerParams, theta: Tensor | Sequence[float], body_x: float) -> np.ndarray:
    """Joint, elbow and tip in world coordinates, ``[3, 2]``."""
    theta = torch.as_tensor(theta, dtype=torch.float64).reshape(2)
    pts = np.stack(
        [
            np.array([params.joint_x, params.joint_y]),
            elbow_position(params, theta).numpy(),
            tip_position(params, theta).numpy(),
        ]
    )
    pts[:, 0] += body_x
    return pts


def draw_crawler(
    ax: Any,
    params: CrawlerParams,
    theta: Tensor | Sequence[float],
    body_x: float = 0.0,
    *,
    body_size: tuple[float, float] = BODY_SIZE,
    color: Any = "C0",
    alpha: float = 1.0,
    draw_body: bool = True,
) -> None:
    """Draw one robot onto ``ax``: its body box, upper arm, forearm, and the tip (filled red when
    touching the ground). ``theta`` is ``(theta1, theta2)`` in degrees."""
    from matplotlib.patches import Rectangle

    pts = _points(params, theta, body_x)
    if draw_body:
        ax.add_patch(Rectangle((body_x, 0.0), *body_size, facecolor="0.85", edgecolor="0.2", alpha=alpha, zorder=1))
    ax.plot(pts[:, 0], pts[:, 1], "-", color=color, lw=2, alpha=alpha, solid_capstyle="round", zorder=3)
    ax.plot(*pts[:2].T, "o", color=color, ms=3, alpha=alpha, zorder=4)
    touching = bool(in_contact(params, torch.as_tensor(theta, dtype=torch.float64).reshape(2)))
    ax.plot(*pts[2], "o", ms=4, color="red" if touching else "white", mec=color, alpha=alpha, zorder=5)


def _ground(ax: Any, x0: float, x1: float) -> None:
    ax.axhline(0.0, color="0.3", lw=1, zorder=0)
    ax.fill_between([x0, x1], -6, 0, color="0.9", zorder=0)
    ax.set_xlim(x0, x1)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")


def record_trajectory(
    env: Crawler, policy: Callable[[Tensor, Crawler], Tensor], steps: int, index: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Step ``env`` (already reset) ``steps`` times with ``policy(obs, env) -> action`` and
    return env ``index``'s angles ``[steps + 1, 2]`` and ``body_x`` ``[steps + 1]``."""
    obs = None
    thetas, xs = [env.theta[index].double().cpu().numpy()], [float(env.body_x[index])]
    for _ in range(steps):
        obs, *_ = env.step(policy(obs, env))
        thetas.append(env.theta[index].double().cpu().numpy())
        xs.append(float(env.body_x[index]))
    return np.stack(thetas), np.array(xs)


def plot_trajectory(
    params: CrawlerParams,
    thetas: Any,
    body_xs: Any,
    *,
    ax: Any = None,
    title: str | None = None,
    body_size: tuple[float, float] = BODY_SIZE,
) -> Any:
    """Successive arm poses of one env along the ground (the paper's Figures 11 and 17).

    ``thetas [T, 2]`` and ``body_xs [T]`` are the poses to draw (e.g. from
    :func:`record_trajectory`). Arms are coloured along viridis from early (dark purple) to
    late (light yellow-green); the body is drawn at the first and last pose; the tip's path is
    dotted. Returns the figure.
    """
    from matplotlib import colormaps

    thetas, body_xs = np.asarray(thetas, dtype=np.float64), np.asarray(body_xs, dtype=np.float64)
    if thetas.ndim != 2 or thetas.shape[1] != 2 or body_xs.shape != thetas.shape[:1]:
        raise ValueError(f"Invalid trajectory: thetas {thetas.shape}, body_xs {body_xs.shape} (expected [T, 2] and [T])")
    fig = None
    if ax is None:
        fig = _figure((10, 3.2))
        ax = fig.subplots()
    cmap = colormaps["viridis"]
    n = len(thetas)
    tips = np.stack([_points(params, th, x)[2] for th, x in zip(thetas, body_xs)])
    for t, (th, x) in enumerate(zip(thetas, body_xs)):
        last = t in (0, n - 1)
        draw_crawler(ax, params, th, x, body_size=body_size, color=cmap(0.9 * t / max(n - 1, 1)),
                     alpha=1.0 if last else 0.55, draw_body=last)
    ax.plot(tips[:, 0], tips[:, 1], ":", color="0.4", lw=1, zorder=2)
    reach = params.joint_x + params.upper_arm + params.forearm
    _ground(ax, body_xs.min() - 4, body_xs.max() + reach + 4)
    top = max(body_size[1], max(_points(params, th, 0.0)[:, 1].max() for th in thetas))
    ax.set_ylim(-6, top + 4)
    ax.set_title(title or f"{n - 1} steps: body moved {body_xs[-1] - body_xs[0]:+.1f}")
    return fig if fig is not None else ax.figure


def plot_state(
    params: CrawlerParams | Crawler,
    theta: Tensor | Sequence[float] | None = None,
    body_x: float | None = None,
    *,
    index: int = 0,
    path: str | os.PathLike[str] | None = None,
    ax: Any = None,
    title: str | None = None,
    body_size: tuple[float, float] = BODY_SIZE,
    dpi: int = 120,
) -> Any:
    """One state of the robot: body, arm, tip (red when touching) and the ground, ``theta1`` and
    ``theta2`` written next to their joints, the tip's height and contact in the title.

    ``params`` is a :class:`CrawlerParams` (then ``theta = (theta1, theta2)`` in degrees is
    required and ``body_x`` defaults to 0) or a :class:`Crawler` after ``reset()`` (then
    ``theta`` and ``body_x`` default to env ``index``'s true state). Angles outside the joint
    limits are refused. ``path``: also save the figure there as PNG (at ``dpi``). Returns the
    figure.
    """
    if isinstance(params, Crawler):
        env = params
        index = check_int(index, "index", min=0, max=env.num_envs - 1, expected=f"an int in [0, {env.num_envs})")
        params = env.params
        theta = env.theta[index] if theta is None else theta
        body_x = float(env.body_x[index]) if body_x is None else body_x
    elif not isinstance(params, CrawlerParams):
        raise TypeError(f"Invalid params value: {params!r} (expected a CrawlerParams or a Crawler)")
    if theta is None:
        raise ValueError("Invalid theta value: None (expected (theta1, theta2) in degrees; only a Crawler supplies its own)")
    try:
        th = torch.as_tensor(theta, dtype=torch.float64).detach().cpu()
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"Invalid theta value: {theta!r} (expected (theta1, theta2) in degrees)") from None
    if th.shape != (2,) or not bool(torch.isfinite(th).all()):
        raise ValueError(f"Invalid theta value: {theta!r} (expected two finite angles (theta1, theta2) in degrees)")
    lo, hi = params.theta_min, params.theta_max
    if not all(lo[j] <= float(th[j]) <= hi[j] for j in range(2)):
        raise ValueError(
            f"Invalid theta value: {tuple(th.tolist())} (expected angles within the joint limits "
            f"theta1 in [{lo[0]}, {hi[0]}], theta2 in [{lo[1]}, {hi[1]}])"
        )
    body_x = 0.0 if body_x is None else body_x
    if isinstance(body_x, Tensor) and body_x.numel() == 1:
        body_x = body_x.item()
    body_x = check_float(body_x, "body_x", expected="a finite real number")

    fig = None
    if ax is None:
        fig = _figure((6, 3.2))
        ax = fig.subplots()
    draw_crawler(ax, params, th, body_x, body_size=body_size)
    pts = _points(params, th, body_x)
    t1, t2 = th.tolist()
    ax.annotate(f"theta1 = {t1:.1f}", pts[0], xytext=(4, 6), textcoords="offset points", ha="left", fontsize=8)
    ax.annotate(f"theta2 = {t2:.1f}", pts[1], xytext=(4, 6), textcoords="offset points", ha="left", fontsize=8)
    ty = float(tip_position(params, th)[1])
    touching = bool(in_contact(params, th))
    reach = params.joint_x + params.upper_arm + params.forearm
    _ground(ax, body_x - 4, body_x + reach + 4)
    ax.set_ylim(-6, max(body_size[1], pts[:, 1].max()) + 8)
    ax.set_title(title or (
        f"theta = ({t1:.1f}, {t2:.1f}) deg, body_x = {body_x:.1f}: tip at height {ty:+.1f}, "
        f"{'touching the ground' if touching else 'in the air'}"
    ), fontsize=10)
    fig = fig if fig is not None else ax.figure
    if path is not None:
        save_figure(fig, path, dpi=dpi)
    return fig


def plot_contact_map(params: CrawlerParams, k: int | None = 4, *, ax: Any = None, resolution: int = 300) -> Any:
    """The ``(theta1, theta2)`` plane: where the tip touches the ground (``ty <= 0``, shaded) and
    the ``k x k`` observation cells over it (``k=None``: no grid). Returns the figure."""
    fig = None
    if ax is None:
        fig = _figure((5, 4))
        ax = fig.subplots()
    t1 = torch.linspace(params.theta1_min, params.theta1_max, resolution, dtype=torch.float64)
    t2 = torch.linspace(params.theta2_min, params.theta2_max, resolution, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(t1, t2, indexing="ij"), dim=-1)
    ty = tip_position(params, grid)[..., 1].numpy()
    extent = (params.theta1_min, params.theta1_max, params.theta2_min, params.theta2_max)
    ax.contourf(t1.numpy(), t2.numpy(), (ty <= 0).T.astype(float), levels=[0.5, 1.5], colors=["tab:red"], alpha=0.5)
    ax.contour(t1.numpy(), t2.numpy(), ty.T, levels=[0.0], colors="tab:red", linewidths=1)
    if k is not None:
        for i in range(1, k):
            ax.axvline(params.theta1_min + i * (params.theta1_max - params.theta1_min) / k, color="0.3", lw=0.8)
            ax.axhline(params.theta2_min + i * (params.theta2_max - params.theta2_min) / k, color="0.3", lw=0.8)
    ax.set_xlim(extent[:2])
    ax.set_ylim(extent[2:])
    ax.set_xlabel("theta1 (deg)")
    ax.set_ylabel("theta2 (deg)")
    ax.set_title(f"contact region (ty <= 0), {k * k} cells" if k else "contact region (ty <= 0)")
    return fig if fig is not None else ax.figure


def render_rgb(params: CrawlerParams, theta: Tensor | Sequence[float], body_x: float = 0.0) -> np.ndarray:
    """One robot as a ``uint8 [H, W, 3]`` image, the view following the body."""
    fig = _figure((4, 2.4))
    ax = fig.subplots()
    draw_crawler(ax, params, theta, body_x)
    _ground(ax, body_x - 4, body_x + params.joint_x + params.upper_arm + params.forearm + 4)
    ax.set_ylim(-6, params.joint_y + params.upper_arm + 4)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def gait_frames(params: CrawlerParams, thetas: Any, body_xs: Any, *, title: str | None = None,
                figsize: tuple[float, float] = (4.8, 2.0), dpi: int = 80,
                body_size: tuple[float, float] = BODY_SIZE) -> list[np.ndarray]:
    """One ``uint8 [H, W, 3]`` frame per state of ``thetas [T, 2]`` (degrees) and ``body_xs [T]``:
    the robot in a view that follows its body, over a ground marked every 10 units (so that the
    crawl shows), with the step and the distance moved so far (and ``title``) above it."""
    thetas, body_xs = np.asarray(thetas, dtype=np.float64), np.asarray(body_xs, dtype=np.float64)
    if thetas.ndim != 2 or thetas.shape[1] != 2 or body_xs.shape != thetas.shape[:1] or not len(thetas):
        raise ValueError(f"Invalid trajectory: thetas {thetas.shape}, body_xs {body_xs.shape} (expected [T, 2] and [T], "
                         "T >= 1)")
    if not (np.isfinite(thetas).all() and np.isfinite(body_xs).all()):
        raise ValueError("Invalid trajectory: thetas and body_xs must be finite")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)  # one fixed layout for every frame: no layout pass per frame
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.03, top=0.86)
    reach = params.joint_x + params.upper_arm + params.forearm
    top = max(body_size[1], params.joint_y + params.upper_arm) + 4
    frames = []
    ax.set_axis_off()  # no ticks to lay out: the frames differ only in what is drawn
    for t, (th, x) in enumerate(zip(thetas, body_xs)):
        for artist in [*ax.lines, *ax.patches, *ax.collections]:
            artist.remove()
        x0, x1 = x - 8, x + reach + 8
        _ground(ax, x0, x1)
        ax.plot([x0, x1], [-6, -6], color="0.3", lw=1, zorder=0)
        for mark in np.arange(np.floor(x0 / 10) * 10, x1 + 10, 10):
            ax.plot([mark, mark - 3], [0, -5], color="0.55", lw=1, zorder=0)
        draw_crawler(ax, params, th, x, body_size=body_size)
        ax.set_ylim(-6, top)
        head = f"{title}: " if title else ""
        ax.set_title(f"{head}step {t}, moved {x - body_xs[0]:+.1f}", fontsize=8)
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    return frames


def animate_gait(params: CrawlerParams, thetas: Any, body_xs: Any, path: str | os.PathLike[str], *,
                 fps: float = 8.0, title: str | None = None, dpi: int = 100) -> Path:
    """The states of ``thetas [T, 2]`` and ``body_xs [T]`` (e.g. from :func:`record_trajectory`) as
    an animated GIF at ``path`` (:func:`gait_frames`, ``fps`` frames a second, looping), written
    atomically; returns the path. Needs matplotlib and Pillow (matplotlib's own dependency)."""
    from PIL import Image

    path = Path(path)
    if path.suffix.lower() != ".gif":  # checked before the frames are drawn
        raise ValueError(f"Invalid path value: {str(path)!r} (expected a .gif file)")
    fps = check_float(fps, "fps", min=0.1, max=100.0, expected="frames per second in [0.1, 100]")
    frames = [Image.fromarray(f).quantize(colors=32, method=Image.Quantize.FASTOCTREE)
              for f in gait_frames(params, thetas, body_xs, title=title, dpi=dpi)]
    duration = int(round(1000 / fps))
    return write_with(path, lambda fh: frames[0].save(fh, format="GIF", save_all=True, append_images=frames[1:],
                                                      duration=duration, loop=0, optimize=True))


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m torchsga.envs.plotting --out PATH``: a trajectory picture of the scripted gait (and, on
    request, the contact region and one state)."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--out", help="PNG path for the trajectory picture")
    parser.add_argument("--contact-out", help="PNG path for the contact-region picture (optional)")
    parser.add_argument("--state-out", help="PNG path for a picture of one state, --theta and --body-x (optional)")
    parser.add_argument("--theta", type=float, nargs=2, default=(0.0, -90.0), metavar=("THETA1", "THETA2"),
                        help="joint angles in degrees for --state-out")
    parser.add_argument("--body-x", type=float, default=0.0, help="body position for --state-out")
    parser.add_argument("--policy", choices=("gait", "random"), default="gait", help="which policy to draw")
    parser.add_argument("--warmup", type=int, default=10, help="steps run before the window")
    parser.add_argument("--steps", type=int, default=24, help="steps in the drawn window")
    parser.add_argument("--cells", type=int, default=4, help="k for the contact-region grid")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not (args.out or args.contact_out or args.state_out):
        parser.error("nothing to write: give --out, --contact-out and/or --state-out")

    env = Crawler(1, seed=args.seed, dtype=torch.float64)
    if args.out:
        env.reset()
        if args.policy == "gait":
            def policy(obs: Tensor | None, e: Crawler) -> Tensor:
                return scripted_gait(e.theta)
        else:
            g = torch.Generator().manual_seed(args.seed)

            def policy(obs: Tensor | None, e: Crawler) -> Tensor:
                return torch.randint(0, 4, (e.num_envs,), generator=g)
        record_trajectory(env, policy, args.warmup)
        thetas, xs = record_trajectory(env, policy, args.steps)
        fig = plot_trajectory(env.params, thetas, xs, title=(
            f"{'scripted gait' if args.policy == 'gait' else 'random policy'}, steps {args.warmup}..{args.warmup + args.steps}"
            f" (seed {args.seed}): body moved {xs[-1] - xs[0]:+.1f}"
        ))
        save_figure(fig, args.out, dpi=120)
        print(f"wrote {args.out}")
    if args.contact_out:
        save_figure(plot_contact_map(env.params, args.cells), args.contact_out, dpi=120)
        print(f"wrote {args.contact_out}")
    if args.state_out:
        plot_state(env.params, args.theta, args.body_x, path=args.state_out)
        print(f"wrote {args.state_out}")


if __name__ == "__main__":
    main()
