"""torchsga: online policy-gradient with eligibility traces for PyTorch.

Kimura, Miyazaki & Kobayashi (1997), "Reinforcement Learning in POMDPs with Function
Approximation": a memory-less stochastic policy improved by stochastic gradient ascent (SGA).
"""

from torchsga.optim import SGAOptimizer, sga
from torchsga.policies import BernoulliPolicy, CategoricalPolicy, GaussianPolicy, load_policy, policy_info, save_policy

__version__ = "0.1.0"

__all__ = ["SGAOptimizer", "sga", "BernoulliPolicy", "CategoricalPolicy", "GaussianPolicy", "load_policy", "policy_info",
           "save_policy", "__version__"]
