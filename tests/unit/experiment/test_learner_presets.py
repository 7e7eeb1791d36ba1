"""Per-learner presets: ``train.py --env ENV --learner L`` takes ``LEARNER_PRESETS[(ENV, mode, L)]``
where there is one, whole, and every other learner keeps the env's ``PRESETS`` entry (SGA's); the
values reach the learner that is built, ``--help`` shows them, and an error caused by one names it."""

import re

import pytest

from torchsga.cli import main, parse_config
from torchsga.experiment import Config, ConfigError
from torchsga.experiment import config as config_module
from torchsga.experiment.config import LEARNER_PRESETS, PRESETS, blame_preset, preset_for, settings_table

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

KEY = ("CartPole-v1", "shared", "stream_ac")


def _value(config, name):
    return config.flat()[name]


def test_every_learner_preset_names_settings_of_its_own_learner_that_all_apply():
    table = settings_table()
    for (env, mode, learner), preset in LEARNER_PRESETS.items():
        assert set(preset) <= set(table), set(preset) - set(table)
        assert all(table[k].learner in (None, learner) for k in preset), preset  # no other learner's setting
        config = Config.for_env(env, mode=mode, learner=learner)
        assert {k: _value(config, k) for k in preset} == preset  # every value is taken: none is dropped


def test_a_fake_learner_preset_replaces_the_envs_for_that_learner_and_leaves_sga_alone(monkeypatch):
    fake = {"shared.num_envs": 3, "stream_ac.lambda_": 0.5, "run.steps": 1_234}
    monkeypatch.setitem(config_module.LEARNER_PRESETS, KEY, fake)
    ac = Config.for_env("CartPole-v1", learner="stream_ac")
    assert ac.shared.num_envs == 3 and ac.stream_ac.lambda_ == 0.5 and ac.run.steps == 1_234
    # whole, not merged: what the fake entry leaves out is at the built-in default, not the SGA preset's value
    assert ac.env.kwargs == "" and ac.log.target_return == 0.0
    sga = Config.for_env("CartPole-v1")
    for name, value in PRESETS[("CartPole-v1", "shared")].items():
        assert _value(sga, name) == value, name
    assert sga.run.learner == "sga" and sga.stream_ac.lambda_ == config_module.sections()["stream_ac"]().lambda_
    # a learner without an entry of its own keeps the env's preset (the values that apply to it)
    assert Config.for_env("CartPole-v1", mode="trials", learner="q").run.trials == PRESETS[("CartPole-v1", "trials")][
        "run.trials"]
    assert preset_for("CartPole-v1", "shared", "stream_ac") == fake and preset_for("CartPole-v1", "shared") == PRESETS[
        ("CartPole-v1", "shared")]
    preset_for("CartPole-v1", "shared", "stream_ac")["shared.num_envs"] = 99  # a copy
    assert fake["shared.num_envs"] == 3


def test_the_command_line_takes_the_learner_preset_and_a_flag_overrides_it(monkeypatch):
    monkeypatch.setitem(config_module.LEARNER_PRESETS, KEY, {"shared.num_envs": 3, "stream_ac.lambda_": 0.5})
    config, ns = parse_config(["--env", "CartPole-v1", "--learner", "stream_ac", "--stream-ac.lambda-", "0.7"])
    assert config.shared.num_envs == 3 and config.stream_ac.lambda_ == 0.7
    assert ns.preset == {"shared.num_envs": 3}
    config, _ = parse_config(["--env", "CartPole-v1"])
    assert config.shared.num_envs == PRESETS[("CartPole-v1", "shared")]["shared.num_envs"]


@pytest.mark.parametrize("own", [{}, {"stream_ac.lambda_": 0.6, "stream_ac.hidden_sizes": "8", "shared.num_envs": 3,
                                      "stream_ac.kappa_actor": 1.5, "stream_ac.entropy_coef": 0.05}])
def test_the_learner_preset_reaches_the_learner_that_is_built(monkeypatch, own):
    """The shipped preset and one with the learner's own values: the learner built from
    ``Config.for_env`` has each of them (its optimizers' groups, its networks, its env count)."""
    pytest.importorskip("gymnasium")
    from torchsga.experiment import Runner

    if own:
        monkeypatch.setitem(config_module.LEARNER_PRESETS, KEY, {**LEARNER_PRESETS[KEY], **own})
    preset = config_module.LEARNER_PRESETS[KEY]
    config = Config.for_env("CartPole-v1", learner="stream_ac", steps=64, progress=False, hist_interval=0)
    for name, value in preset.items():
        assert _value(config, name) == (64 if name == "run.steps" else value), name
    learner = Runner(config).learner
    s = config.stream_ac
    n = preset["shared.num_envs"]
    assert learner.num_envs == n
    scale = n if s.combine == "sum" else 1  # the optimizers take the sum of N updates as N times lr
    for opt, lr, kappa in ((learner.actor_opt, s.actor_lr, s.kappa_actor),
                           (learner.critic_opt, s.critic_lr, s.kappa_critic)):
        group = opt.param_groups[0]
        assert group["lr"] == pytest.approx(lr * scale) and group["lambda_"] == s.lambda_
        assert group["gamma"] == s.gamma and group["kappa"] == pytest.approx(kappa / scale)
    hidden = [layer.out_features for layer in learner.actor.mlp.layers[:-1]]
    assert ",".join(map(str, hidden)) == s.hidden_sizes.replace(" ", "")
    assert learner.entropy_coef == s.entropy_coef
    if own:  # and they are not the built-in defaults (which a learner ignoring its preset would have)
        defaults = config_module.sections()["stream_ac"]()
        assert all(getattr(defaults, k.partition(".")[2]) != v for k, v in own.items() if k.startswith("stream_ac."))
        assert (learner.actor_opt.param_groups[0]["lambda_"], hidden, learner.entropy_coef) == (0.6, [8], 0.05)


def test_help_shows_the_learner_preset_and_an_error_caused_by_it_names_it(monkeypatch, capsys):
    preset = {**LEARNER_PRESETS[KEY], "stream_ac.lambda_": 0.6}
    monkeypatch.setitem(config_module.LEARNER_PRESETS, KEY, preset)
    with pytest.raises(SystemExit) as info:
        main(["--help", "--env", "CartPole-v1", "--learner", "stream_ac"])
    assert info.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert f"the env's preset sets --shared.num-envs {preset['shared.num_envs']!r}" in out
    assert "learner stream_ac" in out and "--stream-ac.lambda- LAMBDA_" in out
    for name, value in preset.items():
        if name.startswith("stream_ac."):
            flag = "--" + name.replace("_", "-")
            shown = rf"{re.escape(flag)} \S+ (?:(?!--stream-ac\.).)*?this run: {re.escape(repr(value))} from the env's preset"
            assert re.search(shown, out), name
    settings = {"env.id": "CartPole-v1", "run.learner": "stream_ac"}
    note = str(blame_preset(ConfigError("Invalid num_envs value: 5 (no)"), {"shared.num_envs": 5}, settings))
    assert "the CartPole-v1 preset's value for learner stream_ac in shared mode" in note, note
    assert "train.py --help --env CartPole-v1 --learner stream_ac" in note
    sga = str(blame_preset(ConfigError("Invalid num_envs value: 5 (no)"), {"shared.num_envs": 5},
                           {"env.id": "CartPole-v1"}))
    assert "the CartPole-v1 preset's value in shared mode" in sga and "--learner" not in sga
