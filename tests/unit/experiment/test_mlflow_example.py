"""examples/mlflow_callback.py, the guide's MLflow callback (docs/guides/callbacks.md): a run's
settings and records land in an MLflow file store, read back with MLflow's client."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from torchsga.experiment import Config, run

EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "mlflow_callback.py"


@pytest.mark.slow  # importing mlflow alone takes seconds
def test_the_mlflow_example_logs_the_settings_and_every_records_scalars(tmp_path, monkeypatch):
    mlflow = pytest.importorskip("mlflow")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", (tmp_path / "mlruns").as_uri())
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")  # MLflow 3 keeps the file store behind this switch
    spec = importlib.util.spec_from_file_location("mlflow_callback", EXAMPLE)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    config = Config.from_flat(env="aliased-cycle", trials=4, steps=600, log_interval=100, curve_bin=100,
                              summary_window=100, hist_interval=0, progress=False, threads=1, logdir=str(tmp_path),
                              run_name="ml")
    logger = example.MLflowLogger()
    result = run(config, callbacks=[logger])
    assert mlflow.active_run() is None  # ended
    client = mlflow.MlflowClient()
    got = client.get_run(logger.run.info.run_id)
    assert got.info.status == "FINISHED" and got.info.run_name == "ml"
    assert got.data.params == {k: str(v) for k, v in config.flat().items()}
    history = client.get_metric_history(got.info.run_id, "charts/mean_reward")
    assert [(m.step, m.value) for m in history] == [(r["step"], pytest.approx(r["charts/mean_reward"]))
                                                    for r in result.history]
    assert [a.path for a in client.list_artifacts(got.info.run_id)] == ["learning_curve.png"]
