"""Browser test of tissue tracking on breathing tissue: the console started with
``--tissue-motion breathing`` (0.25 Hz, 2 mm peak, about 40 px in the image; tissue tracking
on by default), its page in the default layout (3D view embedded).

A point clicked on the tissue in the left image is anchored to the tissue; the laser spot
must follow that tissue point. The simulated bench's ground truth in ``GET /api/state``
(``truth.target_mm``: where the clicked tissue point is now; ``truth.spot_mm``: where the
beam hits the tissue now; world frame, mm) says how well: after 2 s of convergence, over
the next 6 s (wall clock), their distance stays within ``MAX_ERR_MM`` and its RMS below
``RMS_ERR_MM``. The target (``targets.left`` in the state; the target marker drawn on the
page's left overlay canvas, found by its colour) must move with the tissue, and the anchor
must stay tracked (``anchors[0].ok``, ``fire_conditions.anchored``).

The simulated bench's clock counts servo-loop periods, so the tissue breathes in simulated
time: with this page open the loop does not keep its 500 Hz and 8 s of wall clock are only
about 2 s of simulated time (a half breathing cycle); the summary printed says how much.

The module has its own console (module-scoped ``console_server`` and ``browser`` fixtures
overriding the package's; the package's default console is paused meanwhile), so the
package's ``server`` and ``page`` fixtures use it here and the default console elsewhere.
The samples are written to ``artifacts/e2e/tissue_motion_samples.json``.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest

from .conftest import ConsoleServer, chromium, pause_default_console, running_console
from .test_console_e2e import click_image, dist

pytestmark = pytest.mark.e2e

TISSUE_ARGS = ("--tissue-motion", "breathing")
CLICK_UV = (300.0, 260.0)  # on the tissue, near the image centre (left image px)
# Times on the simulated bench's clock (the state's t): it counts loop periods, and the
# tissue breathes on it, so a loop slowed by the page's load slows the breathing with it.
RUN_S = 6.0  # simulated seconds sampled after the click (more than half a breath)
SETTLE_S = 2.0  # convergence: the first 2 simulated seconds are not judged
WALL_LIMIT_S = 120.0  # the run must cover RUN_S within this much real time
SAMPLE_S = 0.05  # GET /api/state every ~50 ms
MAX_ERR_MM = 0.15  # |truth.target_mm - truth.spot_mm| after SETTLE_S, max
RMS_ERR_MM = 0.05  # ... and RMS
MIN_TARGET_TRAVEL_PX = 10.0  # the target must move more than this (left image)
MARKER_SAMPLE_MS = 200  # the page's target marker is located about every 200 ms
MARKER_VS_TELEMETRY_PX = 1.0  # drawn marker vs the telemetry it was drawn from
MIN_SETTLED_MARKERS = 8  # overlay samples judged after convergence


@pytest.fixture(scope="module")
def console_server(artifacts_dir: Path):
    """This module's console, ``--tissue-motion breathing``, on free ports (its log is
    ``artifacts/e2e/console-tissue-motion.log``); the default console is stopped first so
    that the two do not share the 2 cores (the ``server`` fixture starts it again for any
    later module)."""
    pause_default_console()
    with running_console(artifacts_dir, "console-tissue-motion.log",
                         "sessions-tissue-motion.sqlite", extra_args=TISSUE_ARGS) as server:
        yield server


@pytest.fixture(scope="module")
def browser(playwright_sync, console_server: ConsoleServer):
    """Chromium for this module; it depends on this module's console so that it closes
    before that console stops (an open MJPEG stream keeps its graceful shutdown waiting)."""
    with chromium(playwright_sync) as b:
        yield b


# The page's target marker (COLORS.target "#ff4df0", a cross drawn by static/js/overlay.js
# from the telemetry's targets) located in the left overlay canvas about every
# MARKER_SAMPLE_MS: the centroid of its magenta pixels (canvas pixels are image pixels; the
# cross is drawn at (u + 0.5, v + 0.5), so the centroid of pixel indices is (u, v)), with
# the telemetry's target it was drawn from. The sampler runs in an animation-frame callback
# queued after the page's own (main.js frame(), which redraws the overlays when new
# telemetry came), so the canvas and consoleDebug's telemetry belong together.
START_MARKER_SAMPLER = """(periodMs) => {
    const c = document.querySelector('[data-camera="left"] canvas');
    const ctx = c.getContext('2d');
    const out = [];
    let last = -Infinity;
    window.__markerSamples = out;
    window.__markerRun = true;
    function sample(now) {
        if (!window.__markerRun) return;
        if (now - last >= periodMs) {
            last = now;
            const d = ctx.getImageData(0, 0, c.width, c.height).data;
            let n = 0, su = 0, sv = 0;
            for (let i = 0, k = 0; i < d.length; i += 4, k++) {
                if (d[i] > 200 && d[i + 1] < 140 && d[i + 2] > 180 && d[i + 3] > 200) {
                    n++; su += k % c.width; sv += Math.floor(k / c.width);
                }
            }
            const t = window.consoleDebug.state().telemetry;
            const tg = t && t.targets ? t.targets.left : null;
            out.push({t: now, n, u: n ? su / n : null, v: n ? sv / n : null,
                      tel: tg ? [tg.u, tg.v] : null});
        }
        requestAnimationFrame(sample);
    }
    // Queued from inside a frame callback: after the page's frame() from then on.
    requestAnimationFrame(() => requestAnimationFrame(sample));
}"""
STOP_MARKER_SAMPLER = """() => {
    window.__markerRun = false;
    return window.__markerSamples;
}"""


def _extent(points) -> float:
    """The largest distance between two of the points."""
    return max((dist(a, b) for i, a in enumerate(points) for b in points[i + 1:]),
               default=0.0)


def test_spot_follows_breathing_tissue(page, server: ConsoleServer, artifacts_dir: Path):
    assert server.extra_args == TISSUE_ARGS
    st = server.get("/api/state")
    assert st["tissue_tracking"] is True, "tissue tracking is not on with --tissue-motion"
    assert "truth" in st, "no ground truth in /api/state on the simulated bench"

    page.evaluate(START_MARKER_SAMPLER, MARKER_SAMPLE_MS)
    with page.expect_response("**/api/target") as res_info:
        click_image(page, "left", *CLICK_UV)
    t_click = time.monotonic()
    t_click_page_ms = page.evaluate("performance.now()")
    res = res_info.value
    assert res.ok, f"the click at {CLICK_UV} was refused: HTTP {res.status} {res.text()}"
    clicked = res.json()["targets"]["left"]
    assert dist((clicked["u"], clicked["v"]), CLICK_UV) < 1.0, clicked

    samples = []
    t_sim0 = server.get("/api/state")["t"]
    while (now := time.monotonic()) - t_click < WALL_LIMIT_S:
        s = server.get("/api/state")
        if s["t"] - t_sim0 >= RUN_S:
            break
        tr = s.get("truth") or {}
        tgt, spot = tr.get("target_mm"), tr.get("spot_mm")
        anchors = s.get("anchors") or []
        samples.append({
            "t": now - t_click, "t_state": s["t"], "t_sim": s["t"] - t_sim0,
            "err_mm": None if tgt is None or spot is None else math.dist(tgt, spot),
            "target_mm": tgt, "spot_mm": spot,
            "target_left": None if s["targets"]["left"] is None
            else (s["targets"]["left"]["u"], s["targets"]["left"]["v"]),
            "spot_left": None if s["spots"]["left"] is None
            else (s["spots"]["left"]["u"], s["spots"]["left"]["v"]),
            "servo": s["servo"], "error_px": s["error_px"],
            "anchor_ok": anchors[0]["ok"] if anchors else None,
            "anchor_reason": anchors[0]["reason"] if anchors else "no anchor",
            "anchored": s["fire_conditions"].get("anchored"),
            "loop_hz": s["loop_hz"], "fps": s["fps"], "late_steps": s["late_steps"],
            "overruns": s["overruns"], "max_late_ms": s["max_late_ms"],
            "warnings": s["warnings"], "faults": [f["code"] for f in s["faults"]],
        })
        time.sleep(max(0.0, SAMPLE_S - (time.monotonic() - now)))
    # The page's overlay is sampled in its animation frames, which a page busy with the
    # software-rendered 3D view gets few of (issue 8): wait, within the wall limit, for
    # enough of them after convergence (the state samples above are not extended).
    settle_wall_ms = next((x["t"] for x in samples if x["t_sim"] >= SETTLE_S), 0.0) * 1e3
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        so_far = page.evaluate("window.__markerSamples.slice()")
        if sum(m["t"] - t_click_page_ms >= settle_wall_ms and m["n"] > 0
               for m in so_far) >= MIN_SETTLED_MARKERS:
            break
        time.sleep(0.5)
    markers = page.evaluate(STOP_MARKER_SAMPLER)
    (artifacts_dir / "tissue_motion_samples.json").write_text(
        json.dumps({"state": samples, "marker": markers}, indent=1))

    assert samples[-1]["t_sim"] >= RUN_S - 0.1, \
        (f"the loop ran only {samples[-1]['t_sim']:.2f} s of simulated time in "
         f"{WALL_LIMIT_S:.0f} s (loop {samples[-1]['loop_hz']:.0f} Hz)")
    judged = [x for x in samples if x["t_sim"] >= SETTLE_S]
    assert len(judged) >= 20, f"only {len(judged)} samples of /api/state after {SETTLE_S} s"
    missing = [x for x in judged if x["err_mm"] is None]
    assert not missing, f"no ground truth in {len(missing)} samples, first: {missing[0]}"
    errs = [x["err_mm"] for x in judged]
    worst = max(judged, key=lambda x: x["err_mm"])
    rms = math.sqrt(sum(e * e for e in errs) / len(errs))
    travel = _extent([x["target_left"] for x in samples if x["target_left"] is not None])
    # The simulated bench's clock (the state's t) counts loop periods: it runs slower than
    # the wall clock when the loop cannot keep its rate, and the tissue breathes slower.
    sim_s = samples[-1]["t_state"] - samples[0]["t_state"]
    wall_s = samples[-1]["t"] - samples[0]["t"]
    summary = (f"{len(judged)} samples after {SETTLE_S:.0f} s: target-spot distance max "
               f"{max(errs):.4f} mm (at t={worst['t']:.2f} s), RMS {rms:.4f} mm; "
               f"targets.left travelled {travel:.1f} px; {wall_s:.1f} s sampled = "
               f"{sim_s:.2f} s of simulated time (loop {samples[-1]['loop_hz']:.0f} Hz)")
    print(f"\n[tissue motion] {summary}")

    not_ok = [x for x in judged if x["anchor_ok"] is not True or x["anchored"] is not True]
    assert not not_ok, (f"the anchor was not tracked in {len(not_ok)} of {len(judged)} "
                        f"samples after {SETTLE_S:.0f} s, first at t={not_ok[0]['t']:.2f} s: "
                        f"anchors[0].ok={not_ok[0]['anchor_ok']}, "
                        f"fire_conditions.anchored={not_ok[0]['anchored']} "
                        f"({not_ok[0]['anchor_reason']}); {summary}")
    assert max(errs) <= MAX_ERR_MM, f"{summary}; worst sample {worst}"
    assert rms < RMS_ERR_MM, summary
    assert travel > MIN_TARGET_TRAVEL_PX, \
        f"the target did not move with the tissue: {summary}"

    # The page draws the target marker where the (moving) telemetry says: over the whole
    # run it travels with the tissue; after SETTLE_S (the spot's ring, drawn over the cross,
    # no longer covers it off-centre) its centre is the telemetry's target.
    found = [m for m in markers if m["n"] > 0 and m["tel"] is not None]
    assert len(found) >= 0.8 * len(markers) > 0, \
        f"the target marker was found in {len(found)} of {len(markers)} overlay samples"
    drawn_travel = _extent([(m["u"], m["v"]) for m in found])
    settled = [m for m in found if m["t"] - t_click_page_ms >= settle_wall_ms]
    assert len(settled) >= MIN_SETTLED_MARKERS, \
        f"only {len(settled)} overlay samples after convergence (of {len(markers)})"
    off = sorted(dist((m["u"], m["v"]), m["tel"]) for m in settled)
    print(f"[tissue motion] page marker: {len(found)} samples, travelled {drawn_travel:.1f} "
          f"px; after {SETTLE_S:.0f} s off the telemetry's target by max {off[-1]:.2f} px "
          f"(median {off[len(off) // 2]:.2f} px)")
    assert drawn_travel > MIN_TARGET_TRAVEL_PX, \
        f"the drawn target marker moved only {drawn_travel:.1f} px"
    assert off[-1] <= MARKER_VS_TELEMETRY_PX, \
        (f"the drawn target marker is up to {off[-1]:.2f} px from the telemetry's target "
         f"(median {off[len(off) // 2]:.2f} px)")
