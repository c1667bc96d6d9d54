"""Fixtures of the browser tests: the real console in a subprocess and Debian's Chromium.

- ``console_server`` (session): ``python -m app`` on free ports with a random token and its
  session recording in ``artifacts/e2e/sessions.sqlite`` (never the user's home); waits
  until ``GET /api/state`` answers; at the end sends SIGTERM and checks that the process
  exited and both ports are free again. Its log is ``artifacts/e2e/console.log``. The
  harness's requests name themselves ``X-Client-Id: e2e-harness``.
- ``server`` (per test): the same console reset: once no page holds the control lease any
  more, STOP (latching) then RESET, no-fire zones deleted, stereo mode, default law and
  gain; the mirror is moved back (``/api/mirror/recover``), or the console restarted, if an
  earlier test left the spot lost, so failures do not cascade.
- ``browser`` (session): headless Chromium at /usr/bin/chromium (Playwright cannot download
  browsers here). Missing Chromium or Playwright is a failure, not a skip.
- ``page`` (per test): a fresh 1280x800 context on the console page, collecting console
  errors, ready once the page holds the control lease (it heartbeats every 100 ms); a
  full-page screenshot goes to ``artifacts/e2e/<test-name>.png`` afterwards (unless the
  test closed the page).
"""

from __future__ import annotations

import functools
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
HARNESS_ID = "e2e-harness"
# The console's 2 ms loop latches a loop_overrun fault when a step is 100 ms late; on a
# shared 2-core machine (Chromium, other jobs) a normal-priority process gets starved that
# long now and then. The console under test runs at a raised priority, which makes that
# rarer (nice -10 by default; E2E_CONSOLE_NICE=0 turns it off; ignored where not
# permitted); see also retry_on_loop_overrun.
CONSOLE_NICE = int(os.environ.get("E2E_CONSOLE_NICE", "-10"))
LEASE_FREE_TIMEOUT_S = 5.0  # a closed page releases at once; a command lease lasts 2 s


class ApiError(Exception):
    def __init__(self, status: int, detail: object) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


def _raise_priority() -> None:
    """In the console's child process before exec: every thread it starts inherits it."""
    try:
        os.nice(CONSOLE_NICE)
    except OSError:
        pass  # not permitted: run at the normal priority


@dataclass
class ConsoleServer:
    """The console subprocess: its URLs, token, a tiny JSON client, start / stop."""

    port: int
    viser_port: int
    token: str
    log_path: Path
    db_path: Path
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
        env.pop("LASER_CONSOLE_DB", None)
        with self.log_path.open("a") as log:
            log.write(f"===== start #{self.starts} =====\n")
            log.flush()
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "app", "--port", str(self.port),
                 "--viser-port", str(self.viser_port), "--token", self.token,
                 "--db", str(self.db_path)],
                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env,
                preexec_fn=_raise_priority if CONSOLE_NICE else None,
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
                timeout_s: float = 10.0, client: str = HARNESS_ID) -> dict:
        """One JSON request as ``client`` (``X-Client-Id``; the harness by default; a page's
        id to act as that page while it holds the control lease)."""
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base_url + path, data=data, method=method)
        req.add_header("Authorization", f"Bearer {self.token}")
        req.add_header("X-Client-Id", client)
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

    def post(self, path: str, body: object | None = None, client: str = HARNESS_ID) -> dict:
        return self.request("POST", path, body, client=client)

    def patch(self, path: str, body: object, client: str = HARNESS_ID) -> dict:
        return self.request("PATCH", path, body, client=client)

    def delete(self, path: str, client: str = HARNESS_ID) -> dict:
        return self.request("DELETE", path, client=client)

    def wait_lease_free(self, timeout_s: float = LEASE_FREE_TIMEOUT_S) -> None:
        """Wait until no client other than the harness holds the control lease (a page
        that just closed releases it when its WebSocket closes)."""
        deadline = time.monotonic() + timeout_s
        while True:
            holder = self.get("/api/state")["control"]["holder"]
            if holder in (None, HARNESS_ID):
                return
            if time.monotonic() > deadline:
                pytest.fail(f"the control lease is still held by {holder!r} "
                            f"{timeout_s:.1f} s after the test's pages closed")
            time.sleep(0.05)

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
    db_path = artifacts_dir / "sessions.sqlite"
    for suffix in ("", "-wal", "-shm", "-journal"):  # a fresh recording per run
        Path(str(db_path) + suffix).unlink(missing_ok=True)
    server = ConsoleServer(port, viser_port, secrets.token_urlsafe(18), log_path, db_path)
    try:
        server.start()
        yield server
    finally:
        server.stop()  # fails if it hangs or leaves a port taken


def _spot_seen(server: ConsoleServer) -> bool:
    st = server.get("/api/state")
    return all(s is not None for s in st["spots"].values())


def reset_console(server: ConsoleServer) -> None:
    """STOP (latches), RESET, no zones, stereo / geodesic / gain 10, spot in view."""
    server.wait_lease_free()
    server.post("/api/stop")  # laser standby, goals dropped, mirror held; latched
    server.post("/api/stop/reset")
    cfg = server.get("/api/config")
    if cfg["mode"] != "stereo" or cfg["law"] != "geodesic" or cfg["gain"] != 10.0:
        server.patch("/api/config", {"mode": "stereo", "law": "geodesic", "gain": 10.0})
    server.delete("/api/zones")
    if not _spot_seen(server):
        # An earlier test left the mirror where the spot cannot be seen: move it back to
        # where it was last seen (open loop), else start afresh.
        try:
            server.post("/api/mirror/recover")
            deadline = time.monotonic() + 3.0
            while not _spot_seen(server) and time.monotonic() < deadline:
                time.sleep(0.1)
        except ApiError:
            pass
        if not _spot_seen(server):
            server.restart()
    st = server.get("/api/state")
    assert st["faults"] == [] and st["laser"] == "standby" and st["zones"] == [], st


@pytest.fixture
def server(console_server: ConsoleServer) -> ConsoleServer:
    """The console, reset (see :func:`reset_console`); started again if a test stopped it."""
    if not console_server.running:
        console_server.start()
    reset_console(console_server)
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
            stub_viser(pg, server)
        if request.node.get_closest_marker("no_autoload") is None:
            pg.goto(server.page_url)
            wait_ready(pg)
            wait_in_control(pg)
            clear_environment_faults(pg, server)
        yield pg
    finally:
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", request.node.name)
        try:
            if not pg.is_closed():
                pg.screenshot(path=str(artifacts_dir / f"{name}.png"), full_page=True)
        finally:
            context.close()


def stub_viser(pg, server: ConsoleServer) -> None:
    """Serve a stub page in the 3D-view iframe instead of the real viser client."""
    pg.route(f"http://127.0.0.1:{server.viser_port}/**", lambda route: route.fulfill(
        status=200, content_type="text/html",
        body="<!doctype html><html><body style='background:#000;color:#888'>"
             "3D view not loaded in this test</body></html>"))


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


def page_client(pg) -> str:
    """The client id the page made for itself (``page-`` + 8 characters)."""
    return pg.evaluate("window.consoleDebug.state().clientId")


def wait_in_control(pg, timeout_ms: int = 15_000) -> None:
    """Until the page holds the control lease (its heartbeats take it once the harness's
    2 s command lease from the reset has lapsed) and no longer shows the watching banner."""
    pg.wait_for_function(
        """() => {
            const d = window.consoleDebug.state();
            return d.control && d.control.holder === d.clientId && !d.watching &&
                   document.getElementById('watch-banner').hidden;
        }""",
        timeout=timeout_ms,
    )


ENVIRONMENT_FAULTS = ("loop_overrun",)  # the machine, not the page: see CONSOLE_NICE


def environment_faults(server: ConsoleServer) -> list[dict]:
    return [f for f in server.get("/api/state")["faults"] if f["code"] in ENVIRONMENT_FAULTS]


def clear_environment_faults(pg, server: ConsoleServer) -> None:
    """A loop_overrun latched while the page loaded (Chromium starting a renderer on a busy
    2-core machine): reset it, as the page (which holds the control lease), before the test."""
    found = environment_faults(server)
    if found:
        print(f"\n[e2e] reset before the test: {found}")
        server.post("/api/stop/reset", client=page_client(pg))


STARVED_HEARTBEAT_MS = 300  # the page's 100 ms timer fired this late: its renderer starved


def starved_heartbeats(pg) -> list[int]:
    """Heartbeat gaps over STARVED_HEARTBEAT_MS the page saw since its stats were reset."""
    if pg.is_closed():
        return []
    gaps = pg.evaluate("window.consoleDebug.state().heartbeats.longGaps")
    return [g for g in gaps if g > STARVED_HEARTBEAT_MS]


def retry_on_loop_overrun(test, attempts: int = 4):
    """Run a test again (page reloaded, console reset) when it failed while the machine
    was too overloaded for what the test needs, which is not what these tests are about:

    - a loop_overrun fault latched (the console's 2 ms loop missed its deadline), or
    - the page's own 100 ms heartbeat timer fired more than 300 ms late (its renderer was
      starved, so the console rightly saw the operator's presence lapse).

    Any other failure, and the last attempt's, is reported as is."""
    @functools.wraps(test)
    def wrapper(*args, **kwargs):
        server: ConsoleServer = kwargs["server"]
        pg = kwargs["page"]
        for attempt in range(1, attempts + 1):
            try:
                if not pg.is_closed():
                    pg.evaluate("window.consoleDebug.resetHeartbeatStats()")
                return test(*args, **kwargs)
            except Exception:
                if attempt == attempts or pg.is_closed() or not server.running:
                    raise
                found = environment_faults(server)
                starved = starved_heartbeats(pg)
                if not found and not starved:
                    raise
                why = found or f"heartbeat gaps of {starved} ms in the page"
                print(f"\n[e2e] {test.__name__}: attempt {attempt} failed with {why} "
                      f"(machine overloaded); retrying")
                client = page_client(pg)
                server.post("/api/stop")
                server.post("/api/stop/reset", client=client)
                server.delete("/api/zones", client=client)
                pg.reload()
                wait_ready(pg)
                wait_in_control(pg)
                clear_environment_faults(pg, server)
    return wrapper


def pytest_configure(config):
    config.addinivalue_line("markers", "viser: the test needs the real viser 3D view")
    config.addinivalue_line("markers", "no_autoload: the page fixture does not open the page")
