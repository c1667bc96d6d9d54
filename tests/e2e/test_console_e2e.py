"""Browser tests of the surgeon console: the real app in a subprocess, driven through Chromium.

Run: ``.venv/bin/python -m pytest tests/e2e -m e2e -v`` (a few minutes). A full-page
screenshot of every test that did not pass goes to ``artifacts/e2e/<test-name>.png`` (and
a few tests save one of a state they reach), the console's output to
``artifacts/e2e/console.log``. Chromium must be at /usr/bin/chromium (Debian package).

Spot positions are in left-image pixels; targets and paths were chosen where the stereo
matching accepts them and the spot detector keeps the spot on the way.
"""

from __future__ import annotations

import math
import re
import time
import urllib.parse

import pytest

from .conftest import (
    ApiError,
    ConsoleServer,
    page_client,
    save_screenshot,
    wait_ready,
    xfail_on_loop_overrun,
)

pytestmark = pytest.mark.e2e

# A desired spot well inside the tissue seen through the auxiliary mirror, reachable and
# matchable in the right image. Fractional on purpose: it checks the half-pixel convention.
TARGET_UV = (352.3, 247.6)

# Candidate L-shaped paths (left image px, ~150-160 px long), starting near TARGET_UV: the
# first whose preview the console accepts is drawn with the mouse (stereo matching refuses
# some texture areas).
L_PATHS = [
    [(350.0, 245.0), (350.0, 185.0), (250.0, 185.0)],
    [(350.0, 250.0), (350.0, 190.0), (260.0, 190.0)],
    [(330.0, 250.0), (330.0, 190.0), (420.0, 190.0)],
    [(250.0, 200.0), (350.0, 200.0), (350.0, 260.0)],
]
# Later desired spots, chosen where the spot detector keeps the spot on the way there.
STOP_TARGET_UV = (310.0, 180.0)
LIST_TARGETS_UV = [(330.0, 200.0), (360.0, 215.0), (320.0, 225.0)]


# -- helpers ------------------------------------------------------------------------------------

def wait_until(predicate, timeout_s: float, interval_s: float = 0.1, what: str = "condition"):
    """Poll ``predicate`` until it returns a truthy value; that value is returned."""
    deadline = time.monotonic() + timeout_s
    last = None
    while True:
        last = predicate()
        if last:
            return last
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.1f} s waiting for {what}")
        time.sleep(interval_s)


def pane_geometry(page, camera: str) -> dict:
    """Bounding rect and borders of the overlay canvas, and its intrinsic size."""
    return page.evaluate(
        """(cam) => {
            const c = document.querySelector(`[data-camera="${cam}"] canvas`);
            const r = c.getBoundingClientRect();
            const cs = getComputedStyle(c);
            return {left: r.left, top: r.top, width: r.width, height: r.height,
                    bl: parseFloat(cs.borderLeftWidth), bt: parseFloat(cs.borderTopWidth),
                    br: parseFloat(cs.borderRightWidth), bb: parseFloat(cs.borderBottomWidth),
                    w: c.width, h: c.height};
        }""",
        camera,
    )


def image_to_client(geom: dict, u: float, v: float) -> tuple[float, float]:
    """Independent (Python) version of the page mapping: image pixel -> client px."""
    cw = geom["width"] - geom["bl"] - geom["br"]
    ch = geom["height"] - geom["bt"] - geom["bb"]
    return (geom["left"] + geom["bl"] + (u + 0.5) * cw / geom["w"],
            geom["top"] + geom["bt"] + (v + 0.5) * ch / geom["h"])


def drag_along(page, camera: str, pts, steps) -> None:
    """Press at ``pts[0]`` (image px), drag through the other points (``steps[i]`` moves
    to reach point i + 1) and release, as a hand follows the image: each move is placed
    from the pane's geometry at that moment (a banner appearing above the panes moves
    them, under load while the drag is under way)."""
    page.mouse.move(*image_to_client(pane_geometry(page, camera), *pts[0]))
    page.mouse.down()
    for a, b, n in zip(pts[:-1], pts[1:], steps, strict=True):
        for k in range(1, n + 1):
            f = k / n
            p = (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]))
            page.mouse.move(*image_to_client(pane_geometry(page, camera), *p))
    page.mouse.up()


def dist(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


def uv(p: dict | None) -> tuple[float, float] | None:
    return None if p is None else (p["u"], p["v"])


def spot_lost_note(server: ConsoleServer) -> str:
    st = server.get("/api/state")
    if st["servo"] == "spot_lost" or any(s is None for s in st["spots"].values()):
        return (f" -- the spot detector reports the spot lost (servo={st['servo']}, "
                f"spots={st['spots']}): servo/detect.py, not the page")
    return f" (state: {st})"


def point_to_polyline(p, pts) -> float:
    best = math.inf
    for a, b in zip(pts[:-1], pts[1:], strict=False):
        ax, ay = a
        dx, dy = b[0] - ax, b[1] - ay
        L2 = dx * dx + dy * dy
        f = 0.0 if L2 == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / L2))
        best = min(best, math.hypot(p[0] - ax - f * dx, p[1] - ay - f * dy))
    return best


def frame_signature(page, camera: str) -> list[int]:
    """A coarse fingerprint of the live image currently shown in a pane."""
    return page.evaluate(
        """(cam) => {
            const img = document.querySelector(`[data-camera="${cam}"] img`);
            const c = document.createElement('canvas');
            c.width = 160; c.height = 120;
            const ctx = c.getContext('2d', {willReadFrequently: true});
            ctx.drawImage(img, 0, 0, 160, 120);
            const d = ctx.getImageData(0, 0, 160, 120).data;
            const sig = new Array(48).fill(0);
            for (let y = 0; y < 120; y++) for (let x = 0; x < 160; x++) {
                const k = (Math.floor(y / 20) * 8 + Math.floor(x / 20));
                const i = (y * 160 + x) * 4;
                sig[k] += d[i] + 2 * d[i + 1] + d[i + 2];
            }
            return sig;
        }""",
        camera,
    )


# -- 1. page loads ------------------------------------------------------------------------------

def test_page_loads(page, server: ConsoleServer, page_errors):
    assert page.title() == "Laser Servo Console"
    for cam in ("left", "right"):
        pane = page.locator(f'[data-camera="{cam}"]')
        assert pane.is_visible(), f"{cam} pane not visible"
        assert pane.locator("img.stream").count() == 1
        assert pane.locator("img.dose").count() == 1  # the dose heat map, hidden until dose
        assert pane.locator("canvas").count() == 1
    stop = page.locator("#btn-estop")
    assert stop.is_visible()
    assert stop.inner_text().strip() == "STOP"
    box = stop.bounding_box()
    assert box["width"] >= 100 and box["height"] >= 50, box
    assert page.evaluate("getComputedStyle(document.getElementById('btn-estop')).position") \
        == "fixed"
    # The token left the address bar but stays in sessionStorage.
    assert "token=" not in page.url
    assert page.evaluate("sessionStorage.getItem('laserConsoleToken')") == server.token
    page.wait_for_function("document.getElementById('st-servo').textContent === 'idle'")
    page.wait_for_timeout(500)  # let a few telemetry frames render
    assert page_errors.own(server.base_url) == [], page_errors.own(server.base_url)
    assert page.locator("#last-error").is_hidden()
    assert page.locator("#auth-banner").is_hidden()


# -- 2. live images -----------------------------------------------------------------------------

def test_live_images(page, server: ConsoleServer):
    for cam in ("left", "right"):
        page.wait_for_function(
            f"document.querySelector('[data-camera=\"{cam}\"] img').naturalWidth === 640")
        assert page.evaluate(
            f"document.querySelector('[data-camera=\"{cam}\"] img').naturalHeight") == 480
        src = page.evaluate(f"document.querySelector('[data-camera=\"{cam}\"] img').src")
        assert f"/api/stream/{cam}?token=" in src
    # The status shows the server's frame rate.
    page.wait_for_function("parseFloat(document.getElementById('st-fps').textContent) > 20",
                           timeout=10_000)
    # Each pane shows its camera's dropped / late frames and frame age, as the state has them;
    # the bar shows the running calibration check.
    st = server.get("/api/state")
    for cam in ("left", "right"):
        text = page.get_by_test_id(f"camhealth-{cam}").inner_text()
        assert re.fullmatch(r"dropped \d+ · late \d+ · skew [\d.]+ ms · age \d+ ms", text), text
        assert st["cameras"][cam]["dropped"] == 0
        # ... and the exposure advice of its spot (the simulated spot clips).
        advice = page.get_by_test_id(f"spotexp-{cam}")
        advice.wait_for(state="visible", timeout=5_000)
        assert re.fullmatch(r"spot saturated \d+ %", advice.inner_text()), advice.inner_text()
        assert advice.get_attribute("data-advice") == "saturated"
        # The caption stays one line with it, and with the cursor read-out of a pointer over
        # the image: a read-out that appears must not move the image (a click aimed from
        # the pane's geometry would land a line lower).
        page.mouse.move(*image_to_client(pane_geometry(page, cam), 320.0, 240.0))
        page.wait_for_function(f"document.getElementById('cursor-{cam}').textContent !== ''")
        lines = page.evaluate(f"""(() => {{
            const f = document.querySelector('[data-camera="{cam}"] figcaption');
            const lineHeight = parseFloat(getComputedStyle(f).fontSize) * 1.6;
            return f.getBoundingClientRect().height / lineHeight; }})()""")
        assert lines <= 1.0, f"the {cam} caption wraps ({lines:.2f} line heights)"
    page.wait_for_function(
        "document.getElementById('calibration-health').textContent.startsWith('calib ')")
    assert page.get_by_test_id("calibration-health").get_attribute("data-state") == "ok"
    # The pictures change: move the spot and watch both images.
    before = {cam: frame_signature(page, cam) for cam in ("left", "right")}
    # The page holds the control lease (it heartbeats): the harness acts as the page.
    server.post("/api/target", {"camera": "left", "u": 360.0, "v": 260.0},
                client=page_client(page))

    def changed(cam):
        now = frame_signature(page, cam)
        return sum(abs(a - b) for a, b in zip(now, before[cam], strict=True)) > 0

    for cam in ("left", "right"):
        wait_until(lambda cam=cam: changed(cam), 10.0, what=f"the {cam} image to change")


# -- click mapping (pure function) ----------------------------------------------------------------

def test_client_to_image_mapping(page):
    out = page.evaluate(
        """() => {
            const f = window.consoleDebug.clientToImage;
            const rect = {left: 100, top: 50, width: 324, height: 244};
            const border = {left: 2, top: 2, right: 2, bottom: 2};
            const size = {width: 640, height: 480};
            return [f(102, 52, rect, border, size),        // content corner
                    f(102 + 160, 52 + 120, rect, border, size),  // content centre
                    f(424 - 2, 294 - 2, rect, border, size)];    // opposite corner
        }""")
    assert out[0] == pytest.approx({"u": -0.5, "v": -0.5})
    assert out[1] == pytest.approx({"u": 319.5, "v": 239.5})
    assert out[2] == pytest.approx({"u": 639.5, "v": 479.5})
    # Round trip on the live pane and against the Python mapping.
    geom = pane_geometry(page, "left")
    assert geom["w"] == 640 and geom["h"] == 480
    assert geom["bl"] > 0, "the pane has a CSS border: the mapping must account for it"
    x, y = image_to_client(geom, *TARGET_UV)
    back = page.evaluate(f"window.consoleDebug.paneClientToImage('left', {x}, {y})")
    assert (back["u"], back["v"]) == pytest.approx(TARGET_UV, abs=1e-6)


# -- 3. click = desired spot ----------------------------------------------------------------------

def test_click_sets_target_and_spot_reaches_it(page, server: ConsoleServer):
    geom = pane_geometry(page, "left")
    x, y = image_to_client(geom, *TARGET_UV)
    page.mouse.click(x, y)
    st = wait_until(lambda: (s := server.get("/api/state"))["targets"]["left"] and s, 5.0,
                    what="the target to be set")
    tgt = uv(st["targets"]["left"])
    assert dist(tgt, TARGET_UV) < 1.0, f"target {tgt} vs clicked pixel {TARGET_UV}"
    assert st["targets"]["right"] is not None, "stereo: the match in the right image is set"

    def reached():
        s = server.get("/api/state")
        return s if (s["error_px"] is not None and s["error_px"] < 0.5
                     and s["spots"]["left"] is not None) else None

    try:
        st = wait_until(reached, 10.0, interval_s=0.2, what="error_px < 0.5")
    except AssertionError as exc:
        raise AssertionError(str(exc) + spot_lost_note(server)) from None
    assert dist(uv(st["spots"]["left"]), TARGET_UV) < 1.0
    # The overlay knows the target too; the status shows the small error.
    page.wait_for_function("parseFloat(document.getElementById('st-error').textContent) < 0.5")
    page.wait_for_function(
        "['servoing', 'converged'].includes(document.getElementById('st-servo').dataset.state)")


# -- 4. drawn path: preview, follow --------------------------------------------------------------

def _choose_path(server: ConsoleServer, speed: float, client: str) -> tuple[list, dict]:
    reasons = []
    for pts in L_PATHS:
        try:
            res = server.post("/api/path", {"camera": "left", "points": [list(p) for p in pts],
                                            "speed_px_s": speed, "preview": True},
                              client=client)
            return pts, res
        except ApiError as exc:
            reasons.append(f"{pts}: {exc.detail}")
    pytest.fail("no candidate L path accepted by the console:\n" + "\n".join(reasons))


def test_pattern_tool_drag_previews_and_runs_a_circle(page, server: ConsoleServer):
    """The pattern tool: press at the centre, drag out the radius; the circle is previewed
    (both images), then run like a path and ends where it started."""
    centre, radius = TARGET_UV, 20.0
    page.get_by_test_id("tool-pattern").check()
    page.select_option("#sel-pattern", "circle")
    page.fill("#in-speed", "100")
    drag_along(page, "left", [centre, (centre[0] + radius, centre[1])], steps=(12,))
    prev = page.wait_for_function(
        "(() => { const p = window.consoleDebug.state().preview; return p && p.result; })()",
        timeout=10_000).json_value()
    assert prev["pattern"] == "circle" and prev["preview"] is True
    left = prev["paths"]["left"]
    # Independently: every point of a circle of the dragged radius about the press point
    # (the drag is placed to within the mapping's rounding, < 0.5 px).
    r = [dist(q, centre) for q in left]
    assert max(abs(x - radius) for x in r) < 1.0, (min(r), max(r))
    assert prev["length_px"] == pytest.approx(2 * math.pi * radius, rel=0.03)
    assert prev["paths"]["right"] and len(prev["paths"]["right"]) == len(left)
    assert server.get("/api/state")["pending_goals"] == 0, "a preview must not start anything"
    last_t = server.get("/api/state")["t"]
    page.locator("#btn-follow").click()
    page.wait_for_function("document.getElementById('btn-follow').disabled")
    # Around the circle (through the far side), then converged where it started.
    far = (centre[0] - radius, centre[1])
    nearest_far, final = math.inf, None
    deadline = time.monotonic() + 30.0
    while final is None and time.monotonic() < deadline:
        for rec in server.get(f"/api/telemetry?since={last_t}&max_records=5000")["records"]:
            last_t = max(last_t, rec["t"])
            spot = uv(rec["spots"]["left"])
            if spot is not None:
                nearest_far = min(nearest_far, dist(spot, far))
            if nearest_far < 1.5 and rec["servo"] == "converged":
                final = rec
        time.sleep(0.3)
    assert final is not None, (f"no converged run around the circle in 30 s (closest to "
                               f"its far side: {nearest_far:.1f} px)" + spot_lost_note(server))
    assert dist(uv(final["spots"]["left"]), left[-1]) < 1.0
    assert final["laser"] == "standby"  # nothing armed: the aiming beam only
    page.get_by_test_id("tool-pattern").evaluate("(el) => { el.checked = false; }")
    page.check("input[name=tool][value=target]")


def test_drawn_path_previewed_and_followed(page, server: ConsoleServer):
    speed = 100.0
    pts, _ = _choose_path(server, speed, page_client(page))
    page.fill("#in-speed", str(speed))
    drag_along(page, "left", pts, steps=(25, 15))

    # Preview: drawn dashed, nothing started yet.
    prev = page.wait_for_function(
        "(() => { const p = window.consoleDebug.state().preview; return p && p.result; })()",
        timeout=10_000).json_value()
    assert prev["preview"] is True
    assert 140 < prev["length_px"] < 175, prev["length_px"]
    left = prev["paths"]["left"]
    assert dist(left[0], pts[0]) < 1.5 and dist(left[-1], pts[-1]) < 1.5, (left[0], left[-1])
    assert prev["paths"]["right"] and len(prev["paths"]["right"]) == len(left)
    assert server.get("/api/state")["pending_goals"] == 0, "a preview must not start anything"
    follow = page.locator("#btn-follow")
    assert follow.is_enabled()
    t0 = server.get("/api/state")["t"]
    follow.click()
    page.wait_for_function("document.getElementById('btn-follow').disabled")

    # Follow the telemetry until converged at the path end.
    end = tuple(left[-1])
    spots: list[tuple[float, float]] = []
    last_t = t0
    deadline = time.monotonic() + 25.0
    final = None
    while time.monotonic() < deadline:
        recs = server.get(f"/api/telemetry?since={last_t}&max_records=5000")["records"]
        for r in recs:
            last_t = max(last_t, r["t"])
            s = r["spots"]["left"]
            if s is not None:
                spots.append((s["u"], s["v"]))
            if (r["servo"] == "converged" and r["targets"]["left"] is not None
                    and dist(uv(r["targets"]["left"]), end) < 0.5):
                final = r
        if final is not None:
            break
        time.sleep(0.3)
    if final is None:
        raise AssertionError("the servo did not converge at the path end within 25 s"
                             + spot_lost_note(server))
    assert dist(uv(final["spots"]["left"]), end) < 1.0
    # It went through the path: by the corner (the look-ahead of 1/gain s rounds it off a
    # little), and close to the polyline from its start on.
    corner = min(dist(s, pts[1]) for s in spots)
    assert corner < 8.0, f"the spot passed {corner:.1f} px from the corner"
    k0 = next(i for i, s in enumerate(spots) if dist(s, left[0]) < 1.5)
    off = max(point_to_polyline(s, left) for s in spots[k0:])
    assert off < 6.0, f"the spot left the path by {off:.1f} px"
    print(f"path: corner passed at {corner:.2f} px, max deviation {off:.2f} px, "
          f"{len(spots)} spot samples")
    page.wait_for_function("document.getElementById('st-servo').dataset.state === 'converged'")


# -- 5. the viser 3D view -------------------------------------------------------------------------

def test_viser_iframe_connects(page, server: ConsoleServer):
    info = server.get("/api/info")
    assert info["viser_url"] == f"http://127.0.0.1:{server.viser_port}"
    iframe = page.locator("#viser")
    # Loaded from the other loopback name (its own renderer process), with a lower pixel
    # ratio when WebGL is software-rendered (it is here).
    src = urllib.parse.urlsplit(iframe.get_attribute("src"))
    assert (src.scheme, src.hostname, src.port, src.path.rstrip("/")) == \
        ("http", "localhost", server.viser_port, ""), src
    view = page.evaluate("window.consoleDebug.state().view3d")
    if view["software"]:
        assert urllib.parse.parse_qs(src.query).get("fixedDpr") == ["0.5"], src
    assert page.locator("#viser-link").get_attribute("href").rstrip("/") == info["viser_url"]
    frame = iframe.element_handle().content_frame()
    assert frame is not None
    # The client is loaded, no longer "Connecting...", and shows GUI text the console's
    # server sent over viser's websocket.
    frame.wait_for_function(
        """() => {
            const t = document.body ? document.body.innerText : '';
            return t.includes('Click the tissue') && !t.includes('Connecting...');
        }""",
        timeout=60_000)
    frame.wait_for_selector("canvas", state="attached", timeout=30_000)


# -- 6. STOP -------------------------------------------------------------------------------------

def test_stop_button_stops(page, server: ConsoleServer):
    server.post("/api/target", {"camera": "left", "u": STOP_TARGET_UV[0],
                                "v": STOP_TARGET_UV[1]}, client=page_client(page))
    wait_until(lambda: (s := server.get("/api/state"))["pending_goals"] >= 1
               and s["servo"] != "idle", 5.0, what="the servo to run towards a goal")
    page.wait_for_function("document.getElementById('st-servo').dataset.state !== 'idle'")
    page.click("#btn-estop")

    def stopped():
        s = server.get("/api/state")
        return s if s["servo"] == "stopped" and s["pending_goals"] == 0 else None

    # The stop latches: servo "stopped", the "stop" fault, laser standby.
    st = wait_until(stopped, 3.0, what="servo stopped with no goals")
    assert st["enabled"] is False
    assert [f["code"] for f in st["faults"]] == ["stop"], st["faults"]
    assert st["laser"] == "standby"
    page.wait_for_function("document.getElementById('st-servo').dataset.state === 'stopped'")
    page.wait_for_function("document.getElementById('st-goals').textContent === '0'")


# -- extras: refused commands, click tools, mono mode, token ---------------------------------------

def test_refused_click_shows_reason(page, server: ConsoleServer):
    # The right edge of the left image sees no tissue through the auxiliary mirror.
    geom = pane_geometry(page, "left")
    page.mouse.click(*image_to_client(geom, 620.0, 240.0))
    err = page.locator("#last-error")
    err.wait_for(state="visible")
    assert "not visible" in err.inner_text()
    assert server.get("/api/state")["pending_goals"] == 0


def test_target_list_and_undo(page, server: ConsoleServer):
    page.check('input[name="tool"][value="targets"]')
    geom = pane_geometry(page, "left")
    for p in LIST_TARGETS_UV:
        page.mouse.click(*image_to_client(geom, *p))
    page.wait_for_function("window.consoleDebug.state().targetList.points.length === 3")
    page.click("#btn-undo")  # drops the last local point, nothing sent
    page.wait_for_function("window.consoleDebug.state().targetList.points.length === 2")
    assert server.get("/api/state")["pending_goals"] == 0
    # A low gain, so that the first target is still being approached when the undo below
    # reaches the server (at the default gain it is reached within a second, sooner than
    # a click and a poll take on a loaded machine: the undo then dropped the only goal
    # left, the second, and the count below was 0).
    client = page_client(page)
    gain = server.get("/api/config")["gain"]
    server.patch("/api/config", {"gain": 0.05}, client=client)
    try:
        page.click("#btn-visit")
        # (pending_goals is the loop's live count, targets come from its last record)
        st = wait_until(lambda: (s := server.get("/api/state"))["pending_goals"] == 2
                        and s["targets"]["left"] is not None and s, 5.0,
                        what="two queued targets")
        assert dist(uv(st["targets"]["left"]), LIST_TARGETS_UV[0]) < 1.0
        page.click("#btn-undo")  # nothing drawn: drops the last queued goal on the server
        st = wait_until(lambda: (s := server.get("/api/state"))["pending_goals"] == 1 and s,
                        5.0, what="one goal after undo")
        assert st["servo"] != "converged", "the first target was reached too soon"
        assert dist(uv(st["targets"]["left"]), LIST_TARGETS_UV[0]) < 1.0, \
            "the first target stays, the second was dropped"
        page.click("#btn-clear")
        wait_until(lambda: server.get("/api/state")["pending_goals"] == 0, 5.0,
                   what="no goals after clear")
    finally:
        server.patch("/api/config", {"gain": gain}, client=client)


def test_mono_mode_hides_right_pane(page, server: ConsoleServer):
    try:
        page.select_option("#sel-mode", "mono")
        page.wait_for_function(
            "document.querySelector('[data-camera=\"right\"]').hidden === true")
        assert page.locator('[data-camera="right"]').is_hidden()
        assert page.locator('[data-camera="left"]').is_visible()
        wait_until(lambda: server.get("/api/config")["mode"] == "mono", 5.0, what="mono mode")
        page.select_option("#sel-mode", "stereo")
        page.wait_for_function(
            "document.querySelector('[data-camera=\"right\"]').hidden === false")
        wait_ready(page)
    finally:
        server.patch("/api/config", {"mode": "stereo"}, client=page_client(page))


@pytest.mark.no_autoload
def test_missing_and_wrong_token(page, server: ConsoleServer):
    page.goto(server.base_url + "/")
    banner = page.locator("#auth-banner")
    banner.wait_for(state="visible")
    assert "No access token" in banner.inner_text()
    page.goto(server.base_url + "/?token=not-the-right-token")
    banner.wait_for(state="visible")
    page.wait_for_function(
        "document.getElementById('auth-message').textContent.includes('rejected')")
    # Pasting the right token recovers.
    page.fill("#token-input", server.token)
    page.click("#token-form button[type=submit]")
    banner.wait_for(state="hidden")
    wait_ready(page)


@pytest.mark.no_autoload
def test_a_silent_telemetry_socket_is_replaced(page, server: ConsoleServer):
    """The main socket stays open but carries nothing (dropped here by routing it through
    Playwright): the page shows "no telemetry", lets go of it after 4 s and opens a new one,
    on which telemetry flows again. Heartbeats (the worker's own socket) are not touched."""
    routes = []

    def route(ws):
        upstream = ws.connect_to_server()
        n = len(routes)
        routes.append(ws)
        # The first connection goes silent after its first messages; the next ones forward.
        state = {"passed": 0}

        def to_page(message):
            state["passed"] += 1
            if n > 0 or state["passed"] <= 5:
                ws.send(message)

        upstream.on_message(to_page)
        ws.on_message(upstream.send)

    page.route_web_socket(lambda url: "/ws?" in url and "role=presence" not in url, route)
    page.goto(server.page_url)
    wait_ready(page)
    t0 = time.monotonic()
    page.wait_for_function("document.getElementById('conn').dataset.state === 'stale'",
                           timeout=10_000)
    page.wait_for_function("window.consoleDebug.state().wsRenewals >= 1", timeout=10_000)
    renewed_after_s = time.monotonic() - t0
    t_before = page.evaluate("window.consoleDebug.state().telemetry.t")
    page.wait_for_function(
        f"window.consoleDebug.state().telemetry.t > {t_before} + 0.5 && "
        "window.consoleDebug.state().wsState === 'open'", timeout=10_000)
    st = page.evaluate("window.consoleDebug.state()")
    assert st["wsRenewals"] == 1, st["wsRenewals"]
    assert len(routes) == 2
    assert renewed_after_s < 6.0, renewed_after_s
    assert page.locator("#conn").inner_text() == "live"


def test_the_page_does_not_lay_itself_out_at_every_frame(page, server: ConsoleServer):
    """Telemetry arrives ~40 times a second, but the status figures are shown 4 times a
    second and no text is written unless it changed: on a page without a GPU each layout
    (and the repaint after it) is CPU the heartbeats need. Measured with Chromium's own
    counter (CDP ``Performance.getMetrics``) over 4 s, a bound in time; the animation frames
    drawn in the same window are printed beside it (a layout at every frame before: 75 in
    74 frames)."""
    cdp = page.context.new_cdp_session(page)
    cdp.send("Performance.enable")

    def layouts() -> float:
        m = {x["name"]: x["value"] for x in cdp.send("Performance.getMetrics")["metrics"]}
        return m["LayoutCount"]

    page.evaluate("""() => { window.__frames = 0;
        const f = () => { window.__frames++; requestAnimationFrame(f); };
        requestAnimationFrame(f); }""")
    page.wait_for_timeout(500)
    n0, f0 = layouts(), page.evaluate("window.__frames")
    page.wait_for_timeout(4000)
    n1, f1 = layouts(), page.evaluate("window.__frames")
    frames = f1 - f0
    n = n1 - n0
    print(f"{n:.0f} layouts in {frames} animation frames over 4 s")
    # Two read-outs at 4 Hz (the status figures, the link's gap) and a few other changes:
    # bounded in time, whatever the frame rate (a layout per frame fails this down to 12
    # frames per second).
    assert n / 4.0 < 12.0, f"{n:.0f} layouts in 4 s ({frames} animation frames)"


def _overlay_alpha(page, camera: str, points) -> list[int]:
    return page.evaluate(
        """([cam, pts]) => {
            const c = document.querySelector(`[data-camera="${cam}"] canvas`);
            const ctx = c.getContext('2d');
            return pts.map(([u, v]) => {
                const x = Math.round(u + 0.5), y = Math.round(v + 0.5);
                let a = 0;  // max alpha in a 3x3 neighbourhood
                const d = ctx.getImageData(x - 1, y - 1, 3, 3).data;
                for (let i = 3; i < d.length; i += 4) a = Math.max(a, d[i]);
                return a;
            });
        }""",
        [camera, [list(p) for p in points]],
    )


def test_cursor_epipolar_line_in_other_image(page, server: ConsoleServer):
    F = server.get("/api/info")["F_left_right"]
    p = (300.0, 300.0)
    geom = pane_geometry(page, "left")
    page.mouse.move(*image_to_client(geom, *p))
    a, b, c = (sum(F[i][j] * x for j, x in enumerate((p[0], p[1], 1.0))) for i in range(3))
    assert abs(b) > abs(a), "expected a roughly horizontal epipolar line"
    on_line = [(u, -(a * u + c) / b) for u in range(100, 540, 4)]
    page.wait_for_function("window.consoleDebug.state().telemetry !== null")
    page.wait_for_timeout(200)  # a few animation frames
    alpha = _overlay_alpha(page, "right", on_line)
    drawn = sum(1 for x in alpha if x > 0) / len(alpha)
    assert drawn > 0.4, f"epipolar line l = F p not drawn in the right image ({drawn:.0%})"
    page.mouse.move(5, 5)  # leave the panes: the line goes away
    page.wait_for_timeout(200)
    alpha = _overlay_alpha(page, "right", on_line)
    assert sum(1 for x in alpha if x > 0) / len(alpha) < 0.1


def test_shift_click_corrects_the_match(page, server: ConsoleServer):
    # Each click placed from the pane's geometry just before it (a warning or banner that
    # appears in between moves the panes).
    with page.expect_response("**/api/target") as first:
        click_image(page, "left", *TARGET_UV)
    matched = first.value.json()["targets"]["right"]
    corrected = (matched["u"] + 2.0, matched["v"] + 1.0)
    page.keyboard.down("Shift")
    with page.expect_response("**/api/target") as second:
        click_image(page, "right", *corrected)
    page.keyboard.up("Shift")
    res = second.value
    assert res.ok, res.text()
    assert res.request.post_data_json["correct"] is True
    right = res.json()["targets"]["right"]
    assert dist((right["u"], right["v"]), corrected) < 1.0
    left = res.json()["targets"]["left"]
    assert dist((left["u"], left["v"]), TARGET_UV) < 1.0, "the lead target must not move"


# -- 7. treatment laser: indicator, arm, hold to fire, release, disarm ---------------------------

RELEASE_S = 0.5  # releasing the fire button / closing the page: emission ends within this


def indicator(page) -> dict:
    """The emission indicator's state attribute and its text."""
    return page.evaluate(
        """() => {
            const el = document.querySelector('[data-testid="laser-indicator"]');
            return {state: el.dataset.state, text: el.innerText};
        }""")


def wait_indicator(page, state: str, timeout_ms: int = 5_000) -> None:
    page.wait_for_function(
        "(s) => document.querySelector('[data-testid=\"laser-indicator\"]').dataset.state === s",
        arg=state, timeout=timeout_ms)


def wait_laser(server: ConsoleServer, state: str, timeout_s: float) -> float:
    """Poll /api/state until the laser is in ``state``; returns the seconds it took."""
    t0 = time.monotonic()
    seen: list[str] = []

    def reached() -> bool:
        st = server.get("/api/state")
        seen.append(st["laser"])
        return st["laser"] == state

    try:
        wait_until(reached, timeout_s, interval_s=0.04, what=f"laser {state!r} in /api/state")
    except AssertionError as exc:
        st = server.get("/api/state")
        raise AssertionError(f"{exc}; laser seen {seen}, then {st['laser']}; faults "
                             f"{st['faults']}, warnings {st['warnings']}") from None
    return time.monotonic() - t0


def click_image(page, camera: str, u: float, v: float) -> None:
    """Click image pixel (u, v), with the pane's geometry measured just before (banners
    appearing above the panes move them), the page scrolled to the top (where the sticky
    laser bar covers none of the images)."""
    page.evaluate("window.scrollTo(0, 0)")
    page.mouse.click(*image_to_client(pane_geometry(page, camera), u, v))


def converge_on_target(page, server: ConsoleServer, target=TARGET_UV) -> dict:
    """Click the target in the left image and wait until the servo converged on it."""
    click_image(page, "left", *target)

    def converged():
        s = server.get("/api/state")
        return s if (s["servo"] == "converged" and s["error_px"] is not None
                     and s["error_px"] < 0.5) else None

    try:
        return wait_until(converged, 12.0, interval_s=0.1, what="servo converged on the target")
    except AssertionError as exc:
        raise AssertionError(str(exc) + spot_lost_note(server)) from None


def press_fire_button(page) -> None:
    """Move the mouse onto the HOLD TO FIRE button and press (and hold) it."""
    box = page.get_by_test_id("fire-button").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()


def fire_on_target(page, server: ConsoleServer) -> None:
    """Arm, converge on the target, press and hold HOLD TO FIRE: until the server and the
    page's indicator both say the laser is emitting."""
    page.get_by_test_id("arm-button").click()
    wait_indicator(page, "ready")
    converge_on_target(page, server)
    press_fire_button(page)
    wait_laser(server, "emitting", 3.0)
    wait_indicator(page, "emitting")


def terminate_worker_to_standby(page, server: ConsoleServer, who: str = "") -> float:
    """Terminate the page's presence worker while emitting; the seconds until the server
    says STANDBY (asserted under 0.3 s)."""
    t0 = time.monotonic()
    assert page.evaluate("window.consoleDebug.terminatePresenceWorker()") is True
    wait_until(lambda: server.get("/api/state")["laser"] == "standby", 1.0,
               interval_s=0.02, what="laser standby after the presence worker stopped")
    dt = time.monotonic() - t0
    print(f"{who}presence worker terminated while emitting -> standby in {dt * 1e3:.0f} ms")
    assert dt < 0.3, f"standby {dt * 1e3:.0f} ms after the worker stopped"
    return dt


def close_page_to_standby(page, server: ConsoleServer, who: str = "") -> dict:
    """Close the page while it holds the fire button: STANDBY within :data:`RELEASE_S`, then
    the lease released and the servo stopped; returns that state."""
    t0 = time.monotonic()
    page.close()  # still holding the button
    wait_until(lambda: server.get("/api/state")["laser"] == "standby", RELEASE_S,
               interval_s=0.04, what="laser standby after the page closed")
    dt = time.monotonic() - t0
    print(f"{who}page closed while emitting -> standby in {dt * 1e3:.0f} ms")
    assert dt < RELEASE_S
    # The lease went with the page, and the motion started under its presence stopped.
    st = wait_until(lambda: (s := server.get("/api/state"))["control"]["holder"] is None
                    and not s["enabled"] and s, 2.0, what="lease released and servo stopped")
    assert st["laser"] == "standby" and st["pending_goals"] == 0
    return st


@xfail_on_loop_overrun
def test_arm_hold_to_fire_release_disarm(page, server: ConsoleServer, artifacts_dir):
    ind = page.get_by_test_id("laser-indicator")
    fire = page.get_by_test_id("fire-button")
    assert ind.is_visible()
    box = ind.bounding_box()
    assert box["height"] >= 40 and box["y"] < 150, f"indicator not big and at the top: {box}"
    got = indicator(page)
    assert got["state"] == "standby" and "STANDBY" in got["text"], got
    assert fire.is_disabled(), "no firing in standby"

    page.get_by_test_id("arm-button").click()
    wait_indicator(page, "ready")
    assert server.get("/api/state")["laser"] == "ready"
    assert "READY" in ind.inner_text()
    assert fire.is_enabled()
    # Nothing to aim at yet: the unmet conditions are listed.
    page.wait_for_function(
        "document.getElementById('laser-indicator').innerText.includes('on_target')")
    text = ind.inner_text()
    assert "waiting for:" in text and "presence" in text and "on_target" in text, text

    st = converge_on_target(page, server)
    assert st["laser"] == "ready", "converged but nobody holds the fire button: ready only"
    assert st["fire_conditions"] == {"armed": True, "presence": False, "tracked": True,
                                     "on_target": True, "outside_zones": True,
                                     "no_fault": True, "calibrated": True,
                                     "under_fluence_limit": True, "anchored": True}, \
        st["fire_conditions"]
    page.wait_for_function(
        """() => { const t = document.getElementById('laser-indicator').innerText;
                   return t.includes('waiting for: presence') && !t.includes('on_target'); }""")

    # Hold to fire.
    page.evaluate("window.consoleDebug.resetHeartbeatStats()")
    press_fire_button(page)
    wait_indicator(page, "emitting", timeout_ms=3_000)
    wait_laser(server, "emitting", 2.0)
    assert "EMITTING" in ind.inner_text()
    assert page.evaluate("getComputedStyle(document.getElementById('laser-indicator'), "
                         "'::after').animationName") == "emit-pulse", \
        "the indicator pulses when emitting"
    # Held for 1.2 s: the 100 ms heartbeats keep presence up, emission does not flicker.
    states = []
    t_end = time.monotonic() + 1.2
    while time.monotonic() < t_end:
        states.append(server.get("/api/state")["laser"])
        time.sleep(0.06)
    assert set(states) == {"emitting"}, f"emission interrupted while held: {states}"
    save_screenshot(page, artifacts_dir / "test_arm_hold_to_fire_emitting.png")
    hb = page.evaluate("window.consoleDebug.state().heartbeats")
    assert hb["maxGapMs"] < 300, f"heartbeat gap {hb['maxGapMs']:.0f} ms (timeout 300 ms)"

    # Release: back to READY within 0.5 s.
    page.mouse.up()
    dt = wait_laser(server, "ready", RELEASE_S)
    print(f"release -> ready in {dt * 1e3:.0f} ms; max heartbeat gap {hb['maxGapMs']:.0f} ms "
          f"over {len(states)} samples")
    wait_indicator(page, "ready")
    assert page.evaluate("window.consoleDebug.state().fireSent") is False

    page.get_by_test_id("disarm-button").click()
    wait_indicator(page, "standby")
    assert server.get("/api/state")["laser"] == "standby"
    assert "STANDBY" in ind.inner_text()
    page.wait_for_function(
        "document.querySelector('[data-testid=\"fire-button\"]').disabled === true")


@xfail_on_loop_overrun
def test_closing_the_page_while_emitting_drops_to_standby(page, server: ConsoleServer,
                                                          artifacts_dir):
    fire_on_target(page, server)
    save_screenshot(page, artifacts_dir / "test_closing_the_page_while_emitting.png")
    holder = page_client(page)
    assert server.get("/api/state")["control"]["holder"] == holder
    close_page_to_standby(page, server)


@xfail_on_loop_overrun
def test_fire_key_and_sliding_off_the_button(page, server: ConsoleServer):
    """The F key held down fires as the button does; sliding the pointer off the button
    (still pressed) stops firing, as releasing does."""
    page.get_by_test_id("arm-button").click()
    wait_indicator(page, "ready")
    converge_on_target(page, server)
    page.keyboard.down("f")
    wait_laser(server, "emitting", 2.0)
    wait_indicator(page, "emitting")
    page.keyboard.up("f")
    wait_laser(server, "ready", RELEASE_S)

    press_fire_button(page)
    wait_laser(server, "emitting", 2.0)
    box = page.get_by_test_id("fire-button").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] + 60, steps=3)
    wait_laser(server, "ready", RELEASE_S)
    page.mouse.up()
    assert page.evaluate("window.consoleDebug.state().fire") is False


def _dose_centroid(page, camera: str):
    """(u, v, n): the centroid of the dose overlay's opaque pixels as the page shows it."""
    return page.evaluate("""(cam) => {
        const img = document.querySelector(`[data-camera="${cam}"] img.dose`);
        const c = document.createElement("canvas");
        c.width = img.naturalWidth; c.height = img.naturalHeight;
        const g = c.getContext("2d");
        g.drawImage(img, 0, 0);
        const d = g.getImageData(0, 0, c.width, c.height).data;
        let su = 0, sv = 0, n = 0;
        for (let i = 3; i < d.length; i += 4) {
          if (d[i] === 0) continue;
          const p = (i - 3) / 4;
          su += p % c.width; sv += Math.floor(p / c.width); n++;
        }
        return n ? [su / n, sv / n, n] : null;
    }""", camera)


@xfail_on_loop_overrun
def test_dose_settings_readout_and_heat_map(page, server: ConsoleServer):
    """The dose box sets the spot (a bad value is refused naming the field); firing is
    counted in the readout and drawn as a heat map over the spot in both images."""
    page.get_by_test_id("dose-clear-button").click()
    page.fill("#in-power", "3")
    page.fill("#in-spot", "0.4")
    page.fill("#in-limit", "")
    page.get_by_test_id("dose-apply-button").click()
    wait_until(lambda: server.get("/api/dose?stride=100")["power_w"] == 3.0, 5.0,
               what="power applied")
    page.fill("#in-spot", "-1")
    page.get_by_test_id("dose-apply-button").click()
    page.wait_for_function("document.getElementById('last-error-text').textContent"
                           ".includes('spot_diameter_mm')")
    assert server.get("/api/dose?stride=100")["spot_diameter_mm"] == 0.4  # unchanged
    page.fill("#in-spot", "0.4")

    page.get_by_test_id("arm-button").click()
    wait_indicator(page, "ready")
    converge_on_target(page, server)
    page.keyboard.down("f")
    wait_laser(server, "emitting", 3.0)
    time.sleep(0.5)
    page.keyboard.up("f")
    wait_laser(server, "ready", RELEASE_S)
    dose = server.get("/api/state")["dose"]
    assert dose["energy_j"] == pytest.approx(3.0 * dose["emitting_s"], rel=1e-3)
    assert dose["emitting_s"] > 0.3
    page.wait_for_function("document.getElementById('dose-readout').textContent"
                           f".startsWith('{dose['energy_j']:.2f} J')", timeout=5_000)
    # Both heat maps shown, of the final dose (they refresh once a second while it grows).
    page.wait_for_function("""(e) => { const d = window.consoleDebug.state().dose;
        return ["left", "right"].every((c) => d[c].shown && d[c].loaded &&
                                              Number(d[c].energy) === e); }""",
                           arg=dose["energy_j"], timeout=10_000)
    spots = server.get("/api/state")["spots"]
    for cam in ("left", "right"):
        u, v, n = _dose_centroid(page, cam)
        assert n > 10
        assert abs(u - spots[cam]["u"]) < 2.0 and abs(v - spots[cam]["v"]) < 2.0, (cam, u, v)
    page.get_by_test_id("disarm-button").click()
    wait_indicator(page, "standby")


@xfail_on_loop_overrun
def test_hidden_page_stops_firing_and_presence(page, server: ConsoleServer):
    """Hiding the page (another tab, minimised) sends fire=false at once and then no more
    heartbeats: the laser stops emitting, and 300 ms later presence lapses (standby, the
    servo stops)."""
    page.get_by_test_id("arm-button").click()
    wait_indicator(page, "ready")
    converge_on_target(page, server)
    page.keyboard.down("f")
    wait_laser(server, "emitting", 3.0)
    t0 = time.monotonic()
    page.evaluate("""() => {
        Object.defineProperty(document, 'visibilityState', {value: 'hidden',
                                                            configurable: true});
        document.dispatchEvent(new Event('visibilitychange'));
    }""")
    wait_until(lambda: server.get("/api/state")["laser"] != "emitting", RELEASE_S,
               interval_s=0.04, what="emission to stop when the page is hidden")
    st = wait_until(lambda: (s := server.get("/api/state"))["laser"] == "standby"
                    and not s["enabled"] and s, 2.0, what="presence lost: standby, servo off")
    print(f"hidden page: standby and servo stopped after {time.monotonic() - t0:.2f} s")
    assert st["pending_goals"] == 0
    sent = page.evaluate("window.consoleDebug.state().heartbeats.sent")
    page.wait_for_timeout(400)
    assert page.evaluate("window.consoleDebug.state().heartbeats.sent") == sent, \
        "no heartbeats while the page is hidden"
    page.keyboard.up("f")
    page.evaluate("""() => {
        Object.defineProperty(document, 'visibilityState', {value: 'visible',
                                                            configurable: true});
        document.dispatchEvent(new Event('visibilitychange'));
    }""")
    page.wait_for_function(
        "(n) => window.consoleDebug.state().heartbeats.sent > n + 2", arg=sent)


# -- 8. no-fire zones ---------------------------------------------------------------------------

def _overlay_rgba(page, camera: str, points) -> list[list[int]]:
    """RGBA of the overlay canvas at image pixels (u, v)."""
    return page.evaluate(
        """([cam, pts]) => {
            const c = document.querySelector(`[data-camera="${cam}"] canvas`);
            const ctx = c.getContext('2d');
            return pts.map(([u, v]) => Array.from(
                ctx.getImageData(Math.round(u + 0.5), Math.round(v + 0.5), 1, 1).data));
        }""",
        [camera, [list(p) for p in points]],
    )


def test_draw_no_fire_zone_refuses_target_inside(page, server: ConsoleServer, artifacts_dir):
    u0, v0 = TARGET_UV
    draw = page.get_by_test_id("zone-draw-button")

    # Escape cancels a zone being drawn: nothing is sent.
    draw.click()
    click_image(page, "left", u0 - 80, v0 - 60)
    click_image(page, "left", u0 - 40, v0 - 60)
    page.wait_for_function("window.consoleDebug.state().zoneDraft?.points.length === 2")
    page.keyboard.press("Escape")
    page.wait_for_function("window.consoleDebug.state().zoneMode === false")
    assert server.get("/api/zones")["zones"] == []

    # Four vertices around the target, then a double-click closes the polygon.
    verts = [(u0 - 30, v0 - 25), (u0 + 30, v0 - 25), (u0 + 30, v0 + 25), (u0 - 30, v0 + 25)]
    draw.click()
    for vx in verts:
        click_image(page, "left", *vx)
    page.wait_for_function("window.consoleDebug.state().zoneDraft?.points.length === 4")
    page.mouse.dblclick(*image_to_client(pane_geometry(page, "left"), *verts[-1]))
    zones = wait_until(lambda: server.get("/api/zones")["zones"], 5.0, what="the zone posted")
    assert len(zones) == 1, zones
    zone = zones[0]
    assert zone["camera"] == "left"
    assert len(zone["points"]) == 4, zone["points"]
    for got, want in zip(zone["points"], verts, strict=True):
        assert dist(got, want) < 1.0, (got, want)
    page.wait_for_function("window.consoleDebug.state().zoneMode === false")

    # Listed, and drawn on the left overlay as a red translucent polygon.
    item = page.locator(f'#zone-list li[data-zone-id="{zone["id"]}"]')
    item.wait_for(state="visible")
    assert f"Zone {zone['id']}" in item.inner_text()
    inside = [(u0 - 22, v0 - 17), (u0 + 22, v0 - 17), (u0 + 22, v0 + 17), (u0 - 22, v0 + 17)]
    page.wait_for_timeout(200)  # a few animation frames
    for rgba in _overlay_rgba(page, "left", inside):
        r, g, b, a = rgba
        assert 0 < a < 255 and r > g and r > b, f"not a red translucent fill: {rgba}"
    assert all(px[3] == 0 for px in _overlay_rgba(page, "right", inside)), \
        "a left-image zone is not drawn on the right image"
    save_screenshot(page, artifacts_dir / "test_draw_no_fire_zone_drawn.png")

    # A target inside the zone is refused with the server's message; no target is set.
    with page.expect_response("**/api/target") as resp:
        click_image(page, "left", u0, v0)
    assert resp.value.status == 409
    err = page.locator("#last-error")
    err.wait_for(state="visible")
    assert f"no-fire zone {zone['id']}" in err.inner_text(), err.inner_text()
    st = server.get("/api/state")
    assert st["pending_goals"] == 0 and st["targets"]["left"] is None, st

    # Deleted from the list.
    item.get_by_role("button", name="Delete").click()
    wait_until(lambda: server.get("/api/zones")["zones"] == [], 5.0, what="the zone deleted")
    page.wait_for_function("document.querySelectorAll('#zone-list li').length === 0")


# -- 9. latching STOP and RESET -------------------------------------------------------------------

def test_stop_latches_until_reset(page, server: ConsoleServer):
    page.click("#btn-estop")
    banner = page.get_by_test_id("fault-banner")
    banner.wait_for(state="visible")
    assert "stop" in banner.inner_text() and "stop requested" in banner.inner_text()
    assert page.get_by_test_id("recover-button").is_hidden(), "no spot_lost: no recovery"
    st = server.get("/api/state")
    assert st["servo"] == "stopped" and [f["code"] for f in st["faults"]] == ["stop"], st

    # Latched: a click target is refused with the server's message ...
    with page.expect_response("**/api/target") as resp:
        click_image(page, "left", *TARGET_UV)
    assert resp.value.status == 409
    err = page.locator("#last-error")
    err.wait_for(state="visible")
    text = err.inner_text()
    assert "stop" in text and "reset" in text, text
    st = server.get("/api/state")
    assert st["pending_goals"] == 0 and st["targets"]["left"] is None
    # ... and so is arming.
    page.get_by_test_id("arm-button").click()
    page.wait_for_function(
        "document.getElementById('last-error-text').textContent.includes('cannot arm')")
    assert server.get("/api/state")["laser"] == "standby"

    page.get_by_test_id("reset-button").click()
    banner.wait_for(state="hidden")
    st = server.get("/api/state")
    assert st["faults"] == [] and st["servo"] == "idle", st
    # Targets are accepted again.
    click_image(page, "left", *TARGET_UV)
    st = wait_until(lambda: (s := server.get("/api/state"))["targets"]["left"] and s, 5.0,
                    what="the target set after RESET")
    assert dist(uv(st["targets"]["left"]), TARGET_UV) < 1.0


# -- 10. the control lease: a second page watches ----------------------------------------------

def test_second_page_watches_and_is_refused(page, server: ConsoleServer, browser,
                                            artifacts_dir):
    first = page_client(page)
    assert first.startswith("page-") and len(first) == 13, first
    assert server.get("/api/state")["control"]["holder"] == first
    page.evaluate("window.consoleDebug.resetHeartbeatStats()")
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        second = context.new_page()
        second.set_default_timeout(15_000)
        second.goto(server.page_url)
        wait_ready(second)
        second_id = page_client(second)
        assert second_id.startswith("page-") and second_id != first
        # Both pages heartbeat; the first one keeps the lease unless its heartbeats paused
        # for 300 ms while the second one loaded (a starved machine): then the second one
        # took it over, and the roles below swap.
        gap = page.evaluate("window.consoleDebug.state().heartbeats.maxGapMs")
        holder = server.get("/api/state")["control"]["holder"]
        assert holder in (first, second_id), holder
        if holder == first:
            holder_page, watcher = page, second
        else:
            print(f"the second page took control over (first page's largest heartbeat gap "
                  f"{gap:.0f} ms while it loaded)")
            holder_page, watcher = second, page
        banner = watcher.get_by_test_id("watch-banner")
        banner.wait_for(state="visible")
        assert "Watching" in banner.inner_text() and holder in banner.inner_text()
        holder_page.wait_for_function("document.getElementById('watch-banner').hidden")
        assert watcher.get_by_test_id("fire-button").is_disabled()

        # The watcher's target click is refused with the server's message naming the holder.
        with watcher.expect_response("**/api/target") as resp:
            click_image(watcher, "left", *TARGET_UV)
        assert resp.value.status == 409
        err = watcher.locator("#last-error")
        err.wait_for(state="visible")
        assert f"control is held by '{holder}'" in err.inner_text(), err.inner_text()
        st = server.get("/api/state")
        assert st["pending_goals"] == 0 and st["targets"]["left"] is None
        hb = watcher.evaluate("window.consoleDebug.state().heartbeats")
        assert hb["refused"] > 0 and holder in (hb["lastError"] or ""), hb

        # STOP is never blocked by the lease.
        watcher.click("#btn-estop")
        wait_until(lambda: "stop" in [f["code"] for f in server.get("/api/state")["faults"]],
                   3.0, what="the watcher's STOP latched")
        for pg in (page, second):
            pg.get_by_test_id("fault-banner").wait_for(state="visible")
        save_screenshot(second, artifacts_dir / "test_second_page_watches_second.png")
    finally:
        context.close()


# -- last: shutdown with a browser attached --------------------------------------------------------

def test_console_shuts_down_cleanly_with_page_open(page, server: ConsoleServer):
    """SIGTERM while a console page is open (MJPEG streams and the WebSocket live): the
    process must exit promptly and cleanly (its clean-up ran: mirror held, 3D view closed)
    and free both ports. The page then reports the lost link."""
    wait_ready(page)
    out = server.stop(timeout_s=10.0)
    assert out["returncode"] == 0, (
        f"the console exited with code {out['returncode']} (-15: killed by the re-raised "
        f"SIGTERM, so main()'s clean-up did not run)")
    assert "Laser console stopped." in server.log_text(), "main()'s clean-up did not run"
    page.wait_for_function("document.getElementById('conn').dataset.state === 'closed'")
