#!/usr/bin/env python
"""Remake the getting-started figures: ``python docs/screenshots.py`` (about a minute).

1. Runs ``python train.py`` (the paper's SGA on the crawler, 100 trials x 10,000 steps, seed 1) into a
   temporary run folder and copies its ``learning_curve.png`` to ``docs/img/learning_curve.png``.
2. Starts a real ``tensorboard --logdir`` server on that folder on a free local port, takes a screenshot
   of its Scalars page with headless Chromium (``--chromium PATH``, default ``chromium`` on the PATH),
   stops the server and writes ``docs/img/tensorboard_scalars.png``.

Needs the ``docs`` extra's tools on the machine: TensorBoard (a dependency of torchsga) and Chromium.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IMG = ROOT / "docs" / "img"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def train(logdir: Path) -> Path:
    """``python train.py`` into ``logdir``; returns the run folder."""
    subprocess.run([sys.executable, str(ROOT / "train.py"), "--logdir", str(logdir), "--run-name", "crawler-sga",
                    "--no-progress"], check=True, cwd=ROOT)
    return logdir / "crawler-sga"


def wait_until_serving(url: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"tensorboard exited with status {proc.returncode} before serving {url}")
        try:
            with urllib.request.urlopen(url + "data/runs", timeout=2) as r:
                if b"crawler-sga" in r.read():
                    return
        except OSError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"tensorboard did not serve the run at {url} within {timeout:.0f} s")


def screenshot(chromium: str, url: str, out: Path, budget_ms: int) -> None:
    with tempfile.TemporaryDirectory() as profile:
        flags = ["--headless", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--hide-scrollbars", f"--user-data-dir={profile}",
                 "--window-size=1400,900", f"--virtual-time-budget={budget_ms}", f"--screenshot={out}"]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            flags.append("--no-sandbox")  # Chromium refuses to run as root with its sandbox
        subprocess.run([chromium, *flags, url], check=True, timeout=120,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if not out.is_file() or out.stat().st_size < 10_000:
        raise RuntimeError(f"Chromium wrote no screenshot (or an empty one) to {out}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--chromium", default=shutil.which("chromium") or "chromium", help="the Chromium binary")
    parser.add_argument("--budget-ms", type=int, default=15_000, help="virtual time Chromium gives the page to load")
    args = parser.parse_args(argv)
    IMG.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = train(Path(tmp))
        shutil.copyfile(run_dir / "learning_curve.png", IMG / "learning_curve.png")
        port = free_port()
        url = f"http://127.0.0.1:{port}/"
        server = subprocess.Popen([sys.executable, "-m", "tensorboard.main", "--logdir", str(run_dir.parent),
                                   "--host", "127.0.0.1", "--port", str(port)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_until_serving(url, server)
            screenshot(args.chromium, url + "?darkMode=false#scalars", IMG / "tensorboard_scalars.png", args.budget_ms)
        finally:
            server.terminate()
            try:
                server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()
    print(f"wrote {IMG / 'learning_curve.png'} and {IMG / 'tensorboard_scalars.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
