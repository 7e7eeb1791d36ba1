"""The README's Gymnasium loop (examples/gymnasium_loop.py): quoted verbatim, and it prints what the
README quotes, which is also what the Gymnasium guide quotes."""

import re
import runpy
from pathlib import Path

import pytest
import torch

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
def test_the_example_prints_what_the_readme_quotes(tmp_path, monkeypatch, capsys):
    """The script as ``python examples/gymnasium_loop.py`` runs it (``runpy``, as ``__main__``, in a
    scratch folder), in this process: the start of a second interpreter and torch's import would cost
    about as much as a fifth of the run. The global RNG and thread count it sets are restored after."""
    pytest.importorskip("gymnasium")
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    capsys.readouterr()
    try:
        with torch.random.fork_rng():
            runpy.run_path(str(EXAMPLE), run_name="__main__")
    finally:
        torch.set_num_threads(threads)
    assert capsys.readouterr().out == _readme_quote()
