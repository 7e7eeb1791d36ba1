"""Time one ``SGAOptimizer.step`` against one ``torch.optim.SGD(momentum=0.9).step`` on an MLP's gradients.

    python benchmarks/optim_step.py --threads 1

An 8-h-h-4 MLP (tanh) with h = 16, 256 and 1024: 484, 69,124 and 1,062,916 parameters. One
backward pass fills ``p.grad``; then each optimizer steps on those gradients. The optimizers are
timed in alternation within one process (rounds of ``--steps`` steps each, the median round per
step reported, in the thread's CPU time), so a change in the machine's load reaches all alike.
SGD runs its default path (``foreach=None``: what torch picks for the parameters' device; on CPU
its per-tensor loop). SGA runs its default (``fused=None``: on CPU the fused step where this
machine has it; the header says whether) and its torch path (``fused=False``: the per-tensor loop
on CPU), each with a Python-float reward and with a 0-d tensor reward. Each ratio is that SGA
column's time over SGD's.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from torch import nn

from torchsga import SGAOptimizer
from torchsga.optim import _fused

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


#: the SGA columns: (name, header, fused setting, reward is a tensor)
SGA_RUNS = (("fused_float", "fused float", None, False), ("fused_tensor", "fused 0-d", None, True),
            ("torch_float", "torch float", False, False), ("torch_tensor", "torch 0-d", False, True))


def measure(hidden: int, rounds: int, steps: int, device: str) -> dict[str, float]:
    nets = {name: mlp(hidden).to(device) for name in ("sgd", *(run[0] for run in SGA_RUNS))}
    x = torch.randn(64, 8, generator=torch.Generator().manual_seed(1)).to(device)
    for net in nets.values():
        net(x).logsumexp(-1).sum().backward()
    r = torch.tensor(0.5, device=device)
    sgd = torch.optim.SGD(nets["sgd"].parameters(), lr=1e-6, momentum=0.9)
    calls = {"sgd": sgd.step}
    for name, _, fused, tensor in SGA_RUNS:
        opt = SGAOptimizer(nets[name].parameters(), lr=1e-6, fused=fused)
        calls[name] = (lambda opt=opt, reward=(r if tensor else 0.5): opt.step(reward=reward))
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
    why = _fused.unavailable(torch.float32) if a.device == "cpu" else "not on CPU"
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {a.device}, "
          f"load average {os.getloadavg()[0]:.2f}")
    print("SGA fused=None runs " + ("the fused step" if why is None else f"the torch path ({why})"))
    print("per step, thread CPU time (median of the alternated rounds); ratio = SGA / SGD")
    print(f"{'params':>10} {'SGD us':>8}" + "".join(f" {header + ' us':>15} {'ratio':>6}" for _, header, _, _ in SGA_RUNS))
    for hidden, default_steps in zip(SIZES, (500, 100, 10)):
        m = measure(hidden, a.rounds, a.steps or default_steps, a.device)
        print(f"{m['n_params']:>10,} {m['sgd'] * 1e6:>8.1f}"
              + "".join(f" {m[name] * 1e6:>15.1f} {m[name] / m['sgd']:>5.2f}x" for name, _, _, _ in SGA_RUNS))
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
