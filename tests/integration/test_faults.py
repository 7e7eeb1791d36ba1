"""Faults a run must survive: signals, kill -9 after a time-based checkpoint, concurrent runs and
resumes of one folder, stale locks, a full disk (also inside torch's zip writer) or a file system
turned read-only at the checkpoint write, TensorBoard write failures; each resumed run equals the
uninterrupted one bit for bit, and TensorBoard shows each step once."""

import errno
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from torchsga.experiment import Config, RunInterrupted, load_checkpoint, run
from torchsga.cli import main
from torchsga.experiment.rundir import LOCK_NAME, RunFolderError
from torchsga.policies.artifacts import policy_info

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

ROOT = Path(__file__).resolve().parents[2]
TRAIN = ROOT / "train.py"
SMALL = ["--trials", "4", "--no-progress", "--curve-bin", "100", "--summary-window", "100", "--hist-interval", "0"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}  # the subprocesses: this tree, one thread

#: train.py, its TensorBoard events flushed at each record (as a long run's are within flush_secs),
#: killing itself with SIGKILL at the second record after its latest checkpoint
KILL_AFTER_CHECKPOINT = """
import os, runpy, signal, sys
import torchsga.experiment.loop as loop
from torchsga.logging.tensorboard import TensorBoardLogger
log = int(sys.argv[sys.argv.index("--log-interval") + 1])
saved, save, scalars = [], loop.save_checkpoint, TensorBoardLogger.scalars
def save_and_note(path, payload):
    save(path, payload)
    saved.append(payload["steps_done"])
def scalars_flushed(self, step, values):
    scalars(self, step, values)
    self.writer.flush()
    if saved and step >= saved[-1] + 2 * log:
        os.kill(os.getpid(), signal.SIGKILL)
loop.save_checkpoint, TensorBoardLogger.scalars = save_and_note, scalars_flushed
sys.argv[0] = sys.argv[1]
del sys.argv[1]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def _numbers_equal(a, b, where: str) -> None:
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _numbers_equal(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _numbers_equal(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def assert_same_run(a: Path, b: Path) -> None:
    """Two run folders hold bit-identical results: final checkpoints (weights, traces, RNGs, env,
    curve, episodes) and curve.csv."""
    ca, cb = load_checkpoint(a / "checkpoint.pt"), load_checkpoint(b / "checkpoint.pt")
    for key in ("step", "learner", "env", "obs", "curve", "episodes", "log_acc", "log_count", "fast"):
        _numbers_equal(ca[key], cb[key], key)
    assert (a / "curve.csv").read_bytes() == (b / "curve.csv").read_bytes()


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            out, err = proc.communicate(timeout=30)
            pytest.fail(f"{path} did not appear (exit {proc.returncode}): {err[-2000:]}")
        time.sleep(0.02)


def _popen(args: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd, env=ENV)


def test_sigkill_after_a_time_based_checkpoint_resumes_bit_identical_with_unique_tensorboard_steps(tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log = 1000
    args = [*SMALL, "--steps", "100000", "--log-interval", str(log), "--checkpoint-seconds", "0.05"]
    proc = subprocess.run([sys.executable, "-c", KILL_AFTER_CHECKPOINT, str(TRAIN), *args, "--logdir",
                           str(tmp_path / "cut"), "--run-name", "r"], capture_output=True, text=True, cwd=tmp_path,
                          env=ENV, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    run_dir = tmp_path / "cut" / "r"
    at = load_checkpoint(run_dir / "checkpoint.pt")["steps_done"]
    assert (run_dir / LOCK_NAME).exists()  # a kill -9 leaves its lock: the resume takes it over

    def steps_of(folder: Path) -> dict[str, list[int]]:
        acc = EventAccumulator(str(folder), size_guidance={"scalars": 0})
        acc.Reload()
        return {tag: [e.step for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}

    killed = steps_of(run_dir)
    assert max(killed["charts/mean_reward"]) >= at + 2 * log  # events after the checkpoint are on disk
    with pytest.warns(UserWarning, match=rf"took over the lock of process {proc_pid(run_dir)}"):
        assert main(["--resume", str(run_dir / "checkpoint.pt")]) == 0  # the suggested command, exactly
    assert main([*args, "--logdir", str(tmp_path / "full"), "--run-name", "r"]) == 0
    assert_same_run(tmp_path / "full" / "r", run_dir)
    assert not (run_dir / LOCK_NAME).exists()
    resumed, full = steps_of(run_dir), steps_of(tmp_path / "full" / "r")
    assert resumed.keys() == full.keys()
    for tag, s in resumed.items():  # each step once (the killed run's steps after its checkpoint purged), none lost
        assert s == full[tag], tag


def proc_pid(run_dir: Path) -> int:
    return int((run_dir / LOCK_NAME).read_text().split()[0])


def _tiny(tmp_path: Path, **kw) -> Config:
    return Config.from_flat(**{**dict(trials=2, steps=300, log_interval=100, curve_bin=100, summary_window=100,
                                      hist_interval=0, progress=False, logdir=str(tmp_path)), **kw})


def test_runs_started_together_with_one_default_name_get_folders_of_their_own(tmp_path, monkeypatch):
    import torchsga.experiment.callbacks.files as files

    monkeypatch.setattr(Config, "default_run_name", lambda self: "same")
    monkeypatch.setattr(files, "write_files", lambda *a: None)  # no figures: this is about the folders
    for attempt in range(3):
        logdir = tmp_path / str(attempt)
        barrier, results, errors = threading.Barrier(2), {}, []

        def start(seed: int) -> None:
            try:
                cfg = _tiny(logdir, seed=seed, steps=100)
                barrier.wait(timeout=30)
                results[seed] = run(cfg).run_dir
            except BaseException as e:  # noqa: BLE001 - reported below
                errors.append(e)

        threads = [threading.Thread(target=start, args=(seed,)) for seed in (1, 2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert not errors, errors
        assert sorted(p.name for p in logdir.iterdir()) == ["same", "same-2"]
        assert {results[1], results[2]} == {logdir / "same", logdir / "same-2"}
        for seed, folder in results.items():  # each folder holds one run, whole
            assert load_checkpoint(folder / "checkpoint.pt")["config"]["run"]["seed"] == seed
            assert len(list(folder.glob("events.out.tfevents*"))) == 1
            assert not (folder / LOCK_NAME).exists()


def test_sigterm_mid_run_saves_and_exits_143_a_second_resume_meanwhile_is_refused_and_resuming_is_bit_identical(
        tmp_path, capsys):
    common = dict(run_name="r", fast=True, log_interval=1000, checkpoint_seconds=0.2)
    first = run(_tiny(tmp_path, **common, steps=1000))
    ckpt = first.run_dir / "checkpoint.pt"
    before = ckpt.read_bytes()
    proc = _popen([sys.executable, str(TRAIN), "--resume", str(ckpt), "--steps", "50000000"], tmp_path)
    try:
        _wait_for(first.run_dir / LOCK_NAME, proc)
        assert proc_pid(first.run_dir) == proc.pid
        # a second process resuming the same checkpoint is refused, naming the first
        assert main(["--resume", str(ckpt), "--steps", "2000"]) == 2
        err = capsys.readouterr().err
        assert re.search(rf"Run folder {re.escape(str(first.run_dir))} is in use by process {proc.pid} on "
                         rf"{re.escape(socket.gethostname())}: wait for it to end, or stop it", err), err
        with pytest.raises(RunFolderError, match=rf"is in use by process {proc.pid}"):
            run(_tiny(tmp_path, **common, steps=2000, resume=str(ckpt)))
        # a new run of that name too, naming the process rather than suggesting --resume
        assert main(["--logdir", str(tmp_path), "--run-name", "r", "--steps", "100", "--trials", "2"]) == 2
        assert re.search(rf"Run folder \S+ is in use by process {proc.pid} on ", capsys.readouterr().err)
        deadline = time.monotonic() + 60
        while ckpt.read_bytes() == before and time.monotonic() < deadline:  # a time-based checkpoint: in its loop
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    m = re.search(r"interrupted by SIGTERM at step ([\d,]+); checkpoint saved to (\S+); resume with: "
                  r"python train\.py --resume (\S+)", err)
    assert m and m.group(2) == m.group(3) == str(ckpt), err
    at = int(m.group(1).replace(",", ""))
    assert load_checkpoint(ckpt)["steps_done"] == at and 1000 < at < 50_000_000  # mid-run, at a step boundary
    assert not (first.run_dir / LOCK_NAME).exists() and not list(first.run_dir.glob(".*.tmp"))
    steps = at + 2_500  # the resumed run goes on a little (--steps may change on resume)
    assert main(["--resume", str(ckpt), "--steps", str(steps)]) == 0
    full = run(_tiny(tmp_path / "full", **common, steps=steps))
    assert_same_run(full.run_dir, first.run_dir)


def test_a_stale_lock_of_a_dead_process_is_taken_over_and_a_live_ones_refused(tmp_path):
    first = run(_tiny(tmp_path, run_name="r"))
    lock = first.run_dir / LOCK_NAME
    dead = subprocess.Popen(["true"])
    dead.wait(timeout=30)  # reaped: its PID names no process
    lock.write_text(f"{dead.pid}\n{socket.gethostname()}\n")
    cfg = _tiny(tmp_path, run_name="r", steps=400, resume=str(first.run_dir / "checkpoint.pt"))
    with pytest.warns(UserWarning, match=rf"took over the lock of process {dead.pid} on .*no longer running"):
        assert run(cfg).runner.steps_done == 400
    assert not lock.exists()
    lock.write_text(f"{os.getppid()}\n{socket.gethostname()}\n")  # a live process (pytest's parent)
    with pytest.raises(RunFolderError, match=rf"in use by process {os.getppid()} on "):
        run(cfg.replace(steps=500))
    assert lock.read_text().startswith(f"{os.getppid()}\n")  # not ours to remove
    lock.write_text("")
    with pytest.raises(RunFolderError, match=rf"locked by {re.escape(str(lock))}, which names no process"):
        run(cfg.replace(steps=500))


def test_a_full_disk_at_the_checkpoint_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    import torchsga.experiment.checkpoint as checkpoint_module

    real_save, calls = torch.save, []

    def save_then_fill_the_disk(obj, f, *a, **kw):
        if not (isinstance(obj, dict) and obj.get("format") == checkpoint_module.FORMAT):
            return real_save(obj, f, *a, **kw)  # the policy file written before each checkpoint
        calls.append(1)
        if len(calls) == 1:
            return real_save(obj, f, *a, **kw)
        f.write(b"partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(checkpoint_module.torch, "save", save_then_fill_the_disk)
    with pytest.raises(OSError, match=r"Could not write the checkpoint (\S+checkpoint\.pt) \(No space left on device\); "
                                      r"the last checkpoint, \1, is intact") as info:
        run(_tiny(tmp_path, run_name="r", checkpoint_interval=100))
    assert info.value.errno == errno.ENOSPC
    monkeypatch.undo()
    folder = tmp_path / "r"
    assert load_checkpoint(folder / "checkpoint.pt")["steps_done"] == 100  # the one before the full disk
    assert policy_info(folder / "policy.pt")["step"] == 100  # the policy of the intact checkpoint
    assert not list(folder.glob(".*tmp")) and not (folder / LOCK_NAME).exists()


def test_a_failed_policy_write_warns_and_keeps_the_checkpoint_and_the_previous_policy(tmp_path, monkeypatch):
    import torchsga.policies.artifacts as artifacts

    real_save, calls = torch.save, []

    def fill_the_disk_at_the_second_policy(obj, f, *a, **kw):
        if isinstance(obj, dict) and obj.get("format") == artifacts.FORMAT:
            calls.append(1)
            if len(calls) == 2:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_save(obj, f, *a, **kw)

    monkeypatch.setattr(artifacts.torch, "save", fill_the_disk_at_the_second_policy)
    with pytest.warns(UserWarning, match=r"policy\.pt not written at step 200 .*No space left on device"):
        run(_tiny(tmp_path, run_name="r", checkpoint_interval=100))
    monkeypatch.undo()
    folder = tmp_path / "r"
    assert load_checkpoint(folder / "checkpoint.pt")["steps_done"] == 300  # the run went on and ended
    assert len(calls) >= 3 and policy_info(folder / "policy.pt")["step"] == 300  # written again at the end


def test_a_folder_left_without_a_checkpoint_says_so_and_the_suggested_command_works(tmp_path, capsys):
    crashed = tmp_path / "r"
    crashed.mkdir()
    (crashed / "events.out.tfevents.0.host").write_bytes(b"")  # what a crash before the first checkpoint leaves
    base = ["--logdir", str(tmp_path), "--run-name", "r", "--trials", "2", "--steps", "200", "--no-progress"]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert re.search(rf"Run folder {re.escape(str(crashed))} already exists and holds no checkpoint .*remove the "
                     rf"folder \(rm -r {re.escape(str(crashed))}\)", err), err
    assert "--resume" not in err
    ok = tmp_path / "ok"
    assert main([*base[:3], "ok", *base[4:]]) == 0
    assert main([*base[:3], "ok", *base[4:]]) == 2
    m = re.search(r"or --resume (\S+)", capsys.readouterr().err)
    assert m and Path(m.group(1)) == ok / "checkpoint.pt"
    assert main(["--resume", m.group(1), "--steps", "300"]) == 0  # the suggested command works
    assert load_checkpoint(ok / "checkpoint.pt")["steps_done"] == 300


@pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="no SIGHUP on this platform")
def test_sighup_and_a_second_signal_in_process_and_handlers_restored(tmp_path):
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    seen = {}

    def hang_up(runner, rec):
        seen.update({s: signal.getsignal(s) for s in before})
        if runner.steps_done == 100:
            os.kill(os.getpid(), signal.SIGHUP)  # honoured at the next step boundary

    with pytest.raises(RunInterrupted, match=r"interrupted by SIGHUP at step 100; checkpoint saved to") as info:
        run(_tiny(tmp_path, run_name="hup"), on_interval=hang_up)
    assert info.value.exit_status == 129 and info.value.saved
    assert load_checkpoint(info.value.checkpoint)["steps_done"] == 100
    assert all(seen[s] != before[s] for s in before)  # run()'s handlers during the run
    assert {s: signal.getsignal(s) for s in before} == before  # and the caller's after it

    def terminate_twice(runner, rec):
        if runner.steps_done == 200:
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)  # the second: at once, nothing saved

    resume = _tiny(tmp_path, resume=str(info.value.checkpoint))
    with pytest.raises(RunInterrupted, match=r"interrupted by SIGTERM and at once by a second signal at step 200: no "
                                             r"checkpoint saved; the last checkpoint is ") as info2:
        run(resume, on_interval=terminate_twice)
    assert info2.value.exit_status == 143 and not info2.value.saved
    assert load_checkpoint(info2.value.checkpoint)["steps_done"] == 100  # untouched
    assert not (tmp_path / "hup" / LOCK_NAME).exists()
    assert {s: signal.getsignal(s) for s in before} == before
    with pytest.raises(RunInterrupted, match=r"interrupted by SIGTERM at step 200: no checkpoint saved$"):
        run(resume.replace(resume=""), log=False, on_interval=lambda r, rec: r.steps_done == 200 and os.kill(
            os.getpid(), signal.SIGTERM))


class _FillingDisk:
    """A file whose disk is full after ``room`` more bytes: a write beyond raises ENOSPC, as write(2) does."""

    def __init__(self, fh, room: int) -> None:
        self.fh, self.room = fh, room

    def write(self, data) -> int:
        n = memoryview(data).nbytes
        if n > self.room:
            self.room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= n
        return self.fh.write(data)

    def __getattr__(self, name):
        return getattr(self.fh, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.fh.close()


CKPT_ARGS = ["--trials", "2", "--steps", "300", "--checkpoint-interval", "100", "--log-interval", "100", "--curve-bin",
             "100", "--summary-window", "100", "--hist-interval", "0", "--no-progress"]


def _files_opened_by_checkpoints(monkeypatch, after_first):
    """Checkpoint files open as usual the first time, then through ``after_first(path, mode)``."""
    import builtins

    import torchsga._atomic as atomic_module  # the one writer of every file, checkpoints among them

    opened = []

    def opener(path, mode="r", *args, **kwargs):
        if ".checkpoint.pt." not in Path(path).name:  # another file (the run's lock, its CSVs)
            return builtins.open(path, mode, *args, **kwargs)
        opened.append(path)
        return builtins.open(path, mode, *args, **kwargs) if len(opened) == 1 else after_first(path, mode)

    monkeypatch.setattr(atomic_module, "open", opener, raising=False)


def test_a_disk_filling_inside_torchs_zip_writer_is_one_clear_error_and_the_run_resumes(tmp_path, capsys, monkeypatch):
    import builtins

    # torch's zip writer turns the write's OSError into "unexpected pos ...": the error must still say what happened
    _files_opened_by_checkpoints(monkeypatch, lambda path, mode: _FillingDisk(builtins.open(path, mode), room=64))
    assert main(["--logdir", str(tmp_path), "--run-name", "r", *CKPT_ARGS]) == 2
    err = capsys.readouterr().err
    ckpt = re.escape(str(tmp_path / "r" / "checkpoint.pt"))
    assert re.fullmatch(rf"train\.py: error: Could not write the checkpoint {ckpt} \(No space left on device\); the last "
                        rf"checkpoint, {ckpt}, is intact; once the folder can be written again, resume with: "
                        rf"python train\.py --resume {ckpt}\n", err), err
    monkeypatch.undo()
    folder = tmp_path / "r"
    assert load_checkpoint(folder / "checkpoint.pt")["steps_done"] == 100
    assert not list(folder.glob(".*tmp")) and not (folder / LOCK_NAME).exists()
    assert main(["--resume", str(folder / "checkpoint.pt"), "--no-progress"]) == 0
    assert load_checkpoint(folder / "checkpoint.pt")["steps_done"] == 300


def test_a_file_system_turned_read_only_mid_run_is_one_clear_error_and_the_run_resumes(tmp_path, capsys, monkeypatch):
    from tensorboard.summary.writer.record_writer import RecordWriter

    read_only = []

    def erofs(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    def remount_read_only(path, mode):
        read_only.append(True)  # from now on, nothing under tmp_path can be written or removed
        erofs()

    real_write, real_unlink = RecordWriter.write, Path.unlink
    monkeypatch.setattr(RecordWriter, "write", lambda self, data: erofs() if read_only else real_write(self, data))
    monkeypatch.setattr(Path, "unlink", lambda self, missing_ok=False: erofs() if read_only and tmp_path in self.parents
                        else real_unlink(self, missing_ok=missing_ok))
    _files_opened_by_checkpoints(monkeypatch, remount_read_only)
    with pytest.warns(UserWarning) as warned:
        assert main(["--logdir", str(tmp_path), "--run-name", "r", *CKPT_ARGS]) == 2
    err = capsys.readouterr().err
    ckpt = tmp_path / "r" / "checkpoint.pt"
    assert re.fullmatch(rf"train\.py: error: Could not write the checkpoint {re.escape(str(ckpt))} \(Read-only file "
                        rf"system\); the last checkpoint, .*, is intact; once the folder can be written again, resume "
                        rf"with: .*\n", err), err
    messages = [str(w.message) for w in warned]  # reported, not raised: the lock that stays, TensorBoard if it wrote
    assert all("Read-only file system" in m for m in messages), messages
    assert any(re.match(r"torchsga: could not remove the run lock .*the next run in this folder takes it over", m)
               for m in messages), messages
    monkeypatch.undo()  # the file system is writable again, and the process that held the lock has ended:
    (tmp_path / "r" / LOCK_NAME).unlink()
    assert load_checkpoint(ckpt)["steps_done"] == 100
    assert main(["--resume", str(ckpt), "--no-progress"]) == 0
    assert load_checkpoint(ckpt)["steps_done"] == 300


def test_tensorboard_write_failures_are_reported_once_and_the_run_finishes(tmp_path, monkeypatch):
    from tensorboard.summary.writer.record_writer import RecordWriter

    real_write, writes, thread_errors = RecordWriter.write, [], []

    def fill_the_disk_after_five(self, data):
        writes.append(1)
        if len(writes) > 5:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(self, data)

    monkeypatch.setattr(RecordWriter, "write", fill_the_disk_after_five)
    monkeypatch.setattr(threading, "excepthook", thread_errors.append)
    with pytest.warns(UserWarning, match=r"TensorBoard events could not be written to \S+ \(OSError: \[Errno 28\] No "
                                         r"space left on device\): TensorBoard logging stops here; the run goes on") as w:
        result = run(_tiny(tmp_path, run_name="tb", checkpoint_interval=100))
    assert len([x for x in w if "TensorBoard" in str(x.message)]) == 1
    assert not thread_errors  # the writer's thread did not die with a traceback on the terminal
    assert result.runner.steps_done == 300 and (tmp_path / "tb" / "curve.csv").is_file()
    assert load_checkpoint(tmp_path / "tb" / "checkpoint.pt")["steps_done"] == 300


# ---- diverging weights --------------------------------------------------------------------------------
def test_weights_turned_nan_stop_the_run_naming_step_and_step_size_and_keep_the_last_good_checkpoint(tmp_path):
    from torchsga.experiment import RunDiverged

    def poison(runner, rec):  # as an overflowing update would leave them: one trial's weight NaN
        if runner.steps_done == 250:
            runner.learner.policy.weight.data[1, 0, 0] = float("nan")

    cfg = _tiny(tmp_path, trials=4, steps=600, log_interval=50, checkpoint_interval=100, run_name="nan")
    before = torch.get_num_threads()
    torch.set_num_threads(2)  # not run()'s own choice here (one thread for 4 trials): a missed restore shows
    threads = torch.get_num_threads()
    with pytest.raises(RunDiverged, match=r"^the run diverged by step 300: the learner's weights \(linear\.weight\) "
                                          r"are NaN, .*lower the step size sga\.lr \(--lr; now 0\.4\) .*the last good "
                                          r"checkpoint, .*checkpoint\.pt, is kept$") as info:
        run(cfg, on_interval=poison)
    assert (info.value.step, info.value.parameters, info.value.setting) == (300, ["linear.weight"],
                                                                            "sga.lr (--lr; now 0.4)")
    ckpt = torch.load(info.value.checkpoint, weights_only=True)
    assert ckpt["steps_done"] == 200  # the checkpoint due at 300 was not written over it
    assert all(torch.isfinite(t).all() for t in ckpt["learner"]["policy"].values())
    assert torch.get_num_threads() == threads  # restored on the error too
    torch.set_num_threads(before)


def test_cartpole_with_a_huge_lr_exits_2_naming_the_lr_and_its_checkpoint_is_finite(tmp_path, capsys):
    pytest.importorskip("gymnasium")
    code = main(["--env", "CartPole-v1", "--lr", "1e30", "--steps", "3000", "--checkpoint-interval", "64",
                 "--logdir", str(tmp_path), "--run-name", "big", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert re.fullmatch(r"train\.py: error: the run diverged by step [\d,]+: the learner's weights \(net\.0\.weight.*\) "
                        r"are NaN, infinite or too large to square in their dtype; lower the step size sga\.lr "
                        r"\(--lr; now 1e\+30\) and start again; the last good checkpoint, \S+checkpoint\.pt, is kept\n",
                        err), err
    assert "histogram" not in err and "Traceback" not in err
    ckpt = torch.load(tmp_path / "big" / "checkpoint.pt", weights_only=True)
    weights = ckpt["learner"]["policy"].values()
    assert all(torch.isfinite(w).all() and w.abs().max() < 1e3 for w in weights)  # the weights before the jump


def test_histograms_take_nan_inf_and_huge_weights(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torchsga.logging import TensorBoardLogger

    logger = TensorBoardLogger(tmp_path)
    w = torch.tensor([[1e30, -2e30, float("nan")], [float("inf"), 3e30, 0.5]], dtype=torch.float64)
    logger.histograms(7, {"weights/w": w, "weights/none": torch.full((2, 2), float("nan")),
                          "weights/same": torch.ones(3)})
    logger.close()
    acc = EventAccumulator(str(tmp_path), size_guidance={"histograms": 0, "scalars": 0})
    acc.Reload()
    h = acc.Histograms("weights/w")[0].histogram_value
    assert (h.min, h.max, h.num, h.sum) == (-2e30, 3e30, 4, pytest.approx(2e30 + 0.5))
    assert sum(h.bucket) == 4 and h.bucket_limit[0] == -2e30 and h.bucket_limit[-1] == 3e30
    assert acc.Histograms("weights/same")[0].histogram_value.num == 3
    assert "weights/none" not in acc.Tags()["histograms"]  # nothing finite: no histogram, its count instead
    assert [(e.step, e.value) for e in acc.Scalars("weights/w_nonfinite")] == [(7, 2.0)]
    assert [(e.step, e.value) for e in acc.Scalars("weights/none_nonfinite")] == [(7, 4.0)]
