"""A headless Chromium driven through the DevTools protocol (a websocket; no browser download, no Playwright).

``Browser`` starts Debian's chromium with software WebGL (SwiftShader through ANGLE), opens one page and
collects what the page logs: uncaught exceptions, ``console.error`` calls and the browser's own error entries
(a failed request, a blocked resource). ``Page`` evaluates JavaScript, waits for a condition, sends real
mouse input and takes screenshots.
"""

from __future__ import annotations

import base64
import io
import json
import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from PIL import Image
from websockets.sync.client import ClientConnection, connect

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: software WebGL2 in headless Chromium (checked on Debian's chromium 156: WebGL 2.0 on SwiftShader's Vulkan)
WEBGL_FLAGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
QUIET_FLAGS = ["--no-first-run", "--no-default-browser-check", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--disable-quic", "--mute-audio"]
START_TIMEOUT_S = 30.0


class PageError(AssertionError):
    """The page did not reach a condition, or a JavaScript evaluation threw."""


class Page:
    """One page target over its DevTools websocket; events are kept while waiting for command answers."""

    def __init__(self, ws: ClientConnection) -> None:
        self._ws = ws
        self._next_id = 0
        self.errors: list[str] = []  # exceptions, console errors, browser error log entries

    def send(self, method: str, params: dict[str, Any] | None = None, timeout: float = 30.0) -> dict[str, Any]:
        self._next_id += 1
        msg_id = self._next_id
        self._ws.send(json.dumps({"id": msg_id, "method": method, "params": params or {}}))
        t_end = time.monotonic() + timeout
        while True:
            msg = json.loads(self._ws.recv(timeout=max(0.01, t_end - time.monotonic())))
            if msg.get("id") == msg_id:
                if "error" in msg:
                    raise PageError(f"{method}: {msg['error']}")
                result: dict[str, Any] = msg.get("result", {})
                return result
            self._on_event(msg.get("method", ""), msg.get("params", {}))

    def _on_event(self, method: str, params: dict[str, Any]) -> None:
        if method == "Runtime.exceptionThrown":
            d = params["exceptionDetails"]
            self.errors.append(f"exception: {d.get('exception', {}).get('description') or d.get('text')}")
        elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            args = " ".join(str(a.get("value", a.get("description"))) for a in params["args"])
            self.errors.append(f"console: {args}")
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            e = params["entry"]
            self.errors.append(f"log ({e.get('source')}): {e.get('text')} {e.get('url', '')}".rstrip())

    def evaluate(self, expression: str, timeout: float = 30.0) -> Any:
        """The value of a JavaScript expression (promises awaited), as JSON."""
        res = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True},
                        timeout=timeout)
        if "exceptionDetails" in res:
            d = res["exceptionDetails"]
            raise PageError(f"{expression[:80]}: {d.get('exception', {}).get('description') or d.get('text')}")
        return res["result"].get("value")

    def wait_for(self, expression: str, timeout: float, what: str) -> Any:
        """Evaluate ``expression`` every 0.1 s until it is truthy; returns its value. ``what`` names it."""
        t_end = time.monotonic() + timeout
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > t_end:
                raise PageError(f"timed out after {timeout:.0f} s waiting for {what}")
            time.sleep(0.1)

    def navigate(self, url: str) -> None:
        self.send("Page.navigate", {"url": url})
        self.wait_for("document.readyState === 'complete'", 30, f"{url} to load")

    def screenshot(self) -> np.ndarray:
        """The viewport as an (H, W, 3) uint8 RGB array."""
        data = self.send("Page.captureScreenshot", {"format": "png"}, timeout=60)["data"]
        return np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB"))

    def drag(self, start: tuple[float, float], end: tuple[float, float], button: str = "left",
             modifiers: int = 0, steps: int = 10) -> None:
        """A mouse drag with real input events (``modifiers``: 8 = shift)."""
        buttons = {"left": 1, "right": 2, "middle": 4}[button]
        (x0, y0), (x1, y1) = start, end
        self.send("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": x0, "y": y0})
        self.send("Input.dispatchMouseEvent", {"type": "mousePressed", "x": x0, "y": y0, "button": button,
                                               "buttons": buttons, "clickCount": 1, "modifiers": modifiers})
        for i in range(1, steps + 1):
            x, y = x0 + (x1 - x0) * i / steps, y0 + (y1 - y0) * i / steps
            self.send("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": x, "y": y, "button": button,
                                                   "buttons": buttons, "modifiers": modifiers})
        self.send("Input.dispatchMouseEvent", {"type": "mouseReleased", "x": x1, "y": y1, "button": button,
                                               "buttons": 0, "clickCount": 1, "modifiers": modifiers})

    def wheel(self, at: tuple[float, float], delta_y: float) -> None:
        self.send("Input.dispatchMouseEvent", {"type": "mouseWheel", "x": at[0], "y": at[1], "deltaX": 0,
                                               "deltaY": delta_y})


def _devtools_port(profile: Path, proc: subprocess.Popen[bytes]) -> int:
    """The port chromium chose (``--remote-debugging-port=0``), from the profile's DevToolsActivePort file."""
    marker = profile / "DevToolsActivePort"
    t_end = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"chromium exited with {proc.returncode} before DevTools answered")
        if marker.exists():
            first = marker.read_text().split("\n")[0].strip()
            if first.isdigit():
                return int(first)
        time.sleep(0.05)
    raise RuntimeError(f"chromium's DevTools did not start within {START_TIMEOUT_S:.0f} s")


@contextmanager
def browser_page(profile: Path, width: int = 1000, height: int = 700) -> Iterator[Page]:
    """A headless Chromium with one blank page of ``width`` x ``height`` CSS pixels, closed afterwards."""
    if CHROMIUM is None:
        raise RuntimeError("chromium is not installed")
    cmd = [CHROMIUM, "--headless", "--no-sandbox", *WEBGL_FLAGS, *QUIET_FLAGS, f"--user-data-dir={profile}",
           "--remote-debugging-port=0", "--remote-allow-origins=*", f"--window-size={width},{height}", "about:blank"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        port = _devtools_port(profile, proc)
        t_end = time.monotonic() + START_TIMEOUT_S
        pages: list[dict[str, Any]] = []
        while not pages:
            targets = httpx.get(f"http://127.0.0.1:{port}/json/list", timeout=5).json()
            pages = [t for t in targets if t.get("type") == "page"]
            if not pages and time.monotonic() > t_end:
                raise RuntimeError("chromium opened no page")
            time.sleep(0.05)
        with connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=10) as ws:
            page = Page(ws)
            for domain in ("Page", "Runtime", "Log"):
                page.send(f"{domain}.enable")
            page.send("Emulation.setDeviceMetricsOverride", {"width": width, "height": height,
                                                             "deviceScaleFactor": 1, "mobile": False})
            yield page
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
