"""``/ws?role=presence``: the page's heartbeat worker's socket. It takes commands like any
socket but gets no telemetry, and closing it ends presence and the lease as closing the
main socket does. Unknown roles are refused (1008). Served by a real uvicorn server so that
"nothing arrives within 0.5 s" can be measured with a receive timeout."""

from __future__ import annotations

import json
import time

import httpx
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect
from websockets.sync.client import connect

from app.api import create_app
from app.runtime import Console, ConsoleOptions

from ._net import UvicornThread, free_port
from ._waits import wait_for

TOKEN = "role-token-42"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def console():
    con = Console(ConsoleOptions(mode="stereo"))
    con.start()
    yield con
    con.stop()


@pytest.fixture(scope="module")
def server(console):
    port = free_port()
    with UvicornThread(create_app(console, token=TOKEN, allowed_hosts=["127.0.0.1"]), port):
        yield f"127.0.0.1:{port}"


def _call(ws, msg: dict) -> dict:
    ws.send(json.dumps(msg))
    while True:
        m = json.loads(ws.recv(timeout=5))
        if m["type"] == "reply":
            return m


def test_presence_socket_gets_no_telemetry_and_answers_heartbeats(server, console):
    url = f"ws://{server}/ws?token={TOKEN}&client=worker-a&role=presence"
    with connect(url, open_timeout=5) as ws:
        with pytest.raises(TimeoutError):
            ws.recv(timeout=0.5)  # no telemetry pushed on a presence socket
        for _ in range(3):
            reply = _call(ws, {"type": "heartbeat", "id": 1, "fire": False})
            assert reply["ok"] and reply["id"] == 1 and reply["result"]["fire"] is False
        with pytest.raises(TimeoutError):
            ws.recv(timeout=0.5)  # only replies, still no telemetry
    # The main socket (no role, or role=main) still gets telemetry.
    for suffix in ("", "&role=main"):
        with connect(f"ws://{server}/ws?token={TOKEN}&client=page-a{suffix}",
                     open_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=2))["type"] == "telemetry"


def test_closing_the_presence_socket_releases_lease_and_presence(server, console):
    base = f"http://{server}"
    with connect(f"ws://{server}/ws?token={TOKEN}&client=surgeon-b&role=presence",
                 open_timeout=5) as ws:
        # Hold-to-fire pressed (the laser is not armed: nothing emits), so presence is up.
        assert _call(ws, {"type": "heartbeat", "fire": True})["ok"]
        state = _call(ws, {"type": "state"})["result"]
        assert state["control"]["holder"] == "surgeon-b"
        wait_for(lambda: console.loop.interlock.conditions.presence, 2.0, "presence")
        for _ in range(3):  # keep presence up while we look
            assert _call(ws, {"type": "heartbeat", "fire": True})["ok"]
        t_close = time.monotonic()
    # Closed: presence ends at once (well before the 300 ms heartbeat timeout) and another
    # client may take control.
    wait_for(lambda: not console.loop.interlock.conditions.presence, 0.25, "presence ended")
    assert time.monotonic() - t_close < 0.25
    r = httpx.post(base + "/api/heartbeat", json={"fire": False},
                   headers={**AUTH, "X-Client-Id": "someone-else"})
    assert r.status_code == 200, r.text  # surgeon-b's lease went with its socket (no 409)
    httpx.post(base + "/api/stop", headers=AUTH)
    console.release_presence()


def test_unknown_role_is_refused(console):
    app = create_app(console, token=TOKEN, allowed_hosts=["testserver"])
    with TestClient(app) as client:
        for role in ("spy", "", "MAIN"):
            with pytest.raises(WebSocketDisconnect) as exc, client.websocket_connect(
                    f"/ws?token={TOKEN}&client=x&role={role}") as ws:
                ws.receive_json()
            assert exc.value.code == 1008 and "role" in exc.value.reason


def test_heartbeat_gaps_are_measured_at_the_server(server, console):
    """``GET /api/presence?since=``: the gaps between the heartbeats that reached the
    server. A client sends them on a fixed schedule (every 100 ms, then one 400 ms pause)
    without waiting for the replies, as the page's worker does."""
    url = f"ws://{server}/ws?token={TOKEN}&client=worker-gaps&role=presence"
    # An earlier test's client may still hold the control lease (a command lease lasts 2 s
    # after its command; a heartbeating holder's stays reserved for it 2 s after it lapsed).
    wait_for(lambda: httpx.get(f"http://{server}/api/state", headers=AUTH, timeout=10)
          .json()["control"]["holder"] is None, 10.0, "the control lease to be free")
    offsets = [0.1 * k for k in range(11)] + [1.4 + 0.1 * k for k in range(5)]
    with connect(url, open_timeout=5) as ws:
        t0 = time.monotonic()
        for i, dt in enumerate(offsets):
            time.sleep(max(0.0, t0 + dt - time.monotonic()))
            ws.send(json.dumps({"type": "heartbeat", "fire": False, "id": i}))
        replies = [json.loads(ws.recv(timeout=10)) for _ in offsets]
        bad = [m for m in replies if m["type"] == "reply" and not m["ok"]]
        assert not bad, bad[:2]
        wait_for(lambda: console.heartbeats.summary(since_s=t0 - 0.05)["n"] == 15, 10.0,
              "15 gaps recorded")
        got = httpx.get(f"http://{server}/api/presence", params={"since": t0 - 0.05},
                        headers=AUTH, timeout=10).json()
        assert got["n"] == 15, got
        assert 350 <= got["max_gap_ms"] < 600, got  # the 400 ms pause
        assert 50 <= got["p50_gap_ms"] <= 200, got  # the 100 ms schedule
        state = httpx.get(f"http://{server}/api/state", headers=AUTH, timeout=10).json()
        assert state["presence"]["n"] >= 15
    r = httpx.get(f"http://{server}/api/presence", params={"since": "soon"}, headers=AUTH,
                  timeout=10)
    assert r.status_code == 422 and r.json()["detail"]


def test_a_record_that_cannot_be_sent_does_not_end_the_telemetry(server, console, monkeypatch,
                                                                  caplog):
    """A telemetry message that fails to build (here the live status raising, as a race with
    the loop thread would) is logged and skipped; the socket keeps getting the next records.
    Before, the sender ended silently and the page sat on an open socket without telemetry."""
    real = console.live_status
    calls = {"n": 0}

    def flaky():
        calls["n"] += 1
        if calls["n"] <= 3:
            raise RuntimeError("dictionary changed size during iteration")
        return real()

    monkeypatch.setattr(console, "live_status", flaky)
    with caplog.at_level("ERROR", logger="app.api.websocket"), connect(
            f"ws://{server}/ws?token={TOKEN}&client=page-flaky", open_timeout=5) as ws:
        got = [json.loads(ws.recv(timeout=2)) for _ in range(3)]
    assert all(m["type"] == "telemetry" for m in got)
    assert calls["n"] >= 6
    assert any("telemetry message for page-flaky failed" in r.getMessage()
               for r in caplog.records), caplog.text
