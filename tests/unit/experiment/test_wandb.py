"""``--track``: a run mirrored to Weights & Biases in W&B's offline mode (no network), read back from
the run's ``.wandb`` file; the error without wandb; the contract (finish on an interrupt, the
caller's own run left open, only the primary process, the environment left as it was) on a stand-in
module."""

from __future__ import annotations

import json
import os
import struct
import sys
import types
from pathlib import Path

import pytest

from torchsga.cli import main
from torchsga.experiment import Config, ConfigError, RunInterrupted, run
from torchsga.experiment.callbacks import Callback, WandbTracker, builtin_callbacks
from torchsga.experiment.callbacks.wandb import WandbError, WandbMissing

SMALL = dict(env="aliased-cycle", trials=4, steps=600, log_interval=100, curve_bin=100, summary_window=100,
             hist_interval=0, progress=False, threads=1)


def wandb_records(path: Path) -> list:
    """The records of a ``.wandb`` file (W&B's transaction log: a 7-byte header, then LevelDB-log
    chunks in 32 KiB blocks, each record a ``wandb_internal_pb2.Record``)."""
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    assert data[:7] == b":W&B\xe1\xbe\x00"  # W&B's magic and the format's version 0
    block, pos, parts, out = 32768, 7, b"", []
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a chunk header is padding
            pos += block - pos % block
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        parts += data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # a full record, or the last chunk of one
            record = wandb_internal_pb2.Record()
            record.ParseFromString(parts)
            out.append(record)
            parts = b""
    return out


def _key(item) -> str:
    return item.key or "/".join(item.nested_key)


class WriteVideo(Callback):
    """Puts an .mp4 into the run folder's videos/ (as --experiment watch does), for the tracker to find."""

    def on_training_start(self, runner):
        (self.loop.run_dir / "videos").mkdir()
        (self.loop.run_dir / "videos" / "clip.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42")


@pytest.mark.slow  # W&B's service process starts: about 3-7 s
def test_track_offline_leaves_a_run_with_the_records_config_figure_events_and_video(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    import wandb

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wandb_dir"))
    monkeypatch.setenv("WANDB_SILENT", "true")
    import torch._dynamo  # noqa: F401  (torch sets TORCHINDUCTOR_CACHE_DIR when it first imports it)

    environ = dict(os.environ)
    config = Config.from_flat(**SMALL, logdir=str(tmp_path), run_name="tracked", track=True,
                              wandb_project="torchsga-tests")
    result = run(config, callbacks=[WriteVideo()])
    assert wandb.run is None and dict(os.environ) == environ  # nothing left open, no variable changed
    run_dir = tmp_path / "tracked"
    (offline,) = (run_dir / "wandb").glob("offline-run-*")  # in the run folder, not WANDB_DIR
    (log,) = offline.glob("run-*.wandb")
    records = wandb_records(log)
    kinds = [r.WhichOneof("record_type") for r in records]
    (header,) = [r.run for r in records if r.WhichOneof("record_type") == "run"]
    assert header.display_name == "tracked" and header.project == "torchsga-tests"
    logged = {_key(i): json.loads(i.value_json) for i in header.config.update}
    assert {k: logged[k] for k in config.flat()} == config.flat()  # the run's settings, dotted names
    # every record's scalars at its step, equal to the run's records
    rows = {r.history.step.num: {_key(i): json.loads(i.value_json) for i in r.history.item}
            for r in records if r.WhichOneof("record_type") == "history"}
    assert sorted(rows) == [rec["step"] for rec in result.history] == list(range(100, 601, 100))
    for rec in result.history:
        assert {k: rows[rec["step"]][k] for k in rec if k != "step"} == pytest.approx(
            {k: v for k, v in rec.items() if k != "step"}, rel=1e-12)
    assert rows[600]["charts/learning_curve/_type"] == "image-file"  # the figure, at the last step
    assert rows[600]["videos/clip/_type"] == "video-file"
    summary = {_key(u): json.loads(u.value_json) for r in records if r.WhichOneof("record_type") == "summary"
               for u in r.summary.update}
    assert summary["final/mean_reward"] == pytest.approx(result.final_mean, rel=1e-12)
    assert summary["final/mean_reward_ci95"] == pytest.approx(result.final_ci, rel=1e-12)
    files = {f.path for r in records if r.WhichOneof("record_type") == "files" for f in r.files.files}
    events = {p.name for p in run_dir.glob("events.out.tfevents.*")}
    assert events and events <= files  # the TensorBoard events, saved with the run
    for name in events:  # copied into the W&B run (a link would break when the run folder moves)
        copy = offline / "files" / name
        assert not copy.is_symlink() and copy.read_bytes() == (run_dir / name).read_bytes()
    assert any(f.startswith("media/images/charts/learning_curve") for f in files)
    assert any(f.startswith("media/videos/videos/clip") for f in files)
    assert kinds[-1] == "exit" and records[-1].exit.exit_code == 0


def test_without_wandb_track_is_an_error_naming_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb raises ImportError
    with pytest.raises(WandbMissing, match=r'not installed: pip install "torchsga\[track\]"') as err:
        run(Config.from_flat(**SMALL, track=True), log=False)
    assert isinstance(err.value, ImportError) and isinstance(err.value, ConfigError)
    assert main(["--env", "aliased-cycle", "--trials", "2", "--steps", "200", "--no-progress", "--logdir",
                 str(tmp_path), "--run-name", "b", "--track"]) == 2
    assert 'error: --track mirrors the run to Weights & Biases, which is not installed: pip install "torchsga[track]"' \
        in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"Invalid wandb_project value: 'p' \(a --track setting"):
        Config.from_flat(wandb_project="p")
    with pytest.raises(ValueError, match=r"Invalid project value: ''"):
        WandbTracker(project="")


class FakeRun:
    def __init__(self, calls, folder=None):
        self.calls, self.summary, self.config = calls, {}, types.SimpleNamespace(update=self._config)
        self.dir = folder

    def _config(self, settings, allow_val_change=False):
        self.calls.append(("config", len(settings)))

    def log(self, values, step):
        self.calls.append(("log", step))

    def save(self, *args, **kwargs):
        self.calls.append(("save",))

    def finish(self, exit_code=0):
        self.calls.append(("finish", exit_code))


def fake_wandb(monkeypatch, active=None):
    """A stand-in ``wandb`` module whose init sets a variable, as wandb's service does."""
    calls = []
    module = types.ModuleType("wandb")
    module.run = active

    def init(**kwargs):
        calls.append(("init", kwargs.get("name"), kwargs.get("dir")))
        calls.append(("resume", kwargs.get("id"), kwargs.get("resume")))
        calls.append(("mode", kwargs.get("mode"), kwargs.get("project")))
        os.environ["WANDB_FAKE_SERVICE"] = "1"
        folder = Path(kwargs["dir"]) / "fake-wandb-files" if kwargs.get("dir") else None
        if folder is not None:
            folder.mkdir(exist_ok=True)
        return FakeRun(calls, str(folder) if folder is not None else None)

    module.init, module.Image, module.Video = init, lambda *a, **k: a, lambda *a, **k: a
    module.errors = types.SimpleNamespace(Error=type("Error", (Exception,), {}))
    monkeypatch.setitem(sys.modules, "wandb", module)
    return calls


class Interrupt(Callback):
    def on_interval(self, runner, record):
        if record["step"] == 300:
            raise KeyboardInterrupt


def test_an_interrupted_run_finishes_its_wandb_run_with_the_signals_status(monkeypatch):
    calls = fake_wandb(monkeypatch)
    # read at each run: W&B itself reads its variables once per process, when it is first used
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_PROJECT", "from-env")
    with pytest.raises(RunInterrupted):
        run(Config.from_flat(**SMALL, track=True), log=False, callbacks=[Interrupt()])
    assert calls[0] == ("init", None, None)  # no run folder: W&B's own name and folder
    assert ("mode", "offline", "from-env") in calls
    assert [c[1] for c in calls if c[0] == "log"] == [100, 200, 300]
    assert calls[-1] == ("finish", 130)  # 128 + SIGINT, as the process's exit status
    assert "WANDB_FAKE_SERVICE" not in os.environ


def test_a_callers_own_wandb_run_is_logged_into_and_left_open(monkeypatch):
    calls = []
    fake_wandb(monkeypatch, active=FakeRun(calls))
    run(Config.from_flat(**SMALL), log=False, callbacks=[WandbTracker()])
    assert calls[0] == ("config", len(Config().flat()))
    assert [c[1] for c in calls if c[0] == "log"][:6] == [100, 200, 300, 400, 500, 600]
    assert not any(c[0] == "finish" for c in calls)


def test_a_run_that_wandb_refuses_to_start_is_an_error_saying_how_to_log_in_or_go_offline(monkeypatch):
    fake_wandb(monkeypatch)
    wandb = sys.modules["wandb"]

    class Error(Exception):
        pass

    def init(**kwargs):
        os.environ["WANDB_FAKE_SERVICE"] = "1"
        raise Error("No API key configured. Use `wandb login` to log in.")

    wandb.errors, wandb.init = types.SimpleNamespace(Error=Error), init
    with pytest.raises(WandbError, match=r"W&B could not start a run \(Error: No API key configured.*wandb login.*"
                                         r"WANDB_MODE=offline"):
        run(Config.from_flat(**SMALL, track=True), log=False)
    assert "WANDB_FAKE_SERVICE" not in os.environ


def test_a_resumed_run_goes_on_in_the_wandb_run_of_its_first_part(tmp_path, monkeypatch):
    calls = fake_wandb(monkeypatch)
    first = run(Config.from_flat(**{**SMALL, "steps": 300}, logdir=str(tmp_path), run_name="r", track=True))
    assert ("resume", None, None) in calls  # a new run: a new W&B run
    folders = tmp_path / "r" / "wandb"  # the folders wandb.init makes, the latest part's last
    for name in ("offline-run-20261222_050000-abc123", "offline-run-20261222_060000-def456",
                 "offline-run-20261222_060000-def456-1", "run-nodate-xyz", "offline-run-20261222_070000-Bad!"):
        (folders / name).mkdir(parents=True)
    calls.clear()
    run(Config.from_flat(**SMALL, logdir=str(tmp_path), resume=str(first.files["checkpoint"]), track=True))
    assert calls[:2] == [("init", "r", str(tmp_path / "r")), ("resume", "def456", "allow")]
    assert [c[1] for c in calls if c[0] == "log"][:3] == [400, 500, 600]  # its steps follow the first part's


def test_only_the_primary_process_tracks():
    config = Config.from_flat(**SMALL, track=True)
    assert any(isinstance(cb, WandbTracker) for cb in builtin_callbacks(config, True, primary=True))
    assert not any(isinstance(cb, WandbTracker) for cb in builtin_callbacks(config, True, primary=False))
    assert not any(isinstance(cb, WandbTracker) for cb in builtin_callbacks(Config.from_flat(**SMALL), True))
    tracker = WandbTracker()
    tracker.on_training_start(types.SimpleNamespace(primary=False))  # a rank other than 0: wandb not even imported
    assert tracker.run is None


class SetsAVariable(Callback):
    """A user's callback that sets one variable and changes another during the run."""

    def on_interval(self, runner, record):
        if record["step"] == 200:
            os.environ["TORCHSGA_TEST_SET_MID_RUN"] = "mine"
            os.environ["TORCHSGA_TEST_CHANGED_MID_RUN"] = "after"


def test_the_tracker_undoes_only_what_wandb_set_in_the_environment(monkeypatch):
    fake_wandb(monkeypatch)
    monkeypatch.delenv("TORCHSGA_TEST_SET_MID_RUN", raising=False)  # restored after the test
    monkeypatch.setenv("TORCHSGA_TEST_CHANGED_MID_RUN", "before")
    run(Config.from_flat(**SMALL, track=True), log=False, callbacks=[SetsAVariable()])
    assert "WANDB_FAKE_SERVICE" not in os.environ  # wandb.init's own variable is gone
    assert os.environ.get("TORCHSGA_TEST_SET_MID_RUN") == "mine"  # the user's are kept
    assert os.environ.get("TORCHSGA_TEST_CHANGED_MID_RUN") == "after"
