"""Environments for torchsga: batched torch-tensor tasks. Imports nothing from ``torchsga`` but its
torch-only leaf ``torchsga._primitives`` (the action encoding, the sampling rule, the number check).

- :class:`Crawler`: the paper's two-link crawling robot (crawler model v1, docs/crawler.md);
- :mod:`envs.pomdp`: small exact POMDPs with exact, differentiable values;
- :mod:`envs.protocol`: the :class:`TensorEnv` protocol they all follow (one autoreset rule);
- :mod:`envs.registry`: ids for :func:`make` (``crawler``, ``aliased-cycle``, a user's env via
  :func:`register`, any Gymnasium id through :class:`envs.gym_vector.GymVectorEnv`);
- :func:`envs.checker.check_env`: the conformance test of the protocol, for any env.

With gymnasium installed (the ``gym`` extra), importing ``envs`` registers ``torchsga/Crawler-v1``.
"""

from envs._crawler_core import CrawlerParams, CrawlerState
from envs.crawler import Crawler, scripted_gait
from envs.pomdp import POMDP, POMDPEnv, aliased_cycle, random_pomdp, two_state_switch
from envs.protocol import TensorEnv, next_obs_seen
from envs.registry import make, register, registered_ids

__all__ = [
    "Crawler", "CrawlerParams", "CrawlerState", "scripted_gait",
    "POMDP", "POMDPEnv", "aliased_cycle", "random_pomdp", "two_state_switch",
    "TensorEnv", "next_obs_seen", "make", "register", "registered_ids",
]

try:  # Gymnasium is optional: register torchsga/Crawler-v1 only where it is installed.
    import gymnasium as _gymnasium  # noqa: F401
except ImportError:
    pass
else:
    from envs.gym_adapters import register as _register_gymnasium

    _register_gymnasium()
