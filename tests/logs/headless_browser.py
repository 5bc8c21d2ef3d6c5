"""Screenshot of a web page in a headless Chromium, driven over its DevTools pipe (stdlib only).

``chromium --screenshot`` shoots as soon as the page's virtual time runs out, which is before
a WebAssembly app such as the rerun viewer has compiled and drawn; driving the browser over
``--remote-debugging-pipe`` lets us wait in real time and then capture. No browser is
downloaded: the test uses whatever Chromium the system has (Debian: ``apt-get install chromium``).
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--remote-debugging-pipe")


def find_browser() -> str | None:
    """Path of a Chromium-family browser on PATH, or ``None``."""
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


class _Pipe:
    def __init__(self, write_fd: int, read_fd: int) -> None:
        self.w, self.r = write_fd, read_fd
        self.buf = b""
        self.next_id = 0

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float = 60.0) -> dict:
        self.next_id += 1
        msg: dict = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            while b"\0" in self.buf:
                raw, self.buf = self.buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self.next_id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            chunk = os.read(self.r, 1 << 20)
            if not chunk:
                raise RuntimeError("the browser closed its DevTools pipe")
            self.buf += chunk
        raise TimeoutError(method)


class HeadlessPage:
    """One page in a headless Chromium; use as a context manager.

    Args:
        browser: the browser executable.
        profile: a fresh user-data folder.
        width, height: viewport in CSS pixels.
    """

    def __init__(self, browser: str, profile: Path, *, width: int = 1280, height: int = 800) -> None:
        self.browser, self.profile, self.width, self.height = browser, profile, width, height

    def __enter__(self) -> "HeadlessPage":
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()

        def fds() -> None:  # the DevTools pipe is fd 3 (commands in) and fd 4 (replies out)
            a = fcntl.fcntl(to_child_r, fcntl.F_DUPFD, 10)
            b = fcntl.fcntl(from_child_w, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)  # dup2 makes them inheritable; the originals are close-on-exec
            os.dup2(b, 4)

        self.proc = subprocess.Popen(
            [self.browser, *FLAGS, f"--user-data-dir={self.profile}", f"--window-size={self.width},{self.height}",
             "about:blank"], close_fds=False, preexec_fn=fds, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_child_r)
        os.close(from_child_w)
        self.pipe = _Pipe(to_child_w, from_child_r)
        target = self.pipe.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.pipe.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        self.pipe.call("Emulation.setDeviceMetricsOverride",
                       {"width": self.width, "height": self.height, "deviceScaleFactor": 1, "mobile": False},
                       self.session)
        self.pipe.call("Page.enable", {}, self.session)
        return self

    def open(self, url: str) -> None:
        """Navigate to ``url`` (returns once navigation starts; the app keeps loading)."""
        self.pipe.call("Page.navigate", {"url": url}, self.session)

    def capture(self) -> bytes:
        """PNG bytes of the viewport now."""
        return base64.b64decode(self.pipe.call("Page.captureScreenshot", {"format": "png"}, self.session)["data"])

    def __exit__(self, *exc: object) -> None:
        try:
            self.pipe.call("Browser.close", timeout=10)
        except (RuntimeError, TimeoutError, OSError):
            pass
        os.close(self.pipe.w)
        os.close(self.pipe.r)
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
