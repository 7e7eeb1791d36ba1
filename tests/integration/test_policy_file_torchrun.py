"""policy.pt of a run over two processes (gloo on 127.0.0.1, torchrun's variables set by hand): rank 0
writes the whole run's policy, the same as one process's (trials mode: bit for bit, a sweep's rows
setting-major; shared mode: to rounding, as the run itself)."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchsga import load_policy, policy_info
from torchsga.experiment import Config, run

pytestmark = pytest.mark.slow  # two processes importing torch: several seconds

ROOT = Path(__file__).resolve().parents[2]
JOBS = {
    "sweep": dict(trials=5, steps=200, fast=False, sweep="lr=0.2,0.8", progress=False),
    "shared": dict(env="aliased-cycle", mode="shared", num_envs=4, steps=400, dtype="float64", progress=False),
}
WORKER = """
import sys, torch
from torchsga.experiment import Config, run
from torchsga.experiment.distributed import init_from_env
torch.set_num_threads(1)
group = init_from_env()
for name, settings in eval(sys.argv[1]).items():
    run(Config.from_flat(**settings, logdir=sys.argv[2], run_name=name), group=group)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("policy_dist")
    env = {**os.environ, "WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(_free_port()),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]), "OMP_NUM_THREADS": "1",
           "TORCHSGA_DIST_TIMEOUT": "30"}
    procs = [subprocess.Popen([sys.executable, "-c", WORKER, repr(JOBS), str(tmp / "two")], cwd=tmp,
                              env={**env, "RANK": str(r), "LOCAL_RANK": str(r)}, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for r in range(2)]
    try:
        outs = [p.communicate(timeout=240)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert all(p.returncode == 0 for p in procs), outs
    for name, settings in JOBS.items():
        run(Config.from_flat(**settings, logdir=str(tmp / "one"), run_name=name))
    return tmp


def test_trials_mode_gathers_every_ranks_trials_in_the_runs_order(runs):
    two, one = load_policy(runs / "two" / "sweep"), load_policy(runs / "one" / "sweep")
    assert two.n_agents == 10  # 2 settings x 5 trials, setting-major
    assert all(torch.equal(a, b) for a, b in zip(two.state_dict().values(), one.state_dict().values()))
    assert policy_info(runs / "two" / "sweep")["trials"] == 5


def test_shared_mode_writes_rank_0s_policy_the_one_processs_to_rounding(runs):
    two, one = load_policy(runs / "two" / "shared"), load_policy(runs / "one" / "shared")
    assert two.n_agents is None
    assert all(torch.allclose(a, b, atol=1e-10, rtol=0) for a, b in zip(two.state_dict().values(),
                                                                        one.state_dict().values()))
