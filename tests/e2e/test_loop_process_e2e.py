"""Browser tests of a console whose servo loop runs in its own process (``--loop-process``),
in the page's default layout: the page's presence worker heartbeats to the loop process's
own presence socket (app.presence_socket), not through the web server, and the presence
rules hold there as they do in one process (issue 11).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from .conftest import (
    ConsoleServer,
    chromium,
    page_client,
    pause_default_console,
    running_console,
)
from .test_console_e2e import close_page_to_standby, fire_on_target, terminate_worker_to_standby

pytestmark = pytest.mark.e2e

LOOP_ARGS = ("--loop-process",)


@pytest.fixture(scope="module")
def console_server(artifacts_dir: Path):
    """This module's console, ``--loop-process``, on free ports (log:
    ``artifacts/e2e/console-loop-process.log``); the package's default console is stopped
    first so that the two do not share the 2 cores."""
    pause_default_console()
    with running_console(artifacts_dir, "console-loop-process.log",
                         "sessions-loop-process.sqlite", extra_args=LOOP_ARGS) as server:
        yield server


@pytest.fixture(scope="module")
def browser(playwright_sync, console_server: ConsoleServer):
    """Chromium for this module; it closes before this module's console stops."""
    with chromium(playwright_sync) as b:
        yield b


def test_heartbeats_go_to_the_loop_process_and_a_stopped_worker_stops_emission(
        page, server: ConsoleServer):
    st = server.get("/api/state")
    assert st["loop_process"]["alive"], st["loop_process"]
    port = server.get("/api/info")["presence_port"]
    assert isinstance(port, int) and port not in (server.port, server.viser_port)
    hb = page.evaluate("window.consoleDebug.state().heartbeats")
    assert hb["socket"] == "open" and hb["endpoint"] == f"ws://127.0.0.1:{port}/presence", hb
    # The page holds control through its presence socket heartbeats.
    assert st["control"]["holder"] == page_client(page)
    assert server.get("/api/presence")["n"] > 0

    fire_on_target(page, server)
    terminate_worker_to_standby(page, server, "loop process: ")
    page.mouse.up()


def test_closing_the_page_while_emitting_drops_to_standby(page, server: ConsoleServer):
    fire_on_target(page, server)
    close_page_to_standby(page, server, "loop process: ")
