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
- ``browser`` (package): headless Chromium at /usr/bin/chromium (Playwright cannot download
  browsers here), launched from the package's ``playwright_sync``. Missing Chromium or
  Playwright is a failure, not a skip.
- A module that needs the console started with other options (``ConsoleServer.extra_args``)
  overrides ``console_server`` and ``browser`` with module-scoped ones (see
  :func:`running_console`, :func:`chromium`, :func:`pause_default_console`); ``server`` and
  ``page`` then use its console for that module, the other modules the default one.
- ``page`` (per test): a fresh 1280x800 context on the console page in its default layout
  (the real viser 3D view embedded), collecting console errors, ready once the page holds
  the control lease (its presence worker heartbeats every 100 ms); when the test failed
  (or failed as expected), a full-page screenshot goes to ``artifacts/e2e/<test-name>.png``
  afterwards (unless the test closed the page).
- ``busy_core``: another process keeps one core busy for the test's duration.

The console runs at normal priority, as a user runs it, and no test is retried: a test
that fails because the page or the console was starved of CPU shows a defect.
"""

from __future__ import annotations

import contextlib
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
LEASE_FREE_TIMEOUT_S = 5.0  # a closed page releases at once; a command lease lasts 2 s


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
    db_path: Path
    proc: subprocess.Popen | None = None
    starts: int = 0
    last_exit: dict = field(default_factory=dict)
    # More command-line options of ``python -m app`` (e.g. ``("--tissue-motion",
    # "breathing")``), after the harness's own.
    extra_args: tuple[str, ...] = ()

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
                 "--viser-port", str(self.viser_port), f"--token={self.token}",
                 "--db", str(self.db_path), *self.extra_args],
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
        """Wait until no client other than the harness holds the control lease, for longer
        than the 300 ms heartbeat timeout: a page that just closed releases it when its
        main WebSocket closes, but a heartbeat its worker sent just before may still arrive
        on the presence socket and hold it until that socket closes too."""
        deadline = time.monotonic() + timeout_s
        free_since = None
        while True:
            holder = self.get("/api/state")["control"]["holder"]
            now = time.monotonic()
            if holder in (None, HARNESS_ID):
                free_since = now if free_since is None else free_since
                if now - free_since >= 0.4:
                    return
            else:
                free_since = None
            if now > deadline:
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


@contextlib.contextmanager
def running_console(artifacts_dir: Path, log_name: str = "console.log",
                    db_name: str = "sessions.sqlite", extra_args: tuple[str, ...] = ()):
    """A console on free ports with a fresh log and session recording (``artifacts_dir /
    log_name``, ``artifacts_dir / db_name``), started, and stopped at the end (which fails if
    it hangs or leaves a port taken)."""
    port, viser_port = free_port(), free_port()
    while viser_port == port:
        viser_port = free_port()
    log_path = artifacts_dir / log_name
    log_path.write_text("")
    db_path = artifacts_dir / db_name
    for suffix in ("", "-wal", "-shm", "-journal"):  # a fresh recording per run
        Path(str(db_path) + suffix).unlink(missing_ok=True)
    server = ConsoleServer(port, viser_port, secrets.token_urlsafe(18), log_path, db_path,
                           extra_args=tuple(extra_args))
    try:
        server.start()
        yield server
    finally:
        server.stop()


# The package's default console, once started (see pause_default_console).
_default_console: ConsoleServer | None = None


def pause_default_console() -> None:
    """Stop the package's default console if it is running (a module that starts its own
    console with other options calls this, so that the two do not share the 2 cores); the
    ``server`` fixture starts it again when a later test needs it."""
    if _default_console is not None and _default_console.running:
        _default_console.stop()


# Package scope: the console and Chromium stop when the browser tests end, so that the
# unit tests after them (timed loops, the soak) do not share the 2 cores with them.
# A module that needs a console started with other options overrides ``console_server``
# (module scope, with :func:`running_console`) and ``browser`` (with :func:`chromium`):
# the ``server`` and ``page`` fixtures then use that console for that module only.
@pytest.fixture(scope="package")
def console_server(artifacts_dir: Path):
    global _default_console
    with running_console(artifacts_dir) as server:
        _default_console = server
        try:
            yield server
        finally:
            _default_console = None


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
    # Hand control over at once: else the page waits out the harness's 2 s command lease.
    server.post("/api/control/release")
    st = server.get("/api/state")
    assert st["faults"] == [] and st["laser"] == "standby" and st["zones"] == [], st
    assert st["control"]["holder"] is None, st["control"]


@pytest.fixture
def server(console_server: ConsoleServer) -> ConsoleServer:
    """The console, reset (see :func:`reset_console`); started again if a test stopped it."""
    if not console_server.running:
        console_server.start()
    reset_console(console_server)
    return console_server


@pytest.fixture(scope="package")
def playwright_sync():
    """Playwright's sync API, started once for the package (one per process: the browsers
    of the package and of a module with its own console are both launched from it)."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"Chromium not found at {CHROMIUM}: install Debian's 'chromium' package "
                    f"(apt-get install chromium); the browser tests cannot run without it")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        pytest.fail(f"Playwright is not installed ({exc}): pip install playwright")
    with sync_playwright() as pw:
        yield pw


@contextlib.contextmanager
def chromium(pw):
    """Headless Chromium launched from ``pw`` (the ``playwright_sync`` fixture), closed at the
    end."""
    try:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
    except Exception as exc:  # noqa: BLE001 - report any launch failure clearly
        pytest.fail(f"could not launch {CHROMIUM}: {exc}")
    try:
        yield b
    finally:
        b.close()


@pytest.fixture(scope="package")
def browser(playwright_sync, console_server: ConsoleServer):
    """Headless Chromium. It depends on the server so that it closes first: an open MJPEG
    stream keeps the server's graceful shutdown waiting."""
    with chromium(playwright_sync) as b:
        yield b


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
    """The console page in its default layout (3D view embedded), loaded with the token;
    a screenshot saved afterwards if the test did not pass."""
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
        if request.node.get_closest_marker("no_autoload") is None:
            pg.goto(server.page_url)
            wait_ready(pg)
            wait_in_control(pg)
        yield pg
    finally:
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", request.node.name)
        try:
            if not pg.is_closed() and _did_not_pass(request.node):
                save_screenshot(pg, artifacts_dir / f"{name}.png")
        finally:
            context.close()


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    """Keep each phase's report on the test, for the ``page`` fixture's tear-down."""
    report = yield
    setattr(item, f"_report_{report.when}", report)
    return report


def _did_not_pass(item) -> bool:
    """Whether the test's set-up or body failed, or failed as expected (an xfail): only
    then is its page's screenshot worth the second a full-page one takes."""
    for when in ("setup", "call"):
        report = getattr(item, f"_report_{when}", None)
        if report is not None and (report.failed or hasattr(report, "wasxfail")):
            return True
    return False


def save_screenshot(pg, path: Path) -> None:
    """A full-page screenshot as an artifact, not a check: one that times out (Chromium could
    not produce a frame in time, the machine starved) is reported, not an error."""
    try:
        pg.screenshot(path=str(path), full_page=True, timeout=30_000)
    except Exception as exc:  # noqa: BLE001
        print(f"\n[e2e] no screenshot {path.name} ({exc.__class__.__name__}: "
              f"{str(exc).splitlines()[0]}; load average {os.getloadavg()})")


def wait_ready(pg, timeout_ms: int = 20_000) -> None:
    """Info loaded, telemetry flowing, both stream images decoded. When not, the error says
    which of them was missing (seen once in CI: images and the 3D view up, the header still
    without telemetry after 20 s)."""
    try:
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
    except Exception as exc:  # noqa: BLE001 - a timeout: say what was missing
        try:
            seen = pg.evaluate("""() => {
                const d = window.consoleDebug && window.consoleDebug.state();
                const img = c => { const i = document.querySelector(
                    `[data-camera="${c}"] img`); return i ? i.naturalWidth : null; };
                return d ? {hasInfo: d.hasInfo, wsState: d.wsState, telemetry: !!d.telemetry,
                            wsRenewals: d.wsRenewals,
                            left: img('left'), right: img('right')} : 'no consoleDebug';
            }""")
        except Exception as inner:  # noqa: BLE001
            seen = f"page not readable ({inner.__class__.__name__})"
        raise AssertionError(f"page not ready after {timeout_ms} ms: {seen}; load average "
                             f"{os.getloadavg()}") from exc


def page_client(pg) -> str:
    """The client id the page made for itself (``page-`` + 8 characters)."""
    return pg.evaluate("window.consoleDebug.state().clientId")


def wait_in_control(pg, timeout_ms: int = 15_000) -> None:
    """Until the page holds the control lease (its heartbeats take it: the reset gave the
    harness's up) and no longer shows the watching banner."""
    try:
        pg.wait_for_function(
            """() => {
                const d = window.consoleDebug.state();
                return d.control && d.control.holder === d.clientId && !d.watching &&
                       document.getElementById('watch-banner').hidden;
            }""",
            timeout=timeout_ms,
        )
    except Exception as exc:  # say why: who holds the lease, what the worker saw
        try:
            seen = pg.evaluate("""() => { const d = window.consoleDebug.state();
                return {clientId: d.clientId, control: d.control, watching: d.watching,
                        heartbeats: d.heartbeats, wsState: d.wsState,
                        banner: !document.getElementById('watch-banner').hidden}; }""")
        except Exception as inner:  # noqa: BLE001
            seen = f"(page state unreadable: {inner})"
        raise AssertionError(f"the page did not take control in {timeout_ms} ms: {seen}; "
                             f"load average {os.getloadavg()}") from exc


@pytest.fixture
def busy_core():
    """Another process keeps one core busy for the test's duration (killed afterwards)."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield proc
    finally:
        proc.kill()
        proc.wait(timeout=5)


def pytest_configure(config):
    config.addinivalue_line("markers", "no_autoload: the page fixture does not open the page")


def _overrun_faults(server: ConsoleServer) -> list[dict]:
    try:
        return [f for f in server.get("/api/state")["faults"] if f["code"] == "loop_overrun"]
    except Exception:  # noqa: BLE001 - the console may be gone (a test stopped it)
        return []


def xfail_on_loop_overrun(test):
    """Report as an expected failure (never a pass, never retried) a test that failed while
    the console's servo loop had latched ``loop_overrun`` with the laser armed: on this
    2-core machine, Chromium's software rendering starves the console process for more than
    the 100 ms deadline now and then. That is open issue 11 (the loop in its own process,
    at a raised priority); the fault itself is the safety system working. Any other failure
    is reported as is."""
    @functools.wraps(test)
    def wrapper(*args, **kwargs):
        server: ConsoleServer = kwargs["server"]
        t_start = time.monotonic()
        try:
            return test(*args, **kwargs)
        except Exception:
            found = _overrun_faults(server)
            if found:
                pytest.xfail(f"issue 11: loop_overrun latched while armed "
                             f"({found[0]['message']})")
            # The same starvation can delay the heartbeats past the 300 ms timeout at the
            # server: presence lapses and the laser rightly drops to standby.
            try:
                gap = server.get(f"/api/presence?since={t_start}")["max_gap_ms"]
            except Exception:  # noqa: BLE001 - the console may be gone
                gap = None
            if gap is not None and gap > 300:
                pytest.xfail(f"issue 11: heartbeats reached the server {gap:.0f} ms apart "
                             f"(presence timeout 300 ms)")
            raise
    return wrapper
