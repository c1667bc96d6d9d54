"""The recorded sessions page (static/sessions.html) against the real console: the running
session is listed with its images, the details open, and the MCAP download is a ROS 2 MCAP
file."""

from __future__ import annotations

import time

from mcap_ros2.reader import read_ros2_messages

from .conftest import ConsoleServer


def test_sessions_page_lists_and_downloads(browser, server: ConsoleServer, tmp_path):
    context = browser.new_context(viewport={"width": 1280, "height": 800},
                                  accept_downloads=True)
    pg = context.new_page()
    pg.set_default_timeout(30_000)
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        deadline = time.monotonic() + 60  # the running session has images to export
        while not server.get("/api/sessions")["sessions"][0]["n_frames"]:
            assert time.monotonic() < deadline, "no frames recorded in 60 s"
            time.sleep(0.5)
        pg.goto(f"{server.base_url}/static/sessions.html?token={server.token}")
        table = pg.get_by_test_id("sessions-table")
        pg.wait_for_function(
            "document.getElementById('sessions-status').textContent !== 'loading…'")
        status = pg.locator("#sessions-status").inner_text()
        assert table.is_visible(), (status, errors)
        assert "token=" not in pg.url  # kept out of the address bar
        current = table.locator("tr.current")
        assert "(recording)" in current.inner_text()
        sid = current.locator("td").first.inner_text().split()[0]
        pg.get_by_test_id(f"details-{sid}").click()
        pg.get_by_test_id("session-details").wait_for(state="visible")
        assert "events" in pg.get_by_test_id("session-details").inner_text()
        # The running session holds every loop period since the console started (minutes of
        # it by now): its export takes a while on a loaded 2-core machine.
        with pg.expect_download(timeout=180_000) as dl:
            pg.get_by_test_id(f"mcap-{sid}").click()
        out = tmp_path / "s.mcap"
        dl.value.save_as(out)
        topics = {m.channel.topic for m in read_ros2_messages(str(out))}
        assert {"/mirror/measured_js", "/mirror/servo_jp",
                "/stereo/left/image_raw/compressed"} <= topics
        assert errors == []
    finally:
        context.close()


def test_replay_page_plays_and_seeks(browser, server: ConsoleServer):
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = context.new_page()
    pg.set_default_timeout(30_000)
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        sid = server.get("/api/sessions")["current"]
        pg.goto(f"{server.base_url}/static/replay.html?session={sid}&token={server.token}")
        pg.wait_for_function(
            "document.getElementById('replay-status').textContent.includes('frames')")
        assert pg.locator("#replay-laser").inner_text() in ("standby", "ready", "emitting")
        pg.get_by_test_id("replay-play").click()
        pg.wait_for_function(
            "parseFloat(document.getElementById('replay-time').textContent) > 0.3")
        pg.get_by_test_id("replay-play").click()  # pause
        paused = pg.get_by_test_id("replay-time").inner_text()
        pg.wait_for_timeout(400)
        assert pg.get_by_test_id("replay-time").inner_text() == paused
        pg.get_by_test_id("replay-seek").fill("0")
        assert pg.get_by_test_id("replay-time").inner_text() == "0.00 s"
        # the left view shows a recorded frame (not the black background)
        pg.wait_for_function("""() => {
            const c = document.getElementById('view-left');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let s = 0; for (let i = 0; i < d.length; i += 400) s += d[i] + d[i+1] + d[i+2];
            return s > 0; }""")
        assert errors == []
    finally:
        context.close()
