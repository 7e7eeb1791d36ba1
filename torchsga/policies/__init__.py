"""Stochastic policy modules: ``nn.Module``s returning ``torch.distributions``; imports torch only."""

from torchsga.policies._layers import AgentLinear, AgentMLP
from torchsga.policies.artifacts import load_policy, policy_info, register_policy, save_policy
from torchsga.policies.sampling import sample
from torchsga.policies.stochastic import BernoulliPolicy, CategoricalPolicy, GaussianPolicy
from torchsga.policies.stream import StreamMLP, StreamPolicy

__all__ = ["AgentLinear", "AgentMLP", "BernoulliPolicy", "CategoricalPolicy", "GaussianPolicy", "sample",
           "load_policy", "policy_info", "register_policy", "save_policy", "StreamMLP", "StreamPolicy"]
