"""Build the environment and the learner that a :class:`Config` describes."""

from __future__ import annotations

import torch

from envs import Crawler
from torchsga.experiment.config import Config, ConfigError
from torchsga.learners import Learner, SGALearner

__all__ = ["resolve_device", "make_env", "make_learner"]


def resolve_device(name: str) -> torch.device:
    """The torch device of ``Config.device``; a device this machine lacks is a :class:`ConfigError`."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ConfigError(f"Invalid device value: {name!r} (expected cpu, cuda, cuda:N or auto)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"Invalid device value: {name!r} (CUDA is not available on this machine; use cpu or auto)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            last = torch.cuda.device_count() - 1
            raise ConfigError(f"Invalid device value: {name!r} (expected cuda:0 to cuda:{last}, cpu or auto)")
    return device


def make_env(config: Config, device: torch.device) -> Crawler:
    """The crawler, wrapped in a history window when ``config.history > 1`` or ``history_action``."""
    env = Crawler(
        config.trials, observation=config.observation, noise_std=config.noise_std, substeps=config.substeps,
        device=device, dtype=getattr(torch, config.dtype), seed=config.seed + 1,
    )
    if config.history > 1 or config.history_action:
        from envs.history import HistoryWindow

        return HistoryWindow(env, config.history, include_action=config.history_action)
    return env


def make_learner(config: Config, obs_dim: int, device: torch.device) -> Learner:
    dtype = getattr(torch, config.dtype)
    common = dict(seed=config.seed, device=device, dtype=dtype)
    if config.learner == "sga":
        return SGALearner.bernoulli(
            obs_dim, config.trials, lr=config.lr, gamma=config.gamma, baseline=config.baseline,
            init_scale=config.init_scale, **common,
        )
    if config.learner == "q":
        from torchsga.learners import BoltzmannSchedule, LinearQLearner, TabularQLearner

        # a window of cells is multi-hot: Q is then linear in it (a table needs one cell per observation)
        windowed = config.history > 1 or config.history_action
        cls = LinearQLearner if config.observation == "continuous" or windowed else TabularQLearner
        schedule = BoltzmannSchedule(config.q_temp_numerator, config.q_temp_offset)
        return cls(obs_dim, config.trials, alpha=config.q_alpha, gamma=config.q_gamma, temperature=schedule, **common)
    if config.learner == "jsj":
        from torchsga.learners import JSJLearner

        return JSJLearner(obs_dim, config.trials, gamma_t=config.jsj_gamma, increment=config.jsj_increment, **common)
    raise ValueError(f"Invalid learner value: {config.learner!r} (expected sga, q or jsj)")
