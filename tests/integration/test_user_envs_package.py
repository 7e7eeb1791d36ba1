"""A user's project with its own ``envs`` package first on ``sys.path``: torchsga's imports never resolve
to it (the environments are ``torchsga.envs``), and the user's ``import envs`` still gets theirs.

The checks run in fresh interpreters whose working folder is that project, with the project on
``PYTHONPATH`` (one interpreter for the run, CLI, paper and peers parts), and compare what they
computed there with the same computation in this process.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import torchsga.envs
from torchsga.experiment import Config, run

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
RUN = dict(trials=2, steps=200, summary_window=100, progress=False)  # run(Config.from_flat(**RUN)) and the CLI's
FLAGS = ["--trials", "2", "--steps", "200", "--summary-window", "100", "--no-progress"]
MARK = "the user's own envs package"
PAPER_RUNS = ("sga_c4", "q_c4", "jsj_c4")  # one run of each of the paper's learners


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A project folder holding a package ``envs`` (with a ``make`` and a ``crawler`` of its own)."""
    root = tmp_path_factory.mktemp("user_project")
    (root / "envs").mkdir()
    (root / "envs" / "__init__.py").write_text(textwrap.dedent(f'''\
        MARK = {MARK!r}

        def make(*args, **kwargs):
            raise RuntimeError("the user's envs.make was called by torchsga")
        '''))
    (root / "envs" / "crawler.py").write_text('raise RuntimeError("the user\'s envs.crawler was imported by torchsga")\n')
    return root


def _python(cwd: Path, code: str, *args: str, timeout: int = 240) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(cwd)
    script = cwd / "user_script.py"  # run as a script: its folder is sys.path[0], as for a user's train script
    script.write_text(textwrap.dedent(code))
    proc = subprocess.run([sys.executable, str(script), *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


USER_ENVS_CHECK = f'''
    import sys

    def user_envs_is_theirs():
        import envs
        assert envs.MARK == {MARK!r}, envs
        assert sys.modules["envs"] is envs
        assert "envs.crawler" not in sys.modules, sys.modules.get("envs.crawler")
    '''


def _summary_head(summary: str) -> str:
    """A run's summary line without its wall time, path and folder (the part after the first " | ")."""
    return summary.split(" | ")[0]


@pytest.fixture(scope="module")
def there(project, tmp_path_factory):
    """One fresh interpreter in the project folder runs, in order, a run, ``make`` and the CLI, the paper
    study and the peers study, checking after each that the user's ``envs`` is still theirs: what it
    computed (one JSON line per part) and its output. One process for the three parts (rather than one
    each) saves two starts of torch; each part's check runs again after the later parts."""
    tmp = tmp_path_factory.mktemp("beside_user_envs")
    peers = importlib.util.find_spec("stable_baselines3") is not None and importlib.util.find_spec("scipy") is not None
    proc = _python(project, USER_ENVS_CHECK + f'''
    import json
    user_envs_is_theirs()

    import torch
    import torchsga.envs
    from torchsga.cli import main
    from torchsga.experiment import Config, run

    user_envs_is_theirs()
    result = run(Config.from_flat(**{RUN!r}), log=False)
    env = torchsga.envs.make("crawler", 3, seed=7)
    obs, _ = env.reset(seed=7)
    step = env.step(torch.tensor([[0, 1], [1, 1], [1, 0]]))
    user_envs_is_theirs()
    assert main({FLAGS + ["--logdir", str(tmp / "cli")]!r}) == 0
    user_envs_is_theirs()
    print("JSON", json.dumps(dict(curve=result.curve.tolist(), summary=result.summary(), env=type(env).__module__,
                          obs=obs.tolist(),
                          step=[t.tolist() for t in step if isinstance(t, torch.Tensor)])))

    from torchsga.studies.paper.study import paper_runs, run_paper

    user_envs_is_theirs()
    runs = [r for r in paper_runs(200, 200) if r.key in {PAPER_RUNS!r}]
    res = run_paper({str(tmp / "paper")!r}, base=Config.from_flat(progress=False), trials=2, runs=runs, tuned=False,
                    log=lambda s: None)
    user_envs_is_theirs()
    print("JSON", json.dumps({{k: rc.curve.tolist() for k, rc in res["results"].items()}}))

    if {peers!r}:
        from torchsga.studies.peers.study import run_peers

        user_envs_is_theirs()
        res = run_peers({str(tmp / "out")!r}, seeds=(2001, 2002), budgets={{"crawler16": 200}}, tasks=("crawler16",),
                        methods=("sga", "ppo"), workers=0, cache={str(tmp / "cache")!r},
                        settings={{"ppo": {{"n_steps": 64, "batch_size": 64, "n_epochs": 1}}}}, report=False,
                        log=lambda s: None)
        user_envs_is_theirs()
        print("JSON", json.dumps(sorted([r["method"], r["seed"], r["final_200"]] for r in res["records"])))
    ''')
    lines = proc.stdout.strip().splitlines()
    parts = [json.loads(line.removeprefix("JSON ")) for line in lines if line.startswith("JSON ")]
    assert len(parts) == (3 if peers else 2), proc.stdout[-3000:]
    return tmp, parts, [line for line in lines if not line.startswith("JSON ")]


def test_run_make_and_the_cli_work_beside_a_users_envs_package(there):
    _, (first, *_), printed = there
    here = run(Config.from_flat(**RUN), log=False)
    assert first["curve"] == here.curve.tolist()
    assert _summary_head(first["summary"]) == _summary_head(here.summary())
    assert first["env"] == "torchsga.envs.crawler"
    env = torchsga.envs.make("crawler", 3, seed=7)
    obs, _ = env.reset(seed=7)
    step = env.step(torch.tensor([[0, 1], [1, 1], [1, 0]]))
    assert first["obs"] == obs.tolist()
    assert first["step"] == [t.tolist() for t in step if isinstance(t, torch.Tensor)]
    # the command line (train.py's main), run where the user's folder is first on sys.path: its summary is the run's
    cli_lines = [line for line in printed if "final mean reward per step" in line]
    assert [_summary_head(line) for line in cli_lines] == [_summary_head(here.summary())]


def test_the_paper_study_runs_beside_a_users_envs_package(there, tmp_path):
    tmp, (_, curves, *_), _ = there
    out = tmp / "paper"
    assert (out / "REPORT.md").is_file() and (out / "curves.csv").is_file()
    from torchsga.studies.paper.study import paper_runs, run_paper

    runs = [r for r in paper_runs(200, 200) if r.key in PAPER_RUNS]
    here = run_paper(tmp_path / "here", base=Config.from_flat(progress=False), trials=2, runs=runs, tuned=False,
                     log=lambda s: None)
    assert sorted(here["results"]) == sorted(PAPER_RUNS) == sorted(curves)
    assert (out / "curves.csv").read_bytes() == (tmp_path / "here" / "curves.csv").read_bytes()


def test_the_peers_study_runs_beside_a_users_envs_package(there):
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("scipy")
    records = there[1][2]
    assert [(m, s) for m, s, _ in records] == [("ppo", 2001), ("ppo", 2002), ("sga", 2001), ("sga", 2002)]
    assert all(isinstance(v, float) and v == v for _, _, v in records)


def test_envs_from_the_repository_root_is_torchsga_envs_itself():
    """``import envs`` where the repository's own folder comes first: the same module objects."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    code = textwrap.dedent('''\
        import envs
        import envs.crawler
        from envs.registry import make
        import torchsga.envs
        import torchsga.envs.crawler
        import torchsga.envs.registry
        assert envs is torchsga.envs
        assert envs.crawler is torchsga.envs.crawler and envs.Crawler is torchsga.envs.crawler.Crawler
        assert make is torchsga.envs.registry.make
        import sys
        assert sys.modules["envs.crawler"] is sys.modules["torchsga.envs.crawler"]
        print("same")
        ''')
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "same", proc.stderr[-3000:]
