"""The README's Gymnasium loop (examples/gymnasium_loop.py): quoted verbatim, and it prints what the
README quotes, which is also what the Gymnasium guide quotes."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "gymnasium_loop.py"
README = ROOT / "README.md"
GUIDE = ROOT / "docs" / "guides" / "gymnasium.md"
QUOTE = re.compile(r"It prints \(seed 1, CPU\):\n\n```(?:text)?\n(.*?)```", flags=re.S)


def _readme_quote():
    m = QUOTE.search(README.read_text().split("## Your own loop on a Gymnasium task", 1)[1])
    assert m, "README: no 'It prints (seed 1, CPU):' quote after the section's heading"
    return m.group(1)


def test_the_readme_shows_the_example_verbatim():
    blocks = re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)
    assert EXAMPLE.read_text() in blocks


def test_the_guide_includes_the_example_and_quotes_what_the_readme_quotes():
    guide = GUIDE.read_text()
    assert "```{literalinclude} ../../examples/gymnasium_loop.py\n:language: python\n```" in guide
    m = QUOTE.search(guide)
    assert m and m.group(1) == _readme_quote()


def test_the_quote_reaches_the_target():
    """What the README claims: the 100-episode mean length reached 475 before the step cap."""
    last = _readme_quote().splitlines()[-1]
    m = re.fullmatch(r"mean length ([0-9.]+) at ([0-9,]+) env steps \(([0-9,]+) episodes; solved at 475\)", last)
    assert m and float(m.group(1)) >= 475 and int(m.group(2).replace(",", "")) < 300_000


@pytest.mark.slow
def test_the_example_prints_what_the_readme_quotes(tmp_path):
    pytest.importorskip("gymnasium")
    run = subprocess.run([sys.executable, str(EXAMPLE)], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert run.stdout == _readme_quote()
