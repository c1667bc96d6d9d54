"""The loop process's own presence socket (app.presence_socket): the handshake's access
checks, heartbeats only, one control lease with the web side's commands, and the laser's
presence rules (emission while fire heartbeats come, STANDBY 300 ms after the last one, at
once when the socket closes), as through ``/ws``."""

from __future__ import annotations

import json
import threading
import time
from urllib.parse import urlencode

import pytest
from fastapi.testclient import TestClient
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from app.api import create_app
from app.control import CommandLimits
from app.loop_process import LoopProcessSpec, RemoteConsole
from app.presence_socket import PresenceSocketSpec
from app.runtime import ConsoleOptions

from ._waits import wait_for

TOKEN = "presence-socket-token"
WEB_PORT = 8000
PAGE_ORIGIN = f"http://127.0.0.1:{WEB_PORT}"
PAGE = "page-presence"


@pytest.fixture(scope="module")
def rc():
    spec = LoopProcessSpec(ConsoleOptions(), bench="sim", presence=PresenceSocketSpec(
        host="127.0.0.1", token=TOKEN, web_port=WEB_PORT, allowed_hosts=("127.0.0.1",)))
    console = RemoteConsole(spec).start()
    yield console
    console.stop()


@pytest.fixture
def api(rc):
    app = create_app(rc, token=TOKEN, allowed_hosts=["testserver"])
    with TestClient(app) as client:
        yield client
    # Leave the console as the next test expects it: nobody in control, nothing armed.
    client.post("/api/laser/disarm", headers=_headers("cleanup"))
    wait_for(lambda: rc.control_json()["holder"] is None, timeout_s=5.0, what="lease free")


def _headers(client: str) -> dict:
    return {"Authorization": f"Bearer {TOKEN}", "X-Client-Id": client}


def _url(rc, *, token: str | None = TOKEN, client: str | None = PAGE,
         path: str = "/presence", host: str = "127.0.0.1") -> str:
    query = urlencode({k: v for k, v in (("token", token), ("client", client))
                       if v is not None})
    return f"ws://{host}:{rc.presence_port}{path}?{query}"


def _beat(ws, fire: bool = False, n: int = 1) -> dict:
    ws.send(json.dumps({"type": "heartbeat", "fire": fire, "id": f"hb-{n}"}))
    return json.loads(ws.recv(timeout=5.0))


@pytest.mark.parametrize("kw, origin, status, words", [
    ({"path": "/ws"}, None, 404, "/presence"),
    ({"token": None}, None, 401, "missing access token"),
    ({"token": "not-the-token"}, None, 403, "wrong access token"),
    ({"client": None}, None, 400, "client id"),
    ({"client": "bad id!"}, None, 400, "client id"),
    ({"host": "localhost"}, None, 400, "Host"),  # not in this console's allowlist
    ({}, "http://evil.example:8000", 403, "origin"),
    ({}, "http://127.0.0.1:9999", 403, "origin"),  # another server of the same machine
    ({}, "null", 403, "origin"),
])
def test_refused_at_the_handshake_with_the_reason(rc, kw, origin, status, words):
    with pytest.raises(InvalidStatus) as exc:
        connect(_url(rc, **kw), origin=origin, open_timeout=5.0)
    response = exc.value.response
    assert response.status_code == status
    assert words in bytes(response.body).decode()
    assert rc.control_json()["holder"] is None  # a refused client took nothing


def test_the_page_origin_and_scripts_are_let_in(rc):
    for origin in (PAGE_ORIGIN, None):  # the console page; a script sends no Origin
        with connect(_url(rc), origin=origin, open_timeout=5.0) as ws:
            assert _beat(ws)["ok"]
        wait_for(lambda: rc.control_json()["holder"] is None, timeout_s=2.0,
                 what="lease released at close")


def test_heartbeats_only(rc):
    with connect(_url(rc), origin=PAGE_ORIGIN) as ws:
        ws.send(json.dumps({"type": "arm", "id": "a1"}))
        reply = json.loads(ws.recv(timeout=5.0))
        assert reply == {"type": "reply", "id": "a1", "ok": False, "status": 422,
                         "error": "the presence socket takes heartbeats only, not 'arm'; "
                                  "send other commands on /ws"}
        ws.send("{not json")
        reply = json.loads(ws.recv(timeout=5.0))
        assert reply["status"] == 422 and "malformed" in reply["error"]
        ws.send(json.dumps({"type": "heartbeat", "fire": "yes please", "id": "hb-x"}))
        reply = json.loads(ws.recv(timeout=5.0))
        assert reply["status"] == 422 and reply["id"] == "hb-x"
        ws.send(b"\x00\x01")
        with pytest.raises(ConnectionClosed) as exc:
            ws.recv(timeout=5.0)
        assert exc.value.rcvd.code == 1003
    with connect(_url(rc), origin=PAGE_ORIGIN) as ws:
        ws.send(json.dumps({"type": "heartbeat", "fire": False, "pad": "x" * 5000}))
        with pytest.raises(ConnectionClosed) as exc:
            ws.recv(timeout=5.0)
        assert exc.value.rcvd.code == 1009  # message too big
    assert rc.state()["laser"] == "standby"


def test_a_bounded_number_of_sockets(rc):
    limit = rc.spec.presence.max_clients
    socks = [connect(_url(rc, client=f"page-{i}"), origin=PAGE_ORIGIN) for i in range(limit)]
    try:
        wait_for(lambda: _refused_status(rc) == 503, timeout_s=5.0, what="the limit refuses")
        with pytest.raises(InvalidStatus) as exc:
            connect(_url(rc, client="page-one-more"), origin=PAGE_ORIGIN, open_timeout=5.0)
        assert b"too many presence sockets" in bytes(exc.value.response.body)
    finally:
        for ws in socks:
            ws.close()
    # Closed sockets free their places.
    wait_for(lambda: _refused_status(rc) is None, timeout_s=5.0, what="a place again")


def _refused_status(rc) -> int | None:
    """The status a new presence socket is refused with now (None: it opens)."""
    try:
        connect(_url(rc, client="page-probe"), origin=PAGE_ORIGIN, open_timeout=5.0).close()
    except InvalidStatus as exc:
        return exc.response.status_code
    return None


def test_one_lease_for_the_presence_socket_and_the_web_side(rc, api):
    target = {"camera": "left", "u": 330.0, "v": 250.0}
    with connect(_url(rc), origin=PAGE_ORIGIN) as ws:
        assert _beat(ws)["ok"]
        assert api.get("/api/state", headers=_headers("watcher")).json()["control"][
            "holder"] == PAGE
        r = api.post("/api/target", json=target, headers=_headers("script"))
        assert r.status_code == 409 and f"control is held by '{PAGE}'" in r.json()["detail"]
        r = api.post("/api/target", json=target, headers=_headers(PAGE))
        assert r.status_code == 200, r.text
        # The page's own heartbeats through /ws meet the same lease and rate limiter.
        with api.websocket_connect(f"/ws?token={TOKEN}&client=other&role=presence") as other:
            other.send_text(json.dumps({"type": "heartbeat", "fire": False, "id": "hb-o"}))
            reply = other.receive_json()
            assert reply["status"] == 409 and PAGE in reply["error"]
        # Another client's presence socket is refused by the lease, the holder keeps it.
        with connect(_url(rc, client="page-intruder"), origin=PAGE_ORIGIN) as ws2:
            reply = _beat(ws2)
            assert not reply["ok"] and reply["status"] == 409 and PAGE in reply["error"]
        assert _beat(ws, n=2)["ok"]
    # Closing the socket frees the lease at once, not 2 s later.
    wait_for(lambda: rc.control_json()["holder"] is None, timeout_s=0.5,
             what="lease released when the presence socket closed")
    r = api.post("/api/target", json=target, headers=_headers("script"))
    assert r.status_code == 200, r.text
    info = api.get("/api/info", headers=_headers("watcher")).json()
    assert info["presence_port"] == rc.presence_port


class _Heartbeats:
    """Heartbeats every 50 ms on a presence socket, from a thread (the page's worker)."""

    def __init__(self, ws, fire: bool) -> None:
        self.ws = ws
        self.fire = fire
        self.last_s = 0.0
        self.replies: list[dict] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        n = 0
        while not self._stop.is_set():
            n += 1
            self.replies.append(_beat(self.ws, self.fire, n))
            self.last_s = time.monotonic()
            self._stop.wait(0.05)

    def __enter__(self) -> _Heartbeats:
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join(5.0)


def _arm_and_emit(rc, api) -> None:
    r = api.post("/api/target", json={"camera": "left", "u": 330.0, "v": 250.0},
                 headers=_headers(PAGE))
    assert r.status_code == 200, r.text
    assert api.post("/api/laser/arm", headers=_headers(PAGE)).status_code == 200
    wait_for(rc.laser_output, timeout_s=10.0, what="emitting on fire heartbeats")


def test_emission_needs_the_heartbeats_of_the_presence_socket(rc, api):
    with connect(_url(rc), origin=PAGE_ORIGIN) as ws:
        with _Heartbeats(ws, fire=True) as hb:
            _arm_and_emit(rc, api)
            summary = rc.heartbeat_summary()
            assert summary["n"] > 0 and summary["max_gap_ms"] < 300, summary
        # The heartbeats stopped (a frozen worker): STANDBY 300 ms after the last one.
        while rc.laser_output():
            time.sleep(0.0005)
        off_after_s = time.monotonic() - hb.last_s
        assert 0.25 < off_after_s < 0.35, f"laser off {off_after_s * 1e3:.0f} ms after the " \
                                          "last heartbeat"
        assert all(r["ok"] for r in hb.replies)
        assert rc.state()["laser"] == "standby"  # presence lost: disarmed, as through /ws


def test_closing_the_presence_socket_while_emitting_stops_at_once(rc, api):
    ws = connect(_url(rc), origin=PAGE_ORIGIN)
    with _Heartbeats(ws, fire=True):
        _arm_and_emit(rc, api)
        t_close = time.monotonic()
        ws.close()
    while rc.laser_output():
        time.sleep(0.0005)
    off_s = time.monotonic() - t_close
    assert off_s < 0.1, f"laser off {off_s * 1e3:.0f} ms after the socket closed"
    wait_for(lambda: rc.control_json()["holder"] is None, timeout_s=1.0, what="lease free")


def test_create_app_refuses_a_lease_or_limits_for_the_loop_process(rc):
    from app.control import ControlLease

    with pytest.raises(ValueError, match="lease"):
        create_app(rc, token=TOKEN, lease=ControlLease())
    with pytest.raises(ValueError, match="command_rate_hz"):
        create_app(rc, token=TOKEN, command_rate_hz=5.0)
    assert rc.spec.commands == CommandLimits()
