"""NumPy rewards and masks, as Gymnasium gives them: the same bits as the float or tensor they hold,
refused at once when not finite, clear errors when of the wrong shape or dtype."""

import numpy as np
import pytest
import torch
from torch import nn

from torchsga import SGAOptimizer
from torchsga.optim import EligibilityTraces, NonFiniteRewardError, sga

K = 3


def _sga_run(rewards, baseline=0.01):
    """Weights after SGAOptimizer steps with these rewards (one per step), float32 weights [K, 2]."""
    g = torch.Generator().manual_seed(0)
    w = nn.Parameter(torch.randn(K, 2, generator=g))
    opt = SGAOptimizer([w], lr=0.3, gamma=0.9, baseline=baseline)
    for r in rewards:
        w.grad = torch.randn(K, 2, generator=g)
        opt.step(reward=r)
    return w.detach().clone()


# values that float32 does not hold exactly: a float64 -> float32 rounding in the wrong place shows
VALUES = [0.1, -1.0 / 3.0, 2.7, 0.0, -1.0]


@pytest.mark.parametrize("baseline", [0.01, "running"])
def test_numpy_scalars_step_as_the_float_they_hold(baseline):
    for dtype in (np.float32, np.float64, np.float16):
        ours = _sga_run([dtype(v) for v in VALUES], baseline)
        assert torch.equal(ours, _sga_run([float(dtype(v)) for v in VALUES], baseline)), dtype
    ints = [np.int64(v) for v in (1, -2, 0, 3, 1)]
    assert torch.equal(_sga_run(ints, baseline), _sga_run([float(v) for v in ints], baseline))
    # a wrong conversion would move the weights elsewhere: the numbers do matter
    assert not torch.equal(_sga_run([np.float32(v) for v in VALUES], baseline), _sga_run([0.5] * 5, baseline))


@pytest.mark.parametrize("baseline", [0.01, "running"])
def test_numpy_arrays_step_as_the_tensor_they_hold(baseline):
    for dtype in (np.float32, np.float64, np.int64):
        rows = [np.array([v, -v, 2 * v], dtype=dtype) for v in VALUES]
        assert torch.equal(_sga_run(rows, baseline), _sga_run([torch.tensor(r) for r in rows], baseline)), dtype
        zero_d = [np.array(v, dtype=dtype) for v in VALUES]
        assert torch.equal(_sga_run(zero_d, baseline), _sga_run([torch.tensor(r) for r in zero_d], baseline)), dtype
    # non-contiguous, read-only and big-endian arrays hold the same numbers
    rows = [np.array([v, 9.0, -v, 9.0, 2 * v])[::2] for v in VALUES]
    for r in rows:
        r.flags.writeable = False
    want = _sga_run([torch.tensor(r.copy()) for r in rows], baseline)
    assert torch.equal(_sga_run(rows, baseline), want)
    assert torch.equal(_sga_run([r.astype(">f8") for r in rows], baseline), want)


def test_functional_sga_takes_numpy_rewards_as_the_optimizer_does():
    g = torch.Generator().manual_seed(1)
    w0, grads = torch.randn(K, 2, generator=g), [torch.randn(K, 2, generator=g) for _ in VALUES]
    out = []
    for wrap in (lambda v: np.array([v, v / 2, -v], dtype=np.float32), lambda v: torch.tensor([v, v / 2, -v],
                                                                                              dtype=torch.float32)):
        w, trace = w0.clone(), torch.zeros(K, 2)
        for v, grad in zip(VALUES, grads):
            sga([w], [grad], [trace], reward=wrap(v), lr=0.3, gamma=0.9, baseline=0.01)
        out.append(w)
    assert torch.equal(out[0], out[1]) and not torch.equal(out[0], w0)


def _traces_run(rewards, dones, valids, baseline=0.0):
    """Adam-free: the directions EligibilityTraces writes over a few steps of N = 3 environments."""
    g = torch.Generator().manual_seed(2)
    w = nn.Parameter(torch.randn(2, 2, generator=g))
    traces = EligibilityTraces([w], num_envs=3, gamma=0.9, baseline=baseline)
    out = []
    for r, d, v in zip(rewards, dones, valids):
        out.append(traces.step(r, [torch.randn(3, 2, 2, generator=g)], done=d, valid=v)[0])
    return torch.stack(out)


@pytest.mark.parametrize("baseline", [0.0, "running"])
def test_eligibility_traces_take_a_vector_envs_numpy_rewards_and_masks(baseline):
    rewards = [np.array([0.0, -1.0, 0.1], dtype=np.float32), np.array([0.0, 0.0, 2.7], dtype=np.float32),
               np.array([-1.0, 0.3, 0.0], dtype=np.float32)]
    dones = [np.array([False, True, False]), np.array([False, False, True]), np.array([True, False, False])]
    valids = [np.ones(3, dtype=bool), ~dones[0], ~dones[1]]
    ours = _traces_run(rewards, dones, valids, baseline)
    theirs = _traces_run([torch.tensor(r) for r in rewards], [torch.tensor(d) for d in dones],
                         [torch.tensor(v) for v in valids], baseline)
    assert torch.equal(ours, theirs)
    # the masks count: without them the directions differ
    assert not torch.equal(ours, _traces_run(rewards, [None] * 3, [None] * 3, baseline))


def test_eligibility_traces_one_agent_numpy_scalar_and_reset_mask():
    g = torch.Generator().manual_seed(3)
    w0, grads = torch.randn(K, 2, generator=g), [torch.randn(K, 2, generator=g) for _ in VALUES]
    out = []
    for wrap in (np.float32, lambda v: float(np.float32(v))):
        w = nn.Parameter(w0.clone())
        traces = EligibilityTraces([w], gamma=0.9)
        dirs = []
        for v, grad in zip(VALUES, grads):
            w.grad = grad.clone()
            dirs.append(traces.step(wrap(v))[0])
        traces.reset(np.array([True, False, True]))
        dirs.append(traces.traces[0].clone())
        out.append(torch.stack(dirs))
    assert torch.equal(out[0], out[1])
    assert torch.equal(out[0][-1][[0, 2]], torch.zeros(2, 2)) and out[0][-1][1].abs().sum() > 0


def test_sga_reset_traces_takes_a_numpy_mask():
    w = nn.Parameter(torch.zeros(K, 2))
    opt = SGAOptimizer([w])
    w.grad = torch.ones(K, 2)
    opt.step(reward=np.float32(1.0))
    opt.reset_traces(np.array([False, True, False]))
    assert opt.state[w]["trace"][:, 0].tolist() == [1.0, 0.0, 1.0]


def test_non_finite_numpy_rewards_are_refused_at_once_before_anything_changes():
    w = nn.Parameter(torch.zeros(K, 2))
    opt = SGAOptimizer([w])
    w.grad = torch.ones(K, 2)
    for bad in (np.float32("nan"), np.array([1.0, np.inf, 0.0]), np.array(-np.inf)):
        with pytest.raises(NonFiniteRewardError, match=r"^Invalid reward value: .* is not finite"):
            opt.step(reward=bad)  # at this call, not at a later check (as a tensor reward's would be)
    assert torch.equal(w.detach(), torch.zeros(K, 2)) and "trace" not in opt.state[w]
    opt.step(reward=np.array([1.0, 1.0, 1.0]))  # nothing deferred was left behind
    opt.check_nonfinite()
    assert bool((w > 0).all())


def test_wrong_numpy_rewards_and_masks_name_the_argument_the_shape_and_the_expected_one():
    w = nn.Parameter(torch.zeros(K, 2))
    opt = SGAOptimizer([w])
    w.grad = torch.ones(K, 2)
    cases = [
        (np.zeros(4), r"^Invalid reward shape \(4,\): a \[K\] reward needs K agents .* has shape \(3, 2\)"),
        (np.zeros((3, 1)), r"^Invalid reward shape \(3, 1\) \(a NumPy float64 array\): expected a number"),
    ]
    for reward, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            opt.step(reward=reward)
    with pytest.raises(TypeError, match=r"^Invalid reward dtype torch.bool \(a NumPy bool array\)"):
        opt.step(reward=np.array([True, False, True]))
    with pytest.raises(TypeError, match=r"^Invalid reward dtype torch.complex128"):
        opt.step(reward=np.complex128(1 + 2j))
    traces = EligibilityTraces([w], num_envs=2)
    elig = [torch.ones(2, K, 2)]
    with pytest.raises(ValueError, match=r"^Invalid reward: with num_envs=2 expected a \[2\] tensor, got \(3,\) "
                                         r"\(a NumPy float32 array\): one reward per environment"):
        traces.step(np.zeros(3, dtype=np.float32), elig)
    with pytest.raises(ValueError, match=r"^Invalid done: expected a \[2\] bool tensor, got a NumPy int64 array of "
                                         r"shape \(2,\)"):
        traces.step(np.zeros(2), elig, done=np.array([0, 1]))
    with pytest.raises(ValueError, match=r"^Invalid valid: expected a \[2\] bool tensor, got a NumPy bool array of "
                                         r"shape \(3,\)"):
        traces.step(np.zeros(2), elig, valid=np.ones(3, dtype=bool))
    with pytest.raises(ValueError, match=r"^Invalid mask: a NumPy float64 array \(expected bool\)"):
        traces.reset(np.zeros(2))
    assert torch.equal(traces.traces[0], torch.zeros(2, K, 2))  # every refused call changed nothing
