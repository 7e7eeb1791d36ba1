"""TDLambda and td_lambda: hand-derived float64 updates, an oracle, the bound, per-env and [K] traces,
state, validation."""

import copy
import io

import pytest
import torch

from torchsga.optim import TDLambda, td_lambda

F64 = torch.float64


def t(*values):
    return torch.tensor(values, dtype=F64)


def param(*values):
    return torch.nn.Parameter(t(*values))


def test_two_hand_computed_steps():
    w = param(1.0, -2.0)
    opt = TDLambda([w], lr=0.5, gamma=0.9, lambda_=0.5)
    w.grad = t(0.3, -0.1)
    opt.step(delta=2.0)
    # z = g = [0.3, -0.1]; w += 0.5 * 2 * z
    assert torch.allclose(opt.state[w]["trace"], t(0.3, -0.1), atol=1e-15, rtol=0)
    assert torch.allclose(w, t(1.3, -2.1), atol=1e-15, rtol=0)
    w.grad = t(-0.5, 0.5)
    opt.step(delta=-1.0)
    # z = 0.45 z + g = [-0.365, 0.455]; w += 0.5 * (-1) * z
    assert torch.allclose(opt.state[w]["trace"], t(-0.365, 0.455), atol=1e-15, rtol=0)
    assert torch.allclose(w, t(1.4825, -2.3275), atol=1e-15, rtol=0)


def test_traces_decay_by_gamma_lambda_and_a_missing_grad_still_steps():
    w = param(0.0, 0.0)
    opt = TDLambda([w], lr=1.0, gamma=0.8, lambda_=0.5)
    w.grad = t(1.0, -2.0)
    opt.step(delta=0.0)  # delta 0: the trace fills, the weights stay
    assert torch.equal(w.detach(), t(0.0, 0.0))
    w.grad = None
    expected = t(0.0, 0.0)
    for k in range(1, 4):
        opt.step(delta=1.0)
        z = 0.4 ** k * t(1.0, -2.0)
        expected = expected + z
        assert torch.allclose(opt.state[w]["trace"], z, atol=1e-15, rtol=0)
        assert torch.allclose(w, expected, atol=1e-15, rtol=0)


def test_constant_delta_minus_one_is_sgd_with_momentum_gamma_lambda():
    """An independent oracle: z <- gl z + g, w += lr * (-1) * z is torch's SGD with momentum gl."""
    g = torch.Generator().manual_seed(0)
    a = torch.nn.Parameter(torch.randn(3, 2, generator=g, dtype=F64))
    b = torch.nn.Parameter(a.detach().clone())
    td = TDLambda([a], lr=0.1, gamma=0.9, lambda_=0.7)
    sgd = torch.optim.SGD([b], lr=0.1, momentum=0.9 * 0.7)
    for _ in range(20):
        grad = torch.randn(3, 2, generator=g, dtype=F64)
        a.grad, b.grad = grad.clone(), grad.clone()
        td.step(delta=-1.0)
        sgd.step()
    assert torch.allclose(a, b, atol=1e-13, rtol=0)
    assert not torch.allclose(a, torch.zeros_like(a))


def test_reset_true_zeroes_the_traces_after_crediting_the_last_step():
    w = param(0.0)
    opt = TDLambda([w], lr=1.0, gamma=1.0, lambda_=1.0)
    w.grad = t(2.0)
    opt.step(delta=1.0)
    w.grad = t(3.0)
    opt.step(delta=1.0, reset=True)  # z = 2 + 3 = 5 is credited, then cleared
    assert torch.allclose(w, t(2.0 + 5.0), atol=0, rtol=0)
    assert torch.equal(opt.state[w]["trace"], t(0.0))
    w.grad = t(1.0)
    opt.step(delta=1.0)  # a fresh episode: z = 1
    assert torch.allclose(w, t(8.0), atol=0, rtol=0)
    opt.reset_traces()
    assert torch.equal(opt.state[w]["trace"], t(0.0))


def _reference(groups, per_env_grads, deltas, *, num_envs=None, adaptive=False, beta2=0.999, eps=1e-8,
               resets=None):
    """The class docstring's equations on plain tensors: ``groups`` is a list of dicts with lr,
    gamma, lambda_, kappa and the initial weights ``w`` (a list); returns the weights."""
    ws = [[w.clone() for w in grp["w"]] for grp in groups]
    lead = () if num_envs is None else (num_envs,)
    zs = [[torch.zeros(*lead, *w.shape, dtype=F64) for w in grp["w"]] for grp in groups]
    vs = [[torch.zeros_like(w) for w in grp["w"]] for grp in groups]
    for step, (grads, delta) in enumerate(zip(per_env_grads, deltas), start=1):
        d = torch.as_tensor(delta, dtype=F64)
        us, total = [], 0.0
        for gi, grp in enumerate(groups):
            u_group = []
            for i in range(len(ws[gi])):
                zs[gi][i] = grp["gamma"] * grp["lambda_"] * zs[gi][i] + grads[gi][i]
                z = zs[gi][i]
                u = z
                if adaptive:
                    dz = (d.view(-1, *([1] * (z.ndim - 1))) if num_envs else d) * z
                    sq = (dz * dz).mean(0) if num_envs else dz * dz
                    vs[gi][i] = beta2 * vs[gi][i] + (1 - beta2) * sq
                    u = z / ((vs[gi][i] / (1 - beta2 ** step)).sqrt() + eps)
                u_group.append(u)
            if grp["kappa"] is not None:
                norms = sum(u.abs().reshape(num_envs, -1).sum(1) if num_envs else u.abs().sum() for u in u_group)
                total = total + grp["kappa"] * grp["lr"] * norms
            us.append(u_group)
        scale = 1.0 / torch.clamp(d.abs().clamp_min(1.0) * total, min=1.0) if torch.is_tensor(total) else None
        for gi, grp in enumerate(groups):
            s = scale if grp["kappa"] is not None else torch.ones(())
            for i, u in enumerate(us[gi]):
                if num_envs:
                    f = (s * d).view(-1, *([1] * (u.ndim - 1)))
                    ws[gi][i] = ws[gi][i] + grp["lr"] * (f * u).mean(0)
                else:
                    ws[gi][i] = ws[gi][i] + grp["lr"] * s * d * u
        if resets is not None and resets[step - 1] is not None:
            for gi in range(len(groups)):
                for i in range(len(zs[gi])):
                    m = resets[step - 1]
                    zs[gi][i][m] = 0.0
    return ws


def _draws(g, shapes, steps, num_envs=None, delta_scale=3.0):
    lead = () if num_envs is None else (num_envs,)
    grads = [[[torch.randn(*lead, *s, generator=g, dtype=F64) for s in group] for group in shapes] for _ in range(steps)]
    deltas = [delta_scale * torch.randn(lead, generator=g, dtype=F64) for _ in range(steps)]
    return grads, deltas


@pytest.mark.parametrize("adaptive", [False, True], ids=["obgd", "adaptive"])
def test_two_groups_with_a_bound_match_the_equations(adaptive):
    g = torch.Generator().manual_seed(1)
    shapes = [[(3, 2), (2,)], [(4,)]]
    settings = [dict(lr=0.7, gamma=0.9, lambda_=0.8, kappa=2.0), dict(lr=0.2, gamma=0.5, lambda_=0.6, kappa=1.5)]
    groups = [dict(s, w=[torch.randn(*shape, generator=g, dtype=F64) for shape in sh]) for s, sh in zip(settings, shapes)]
    grads, deltas = _draws(g, shapes, 6)
    params = [[torch.nn.Parameter(w.clone()) for w in grp["w"]] for grp in groups]
    opt = TDLambda([dict(params=ps, **s) for ps, s in zip(params, settings)], adaptive=adaptive, beta2=0.9)
    for step_grads, delta in zip(grads, deltas):
        for ps, gs in zip(params, step_grads):
            for p, grad in zip(ps, gs):
                p.grad = grad
        opt.step(delta=float(delta))
    expected = _reference(groups, grads, [float(d) for d in deltas], adaptive=adaptive, beta2=0.9)
    for ps, es in zip(params, expected):
        for p, e in zip(ps, es):
            assert torch.allclose(p, e, atol=1e-12, rtol=0)


def test_the_bound_binds_by_hand():
    w = param(0.0, 0.0)
    w.grad = t(0.5, -0.25)
    scale = td_lambda([w], [w.grad], [torch.zeros(2, dtype=F64)], delta=3.0, lr=1.0, gamma=0.9, lambda_=0.8, kappa=2.0)
    # ||z||_1 = 0.75, delta_bar = 3, M = 2 * 3 * 0.75 * 1 = 4.5 > 1: the step is lr / 4.5
    assert torch.allclose(scale, t(1 / 4.5)[0], atol=1e-15, rtol=0)
    assert torch.allclose(w, t(1 / 3, -1 / 6), atol=1e-15, rtol=0)


def test_the_bound_does_not_bind_by_hand():
    w = param(0.0, 0.0)
    opt = TDLambda([w], lr=0.1, gamma=0.9, lambda_=0.8, kappa=2.0)
    w.grad = t(0.5, -0.25)
    opt.step(delta=0.5)
    # delta_bar = max(0.5, 1) = 1, M = 2 * 1 * 0.75 * 0.1 = 0.15 <= 1: the plain step lr * delta * z
    assert torch.allclose(w, t(0.025, -0.0125), atol=1e-15, rtol=0)


def test_the_bound_per_environment_in_float32_by_hand():
    x = torch.nn.Parameter(torch.zeros(4, 5))
    opt = TDLambda([x], lr=1.0, kappa=2.0, num_envs=3)
    delta = torch.tensor([1.0, -0.5, 0.0])
    opt.step(delta=delta, grads=[torch.ones(3, 4, 5)])
    # env n: ||z_n||_1 = 20, delta_bar = 1, M = 2 * 20 = 40: s_n = 1/40; w += mean_n(s_n delta_n) * 1
    assert x.dtype == torch.float32 and opt.state[x]["trace"].shape == (3, 4, 5)
    assert torch.allclose(x, torch.full((4, 5), (1.0 - 0.5) / 40 / 3), atol=1e-8, rtol=0)


def test_grads_given_as_a_list_replace_p_grad():
    w = param(0.0, 0.0)
    w.grad = t(100.0, 100.0)  # not read
    TDLambda([w], lr=0.5).step(delta=2.0, grads=[t(1.0, -1.0)])
    assert torch.allclose(w, t(1.0, -1.0), atol=1e-15, rtol=0)


def test_the_bound_keeps_a_huge_step_from_overshooting_the_target():
    """A linear value v = w.x fitted to a fixed target with lambda = 0: after a bounded step the TD
    error keeps its sign and shrinks; without the bound, lr = 100 overshoots by far."""
    x = t(0.6, -0.3, 0.9)
    for kappa, overshoots in ((None, True), (1.0, False)):
        w = torch.nn.Parameter(torch.zeros(3, dtype=F64))
        opt = TDLambda([w], lr=100.0, gamma=0.9, lambda_=0.0, kappa=kappa)
        for _ in range(5):
            delta = 2.0 - float(w.detach() @ x)
            w.grad = x.clone()
            opt.step(delta=delta)
            after = 2.0 - float(w.detach() @ x)
            assert (abs(after) > abs(delta)) == overshoots
            if not overshoots:
                assert after * delta >= 0
        if overshoots:
            continue
        assert abs(2.0 - float(w.detach() @ x)) < 2.0


def test_adaptive_by_hand():
    w = param(0.0, 0.0)
    opt = TDLambda([w], lr=1.0, gamma=0.5, lambda_=1.0, adaptive=True, beta2=0.5, eps=1e-8)
    w.grad = t(0.5, -0.25)
    opt.step(delta=2.0)
    # v = 0.5 (delta z)^2 = [0.5, 0.125]; v / (1 - 0.5) = [1, 0.25]; u = z / (sqrt + eps)
    assert torch.allclose(opt.state[w]["second_moment"], t(0.5, 0.125), atol=1e-15, rtol=0)
    assert opt.state[w]["step"] == 1
    assert torch.allclose(w, 2.0 * t(0.5 / (1 + 1e-8), -0.25 / (0.5 + 1e-8)), atol=1e-15, rtol=0)
    before = w.detach().clone()
    w.grad = t(0.0, 1.0)
    opt.step(delta=-1.0)
    # z = 0.5 z + g = [0.25, 0.875]; v = 0.5 v + 0.5 z^2; bias correction 1 - 0.5^2
    z = t(0.25, 0.875)
    v = 0.5 * t(0.5, 0.125) + 0.5 * z * z
    assert torch.allclose(opt.state[w]["second_moment"], v, atol=1e-15, rtol=0)
    assert torch.allclose(w, before - z / ((v / 0.75).sqrt() + 1e-8), atol=1e-14, rtol=0)


@pytest.mark.parametrize("adaptive", [False, True], ids=["obgd", "adaptive"])
def test_per_environment_traces_match_the_equations_and_resets_clear_one_env(adaptive):
    g = torch.Generator().manual_seed(2)
    N, shapes = 4, [[(2, 3), (3,)]]
    settings = dict(lr=0.3, gamma=0.95, lambda_=0.9, kappa=2.0)
    groups = [dict(settings, w=[torch.randn(*s, generator=g, dtype=F64) for s in shapes[0]])]
    grads, deltas = _draws(g, shapes, 5, num_envs=N)
    resets = [None, torch.tensor([False, True, False, False]), None, torch.tensor([True, False, False, True]), None]
    params = [torch.nn.Parameter(w.clone()) for w in groups[0]["w"]]
    opt = TDLambda(params, **settings, adaptive=adaptive, beta2=0.8, num_envs=N)
    for step_grads, delta, reset in zip(grads, deltas, resets):
        opt.step(delta=delta, grads=step_grads[0], reset=False if reset is None else reset)
        if reset is not None:
            for p in params:
                assert not opt.state[p]["trace"][reset].any()
                assert opt.state[p]["trace"][~reset].abs().sum() > 0
    expected = _reference(groups, grads, deltas, num_envs=N, adaptive=adaptive, beta2=0.8, resets=resets)[0]
    for p, e in zip(params, expected):
        assert torch.allclose(p, e, atol=1e-12, rtol=0)


def test_an_invalid_environment_step_adds_no_gradient_and_no_td_error_by_hand():
    w = torch.nn.Parameter(torch.zeros(2, dtype=F64))
    opt = TDLambda([w], lr=0.5, gamma=1.0, lambda_=0.5, adaptive=True, beta2=0.5, num_envs=2)
    opt.step(delta=t(1.0, 1.0), grads=[t(0.0, 0.0, 0.0, 0.0).view(2, 2)])  # empty traces, v stays 0
    opt.state[w]["trace"].copy_(t(1.0, 2.0, 3.0, 4.0).view(2, 2))
    opt.step(delta=t(2.0, 7.0), grads=[t(1.0, 1.0, 5.0, 5.0).view(2, 2)], valid=torch.tensor([True, False]))
    # env 0: z = 0.5 [1, 2] + [1, 1] = [1.5, 2]; env 1: z = 0.5 [3, 4] (no gradient), delta 0
    assert torch.allclose(opt.state[w]["trace"], t(1.5, 2.0, 1.5, 2.0).view(2, 2), atol=1e-15, rtol=0)
    # v = 0.5 (delta_0 z_0)^2 over the one valid env = [4.5, 8]; v / (1 - 0.5^2) = [6, 32/3]
    v = t(4.5, 8.0)
    assert torch.allclose(opt.state[w]["second_moment"], v, atol=1e-15, rtol=0)
    u = t(1.5, 2.0) / ((v / 0.75).sqrt() + 1e-8)
    assert torch.allclose(w, 0.5 * (2.0 * u) / 2, atol=1e-15, rtol=0)  # the mean over N = 2 environments
    with pytest.raises(ValueError, match=r"Invalid valid value: a torch.bool tensor of shape \(3,\)"):
        opt.step(delta=t(1.0, 1.0), grads=[torch.zeros(2, 2, dtype=F64)], valid=torch.ones(3, dtype=torch.bool))


def test_one_environment_is_the_single_environment_update_and_grads_by_name():
    g = torch.Generator().manual_seed(3)
    lin = torch.nn.Linear(3, 1).double()
    twin = copy.deepcopy(lin)
    per_env = TDLambda(lin.named_parameters(), lr=0.5, gamma=0.9, lambda_=0.8, kappa=2.0, num_envs=1)
    single = TDLambda(twin.parameters(), lr=0.5, gamma=0.9, lambda_=0.8, kappa=2.0)
    for _ in range(5):
        grads = {"weight": torch.randn(1, 1, 3, generator=g, dtype=F64), "bias": torch.randn(1, 1, generator=g, dtype=F64)}
        delta = 4 * torch.randn(1, generator=g, dtype=F64)
        per_env.step(delta=delta, grads=grads)
        twin.weight.grad, twin.bias.grad = grads["weight"][0], grads["bias"][0]
        single.step(delta=float(delta))
    for a, b in zip(lin.parameters(), twin.parameters()):
        assert torch.allclose(a, b, atol=1e-14, rtol=0)


def test_k_agents_with_their_own_settings_are_k_single_runs():
    g = torch.Generator().manual_seed(4)
    K = 3
    lr, gamma, lambda_, kappa = t(0.5, 2.0, 0.1), t(0.9, 0.5, 1.0), t(0.8, 0.0, 0.5), t(2.0, 1.0, 3.0)
    w0 = torch.randn(K, 2, 3, generator=g, dtype=F64)
    stacked = torch.nn.Parameter(w0.clone())
    opt = TDLambda([stacked], lr=lr, gamma=gamma, lambda_=lambda_, kappa=kappa)
    singles = [torch.nn.Parameter(w0[k].clone()) for k in range(K)]
    opts = [TDLambda([singles[k]], lr=float(lr[k]), gamma=float(gamma[k]), lambda_=float(lambda_[k]),
                     kappa=float(kappa[k])) for k in range(K)]
    for step in range(6):
        grad = torch.randn(K, 2, 3, generator=g, dtype=F64)
        delta = 3 * torch.randn(K, generator=g, dtype=F64)
        reset = torch.tensor([False, step == 2, False])
        stacked.grad = grad
        opt.step(delta=delta, reset=reset)
        for k in range(K):
            singles[k].grad = grad[k].clone()
            opts[k].step(delta=float(delta[k]), reset=bool(reset[k]))
    for k in range(K):
        assert torch.allclose(stacked[k], singles[k], atol=1e-13, rtol=0)
        assert torch.allclose(opt.state[stacked]["trace"][k], opts[k].state[singles[k]]["trace"], atol=1e-13, rtol=0)


def test_functional_form_is_the_optimizer():
    g = torch.Generator().manual_seed(5)
    a = torch.nn.Parameter(torch.randn(4, generator=g, dtype=F64))
    b = torch.nn.Parameter(a.detach().clone())
    opt = TDLambda([a], lr=0.4, gamma=0.9, lambda_=0.7, kappa=2.0, adaptive=True, beta2=0.9)
    trace, moment = torch.zeros(4, dtype=F64), torch.zeros(4, dtype=F64)
    for step in range(1, 6):
        grad = torch.randn(4, generator=g, dtype=F64)
        delta = 3 * float(torch.randn((), generator=g, dtype=F64))
        a.grad = grad
        opt.step(delta=delta)
        td_lambda([b], [grad], [trace], delta=delta, lr=0.4, gamma=0.9, lambda_=0.7, kappa=2.0,
                  second_moments=[moment], step=step, beta2=0.9)
    assert torch.equal(a.detach(), b.detach())
    assert torch.equal(opt.state[a]["trace"], trace)


def test_state_dict_round_trip_with_a_scheduler_keeps_lockstep():
    g = torch.Generator().manual_seed(6)
    w = torch.nn.Parameter(torch.randn(3, generator=g, dtype=F64))
    opt = TDLambda([w], lr=0.5, gamma=0.9, lambda_=0.8, kappa=2.0, adaptive=True)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=2, gamma=0.5)
    draws = [(torch.randn(3, generator=g, dtype=F64), 2 * float(torch.randn((), generator=g))) for _ in range(8)]
    for grad, delta in draws[:3]:
        w.grad = grad
        opt.step(delta=delta)
        sched.step()
    buf = io.BytesIO()
    torch.save({"opt": opt.state_dict(), "sched": sched.state_dict(), "w": w.detach().clone()}, buf)
    buf.seek(0)
    saved = torch.load(buf, weights_only=True)
    w2 = torch.nn.Parameter(saved["w"])
    opt2 = TDLambda([w2], lr=0.5, gamma=0.9, lambda_=0.8, kappa=2.0, adaptive=True)
    sched2 = torch.optim.lr_scheduler.StepLR(opt2, step_size=2, gamma=0.5)
    opt2.load_state_dict(saved["opt"])
    sched2.load_state_dict(saved["sched"])
    assert opt2.param_groups[0]["lr"] == opt.param_groups[0]["lr"] == 0.25
    for grad, delta in draws[3:]:
        for p, o, s in ((w, opt, sched), (w2, opt2, sched2)):
            p.grad = grad.clone()
            o.step(delta=delta)
            s.step()
        assert torch.equal(w.detach(), w2.detach())
    assert opt2.state[w2]["step"] == 8


def test_deepcopy_keeps_per_environment_traces():
    w = torch.nn.Parameter(torch.zeros(2, dtype=F64))
    opt = TDLambda([w], num_envs=3)
    opt.step(delta=torch.ones(3, dtype=F64), grads=[torch.ones(3, 2, dtype=F64)])
    clone = copy.deepcopy(opt)
    assert clone.num_envs == 3
    assert clone.state[clone.param_groups[0]["params"][0]]["trace"].shape == (3, 2)


@pytest.mark.parametrize("kwargs, match", [
    (dict(lr=-0.1), r"Invalid lr value: -0\.1 \(expected a finite number >= 0\)"),
    (dict(gamma=1.5), r"Invalid gamma value: 1\.5 \(expected a number in \[0, 1\]\)"),
    (dict(lambda_=-0.2), r"Invalid lambda_ value: -0\.2"),
    (dict(kappa=0.0), r"Invalid kappa value: 0\.0 \(expected None or a finite number > 0\)"),
    (dict(beta2=1.0), r"Invalid beta2 value: 1\.0 \(expected a number in \[0, 1\)\)"),
    (dict(eps=0.0), r"Invalid eps value: 0\.0"),
    (dict(lr=torch.tensor([0.1, -0.1, 0.2], dtype=F64)), r"Invalid lr value: lr\[1\] = -0\.1"),
    (dict(lr=torch.tensor([0.1, 0.2], dtype=F64)), r"Invalid lr value: a \[2\] tensor .* first dimension is not 2"),
    (dict(num_envs=0), r"Invalid num_envs value: 0"),
    (dict(num_envs=2, lr=torch.ones(3, dtype=F64)), r"Invalid lr value: a \[K\] tensor with num_envs"),
])
def test_bad_settings_name_the_argument_value_and_expectation(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        TDLambda([torch.nn.Parameter(torch.zeros(3, 2, dtype=F64))], **kwargs)


def test_bad_steps_are_refused_before_anything_changes():
    w = param(1.0, 2.0)
    opt = TDLambda([w], lr=0.5)
    w.grad = t(1.0, 1.0)
    with pytest.raises(TypeError, match=r"opt\.step\(delta=0\.5\)"):
        opt.step(0.5)
    with pytest.raises(TypeError, match=r"needs the TD error"):
        opt.step()
    with pytest.raises(ValueError, match=r"Invalid delta value: nan is not finite"):
        opt.step(delta=float("nan"))
    with pytest.raises(ValueError, match=r"Invalid delta value: .* is not finite"):
        opt.step(delta=t(float("inf")))
    with pytest.raises(ValueError, match=r"Invalid delta shape \(2, 1\)"):
        opt.step(delta=torch.zeros(2, 1, dtype=F64))
    with pytest.raises(ValueError, match=r"Invalid delta shape \(3,\).*K=3 agents"):
        opt.step(delta=torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match=r"Invalid reset value: a torch.bool tensor of shape \(2,\)"):
        opt.step(delta=1.0, reset=torch.tensor([True, False]))
    with pytest.raises(ValueError, match=r"Invalid reset value: 1 \(expected True or False\)"):
        opt.step(delta=1.0, reset=1)
    assert opt.state[w] == {} and torch.equal(w.detach(), t(1.0, 2.0))
    opt.param_groups[0]["lr"] = -1.0  # a bad write into param_groups is found at the next step
    with pytest.raises(ValueError, match=r"Invalid lr value: -1\.0"):
        opt.step(delta=1.0)


def test_per_environment_inputs_are_checked():
    w = torch.nn.Parameter(torch.zeros(2, dtype=F64))
    opt = TDLambda([w], num_envs=3)
    with pytest.raises(ValueError, match=r"Invalid grads: with num_envs=3 pass the per-environment gradients"):
        opt.step(delta=torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match=r"Invalid grads for parameter 0: shape \(2,\), expected \(3, 2\)"):
        opt.step(delta=torch.zeros(3, dtype=F64), grads=[torch.zeros(2, dtype=F64)])
    with pytest.raises(ValueError, match=r"Invalid delta: with num_envs=3 expected a \[3\] tensor, got float"):
        opt.step(delta=1.0, grads=[torch.zeros(3, 2, dtype=F64)])
    with pytest.raises(ValueError, match=r"a dict by name needs the optimizer built on named parameters"):
        opt.step(delta=torch.zeros(3, dtype=F64), grads={"w": torch.zeros(3, 2, dtype=F64)})


def test_load_state_dict_refuses_foreign_or_misshapen_state():
    w = torch.nn.Parameter(torch.zeros(2, dtype=F64))
    sgd = torch.optim.SGD([w], lr=0.1, momentum=0.9)
    w.grad = torch.ones(2, dtype=F64)
    sgd.step()
    opt = TDLambda([w])
    with pytest.raises(ValueError, match=r"has no 'gamma' or 'lambda_'.*not the state of a TDLambda"):
        opt.load_state_dict(sgd.state_dict())
    per_env = TDLambda([w], num_envs=2)
    per_env.step(delta=torch.ones(2, dtype=F64), grads=[torch.ones(2, 2, dtype=F64)])
    with pytest.raises(ValueError, match=r"the trace of parameter 0 has shape \(2, 2\), expected a floating tensor "
                                         r"of shape \(2,\)"):
        opt.load_state_dict(per_env.state_dict())
    state = per_env.state_dict()
    state["state"][0]["momentum_buffer"] = torch.zeros(2)
    with pytest.raises(ValueError, match=r"holds momentum_buffer, not TDLambda's"):
        TDLambda([w], num_envs=2).load_state_dict(state)
