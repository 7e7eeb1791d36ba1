"""``train.py --experiment watch``: a trained run's policy plays its env; the crawler's gait as a GIF,
a Gymnasium task's episodes as MP4s, and the refusals."""

from __future__ import annotations

import csv
import re
import shutil

import pytest
import torch

from torchsga.cli import main
from torchsga.envs import Crawler
from torchsga.envs.crawler import scripted_gait
from torchsga.envs.plotting import animate_gait, record_trajectory
from torchsga.experiment import Config, run
from torchsga.experiment.callbacks import Evaluate
from torchsga.studies.watch.study import watch

pytestmark = pytest.mark.usefixtures("one_intra_op_thread")

EPISODE = re.compile(r"^episode (\d+): return (-?[0-9.e+-]+), length (\d+)", flags=re.M)


@pytest.fixture(scope="module")
def crawler_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("watch_runs")
    run(Config.from_flat(trials=3, steps=200, logdir=str(folder), run_name="crawler", progress=False, hist_interval=0,
                         threads=1, eval_every=200, eval_episodes=1, eval_steps=12))
    return folder / "crawler"


def _watch(capsys, *args):
    assert main(["--experiment", "watch", *args]) == 0
    return capsys.readouterr().out


@pytest.mark.slow  # the module's crawler run writes its folder (TensorBoard events, figures)
def test_watch_on_a_crawler_run_prints_its_episodes_and_draws_the_episode_it_played(crawler_run, capsys):
    out = _watch(capsys, "--run", str(crawler_run), "--trial", "2", "--episodes", "2", "--eval-steps", "12",
                 "--frames", "12", "--deterministic")
    episodes = EPISODE.findall(out)
    assert [(int(i), int(n)) for i, _, n in episodes] == [(1, 12), (2, 12)]  # cut at --eval-steps
    assert "trial 2, most probable actions" in out
    moved = float(re.search(r"gait_trial2\.gif \(12 steps, body moved ([+-][0-9.]+)\)", out).group(1))
    assert moved == pytest.approx(float(episodes[0][1]), abs=0.06)  # the crawler's reward is the body's move
    from PIL import Image

    with Image.open(crawler_run / "gait_trial2.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames == 13  # the start and 12 steps
    assert _watch(capsys, "--run", str(crawler_run), "--trial", "2", "--episodes", "2", "--eval-steps", "12",
                  "--frames", "12", "--deterministic") == out  # the seeds are the run's: the same episodes again


@pytest.mark.slow  # shares the module's crawler run
@pytest.mark.parametrize("deterministic", [False, True])
def test_watch_plays_the_episode_the_runs_evaluation_played_on_each_trial(crawler_run, tmp_path, deterministic):
    """The run evaluated its final policy at step 200 (one episode of 12 steps per trial): watching
    each trial's policy.pt plays that trial's episode again, so the mean over trials is eval.csv's."""
    crawler_run = shutil.copytree(crawler_run, tmp_path / "crawler")  # watch writes its GIFs there
    with open(crawler_run / "eval.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["step"] for r in rows] == ["200"]
    if deterministic:  # the run evaluated sampling: replay the step-200 evaluation greedily to compare
        cfg = Config.from_flat(trials=3, steps=200, progress=False, hist_interval=0, threads=1)
        ev = Evaluate(every=200, episodes=1, steps=12, deterministic=True)
        run(cfg, log=False, callbacks=[ev])
        expected = ev.records[0]["mean_return"]
    else:
        expected = float(rows[0]["mean_return"])
    returns = [float(watch(crawler_run, episodes=1, trial=k, horizon=12, deterministic=deterministic,
                           frames=1, log=lambda line: None)["result"].returns[0, 0]) for k in range(3)]
    assert sum(returns) / 3 == pytest.approx(expected, rel=1e-6, abs=1e-9)


def test_animate_gait_checks_the_path_before_drawing_a_frame(tmp_path, monkeypatch):
    import torchsga.envs.plotting as plotting

    def no_drawing(*args, **kwargs):
        raise AssertionError("a frame was drawn")

    monkeypatch.setattr(plotting, "gait_frames", no_drawing)
    thetas, xs = torch.zeros(3, 2, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"Invalid path value: .*gait\.mp4.*expected a \.gif file"):
        animate_gait(Crawler(1).params, thetas, xs, tmp_path / "gait.mp4")
    assert list(tmp_path.iterdir()) == []


def test_animate_gait_writes_a_gif_of_every_state(tmp_path):
    from PIL import Image

    env = Crawler(1, seed=0, dtype=torch.float64)
    env.reset()
    thetas, xs = record_trajectory(env, lambda obs, e: scripted_gait(e.theta), 3)
    path = animate_gait(env.params, thetas, xs, tmp_path / "gait.gif", fps=4)
    with Image.open(path) as gif:
        assert gif.n_frames == 4 and gif.info["duration"] == 250 and gif.info["loop"] == 0
        first = gif.convert("RGB").tobytes()
        gif.seek(3)
        assert gif.convert("RGB").tobytes() != first  # the robot moved
    assert [p.name for p in tmp_path.iterdir()] == ["gait.gif"]  # written through a temporary file, renamed
    with pytest.raises(ValueError, match=r"Invalid path value: .*expected a \.gif file"):
        animate_gait(env.params, thetas, xs, tmp_path / "gait.mp4")
    with pytest.raises(ValueError, match=r"Invalid trajectory"):
        animate_gait(env.params, thetas[:, :1], xs, tmp_path / "bad.gif")


@pytest.mark.slow  # shares the module's crawler run
def test_watch_refuses_what_it_cannot_do(crawler_run, capsys):
    for args, message in [
        ([], r"--experiment watch needs --run RUN_DIR"),
        (["--run", str(crawler_run), "--trial", "3"], r"Invalid trial value: 3 \(expected an int in \[0, 3\)"),
        (["--run", str(crawler_run), "--video"], r"Invalid video value: True \(videos are of Gymnasium tasks"),
        (["--run", str(crawler_run), "--lr", "0.1"], r"takes the run's own settings: --lr would not be used"),
        (["--run", str(crawler_run.parent / "missing")], r"Policy file not found"),
        (["--run", str(crawler_run), "--env", "aliased-cycle"],
         r"Invalid env value: 'aliased-cycle' \(policy file .* was trained on env 'crawler'"),
    ]:
        with pytest.raises(SystemExit) as e:
            main(["--experiment", "watch", *args])
        assert e.value.code == 2
        assert re.search(message, capsys.readouterr().err), args


@pytest.mark.slow  # a CartPole run, then rendering and encoding two episodes
def test_watch_video_writes_an_mp4_per_episode_into_the_run_folder(tmp_path, capsys):
    pytest.importorskip("moviepy")
    pytest.importorskip("pygame")
    run(Config.for_env("CartPole-v1", steps=256, num_envs=4, logdir=str(tmp_path), run_name="cartpole",
                       progress=False, hist_interval=0, log_interval=64))
    out = _watch(capsys, "--run", str(tmp_path / "cartpole"), "--episodes", "2", "--video")
    episodes = EPISODE.findall(out)
    videos = sorted((tmp_path / "cartpole" / "videos").glob("*.mp4"))
    assert [p.name for p in videos] == ["watch-step256-episode-0.mp4", "watch-step256-episode-1.mp4"]
    assert len(episodes) == 2 and all(p.stat().st_size > 1_000 for p in videos)
    assert not list((tmp_path / "cartpole").glob(".videos.*"))  # the recording folder is gone
