"""Policy files: every learner's run writes policy.pt, load_policy gives back the policy it acted
with, trial slicing, and the refusals of a tampered or crafted file."""

import pytest
import torch
from torch.distributions import Bernoulli, Independent

from torchsga import BernoulliPolicy, CategoricalPolicy, GaussianPolicy, load_policy, policy_info, save_policy
from torchsga.experiment import Config, run
from torchsga.learners.sga import hidden_sizes
from torchsga.policies import sample
from torchsga.policies.artifacts import PolicyFileError, select_agents

SMALL = dict(steps=200, log_interval=100, curve_bin=100, summary_window=100, hist_interval=0, progress=False)


def _run(tmp_path, name, env=None, **settings):
    settings = {**SMALL, **settings, "logdir": str(tmp_path), "run_name": name}
    cfg = Config.for_env(env, **settings) if env else Config.from_flat(**settings)
    result = run(cfg)
    return result, tmp_path / name


def _same_actions(a, b, obs, seed=5):
    """Equal distribution parameters, and equal actions on the same generator's draws."""
    da, db = a(obs), b(obs)
    for attr in ("logits", "loc", "scale"):
        base_a, base_b = getattr(da, "base_dist", da), getattr(db, "base_dist", db)
        if hasattr(base_a, attr) and attr in ("loc", "scale") or (attr == "logits" and hasattr(base_a, "logits")):
            assert torch.equal(getattr(base_a, attr), getattr(base_b, attr)), attr
    draws = [sample(d, torch.Generator().manual_seed(seed)) for d in (da, db)]
    assert torch.equal(*draws)
    return draws[0]


def _obs(result, K=None):
    """Observations of the run's env: K rows of random one-hot cells or random readings."""
    env = result.runner.env
    g = torch.Generator().manual_seed(0)
    n = K or 7
    dtype = next(iter(result.runner.learner.policy_module().state_dict().values())).dtype
    if getattr(env, "one_hot_obs", False):
        return torch.eye(env.obs_dim, dtype=dtype)[torch.randint(0, env.obs_dim, (n,), generator=g)]
    return torch.randn(n, env.obs_dim, generator=g, dtype=dtype)


@pytest.mark.parametrize("learner,kernel", [("sga", "auto"), ("sga", "general"), ("q", "auto"), ("jsj", "auto")])
def test_a_crawler_run_in_trials_mode_writes_the_policy_its_learner_acts_with(tmp_path, learner, kernel):
    K = 3  # the general path pads the batch to 32 rows: the file holds the 3 reported trials
    result, folder = _run(tmp_path, learner, trials=K, learner=learner, kernel=kernel)
    assert result.files["policy"] == folder / "policy.pt"
    learner_obj = result.runner.learner
    loaded = load_policy(folder)
    assert loaded.n_agents == K
    expected = select_agents(learner_obj.policy_module(), range(K)) if result.runner.padded else learner_obj.policy_module()
    obs = _obs(result, K)
    _same_actions(loaded, expected, obs)
    # the policy is the learner's: its action probabilities (over action indices) at these cells
    probs = learner_obj.action_probs(torch.cat([obs, obs[:1].expand(learner_obj.num_envs - K, -1)]))[:K]
    dist = loaded(obs)
    if isinstance(loaded, BernoulliPolicy):  # bits (y1, y2) -> index 2 y1 + y2
        p = dist.base_dist.probs
        got = torch.stack([(1 - p[:, 0]) * (1 - p[:, 1]), (1 - p[:, 0]) * p[:, 1], p[:, 0] * (1 - p[:, 1]),
                           p[:, 0] * p[:, 1]], -1)
    else:
        got = dist.probs
    assert torch.allclose(got, probs.to(got.dtype), atol=1e-6, rtol=1e-5)
    info = policy_info(folder / "checkpoint.pt")  # the policy file beside the checkpoint
    assert (info["learner"], info["mode"], info["env_id"], info["trials"], info["step"]) == (learner, "trials",
                                                                                            "crawler", K, 200)
    assert Config.from_flat(**info["config"]) == result.config


def test_trial_k_is_agent_k_of_the_k_agent_policy(tmp_path):
    result, folder = _run(tmp_path, "t", trials=4, kernel="general")
    whole, obs = load_policy(folder), _obs(result, 4)
    for k in range(4):
        one = load_policy(folder, trial=k)
        assert one.n_agents is None
        assert torch.equal(one(obs[k]).base_dist.logits, whole(obs).base_dist.logits[k])
    with pytest.raises(ValueError, match=r"Invalid trial value: 4 \(expected an int in \[0, 4\)"):
        load_policy(folder, trial=4)


@pytest.mark.parametrize("env,learner", [("CartPole-v1", "sga"), ("Pendulum-v1", "sga"), ("CartPole-v1", "q")])
def test_a_gymnasium_run_writes_its_policy(tmp_path, env, learner):
    pytest.importorskip("gymnasium")
    extra = dict(num_envs=2) if learner == "sga" else dict(trials=2, mode="trials", learner="q")
    result, folder = _run(tmp_path, "g", env=env, **{**extra, "steps": 64, "log_interval": 32,
                                                     "curve_bin": 32, "summary_window": 32})
    loaded, info = load_policy(folder), policy_info(folder)
    expected = result.runner.learner.policy_module()
    assert info["env_id"] == env and info["mode"] == result.config.mode
    assert type(loaded) is (GaussianPolicy if env == "Pendulum-v1" else CategoricalPolicy)
    if learner == "sga":
        assert loaded.n_agents is None and info["trials"] is None and info["num_envs"] == 2
        sizes = loaded.export_settings()["hidden_sizes"]  # typed: a tuple of ints, not the string '32'
        assert sizes == hidden_sizes(result.config) and sizes and all(type(h) is int for h in sizes)
    _same_actions(loaded, expected, _obs(result, 2))


# ---- the file as untrusted input -------------------------------------------------------------------------------

@pytest.fixture
def policy_file(tmp_path):
    p = CategoricalPolicy(3, 2, (4,), n_agents=2, generator=torch.Generator().manual_seed(0))
    return save_policy(p, tmp_path / "policy.pt", meta={"learner": "sga"}), p


def _tamper(path, fn):
    data = torch.load(path, weights_only=True)
    fn(data)
    torch.save(data, path)


def test_the_file_is_data_only_and_round_trips(policy_file):
    path, p = policy_file
    data = torch.load(path, weights_only=True)
    assert data["format"] == "torchsga-policy" and data["version"] == 1 and data["class"] == "CategoricalPolicy"
    assert data["settings"]["hidden_sizes"] == (4,) and data["settings"]["activation"] == "Tanh"
    q = load_policy(path)
    assert all(torch.equal(a, b) for a, b in zip(p.state_dict().values(), q.state_dict().values()))


@pytest.mark.parametrize("edit,pattern", [
    (lambda d: d.update({"class": "os.system"}), r"Invalid class value: 'os.system' \(expected a registered"),
    (lambda d: d["settings"].update(hidden_sizes="4"), r"Invalid settings.hidden_sizes value for CategoricalPolicy"),
    (lambda d: d["settings"].update(activation="Softmax"), r"Invalid settings.activation value .*'Softmax'"),
    (lambda d: d["settings"].update(in_features=2**40), r"Invalid settings.in_features value"),
    (lambda d: d["settings"].update(extra=1), r"unknown setting\(s\) 'extra'"),
    (lambda d: d["state_dict"].update({"net.0.weight": torch.zeros(2, 3, 5)}),
     r"Invalid state_dict.net.0.weight: a torch.float32 tensor of shape \(2, 3, 5\) \(expected torch.float32 of "
     r"shape \(2, 3, 4\)"),
    (lambda d: d["state_dict"]["net.2.bias"].fill_(float("nan")), r"state_dict.net.2.bias: it holds a non-finite"),
    (lambda d: d["state_dict"].pop("net.2.bias"), r"missing key\(s\) \['net.2.bias'\]"),
    (lambda d: d.update(version=2), r"has version 2; this torchsga reads version 1"),
    (lambda d: d.update(format="other"), r"not a torchsga policy file \(format 'other'"),
])
def test_a_tampered_file_is_refused_naming_the_field(policy_file, edit, pattern):
    path, _ = policy_file
    _tamper(path, edit)
    with pytest.raises(PolicyFileError, match=pattern):
        load_policy(path)


class _Evil:
    def __reduce__(self):
        return (print, ("pickled code ran",))


def test_a_pickled_object_is_refused_and_never_run(tmp_path, capsys):
    path = tmp_path / "policy.pt"
    torch.save({"format": "torchsga-policy", "evil": _Evil()}, path)
    with pytest.raises(PolicyFileError, match="is corrupt or not a policy file"):
        load_policy(path)
    assert "pickled code ran" not in capsys.readouterr().out


def test_missing_files_and_unsaveable_policies_say_what_is_wrong(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(PolicyFileError, match=r"No policy file in the run folder .*\(it has a checkpoint.pt"):
        load_policy(tmp_path / "run")
    with pytest.raises(PolicyFileError, match="No policy file beside the checkpoint"):
        load_policy(tmp_path / "run" / "checkpoint.pt")
    with pytest.raises(TypeError, match="a Linear is not a saveable policy"):
        save_policy(torch.nn.Linear(2, 2), tmp_path / "x.pt")
    with pytest.raises(TypeError, match="its activation .* cannot be saved"):
        save_policy(CategoricalPolicy(2, 2, (3,), activation=torch.nn.Softsign), tmp_path / "x.pt")
    with pytest.raises(ValueError, match="Invalid meta.f: a builtin_function_or_method"):
        save_policy(CategoricalPolicy(2, 2), tmp_path / "x.pt", meta={"f": print})
    assert not (tmp_path / "x.pt").exists()


def test_loading_leaves_the_global_rng_alone(policy_file):
    state = torch.get_rng_state()
    load_policy(policy_file[0])
    assert torch.equal(torch.get_rng_state(), state)


def test_a_jsj_weight_that_underflowed_to_zero_gives_finite_logits():
    from torchsga.learners.jsj import JSJLearner

    learner = JSJLearner(4, 2, num_actions=3, seed=0)
    learner.weights[1, 2] = torch.tensor([0.0, 0.5, 0.5])
    policy = learner.policy_module()
    assert bool(torch.isfinite(policy.net[0].weight).all())
    probs = policy(torch.eye(4)[torch.tensor([0, 2])]).probs
    assert torch.allclose(probs, learner.weights[torch.arange(2), torch.tensor([0, 2])], atol=1e-6, rtol=0)


# ---- the actor-critic learners --------------------------------------------------------------------------------

def test_an_ac_crawler_run_in_trials_mode_writes_its_actor(tmp_path):
    K = 3
    result, folder = _run(tmp_path, "ac", trials=K, learner="ac")
    learner = result.runner.learner
    loaded, info = load_policy(folder), policy_info(folder)
    assert type(loaded) is BernoulliPolicy and loaded.n_agents == K
    assert (info["learner"], info["mode"], info["trials"]) == ("ac", "trials", K)
    obs = _obs(result, K)
    # the learner's own actor on its (padded) batch of rows, cut to the K reported trials
    padded = torch.cat([obs, obs[:1].expand(learner.n_trials - K, -1)])
    logits = learner.policy(padded).base_dist.logits.detach()[:K]
    bits = _same_actions(loaded, lambda o: Independent(Bernoulli(logits=logits), 1), obs)
    assert bits.shape == (K, 2)
    copy = learner.policy_module()  # a copy: the learner's weights are not its
    assert all(a.data_ptr() != b.data_ptr() for a, b in zip(copy.parameters(), learner.policy.parameters()))
    assert all(p.grad is None for p in copy.parameters())
    assert torch.equal(load_policy(folder, trial=1)(obs[1]).base_dist.logits, loaded(obs).base_dist.logits[1])


@pytest.mark.parametrize("env", ["CartPole-v1", "Pendulum-v1"])
def test_a_stream_ac_run_writes_its_actor_with_the_frozen_observation_normalization(tmp_path, env):
    pytest.importorskip("gymnasium")
    from torchsga.policies.stream import StreamPolicy

    result, folder = _run(tmp_path, "s", env=env, learner="stream_ac", num_envs=2, steps=64, log_interval=32,
                          curve_bin=32, summary_window=32, **{"stream_ac.hidden_sizes": "8,6"})
    learner = result.runner.learner
    loaded, info = load_policy(folder), policy_info(folder)
    assert type(loaded) is StreamPolicy and info["learner"] == "stream_ac" and info["mode"] == "shared"
    assert loaded.export_settings()["hidden_sizes"] == (8, 6) and loaded.continuous == (env == "Pendulum-v1")
    # the statistics are the learner's, not the constructor's zeros and ones
    assert torch.equal(loaded.normalizer.mean, learner.obs_stats.mean) and torch.equal(loaded.normalizer.var, learner.obs_stats.var)
    assert not torch.equal(loaded.normalizer.mean, torch.zeros_like(loaded.normalizer.mean))
    obs = (_obs(result, 5) * 3 + 1).to(learner.dtype)  # raw observations, away from the statistics' mean
    expected = learner.actor(learner._normalized(obs))  # the distribution the learner samples from
    draws = _same_actions(loaded, lambda o: expected, obs)
    assert draws.shape == ((5, 1) if env == "Pendulum-v1" else (5,))

    def first(dist):  # the logits, or the Gaussian's mean
        return dist.logits if env == "CartPole-v1" else dist.base_dist.loc

    assert not torch.equal(first(learner.actor(obs)), first(loaded(obs)))  # the normalization is in the policy


def test_a_stream_policy_file_with_a_negative_variance_is_refused(tmp_path):
    from torchsga.policies.stream import StreamPolicy

    path = save_policy(StreamPolicy(3, (4,), num_actions=2), tmp_path / "policy.pt")
    _tamper(path, lambda d: d["state_dict"]["normalizer.var"].fill_(-1.0))
    with pytest.raises(PolicyFileError, match=r"Invalid state_dict for StreamPolicy: normalizer.var is negative"):
        load_policy(path)
    _tamper(path, lambda d: d["settings"].update(action_dim=2))
    with pytest.raises(PolicyFileError, match=r"Invalid settings value for StreamPolicy: Invalid num_actions/action_dim"):
        load_policy(path)
    _tamper(path, lambda d: d["settings"].update(num_actions=None, action_dim=0))
    with pytest.raises(PolicyFileError, match=r"Invalid settings.action_dim value for StreamPolicy: 0 \(expected None"):
        load_policy(path)
