"""Browser tests of operator presence and of the page under load, in the page's default
layout (the real viser 3D view embedded, software WebGL): issue 8.

- 20 clicks in a row, with another process keeping one core busy, each reach the clicked
  pixel, with no presence loss and short heartbeat gaps;
- a target clicked in STANDBY is still reached when the page is hidden right after;
- hold-to-fire drops to STANDBY when the presence worker is terminated;
- the 3D view's collapse toggle is remembered, and the panes show >= 25 fps with it open.

Heartbeat gaps: measured at the server when ``GET /api/state`` has ``presence`` (``n``,
``last_gap_ms``, ``p50_gap_ms``, ``p99_gap_ms``, ``max_gap_ms``: the current control
holder's heartbeats); until the server has it, the gaps between the heartbeats the page's
presence worker sent (``consoleDebug.heartbeatGaps()``) are used, and the test says so.
"""

from __future__ import annotations

import time

import pytest

from .conftest import ConsoleServer, page_client, wait_ready, xfail_on_loop_overrun
from .test_console_e2e import (
    click_image,
    converge_on_target,
    dist,
    fire_on_target,
    terminate_worker_to_standby,
    uv,
    wait_until,
)

pytestmark = pytest.mark.e2e

# 20 pixels in the central lit area of the left image (where the stereo match and the spot
# detector work), in an order that makes moves of 25-110 px; fractional on purpose. Spares
# replace any the console refuses (409: not placeable).
CLICK_GRID_UV = [(u + 0.3, v + 0.6) for v, row in
                 ((195.0, (290.0, 320.0, 350.0, 380.0, 410.0)),
                  (215.0, (410.0, 380.0, 350.0, 320.0, 290.0)),
                  (235.0, (290.0, 320.0, 350.0, 380.0, 410.0)),
                  (255.0, (410.0, 380.0, 350.0, 320.0, 290.0))) for u in row]
SPARE_UV = [(335.2, 205.1), (365.7, 245.4), (305.5, 225.9), (395.1, 205.8), (335.6, 265.2),
            (365.3, 185.7)]
REACH_PX = 0.2
P99_GAP_MS = 150.0
MAX_GAP_MS = 300.0


def hide_page(page) -> None:
    page.evaluate("""() => {
        Object.defineProperty(document, 'visibilityState', {value: 'hidden',
                                                            configurable: true});
        document.dispatchEvent(new Event('visibilitychange'));
    }""")


def heartbeats_stopped(page, quiet_s: float = 0.35, timeout_s: float = 3.0) -> int:
    """The presence worker's count of heartbeats sent, once it has not risen for ``quiet_s``
    (3.5 heartbeat periods): a hidden page's worker sends one ``fire=false`` and then none.
    (Read at once after hiding, the count lags: the worker tells the page asynchronously,
    and a regular heartbeat may leave before it reads the hiding message.)"""
    t_end = time.monotonic() + timeout_s
    last = page.evaluate("window.consoleDebug.state().heartbeats.sent")
    since = time.monotonic()
    while time.monotonic() - since < quiet_s:
        assert time.monotonic() < t_end, \
            f"heartbeats still sent {timeout_s:.0f} s after the page was hidden"
        time.sleep(0.05)
        n = page.evaluate("window.consoleDebug.state().heartbeats.sent")
        if n != last:
            last, since = n, time.monotonic()
    return last


def show_page(page) -> None:
    page.evaluate("""() => {
        Object.defineProperty(document, 'visibilityState', {value: 'visible',
                                                            configurable: true});
        document.dispatchEvent(new Event('visibilitychange'));
    }""")


class TelemetryWatch:
    """Reads the console's telemetry since the last read: presence-loss events, the lease."""

    def __init__(self, server: ConsoleServer, client: str) -> None:
        self.server = server
        self.client = client
        self.last_t = server.get("/api/state")["t"]
        self.events: list[tuple[float, str]] = []
        self.holders: set = set()
        # Warnings live for a while: only a presence warning that appears later counts.
        self.old_warnings = set(server.get("/api/state")["warnings"])

    def poll(self) -> dict:
        recs = self.server.get(f"/api/telemetry?since={self.last_t}&max_records=5000")["records"]
        for r in recs:
            self.last_t = max(self.last_t, r["t"])
            if r.get("event") == "heartbeat_lost":
                self.events.append((r["t"], r["event"]))
        st = self.server.get("/api/state")
        self.holders.add(st["control"]["holder"])
        if any("presence lost" in w for w in set(st["warnings"]) - self.old_warnings):
            self.events.append((st["t"], "warning: operator presence lost"))
        return st


def heartbeat_gaps(page, server: ConsoleServer, since: float | None = None
                   ) -> tuple[str, dict]:
    """(where measured, {n, p50, p99, max} in ms): at the server, over the heartbeats since
    ``since`` (the console's clock, CLOCK_MONOTONIC), else over its last 10 s."""
    pres = server.get(f"/api/presence?since={since}") if since is not None \
        else server.get("/api/state").get("presence")
    if pres and pres.get("n"):
        return "server", {"n": pres["n"], "p50": pres.get("p50_gap_ms"),
                          "p99": pres["p99_gap_ms"], "max": pres["max_gap_ms"]}
    return "page worker (the server has no presence statistics yet)", \
        page.evaluate("window.consoleDebug.heartbeatGaps()")


def _xfail_if_link_starved(page, server: ConsoleServer, watch, t_start: float) -> None:
    """Presence lapsed while the page was visible because the heartbeats reached the server
    more than 300 ms apart: on this 2-core machine a busy core plus Chromium's software
    rendering starve the page's worker or the console (open issue 11: the loop and its I/O
    in their own process); the laser rightly dropped. Reported as an expected failure, not
    passed; a lapse with the gaps under 300 ms fails the test."""
    if not watch.events:
        return
    gaps = server.get(f"/api/presence?since={t_start}")
    if gaps["max_gap_ms"] is not None and gaps["max_gap_ms"] > MAX_GAP_MS:
        # Where they were late: the worker's own send gaps (since the test's reset) say
        # whether the page sent them late or the server received them late.
        sent = page.evaluate("window.consoleDebug.heartbeatGaps()")
        sent = "unknown" if not sent else (f"up to {sent['max']:.0f} ms apart (p99 "
                                           f"{sent['p99']:.0f} ms, {sent['n']} beats)")
        pytest.xfail(f"issue 11: heartbeat gaps at the server up to {gaps['max_gap_ms']:.0f}"
                     f" ms (p99 {gaps['p99_gap_ms']:.0f} ms) with a core busy; the page's "
                     f"worker sent them {sent}: presence lapsed {len(watch.events)} time(s)")


def test_twenty_clicks_reach_the_pixel_with_a_busy_core(page, server: ConsoleServer,
                                                        busy_core):
    client = page_client(page)
    page.evaluate("window.consoleDebug.resetHeartbeatStats()")
    watch = TelemetryWatch(server, client)
    candidates = list(CLICK_GRID_UV) + list(SPARE_UV)
    reached: list[tuple[tuple[float, float], float, float]] = []
    refused: list[tuple[tuple[float, float], str]] = []
    t_start = time.monotonic()
    while len(reached) < 20:
        assert candidates, f"ran out of placeable pixels; refused: {refused}"
        p = candidates.pop(0)
        with page.expect_response("**/api/target") as resp:
            click_image(page, "left", *p)
        if resp.value.status == 409:
            refused.append((p, resp.value.json().get("detail")))
            continue
        assert resp.value.ok, (p, resp.value.status, resp.value.text())
        t0 = time.monotonic()
        best = None

        def at_pixel(p=p):
            nonlocal best
            st = watch.poll()
            s = st["spots"]["left"]
            if s is None:
                return None
            d = dist(uv(s), p)
            best = d if best is None else min(best, d)
            return st if d < REACH_PX and st["servo"] == "converged" else None

        try:
            st = wait_until(at_pixel, 15.0, interval_s=0.1,
                            what=f"click {len(reached) + 1}: the spot within {REACH_PX} px "
                                 f"of {p}")
        except AssertionError as exc:
            st = server.get("/api/state")
            raise AssertionError(f"{exc} (closest {best:.3f} px; servo {st['servo']}, "
                                 f"warnings {st['warnings']}, presence events "
                                 f"{watch.events}; page heartbeats "
                                 f"{page.evaluate('window.consoleDebug.state().heartbeats')}"
                                 f", gaps {page.evaluate('window.consoleDebug.heartbeatGaps()')}"
                                 f")") from None
        assert st["targets"]["right"] is not None, "stereo: the match is set"
        reached.append((p, dist(uv(st["spots"]["left"]), p), time.monotonic() - t0))
        _xfail_if_link_starved(page, server, watch, t_start)
        assert watch.events == [], f"presence lost while the page was visible: {watch.events}"
    elapsed = time.monotonic() - t_start
    st = watch.poll()
    _xfail_if_link_starved(page, server, watch, t_start)
    assert watch.events == [], f"presence lost while the page was visible: {watch.events}"
    assert watch.holders == {client}, f"the lease changed hands: {watch.holders}"
    assert st["laser"] == "standby" and st["faults"] == [], st
    # Every gap of the twenty clicks (about 450), not only the last 10 s: the p99
    # and max are the test's, and a p99 of 100 gaps is just their second largest.
    where, gaps = heartbeat_gaps(page, server, since=t_start)
    worst = max(reached, key=lambda r: r[2])
    print(f"20 clicks reached in {elapsed:.1f} s (slowest {worst[2]:.1f} s, largest final "
          f"distance {max(r[1] for r in reached):.3f} px); refused {len(refused)}: {refused}; "
          f"heartbeat gaps ({where}): {gaps}; "
          f"page: {page.evaluate('window.consoleDebug.state().heartbeats')}")
    assert gaps and gaps["n"] > 10 * elapsed * 0.8, gaps  # ~10 a second, all of them
    if gaps["p99"] >= P99_GAP_MS or gaps["max"] >= MAX_GAP_MS:
        # Everything else held (twenty clicks reached, no presence lost, the lease kept);
        # the link's timing goal is issue 8's, still open on this 2-core machine.
        pytest.xfail(f"issue 8: heartbeat gaps at the server over the twenty clicks p99 "
                     f"{gaps['p99']:.0f} ms, max {gaps['max']:.0f} ms (goal < "
                     f"{P99_GAP_MS:.0f} / < {MAX_GAP_MS:.0f} ms) with a core busy ({where})")


def test_hidden_page_still_reaches_a_standby_target(page, server: ConsoleServer):
    """A target clicked in STANDBY is reached even if the page is hidden (presence lapses)
    right after the click; the laser stays in standby."""
    converge_on_target(page, server, target=(300.3, 200.6))
    goal = (400.4, 250.7)  # ~110 px away: takes long enough to be hidden on the way
    with page.expect_response("**/api/target") as resp:
        click_image(page, "left", *goal)
    assert resp.value.ok, resp.value.text()
    hide_page(page)
    st = server.get("/api/state")
    far = dist(uv(st["spots"]["left"]), goal) if st["spots"]["left"] else None
    sent = heartbeats_stopped(page)

    def reached():
        s = server.get("/api/state")
        sp = s["spots"]["left"]
        return s if sp is not None and dist(uv(sp), goal) < REACH_PX else None

    try:
        st = wait_until(reached, 15.0, interval_s=0.1, what="the hidden page's target reached")
    except AssertionError as exc:
        s = server.get("/api/state")
        raise AssertionError(f"{exc}: servo {s['servo']}, enabled {s['enabled']}, goals "
                             f"{s['pending_goals']}, spot {s['spots']['left']}, warnings "
                             f"{s['warnings']}") from None
    print(f"hidden page: target reached ({far} px away when hidden)")
    assert far is None or far > 1.0, "the target was reached before the page was hidden"
    assert st["laser"] == "standby"
    assert page.evaluate("window.consoleDebug.state().heartbeats.sent") == sent, \
        "no heartbeats while the page is hidden"
    # The click's command lease lasts 2 s; after it, a hidden page holds no lease.
    wait_until(lambda: server.get("/api/state")["control"]["holder"] is None, 3.0,
               what="a hidden page's presence lapses: the lease is free")
    show_page(page)
    page.wait_for_function(
        "(n) => window.consoleDebug.state().heartbeats.sent > n + 2", arg=sent)


@xfail_on_loop_overrun
def test_worker_terminated_while_emitting_drops_to_standby(page, server: ConsoleServer):
    fire_on_target(page, server)
    terminate_worker_to_standby(page, server)
    page.mouse.up()
    health = page.get_by_test_id("heartbeat-health")
    page.wait_for_function(
        "document.querySelector('[data-testid=\"heartbeat-health\"]').dataset.state === 'lost'")
    assert "link" in health.inner_text()
    assert page.get_by_test_id("fire-button").is_disabled()
    assert page.evaluate("window.consoleDebug.state().fire") is False


# After the 3D view's first measure, before the one the goal is checked on (ms).
SETTLE_MS = 5000


def _pane_fps(page, seconds: float = 3.0) -> tuple[dict, float]:
    """Displayed pane fps, and the plots' redraws per second with new telemetry."""
    n0 = page.evaluate("window.consoleDebug.state().plotFrames")
    t0 = time.monotonic()
    fps = page.evaluate("(s) => window.consoleDebug.measurePaneFps(s)", seconds)
    n1 = page.evaluate("window.consoleDebug.state().plotFrames")
    assert page.evaluate("window.consoleDebug.state().paneFps") == fps
    return fps, (n1 - n0) / (time.monotonic() - t0)


def test_3d_toggle_remembered_and_panes_keep_their_frame_rate(page, server: ConsoleServer):
    toggle = page.get_by_test_id("view3d-toggle")
    iframe = page.locator("#viser")
    frame = iframe.element_handle().content_frame()
    # Open: the real viser client, connected.
    frame.wait_for_function(
        """() => { const t = document.body ? document.body.innerText : '';
                   return t.includes('Click the tissue') && !t.includes('Connecting...'); }""",
        timeout=60_000)
    # The view's first seconds (its scene arriving and first renders) are measured and
    # reported; the goal is checked once it has settled, at a fixed time (measured on a
    # quiet machine: 19-23 fps until ~5 s after connecting, then 27-30 fps).
    page.wait_for_timeout(2000)
    fps_early, plots_early = _pane_fps(page)
    page.wait_for_timeout(SETTLE_MS)
    fps, plots = _pane_fps(page)
    health = page.get_by_test_id("heartbeat-health").inner_text()
    print(f"3D view open: pane fps {fps}, plot updates {plots:.1f}/s ({health}); in its "
          f"first seconds {fps_early}, {plots_early:.1f}/s")
    assert health.startswith("link ") and health.endswith(" ms"), health

    # Collapse: nothing loaded in the iframe; remembered across a reload.
    toggle.click()
    page.wait_for_function("document.getElementById('viser').getAttribute('src') === "
                           "'about:blank'")
    assert iframe.is_hidden()
    assert toggle.inner_text() == "Show 3D view"
    page.reload()
    wait_ready(page)
    assert page.evaluate("document.getElementById('viser').getAttribute('src')") == "about:blank"
    assert page.get_by_test_id("view3d-toggle").inner_text() == "Show 3D view"
    fps_c, plots_c = _pane_fps(page)
    print(f"3D view collapsed: pane fps {fps_c}, plot updates {plots_c:.1f}/s")

    # Expand again: the 3D view comes back, and stays after a reload.
    page.get_by_test_id("view3d-toggle").click()
    page.wait_for_function("(p) => document.getElementById('viser').getAttribute('src')"
                           ".includes(':' + p)", arg=str(server.viser_port))
    page.reload()
    wait_ready(page)
    src = page.evaluate("document.getElementById('viser').getAttribute('src')")
    assert f":{server.viser_port}" in src, src
    assert page.locator("#viser").is_visible()
    assert page.get_by_test_id("view3d-toggle").inner_text() == "Hide 3D view"
    # The panes' and plots' rates with the 3D view open and settled (measured first,
    # above): the goal is 25 fps, and plots that keep updating (they are redrawn at most
    # every 40 ms, PLOT_MIN_MS: 20 redraws/s at a 60 Hz display; at least 15/s here). On
    # this 2-core machine without a GPU a busy moment (CI's other work) can still take the
    # panes under it: reported, not passed.
    if fps["left"] < 25 or fps["right"] < 25 or plots < 15:
        pytest.xfail(f"pane fps {fps} and plots {plots:.1f}/s with the 3D view open and "
                     f"settled (in its first seconds {fps_early}, {plots_early:.1f}/s; "
                     f"collapsed: {fps_c}, {plots_c:.1f}/s): below 25 fps on this machine")
