"""``rhcast replay --serve`` checked in a real headless browser (skipped where none is installed).

The served page must load the rerun web viewer, connect to the data server and draw the
forest view: the screenshot must show the link and robot colours of the replay, not a blank
or loading page. Then Ctrl-C (SIGINT) must stop the server with exit code 130.
"""

from __future__ import annotations

import io
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.logs.headless_browser import HeadlessPage, find_browser

ROOT = Path(__file__).resolve().parents[2]
LOS_GREEN = np.array([51, 204, 77])
INFORMED_ORANGE = np.array([255, 140, 26])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pixels_near(img: np.ndarray, rgb: np.ndarray, tol: int = 30) -> int:
    return int(np.sum(np.all(np.abs(img[..., :3].astype(int) - rgb) <= tol, axis=-1)))


def _read_png(data: bytes) -> np.ndarray:
    import matplotlib.image as mpimg

    return (mpimg.imread(io.BytesIO(data), format="png") * 255).astype(np.uint8)


@pytest.mark.slow
def test_served_web_viewer_draws_the_replay(small_run, tmp_path):
    browser = find_browser()
    if browser is None:
        pytest.skip("no Chromium-family browser on PATH (Debian: apt-get install chromium); "
                    "the web viewer check needs one")
    grpc_port, web_port = _free_port(), _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "rhcast.tools.cli", "replay", str(small_run.path), "--serve",
                             "--grpc-port", str(grpc_port), "--web-port", str(web_port)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 90)
        assert ready, "replay --serve printed no URL within 90 s"
        url = proc.stdout.readline().strip()
        assert url == f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp://127.0.0.1:{grpc_port}/proxy"
        shot = tmp_path / "viewer.png"
        with HeadlessPage(browser, tmp_path / "profile") as page:
            page.open(url)
            deadline = time.monotonic() + 90
            while True:
                time.sleep(2.0)
                data = page.capture()
                img = _read_png(data)
                drawn = _pixels_near(img, LOS_GREEN) > 30 and _pixels_near(img, INFORMED_ORANGE) > 5
                if drawn or time.monotonic() > deadline:
                    break
        shot.write_bytes(data)
        print(f"screenshot: {shot}")
        assert img.shape[:2] == (800, 1280)
        assert img[..., :3].std() > 10, "blank page"
        assert len(np.unique(img[..., :3].reshape(-1, 3), axis=0)) > 200, "no viewer drawn"
        assert drawn, f"the forest view never showed the links and robots (see {shot})"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130 and "stopped serving" in err, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
