"""Benchmarks of the running console; prints one JSON object.

    python -m tools.console_benchmark [--seconds 5]

Starts ``python -m app`` (simulated stereo bench, no 3D view unless ``--viser``) on free
ports, then measures: click-to-first-motion latency (``POST /api/target`` until the mirror
command changes, seen on the WebSocket), WebSocket telemetry rate, MJPEG frame rate per
camera, servo loop rate, and CPU use of the console process (from /proc).
"""

from __future__ import annotations

import argparse
import json
import os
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

__all__ = ["main"]


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _mjpeg_fps(base: str, token: str, camera: str, seconds: float, out: dict) -> None:
    n = 0
    t0 = time.perf_counter()
    with httpx.stream("GET", f"{base}/api/stream/{camera}?token={token}", timeout=10) as r:
        buf = b""
        for chunk in r.iter_bytes():
            buf += chunk
            k = buf.count(b"--frame")
            if k:
                n += k
                buf = buf[buf.rfind(b"--frame") + 7:]
            if time.perf_counter() - t0 > seconds:
                break
    out[camera] = round(n / (time.perf_counter() - t0), 1)


def run(seconds: float = 5.0, *, viser: bool = False, record: bool = True) -> dict:
    port = free_port()
    token = secrets.token_urlsafe(12)
    cmd = [sys.executable, "-m", "app", "--port", str(port), f"--token={token}"]
    cmd += ["--viser-port", str(free_port())] if viser else ["--no-viser"]
    tmp = tempfile.TemporaryDirectory(prefix="laser-bench-")  # never the user's sessions
    cmd += ["--db", str(Path(tmp.name) / "bench.sqlite")] if record else ["--no-record"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    H = {"Authorization": f"Bearer {token}"}
    try:
        t_start = time.perf_counter()
        while True:
            try:
                if httpx.get(f"{base}/api/state", headers=H, timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.perf_counter() - t_start > 60:
                raise RuntimeError("console did not start: " + (proc.stderr.read() or ""))
            time.sleep(0.1)
        startup_s = time.perf_counter() - t_start
        time.sleep(1.0)
        # Idle CPU and loop rate.
        c0, w0 = _cpu_seconds(proc.pid), time.perf_counter()
        time.sleep(seconds)
        cpu_idle = (_cpu_seconds(proc.pid) - c0) / (time.perf_counter() - w0)
        state = httpx.get(f"{base}/api/state", headers=H).json()
        # Telemetry rate + click-to-first-motion latency over the WebSocket.
        latencies = []
        fps: dict[str, float] = {}
        streams = [threading.Thread(target=_mjpeg_fps, args=(base, token, c, seconds, fps))
                   for c in ("left", "right")]
        c0, w0 = _cpu_seconds(proc.pid), time.perf_counter()
        for t in streams:
            t.start()
        with connect(f"ws://127.0.0.1:{port}/ws?token={token}") as ws:
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                if json.loads(ws.recv())["type"] == "telemetry":
                    n += 1
            ws_rate = n / (time.perf_counter() - t0)
            for k, (u, v) in enumerate([(250, 190), (390, 290)] * 3):
                last = None
                while True:  # latest command before the click
                    m = json.loads(ws.recv())
                    if m["type"] == "telemetry":
                        last = m["command_rad"]
                        break
                t_click = time.perf_counter()
                r = httpx.post(f"{base}/api/target", headers=H,
                               json={"camera": "left", "u": u, "v": v})
                r.raise_for_status()
                while True:
                    m = json.loads(ws.recv())
                    if m["type"] == "telemetry" and np.max(np.abs(
                            np.subtract(m["command_rad"], last))) > 1e-6:
                        latencies.append(time.perf_counter() - t_click)
                        break
                    if time.perf_counter() - t_click > 5:
                        raise RuntimeError("no motion after a click")
                time.sleep(0.8 if k % 2 == 0 else 0.3)
        for t in streams:
            t.join()
        cpu_busy = (_cpu_seconds(proc.pid) - c0) / (time.perf_counter() - w0)
        busy_state = httpx.get(f"{base}/api/state", headers=H).json()
        return {
            "startup_s": round(startup_s, 2),
            "click_to_first_motion_ms": {
                "median": round(float(np.median(latencies)) * 1e3, 1),
                "max": round(float(np.max(latencies)) * 1e3, 1),
                "n": len(latencies)},
            "telemetry_hz": round(ws_rate, 1),
            "mjpeg_fps": fps,
            "loop_hz_idle": state["loop_hz"],
            "loop_hz_streaming": busy_state["loop_hz"],
            "camera_fps_reported": busy_state["fps"],
            "cpu_cores_used_idle": round(cpu_idle, 2),
            "cpu_cores_used_streaming": round(cpu_busy, 2),
            "viser": viser,
        }
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        tmp.cleanup()


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.console_benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0, help="length of each measurement")
    ap.add_argument("--viser", action="store_true", help="also run the 3D view")
    ap.add_argument("--no-record", action="store_true",
                    help="without session recording (default: recording to a temp file)")
    args = ap.parse_args(argv)
    if not args.seconds > 0:
        ap.error("--seconds must be positive")
    summary = run(args.seconds, viser=args.viser, record=not args.no_record)
    print(json.dumps(summary, indent=2, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
