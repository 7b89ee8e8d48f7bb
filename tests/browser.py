"""Headless Chromium for the viewer tests: open a page, take screenshots over the DevTools
protocol until a condition on the picture holds (no fixed waits).

Chromium from Debian's package (``apt-get install -y chromium``; .ci/run installs it); the flags
are the ones that work on these machines (no GPU: SwiftShader WebGL; no network beyond loopback).
"""
from __future__ import annotations

import base64
import contextlib
import io
import json
import shutil
import subprocess
import tempfile
import urllib.request

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--window-size=1000,600",
         "--remote-debugging-port=0"]


def chromium_path() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


class Browser:
    """One headless Chromium process with one page, driven over CDP."""

    def __init__(self, exe: str):
        self._dir = tempfile.TemporaryDirectory()
        self.proc = subprocess.Popen([exe, *FLAGS, f"--user-data-dir={self._dir.name}", "about:blank"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.port = None
        for line in self.proc.stderr:   # "DevTools listening on ws://127.0.0.1:PORT/devtools/browser/..."
            if "DevTools listening on" in line:
                self.port = int(line.split("ws://127.0.0.1:")[1].split("/")[0])
                break
        if self.port is None:
            raise RuntimeError("chromium did not start its DevTools endpoint")
        self.ws = None
        self._target = None
        self._stack = contextlib.ExitStack()
        self._id = 0

    def _open(self, url: str) -> None:
        """A new tab on ``url``, and a DevTools connection to it."""
        from urllib.parse import quote

        from websockets.sync.client import connect

        self._stack.close()
        if self._target is not None:   # close the previous tab: it would keep rendering
            urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/close/{self._target}", timeout=30).read()
        req = urllib.request.Request(f"http://127.0.0.1:{self.port}/json/new?{quote(url, safe=':/?=&+')}", method="PUT")
        target = json.loads(urllib.request.urlopen(req, timeout=30).read())
        self._target = target["id"]
        self.ws = self._stack.enter_context(connect(target["webSocketDebuggerUrl"], max_size=None, open_timeout=30))

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=120))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def screenshot(self):
        from PIL import Image

        data = self.call("Page.captureScreenshot", format="png")["data"]
        return Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")

    def screenshot_until(self, url: str, ok, *, shots: int = 300):
        """Open ``url``; screenshots until ``ok(image)`` is true (each one waits for a frame of
        the page), at most ``shots``; returns the last image."""
        self._open(url)
        img = None
        for i in range(shots):
            try:
                img = self.screenshot()
            except RuntimeError:   # the tab is still starting: try again
                if i == shots - 1:
                    raise
                continue
            if ok(img):
                break
        return img

    def close(self) -> None:
        try:
            self._stack.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
            self._dir.cleanup()
