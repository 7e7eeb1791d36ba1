"""Exported graphs (TorchScript, ONNX) give the distribution parameters torch gives, on a batch of
another size than the example's (the batch axis is dynamic)."""

import sys

import pytest
import torch

from torchsga import BernoulliPolicy, CategoricalPolicy, GaussianPolicy
from torchsga.policies.export import DistributionParameters, check_onnx, export_onnx, export_torchscript
from torchsga.policies.stream import StreamPolicy

#: float32: the exported graph may order a sum differently from torch's kernels
ATOL = 1e-5


def _policies():
    g = torch.Generator().manual_seed(0)
    return {
        "categorical_mlp": (CategoricalPolicy(4, 3, (8,), generator=g, init_scale=1.0), (4,)),
        "categorical_agents": (CategoricalPolicy(4, 3, (8, 5), n_agents=2, generator=g, init_scale=1.0), (2, 4)),
        "bernoulli_agents": (BernoulliPolicy(16, 2, n_agents=3, init_scale=1.0, generator=g), (3, 16)),
        "gaussian": (GaussianPolicy(3, 2, (5,), init_log_std=-0.3, generator=g, init_scale=1.0), (3,)),
        "gaussian_agents": (GaussianPolicy(3, 2, (), n_agents=2, init_log_std=0.2, generator=g), (2, 3)),
        "stream_categorical": (_stream(StreamPolicy(4, (8, 6), num_actions=3, generator=g)), (4,)),
        "stream_gaussian": (_stream(StreamPolicy(3, (5,), action_dim=2, generator=g)), (3,)),
    }


def _stream(policy):
    """A stream-x policy whose frozen observation statistics are not the identity's."""
    d = policy.in_features
    with torch.no_grad():
        policy.normalizer.mean.copy_(torch.linspace(-1, 1, d, dtype=torch.float64))
        policy.normalizer.var.copy_(torch.linspace(0.5, 4, d, dtype=torch.float64))
    return policy


def _obs(shape, batch, seed):
    *lead, d = shape
    return torch.randn(*lead, batch, d, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("name", list(_policies()))
def test_the_graph_outputs_are_the_distributions_parameters(name):
    policy, shape = _policies()[name]
    obs = _obs(shape, 6, 1)
    out, dist = DistributionParameters(policy)(obs), policy(obs)
    base = getattr(dist, "base_dist", dist)
    if isinstance(base, torch.distributions.Normal):
        assert torch.equal(out[0], base.loc) and torch.allclose(out[1], base.scale.log(), atol=1e-7, rtol=0)
    else:
        assert torch.allclose(out[0], base.logits, atol=1e-6, rtol=0)  # log_softmax vs logits - logsumexp


@pytest.mark.parametrize("name", list(_policies()))
def test_torchscript_equals_torch_on_another_batch_size(tmp_path, name):
    policy, shape = _policies()[name]
    path = export_torchscript(policy, tmp_path / "p.ts", _obs(shape, 4, 0))
    loaded = torch.jit.load(str(path))
    for batch in (1, 9):
        obs = _obs(shape, batch, 2)
        with torch.no_grad():
            got, expected = loaded(obs), DistributionParameters(policy)(obs)
        assert len(got) == len(expected)
        for g, e in zip(got, expected):
            assert g.shape == e.shape and torch.allclose(g, e, atol=ATOL, rtol=0)


def test_the_example_must_have_the_policys_layout(tmp_path):
    policy, _ = _policies()["categorical_agents"]
    with pytest.raises(ValueError, match=r"Invalid example_obs: \(5, 4\) \(expected a tensor \[K, B, obs_dim\]"):
        export_torchscript(policy, tmp_path / "p.ts", torch.zeros(5, 4))
    with pytest.raises(TypeError, match="Invalid policy: a Linear"):
        DistributionParameters(torch.nn.Linear(2, 2))


def test_onnx_without_the_extra_names_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxscript", None)  # import onnxscript raises ImportError
    policy, shape = _policies()["gaussian"]
    with pytest.raises(ImportError, match=r'pip install "torchsga\[export\]"'):
        export_onnx(policy, tmp_path / "p.onnx", _obs(shape, 4, 0))
    assert not (tmp_path / "p.onnx").exists()


@pytest.mark.slow  # torch.onnx.export through torch.export: about 2-5 s a policy
@pytest.mark.parametrize("name", ["categorical_agents", "gaussian", "stream_gaussian"])  # layer norm: an inner "mean"
def test_onnx_equals_torch_on_another_batch_size(tmp_path, name):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    policy, shape = _policies()[name]
    path = export_onnx(policy, tmp_path / "p.onnx", _obs(shape, 4, 0))
    for batch in (1, 9):
        assert check_onnx(policy, path, _obs(shape, batch, 3)) <= ATOL
    # the check fails on another policy's file: it compares, it does not only run
    other, _ = _policies()[name]
    with torch.no_grad():
        for p in other.parameters():
            p.add_(0.1)
    assert check_onnx(other, path, _obs(shape, 9, 3)) > 1e-3
