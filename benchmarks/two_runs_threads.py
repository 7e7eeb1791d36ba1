"""Two `python train.py` runs at once, as users run two seeds side by side: loop time with the
default threads against explicit ``--threads`` settings.

    python benchmarks/two_runs_threads.py                      # --steps 50000, defaults vs 1 and 2
    python benchmarks/two_runs_threads.py --tree /path/to/other/checkout   # the same for another tree

Each round starts two runs (seeds 1 and 2) of every setting at once, in turn, and reads each run's
loop time from its summary line (`| 1.7 s, fused path`); a setting's figure is the median over
rounds of the slower run of its pair. The load average (1 min) is printed before and after each
pair: the machine is shared, so compare settings within one invocation only.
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
LOOP_TIME = re.compile(r"\| ([0-9.]+) s, (\w+) path")


def pair(tree: Path, extra: list[str], steps: int, logdir: str) -> tuple[list[float], str, float, float]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, str(tree / "train.py"), "--steps", str(steps), "--no-progress", "--logdir", logdir, *extra]
    before = os.getloadavg()[0]
    procs = [subprocess.Popen([*cmd, "--seed", str(seed)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env=env, cwd=logdir) for seed in (1, 2)]
    outs = [p.communicate()[0] for p in procs]
    after = os.getloadavg()[0]
    times, path = [], ""
    for out in outs:
        m = LOOP_TIME.search(out)
        if m is None:
            raise SystemExit(f"no summary line in the output of {' '.join(cmd)}:\n{out[-2000:]}")
        times.append(float(m.group(1)))
        path = m.group(2)
    return times, path, before, after


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tree", type=Path, default=ROOT, help="the checkout whose train.py runs (default: this one)")
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", nargs="+", default=["default", "1", "2"])
    args = p.parse_args()
    settings = {t: ([] if t == "default" else ["--threads", t]) for t in args.threads}
    slowest: dict[str, list[float]] = {t: [] for t in settings}
    with tempfile.TemporaryDirectory() as logdir:
        for r in range(args.rounds):
            for name, extra in settings.items():
                times, path, before, after = pair(args.tree, extra, args.steps, logdir)
                slowest[name].append(max(times))
                print(f"round {r + 1} threads={name:>7}: loop {times[0]:.2f} s and {times[1]:.2f} s ({path} path), "
                      f"load average {before:.2f} -> {after:.2f}", flush=True)
    best = min(statistics.median(v) for name, v in slowest.items() if name != "default")
    print(f"\n{args.tree}: two runs of train.py --steps {args.steps:,} at once, median over {args.rounds} rounds of the "
          "slower run's loop time")
    for name, v in slowest.items():
        print(f"  threads={name:>7}: {statistics.median(v):6.2f} s   {statistics.median(v) / best:.2f}x the best explicit")


if __name__ == "__main__":
    main()
