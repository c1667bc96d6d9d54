"""Soak test of the running console: a simulated surgeon for minutes; prints a JSON summary.

    python -m tools.soak --seconds 600 [--seed N] [--json] [--tracemalloc]

What runs:

- in this process, a :class:`app.runtime.Console` (simulated stereo bench) recording to a
  SQLite database in a temporary folder (deleted afterwards), and the real FastAPI app
  (:func:`app.api.create_app`) served by a real **uvicorn** server on a free port of
  127.0.0.1 in a background thread: requests go through the socket, HTTP parsing, the Host
  allowlist, the body limit, the token check, the lease and the rate limiter exactly as
  from the page (a TestClient would skip the server and the socket);
- in a subprocess, as the surgeon's browser would be (its Python work then does not compete
  for the console's GIL, and the RSS measured is the console's alone), a simulated surgeon
  speaking HTTP (``httpx``) and the WebSocket (``websockets``), with one client id
  (``X-Client-Id`` and ``?client=``, so one control lease):

  - a *heartbeat* thread sends ``{"type": "heartbeat", "fire": ...}`` on the WebSocket
    every 100 ms, pressing hold-to-fire for random stretches (0.3-3 s pressed, 0.5-4 s
    released); a *receiver* thread reads the 40 Hz telemetry and the replies;
  - the *surgeon* thread, every 0.15-1.2 s, does an action (first each kind once, in
    random order, then picked at random by weight): a click (``POST /api/target`` on a
    random pixel of lit tissue in the live JPEG frame: where
    :func:`servo.reach.field_of_view_mask` holds, 12 px inside its edge and 40 px from the
    image border), a short path (2-5 points, 10-40 px apart, 30-200 px/s), a list of
    targets, arm, a no-fire zone added (a small polygon on lit tissue) or deleted (one or
    all), a stop then a reset 0.3-1.5 s later (and re-arm), a mirror recovery, a gain or
    law change, state and frame reads. Latched faults are reset (then the laser re-armed)
    as a surgeon would.

A *sampler* (the calling thread) reads, every second: RSS (``VmRSS`` of
``/proc/self/status``: console and server), optionally the tracemalloc current size
(``--tracemalloc``; it slows Python down, so loop numbers are then lower), ``loop_hz``,
overruns (the loop fell more than 10 periods behind and skipped ahead), late steps (over
the ``overrun_s`` budget: held, or a loop_overrun fault when armed), ``console.max_late_s``,
the latched faults, and whether the loop's clock advanced (stopped: not for 5 s). The RSS
growth is measured from the first sample after a warm-up of 10 % of the run (the 6 s
telemetry history, the JPEG buffers and SQLite's page cache fill first).

The summary: duration, commands sent by kind with their status counts (HTTP and
WebSocket), RSS start / after warm-up / end / growth, loop_hz min / median, max lateness,
faults by code (from the recorded events), treatment-laser emission time, session rows
recorded against 500 Hz x the console's running time. Exit code 1 when any 5xx was
answered, a request failed at the transport level, or the loop stopped.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import random
import secrets
import shutil
import statistics
import sys
import tempfile
import threading
import time
import tracemalloc
from collections import Counter, defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
from websockets.sync.client import connect

from app.api import create_app
from app.runtime import Console, ConsoleOptions
from servo import recording
from servo.reach import field_of_view_mask
from tests._net import UvicornThread, free_port

__all__ = ["SurgeonProcess", "lit_mask", "main", "rss_mb", "run"]

log = logging.getLogger(__name__)

CLIENT_ID = "surgeon"
HEARTBEAT_PERIOD_S = 0.1
BORDER_PX = 40
MASK_MARGIN_PX = 12
STALL_S = 5.0  # the loop "stopped": its clock did not advance for this long


def rss_mb() -> float:
    """Resident set size of this process (MB), from /proc/self/status."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _loadavg() -> list[float]:
    with open("/proc/loadavg") as f:
        return [float(x) for x in f.read().split()[:3]]


def lit_mask(image: np.ndarray, *, border_px: int = BORDER_PX,
             margin_px: int = MASK_MARGIN_PX) -> np.ndarray:
    """Boolean (H, W) mask of the pixels showing lit tissue
    (:func:`servo.reach.field_of_view_mask`), ``margin_px`` inside the mask's edge and
    ``border_px`` from the image border: where the surgeon clicks."""
    mask = field_of_view_mask(image).astype(np.uint8)
    k = 2 * margin_px + 1
    mask = cv2.erode(mask, np.ones((k, k), np.uint8))
    h, w = mask.shape
    mask[:border_px] = 0
    mask[h - border_px:] = 0
    mask[:, :border_px] = 0
    mask[:, w - border_px:] = 0
    return mask.astype(bool)


class _Stats:
    """Thread-safe counters: status per command kind, latencies, transport errors."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.by_kind: dict[str, Counter] = defaultdict(Counter)
        self.latency_s: list[float] = []
        self.errors: list[str] = []
        self.server_errors: list[str] = []

    def record(self, kind: str, status: int | str, latency_s: float | None = None,
               detail: str = "") -> None:
        with self._lock:
            self.by_kind[kind][str(status)] += 1
            if latency_s is not None:
                self.latency_s.append(latency_s)
            if isinstance(status, int) and status >= 500:
                self.server_errors.append(f"{kind} -> {status}: {detail[:300]}")
            elif not isinstance(status, int):
                self.errors.append(f"{kind}: {detail[:300]}")


class Surgeon:
    """The simulated operator (see the module docstring)."""

    def __init__(self, base: str, token: str, seed: int, stats: _Stats) -> None:
        self.base = base
        self.token = token
        self.rng = random.Random(seed)
        self.np_rng = np.random.default_rng(seed)
        self.stats = stats
        self.http = httpx.Client(base_url=base, timeout=15.0, headers={
            "Authorization": f"Bearer {token}", "X-Client-Id": CLIENT_ID})
        self.stop_event = threading.Event()
        self.fire = False
        self.heartbeats = 0
        self.heartbeat_gap_max_s = 0.0
        self.telemetry_msgs = 0
        self._ws_pending: dict[int, tuple[str, float]] = {}
        self._ws_lock = threading.Lock()
        self._ws_ids = 0
        self.ws = None
        self._threads: list[threading.Thread] = []
        self.zone_ids: list[int] = []
        self.failed: list[str] = []

    # -- transport ------------------------------------------------------------------------
    def request(self, kind: str, method: str, url: str, body: Any = None) -> httpx.Response | None:
        t0 = time.perf_counter()
        try:
            r = self.http.request(method, url, json=body)
        except httpx.HTTPError as exc:
            self.stats.record(kind, "transport_error", None, f"{method} {url}: {exc!r}")
            return None
        self.stats.record(kind, r.status_code, time.perf_counter() - t0,
                          f"{method} {url} {json.dumps(body)[:200]} -> {r.text[:300]}")
        return r

    def ws_send(self, kind: str, msg: dict) -> None:
        with self._ws_lock:
            self._ws_ids += 1
            msg = {**msg, "type": kind, "id": self._ws_ids}
            self._ws_pending[self._ws_ids] = (kind, time.perf_counter())
        self.ws.send(json.dumps(msg))

    # -- threads --------------------------------------------------------------------------
    def start(self) -> None:
        url = self.base.replace("http://", "ws://") + f"/ws?token={self.token}&client={CLIENT_ID}"
        self.ws = connect(url, open_timeout=10, max_size=1 << 22)
        for name, fn in (("surgeon-ws-rx", self._receive), ("surgeon-heartbeat", self._beat),
                         ("surgeon", self._act)):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self.stop_event.set()
        for t in self._threads[1:]:
            t.join(timeout=20)
        try:
            self.ws.close()
        except Exception:  # already gone
            pass
        self._threads[0].join(timeout=10)
        self.http.close()

    def _receive(self) -> None:
        while True:
            try:
                raw = self.ws.recv(timeout=1.0)
            except TimeoutError:
                if self.stop_event.is_set():
                    return
                continue
            except Exception as exc:  # closed
                if not self.stop_event.is_set():
                    self.failed.append(f"WebSocket closed unexpectedly: {exc!r}")
                return
            msg = json.loads(raw)
            if msg.get("type") == "telemetry":
                self.telemetry_msgs += 1
            elif msg.get("type") == "reply":
                with self._ws_lock:
                    kind, t0 = self._ws_pending.pop(msg.get("id"), ("ws_unknown", None))
                status = 200 if msg.get("ok") else msg.get("status", "no_status")
                self.stats.record(f"ws_{kind}", status,
                                  None if t0 is None else time.perf_counter() - t0,
                                  json.dumps(msg)[:300])

    def _beat(self) -> None:
        rng = random.Random(self.rng.random())
        next_toggle = time.monotonic() + rng.uniform(0.5, 4.0)
        t_next = time.monotonic()
        last = None
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now >= next_toggle:
                self.fire = not self.fire
                next_toggle = now + (rng.uniform(0.3, 3.0) if self.fire else rng.uniform(0.5, 4.0))
            try:
                self.ws_send("heartbeat", {"fire": self.fire})
            except Exception as exc:
                if not self.stop_event.is_set():
                    self.stats.record("ws_heartbeat", "transport_error", None, repr(exc))
                return
            self.heartbeats += 1
            if last is not None:
                self.heartbeat_gap_max_s = max(self.heartbeat_gap_max_s, now - last)
            last = now
            t_next += HEARTBEAT_PERIOD_S
            delay = t_next - time.monotonic()
            if delay > 0:
                self.stop_event.wait(delay)
            else:
                t_next = time.monotonic()

    # -- the surgeon's choices ------------------------------------------------------------
    def _frame(self, camera: str) -> np.ndarray | None:
        r = self.request("frame", "GET", f"/api/frames/{camera}.jpg")
        if r is None or r.status_code != 200:
            return None
        return cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)

    def _lit(self, camera: str) -> np.ndarray | None:
        img = self._frame(camera)
        return None if img is None else lit_mask(img)

    def _pick(self, lit: np.ndarray | None) -> np.ndarray | None:
        """A random lit pixel (sub-pixel jitter), None if there is none."""
        if lit is None:
            return None
        idx = np.flatnonzero(lit)
        if len(idx) == 0:
            return None
        v, u = divmod(int(idx[self.np_rng.integers(len(idx))]), lit.shape[1])
        return np.array([u, v], float) + self.np_rng.uniform(-0.5, 0.5, 2)

    @staticmethod
    def _inside(lit: np.ndarray, p: np.ndarray) -> bool:
        u, v = int(round(p[0])), int(round(p[1]))
        h, w = lit.shape
        return 0 <= u < w and 0 <= v < h and bool(lit[v, u])

    def _walk(self, lit: np.ndarray | None, n: int, step: tuple[float, float]) -> list[list[float]]:
        p = self._pick(lit)
        if p is None or lit is None:
            return []
        pts = [p]
        for _ in range(50):
            if len(pts) == n:
                break
            a = self.np_rng.uniform(0, 2 * np.pi)
            q = pts[-1] + self.np_rng.uniform(*step) * np.array([np.cos(a), np.sin(a)])
            if self._inside(lit, q):
                pts.append(q)
        return [[round(float(x), 2) for x in p] for p in pts]

    def click(self) -> None:
        cam = self.rng.choice(["left", "left", "right"])
        p = self._pick(self._lit(cam))
        if p is not None:
            self.request("target", "POST", "/api/target",
                         {"camera": cam, "u": round(float(p[0]), 2),
                          "v": round(float(p[1]), 2)})

    def targets(self) -> None:
        lit = self._lit("left")
        pts = [p for p in (self._pick(lit) for _ in range(self.rng.randint(2, 4)))
               if p is not None]
        if pts:
            self.request("targets", "POST", "/api/targets",
                         {"camera": "left", "points": [[round(float(x), 2) for x in p]
                                                       for p in pts]})

    def path(self) -> None:
        cam = self.rng.choice(["left", "right"])
        pts = self._walk(self._lit(cam), self.rng.randint(2, 5), (10.0, 40.0))
        if len(pts) >= 2:
            self.request("path", "POST", "/api/path",
                         {"camera": cam, "points": pts,
                          "speed_px_s": round(self.rng.uniform(30, 200), 1),
                          "preview": self.rng.random() < 0.1})

    def zone_add(self) -> None:
        cam = self.rng.choice(["left", "right"])
        c = self._pick(self._lit(cam))
        if c is None:
            return
        n = self.rng.randint(3, 6)
        r = self.rng.uniform(8, 25)
        a0 = self.rng.uniform(0, 2 * np.pi)
        pts = [[round(float(c[0] + r * np.cos(a0 + 2 * np.pi * k / n)), 2),
                round(float(c[1] + r * np.sin(a0 + 2 * np.pi * k / n)), 2)] for k in range(n)]
        resp = self.request("zone_add", "POST", "/api/zones", {"camera": cam, "points": pts})
        if resp is not None and resp.status_code == 200:
            self.zone_ids.append(int(resp.json()["id"]))

    def zone_delete(self) -> None:
        if self.zone_ids and self.rng.random() < 0.8:
            zid = self.zone_ids.pop(self.rng.randrange(len(self.zone_ids)))
            self.request("zone_delete", "DELETE", f"/api/zones/{zid}")
        else:
            resp = self.request("zones_clear", "DELETE", "/api/zones")
            if resp is not None and resp.status_code == 200:
                self.zone_ids.clear()

    def stop_and_reset(self) -> None:
        self.request("stop", "POST", "/api/stop")
        self.stop_event.wait(self.rng.uniform(0.3, 1.5))
        self.request("reset", "POST", "/api/stop/reset")
        self.request("arm", "POST", "/api/laser/arm")

    def _tend(self) -> None:
        """Look at the state; reset latched faults and re-arm, like the surgeon would."""
        r = self.request("state", "GET", "/api/state")
        if r is None or r.status_code != 200:
            return
        s = r.json()
        if s["faults"]:
            reset = self.request("reset", "POST", "/api/stop/reset")
            if reset is not None and reset.status_code == 200:
                self.request("arm", "POST", "/api/laser/arm")
        elif s["laser"] == "standby" and self.rng.random() < 0.7:
            self.request("arm", "POST", "/api/laser/arm")

    def _act(self) -> None:
        actions = [
            (30, self.click), (12, self.path), (5, self.targets),
            (6, lambda: self.request("arm", "POST", "/api/laser/arm")),
            (2, lambda: self.request("disarm", "POST", "/api/laser/disarm")),
            (7, self.zone_add), (5, self.zone_delete), (3, self.stop_and_reset),
            (2, lambda: self.request("recover", "POST", "/api/mirror/recover")),
            (2, lambda: self.request("config", "PATCH", "/api/config", {
                "gain": round(self.rng.uniform(5, 20), 1),
                "law": self.rng.choice(["geodesic", "linear"])})),
            (2, lambda: self.request("undo", "POST", "/api/undo")),
            (1, lambda: self.request("clear", "POST", "/api/clear")),
            (1, lambda: self.request("servo_stop", "POST", "/api/servo/stop")),
            (2, lambda: self.request("servo_start", "POST", "/api/servo/start")),
            (3, lambda: self.request("zones", "GET", "/api/zones")),
            (2, lambda: self.request("telemetry", "GET", "/api/telemetry?max_records=50")),
            (1, lambda: self.request("sessions", "GET", "/api/sessions")),
        ]
        weights = [w for w, _ in actions]
        # First one of each action (in random order), so that every kind is exercised even
        # in a short run; then random choices by weight.
        first = [fn for _, fn in actions]
        self.rng.shuffle(first)
        try:
            self.request("arm", "POST", "/api/laser/arm")
            while not self.stop_event.is_set():
                self._tend()
                (first.pop() if first else self.rng.choices(actions, weights)[0][1])()
                self.stop_event.wait(self.rng.uniform(0.15, 1.2))
        except Exception as exc:  # a bug of the surgeon itself: report, do not hang
            log.exception("surgeon failed")
            self.failed.append(f"surgeon thread failed: {exc!r}")


def _surgeon_main(base: str, token: str, seed: int, conn: Any) -> None:
    """The surgeon's process: start, say "ready", act until told "stop", send the stats."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s soak-surgeon: %(message)s")
    stats = _Stats()
    surgeon = Surgeon(base, token, seed, stats)
    try:
        surgeon.start()
    except Exception as exc:
        conn.send({"ready": False, "error": repr(exc)})
        return
    conn.send({"ready": True})
    while not conn.poll(0.5):
        if surgeon.failed:
            break
    surgeon.stop()
    conn.send({"by_kind": {k: dict(v) for k, v in stats.by_kind.items()},
               "latency_s": stats.latency_s, "errors": stats.errors,
               "server_errors": stats.server_errors, "failed": surgeon.failed,
               "heartbeats": surgeon.heartbeats,
               "heartbeat_gap_max_s": surgeon.heartbeat_gap_max_s,
               "telemetry_msgs": surgeon.telemetry_msgs})


class SurgeonProcess:
    """The simulated surgeon in its own process (as the surgeon's browser is): its Python
    work (HTTP client, JSON of the 40 Hz telemetry, JPEG decoding) does not compete for the
    console's GIL, and the console's RSS is measured alone."""

    def __init__(self, base: str, token: str, seed: int) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_surgeon_main, args=(base, token, seed, child),
                                   name="soak-surgeon", daemon=True)
        self.result: dict | None = None

    def start(self, timeout_s: float = 60.0) -> None:
        self.process.start()
        if not self._conn.poll(timeout_s):
            raise RuntimeError("the surgeon process did not start")
        msg = self._conn.recv()
        if not msg.get("ready"):
            raise RuntimeError(f"the surgeon process failed to start: {msg.get('error')}")

    @property
    def alive(self) -> bool:
        return self.process.is_alive()

    def stop(self, timeout_s: float = 60.0) -> dict:
        try:
            self._conn.send("stop")
            if self._conn.poll(timeout_s):
                self.result = self._conn.recv()
        except (OSError, EOFError):
            pass
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()
        if self.result is None:
            self.result = {"failed": ["the surgeon process died or did not report"]}
        return self.result


def _percentile(values: Sequence[float], q: float) -> float | None:
    return None if not values else float(np.percentile(np.asarray(values), q))


def run(seconds: float = 600.0, *, seed: int = 0, warmup_frac: float = 0.1,
        sample_s: float = 1.0, trace_memory: bool = False,
        progress: bool = False) -> dict:
    """Run the soak for ``seconds``; returns the summary (see the module docstring).
    ``summary["ok"]`` is False when a 5xx was answered, a request failed or the loop
    stopped (``summary["failures"]`` says which)."""
    tmp = Path(tempfile.mkdtemp(prefix="laser-soak-"))
    db = tmp / "soak.sqlite"
    token = secrets.token_urlsafe(16)
    stats = _Stats()
    samples: list[dict] = []
    stall_s = 0.0
    failures: list[str] = []
    console = Console(ConsoleOptions(mode="stereo", db_path=str(db)))
    port = free_port()
    app = create_app(console, token=token, allowed_hosts=["127.0.0.1"])
    if trace_memory:
        tracemalloc.start()
    load_start = _loadavg()
    cpu_start = time.process_time()
    t_start = time.monotonic()
    console.start()
    t_console = time.monotonic()
    try:
        with UvicornThread(app, port):
            surgeon = SurgeonProcess(f"http://127.0.0.1:{port}", token, seed)
            surgeon.start()
            try:
                t0 = time.monotonic()
                next_t = t0
                last_clock, last_advance = None, t0
                while True:
                    next_t += sample_s
                    time.sleep(max(0.0, next_t - time.monotonic()))
                    now = time.monotonic()
                    tel = console.last_telemetry()
                    clock = None if tel is None else tel.t_s
                    sample = {
                        "t": round(now - t0, 3), "rss_mb": round(rss_mb(), 2),
                        "loop_hz": round(console.loop_hz, 1), "overruns": console.overruns,
                        "late_steps": getattr(console.loop, "overruns", None),
                        "max_late_ms": round(console.max_late_s * 1e3, 2),
                        "faults": [f.code for f in console.loop.faults],
                        "loop_t": clock, "running": console.running,
                    }
                    if trace_memory:
                        sample["traced_mb"] = round(tracemalloc.get_traced_memory()[0] / 2**20,
                                                    2)
                    samples.append(sample)
                    if progress:
                        print(json.dumps(sample, allow_nan=False), file=sys.stderr, flush=True)
                    if clock != last_clock:
                        last_clock, last_advance = clock, now
                    stall_s = max(stall_s, now - last_advance)
                    if not console.running or now - last_advance > STALL_S:
                        failures.append(f"the servo loop stopped (no step for "
                                        f"{now - last_advance:.1f} s at {sample['t']} s)")
                        break
                    if now - t0 >= seconds:
                        break
                    if not surgeon.alive:
                        failures.append(f"the surgeon stopped at {sample['t']} s")
                        break
            finally:
                result = surgeon.stop()
            failures.extend(result.get("failed", []))
            for kind, counts in result.get("by_kind", {}).items():
                stats.by_kind[kind].update(counts)
            stats.latency_s = result.get("latency_s", [])
            stats.errors = result.get("errors", [])
            stats.server_errors = result.get("server_errors", [])
        loop_alive = console.running
        last = console.last_telemetry()
        session_id = console.recorder.session_id if console.recorder else None
    finally:
        console.stop()
        t_stop = time.monotonic()
        cpu_s = time.process_time() - cpu_start
        if trace_memory:
            tracemalloc.stop()

    try:
        info = recording.session_info(db, session_id)
        fault_events = Counter(e["code"] for e in recording.events(db, session_id)
                               if e["kind"] == "fault")
        rows = info["n_telemetry"]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    if not loop_alive:
        failures.append("the servo loop was not running at the end")
    if stats.server_errors:
        failures.append(f"{len(stats.server_errors)} 5xx responses")
    if stats.errors:
        failures.append(f"{len(stats.errors)} requests failed at the transport level")

    duration = samples[-1]["t"] if samples else 0.0
    warm = [s for s in samples if s["t"] >= warmup_frac * duration] or samples
    hz = [s["loop_hz"] for s in samples]
    status_counts: Counter = Counter()
    for counts in stats.by_kind.values():
        status_counts.update(counts)
    running_s = t_stop - t_console
    expected_rows = running_s / console.options.period_s
    summary: dict[str, Any] = {
        "ok": not failures,
        "failures": failures,
        "seed": seed,
        "seconds_requested": seconds,
        "duration_s": round(duration, 1),
        "console_running_s": round(running_s, 1),
        "startup_s": round(t_console - t_start, 2),
        "server": "uvicorn on 127.0.0.1 (thread of this process); surgeon: httpx + "
                  "websockets in a subprocess",
        "commands": {k: dict(sorted(v.items())) for k, v in sorted(stats.by_kind.items())},
        "status_counts": dict(sorted(status_counts.items())),
        "n_requests": sum(status_counts.values()),
        "n_5xx": len(stats.server_errors),
        "first_5xx": stats.server_errors[:5],
        "transport_errors": stats.errors[:5],
        "http_latency_ms": {
            "p50": round(_percentile(stats.latency_s, 50) * 1e3, 2) if stats.latency_s else None,
            "p99": round(_percentile(stats.latency_s, 99) * 1e3, 2) if stats.latency_s else None,
            "max": round(max(stats.latency_s) * 1e3, 2) if stats.latency_s else None},
        "heartbeats_sent": result.get("heartbeats"),
        "heartbeat_gap_max_ms": round(result.get("heartbeat_gap_max_s", 0.0) * 1e3, 1),
        "ws_telemetry_hz": round(result.get("telemetry_msgs", 0) / max(duration, 1e-9), 1),
        "warmup_s": round(warm[0]["t"], 1) if warm else None,
        "rss_start_mb": samples[0]["rss_mb"] if samples else None,
        "rss_warm_mb": warm[0]["rss_mb"] if warm else None,
        "rss_end_mb": samples[-1]["rss_mb"] if samples else None,
        "rss_max_mb": max(s["rss_mb"] for s in samples) if samples else None,
        "rss_growth_mb": round(warm[-1]["rss_mb"] - warm[0]["rss_mb"], 2) if warm else None,
        "loop_hz_min": min(hz) if hz else None,
        "loop_hz_median": statistics.median(hz) if hz else None,
        "loop_hz_max": max(hz) if hz else None,
        "overruns": console.overruns,
        "late_steps": getattr(console.loop, "overruns", None),
        "max_late_ms": round(console.max_late_s * 1e3, 2),
        "max_stall_s": round(stall_s, 2),
        "faults": dict(sorted(fault_events.items())),
        "emission_s": round(console.bench.treatment.emitted_s, 2),
        "laser_switches": console.bench.treatment.switches,
        "recording": {"session": session_id, "rows": rows,
                      "loop_steps": None if last is None else last.iteration + 1,
                      "expected_rows": round(expected_rows),
                      "rows_ratio": round(rows / expected_rows, 4) if expected_rows else None,
                      "dropped": console.recorder.dropped if console.recorder else None,
                      "events": info["n_events"], "audit_rows": info["n_audit"]},
        "cpu_cores_used": round(cpu_s / max(t_stop - t_start, 1e-9), 2),
        "loadavg_start": load_start,
        "loadavg_end": _loadavg(),
        "n_samples": len(samples),
    }
    if trace_memory and warm:
        summary["traced_growth_mb"] = round(warm[-1]["traced_mb"] - warm[0]["traced_mb"], 2)
        summary["traced_end_mb"] = warm[-1]["traced_mb"]
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.soak", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print only the JSON summary")
    ap.add_argument("--tracemalloc", action="store_true",
                    help="also sample tracemalloc's current size (slows Python down)")
    ap.add_argument("--progress", action="store_true", help="print each sample to stderr")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    summary = run(args.seconds, seed=args.seed, trace_memory=args.tracemalloc,
                  progress=args.progress)
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        for k, v in summary.items():
            print(f"{k}: {json.dumps(v, allow_nan=False)}")
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
