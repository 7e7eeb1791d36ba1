"""Runs over 2 processes (gloo on 127.0.0.1, a free port), started from pytest with a time bound:
torchrun's variables are set by hand, so no torchrun agent is needed (docs/guides/torchrun.md shows torchrun itself).

* trials mode: the merged curves, final values, weights, every logged record and the summary
  equal the one-process run bit for bit, on the general and on the fused path;
* shared mode: the policy is the same on every rank after every step, and equals the
  one-process run over all the environments in float64 to 1e-12;
* a callback's False on one rank stops every rank at that record, cleanly (result, checkpoint);
* a rank that dies: the other exits with a RankFailure within seconds; the last checkpoint then
  resumes over 2 processes (through train.py) to the uninterrupted one-process run's files, bit
  for bit; another world size is refused.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchsga import load_policy, policy_info
from torchsga.experiment import Config, run
from torchsga.experiment.checkpoint import CheckpointError
from torchsga.experiment.distributed import block

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

ROOT = Path(__file__).resolve().parents[2]
WORKER = Path(__file__).with_name("_dist_worker.py")
TIMING = {"charts/steps_per_second", "charts/agent_steps_per_second"}  # wall-clock figures of the records

TRIALS = dict(trials=20, steps=200, progress=False)
SHARED = dict(env="aliased-cycle", mode="shared", num_envs=8, steps=800, dtype="float64", baseline="running",
              progress=False, log_interval=8)  # a record, and a comparison of the ranks' policies, every vector step
#: written to the folder named by the job's logdir, under the fixture's temporary folder
DIE = dict(trials=20, steps=600, progress=False, logdir="runs", run_name="r", checkpoint_interval=100,
           checkpoint_seconds=0.0, log_interval=100)
JOBS = [  # one start of 2 processes runs them all, in this order (rank 1 ends itself in the last)
    {"name": "general", "settings": {**TRIALS, "fast": False}},
    {"name": "fused", "settings": {**TRIALS, "fast": True}},
    {"name": "sweep", "settings": {**TRIALS, "trials": 5, "fast": True, "sweep": "lr=0.2,0.8 gamma=0.8,0.95"}},
    {"name": "shared", "settings": SHARED, "check_policy": True},
    # policy.pt: rank 0 writes the whole run's policy (trials mode: gathered from every rank)
    {"name": "policy_sweep", "settings": {**TRIALS, "trials": 5, "fast": False, "sweep": "lr=0.2,0.8", "logdir": "runs",
                                          "run_name": "policy_sweep"}, "log": True},
    {"name": "policy_shared", "settings": {**SHARED, "steps": 400, "logdir": "runs", "run_name": "policy_shared"},
     "log": True},
    {"name": "halt", "settings": {**DIE, "run_name": "h"}, "log": True, "stop_at": 300},
    {"name": "die", "settings": DIE, "log": True, "die_at": 300},
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(args: list[str], cwd: Path, timeout: float, world: int = 2) -> list[tuple[int, str]]:
    """Start ``world`` ranks of ``python ARGS`` with torchrun's variables; wait for all (at most
    ``timeout`` s in all, then kill them and fail); their exit codes and outputs."""
    env = {**os.environ, "WORLD_SIZE": str(world), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(_free_port()),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]), "OMP_NUM_THREADS": "1",
           "TORCHSGA_DIST_TIMEOUT": "20"}
    procs = [subprocess.Popen([sys.executable, *args], cwd=cwd, env={**env, "RANK": str(r), "LOCAL_RANK": str(r)},
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for r in range(world)]
    deadline = time.monotonic() + timeout
    out = []
    try:
        for p in procs:
            text, _ = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            out.append((p.returncode, text))
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        pytest.fail(f"the ranks did not end within {timeout} s")
    return out


def _jobs(tmp: Path, jobs: list[dict], timeout: float = 120) -> list[tuple[int, str]]:
    (tmp / "jobs.json").write_text(json.dumps(jobs))
    return _spawn([str(WORKER), str(tmp / "jobs.json"), str(tmp)], tmp, timeout)


def _load(tmp: Path, name: str, rank: int) -> dict:
    return torch.load(tmp / f"{name}.rank{rank}.pt", weights_only=False)


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[tuple[int, str]]]:
    tmp = tmp_path_factory.mktemp("dist")
    return tmp, _jobs(tmp, JOBS)


def test_block_splits_rows_contiguously() -> None:
    for n, world in [(20, 2), (7, 3), (2000, 2), (5, 5)]:
        blocks = [block(n, world, r) for r in range(world)]
        assert blocks[0][0] == 0 and blocks[-1][1] == n
        assert all(b[1] == c[0] for b, c in zip(blocks, blocks[1:]))
        assert max(b - a for a, b in blocks) - min(b - a for a, b in blocks) <= 1


@pytest.mark.parametrize("name", ["general", "fused", "sweep"])
def test_trials_mode_merges_to_the_one_process_run_bit_for_bit(two_ranks: tuple, name: str) -> None:
    """A sweep shards its trials too: each rank runs every setting on its block of trial indices, and
    the merged rows are in the one-process order (setting-major)."""
    two_ranks = two_ranks[0]
    settings = next(j["settings"] for j in JOBS if j["name"] == name)
    one = run(Config.from_flat(**settings), log=False)
    assert one.runner.path == ("fused" if name == "sweep" else name)
    for rank in (0, 1):  # every rank returns the merged result
        got = _load(two_ranks, name, rank)
        assert got["path"] == one.runner.path
        assert torch.equal(got["curve"], one.curve) and torch.equal(got["final"], one.final_per_trial)
        assert got["mean"] == one.final_mean and got["ci"] == one.final_ci
        weights = one.runner.parameters_per_trial()
        assert all(torch.equal(got["params"][k], weights[k]) for k in weights)
        assert got["summary"] == one.summary().split(" | ")[0]
        ref = list(one.history)
        assert len(got["history"]) == len(ref)
        for a, b in zip(got["history"], ref):
            assert a.keys() == b.keys()
            assert all(a[k] == b[k] for k in a if k not in TIMING and not k.startswith("policy/")), (a, b)
            # the policy diagnostics (entropy, norms) are torch reductions over each process's batch: on
            # the fused path (unpadded) a row's float32 entropy can differ in its last bit with the batch size
            assert all(abs(a[k] - b[k]) <= 1e-6 * abs(b[k]) for k in a if k.startswith("policy/")), (a, b)


def test_shared_mode_equals_one_process_and_the_ranks_agree(two_ranks: tuple) -> None:
    two_ranks = two_ranks[0]
    one = run(Config.from_flat(**SHARED), log=False)
    policy = one.runner.parameters_per_trial()
    ranks = [_load(two_ranks, "shared", r) for r in (0, 1)]
    for got in ranks:
        assert got["mismatches"] == []  # the ranks' policies were bit-identical at every vector step
        for k in policy:
            assert got["params"][k].dtype == torch.float64
            torch.testing.assert_close(got["params"][k], policy[k], rtol=0, atol=1e-12)
        torch.testing.assert_close(got["curve"], one.curve, rtol=0, atol=1e-12)
        assert len(got["history"]) == len(one.history) == SHARED["steps"] // SHARED["num_envs"]
        for a, b in zip(got["history"], one.history):
            assert all(abs(a[k] - b[k]) <= 1e-12 * max(1.0, abs(b[k])) for k in a if k not in TIMING), (a, b)
    assert all(torch.equal(ranks[0]["params"][k], ranks[1]["params"][k]) for k in policy)
    # the policy learned something: a sharding bug that dropped a rank's direction would still agree
    # across ranks, but not with the one-process run above; a zero direction would not move it
    start = run(Config.from_flat(**{**SHARED, "steps": 8}), log=False).runner.parameters_per_trial()
    assert any((policy[k] - start[k]).abs().max() > 1e-3 for k in policy)


def test_a_callback_on_one_rank_stops_every_rank_at_the_same_record(two_ranks: tuple) -> None:
    tmp = two_ranks[0]
    halted = [_load(tmp, "halt", rank) for rank in (0, 1)]
    for got in halted:
        assert got["protocol"]  # the sharded runner keeps the loop's contract
        assert got["steps_done"] == 300 and got["seen"] == [100, 200, 300]  # every interval, in order, then no more
        assert len(got["history"]) == 3
    assert halted[1]["stopped_by"] == "StopAt" and halted[0]["stopped_by"] == "a callback of another process"
    assert "checkpoint" in halted[0]["files"] and not halted[1]["files"]  # rank 0 writes the folder
    ckpt = torch.load(tmp / halted[0]["files"]["checkpoint"], weights_only=False)  # relative to the ranks' folder
    assert ckpt["steps_done"] == 300 and ckpt["world_size"] == 2
    one = run(Config.from_flat(**{**DIE, "steps": 300}), log=False)  # what the ranks ran: its first 300 steps
    assert torch.equal(halted[0]["curve"], one.curve) and halted[0]["mean"] == one.final_mean


def test_a_dying_rank_stops_the_other_and_the_checkpoint_resumes(two_ranks: tuple) -> None:
    tmp, out = two_ranks
    assert out[1][0] == 3, out[1][1]  # rank 1 ended itself (as a crash would), in the last job
    assert out[0][0] == 1, out[0][1]  # rank 0: an error, not a hang
    got = _load(tmp, "die", 0)
    assert "rank 0 of 2" in got["error"] and "another rank stopped or failed" in got["error"], got["error"]
    died = float((tmp / "die.died").read_text())
    assert got["at"] - died < 10, "rank 0 took more than 10 s to see that rank 1 died"
    ckpt = tmp / "runs" / "r" / "checkpoint.pt"
    saved = torch.load(ckpt, weights_only=True)
    assert saved["world_size"] == 2 and saved["steps_done"] == 200 and len(saved["shards"]) == 2
    assert not (tmp / "runs" / "r" / "run.lock").exists()  # released on the error
    config = Config.from_flat(**{**DIE, "logdir": str(tmp / "runs")})

    with pytest.raises(CheckpointError, match="over 2 processes .* this run has 1 process"):
        run(config.replace(resume=str(ckpt)), log=True)

    out = _spawn([str(ROOT / "train.py"), "--resume", str(ckpt), "--no-progress"], tmp, timeout=90)
    assert [rc for rc, _ in out] == [0, 0], out
    one = run(config, log=False)
    summary = one.summary().split(" | ")[0]
    assert summary in out[0][1] and "2 processes (gloo)" in out[0][1], (summary, out[0][1])
    assert "final mean" not in out[1][1]  # rank 1 prints no summary
    resumed = torch.load(ckpt, weights_only=True)
    assert resumed["steps_done"] == 600
    assert torch.equal(torch.cat([s["curve"]["bins"] for s in resumed["shards"]], 1), one.curve)
    assert len(resumed["history"]["values"]) == len(one.history)
    lines = (tmp / "runs" / "r" / "curve.csv").read_text().splitlines()
    assert len(lines) == 1 + one.curve.shape[0]


@pytest.mark.parametrize("name", ["policy_sweep", "policy_shared"])
def test_rank_0_writes_the_whole_runs_policy_file(two_ranks: tuple, name: str, tmp_path: Path) -> None:
    """Trials mode: every rank's trials gathered, a sweep's rows setting-major, bit for bit the one
    process's; shared mode: rank 0's policy, the one process's to rounding (as the run itself)."""
    settings = next(j["settings"] for j in JOBS if j["name"] == name)
    run(Config.from_flat(**{**settings, "logdir": str(tmp_path)}), log=True)
    two, one = load_policy(two_ranks[0] / "runs" / name), load_policy(tmp_path / name)
    assert two.n_agents == (10 if name == "policy_sweep" else None)  # 2 settings x 5 trials
    pairs = list(zip(two.state_dict().values(), one.state_dict().values()))
    if name == "policy_sweep":
        assert all(torch.equal(a, b) for a, b in pairs)
        assert policy_info(two_ranks[0] / "runs" / name)["trials"] == 5
    else:
        assert all(torch.allclose(a, b, atol=1e-10, rtol=0) for a, b in pairs)
