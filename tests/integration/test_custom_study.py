"""A study is one module plus one registration: a study defined here, registered through the public
API only, runs as ``train.py --experiment <it>`` with its own option and the shared job cache; a
user's module named as ``--experiment module:name`` is imported by the command line. No other file
knows these studies."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import pytest

import torchsga.studies as studies
from torchsga.cli import main
from torchsga.experiment import Config, run
from torchsga.studies.cache import JobCache, job_key

SETTINGS = ["--steps", "200", "--trials", "2", "--curve-bin", "100", "--summary-window", "100", "--no-progress"]


def _spread_options(group) -> None:
    group.add_argument("--repeats", type=int, default=3, help="seeds to run, from --seed on (default: 3)")


def _spread(call: studies.StudyCall) -> int:
    """Runs train.py's settings on ``--repeats`` seeds, each once (the job cache), and lists each seed's final level."""
    if call.args.repeats < 1:
        raise ValueError(f"Invalid repeats value: {call.args.repeats!r} (expected an int >= 1)")
    cache = JobCache(call.out / "cache")
    lines = ["# final level per seed", ""]
    with cache.locked():
        for seed in range(call.config.run.seed, call.config.run.seed + call.args.repeats):
            config = call.config.replace(seed=seed)
            path = cache.path("seeds", f"seed{seed}", key=job_key(config.to_dict()))
            record = cache.read(path, {"seed": seed})
            if record is None:
                record = {"seed": seed, "final": float(run(config, log=False).final_per_trial.mean())}
                cache.write(path, record)
            lines.append(f"- seed {seed}: {record['final']!r}")
    (call.out / "REPORT.md").write_text("\n".join(lines) + "\n")
    call.log(f"report: {call.out / 'REPORT.md'}")
    return 0


@pytest.fixture
def spread(monkeypatch):
    """The study registered for one test (the registry as it was afterwards)."""
    from torchsga.studies import registry

    monkeypatch.setattr(registry, "_REGISTRY", dict(registry.registered_studies()))
    return studies.register_study("seed-spread", _spread, add_arguments=_spread_options,
                                  help="one setting on several seeds")


def test_a_registered_study_runs_through_the_command_line_with_its_own_option(spread, tmp_path, capsys):
    out = tmp_path / "spread"
    assert main(["--experiment", "seed-spread", "--repeats", "2", "--seed", "5", "--out", str(out), *SETTINGS]) == 0
    assert f"report: {out / 'REPORT.md'}" in capsys.readouterr().out
    text = (out / "REPORT.md").read_text()
    finals = dict(re.findall(r"- seed (\d+): (\S+)", text))
    assert sorted(finals) == ["5", "6"]
    # each line is that seed's own run of train.py's settings, not a number made up by the study
    for seed, value in finals.items():
        config = Config.from_flat(seed=int(seed), steps=200, trials=2, curve_bin=100, summary_window=100,
                                  progress=False)
        assert float(value) == float(run(config, log=False).final_per_trial.mean())
    assert finals["5"] != finals["6"]


def test_a_rerun_takes_every_job_from_the_shared_cache(spread, tmp_path, monkeypatch):
    out = tmp_path / "spread"
    args = ["--experiment", "seed-spread", "--repeats", "2", "--out", str(out), *SETTINGS]
    assert main(args) == 0
    first = (out / "REPORT.md").read_text()
    assert len(list((out / "cache").rglob("*.json"))) == 2

    real_run = run

    def no_run(*a, **k):
        raise AssertionError("a cached job ran again")

    monkeypatch.setattr(f"{__name__}.run", no_run)
    assert main(args) == 0
    assert (out / "REPORT.md").read_text() == first
    # another setting is another job: its key differs, so it runs
    monkeypatch.setattr(f"{__name__}.run", real_run)
    assert main([*args[:-len(SETTINGS)], *SETTINGS[:-1], "--lr", "0.2", "--no-progress"]) == 0
    assert len(list((out / "cache").rglob("*.json"))) == 4


def test_the_study_is_a_choice_of_the_help_and_its_option_belongs_to_it(spread, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "10000")  # one line per entry: argparse also wraps at the hyphen of 'seed-spread'
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps the lines
    assert "'seed-spread' one setting on several seeds" in text and "--experiment seed-spread:" in text
    assert "--repeats REPEATS" in text
    with pytest.raises(SystemExit) as e:
        main(["--repeats", "4", *SETTINGS])
    assert e.value.code == 2
    assert "--repeats applies only to --experiment seed-spread" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--experiment", "seed-spread", "--repeats", "0"])
    assert e.value.code == 2 and "Invalid repeats value: 0 (expected an int >= 1)" in capsys.readouterr().err


def test_an_unknown_study_is_refused_with_the_registered_names(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--experiment", "nonesuch"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Invalid experiment value: 'nonesuch' (expected one of export, paper, peers, tune, watch" in err


def test_a_users_module_named_on_the_command_line_registers_its_study(tmp_path, monkeypatch, capsys):
    from torchsga.studies import registry

    monkeypatch.setattr(registry, "_REGISTRY", dict(registry.registered_studies()))
    (tmp_path / "my_lab_studies.py").write_text(textwrap.dedent('''
        from pathlib import Path
        import torchsga.studies

        def options(group):
            group.add_argument("--greeting", default="hello")

        def echo(call):
            (call.out / "echo.txt").parent.mkdir(parents=True, exist_ok=True)
            (call.out / "echo.txt").write_text(f"{call.args.greeting} {call.config.run.steps}")
            return 0

        torchsga.studies.register_study("echo", echo, add_arguments=options, help="writes its option")
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(__import__("sys").modules, "my_lab_studies", raising=False)
    out = tmp_path / "out"
    assert main(["--experiment", "my_lab_studies:echo", "--greeting", "hi", "--steps", "7", "--out", str(out)]) == 0
    assert (out / "echo.txt").read_text() == "hi 7"
    with pytest.raises(SystemExit) as e:
        main(["--experiment", "no_such_module_here:echo"])
    assert e.value.code == 2 and "module 'no_such_module_here' could not be imported" in capsys.readouterr().err


def test_a_study_module_that_fails_to_import_is_named_with_its_error(tmp_path, monkeypatch, capsys):
    """The same message as ``--env module:id`` gives: the module's own exception, not a traceback."""
    (tmp_path / "broken_lab_studies.py").write_text("raise RuntimeError('no licence server')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(__import__("sys").modules, "broken_lab_studies", raising=False)
    with pytest.raises(SystemExit) as e:
        main(["--experiment", "broken_lab_studies:x"])
    assert e.value.code == 2
    assert ("Invalid experiment value: 'broken_lab_studies:x' (importing module 'broken_lab_studies' raised "
            "RuntimeError: no licence server)") in capsys.readouterr().err


def test_the_command_line_names_no_study():
    source = (Path(__file__).resolve().parents[2] / "torchsga" / "cli.py").read_text()
    for word in ("studies.paper", "studies.peers", "run_paper", "run_peers", "--peer-", "peer_"):
        assert word not in source, word
