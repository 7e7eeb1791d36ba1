"""``train.py --experiment export``, in process through torchsga.cli.main: the exported file is
written into the run folder and checked against torch."""

import re

import pytest
import torch

from torchsga.cli import main
from torchsga.experiment import Config, run
from torchsga.policies.artifacts import load_policy
from torchsga.policies.export import DistributionParameters


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    run(Config.from_flat(trials=3, kernel="general", steps=200, log_interval=100, curve_bin=100, summary_window=100, hist_interval=0,
                         progress=False, logdir=str(root), run_name="r"))
    return root / "r"


def test_torchscript_export_of_a_trials_run(run_dir, capsys):
    assert main(["--experiment", "export", "--export-run", str(run_dir), "--export-format", "torchscript"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"wrote .*policy\.ts \(BernoulliPolicy -> logits\); max \|torch.jit.load - torch\| = 0 on 7", out)
    policy, obs = load_policy(run_dir), torch.eye(16)[torch.tensor([[0, 5], [3, 3], [15, 1]])]  # [K=3, B=2, cells]
    got = torch.jit.load(str(run_dir / "policy.ts"))(obs)
    assert torch.equal(got[0], DistributionParameters(policy)(obs)[0])


@pytest.mark.slow  # torch.onnx.export: a few seconds
def test_onnx_export_of_one_trial(run_dir, capsys):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    assert main(["--experiment", "export", "--export-run", str(run_dir / "checkpoint.pt"), "--export-trial", "2"]) == 0
    out = capsys.readouterr().out
    m = re.search(r"wrote .*policy\.trial2\.onnx .*max \|onnxruntime - torch\| = (\S+) on 7 observations", out)
    assert m and float(m.group(1)) <= 1e-5, out
    assert (run_dir / "policy.trial2.onnx").is_file()


def test_bad_calls_exit_2_naming_what_is_missing(tmp_path, run_dir, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--experiment", "export"])
    assert e.value.code == 2 and "--experiment export needs --export-run RUN_DIR" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--experiment", "export", "--export-run", str(tmp_path)])
    assert e.value.code == 2 and "No policy file in the run folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--experiment", "export", "--export-run", str(run_dir), "--export-trial", "3"])
    assert e.value.code == 2 and "Invalid trial value: 3 (expected an int in [0, 3)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--experiment", "export", "--export-run", str(run_dir), "--steps", "10"])
    assert e.value.code == 2 and "takes its settings from the run's policy file: remove --steps" in capsys.readouterr().err
