"""What a change to the fused kernels does to the paper's runs: each run of the paper study
(torchsga.studies.paper.paper_runs, 100 trials, the study's settings) in this tree and in another
commit's, compared trial by trial.

    python benchmarks/kernel_bits.py 7b01dec

For each run it prints ``identical`` (the binned curve, the angles and body positions equal bit for
bit) or how many of the trials diverged (final angles or body position more than 1 apart: a
different action or cell somewhere, a different trajectory from then on) and how far apart the
others' body positions are (the rounding the change carries along). The other commit is a copy of
``BASE`` (``git archive``) in a temporary folder; its kernel compiles into the user cache on first use.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from _base_tree import ROOT, extract

import torch


CHILD = """
import sys, torch
from torchsga.experiment import Config
from torchsga.experiment.runner import Runner
from torchsga.studies.paper.study import paper_runs
torch.set_num_threads(1)
out = {}
for pr in paper_runs():
    cfg = Config().adapted(learner=pr.learner, observation=pr.observation, trials=100, steps=pr.steps, resume="",
                           progress=False, **pr.overrides)
    runner = Runner(cfg)
    runner.advance(pr.steps)
    out[pr.key] = {"curve": runner.curve.values()[1].clone(), "theta": runner.env.state.theta.clone(),
                   "body_x": runner.env.state.body_x.clone()}
torch.save(out, sys.argv[1])
"""


def _runs(tree: Path, out: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", CHILD, str(out)], cwd=tree, env=env, check=True)
    return torch.load(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("base", help="the commit to compare against (any git revision)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="torchsga-base-") as tmp:
        rev, base_tree = extract(args.base, Path(tmp))
        base, this = _runs(base_tree, Path(tmp) / "base.pt"), _runs(ROOT, Path(tmp) / "this.pt")
    print(f"the paper's runs, base {rev} vs this tree (100 trials each)")
    for key, b in base.items():
        t = this[key]
        if all(torch.equal(b[k], t[k]) for k in b):
            print(f"  {key:12s} identical")
            continue
        apart = ((b["theta"] - t["theta"]).abs().amax(-1) > 1) | ((b["body_x"] - t["body_x"]).abs() > 1)
        rest = (b["body_x"] - t["body_x"]).abs()[~apart]
        print(f"  {key:12s} {int(apart.sum())}/100 trials diverged; the others' body positions within "
              f"{float(rest.max()) if rest.numel() else 0.0:.3g}; curve bins differing "
              f"{int((b['curve'] != t['curve']).any(-1).sum())}/{b['curve'].shape[0]}")


if __name__ == "__main__":
    main()
