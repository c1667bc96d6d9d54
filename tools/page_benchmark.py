"""The console page in a real browser: heartbeat gaps at the server, pane and plot rates.

    python -m tools.page_benchmark [--seconds 20] [--busy 0,1] [--no-viser] [--loop-process]
                                   [--loop-priority N]

Starts ``python -m app`` (simulated stereo bench, 3D view embedded as the page shows it by
default, normal priority, recording to a temporary file) and Debian's headless Chromium
(software WebGL, no GPU) on the page. For each load level in ``--busy`` (0: quiet; 1: one
other process keeps a core busy), it clicks a new target in the left image every 2.5 s for
``--seconds`` and measures:

- the gaps between the page's heartbeats as they reach the server (p50 / p99 / max, ms;
  ``GET /api/presence?since=``), and whether presence was ever lost;
- the frames per second each image pane displayed, and the plot redraw rate;
- the clicks whose target the spot reached (within 0.2 px) and the loop rate.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import secrets
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import httpx

from tests._net import free_port

__all__ = ["main", "run"]

FPS_WINDOW_S = 1.0  # the panes' rate is measured over this after each click's wait

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]
# Placeable targets in the left image (lit tissue, matched in the right image, reachable).
CLICKS_UV = [(352.3, 247.6), (310.0, 180.0), (330.0, 200.0), (360.0, 215.0),
             (320.0, 225.0), (290.0, 240.0), (380.0, 250.0), (340.0, 270.0)]
CLICK_EVERY_S = 2.5


def _busy(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def _image_to_client(pg, camera: str, u: float, v: float) -> tuple[float, float]:
    g = pg.evaluate(
        """(cam) => {
            const c = document.querySelector(`[data-camera="${cam}"] canvas`);
            const r = c.getBoundingClientRect(); const cs = getComputedStyle(c);
            return {left: r.left, top: r.top, width: r.width, height: r.height,
                    bl: parseFloat(cs.borderLeftWidth), bt: parseFloat(cs.borderTopWidth),
                    br: parseFloat(cs.borderRightWidth), bb: parseFloat(cs.borderBottomWidth),
                    w: c.width, h: c.height};
        }""", camera)
    cw, ch = g["width"] - g["bl"] - g["br"], g["height"] - g["bt"] - g["bb"]
    return (g["left"] + g["bl"] + (u + 0.5) * cw / g["w"],
            g["top"] + g["bt"] + (v + 0.5) * ch / g["h"])


def _phase(pg, client: httpx.Client, seconds: float, busy: int) -> dict:
    procs = _busy(busy)
    try:
        time.sleep(1.0)
        t0 = time.monotonic()
        d0 = pg.evaluate("window.consoleDebug.state()")
        reached = clicked = 0
        fps_samples: list[dict] = []
        k = 0
        while time.monotonic() - t0 < seconds:
            uv = CLICKS_UV[k % len(CLICKS_UV)]
            k += 1
            pg.mouse.click(*_image_to_client(pg, "left", *uv))
            clicked += 1
            t_click = time.monotonic()
            ok = False
            while time.monotonic() - t_click < CLICK_EVERY_S:
                st = client.get("/api/state").json()
                spot = st["spots"].get("left")
                if (spot is not None and st["error_px"] is not None
                        and abs(spot["u"] - uv[0]) < 0.2 and abs(spot["v"] - uv[1]) < 0.2):
                    ok = True
                time.sleep(0.25)
            reached += ok
            # The page's meter runs only while asked (it costs the page a decode per frame).
            fps_samples.append(pg.evaluate("(s) => window.consoleDebug.measurePaneFps(s)",
                                           FPS_WINDOW_S))
        d1 = pg.evaluate("window.consoleDebug.state()")
        wall = time.monotonic() - t0
        gaps = client.get("/api/presence", params={"since": t0}).json()
        st = client.get("/api/state").json()
        recs = client.get("/api/telemetry", params={"max_records": 5000}).json()["records"]
        lost = sum(r["event"] == "heartbeat_lost" for r in recs if r["clock"] >= t0)
        panes = {c: round(min(s.get(c, 0.0) for s in fps_samples), 1)
                 for c in ("left", "right")} if fps_samples else {}
        return {
            "busy_processes": busy,
            "heartbeat_gaps_ms": {k: gaps.get(k) for k in ("n", "p50_gap_ms", "p99_gap_ms",
                                                           "max_gap_ms")},
            "presence_lost_events": lost,
            "pane_fps_min": panes,
            "plot_redraws_hz": round((d1["plotFrames"] - d0["plotFrames"]) / wall, 1),
            "clicks": clicked,
            "clicks_reached_0p2px": reached,
            "loop_hz": st["loop_hz"],
            "warnings": st["warnings"],
        }
    finally:
        for p in procs:
            p.kill()
            p.wait()


def run(seconds: float = 20.0, *, busy_levels: Sequence[int] = (0, 1),
        viser: bool = True, loop_process: bool = False,
        loop_priority: int | None = None) -> dict:
    from playwright.sync_api import sync_playwright

    port, vport = free_port(), free_port()
    token = secrets.token_urlsafe(12)
    tmp = tempfile.TemporaryDirectory(prefix="laser-page-bench-")
    cmd = [sys.executable, "-m", "app", "--port", str(port), f"--token={token}",
           "--db", str(Path(tmp.name) / "bench.sqlite")]
    cmd += ["--viser-port", str(vport)] if viser else ["--no-viser"]
    cmd += ["--loop-process"] if loop_process else []
    cmd += [] if loop_priority is None else ["--loop-priority", str(loop_priority)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    client = httpx.Client(base_url=base, timeout=10.0,
                          headers={"Authorization": f"Bearer {token}",
                                   "X-Client-Id": "page-benchmark"})
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                if client.get("/api/state").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the console did not start")
            time.sleep(0.2)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                         args=CHROMIUM_ARGS)
            try:
                pg = browser.new_context(viewport={"width": 1280, "height": 800}).new_page()
                pg.goto(f"{base}/?token={token}")
                pg.wait_for_function(
                    """() => { const d = window.consoleDebug && window.consoleDebug.state();
                               return d && d.hasInfo && d.wsState === 'open' && d.telemetry &&
                                 ['left', 'right'].every(c => { const i = document
                                   .querySelector(`[data-camera="${c}"] img`);
                                   return i && i.naturalWidth > 0; }); }""",
                    timeout=60_000)
                time.sleep(3.0)  # the 3D view loads
                # Clicks are refused with 409 from a watching page: wait for control.
                pg.wait_for_function("() => { const d = window.consoleDebug.state(); "
                                     "return d.control && d.control.holder === d.clientId; }",
                                     timeout=20_000)
                phases = [_phase(pg, client, seconds, b) for b in busy_levels]
                endpoint = pg.evaluate("window.consoleDebug.state().heartbeats.endpoint")
            finally:
                browser.close()
        process = client.get("/api/state").json().get("loop_process") or {}
        return {"seconds_per_phase": seconds, "viser_embedded": viser,
                "loop": "own process" if loop_process else "in the web process",
                "loop_priority": process.get("priority", "normal (in-process)"),
                "heartbeats_to": endpoint,
                "chromium": "headless, software WebGL", "phases": phases}
    finally:
        client.close()
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
        tmp.cleanup()


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.page_benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each phase (s)")
    ap.add_argument("--busy", default="0,1",
                    help="comma-separated numbers of busy processes, one phase each")
    ap.add_argument("--no-viser", action="store_true", help="without the 3D view")
    ap.add_argument("--loop-process", action="store_true",
                    help="the console's servo loop in its own process (python -m app "
                         "--loop-process)")
    ap.add_argument("--loop-priority", type=int, default=None, metavar="N",
                    help="with --loop-process: its SCHED_FIFO priority (0: normal priority; "
                         "default the console's, 10)")
    args = ap.parse_args(argv)
    try:
        levels = [int(x) for x in args.busy.split(",") if x.strip()]
    except ValueError:
        ap.error("--busy must be comma-separated integers, e.g. 0,1")
    if not args.seconds > 0 or not levels or min(levels) < 0:
        ap.error("--seconds must be positive and --busy non-negative integers")
    print(json.dumps(run(args.seconds, busy_levels=levels, viser=not args.no_viser,
                         loop_process=args.loop_process, loop_priority=args.loop_priority),
                     indent=2, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
