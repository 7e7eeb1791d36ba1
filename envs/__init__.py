"""Environments for torchsga: batched torch-tensor tasks. Imports nothing from ``torchsga`` but its
torch-only leaf ``torchsga._primitives`` (the action encoding, the sampling rule, the number check).

- :class:`Crawler`: the paper's two-link crawling robot (crawler model v1, docs/crawler.md);
- :mod:`envs.pomdp`: small exact POMDPs with exact, differentiable values.

With gymnasium installed (the ``gym`` extra), importing ``envs`` registers ``torchsga/Crawler-v1``.
"""

from envs._crawler_core import CrawlerParams, CrawlerState
from envs.crawler import Crawler, scripted_gait
from envs.pomdp import POMDP, POMDPEnv, aliased_cycle, random_pomdp, two_state_switch

__all__ = [
    "Crawler", "CrawlerParams", "CrawlerState", "scripted_gait",
    "POMDP", "POMDPEnv", "aliased_cycle", "random_pomdp", "two_state_switch",
]

try:  # Gymnasium is optional: register torchsga/Crawler-v1 only where it is installed.
    import gymnasium as _gymnasium  # noqa: F401
except ImportError:
    pass
else:
    from envs.gym_adapters import register as _register_gymnasium

    _register_gymnasium()
