"""Servo loop timing under web load; prints one JSON object.

    python -m tools.loop_benchmark [--seconds 20] [--busy 0|1|2] [--loop-process]
                                   [--page] [--period-ms 2] [--loop-priority 10] [--floor]

Starts ``python -m app`` (simulated stereo bench, recording on, no 3D view unless
``--page``) on free ports and loads it as issue 11 describes: two MJPEG streams, one
WebSocket receiving telemetry, a client reading ``/api/telemetry`` twice a second; with
``--page`` also the console page itself in headless Chromium (default layout, the 3D view
embedded, software WebGL). ``--busy N`` starts N processes that keep a core busy each, at
normal priority. The step intervals come from the loop's own clock in the telemetry records
(every step: consecutive iterations only), so they are what the loop did, not what a
client saw. Reported: steps per second, interval p50 / p99 / max, steps more than 5 and
10 ms apart, the steps' own work (camera read, detection, control: ``step_work_*``), the
loop's late steps and ``loop_overrun`` faults, the loop process's scheduling priority
and, with ``--page``, the gaps between the page's heartbeats as they reached the console.
Every run also reports the CPU time the hypervisor took from this machine meanwhile
(``steal_pct``, :mod:`tools.machine`). ``--floor`` runs, instead of the console, an empty
loop on the same schedule and priority under the same ``--busy`` load: the step intervals
no loop code can beat on this machine at this moment.
"""

from __future__ import annotations

import argparse
import json
import secrets
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import httpx
import numpy as np
from websockets.sync.client import connect

from tests._net import free_port

from .machine import StealMeter
from .page_benchmark import CHROMIUM, _busy

__all__ = ["main", "run"]


def _mjpeg(base: str, token: str, camera: str, stop: threading.Event) -> None:
    try:
        with httpx.stream("GET", f"{base}/api/stream/{camera}?token={token}",
                          timeout=10) as r:
            for _ in r.iter_bytes():
                if stop.is_set():
                    return
    except httpx.HTTPError:
        pass


def _websocket(port: int, token: str, stop: threading.Event) -> None:
    try:
        with connect(f"ws://127.0.0.1:{port}/ws?token={token}&client=bench-ws") as ws:
            while not stop.is_set():
                ws.recv(timeout=5)
    except Exception:  # noqa: BLE001 - the console stopping ends it
        pass


def _page(base: str, token: str, stop: threading.Event) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM,
                                     args=["--no-sandbox", "--disable-gpu"])
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(f"{base}/?token={token}")
        while not stop.wait(0.2):
            pass
        browser.close()


def run(seconds: float = 20.0, *, busy: int = 0, loop_process: bool = False,
        page: bool = False, period_ms: float = 2.0, loop_priority: int = 10) -> dict:
    port = free_port()
    token = secrets.token_urlsafe(12)
    tmp = tempfile.TemporaryDirectory()
    cmd = [sys.executable, "-m", "app", "--port", str(port), f"--token={token}",
           "--db", str(Path(tmp.name) / "s.sqlite"), f"--period-ms={period_ms}",
           f"--loop-priority={loop_priority}"]
    cmd += ["--viser-port", str(free_port())] if page else ["--no-viser"]
    if loop_process:
        cmd.append("--loop-process")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {token}"}
    stop = threading.Event()
    hogs: list[subprocess.Popen] = []
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                httpx.get(f"{base}/api/state", headers=headers, timeout=2).raise_for_status()
                break
            except httpx.HTTPError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError("the console did not start") from None
                time.sleep(0.3)
        clients = [threading.Thread(target=_mjpeg, args=(base, token, c, stop), daemon=True)
                   for c in ("left", "right")]
        clients.append(threading.Thread(target=_websocket, args=(port, token, stop),
                                        daemon=True))
        if page:
            clients.append(threading.Thread(target=_page, args=(base, token, stop),
                                            daemon=True))
        for t in clients:
            t.start()
        hogs = _busy(busy)
        time.sleep(2.0)  # streams and page running
        clock: dict[int, float] = {}
        work: dict[int, float] = {}  # the step's own time: camera read, detection, control
        steal = StealMeter().start()
        first = httpx.get(f"{base}/api/state", headers=headers).json()
        t_presence = time.monotonic()  # the console's clock too (CLOCK_MONOTONIC)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            recs = httpx.get(f"{base}/api/telemetry", params={"max_records": 5000},
                             headers=headers, timeout=10).json()["records"]
            clock.update((r["iteration"], r["clock"]) for r in recs)
            work.update((r["iteration"], r["detect_s"] + r["control_s"]) for r in recs)
            time.sleep(0.5)
        last = httpx.get(f"{base}/api/state", headers=headers).json()
        steal.stop()
        presence = httpx.get(f"{base}/api/presence", params={"since": t_presence},
                             headers=headers).json() if page else None
    finally:
        stop.set()
        for h in hogs:
            h.kill()
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
        tmp.cleanup()
    its = np.array(sorted(clock))
    work_ms = np.array([work[i] for i in its]) * 1e3
    t = np.array([clock[i] for i in its])
    consecutive = np.diff(its) == 1
    dt_ms = np.diff(t)[consecutive] * 1e3
    span_s = float(t[-1] - t[0])
    faults = [f["code"] for f in last.get("faults", [])]
    return {
        "seconds": seconds, "busy_cores": busy, "page": page, "period_ms": period_ms,
        "loop": "own process" if loop_process else "in-process",
        "priority": (last.get("loop_process") or {}).get("priority", "normal (in-process)"),
        "steps_per_s": round((its[-1] - its[0]) / span_s, 1) if span_s > 0 else None,
        "intervals": int(dt_ms.size),
        "interval_p50_ms": round(float(np.percentile(dt_ms, 50)), 3),
        "interval_p99_ms": round(float(np.percentile(dt_ms, 99)), 3),
        "interval_max_ms": round(float(dt_ms.max()), 2),
        "over_5ms": int((dt_ms > 5).sum()), "over_10ms": int((dt_ms > 10).sum()),
        # What the loop's own work took (camera read + detection + control, wall time):
        # a step interval much longer than this is time the step waited for the CPU or
        # the GIL.
        "step_work_p50_ms": round(float(np.percentile(work_ms, 50)), 3),
        "step_work_p99_ms": round(float(np.percentile(work_ms, 99)), 3),
        "step_work_max_ms": round(float(work_ms.max()), 2),
        "late_steps": last.get("late_steps", 0) - first.get("late_steps", 0),
        "loop_overrun_latched": "loop_overrun" in faults,
        "max_step_gap_ms": (last.get("loop_process") or {}).get("max_step_gap_ms"),
        "steal_pct": steal.percent(),
        # The page's heartbeats as they reached the console (with --page).
        "heartbeat_gaps_ms": None if presence is None else {
            k: presence[k] for k in ("n", "p50_gap_ms", "p99_gap_ms", "max_gap_ms")},
    }


def floor(seconds: float = 20.0, *, busy: int = 0, period_ms: float = 2.0,
          loop_priority: int = 10) -> dict:
    """The empty loop (:func:`tools.machine.empty_loop_intervals`) in a process of its own,
    with ``busy`` processes keeping a core busy each."""
    code = ("import json, sys; from tools.machine import empty_loop_intervals; "
            "print(json.dumps(empty_loop_intervals(float(sys.argv[1]), "
            "period_s=float(sys.argv[2]), fifo_priority=int(sys.argv[3]))))")
    hogs = _busy(busy)
    steal = StealMeter().start()
    try:
        out = subprocess.run([sys.executable, "-c", code, str(seconds), str(period_ms / 1e3),
                              str(loop_priority)], capture_output=True, text=True,
                             check=True, timeout=seconds + 60).stdout
    finally:
        steal.stop()
        for h in hogs:
            h.kill()
    return {"seconds": seconds, "busy_cores": busy, "period_ms": period_ms,
            "loop": "empty (the machine's floor)", **json.loads(out),
            "steal_pct": steal.percent()}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.loop_benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--busy", type=int, default=0, choices=[0, 1, 2],
                    help="processes keeping a core busy each (default 0)")
    ap.add_argument("--loop-process", action="store_true",
                    help="the loop in a process of its own (python -m app --loop-process)")
    ap.add_argument("--page", action="store_true",
                    help="also the console page in headless Chromium, 3D view embedded")
    ap.add_argument("--period-ms", type=float, default=2.0)
    ap.add_argument("--loop-priority", type=int, default=10)
    ap.add_argument("--floor", action="store_true",
                    help="an empty loop on the same schedule instead of the console")
    args = ap.parse_args(argv)
    if args.floor:
        print(json.dumps(floor(args.seconds, busy=args.busy, period_ms=args.period_ms,
                               loop_priority=args.loop_priority), allow_nan=False))
        return 0
    out = run(args.seconds, busy=args.busy, loop_process=args.loop_process, page=args.page,
              period_ms=args.period_ms, loop_priority=args.loop_priority)
    print(json.dumps(out, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
