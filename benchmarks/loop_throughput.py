"""The run loop against its kernel: agent-steps per second of the fused kernel alone and of
``python train.py`` end to end, at the same trials and threads, side by side.

- kernel: ``Runner.advance`` of the fused path over all the steps in one call (the kernel and
  nothing else: no records, no logging, no files);
- train.py: ``python train.py --trials K --steps S --threads T`` in a fresh process, with its
  TensorBoard events, histograms, checkpoints and final files as a user runs it. Its rate is
  from the loop time that the run's summary prints (``RunResult.wall_time``: the steps, records,
  logging and checkpoints; not the start-up, the imports or the final files, whose time the
  ``process`` column gives).

The two alternate, ``--rounds`` times, so that a change in a shared machine's speed hits both; the
ratio is taken within each round. Run:

    python benchmarks/loop_throughput.py
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def kernel_rate(trials: int, steps: int, threads: int) -> float:
    """Agent-steps per second of the fused kernel alone, ``steps`` steps of ``trials`` trials."""
    import torch

    from torchsga.experiment import Config, Runner

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        runner = Runner(Config.from_flat(trials=trials, steps=steps, threads=threads, progress=False))
        if runner.path != "fused":
            raise SystemExit(f"the fused path does not run here: {runner.path_note}")
        t0 = time.perf_counter()
        runner.advance(steps)
        return trials * steps / (time.perf_counter() - t0)
    finally:
        torch.set_num_threads(before)


def train_rate(trials: int, steps: int, threads: int) -> tuple[float, float]:
    """``python train.py``'s agent-steps per second in its loop, and the process's wall time (s)."""
    with tempfile.TemporaryDirectory() as logdir:
        cmd = [sys.executable, str(ROOT / "train.py"), "--trials", str(trials), "--steps", str(steps),
               "--threads", str(threads), "--logdir", logdir, "--no-progress"]
        t0 = time.perf_counter()
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True).stdout
        wall = time.perf_counter() - t0
    loop = re.search(r"\| ([0-9.]+) s, fused path", out)
    if loop is None:
        raise SystemExit(f"train.py did not run the fused path: {out}")
    return trials * steps / float(loop.group(1)), wall


def main() -> None:
    p = argparse.ArgumentParser(description="agent-steps/s of the fused kernel alone and of train.py end to end")
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=3)
    a = p.parse_args()
    print(f"{os.cpu_count()} CPUs; load average (1, 5, 15 min) at start: "
          + ", ".join(f"{x:.2f}" for x in os.getloadavg()))
    print(f"K = {a.trials} trials x {a.steps:,} steps, {a.threads} thread(s); {a.rounds} rounds, kernel and "
          "train.py alternated\n")
    header = f"{'round':>5} {'kernel (M a-s/s)':>17} {'train.py loop (M a-s/s)':>24} {'ratio':>7} {'process (s)':>12}"
    print(header)
    print("-" * len(header))
    ratios = []
    for r in range(a.rounds):
        k = kernel_rate(a.trials, a.steps, a.threads)
        e, wall = train_rate(a.trials, a.steps, a.threads)
        ratios.append(e / k)
        print(f"{r + 1:>5} {k / 1e6:>17.2f} {e / 1e6:>24.2f} {e / k:>6.0%} {wall:>12.1f}")
    print(f"\nmedian ratio, train.py loop / kernel: {statistics.median(ratios):.0%} (goal >= 70%); load average "
          "at end: " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))


if __name__ == "__main__":
    main()
