"""The default of ``--threads`` against explicit settings: loop time of two ``train.py`` jobs, alone
and as two runs at once (both started together, as a user starts two seeds with ``&``).

- shared mode: ``python train.py --env CartPole-v1 --steps 10000`` (one policy over 32 envs);
- trials mode: ``python train.py --steps 50000`` (100 trials on the crawler, the fused kernel).

Each job runs with the default (no ``--threads``) and with ``--threads 1`` and ``2``; the time is the
loop time that the run's summary prints (``RunResult.wall_time``; two runs at once: the slower of
the two). The settings alternate within a round, ``--rounds`` rounds; a figure is the median over
rounds. Run:

    python benchmarks/threads.py
    python benchmarks/threads.py --tree /path/to/other/checkout   # the same jobs on another tree
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
JOBS = {"CartPole-v1 --steps 10000": ["--env", "CartPole-v1", "--steps", "10000"],
        "--steps 50000": ["--steps", "50000"]}
SETTINGS = {"default": [], "--threads 1": ["--threads", "1"], "--threads 2": ["--threads", "2"]}


def loop_times(tree: Path, args: list[str], copies: int) -> list[float]:
    """Start ``copies`` train.py processes of ``tree`` with ``args`` at once; their loop times (s)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    with tempfile.TemporaryDirectory() as logdir:
        procs = [subprocess.Popen([sys.executable, str(tree / "train.py"), *args, "--logdir", logdir, "--run-name",
                                   f"r{i}", "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, cwd=tree, env=env) for i in range(copies)]
        outs = [p.communicate() for p in procs]
    times = []
    for p, (out, err) in zip(procs, outs):
        m = re.search(r"\| ([0-9.]+) s, \w+ path", out)
        if p.returncode or m is None:
            raise SystemExit(f"train.py {' '.join(args)} failed ({p.returncode}): {err[-2000:]}")
        times.append(float(m.group(1)))
    return times


def main() -> None:
    p = argparse.ArgumentParser(description="loop time of train.py with the default and explicit --threads")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--tree", type=Path, default=ROOT, help="the checkout whose train.py runs (default: this one)")
    a = p.parse_args()
    print(f"tree: {a.tree.resolve()}")
    print(f"{os.cpu_count()} CPUs; load average (1, 5, 15 min) at start: " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))
    print(f"loop time (s), median of {a.rounds} rounds; two at once: the slower run\n")
    header = f"{'job':<28} {'runs':>5} " + " ".join(f"{s:>12}" for s in SETTINGS) + f" {'default/best':>13}"
    print(header)
    print("-" * len(header))
    for job, args in JOBS.items():
        for copies in (1, 2):
            got: dict[str, list[float]] = {s: [] for s in SETTINGS}
            for _ in range(a.rounds):
                for setting, extra in SETTINGS.items():
                    got[setting].append(max(loop_times(a.tree.resolve(), [*args, *extra], copies)))
            med = {s: statistics.median(v) for s, v in got.items()}
            best = min(med[s] for s in SETTINGS if s != "default")
            print(f"{job:<28} {copies:>5} " + " ".join(f"{med[s]:>12.2f}" for s in SETTINGS)
                  + f" {med['default'] / best:>12.2f}x")
    print("\nload average at end: " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))


if __name__ == "__main__":
    main()
