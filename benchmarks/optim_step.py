"""Time one ``SGAOptimizer.step`` against one ``torch.optim.SGD(momentum=0.9).step`` on an MLP's gradients.

    python benchmarks/optim_step.py --threads 1

An 8-h-h-4 MLP (tanh) with h = 16, 256 and 1024: 484, 69,124 and 1,062,916 parameters. One
backward pass fills ``p.grad``; then each optimizer steps on those gradients. The optimizers are
timed in alternation within one process (rounds of ``--steps`` steps each, the median round per
step reported, in the thread's CPU time), so a change in the machine's load reaches both alike. Each optimizer runs its
default path (``foreach=None``: what torch picks for the parameters' device); the reward is a
Python float, then a 0-d tensor. The ratio is SGA's time over SGD's.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from torch import nn

from torchsga import SGAOptimizer

SIZES = (16, 256, 1024)


def mlp(hidden: int, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(8, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 4))


def per_step_seconds(step, steps: int) -> float:
    """CPU seconds of this thread per step: on a shared machine, the time the process waits for a
    core is not counted (wall time would be), so the optimizers compare on their own work."""
    t0 = time.thread_time()
    for _ in range(steps):
        step()
    return (time.thread_time() - t0) / steps


def measure(hidden: int, rounds: int, steps: int, device: str) -> dict[str, float]:
    nets = {name: mlp(hidden).to(device) for name in ("sgd", "sga_float", "sga_tensor")}
    x = torch.randn(64, 8, generator=torch.Generator().manual_seed(1)).to(device)
    for net in nets.values():
        net(x).logsumexp(-1).sum().backward()
    sgd = torch.optim.SGD(nets["sgd"].parameters(), lr=1e-6, momentum=0.9)
    sga_f = SGAOptimizer(nets["sga_float"].parameters(), lr=1e-6)
    sga_t = SGAOptimizer(nets["sga_tensor"].parameters(), lr=1e-6)
    r = torch.tensor(0.5, device=device)
    calls = {"sgd": sgd.step, "sga_float": lambda: sga_f.step(reward=0.5), "sga_tensor": lambda: sga_t.step(reward=r)}
    times: dict[str, list[float]] = {k: [] for k in calls}
    for call in calls.values():  # warm up: states, allocator, caches
        per_step_seconds(call, steps)
    for _ in range(rounds):
        for name, call in calls.items():
            times[name].append(per_step_seconds(call, steps))
    if device != "cpu":
        torch.cuda.synchronize()
    out = {name: statistics.median(ts) for name, ts in times.items()}
    out["n_params"] = sum(p.numel() for p in nets["sgd"].parameters())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (1: comparable on a shared machine)")
    ap.add_argument("--rounds", type=int, default=31, help="alternated rounds per optimizer")
    ap.add_argument("--steps", type=int, default=0, help="steps per round (0: 500 / 100 / 10 by size)")
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {a.device}, "
          f"load average {os.getloadavg()[0]:.2f}")
    print("per step, thread CPU time (median of the alternated rounds); ratio = SGA / SGD")
    print(f"{'params':>10} {'SGD us':>9} {'SGA float us':>13} {'ratio':>6} {'SGA 0-d us':>11} {'ratio':>6}")
    for hidden, default_steps in zip(SIZES, (500, 100, 10)):
        m = measure(hidden, a.rounds, a.steps or default_steps, a.device)
        print(f"{m['n_params']:>10,} {m['sgd'] * 1e6:>9.1f} {m['sga_float'] * 1e6:>13.1f} "
              f"{m['sga_float'] / m['sgd']:>5.2f}x {m['sga_tensor'] * 1e6:>11.1f} {m['sga_tensor'] / m['sgd']:>5.2f}x")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
