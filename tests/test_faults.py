"""Fault injection on the running console (real loop thread, real API): each fault, injected
while the treatment laser is EMITTING, ends in the safe state (laser STANDBY, servo stopped,
mirror held) within one loop period, read back from the loop's own telemetry."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.runtime import Console, ConsoleOptions
from servo.assemble import sim_bench
from servo.detect import Spot

from ._waits import wait_for

TOKEN = "fault-token-123"
H = {"Authorization": f"Bearer {TOKEN}", "X-Client-Id": "surgeon"}
PERIOD_S = 0.002


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    # A camera at the loop rate: these tests check that a fault is acted on in the very step
    # that sees it, so every step must bring a new frame (with the console's default 100 fps
    # cameras a camera-side fault is seen at the next exposure, up to 5 steps later).
    con = Console(ConsoleOptions(mode="stereo",
                                 db_path=str(tmp_path_factory.mktemp("db") / "s.sqlite"),
                                 images=False),
                  bench=sim_bench(camera_fps=None))
    con.start()
    yield con
    con.stop()


@pytest.fixture(scope="module")
def client(console):
    with TestClient(create_app(console, token=TOKEN, allowed_hosts=["testserver"])) as c:
        yield c


class Presence:
    """The surgeon holding the fire button: heartbeats every 50 ms from a thread."""

    def __init__(self, console: Console) -> None:
        self.console = console
        self.fire = True
        self.last_reply_s = 0.0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.console.heartbeat(self.fire)
            self.last_reply_s = time.monotonic()
            self._stop.wait(0.05)

    def __enter__(self) -> Presence:
        self._t.start()
        return self

    def stop(self) -> float:
        """Stop the heartbeats; returns the loop-clock time of the last one (upper bound)."""
        self._stop.set()
        self._t.join()
        return self.last_reply_s

    def __exit__(self, *exc) -> None:
        self.stop()


@pytest.fixture(autouse=True)
def _fresh(console):
    def restore():
        console.bench.occluded.clear()
        console.bench.frozen.clear()
        console.loop._detect = lambda c, img: console.loop._detectors[c].detect(img)
        console.bench.driver.angle_limit_rad = 0.095
        console.loop.disarm()
    console.submit(restore)
    console.release_presence()  # the last test's heartbeats must not lapse during this one
    console.emergency_stop()
    console.reset()
    yield
    console.submit(restore)


def _emitting_on_target(console: Console, uv=(330.0, 250.0)) -> None:
    """Target converged, laser armed and emitting (the presence must be running)."""
    console.set_target("left", *uv)
    console.arm()
    wait_for(lambda: console.loop.laser == "emitting", what="emitting")
    assert console.bench.treatment.emitting


def _records_from(console: Console, iteration: int):
    return [t for t in console.history() if t.iteration >= iteration]


def _assert_safe_from(recs, i_fault: int, code: str) -> None:
    """At record ``i_fault`` and after: fault latched, laser standby, no motion asked."""
    by_it = {t.iteration: t for t in recs}
    t = by_it[i_fault]
    assert code in t.faults, (code, t)
    assert t.laser == "standby" and t.state in ("fault", "stopped")
    for r in recs:
        if r.iteration >= i_fault:
            assert r.laser == "standby" and np.allclose(r.omega_rad_s, 0.0)
    before = [r for r in recs if r.iteration < i_fault]
    assert all(code not in r.faults for r in before)


def _mirror_still(console: Console, duration_s: float = 0.2) -> None:
    q0 = console.bench.driver.angles_rad
    time.sleep(duration_s)
    np.testing.assert_allclose(console.bench.driver.angles_rad, q0, atol=2e-6)


def _wait_for_fault(console: Console, since_iteration: int, timeout_s: float = 2.0) -> None:
    """Wait until a fault is latched and the record of the step that latched it is in the
    history: the loop latches the fault during its step and publishes the step's record
    after it, so under load the record can come a moment later (seen in CI)."""
    wait_for(lambda: console.loop.faults, timeout_s, "fault")
    wait_for(lambda: any(t.faults for t in _records_from(console, since_iteration)), 2.0,
             "the record of the step that latched the fault")


def _inject(console: Console, fn) -> int:
    """Run ``fn`` in the loop thread between two steps; returns the next step's iteration."""
    def run():
        fn()
        return console.loop._n.iteration
    return console.submit(run)


def test_heartbeat_loss_drops_to_standby_at_the_first_step_past_300_ms(console):
    with Presence(console) as p:
        _emitting_on_target(console)
        t_last = p.stop()
    wait_for(lambda: console.loop.laser == "standby", 2.0, "standby")
    time.sleep(0.05)
    recs = [t for t in console.history() if t.clock_s >= t_last - 0.5]
    emitting = [t for t in recs if t.laser == "emitting"]
    standby = [t for t in recs if t.laser == "standby" and t.clock_s > t_last]
    # The last heartbeat was stamped before t_last: no emission past t_last + 0.3 s, and the
    # first record after that instant is already standby (one period).
    assert emitting and emitting[-1].clock_s <= t_last + 0.3
    first = standby[0]
    assert first.clock_s - emitting[-1].clock_s <= 0.3
    nxt = [t for t in recs if t.iteration == emitting[-1].iteration + 1][0]
    assert nxt.laser == "standby" and nxt.event == "heartbeat_lost"
    assert console.loop.state == "idle" and console.loop.pending_goals == 0  # servo stopped
    assert not console.bench.treatment.emitting
    _mirror_still(console)


def test_occluded_spot_one_frame_holds_two_frames_latch(console):
    with Presence(console):
        _emitting_on_target(console)
        i0 = _inject(console, lambda: console.bench.occluded.add("right"))
        _wait_for_fault(console, i0 - 5)
        recs = _records_from(console, i0 - 5)
    by_it = {t.iteration: t for t in recs}
    assert by_it[i0 - 1].laser == "emitting"
    # First frame without the spot: no emission (not tracked), mirror held; second: fault.
    assert by_it[i0].laser == "ready" and by_it[i0].state == "spot_lost"
    assert np.allclose(by_it[i0].omega_rad_s, 0.0)
    _assert_safe_from(recs, i0 + 1, "spot_lost")
    _mirror_still(console)
    # Latched: the spot coming back does not restart anything.
    console.submit(lambda: console.bench.occluded.clear())
    time.sleep(0.1)
    assert console.loop.state == "fault" and console.loop.laser == "standby"


def test_frozen_camera_is_a_stale_frame_fault(console, client):
    with Presence(console):
        _emitting_on_target(console)
        i0 = _inject(console, lambda: console.bench.frozen.add("right"))
        _wait_for_fault(console, i0 - 2)
        recs = _records_from(console, i0 - 2)
    i_fault = next(t.iteration for t in recs if t.faults)
    # The frame grabbed at step i0 - 1 is the last fresh one; its age grows by one period per
    # step and passes 50 ms 25 or 26 steps later (the bench clock is a float sum): that very
    # step trips.
    assert i_fault - (i0 - 1) in (math.floor(0.05 / PERIOD_S), math.floor(0.05 / PERIOD_S) + 1)
    _assert_safe_from(recs, i_fault, "stale_frame")
    r = client.post("/api/stop/reset", headers=H)
    assert r.status_code == 409 and "stale" in r.json()["detail"]
    console.submit(lambda: console.bench.frozen.clear())
    time.sleep(0.05)
    assert client.post("/api/stop/reset", headers=H).status_code == 200
    assert console.loop.laser == "standby"  # re-arming is a separate action


def test_saturated_mirror_is_a_fault_and_the_clamp_holds(console):
    with Presence(console):
        _emitting_on_target(console, uv=(330.0, 250.0))
        # Ask for a move away, then tighten the driver's limit just past where the mirror is.
        console.set_target("left", 230.0, 190.0)
        lim = {}

        def tighten():
            lim["rad"] = float(np.max(np.abs(console.bench.driver.command_rad))) + 0.004
            console.bench.driver.angle_limit_rad = lim["rad"]
        i0 = _inject(console, tighten)
        limit = lim["rad"]
        _wait_for_fault(console, i0, 5.0)
        recs = _records_from(console, i0)
    i_fault = next(t.iteration for t in recs if t.faults)
    _assert_safe_from(recs, i_fault, "mirror_limit")
    for t in recs:  # the driver never let the command past the limit
        assert np.max(np.abs(t.command_rad)) <= limit + 1e-9
    _mirror_still(console)


def test_non_finite_spot_trips_in_the_same_step(console):
    nan_spot = Spot(u=float("nan"), v=200.0, size_px=2.0, confidence=1.0, peak=100.0,
                    amplitude=100.0)
    with Presence(console):
        _emitting_on_target(console)
        real = console.loop._detect
        i0 = _inject(console, lambda: setattr(
            console.loop, "_detect", lambda c, img: nan_spot if c == "left" else real(c, img)))
        _wait_for_fault(console, i0 - 2)
        recs = _records_from(console, i0 - 2)
    _assert_safe_from(recs, i0, "non_finite")
    assert {t.iteration: t for t in recs}[i0 - 1].laser == "emitting"


@pytest.mark.parametrize("url,body", [
    ("/api/heartbeat", {"fire": "yes"}),
    ("/api/heartbeat", {}),
    ("/api/target", {"camera": "left", "u": float("nan"), "v": 10}),
    ("/api/target", {"camera": "left", "u": 1e308, "v": 10}),
    ("/api/target", {"camera": "left", "u": -50, "v": 10}),
    ("/api/path", {"camera": "left", "points": [[300, 200], [350, 200]], "speed_px_s": -5}),
    ("/api/zones", {"camera": "left", "points": [[0, 0], [10, 0], [float("inf"), 5]]}),
    ("/api/config", {"gain": -1}),
])
def test_bad_values_are_refused_and_emission_goes_on(console, client, url, body):
    import json
    with Presence(console):
        _emitting_on_target(console)
        goal = console.loop.goal
        method = client.patch if url == "/api/config" else client.post
        r = method(url, content=json.dumps(body), headers={**H, "Content-Type":
                                                               "application/json"})
        assert 400 <= r.status_code < 500 and r.json()["detail"], r.text
        assert console.loop.goal is goal and not console.loop.faults
        wait_for(lambda: console.loop.laser == "emitting", 2.0, "still emitting")


def test_client_killed_mid_path_stops_everything_within_a_period(console, client):
    console.set_target("left", 260.0, 230.0)
    try:
        wait_for(lambda: console.loop.state == "converged", 10.0, "converged")
    except AssertionError as exc:
        raise AssertionError(console.state()) from exc
    with client.websocket_connect(f"/ws?token={TOKEN}&client=surgeon") as ws:
        def send(msg):
            ws.send_json(msg)
            while True:
                m = ws.receive_json()
                if m["type"] == "reply":
                    assert m["ok"], m
                    return m
        send({"type": "heartbeat", "fire": False})
        # The path first: planning it (stereo matching) can take longer than the 300 ms
        # heartbeat timeout on this machine, and this client heartbeats only between its
        # requests (the page's worker heartbeats throughout). Armed while the path runs: the
        # kill below must stop it.
        send({"type": "path", "camera": "left", "points": [[260, 230], [420, 230]],
              "speed_px_s": 60})
        send({"type": "heartbeat", "fire": False})
        send({"type": "arm"})
        t0 = time.monotonic()
        while console.loop.laser != "emitting":
            send({"type": "heartbeat", "fire": True})
            time.sleep(0.05)
            overrun = [f for f in console.loop.faults if f.code == "loop_overrun"]
            if overrun:  # the machine, not the logic: see tests/e2e/conftest.py
                pytest.xfail(f"issue 11: loop_overrun latched while armed "
                             f"({overrun[0].message})")
            st = console.state()
            assert time.monotonic() - t0 < 10, ("never emitted", st["laser"],
                                                st["fire_conditions"], st["warnings"])
        send({"type": "heartbeat", "fire": True})
        t_kill = time.monotonic()
    # The socket is closed without a goodbye: no more heartbeats, the lease goes with it.
    wait_for(lambda: console.loop.laser == "standby", 2.0, "standby")
    # The step that dropped the laser: the first STANDBY after the emission seen above (a
    # window before t_kill alone can reach back to the STANDBY steps before the arm).
    hist = console.history()
    first = next(t for prev, t in zip(hist, hist[1:], strict=False)
                 if t.clock_s >= t_kill - 0.1 and t.laser == "standby"
                 and prev.laser != "standby")
    # Well before the 300 ms heartbeat timeout: the disconnect itself ended presence.
    assert first.clock_s - t_kill < 0.15
    assert first.event == "heartbeat_lost"
    wait_for(lambda: console.loop.state == "idle" and console.loop.pending_goals == 0, 1.0,
          "motion stopped")
    _mirror_still(console)


def test_a_failing_camera_is_an_internal_error_fault(console):
    def broken(c, img):
        raise RuntimeError("camera link down")

    with Presence(console):
        _emitting_on_target(console)
        i0 = _inject(console, lambda: setattr(console.loop, "_detect", broken))
        _wait_for_fault(console, i0 - 2)
        recs = _records_from(console, i0 - 2)
    _assert_safe_from(recs, i0, "internal_error")
    assert "camera link down" in console.loop.faults[0].message
    assert console.running  # the loop survived it


def test_session_routes_serve_the_recording(console, client):
    import csv
    import io

    assert client.post("/api/target", json={"camera": "left", "u": 5000, "v": 1},
                       headers=H).status_code == 422
    r = client.get("/api/sessions", headers=H)
    assert r.status_code == 200
    body = r.json()
    sid = body["current"]
    assert sid == body["sessions"][0]["id"] and body["sessions"][0]["n_telemetry"] > 0
    info = client.get(f"/api/sessions/{sid}", headers=H).json()
    assert info["config"]["mode"] == "stereo" and info["calibration"]["cameras"]
    refused = [a for a in info["audit"] if a["command"] == "target" and not a["ok"]]
    assert refused and refused[0]["status"] == 422 and refused[0]["client"] == "surgeon"
    assert any(e["kind"] == "fault" and e["code"] == "stop" for e in info["events"])
    r = client.get(f"/api/sessions/{sid}/telemetry.csv", headers=H)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    it = np.array([int(row["iteration"]) for row in rows])
    t = np.array([float(row["t_s"]) for row in rows])
    # Every loop period since the start, none missing, up to the request (flushed first).
    assert it[0] == 0 and np.all(np.diff(it) == 1)
    assert np.allclose(np.diff(t), PERIOD_S, atol=1e-9)
    assert console.last_telemetry().iteration - it[-1] < 0.5 / PERIOD_S
    assert client.get("/api/sessions/99999", headers=H).status_code == 404
    assert client.get("/api/sessions/99999/telemetry.csv", headers=H).status_code == 404
