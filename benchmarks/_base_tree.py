"""Another commit's tree beside this one, for the benchmarks that run both (kernel_bits.py, kernel_learners.py)."""

from __future__ import annotations

import subprocess
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def extract(base: str, tmp: Path) -> tuple[str, Path]:
    """``(short hash, folder)``: commit ``base`` (any git revision of this repository) as ``git
    archive`` writes it, extracted into ``tmp/tree``."""
    rev = subprocess.run(["git", "rev-parse", "--short", base], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    archive = tmp / "base.tar"
    subprocess.run(["git", "archive", "-o", str(archive), rev], cwd=ROOT, check=True)
    tree = tmp / "tree"
    with tarfile.open(archive) as tar:
        tar.extractall(tree, filter="data")
    return rev, tree
