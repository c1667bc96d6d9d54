"""The servo loop in its own process (app.loop_process): the same commands and answers as
the in-process console, and a web side that knows at once when the loop process died or
hung, shows the latched fault, refuses commands and reports the laser off."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.loop_process import LoopProcessError, LoopProcessSpec, RemoteConsole
from app.runtime import CommandError, Console, ConsoleOptions

from ._waits import wait_for

TOKEN = "loop-process-token"
HEADERS = {"Authorization": f"Bearer {TOKEN}", "X-Client-Id": "loop-test"}


def _remote(**kwargs) -> RemoteConsole:
    return RemoteConsole(LoopProcessSpec(ConsoleOptions(), bench="sim"), **kwargs).start()


class _Presence:
    """Heartbeats every 50 ms with fire held, from a thread (what the page's worker does)."""

    def __init__(self, rc: RemoteConsole) -> None:
        self.rc = rc
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.rc.heartbeat(True)
            except CommandError:
                return  # the loop process is gone
            self._stop.wait(0.05)

    def __enter__(self) -> _Presence:
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join(5.0)


@pytest.fixture
def rc():
    console = _remote()
    yield console
    console.stop()


def test_runs_in_another_process_and_servoes_to_a_click(rc):
    assert rc.pid is not None and rc.pid != os.getpid()
    st = rc.state()
    assert st["loop_process"]["alive"] and st["loop_process"]["pid"] == rc.pid
    assert st["loop_process"]["priority"]  # what the OS granted, said in words
    rc.set_target("left", 300.0, 260.0)

    def close():
        s = rc.state()
        return s["error_px"] is not None and s["error_px"] < 0.2 and s["servo"] == "converged"

    wait_for(close, timeout_s=10.0, what="converged through the loop process")
    tel = rc.last_telemetry()
    assert abs(tel.spots["left"][0] - 300.0) < 0.3 and abs(tel.spots["left"][1] - 260.0) < 0.3
    assert rc.loop_hz > 100
    assert set(rc.latest_frames()) == {"left", "right"}
    # The history is the web process's copy, streamed by the child: every step, in order,
    # and the record of the step that applied a command is there once the command returns.
    rc.set_target("left", 310.0, 250.0)
    hist = rc.history()
    assert hist[-1].targets["left"] == (310.0, 250.0)
    its = [t.iteration for t in hist]
    assert its == list(range(its[0], its[0] + len(its))) and len(its) > 100
    assert rc.history(since_s=hist[-5].t_s) == hist[-4:]


def test_stream_frames_wait_in_a_pool_and_every_waiter_gets_one(rc):
    """MJPEG streams wait for the next frame in the loop process (``wait_jpeg``): more
    waiters at once than that pool has workers still each get a newer JPEG."""
    seq0, first = rc.wait_jpeg("left", 0, 2.0)
    assert seq0 > 0 and first[:2] == b"\xff\xd8"
    got: list[int] = []
    lock = threading.Lock()

    def wait() -> None:
        seq, jpg = rc.wait_jpeg("left", seq0, 2.0)
        with lock:
            got.append(seq if jpg and jpg[:2] == b"\xff\xd8" else -1)

    waiters = [threading.Thread(target=wait) for _ in range(24)]  # pool: 16 workers
    for t in waiters:
        t.start()
    for t in waiters:
        t.join(15.0)
    assert len(got) == 24 and min(got) > seq0, got


def test_errors_cross_the_process_with_their_status(rc):
    """The same refusal, status and message as the in-process console's."""
    local = Console(ConsoleOptions())  # not started: its commands run in the caller
    try:
        for call in (lambda c: c.set_target("left", 5000.0, 10.0),
                     lambda c: c.set_target("middle", 10.0, 10.0),
                     lambda c: c.add_zone("left", [[0, 0], [1, 1]]),
                     lambda c: c.configure(gain=-1.0)):
            with pytest.raises(CommandError) as here:
                call(local)
            with pytest.raises(CommandError) as there:
                call(rc)
            assert (there.value.status, there.value.message) == \
                (here.value.status, here.value.message)
            assert 400 <= there.value.status < 500
    finally:
        local.bench.close()


def test_api_over_the_loop_process_then_a_killed_loop(rc):
    app = create_app(rc, token=TOKEN, allowed_hosts=["testserver"])
    with TestClient(app) as client:
        r = client.post("/api/target", json={"camera": "left", "u": 320.0, "v": 240.0},
                        headers=HEADERS)
        assert r.status_code == 200, r.text
        assert client.get("/api/state", headers=HEADERS).json()["loop_process"]["alive"]
        t_kill = time.monotonic()
        os.kill(rc.pid, signal.SIGKILL)
        while rc.laser_output() or rc._shared[0] > t_kill:  # (not emitting: the watchdog age)
            if time.monotonic() - rc._shared[0] > 2 * rc.options.period_s + 1e-3:
                break
            time.sleep(0.0002)
        stale_s = time.monotonic() - t_kill
        wait_for(lambda: rc.dead is not None, timeout_s=2.0, what="death noticed")
        noticed_s = rc._dead_at - t_kill
        # The output watchdog lapses within two periods; the exit itself is seen once the
        # kernel has torn the process down (10-25 ms for this one), always before the
        # hang watchdog would have fired.
        assert stale_s < 0.010, f"laser watchdog stale after {stale_s * 1e3:.1f} ms"
        assert noticed_s < rc.watchdog_s, f"death noticed after {noticed_s * 1e3:.1f} ms"
        st = client.get("/api/state", headers=HEADERS).json()
        assert st["laser"] == "standby" and not st["loop_process"]["alive"]
        assert not st["loop_process"]["laser_output"]
        assert "loop_process" in [f["code"] for f in st["faults"]]
        r = client.post("/api/target", json={"camera": "left", "u": 300.0, "v": 240.0},
                        headers=HEADERS)
        assert r.status_code == 503 and "loop process" in r.json()["detail"]
        r = client.post("/api/laser/arm", headers=HEADERS)
        assert r.status_code == 503


def test_a_page_costs_one_call_per_telemetry_message_and_per_frame(rc):
    """Each call to the loop process is a round trip with 4-6 thread wake-ups: a telemetry
    message (40 Hz per socket) is one call, and an MJPEG frame one (not three and two)."""
    from app.api.websocket import TELEMETRY_HZ

    app = create_app(rc, token=TOKEN, allowed_hosts=["testserver"])
    with TestClient(app) as client, client.websocket_connect(
            f"/ws?token={TOKEN}&client=page-calls") as ws:
        ws.receive_json()
        n0, t0 = rc.calls, time.monotonic()
        got = sum(ws.receive_json()["type"] == "telemetry" for _ in range(40))
        per_message = (rc.calls - n0) / got
        dt = time.monotonic() - t0
    assert got == 40 and per_message < 1.3, f"{per_message:.2f} calls per telemetry message"
    assert (rc.calls - n0) / dt < 1.3 * TELEMETRY_HZ
    assert rc.process_json()["calls"] == rc.calls
    with TestClient(app) as client, client.stream(
            "GET", f"/api/stream/left?token={TOKEN}") as r:
        n0, frames = rc.calls, 0
        for chunk in r.iter_bytes():
            frames += chunk.count(b"--frame")
            if frames >= 20:
                break
    assert (rc.calls - n0) / frames < 1.3, f"{(rc.calls - n0) / frames:.2f} calls per frame"


def test_a_hung_loop_is_killed_and_the_laser_output_drops(rc):
    with _Presence(rc):
        rc.set_target("left", 330.0, 250.0)
        rc.arm()
        wait_for(lambda: rc.laser_output(), timeout_s=10.0, what="emitting")
        assert rc.last_telemetry().laser == "emitting"  # what the page saw last
        t_stop = time.monotonic()
        os.kill(rc.pid, signal.SIGSTOP)  # hung: alive, no more steps
        while rc.laser_output():
            time.sleep(0.0002)
        off_s = time.monotonic() - t_stop
        wait_for(lambda: rc.dead is not None, timeout_s=2.0, what="hang noticed")
    assert off_s < 0.010, f"laser output on {off_s * 1e3:.1f} ms after the loop stopped"
    assert rc._dead_at - t_stop < rc.watchdog_s + 0.02
    assert "hung" in rc.dead
    rc._proc.join(2.0)
    assert not rc._proc.is_alive()  # killed, so it cannot resume and emit
    tel = rc.last_telemetry()
    assert tel.laser == "standby" and "loop_process" in tel.faults


def test_a_bench_that_cannot_be_opened_is_refused_with_the_reason(tmp_path):
    bad = tmp_path / "bench.toml"
    bad.write_text("this is not toml = = =\n")
    with pytest.raises(LoopProcessError) as err:
        RemoteConsole(LoopProcessSpec(ConsoleOptions(), bench=str(bad))).start()
    assert "bench.toml" in str(err.value) or "TOML" in str(err.value)


def test_stop_puts_the_laser_in_standby_and_ends_the_process(rc):
    pid = rc.pid
    rc.stop()
    assert rc._proc.exitcode == 0
    assert rc.dead is None  # a requested stop is not a fault
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_the_loop_process_runs_a_moving_bench_with_tissue_tracking():
    rc = RemoteConsole(LoopProcessSpec(ConsoleOptions(), bench="sim",
                                       sim={"tissue_motion": "breathing"})).start()
    try:
        wait_for(lambda: rc.state()["loop_hz"] > 0, timeout_s=20, what="the loop stepping")
        assert rc.state()["tissue_tracking"] is True
        rc.set_target("left", 300.0, 260.0)
        st = wait_for(lambda: (s := rc.state())["servo"] == "converged" and s,
                      timeout_s=30, what="convergence on the breathing tissue")
        tr = st["truth"]
        assert np.linalg.norm(np.subtract(tr["target_mm"], tr["spot_mm"])) < 0.15
        assert st["anchors"] and st["anchors"][0]["ok"]
    finally:
        rc.stop()
