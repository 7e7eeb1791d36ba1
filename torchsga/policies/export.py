"""Export a policy's graph, observation to distribution parameters, to TorchScript or ONNX.

The exported graph is :class:`DistributionParameters` of the policy: ``obs`` to

==========================  ===================================  ==========================================
policy                      outputs                              shape (one agent / ``n_agents=K``)
==========================  ===================================  ==========================================
``CategoricalPolicy``       ``logits`` (normalized: log-probs)   ``[B, num_actions]`` / ``[K, B, num_actions]``
``BernoulliPolicy``         ``logits`` of each bit               ``[B, n_outputs]`` / ``[K, B, n_outputs]``
``GaussianPolicy``          ``mean``, ``log_std``                ``[B, action_dim]`` each / ``[K, B, ...]``
``StreamPolicy``            ``logits`` (normalized), or          ``[B, num_actions]``, or
                            ``mean``, ``log_std``                ``[B, action_dim]`` each
==========================  ===================================  ==========================================

with the batch axis ``B`` dynamic (the example's size is not baked in): exactly what the
distribution of ``policy(obs)`` holds (``.logits``; ``.base_dist.loc`` and ``.base_dist.scale.log()``).
Sampling stays with the caller (argmax of the logits for the greedy action). ONNX needs the
``export`` extra (``pip install "torchsga[export]"``: onnx, onnxscript, onnxruntime).
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from torchsga._atomic import write_bytes, write_with
from torchsga.policies.stochastic import BernoulliPolicy, CategoricalPolicy, GaussianPolicy

__all__ = ["DistributionParameters", "export_torchscript", "export_onnx", "check_onnx"]


class DistributionParameters(nn.Module):
    """``policy`` as a graph from ``obs`` to its distribution's parameters (see the module docstring);
    ``output_names`` names them. Holds ``policy`` itself (not a copy)."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        # another policy class says what its distribution holds: distribution_parameters(obs) and
        # distribution_parameter_names (e.g. torchsga.policies.stream.StreamPolicy)
        self.own = callable(getattr(policy, "distribution_parameters", None)) and hasattr(
            policy, "distribution_parameter_names")
        if not (self.own or isinstance(policy, (BernoulliPolicy, CategoricalPolicy, GaussianPolicy))):
            raise TypeError(f"Invalid policy: a {type(policy).__name__} (expected a BernoulliPolicy, CategoricalPolicy "
                            "or GaussianPolicy, whose parameters are known, or a policy with distribution_parameters("
                            "obs) and distribution_parameter_names, such as StreamPolicy)")
        self.policy = policy
        self.gaussian = isinstance(policy, GaussianPolicy)
        self.output_names = (tuple(policy.distribution_parameter_names) if self.own
                             else ("mean", "log_std") if self.gaussian else ("logits",))

    def forward(self, obs: Tensor) -> tuple[Tensor, ...]:
        p = self.policy
        if self.own:
            return tuple(p.distribution_parameters(obs))
        if isinstance(p, BernoulliPolicy):
            return (p.logits(obs),)
        z = p.net(obs)
        if not self.gaussian:
            return (F.log_softmax(z, -1),)  # what Categorical(logits=z).logits holds
        log_std = p.log_std if p.n_agents is None else p.log_std.unsqueeze(-2)  # [K, 1, A] over [K, B, A]
        return z, log_std.expand_as(z)


def _check_example(policy: nn.Module, example_obs: Tensor) -> Tensor:
    if not isinstance(example_obs, Tensor) or example_obs.ndim != (2 if getattr(policy, "n_agents", None) is None else 3):
        got = tuple(example_obs.shape) if isinstance(example_obs, Tensor) else type(example_obs).__name__
        want = "[B, obs_dim]" if getattr(policy, "n_agents", None) is None else "[K, B, obs_dim]"
        raise ValueError(f"Invalid example_obs: {got} (expected a tensor {want}, B the batch axis, which stays dynamic)")
    return example_obs


def export_torchscript(policy: nn.Module, path: str | os.PathLike[str], example_obs: Tensor) -> Path:
    """Trace ``policy``'s :class:`DistributionParameters` on ``example_obs`` and save it to ``path``
    (``torch.jit.load(path)(obs)`` returns the tuple of parameters). Written atomically."""
    graph = DistributionParameters(policy).eval()
    example_obs = _check_example(policy, example_obs)
    with torch.no_grad(), warnings.catch_warnings():
        # the layers' shape checks become constants of the trace (they hold for any batch size), and
        # torch marks TorchScript itself deprecated in favour of torch.export (what export_onnx uses)
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning, message=r".*torch\.jit")
        traced = torch.jit.trace(graph, (example_obs,), check_trace=False)
        return write_with(path, lambda fh: torch.jit.save(traced, fh))


def export_onnx(policy: nn.Module, path: str | os.PathLike[str], example_obs: Tensor) -> Path:
    """Export ``policy``'s :class:`DistributionParameters` to an ONNX file at ``path`` (input
    ``obs``, outputs :attr:`DistributionParameters.output_names`, batch axis dynamic), through
    ``torch.onnx.export``. Needs ``pip install "torchsga[export]"``. Written atomically."""
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as e:
        raise ImportError(f'ONNX export needs onnx and onnxscript ({e}): pip install "torchsga[export]"') from None
    graph = DistributionParameters(policy).eval()
    example_obs = _check_example(policy, example_obs)
    batch = torch.export.Dim("batch", min=1)
    dims = {0: batch} if example_obs.ndim == 2 else {1: batch}
    # torch's exporter logs a line per torchvision op it cannot register and warns of its own
    # deprecations: quiet for the call, restored after
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning, message=".*LeafSpec")
            program = torch.onnx.export(graph, (example_obs,), dynamo=True, input_names=["obs"],
                                        dynamic_shapes={"obs": dims}, verbose=False)
    finally:
        registration.setLevel(level)
    _name_outputs(program.model.graph, graph.output_names)
    return write_bytes(path, program.model_proto.SerializeToString())


def _name_outputs(graph: Any, names: Sequence[str]) -> None:
    """Give the ONNX ``graph``'s outputs ``names``. The exporter names inner values after their ops
    (a layer norm's ``mean``): one that holds an output's name is renamed first, as torch's own
    ``output_names`` would leave two values of that name (an invalid model)."""
    outputs = {id(v) for v in graph.outputs}
    values = [*graph.inputs, *graph.initializers.values(), *(v for node in graph.all_nodes() for v in node.outputs)]
    taken = {v.name for v in values} | set(names)
    for v in values:
        if v.name in names and id(v) not in outputs:
            i = 1
            while f"{v.name}_{i}" in taken:
                i += 1
            v.name = f"{v.name}_{i}"
            taken.add(v.name)
    for v, name in zip(graph.outputs, names):
        v.name = name


def check_onnx(policy: nn.Module, path: str | os.PathLike[str], obs: Tensor) -> float:
    """The largest absolute difference between onnxruntime's outputs of the ONNX file at ``path``
    on ``obs`` and torch's (:class:`DistributionParameters` of ``policy``). Needs onnxruntime
    (``pip install "torchsga[export]"``)."""
    try:
        import onnxruntime
    except ImportError as e:
        raise ImportError(f'Checking an ONNX file needs onnxruntime ({e}): pip install "torchsga[export]"') from None
    graph = DistributionParameters(policy).eval()
    with torch.no_grad():
        expected = graph(obs)
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    got = session.run(None, {"obs": obs.detach().cpu().numpy()})
    return max(float((torch.from_numpy(g) - e.detach().cpu()).abs().max()) for g, e in zip(got, expected))
