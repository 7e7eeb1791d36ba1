"""Runs over several processes (torchrun's model, gloo on 127.0.0.1): what sharding buys here.

1. Trials mode, 1 -> 2 processes: agent-steps/s of the crawler + SGA at K trials on the fused and
   the general path, each process on one thread (OMP_NUM_THREADS=1, as torchrun sets it), and the
   scaling efficiency (rate with 2 processes / (2 x rate with 1)). The time is the run loop's
   (``RunResult.wall_time``, the slowest rank's), not the processes' start.
2. Shared mode: the time of one all-reduce of the SGA direction (all the policy's parameters, one
   tensor, as :mod:`torchsga.experiment.distributed` sends it each step) between 2 processes,
   against the time of one vector step of one process per environment; sharding N environments
   over 2 processes saves about half of the per-environment work per step and adds one all-reduce,
   so it pays when one step's work over the N environments exceeds 2 x the all-reduce: per
   environment, above 2 x all-reduce / N. Measured for the shared-mode runs of two tensor envs,
   with the actual 1- and 2-process rates beside.

Each figure is the median of ``--reps`` launches. Run: ``python benchmarks/distributed.py``
(``--quick``: smaller). The ranks are started by this script with torchrun's variables set
(WORLD_SIZE, RANK, MASTER_ADDR, MASTER_PORT), the way torchrun starts them.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(job: dict, world: int, timeout: float = 600) -> list[dict]:
    """Run ``job`` in ``world`` processes (1: no process group); each rank's JSON answer."""
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    if world > 1:
        env.update(WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(_free_port()))
    else:
        for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
            env.pop(k, None)
    procs = [subprocess.Popen([sys.executable, __file__, "--worker", json.dumps(job)],
                              env={**env, **({"RANK": str(r), "LOCAL_RANK": str(r)} if world > 1 else {})},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for r in range(world)]
    out = []
    for p in procs:
        text, err = p.communicate(timeout=timeout)
        if p.returncode:
            raise RuntimeError(f"a rank failed ({p.returncode}): {err[-2000:]}")
        out.append(json.loads(text.strip().splitlines()[-1]))
    return out


def _worker(job: dict) -> None:
    import torch

    torch.set_num_threads(1)
    from torchsga.experiment import Config, run
    from torchsga.experiment.distributed import init_from_env

    group = init_from_env()
    if job["kind"] == "run":
        config = Config.from_flat(**job["settings"])
        run(Config.from_flat(**{**job["settings"], "steps": job["warmup"]}), log=False, group=group)  # imports, caches
        result = run(config, log=False, group=group)
        print(json.dumps({"wall": result.wall_time, "steps": result.runner.steps_done, "n": result.runner.n}))
    elif job["kind"] == "allreduce":
        import torch.distributed as dist

        x = torch.ones(job["numel"], dtype=getattr(torch, job["dtype"]))
        for _ in range(50):
            dist.all_reduce(x)
        dist.barrier()
        t0 = time.perf_counter()
        for _ in range(job["reps"]):
            dist.all_reduce(x)
        print(json.dumps({"seconds": (time.perf_counter() - t0) / job["reps"]}))
    if group is not None:
        import torch.distributed as dist

        dist.destroy_process_group()


def _median_launch(job: dict, world: int, reps: int, key) -> float:
    return statistics.median(key(_launch(job, world)) for _ in range(reps))


def trials_scaling(K: int, steps: dict[str, int], reps: int) -> None:
    print(f"## Trials mode, 1 -> 2 processes: crawler + SGA (cells16), K = {K:,} trials, one thread per process")
    print(f"{'path':8} {'steps':>6} {'1 process':>16} {'2 processes':>16} {'speed-up':>9} {'efficiency':>10}")
    for path, n in steps.items():
        job = {"kind": "run", "warmup": 50, "settings": dict(trials=K, steps=n, fast=path == "fused", progress=False,
                                                             log_interval=max(100, n // 10), hist_interval=0)}
        rates = [_median_launch(job, w, reps, lambda out: K * out[0]["steps"] / max(o["wall"] for o in out))
                 for w in (1, 2)]
        print(f"{path:8} {n:>6,} {rates[0]:>10,.0f} a-s/s {rates[1]:>10,.0f} a-s/s {rates[1] / rates[0]:>8.2f}x "
              f"{rates[1] / rates[0] / 2:>9.0%}")
    print()


def shared_cost(reps: int, vector_steps: int) -> None:
    import torch

    from torchsga.experiment import Config
    from torchsga.experiment.factory import make_env, make_learner

    print("## Shared mode: one all-reduce of the SGA direction (2 processes) vs one environment step")
    cases = [("aliased-cycle", 64, "float32"), ("crawler", 64, "float32")]
    print(f"{'env':14} {'N':>4} {'params':>7} {'all-reduce':>11} {'1 proc: step':>13} {'per env':>9} "
          f"{'break-even':>11} {'1 proc':>12} {'2 procs':>12} {'speed-up':>8}")
    for env_id, N, dtype in cases:
        settings = dict(env=env_id, mode="shared", num_envs=N, dtype=dtype, progress=False, hist_interval=0)
        config = Config.from_flat(**settings)
        env = make_env(config, torch.device("cpu"))
        numel = sum(p.numel() for p in make_learner(config, env, torch.device("cpu")).policy.parameters())
        env.close()
        ar = _median_launch({"kind": "allreduce", "numel": numel, "dtype": dtype, "reps": 2000}, 2, reps,
                            lambda out: max(o["seconds"] for o in out))
        job = {"kind": "run", "warmup": 5 * N,
               "settings": {**settings, "steps": vector_steps * N, "log_interval": vector_steps * N // 10}}
        per_step = [_median_launch(job, w, reps, lambda out: max(o["wall"] for o in out) / vector_steps)
                    for w in (1, 2)]
        per_env = per_step[0] / N
        even = 2 * ar / N  # per-env work per step above which 2 processes beat 1
        print(f"{env_id:14} {N:>4} {numel:>7,} {ar * 1e6:>8.0f} us {per_step[0] * 1e6:>10.0f} us {per_env * 1e6:>6.1f} us "
              f"{even * 1e6:>8.1f} us {N / per_step[0]:>7,.0f} st/s {N / per_step[1]:>7,.0f} st/s "
              f"{per_step[0] / per_step[1]:>7.2f}x")
    print("(per env: one process's time per vector step / N, everything a step costs per environment: the policy's "
          "forward pass, per-env gradients, the trace update and the env; break-even: 2 x all-reduce / N)")
    print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--quick", action="store_true", help="smaller runs, one launch each")
    parser.add_argument("--reps", type=int, default=3, help="launches per figure (the median is shown)")
    args = parser.parse_args()
    if args.worker:
        _worker(json.loads(args.worker))
        return
    reps = 1 if args.quick else args.reps
    import torch

    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the start "
          f"(a machine shared with other jobs: figures are noisy)")
    t0 = time.perf_counter()
    K = 2_000
    trials_scaling(K, {"fused": 1_000 if args.quick else 5_000, "general": 100 if args.quick else 500}, reps)
    shared_cost(reps, 50 if args.quick else 200)
    print(f"({time.perf_counter() - t0:.0f} s in all; load average {os.getloadavg()[0]:.1f} at the end)")


if __name__ == "__main__":
    main()
