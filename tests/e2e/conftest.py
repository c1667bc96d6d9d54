"""Fixtures of the browser tests: the real console in a subprocess and Debian's Chromium.

- ``console_server`` (session): ``python -m app`` on free ports with a random token; waits
  until ``GET /api/state`` answers; at the end sends SIGTERM and checks that the process
  exited and both ports are free again. Its log is ``artifacts/e2e/console.log``.
- ``server`` (per test): the same console reset (STOP, stereo, default law and gain);
  restarted first if an earlier test left the spot lost, so failures do not cascade.
- ``browser`` (session): headless Chromium at /usr/bin/chromium (Playwright cannot download
  browsers here). Missing Chromium or Playwright is a failure, not a skip.
- ``page`` (per test): a fresh 1280x800 context on the console page, collecting console
  errors; a full-page screenshot goes to ``artifacts/e2e/<test-name>.png`` afterwards.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from .._net import free_port, port_is_free

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "artifacts" / "e2e"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
START_TIMEOUT_S = 90.0
STOP_TIMEOUT_S = 15.0



class ApiError(Exception):
    def __init__(self, status: int, detail: object) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


@dataclass
class ConsoleServer:
    """The console subprocess: its URLs, token, a tiny JSON client, start / stop."""

    port: int
    viser_port: int
    token: str
    log_path: Path
    proc: subprocess.Popen | None = None
    starts: int = 0
    last_exit: dict = field(default_factory=dict)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def page_url(self) -> str:
        return f"{self.base_url}/?token={self.token}"

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    # -- process ----------------------------------------------------------------------------
    def start(self) -> None:
        """Start ``python -m app`` and wait until ``GET /api/state`` answers."""
        assert not self.running
        self.starts += 1
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.pop("LASER_CONSOLE_TOKEN", None)
        with self.log_path.open("a") as log:
            log.write(f"===== start #{self.starts} =====\n")
            log.flush()
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "app", "--port", str(self.port),
                 "--viser-port", str(self.viser_port), "--token", self.token],
                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env,
            )
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if self.proc.poll() is not None:
                pytest.fail(f"the console exited during start-up (code "
                            f"{self.proc.returncode}):\n{self.log_tail()}")
            try:
                self.get("/api/state")
                break
            except (OSError, ApiError):
                pass
            if time.monotonic() > deadline:
                self.stop()
                pytest.fail(f"the console did not answer GET /api/state within "
                            f"{START_TIMEOUT_S:.0f} s:\n{self.log_tail()}")
            time.sleep(0.25)
        assert re.search(rf"Laser console: http://127\.0\.0\.1:{self.port}/\?token=",
                         self.log_text()), self.log_tail()

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> dict:
        """SIGTERM; wait for the exit; check both ports are free again. Returns
        ``{returncode, seconds, killed}``; fails when it hangs or a port stays taken."""
        proc = self.proc
        if proc is None:
            return self.last_exit
        t0 = time.monotonic()
        killed = False
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
                killed = True
        self.proc = None
        self.last_exit = {"returncode": proc.returncode, "seconds": time.monotonic() - t0,
                          "killed": killed}
        if killed:
            pytest.fail(f"the console did not exit within {timeout_s:.0f} s of SIGTERM, so it "
                        f"was killed (an open MJPEG stream keeps uvicorn's graceful shutdown "
                        f"waiting unless timeout_graceful_shutdown is set). Log tail:\n"
                        f"{self.log_tail(12)}")
        deadline = time.monotonic() + 5.0
        while not (port_is_free(self.port) and port_is_free(self.viser_port)):
            if time.monotonic() > deadline:
                pytest.fail(f"ports {self.port}/{self.viser_port} still in use after the "
                            f"console exited")
            time.sleep(0.1)
        return self.last_exit

    def restart(self) -> None:
        self.stop()
        self.start()

    # -- HTTP ---------------------------------------------------------------------------------
    def request(self, method: str, path: str, body: object | None = None,
                timeout_s: float = 10.0) -> dict:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base_url + path, data=data, method=method)
        req.add_header("Authorization", f"Bearer {self.token}")
        if data is not None:
            req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as res:
                return json.loads(res.read())
        except urllib.error.HTTPError as exc:
            try:
                detail = json.loads(exc.read()).get("detail")
            except ValueError:
                detail = exc.reason
            raise ApiError(exc.code, detail) from None

    def get(self, path: str) -> dict:
        return self.request("GET", path)

    def post(self, path: str, body: object | None = None) -> dict:
        return self.request("POST", path, body)

    def patch(self, path: str, body: object) -> dict:
        return self.request("PATCH", path, body)

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def log_tail(self, n: int = 40) -> str:
        return "\n".join(self.log_text().splitlines()[-n:]) or "(no log)"


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


@pytest.fixture(scope="session")
def console_server(artifacts_dir: Path):
    port, viser_port = free_port(), free_port()
    while viser_port == port:
        viser_port = free_port()
    log_path = artifacts_dir / "console.log"
    log_path.write_text("")
    server = ConsoleServer(port, viser_port, secrets.token_urlsafe(18), log_path)
    try:
        server.start()
        yield server
    finally:
        server.stop()  # fails if it hangs or leaves a port taken


@pytest.fixture
def server(console_server: ConsoleServer) -> ConsoleServer:
    """The console, reset: stopped, no goals, stereo mode, default law and gain.

    When an earlier test left the spot lost (the mirror is then held where the detector
    cannot see the spot, and nothing can move it), the console is restarted so that the
    failure does not cascade.
    """
    if not console_server.running:
        console_server.start()
    st = console_server.get("/api/state")
    if st["servo"] == "spot_lost" or any(s is None for s in st["spots"].values()):
        console_server.restart()
    console_server.post("/api/stop")
    cfg = console_server.get("/api/config")
    if cfg["mode"] != "stereo" or cfg["law"] != "geodesic" or cfg["gain"] != 10.0:
        console_server.patch("/api/config", {"mode": "stereo", "law": "geodesic", "gain": 10.0})
    return console_server


@pytest.fixture(scope="session")
def browser(console_server: ConsoleServer):
    """Headless Chromium. It depends on the server so that it closes first: an open MJPEG
    stream keeps the server's graceful shutdown waiting."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"Chromium not found at {CHROMIUM}: install Debian's 'chromium' package "
                    f"(apt-get install chromium); the browser tests cannot run without it")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        pytest.fail(f"Playwright is not installed ({exc}): pip install playwright")
    with sync_playwright() as pw:
        try:
            b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        except Exception as exc:  # noqa: BLE001 - report any launch failure clearly
            pytest.fail(f"could not launch {CHROMIUM}: {exc}")
        try:
            yield b
        finally:
            b.close()


@dataclass
class PageErrors:
    console: list[str] = field(default_factory=list)
    page: list[str] = field(default_factory=list)

    def own(self, base_url: str) -> list[str]:
        """Errors of the console page itself (not of the embedded viser frame)."""
        return [m for m in self.console if m.startswith(base_url) or m.startswith("?")] + \
            self.page


@pytest.fixture
def page_errors() -> PageErrors:
    return PageErrors()


@pytest.fixture
def page(request, browser, server: ConsoleServer, artifacts_dir: Path, page_errors: PageErrors):
    """The console page, loaded with the token; screenshot saved afterwards.

    Tests marked ``@pytest.mark.viser`` get the real 3D view in the iframe; the others get a
    stub page there, so that software WebGL does not eat the CPU the servo loop needs.
    """
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = context.new_page()
    pg.set_default_timeout(15_000)

    def on_console(msg):
        if msg.type == "error":
            loc = msg.location or {}
            page_errors.console.append(f"{loc.get('url') or '?'}: {msg.text}")

    pg.on("console", on_console)
    pg.on("pageerror", lambda exc: page_errors.page.append(f"pageerror: {exc}"))
    try:
        if request.node.get_closest_marker("viser") is None:
            pg.route(f"http://127.0.0.1:{server.viser_port}/**", lambda route: route.fulfill(
                status=200, content_type="text/html",
                body="<!doctype html><html><body style='background:#000;color:#888'>"
                     "3D view not loaded in this test</body></html>"))
        if request.node.get_closest_marker("no_autoload") is None:
            pg.goto(server.page_url)
            wait_ready(pg)
        yield pg
    finally:
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", request.node.name)
        try:
            pg.screenshot(path=str(artifacts_dir / f"{name}.png"), full_page=True)
        finally:
            context.close()


def wait_ready(pg, timeout_ms: int = 20_000) -> None:
    """Info loaded, telemetry flowing, both stream images decoded."""
    pg.wait_for_function(
        """() => {
            const d = window.consoleDebug && window.consoleDebug.state();
            if (!d || !d.hasInfo || d.wsState !== 'open' || !d.telemetry) return false;
            const cams = d.mode === 'mono' ? ['left'] : ['left', 'right'];
            return cams.every(c => {
                const img = document.querySelector(`[data-camera="${c}"] img`);
                return img && img.naturalWidth > 0;
            });
        }""",
        timeout=timeout_ms,
    )


def pytest_configure(config):
    config.addinivalue_line("markers", "viser: the test needs the real viser 3D view")
    config.addinivalue_line("markers", "no_autoload: the page fixture does not open the page")
