"""Access control of the console's HTTP / WebSocket API.

- Every route of the app is enumerated from ``app.routes`` and must be classified here: an
  ``/api`` route without an entry in ``API_CALLS`` fails the test, so a new route cannot be
  forgotten. Each is called without a token (401), with a wrong one (403; header and
  ``?token=``), with valid bodies and path parameters so that it is the token check that
  refuses, and with the right token (not refused, no 5xx).
- The page and ``/static/*`` work without a token; ``/ws`` closes with 1008 without or with
  a wrong token and with a foreign ``Origin``, and accepts the page's own origin.
- ``Host: evil.example`` gets 400 (DNS rebinding), HTTP and WebSocket, through TestClient
  and through a real uvicorn server.
- The control lease (one controlling client; stop and disarm always allowed; heartbeats;
  release at once when the WebSocket closes), body size (413, with and without
  Content-Length), too many path points (422), rate limit (429, then recovered) and the
  audit log of a recorded session.

Each test that depends on the lease or the rate limiter builds its own app (a fresh lease
and limiter) around the module's one running console.
"""

from __future__ import annotations

import base64
import os
import socket
import time
import uuid

import httpx
import pytest
from fastapi.routing import APIRoute, APIWebSocketRoute
from fastapi.testclient import TestClient
from starlette.routing import Mount, Route
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect
from websockets.sync.client import connect

from app.api import create_app, iter_routes
from app.runtime import Console, ConsoleOptions
from tests._net import UvicornThread, free_port

TOKEN = "sec-token-4242"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
WRONG = {"Authorization": "Bearer wrong-token"}

TRIANGLE = [[300.0, 200.0], [330.0, 200.0], [315.0, 225.0]]
# (method, route path) -> (URL with valid path parameters, valid JSON body or None)
API_CALLS: dict[tuple[str, str], tuple[str, dict | None]] = {
    ("GET", "/api/state"): ("/api/state", None),
    ("GET", "/api/info"): ("/api/info", None),
    ("POST", "/api/target"): ("/api/target", {"camera": "left", "u": 250.0, "v": 190.0}),
    ("POST", "/api/targets"): ("/api/targets", {"camera": "left", "points": [[250, 190]]}),
    ("POST", "/api/path"): ("/api/path", {"camera": "left", "points": [[250, 190], [270, 190]],
                                          "speed_px_s": 50.0, "preview": True}),
    ("POST", "/api/pattern"): ("/api/pattern", {"camera": "left", "kind": "line",
                                                "center": [260, 190], "size_px": 20.0,
                                                "speed_px_s": 50.0, "preview": True}),
    ("POST", "/api/servo/start"): ("/api/servo/start", None),
    ("POST", "/api/servo/stop"): ("/api/servo/stop", None),
    ("POST", "/api/stop"): ("/api/stop", None),
    ("POST", "/api/stop/reset"): ("/api/stop/reset", None),
    ("POST", "/api/laser/arm"): ("/api/laser/arm", None),
    ("POST", "/api/laser/disarm"): ("/api/laser/disarm", None),
    ("POST", "/api/control/release"): ("/api/control/release", None),
    ("POST", "/api/heartbeat"): ("/api/heartbeat", {"fire": False}),
    ("POST", "/api/mirror/recover"): ("/api/mirror/recover", None),
    ("GET", "/api/zones"): ("/api/zones", None),
    ("POST", "/api/zones"): ("/api/zones", {"camera": "left", "points": TRIANGLE}),
    ("DELETE", "/api/zones"): ("/api/zones", None),
    ("DELETE", "/api/zones/{zone}"): ("/api/zones/1", None),
    ("POST", "/api/clear"): ("/api/clear", None),
    ("POST", "/api/undo"): ("/api/undo", None),
    ("GET", "/api/config"): ("/api/config", None),
    ("PATCH", "/api/config"): ("/api/config", {"gain": 10.0}),
    ("GET", "/api/dose"): ("/api/dose?stride=20", None),
    ("GET", "/api/dose/overlay/{camera}.png"): ("/api/dose/overlay/left.png", None),
    ("PATCH", "/api/dose"): ("/api/dose", {"power_w": 2.0}),
    ("DELETE", "/api/dose"): ("/api/dose", None),
    ("GET", "/api/telemetry"): ("/api/telemetry?since=0&max_records=10", None),
    ("GET", "/api/presence"): ("/api/presence?since=0", None),
    ("GET", "/api/sessions"): ("/api/sessions", None),
    ("GET", "/api/sessions/{session_id}"): ("/api/sessions/1?audit_limit=5", None),
    ("GET", "/api/sessions/{session_id}/telemetry.csv"): ("/api/sessions/1/telemetry.csv",
                                                          None),
    ("GET", "/api/sessions/{session_id}/export.mcap"): ("/api/sessions/1/export.mcap", None),
    ("GET", "/api/sessions/{session_id}/replay.json"): ("/api/sessions/1/replay.json", None),
    ("GET", "/api/sessions/{session_id}/frames/{camera}/{index}"): (
        "/api/sessions/1/frames/left/0", None),
    ("GET", "/api/frames/{camera}.jpg"): ("/api/frames/left.jpg", None),
    ("GET", "/api/stream/{camera}"): ("/api/stream/left", None),
}
# Routes outside /api that need no token: the page, its static files, the OpenAPI docs.
PUBLIC = {("GET", "/"), ("GET", "/openapi.json"), ("GET", "/docs"),
          ("GET", "/docs/oauth2-redirect"), ("GET", "/redoc")}
STREAMING = {("GET", "/api/stream/{camera}")}  # infinite: only the status line is read


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    db = tmp_path_factory.mktemp("sec") / "sec.sqlite"
    con = Console(ConsoleOptions(mode="stereo", db_path=str(db), images=False))
    con.start()
    yield con
    con.stop()


def _app(console, **kw):
    return create_app(console, token=TOKEN, allowed_hosts=["testserver"], **kw)


@pytest.fixture(scope="module")
def app(console):
    return _app(console)


@pytest.fixture(scope="module")
def client(app):
    with TestClient(app) as c:
        yield c


@pytest.fixture
def fresh(console):
    """A new app (its own lease and rate limiter) on the module's console, and a clean
    console state afterwards."""
    made = []

    def make(**kw) -> TestClient:
        c = TestClient(_app(console, **kw))
        c.__enter__()
        made.append(c)
        return c

    yield make
    for c in made:
        c.__exit__(None, None, None)
    _clean(console)


def _clean(console):
    with TestClient(_app(console)) as c:
        h = {**AUTH, "X-Client-Id": "cleaner"}
        c.post("/api/laser/disarm", headers=h)
        c.post("/api/stop", headers=h)
        assert c.post("/api/stop/reset", headers=h).status_code == 200
        c.delete("/api/zones", headers=h)


def _http_routes(app) -> set[tuple[str, str]]:
    out = set()
    for r in iter_routes(app):
        if isinstance(r, APIRoute | Route) and not isinstance(r, Mount):
            for m in r.methods or ():
                if m != "HEAD":
                    out.add((m, r.path))
    return out


# -- every route ---------------------------------------------------------------------------
def test_every_route_is_classified(app):
    """A new route must be added to API_CALLS (or PUBLIC): nothing is forgotten."""
    routes = _http_routes(app)
    api = {r for r in routes if r[1].startswith("/api")}
    assert api - set(API_CALLS) == set(), "routes under /api not covered by API_CALLS"
    assert set(API_CALLS) - api == set(), "API_CALLS lists routes the app does not have"
    assert routes - api - PUBLIC == set(), "routes outside /api that are neither /api nor PUBLIC"
    ws = {r.path for r in iter_routes(app) if isinstance(r, APIWebSocketRoute)}
    assert ws == {"/ws"}
    mounts = {r.path for r in iter_routes(app) if isinstance(r, Mount)}
    assert mounts == {"/static"}
    # Every /api route really has the token dependency (not only a check in some handlers).
    for r in iter_routes(app):
        if isinstance(r, APIRoute) and r.path.startswith("/api"):
            assert r.dependencies, f"{r.path} has no dependency (the token check)"


def _call(c: TestClient, method: str, route: str, headers: dict, query: str = ""):
    url, body = API_CALLS[(method, route)]
    if query:
        url += ("&" if "?" in url else "?") + query
    kw = {"json": body} if body is not None else {}
    if (method, route) in STREAMING:
        with c.stream(method, url, headers=headers, **kw) as r:
            return r.status_code, ""
    r = c.request(method, url, headers=headers, **kw)
    return r.status_code, r.text


@pytest.mark.parametrize(("method", "route"), sorted(API_CALLS))
def test_api_route_needs_the_token(client, method, route):
    status, text = _call(client, method, route, {})
    assert status == 401, text
    status, text = _call(client, method, route, WRONG)
    assert status == 403, text
    status, text = _call(client, method, route, {}, query="token=wrong-token")
    assert status == 403, text
    status, text = _call(client, method, route, {"Authorization": "Basic " + TOKEN})
    assert status == 401, text  # only Bearer counts


def test_api_routes_with_the_token_are_not_refused(console, fresh):
    """The same valid calls with the right token reach their handlers: whatever they answer
    (404 for an unknown zone, 409 for a stop latched by the call before...), it is not the
    token check and never a 5xx."""
    c = fresh()
    h = {**AUTH, "X-Client-Id": "route-check"}
    for method, route in sorted(API_CALLS):
        status, text = _call(c, method, route, h)
        assert status not in (401, 403) and status < 500, (method, route, status, text)
    status, _ = _call(c, "GET", "/api/state", {}, query=f"token={TOKEN}")
    assert status == 200


def test_page_and_static_files_need_no_token(client):
    r = client.get("/")
    assert r.status_code == 200 and "<html" in r.text.lower()
    for name in ("js/main.js", "js/presence.worker.js", "js/protocol.js", "style.css",
                 "index.html"):
        r = client.get(f"/static/{name}")
        assert r.status_code == 200 and len(r.content) > 0, name
        if name.endswith(".js"):  # ES modules load only with a JavaScript MIME type
            assert "javascript" in r.headers["content-type"], r.headers["content-type"]
    assert client.get("/static/nope.js").status_code == 404


@pytest.mark.parametrize("path", sorted(p for _, p in PUBLIC))
def test_public_routes_work_without_token(app, path):
    """The page and the OpenAPI docs (README: "OpenAPI at /docs") need no token."""
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get(path)
    assert r.status_code == 200, (path, r.status_code, r.text[:200])


# -- WebSocket -------------------------------------------------------------------------------
@pytest.mark.parametrize("url", ["/ws", "/ws?token=wrong", "/ws?token=", "/ws?client=x"])
def test_websocket_without_or_with_a_wrong_token_is_closed_1008(client, url):
    with pytest.raises(WebSocketDisconnect) as exc, client.websocket_connect(url) as ws:
        ws.receive_json()
    assert exc.value.code == 1008


def test_websocket_with_a_wrong_bearer_header_is_closed_1008(client):
    with pytest.raises(WebSocketDisconnect) as exc, \
            client.websocket_connect("/ws", headers=WRONG) as ws:
        ws.receive_json()
    assert exc.value.code == 1008


@pytest.mark.parametrize("origin", ["http://evil.example", "https://evil.example",
                                    "http://testserver.evil.example", "null",
                                    "http://testserver:8000"])
def test_websocket_from_a_foreign_origin_is_closed_1008_even_with_the_token(client, origin):
    with pytest.raises(WebSocketDisconnect) as exc, \
            client.websocket_connect(f"/ws?token={TOKEN}", headers={"Origin": origin}) as ws:
        ws.receive_json()
    assert exc.value.code == 1008


@pytest.mark.parametrize("origin", ["http://testserver", "https://testserver"])
def test_websocket_from_the_pages_origin_is_accepted(client, origin):
    with client.websocket_connect(f"/ws?token={TOKEN}&client=page",
                                  headers={"Origin": origin}) as ws:
        msg = ws.receive_json()
        assert msg["type"] == "telemetry" and msg["client"] == "page"


def test_websocket_token_in_the_header_is_accepted(client):
    with client.websocket_connect("/ws", headers=AUTH) as ws:
        assert ws.receive_json()["type"] == "telemetry"


def test_websocket_binary_frame_is_refused_cleanly(client):
    """A binary frame (the protocol is JSON text) gets an error reply or a close with 1003
    (unsupported data), never an exception inside the app."""
    with client.websocket_connect(f"/ws?token={TOKEN}&client=binary") as ws:
        ws.send_bytes(b'{"type": "state", "id": 1}')
        try:
            for _ in range(400):
                msg = ws.receive_json()
                if msg["type"] == "reply":
                    assert not msg["ok"] and 400 <= msg["status"] < 500, msg
                    break
        except WebSocketDisconnect as exc:
            assert exc.code == 1003, exc.code


def test_websocket_with_a_bad_client_id_is_closed_1008(client):
    with pytest.raises(WebSocketDisconnect) as exc, \
            client.websocket_connect(f"/ws?token={TOKEN}&client=a%20b") as ws:
        ws.receive_json()
    assert exc.value.code == 1008


# -- Host header (DNS rebinding) -------------------------------------------------------------
@pytest.mark.parametrize("host", ["evil.example", "evil.example:8000", "127.0.0.1.evil.example"])
def test_foreign_host_header_is_refused_http(client, host):
    for url in ("/api/state", "/", "/static/js/main.js"):
        r = client.get(url, headers={**AUTH, "Host": host})
        assert r.status_code == 400, (url, r.status_code)
    assert client.get("/api/state", headers=AUTH).status_code == 200


def test_foreign_host_header_is_refused_websocket(client):
    with pytest.raises(WebSocketDenialResponse) as exc, client.websocket_connect(
            f"/ws?token={TOKEN}", headers={"Host": "evil.example"}):
        pass
    assert exc.value.status_code == 400


@pytest.fixture(scope="module")
def server(console):
    """The console's app served by uvicorn on 127.0.0.1 (default Host allowlist)."""
    port = free_port()
    app = create_app(console, token=TOKEN, max_body_bytes=4096)
    with UvicornThread(app, port):
        yield f"127.0.0.1:{port}"


def test_foreign_host_header_is_refused_by_the_real_server(server):
    base = f"http://{server}"
    assert httpx.get(base + "/api/state", headers=AUTH).status_code == 200
    r = httpx.get(base + "/api/state", headers={**AUTH, "Host": "evil.example"})
    assert r.status_code == 400
    r = httpx.get(base + "/", headers={"Host": f"evil.example:{server.split(':')[1]}"})
    assert r.status_code == 400
    with connect(f"ws://{server}/ws?token={TOKEN}", open_timeout=5) as ws:
        ws.recv(timeout=5)  # the right Host: accepted
    # A raw handshake (client libraries add their own Host header next to ours).
    assert _ws_handshake_status(server, server) == 101
    assert _ws_handshake_status(server, "evil.example") == 400
    assert _ws_handshake_status(server, f"evil.example:{server.split(':')[1]}") == 400


def _ws_handshake_status(server: str, host: str) -> int:
    """Status of a WebSocket upgrade sent with exactly this Host header."""
    addr, port = server.split(":")
    key = base64.b64encode(os.urandom(16)).decode()
    req = (f"GET /ws?token={TOKEN} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\n"
           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
           "Sec-WebSocket-Version: 13\r\n\r\n")
    with socket.create_connection((addr, int(port)), timeout=5) as s:
        s.sendall(req.encode())
        line = s.makefile("rb").readline().decode()
    return int(line.split()[1])


def test_chunked_body_over_the_limit_is_refused_by_the_real_server(server):
    """No Content-Length (chunked transfer): the limit is counted while streaming."""
    def chunks():
        for _ in range(64):
            yield b" " * 256
        yield b'{"fire": false}'

    r = httpx.post(f"http://{server}/api/heartbeat", content=chunks(),
                   headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 413, r.text
    r = httpx.post(f"http://{server}/api/heartbeat", content=iter([b'{"fire": ', b"false}"]),
                   headers={**AUTH, "Content-Type": "application/json",
                            "X-Client-Id": "chunky"})
    assert r.status_code == 200, r.text


# -- control lease -------------------------------------------------------------------------
def test_one_controlling_client_stop_and_disarm_always_allowed(fresh):
    c = fresh()
    a = {**AUTH, "X-Client-Id": "A"}
    b = {**AUTH, "X-Client-Id": "B"}
    target = API_CALLS[("POST", "/api/target")][1]

    def beat():  # A's heartbeat; B's request follows at once (well inside the 0.3 s)
        assert c.post("/api/heartbeat", json={"fire": False}, headers=a).status_code == 200

    beat()
    r = c.post("/api/target", json=target, headers=b)
    assert r.status_code == 409 and "'A'" in r.json()["detail"], r.text
    assert c.get("/api/state", headers=b).json()["control"]["holder"] == "A"
    for method, url in (("POST", "/api/targets"), ("POST", "/api/path"),
                        ("POST", "/api/servo/start"), ("POST", "/api/stop/reset"),
                        ("POST", "/api/laser/arm"), ("POST", "/api/zones"),
                        ("PATCH", "/api/config"), ("DELETE", "/api/zones"),
                        ("POST", "/api/heartbeat")):
        beat()
        body = API_CALLS[(method, url)][1]
        r = c.request(method, url, json=body, headers=b)
        assert r.status_code == 409 and "'A'" in r.json()["detail"], (url, r.text)
    # Anyone may stop and disarm; watching (GET) is free.
    beat()
    assert c.post("/api/stop", headers=b).status_code == 200
    assert c.post("/api/laser/disarm", headers=b).status_code == 200
    assert c.get("/api/state", headers=b).status_code == 200
    beat()
    assert c.post("/api/stop/reset", headers=b).status_code == 409  # still A's
    # A goes silent for more than the 0.3 s heartbeat timeout: its presence lapses, but
    # control stays reserved for it for 2 s (a starved page must not lose control to a
    # watcher's click); then B may command.
    t_last = time.monotonic()
    time.sleep(0.45)
    r = c.post("/api/stop/reset", headers=b)
    assert r.status_code == 409 and "'A'" in r.json()["detail"] \
        and "paused" in r.json()["detail"], r.text
    control = c.get("/api/state", headers=b).json()["control"]
    assert control["holder"] == "A" and control["paused"], control
    time.sleep(max(0.0, t_last + 0.3 + 2.0 + 0.1 - time.monotonic()))
    r = c.post("/api/stop/reset", headers=b)
    assert r.status_code == 200, r.text
    r = c.post("/api/target", json=target, headers=b)
    assert r.status_code == 200, r.text
    assert c.get("/api/state", headers=a).json()["control"]["holder"] == "B"
    r = c.post("/api/heartbeat", json={"fire": False}, headers=a)
    assert r.status_code == 409 and "'B'" in r.json()["detail"]


def test_lease_is_released_at_once_when_the_websocket_closes(fresh):
    c = fresh()
    b = {**AUTH, "X-Client-Id": "B"}
    with c.websocket_connect(f"/ws?token={TOKEN}&client=W") as ws:
        for i in range(3):
            ws.send_json({"type": "heartbeat", "id": i, "fire": False})
            assert _reply(ws, i)["ok"]
        # A command too: without the release, W would hold the lease for 2 s after it.
        t_cmd = time.monotonic()
        ws.send_json({"type": "clear", "id": 10})
        assert _reply(ws, 10)["ok"]
        r = c.post("/api/clear", headers=b)
        assert r.status_code == 409 and "'W'" in r.json()["detail"], r.text
        assert c.get("/api/state", headers=b).json()["control"]["holder"] == "W"
    control = c.get("/api/state", headers=b).json()["control"]
    r = c.post("/api/clear", headers=b)
    elapsed = time.monotonic() - t_cmd
    assert elapsed < 2.0, elapsed  # inside W's command lease: only the release explains it
    assert control == {"holder": None, "expires_in_s": None, "paused": False}
    assert r.status_code == 200, r.text
    assert c.get("/api/state", headers=b).json()["control"]["holder"] == "B"


def test_a_client_gives_up_control_and_another_takes_it_at_once(fresh):
    """``POST /api/control/release``: the holder's lease ends now, not 2 s after its last
    command; a heartbeating holder's presence ends with it (STANDBY); a client that does not
    hold the lease releases nothing, and the holder keeps it."""
    c = fresh()
    a = {**AUTH, "X-Client-Id": "A"}
    b = {**AUTH, "X-Client-Id": "B"}
    assert c.post("/api/clear", headers=a).status_code == 200  # A's 2 s command lease
    t_cmd = time.monotonic()
    r = c.post("/api/control/release", headers=b)
    assert r.status_code == 200 and r.json()["released"] is False, r.text
    assert r.json()["control"]["holder"] == "A"
    assert c.post("/api/clear", headers=b).status_code == 409
    r = c.post("/api/control/release", headers=a)
    assert r.status_code == 200 and r.json() == {
        "released": True, "control": {"holder": None, "expires_in_s": None, "paused": False}}
    assert c.post("/api/clear", headers=b).status_code == 200
    assert time.monotonic() - t_cmd < 2.0  # inside A's lease: only the release explains it
    # A heartbeating, armed holder over the WebSocket: releasing drops the laser too.
    with c.websocket_connect(f"/ws?token={TOKEN}&client=W") as ws:
        assert c.post("/api/control/release", headers=b).json()["released"] is True
        ws.send_json({"type": "heartbeat", "id": 1, "fire": False})
        assert _reply(ws, 1)["ok"]
        ws.send_json({"type": "arm", "id": 2})
        assert _reply(ws, 2)["ok"]
        assert c.get("/api/state", headers=b).json()["laser"] == "ready"
        ws.send_json({"type": "control_release", "id": 3})
        rep = _reply(ws, 3)
        assert rep["ok"] and rep["result"]["released"] is True, rep
        st = c.get("/api/state", headers=b).json()
        assert st["laser"] == "standby" and st["control"]["holder"] is None, st


def test_websocket_heartbeat_lease_blocks_http_clients(fresh):
    c = fresh()
    b = {**AUTH, "X-Client-Id": "B"}
    with c.websocket_connect(f"/ws?token={TOKEN}&client=W2") as ws:
        ws.send_json({"type": "heartbeat", "id": 1, "fire": False})
        assert _reply(ws, 1)["ok"]
        ws.send_json({"type": "servo_stop", "id": 2})  # and a 2 s command lease
        assert _reply(ws, 2)["ok"]
        r = c.post("/api/laser/arm", headers=b)
        assert r.status_code == 409 and "'W2'" in r.json()["detail"]
        # Stop over HTTP by another client is still honoured.
        assert c.post("/api/stop", headers=b).status_code == 200
        # And a second WebSocket client is refused control the same way.
        with c.websocket_connect(f"/ws?token={TOKEN}&client=W3") as ws3:
            ws3.send_json({"type": "clear", "id": 5})
            rep = _reply(ws3, 5)
            assert not rep["ok"] and rep["status"] == 409 and "'W2'" in rep["error"]
            ws3.send_json({"type": "disarm", "id": 6})
            assert _reply(ws3, 6)["ok"]
            ws3.send_json({"type": "stop", "id": 7})
            assert _reply(ws3, 7)["ok"]


def _reply(ws, msg_id, n=400):
    for _ in range(n):
        msg = ws.receive_json()
        if msg["type"] == "reply" and msg["id"] == msg_id:
            return msg
    raise AssertionError(f"no reply {msg_id}")


# -- limits ----------------------------------------------------------------------------------
def test_body_over_the_limit_is_refused_413(fresh):
    c = fresh(max_body_bytes=1024)
    h = {**AUTH, "X-Client-Id": "big", "Content-Type": "application/json"}
    pts = [[300.0 + i % 10, 200.0] for i in range(200)]  # ~3 kB of JSON
    r = c.post("/api/targets", json={"camera": "left", "points": pts}, headers=h)
    assert r.status_code == 413 and "too large" in r.json()["detail"], r.text
    # Without Content-Length (chunked transfer encoding): counted while reading.
    body = b'{"fire": false' + b" " * 2000 + b"}"

    def gen():
        for k in range(0, len(body), 100):
            yield body[k:k + 100]

    req = c.build_request("POST", "/api/heartbeat", content=gen(), headers=h)
    assert "content-length" not in req.headers and req.headers["transfer-encoding"] == "chunked"
    r = c.send(req)
    assert r.status_code == 413, r.text
    # A lying Content-Length is refused too, and a small body passes.
    r = c.post("/api/heartbeat", content=b'{"fire": false}',
               headers={**h, "Content-Length": "999999"})
    assert r.status_code == 413
    small = b'{"fire": false}'
    r = c.send(c.build_request("POST", "/api/heartbeat", content=iter([small]), headers=h))
    assert r.status_code == 200, r.text
    # The WebSocket has the same limit (a reply with status 413, the socket stays open).
    with c.websocket_connect(f"/ws?token={TOKEN}&client=big") as ws:
        ws.send_text('{"type": "heartbeat", "id": 1, "fire": false, "pad": "' + "x" * 2000
                     + '"}')
        rep = _reply(ws, None)
        assert rep["status"] == 413 and not rep["ok"]
        ws.send_json({"type": "heartbeat", "id": 2, "fire": False})
        assert _reply(ws, 2)["ok"]


def test_path_with_too_many_points_is_422(client):
    h = {**AUTH, "X-Client-Id": "pathy"}
    pts = [[250.0 + (i % 40) * 0.5, 190.0] for i in range(2001)]
    r = client.post("/api/path", json={"camera": "left", "points": pts, "speed_px_s": 50,
                                       "preview": True}, headers=h)
    assert r.status_code == 422 and "points" in str(r.json()["detail"]), r.text
    r = client.post("/api/targets", json={"camera": "left", "points": pts}, headers=h)
    assert r.status_code == 422
    r = client.post("/api/zones", json={"camera": "left", "points": pts[:257]}, headers=h)
    assert r.status_code == 422


def test_rate_limit_429_after_the_burst_then_recovers(fresh):
    rate, burst = 5.0, 5
    c = fresh(command_rate_hz=rate, command_burst=burst)
    h = {**AUTH, "X-Client-Id": "rapid"}
    t0 = time.monotonic()
    answers = [c.post("/api/clear", headers=h) for _ in range(burst + 10)]
    elapsed = time.monotonic() - t0
    statuses = [r.status_code for r in answers]
    assert 429 in statuses, statuses
    first = statuses.index(429)
    assert burst <= first <= burst + int(elapsed * rate) + 1, (statuses, elapsed)
    assert set(statuses[:first]) == {200}
    # (Not one more request here to see a 429: on a slow machine the bucket may have
    # refilled a token by then.)
    assert "too many" in answers[first].json()["detail"], answers[first].json()
    # Stop and disarm are never rate-limited; heartbeats have their own bucket.
    for _ in range(3):
        assert c.post("/api/stop", headers=h).status_code == 200
        assert c.post("/api/laser/disarm", headers=h).status_code == 200
    assert c.post("/api/heartbeat", json={"fire": False}, headers=h).status_code == 200
    # After 1/rate the bucket has a token again; after burst/rate it is full.
    time.sleep(1.5 / rate)
    assert c.post("/api/stop/reset", headers=h).status_code == 200
    time.sleep(burst / rate + 0.1)
    assert [c.post("/api/clear", headers=h).status_code for _ in range(burst)] == [200] * burst


# -- audit ---------------------------------------------------------------------------------
def test_commands_are_audited_with_client_command_ok_status(fresh):
    c = fresh()
    tag = uuid.uuid4().hex[:8]
    a = {**AUTH, "X-Client-Id": f"A-{tag}"}
    b = {**AUTH, "X-Client-Id": f"B-{tag}"}
    target = API_CALLS[("POST", "/api/target")][1]
    assert c.post("/api/heartbeat", json={"fire": True}, headers=a).status_code == 200
    assert c.post("/api/target", json=target, headers=a).status_code == 200
    assert c.post("/api/target", json=target, headers=b).status_code == 409
    assert c.post("/api/stop", headers=b).status_code == 200
    assert c.post("/api/stop/reset", headers=a).status_code == 200
    assert c.post("/api/undo", headers=a).status_code == 409  # refused by the console
    assert c.get("/api/state").status_code == 401
    sessions = c.get("/api/sessions", headers=a).json()
    sid = sessions["current"]
    assert sid is not None and sid in [s["id"] for s in sessions["sessions"]]
    audit = c.get(f"/api/sessions/{sid}", headers=a).json()["audit"]
    rows = [(r["client"], r["command"], r["ok"], r["status"]) for r in audit
            if r["client"] in (f"A-{tag}", f"B-{tag}")]
    expected = [(f"A-{tag}", "heartbeat", True, 200), (f"A-{tag}", "target", True, 200),
                (f"B-{tag}", "target", False, 409), (f"B-{tag}", "stop", True, 200),
                (f"A-{tag}", "reset", True, 200), (f"A-{tag}", "undo", False, 409)]
    assert rows == expected[::-1], rows  # newest first
    refused = next(r for r in audit if r["client"] == f"B-{tag}" and r["command"] == "target")
    assert f"A-{tag}" in refused["result"] and refused["args"]["u"] == target["u"]
    assert any(r["client"] == "?" and r["status"] == 401 and r["command"] == "GET /api/state"
               for r in audit)
    # The audit lists every command kind with the same fields.
    for r in audit:
        assert {"client", "command", "ok", "status", "t_utc", "args", "result"} <= set(r)


def test_lease_takeover_rules_with_a_fake_clock():
    """A heartbeating holder's hiccup does not hand control to a watcher's heartbeats or
    commands for takeover_s; a script's lapsed command lease is free at once;
    a released lease is free for everyone."""
    from app.control import ControlLease, LeaseHeld

    now = [0.0]
    lease = ControlLease(heartbeat_timeout_s=0.3, command_lease_s=2.0, takeover_s=2.0,
                         clock=lambda: now[0])
    lease.claim("page-a", heartbeat=True)
    now[0] = 0.5  # page-a's heartbeats paused for 0.5 s: lapsed, but reserved
    with pytest.raises(LeaseHeld, match="page-a"):
        lease.claim("page-b", heartbeat=True)
    assert lease.claim("page-a", heartbeat=True)  # the holder itself comes back
    now[0] = 1.0
    with pytest.raises(LeaseHeld):
        lease.claim("page-b", heartbeat=True)
    now[0] = 2.7  # its last heartbeat at 0.5 s lapsed at 0.8 s: reserved until 2.8 s
    with pytest.raises(LeaseHeld):
        lease.claim("page-b", heartbeat=True)
    now[0] = 2.9
    assert lease.claim("page-b", heartbeat=True)
    assert lease.holder() == "page-b"
    # Commands (a click) from another client are refused during the reservation too.
    now[0] = 3.3  # page-b's last heartbeat at 2.9 s lapsed at 3.2 s: reserved until 5.2 s
    with pytest.raises(LeaseHeld, match="page-b"):
        lease.claim("page-c")
    assert lease.holder() == "page-b" and lease.to_json()["paused"]
    now[0] = 5.3
    assert lease.claim("page-c")
    # A script's command lease lapsing (2 s after its command) leaves nothing reserved.
    now[0] = 7.4
    assert lease.claim("page-d", heartbeat=True)
    # Release frees it for anyone immediately.
    assert lease.release("page-d")
    assert lease.claim("page-e", heartbeat=True)
