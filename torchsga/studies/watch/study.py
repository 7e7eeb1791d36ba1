"""Play a trained run's policy: ``train.py --experiment watch --run RUN_DIR``.

The policy comes from the run folder's policy file (:func:`torchsga.policies.artifacts.load_policy`;
trials mode: trial ``--trial K``, default 0), the environment from the run's own settings (one copy of
it, :func:`~torchsga.experiment.factory.make_env`). It plays ``--episodes`` episodes (an episode is cut
after ``--eval-steps`` steps: a continuing task's episodes are windows of that many steps), sampling
its actions or, with ``--deterministic``, taking the most probable one, exactly as the run's
evaluation acts (:func:`~torchsga.experiment.callbacks.evaluate.policy_actor`), from the seeds of the
evaluation at the policy's step (:func:`~torchsga.experiment.callbacks.evaluate.evaluation_seeds`)
and the trial's own action stream: in trials mode the first episode is the one that evaluation
played on trial K. It prints each episode's return and length. ``--env`` is taken only to confirm a
run's ``module:id`` env (another env is refused). It also writes into the run folder:

- the crawler: ``gait_trial<K>.gif``, the first ``--frames`` steps of the first episode drawn with the
  env's own pictures (:func:`torchsga.envs.plotting.animate_gait`);
- a Gymnasium task with ``--video``: one MP4 per episode in ``videos/``,
  ``watch-step<S>-episode-<i>.mp4`` (S: the policy's step; ``gymnasium.wrappers.RecordVideo`` on a
  ``render_mode="rgb_array"`` env; needs the ``video`` extra: moviepy, and pygame, which draws
  Gymnasium's classic-control tasks).
"""

from __future__ import annotations

import argparse
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from torchsga import envs
from torchsga._primitives import TrialStreams
from torchsga.envs.history import HistoryWindow
from torchsga.envs.plotting import animate_gait
from torchsga.experiment.callbacks.evaluate import EvalResult, evaluation_seeds, play_episodes, policy_actor
from torchsga.experiment.config import Config, ConfigError, settings_table
from torchsga.experiment.factory import make_env, parse_kwargs
from torchsga.policies.artifacts import load_policy, policy_info
from torchsga.studies.registry import StudyCall

__all__ = ["watch", "add_arguments", "from_command_line"]

#: the run settings a watch takes from the command line (the others come from the run)
ALLOWED_FLAGS = ("--deterministic", "--eval-steps", "--env")


def add_arguments(group: argparse._ArgumentGroup) -> None:
    group.add_argument("--run", dest="watch_run", metavar="RUN_DIR", default=None,
                       help="the run folder to watch (its policy.pt), or its policy.pt or checkpoint.pt")
    group.add_argument("--episodes", dest="watch_episodes", type=int, default=3, metavar="N",
                       help="episodes to play (default: 3)")
    group.add_argument("--trial", dest="watch_trial", type=int, default=None, metavar="K",
                       help="trials mode: the trial whose policy plays (default: 0)")
    group.add_argument("--video", dest="watch_video", action="store_true",
                       help="Gymnasium tasks: record each episode as an MP4 in the run folder's videos/ "
                       "(the video extra: pip install \"torchsga[video]\")")
    group.add_argument("--frames", dest="watch_frames", type=int, default=80, metavar="N",
                       help="the crawler: steps drawn in the gait animation (default: 80)")


def _run_config(info: dict[str, Any], env_id: str | None) -> Config:
    """The run's config, from the policy file's flat settings (untrusted: each is checked; settings
    this torchsga does not know are refused)."""
    flat = info.get("config")
    if not isinstance(flat, dict) or not flat:
        raise ConfigError(f"Policy file {info['path']} holds no run settings (meta.config): it was not written by a "
                          "run, so there is no environment to play it in")
    saved_env = flat.get("env.id")
    if env_id is not None and env_id != saved_env:
        raise ConfigError(f"Invalid env value: {env_id!r} (policy file {info['path']} was trained on env "
                          f"{saved_env!r}: watch plays it there; --env only confirms a module:id env)")
    if isinstance(saved_env, str) and ":" in saved_env and env_id != saved_env:
        raise ConfigError(f"Policy file {info['path']} is of env {saved_env!r}, which imports the module "
                          f"{saved_env.partition(':')[0]!r}; torchsga does not import a module named inside a file: if "
                          f"you trust it, watch with --env {saved_env}")
    table = settings_table()
    unknown = sorted(k for k in flat if k not in table)
    if unknown:
        raise ConfigError(f"Policy file {info['path']}: unknown setting(s) {unknown} in meta.config (written by "
                          "another version of torchsga?)")
    try:
        return Config.from_flat(**flat)
    except ConfigError as e:
        raise ConfigError(f"Policy file {info['path']}: its settings do not make a run ({e})") from None


def _crawler_of(env: Any) -> Any:
    """The crawler under a history window (or the env itself); None for another env."""
    inner = getattr(env, "env", env)
    return inner if isinstance(inner, envs.Crawler) else None


def _video_env(config: Config, folder: Path, episodes: int, seed: int, prefix: str) -> Any:
    """One copy of the run's Gymnasium task, rendered (``rgb_array``) and recorded by RecordVideo into
    ``folder``: the first ``episodes`` episodes, one MP4 each."""
    import importlib.util

    import gymnasium as gym
    from gymnasium.wrappers import RecordVideo

    if importlib.util.find_spec("moviepy") is None:
        raise ConfigError('Invalid video value: True (recording needs moviepy: pip install "torchsga[video]")')
    try:
        entry = str(gym.spec(config.env.id).entry_point)
    except gym.error.Error:
        entry = ""
    if importlib.util.find_spec("pygame") is None and any(f"gymnasium.envs.{kind}" in entry
                                                          for kind in ("classic_control", "box2d", "toy_text")):
        raise ConfigError(f"Invalid video value: True ({config.env.id} draws its frames with pygame, which is not "
                          'installed: pip install "torchsga[video]")')

    kwargs = parse_kwargs(config.env.kwargs)
    if kwargs.get("render_mode") not in (None, "rgb_array"):
        raise ConfigError(f"Invalid env_kwargs value: render_mode={kwargs['render_mode']!r} (a video is recorded from "
                          "render_mode='rgb_array')")
    kwargs["render_mode"] = "rgb_array"

    def record(env: Any) -> Any:
        return RecordVideo(env, str(folder), episode_trigger=lambda e: e < episodes, name_prefix=prefix,
                           disable_logger=True)

    env = envs.make(config.env.id, 1, seed=seed, dtype=getattr(torch, config.run.dtype), wrappers=[record], **kwargs)
    if config.env.history > 1 or config.env.history_action:  # the window the policy was trained on
        env = HistoryWindow(env, config.env.history, include_action=config.env.history_action)
    return env


def _move_videos(tmp: Path, dest: Path) -> list[Path]:
    """The MP4s RecordVideo wrote into ``tmp``, each moved whole into ``dest`` (a rename: a video in
    ``dest`` is never half-written); ``tmp`` is removed."""
    dest.mkdir(exist_ok=True)
    out = []
    for f in sorted(tmp.glob("*.mp4")):
        os.replace(f, dest / f.name)
        out.append(dest / f.name)
    shutil.rmtree(tmp, ignore_errors=True)
    return out


def watch(run: str | os.PathLike[str], *, episodes: int = 3, trial: int | None = None, deterministic: bool = False,
          video: bool = False, frames: int = 80, horizon: int | None = None, env_id: str | None = None,
          log: Callable[[str], None] = print) -> dict[str, Any]:
    """Play the policy of run folder ``run`` (see the module docstring) and return ``{"result":
    EvalResult, "files": {...}, "config": Config}``. ``horizon``: the longest episode (default: the
    run's ``eval.steps``). ``env_id``: the run's env id when it is a user's ``module:id`` (imported
    only when given here)."""
    for name, value, least in (("episodes", episodes, 1), ("frames", frames, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ConfigError(f"Invalid {name} value: {value!r} (expected an int >= {least})")
    info = policy_info(run)
    config = _run_config(info, env_id)
    mode = config.mode
    if mode == "trials":
        k = 0 if trial is None else trial
        trials = config.run.trials
        if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < trials:
            raise ConfigError(f"Invalid trial value: {k!r} (expected an int in [0, {trials}): the run has {trials} "
                              "trials)")
        policy = load_policy(run, trial=k)
        config = config.replace(**{"run.trials": 1, "run.first_trial": config.run.first_trial + k, "run.sweep": "",
                                   "run.resume": "", "run.device": "cpu"})
    else:
        if trial is not None:
            raise ConfigError(f"Invalid trial value: {trial!r} (a {mode}-mode run has one policy, no trials)")
        k = None
        policy = load_policy(run)
        config = config.replace(**{"shared.num_envs": 1, "run.resume": "", "run.device": "cpu"})
    horizon = config.eval.steps if horizon is None else horizon
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ConfigError(f"Invalid eval_steps value: {horizon!r} (expected an int >= 1)")
    run_dir = Path(info["path"]).parent
    step = info.get("step") if isinstance(info.get("step"), int) and info["step"] >= 0 else 0
    env_seed, action_seed = evaluation_seeds(config.run.seed, step)
    files: dict[str, Any] = {}
    tmp = None
    if video:
        if not config.gymnasium:
            raise ConfigError(f"Invalid video value: True (videos are of Gymnasium tasks; env {config.env.id!r} is not "
                              "one: the crawler's gait is drawn as a GIF without --video)")
        tmp = run_dir / f".videos.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
        env = _video_env(config, tmp, episodes, env_seed, f"watch-step{step}")
    else:
        env = make_env(config, torch.device("cpu"))
    crawler = _crawler_of(env)
    states: list[tuple[Any, float]] = []

    def keep(e: Any) -> None:
        if len(states) <= frames:
            states.append((crawler.theta[0].double().numpy().copy(), float(crawler.body_x[0])))

    try:
        # the stream of the trial's own index (trials mode; shared mode: copy 0's), as the evaluation draws
        # its actions, and the evaluation's rule of acting (policy_actor): in trials mode the first episode
        # is the one the evaluation at the policy's step played on that trial
        index = config.run.first_trial if mode == "trials" else 0
        streams = TrialStreams(action_seed, indices=[index], dtype=env.dtype)
        act = policy_actor(policy, deterministic, streams)
        result = play_episodes(env, act, episodes, horizon, seed=env_seed, on_step=keep if crawler is not None else None)
    finally:
        env.close()  # RecordVideo saves the video it is recording on close
    who = f"trial {k}" if k is not None else "the shared policy"
    how = "most probable actions" if deterministic else "sampled actions"
    log(f"watching {run_dir.name}: {who}, {how}, {episodes} episode(s) of {config.obs_label} (at most {horizon:,} "
        "steps each)")
    _print_episodes(result, log)
    if tmp is not None:
        files["videos"] = _move_videos(tmp, run_dir / "videos")
        for p in files["videos"]:
            log(f"wrote {p}")
    if crawler is not None:
        thetas = np.stack([s[0] for s in states])
        xs = np.array([s[1] for s in states])
        name = f"gait_trial{k}.gif" if k is not None else "gait.gif"
        title = f"{config.run.learner}, {config.obs_label}" + (f", trial {k}" if k is not None else "")
        files["gait"] = animate_gait(crawler.params, thetas, xs, run_dir / name, title=title)
        log(f"wrote {files['gait']} ({len(states) - 1} steps, body moved {xs[-1] - xs[0]:+.1f})")
    return {"result": result, "files": files, "config": config}


def _print_episodes(result: EvalResult, log: Callable[[str], None]) -> None:
    returns, lengths, cut = result.returns[0], result.lengths[0], result.cut[0]
    for i, (r, n, c) in enumerate(zip(returns.tolist(), lengths.tolist(), cut.tolist())):
        tail = f" (cut there; mean reward per step {r / n:.4f})" if c else ""
        log(f"episode {i + 1}: return {r:.4g}, length {n}{tail}")
    log(f"mean over {returns.numel()} episode(s): return {float(returns.mean()):.4g}, length "
        f"{float(lengths.double().mean()):.1f}, reward per step {float(result.reward_per_step[0]):.4f}")


def from_command_line(call: StudyCall) -> int:
    """``train.py --experiment watch --run RUN_DIR [--episodes N] [--trial K] [--deterministic] [--video]``."""
    args = call.args
    if not args.watch_run:
        raise ConfigError("--experiment watch needs --run RUN_DIR (a run folder, e.g. runs/crawler__sga__cells16__...)")
    extra = [f for f in call.given if f not in ALLOWED_FLAGS]
    if extra:
        raise ConfigError(f"--experiment watch takes the run's own settings: {', '.join(extra)} would not be used "
                          f"(it takes {', '.join(ALLOWED_FLAGS)})")
    given = set(call.given)
    horizon = call.config.eval.steps if "--eval-steps" in given else None
    watch(args.watch_run, episodes=args.watch_episodes, trial=args.watch_trial,
          deterministic=call.config.eval.deterministic, video=args.watch_video, frames=args.watch_frames,
          horizon=horizon, env_id=call.config.env.id if "--env" in given else None, log=call.log)
    return 0

