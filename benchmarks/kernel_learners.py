"""The fused kernels of every learner (SGA, Q-learning, JSJ) in this tree against another commit's:
agent-steps per CPU-second of the kernel alone, rounds alternated.

    python benchmarks/kernel_learners.py 7b01dec                 # K = 100, 16 cells, float32, one thread
    python benchmarks/kernel_learners.py 7b01dec --trials 1000 --observation 64

Each round runs, for this tree and for a copy of ``BASE`` (``git archive``, in a temporary folder;
its kernel compiles into the user cache on first use, before any timing) in turn, one process
that times ``advance`` of each learner's fused engine with ``threads=1`` (torch at one thread too)
by the process's CPU time, so that a busy shared machine costs both trees alike; the order of the
trees alternates between rounds. Prints each round's figures with the load average, then the
medians and the median of the per-round ratios this/base.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _base_tree import ROOT, extract

LEARNERS = ("sga", "q", "jsj")

CHILD = """
import sys, time, torch
from torchsga.envs import Crawler
from torchsga.experiment import Config
from torchsga.experiment.curve import BinnedCurve
from torchsga.experiment.factory import make_learner
from torchsga.fast import fused_engine
K, n, obs_arg, dtype = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
obs = obs_arg if obs_arg == "continuous" else int(obs_arg)
torch.set_num_threads(1)
for learner in sys.argv[5:]:
    cfg = Config.from_flat(learner=learner, observation=obs, trials=K, dtype=dtype, seed=1)
    env = Crawler(K, observation=obs, dtype=getattr(torch, dtype), seed=2)
    o, _ = env.reset()
    engine = fused_engine(env, make_learner(cfg, env, torch.device("cpu")), threads=1)
    curve, acc = BinnedCurve(100, K), torch.zeros(K, dtype=torch.float64)
    engine.advance(min(n, 200), o, curve, acc)  # warm: the library loaded, the call size found
    start = time.process_time()
    engine.advance(n, o, curve, acc)
    print(learner, K * n / (time.process_time() - start), flush=True)
"""


def _rates(tree: Path, args: argparse.Namespace) -> dict[str, float]:
    cmd = [sys.executable, "-c", CHILD, str(args.trials), str(args.steps), args.observation, args.dtype, *args.learners]
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=True).stdout
    return {name: float(rate) for name, rate in (line.split() for line in out.splitlines() if line.strip())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("base", help="the commit to compare against (any git revision)")
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--observation", default="16", help="cells per joint, or 'continuous' (not for jsj)")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--learners", nargs="+", default=list(LEARNERS), choices=LEARNERS)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="torchsga-base-") as tmp:
        rev, base = extract(args.base, Path(tmp))
        runs: dict[str, list[dict[str, float]]] = {"base": [], "this": []}
        for r in range(args.rounds):
            order = [("base", base), ("this", ROOT)] if r % 2 == 0 else [("this", ROOT), ("base", base)]
            for name, tree in order:
                load = os.getloadavg()[0]
                runs[name].append(_rates(tree, args))
                figures = ", ".join(f"{k} {v / 1e6:.2f}" for k, v in runs[name][-1].items())
                print(f"round {r + 1} {name}: {figures} M agent-steps per CPU-s; load average {load:.2f}", flush=True)
    print(f"\nbase {rev} vs this tree: K = {args.trials}, {args.steps:,} steps, observation {args.observation}, "
          f"{args.dtype}, threads=1; {args.rounds} alternating rounds; load average at end "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{'learner':>8} {'base M/s':>9} {'this M/s':>9} {'this/base':>10}")
    for learner in args.learners:
        b = [x[learner] for x in runs["base"]]
        t = [x[learner] for x in runs["this"]]
        ratio = statistics.median(ti / bi for ti, bi in zip(t, b))
        print(f"{learner:>8} {statistics.median(b) / 1e6:>9.2f} {statistics.median(t) / 1e6:>9.2f} {ratio:>9.2f}x")


if __name__ == "__main__":
    main()
