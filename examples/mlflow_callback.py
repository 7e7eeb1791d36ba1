"""A run mirrored to MLflow by a callback of one's own: the settings as params, every record's scalars
as metrics at the record's step, the learning-curve figure as an artifact.

    pip install mlflow
    python examples/mlflow_callback.py   # then: mlflow ui
"""

import mlflow

from torchsga.experiment import Config, run
from torchsga.experiment.callbacks import Callback


class MLflowLogger(Callback):
    reads_runner = False  # reads only the records: the fused kernel may run many intervals per call

    def on_training_start(self, runner):
        name = self.loop.run_dir.name if self.loop.run_dir is not None else None
        self.run = mlflow.start_run(run_name=name)
        mlflow.log_params(self.loop.config.flat())

    def on_interval(self, runner, record):
        mlflow.log_metrics({k: v for k, v in record.items() if k != "step"}, step=int(record["step"]))

    def on_training_end(self, runner, result):  # result None: a signal or an error ended the run
        if result is not None and "learning_curve" in result.files:
            mlflow.log_artifact(str(result.files["learning_curve"]))
        mlflow.end_run("FINISHED" if result is not None else "KILLED")


if __name__ == "__main__":
    config = Config.from_flat(env="aliased-cycle", trials=20, steps=5_000, log_interval=250, progress=False)
    print(run(config, callbacks=[MLflowLogger()]).summary())
