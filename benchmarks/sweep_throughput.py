"""A sweep is as fast per agent-step as one big run: 100 settings x 100 trials vs 10,000 trials.

Both on the fused path (crawler model v1, SGA at 16 cells, float32), timed round-robin in one
process: each round advances each runner for about ``--seconds``; a rate is the median over
rounds and the ratio sweep / single is the median of the ratios within a round. Run:

    python benchmarks/sweep_throughput.py
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from torchsga.experiment import Config, Runner

SWEEP = "lr=log:0.05:1.6:10 gamma=lin:0.5:0.99:10"  # 100 settings


def _rate(runner: Runner, steps: int) -> float:
    t0 = time.perf_counter()
    runner.advance(steps)
    return runner.n * steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description="agent-steps/s of a 100 x 100 sweep against a 10,000-trial run")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--seconds", type=float, default=1.0)
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    single = Runner(Config.from_flat(trials=10_000, steps=10**8, progress=False))
    sweep = Runner(Config.from_flat(trials=100, sweep=SWEEP, steps=10**8, progress=False))
    assert single.path == sweep.path == "fused", (single.path_note, sweep.path_note)
    assert single.n == sweep.n == 10_000
    steps = max(10, int(a.seconds * 2e6 / 10_000))  # ~1 s at 2M agent-steps/s; calibrated below
    first = _rate(single, steps)
    steps = max(10, int(a.seconds * first / 10_000))
    rounds = []
    for r in range(a.rounds):
        pair = [("single", single), ("sweep", sweep)] if r % 2 == 0 else [("sweep", sweep), ("single", single)]
        rounds.append({name: _rate(runner, steps) for name, runner in pair})
    engine = single.engine
    print(f"fused path ({getattr(engine, 'isa', 'scalar')} build, {getattr(engine, 'lanes', 1)} lanes), "
          f"{torch.get_num_threads()} threads; {a.rounds} rounds of {steps} steps each")
    for name in ("single", "sweep"):
        print(f"{name:>6}: {statistics.median(x[name] for x in rounds):>14,.0f} agent-steps/s")
    ratio = statistics.median(x["sweep"] / x["single"] for x in rounds)
    print(f"sweep / single: {ratio:.3f} (per round {min(x['sweep'] / x['single'] for x in rounds):.3f}.."
          f"{max(x['sweep'] / x['single'] for x in rounds):.3f}); goal >= 0.90")


if __name__ == "__main__":
    main()
