"""The paper report's actor-critic section: ac against SGA, criteria on the curves, and its smoke run."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from torchsga.experiment import Config
from torchsga.stats import welch_ci
from torchsga.studies.paper.study import (AC_CONDITIONS, PaperRun, RunCurves, ac_runs, ac_verdicts, paper_runs,
                                          run_paper)

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")


def _curves(key: str, learner: str, level: float, seed: int, trials: int = 30, bins: int = 100) -> RunCurves:
    """A synthetic run: per-trial curves rising from 0 to ``level`` with noise (seeded)."""
    g = torch.Generator().manual_seed(seed)
    steps = torch.arange(1, bins + 1, dtype=torch.float64) * 100
    ramp = torch.linspace(0, 1, bins, dtype=torch.float64)[:, None]
    curve = level * ramp + 0.05 * torch.randn(bins, trials, generator=g, dtype=torch.float64)
    return RunCurves(PaperRun(key, key, learner, 2, bins * 100), steps, curve, 0.0)


def _runs(ac_level: float, sga_level: float) -> dict[str, RunCurves]:
    out = {}
    for i, (key, _) in enumerate(AC_CONDITIONS):
        out[f"ac_{key}"] = _curves(f"ac_{key}", "ac", ac_level, seed=2 * i)
        out[f"sga_{key}"] = _curves(f"sga_{key}", "sga", sga_level, seed=2 * i + 1)
    return out


def test_ac_criteria_hold_when_ac_is_better_and_fail_when_it_is_worse() -> None:
    better = ac_verdicts(_runs(1.0, 0.5))
    assert len(better) == 2 * len(AC_CONDITIONS)  # final level and whole-run mean per condition; no tuned SGA
    assert [v.verdict for v in better] == ["holds"] * len(better)
    worse = ac_verdicts(_runs(0.5, 1.0))
    assert [v.verdict for v in worse] == ["does not hold"] * len(worse)
    # the same curves for both: every interval of the difference includes 0
    same = _runs(0.7, 0.7)
    for key, _ in AC_CONDITIONS:
        same[f"sga_{key}"] = RunCurves(same[f"sga_{key}"].run, same[f"ac_{key}"].steps, same[f"ac_{key}"].curve.clone(), 0.0)
    assert {v.verdict for v in ac_verdicts(same)} == {"inconclusive"}


def test_ac_criteria_measure_the_welch_interval_of_the_right_windows() -> None:
    r = _runs(1.0, 0.9)
    v_final, v_auc = ac_verdicts(r)[:2]  # 4 cells
    d, h = welch_ci(r["ac_c4"].final, r["sga_c4"].final)  # the last 1,000 steps: 10 bins of 100
    assert f"ac - SGA {d:+.3f} ± {h:.3f}" in v_final.measured
    assert torch.equal(r["ac_c4"].final, r["ac_c4"].curve[-10:].mean(0))
    d, h = welch_ci(r["ac_c4"].curve.mean(0), r["sga_c4"].curve.mean(0))  # the whole run
    assert f"ac - SGA {d:+.3f} ± {h:.3f}" in v_auc.measured
    # a condition whose runs are missing is left out, not judged
    del r["sga_cont"]
    assert len(ac_verdicts(r)) == 2 * (len(AC_CONDITIONS) - 1)


def test_ac_criteria_judge_against_tuned_sga_where_it_exists() -> None:
    r = _runs(1.0, 0.5)
    strong = _curves("sga_c16_tuned", "sga", 1.5, seed=99)  # tuned SGA above ac at 16 cells
    tuned = {"sga_c16": SimpleNamespace(rerun=strong, table=SimpleNamespace(best=0, label=lambda i: "sga.lr=0.8"))}
    verdicts = ac_verdicts(r, tuned)
    assert len(verdicts) == 2 * len(AC_CONDITIONS) + 1
    (extra,) = [v for v in verdicts if "tuned" in v.claim]
    assert "16 cells" in extra.claim and "`sga.lr=0.8`" in extra.measured and extra.verdict == "does not hold"


def test_ac_section_smoke_run(tmp_path) -> None:
    """Smoke run of the section through run_paper (tiny steps): table, verdicts and figure written."""
    keys = {"sga_c4", "ac_c4"}
    runs = [r for r in paper_runs(200, 200) if r.key in keys]
    assert {r.learner for r in runs} == {"sga", "ac"}
    assert [r.key for r in ac_runs()] == ["ac_c4", "ac_c16", "ac_c64", "ac_cont"]
    assert {r.key for r in ac_runs()} <= {r.key for r in paper_runs()}  # the full report runs them
    out = run_paper(tmp_path, base=Config.from_flat(progress=False), trials=3, runs=runs, tuned=False,
                    log=lambda s: None)
    report = (tmp_path / "REPORT.md").read_text()
    section = report.split("## The authors' next step: actor-critic (Kimura & Kobayashi 1998)")[1].split("\n## ")[0]
    ac, sga = out["results"]["ac_c4"], out["results"]["sga_c4"]
    assert ac.curve.shape == (2, 3) and ac.run.learner == "ac"
    d, h = welch_ci(ac.final, sga.final)
    assert re.search(rf"^\| 4 cells \| 200 \| .* \| {re.escape(f'{d:+.3f} ± {h:.3f}')} \| ", section, flags=re.M)
    verdicts = re.findall(r"\*\*(holds|does not hold|inconclusive)\*\* \|$", section, flags=re.M)
    assert verdicts == [v.verdict for v in out["ac_verdicts"]] and len(verdicts) == 2
    assert (tmp_path / "ac_c4.png").is_file() and "![ac_c4](ac_c4.png)" in section
    c = Config().ac
    assert f"actor_lr {c.actor_lr:g}, critic_lr {c.critic_lr:g}, gamma {c.gamma:g}" in section  # the defaults run


ROOT = Path(__file__).resolve().parents[2]


def test_the_actor_critic_guide_quotes_the_committed_report_and_the_defaults() -> None:
    guide = (ROOT / "docs" / "guides" / "actor_critic.md").read_text()
    report = (ROOT / "reports" / "paper" / "REPORT.md").read_text()
    section = report.split("## The authors' next step")[1].split("\n## ")[0]
    rows = [line for line in guide.splitlines() if re.match(r"\| (4 cells|16 cells|64 cells|continuous input) \|", line)]
    assert len(rows) == len(AC_CONDITIONS)
    for row in rows:  # every column but the wall time, which changes from run to run
        assert row.rsplit("|", 2)[0] in section, row
    c = Config().ac
    for name in ("actor_lr", "critic_lr", "gamma", "actor_lambda", "critic_lambda"):
        assert re.search(rf"^\| `ac\.{name}` \| {getattr(c, name):g}(\.0)? \|", guide, flags=re.M), name
