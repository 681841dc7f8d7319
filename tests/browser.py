"""A real browser and a real review server for tests/test_review_page.py and
benchmarks/review_page.py.

- ``launch_chromium()``: headless Chromium from the system (Debian's ``chromium`` package,
  ``$FOCAL_PREP_CHROMIUM`` to point elsewhere) driven by Playwright; Playwright's own browser
  download is never used.
- ``ReviewServer``: ``focal-prep review CONFIG --serve --port 0 ...`` in a child process, the
  way a user starts it; the address is read from what it prints.
- ``measure_episode()``: time to first frame and time per scrub step, read from the page's own
  ``window.__focalPrep`` timings (performance.now() in the page).
"""

from __future__ import annotations

import os
import queue
import re
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = os.environ.get("FOCAL_PREP_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run", "--disable-dev-shm-usage"]
NO_BROWSER_ENV = "FOCAL_PREP_NO_BROWSER"  # set to 1 only where a browser truly cannot run: the tests then skip, saying so


def launch_chromium():
    """(playwright, browser). Raises RuntimeError naming what is missing."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as e:
        raise RuntimeError(f"Playwright for Python is not installed ({e}): pip install 'focal-prep[test]' (scripts/test.sh does)") from None
    if not Path(CHROMIUM).exists():
        raise RuntimeError(f"no Chromium at {CHROMIUM}: apt-get install chromium (scripts/test.sh does when root), or set FOCAL_PREP_CHROMIUM")
    pw = sync_playwright().start()
    try:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
    except Exception:
        pw.stop()
        raise
    return pw, browser


class ReviewServer:
    """``focal-prep review CONFIG --serve`` in a child process; ``url`` is its loopback address."""

    def __init__(self, config: Path, *args: str, timeout_s: float = 600) -> None:
        self.cmd = [sys.executable, "-m", "focal_prep.cli", "review", str(config), "--serve", "--port", "0", *args]
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1"}
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
        self.lines: list[str] = []
        q: queue.Queue[str | None] = queue.Queue()

        def pump() -> None:
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                self.lines.append(line)
                q.put(line)
            q.put(None)

        threading.Thread(target=pump, daemon=True).start()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = q.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                self.stop()
                raise RuntimeError(f"{' '.join(self.cmd)}: not serving after {timeout_s} s:\n{''.join(self.lines)}") from None
            if line is None:
                raise RuntimeError(f"{' '.join(self.cmd)} exited with {self.proc.wait()}:\n{''.join(self.lines)}")
            m = re.search(r"serving (http://\S+?):(\d+)/", line)
            if m:
                self.port = int(m.group(2))
                self.url = f"http://127.0.0.1:{self.port}/"
                self.printed = line.strip()
                return

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return "".join(self.lines)


class InProcessServer:
    """The same app (``review_app.server.create_app``) on uvicorn in a thread of this process:
    for tests that need the page, not the command line (which ReviewServer covers), without a
    second interpreter's imports."""

    def __init__(self, config: Path, ground_truth: Path | None = None, token: str | None = None) -> None:
        import uvicorn

        from focal_prep.config import load_run_config
        from focal_prep.review_app.server import create_app, listen
        from focal_prep.review_app.session import ReviewSession

        self.session = ReviewSession(load_run_config(config), ground_truth=ground_truth)
        self.sock = listen("127.0.0.1", 0)
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}/"
        app = create_app(self.session, token=token, port=self.port)
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("the in-process review server did not start")
            time.sleep(0.02)

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=15)
        self.sock.close()


def wait_until(page: Any, js: str, timeout_s: float = 60, poll_s: float = 0.01) -> Any:
    """Poll ``page.evaluate(js)`` until truthy (the page's CSP forbids wait_for_function's eval)."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = page.evaluate(js)
        if v:
            return v
        if time.monotonic() > deadline:
            raise TimeoutError(f"{js} still false after {timeout_s} s")
        time.sleep(poll_s)


def measure_episode(page: Any, url: str, episode: int, steps: int = 20) -> dict[str, Any]:
    """Open an episode page, wait until its frames and masks are in, then step the scrubber
    ``steps`` times with the arrow key, one step after the other (each waits for its frame to
    be drawn). Timings in ms from the page's own clock."""
    page.goto(f"{url}#/episode/{episode}")
    page.wait_for_selector(f'body[data-ready="{episode}"]', timeout=120_000)
    m = page.evaluate("window.__focalPrep")
    start = page.evaluate("Page.frame")
    for i in range(steps):
        page.keyboard.press("ArrowRight")
        wait_until(page, f"window.__focalPrep.scrub.length >= {i + 1}", timeout_s=30)
    scrub = page.evaluate("window.__focalPrep.scrub")
    drawn = page.evaluate("Page.views.map(v => Number(v.picture.dataset.frame))")
    return {"first_frame_ms": m["firstFrameMs"], "strip_ms": m["stripMs"], "masks_ms": m["masksMs"], "scrub_ms": scrub,
            "scrub_median_ms": statistics.median(scrub), "scrub_max_ms": max(scrub), "frame_after": start + steps, "drawn": drawn}
