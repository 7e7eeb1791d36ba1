"""Finite history windows, the paper's future work ("the combination of SGA method and some state
estimation (finite history windows, ...)"): the observation becomes the last ``m`` observations,
newest first, optionally followed by the previous action.

- :class:`HistoryWindow` wraps a batched tensor env (:class:`envs.Crawler`, :class:`envs.POMDPEnv`);
- :class:`HistoryWindowGym` wraps a single ``gymnasium.Env`` (Gymnasium is imported on use).

=========================  ======================================================================
observation                layout
=========================  ======================================================================
``m`` windows              ``[o_t, o_{t-1}, ..., o_{t-m+1}]``, each ``obs_dim`` long
``include_action=True``    then the previous action: one-hot of its index (discrete actions; the
                           crawler's ``a = 2 y1 + y2``) or its values (Box), zeros before the first
=========================  ======================================================================

At the start of an episode the window is filled with copies of its first observation (as
Gymnasium's ``FrameStackObservation`` does with ``padding_type="reset"``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchsga._primitives import bits_to_index

__all__ = ["HistoryWindow", "HistoryWindowGym"]


def _check_m(m: Any) -> int:
    if not isinstance(m, int) or isinstance(m, bool) or m < 1:
        raise ValueError(f"Invalid m value: {m!r} (expected an integer >= 1)")
    return m


class HistoryWindow:
    """A batched tensor env whose observation is the last ``m`` observations (and the previous
    action). Everything else (``num_envs``, ``params``, ``theta``, ``body_x``, ...) is the wrapped
    env's. Same-step autoreset (truncation) restarts the window of the envs that restarted;
    ``info["final_obs"]`` is then the window of the ended episode."""

    def __init__(self, env: Any, m: int, *, include_action: bool = False) -> None:
        self.env, self.m, self.include_action = env, _check_m(m), bool(include_action)
        self.n_actions = int(getattr(env, "num_actions", getattr(env, "n_actions", 0)))
        if include_action and not self.n_actions:
            raise ValueError(f"Invalid include_action value: True, but {type(env).__name__} declares no action count")
        self._window: Tensor | None = None  # [N, m, obs_dim], newest first
        self._last_action: Tensor | None = None  # [N, n_actions]

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    @property
    def obs_dim(self) -> int:
        return self.m * self.env.obs_dim + (self.n_actions if self.include_action else 0)

    @property
    def num_cells(self) -> int | None:  # a window of one-hot cells is not one-hot
        return None

    def _obs(self) -> Tensor:
        parts = [self._window.reshape(self._window.shape[0], -1)]
        if self.include_action:
            parts.append(self._last_action)
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]

    def reset(self, seed: int | None = None) -> tuple[Tensor, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed)
        self._window = obs.unsqueeze(1).repeat(1, self.m, 1)
        self._last_action = torch.zeros(obs.shape[0], self.n_actions, dtype=obs.dtype, device=obs.device)
        return self._obs(), info

    def _action_code(self, action: Tensor) -> Tensor:
        if action.ndim == 2:  # bits (y1, ..., yk) -> index
            action = bits_to_index(action)
        return torch.nn.functional.one_hot(action.long(), self.n_actions).to(self._window.dtype)

    def step(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, dict[str, Any]]:
        if self._window is None:
            raise RuntimeError("HistoryWindow.step() called before reset(): call env.reset() first")
        obs, reward, terminated, truncated, info = self.env.step(action)
        final = info.get("final_obs")
        if self.include_action:
            self._last_action = self._action_code(action)
        pushed = torch.cat([(obs if final is None else final).unsqueeze(1), self._window[:, :-1]], dim=1)
        if final is not None:  # the ended episodes' windows go to info; their new windows restart
            self._window = pushed
            info = {**info, "final_obs": self._obs()}
            restart = (terminated | truncated)
            fresh = obs.unsqueeze(1).repeat(1, self.m, 1)
            self._window = torch.where(restart[:, None, None], fresh, pushed)
            if self.include_action:
                self._last_action = self._last_action.masked_fill(restart[:, None], 0.0)
        else:
            self._window = pushed
        return self._obs(), reward, terminated, truncated, info

    def state_dict(self) -> dict[str, Any]:
        state = {"env": self.env.state_dict(), "window": self._window.clone()}
        if self.include_action:
            state["last_action"] = self._last_action.clone()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.env.load_state_dict(state["env"])
        if state["window"].shape[1:] != (self.m, self.env.obs_dim):
            raise ValueError(f"Invalid state: window of shape {tuple(state['window'].shape)} for m={self.m}")
        self._window = state["window"].clone()
        if self.include_action:
            self._last_action = state["last_action"].clone()


def HistoryWindowGym(env: Any, m: int, *, include_action: bool = False) -> Any:  # noqa: N802 (a wrapper factory)
    """A ``gymnasium.Wrapper`` whose observation is the last ``m`` (flattened) observations,
    newest first, then optionally the previous action (one-hot for ``Discrete``, the values for
    ``Box``). The observation space is a ``Box`` with the bounds repeated."""
    import gymnasium as gym

    class _HistoryWindowGym(gym.Wrapper):
        def __init__(self, env: gym.Env) -> None:
            super().__init__(env)
            self.m, self.include_action = _check_m(m), bool(include_action)
            space = env.observation_space
            if not isinstance(space, gym.spaces.Box):
                raise ValueError(f"Invalid env: HistoryWindowGym needs a Box observation space, got {space}")
            low, high = [np.tile(b.astype(np.float32).ravel(), self.m) for b in (space.low, space.high)]
            act = env.action_space
            if include_action:
                if isinstance(act, gym.spaces.Discrete):
                    self._act_dim = int(act.n)
                    alow, ahigh = np.zeros(self._act_dim, np.float32), np.ones(self._act_dim, np.float32)
                elif isinstance(act, gym.spaces.Box):
                    self._act_dim = int(np.prod(act.shape))
                    alow, ahigh = act.low.astype(np.float32).ravel(), act.high.astype(np.float32).ravel()
                else:
                    raise ValueError(f"Invalid env: include_action needs a Discrete or Box action space, got {act}")
                low, high = np.concatenate([low, alow]), np.concatenate([high, ahigh])
            self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
            self._window: np.ndarray | None = None
            self._last = None

        def _obs(self) -> np.ndarray:
            parts = [self._window.ravel()]
            if self.include_action:
                parts.append(self._last)
            return np.concatenate(parts).astype(np.float32)

        def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
            obs, info = self.env.reset(**kwargs)
            flat = np.asarray(obs, dtype=np.float32).ravel()
            self._window = np.tile(flat, (self.m, 1))
            if self.include_action:
                self._last = np.zeros(self._act_dim, np.float32)
            return self._obs(), info

        def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
            if self._window is None:
                raise RuntimeError("HistoryWindowGym.step() called before reset(): call env.reset() first")
            obs, reward, terminated, truncated, info = self.env.step(action)
            self._window = np.concatenate([np.asarray(obs, dtype=np.float32).ravel()[None], self._window[:-1]])
            if self.include_action:
                if isinstance(self.env.action_space, gym.spaces.Discrete):
                    self._last = np.zeros(self._act_dim, np.float32)
                    self._last[int(action) - int(self.env.action_space.start)] = 1.0
                else:
                    self._last = np.asarray(action, dtype=np.float32).ravel()
            return self._obs(), reward, terminated, truncated, info

    return _HistoryWindowGym(env)
