"""The README's example and set-up commands are true."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _python_blocks(text):
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_example_is_the_example_file_verbatim():
    readme = (ROOT / "README.md").read_text()
    example = (ROOT / "examples" / "custom_policy.py").read_text()
    assert example in _python_blocks(readme)


def test_readme_example_runs_and_learns_the_stochastic_policy():
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "custom_policy.py")],
        capture_output=True, text=True, timeout=300, check=True, cwd=ROOT,
    ).stdout
    mean = float(re.search(r"last 2,000 steps: ([0-9.]+)", out).group(1))
    prob = float(re.search(r"aliased observation\) = ([0-9.]+)", out).group(1))
    assert mean > 0.45  # uniform random earns 1/3, every deterministic memory-less policy <= 0
    assert 0.05 < prob < 0.95  # the policy stays stochastic at the aliased observation
    readme = (ROOT / "README.md").read_text()
    quoted = re.search(r"It prints `mean reward per step, last 2,000 steps: ([0-9.]+)", readme)
    assert quoted and float(quoted.group(1)) == mean, "the README quotes the example's own output"


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", readme, flags=re.S)
    test_command = blocks[1].strip()
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert ci[-1].strip() == test_command


def test_readme_paper_summary_matches_the_committed_report():
    readme = (ROOT / "README.md").read_text()
    report = (ROOT / "reports" / "paper" / "REPORT.md").read_text()
    claims = report.split("## The paper's claims")[1].split("\n## ")[0]  # not the tuned comparison's verdicts
    verdicts = re.findall(r"\*\*(holds|does not hold|inconclusive)\*\* \|$", claims, flags=re.M)
    assert len(verdicts) == 10
    m = re.search(r"(\w+) hold, (\w+) (?:are|is) inconclusive and (\w+) (?:does|do) not hold", readme)
    words = {"one": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7, "eight": 8}
    assert m and [words[w] for w in m.groups()] == [verdicts.count(v) for v in ("holds", "inconclusive", "does not hold")]
    wall = re.search(r"Wall time of the whole experiment: ([0-9.]+) s", report).group(1)
    assert f"The whole experiment took {wall} s here." in readme
    for fig in re.findall(r"\((reports/paper/[a-z0-9]+\.png)\)", readme):
        assert (ROOT / fig).is_file(), fig


def test_readme_train_summary_is_what_train_py_prints(tmp_path, capsys):
    from torchsga.experiment.cli import main

    assert main(["--logdir", str(tmp_path), "--no-progress"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()[-1]
    if "fused path" not in printed:
        import pytest

        pytest.skip("the fused kernel is not available here; the README quotes the fused path's numbers")
    readme = (ROOT / "README.md").read_text()
    quoted = re.search(r"final mean reward per step ([0-9.]+) \+- ([0-9.]+)", readme).groups()
    assert re.search(r"final mean reward per step ([0-9.]+) \+- ([0-9.]+)", printed).groups() == quoted


def test_readme_shared_policy_example_is_verbatim_and_prints_what_the_readme_quotes():
    readme = (ROOT / "README.md").read_text()
    example = (ROOT / "examples" / "shared_policy.py").read_text()
    assert example in _python_blocks(readme)
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "shared_policy.py")],
        capture_output=True, text=True, timeout=300, check=True, cwd=ROOT,
    ).stdout
    mean = float(re.search(r"x 16 envs: ([0-9.]+)", out).group(1))
    assert mean > 0.45  # uniform random earns 1/3, every deterministic memory-less policy <= 0
    quoted = re.search(r"It prints `mean reward per step, last 500 steps x 16 envs: ([0-9.]+)", readme)
    assert quoted and float(quoted.group(1)) == mean, "the README quotes the example's own output"


def test_readme_cartpole_table_matches_the_benchmark_defaults():
    from torchsga.experiment.config import PRESETS

    readme = (ROOT / "README.md").read_text()
    preset = PRESETS[("CartPole-v1", "shared")]
    line = re.search(r"CartPole-v1 defaults: (.*)", readme).group(1)
    for key in ("num_envs", "hidden_sizes", "optimizer", "lr", "gamma", "baseline", "env_kwargs", "optim_kwargs"):
        assert f"{key}={preset[key]!r}" in line, key
    assert (ROOT / "docs" / "img" / "cartpole_seeds.png").is_file()


def test_readme_history_window_table_is_the_committed_reports():
    readme = (ROOT / "README.md").read_text()
    report = (ROOT / "reports" / "paper" / "REPORT.md").read_text()
    section = readme[readme.index("## History windows"):]
    rows = [line for line in section.splitlines() if re.match(r"\| \d+ \| \d \|", line)]
    assert len(rows) == 6  # 4 and 9 cells, m = 1, 2, 3
    for row in rows:
        assert row in report, row
