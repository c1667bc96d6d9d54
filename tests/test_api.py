"""Console API on the simulated stereo bench (TestClient, real background loop)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.runtime import Console, ConsoleOptions
from servo.analysis import path_tracking_stats

from ._waits import api_state, wait_api_state

TOKEN = "test-token-123"
H = {"Authorization": f"Bearer {TOKEN}", "X-Client-Id": "tester"}


@pytest.fixture(scope="module")
def console():
    con = Console(ConsoleOptions(mode="stereo"))
    con.start()
    yield con
    con.stop()


@pytest.fixture(scope="module")
def client(console):
    with TestClient(create_app(console, token=TOKEN, allowed_hosts=["testserver"])) as c:
        yield c


@pytest.fixture(autouse=True)
def _reset(client):
    client.patch("/api/config", json={"mode": "stereo", "law": "geodesic", "gain": 10.0,
                                      "tolerance_px": 0.2}, headers=H)
    client.post("/api/stop", headers=H)
    client.post("/api/stop/reset", headers=H)
    client.delete("/api/zones", headers=H)
    yield


def _state(client):
    return api_state(client, H)


def _wait(client, pred, timeout_s=15.0):
    return wait_api_state(client, pred, headers=H, timeout_s=timeout_s)


def _errors(s):
    return {c: np.hypot(s["spots"][c]["u"] - s["targets"][c]["u"],
                        s["spots"][c]["v"] - s["targets"][c]["v"]) for c in s["spots"]}


ROUTES = [
    ("get", "/api/state", None), ("get", "/api/info", None),
    ("post", "/api/target", {"camera": "left", "u": 300, "v": 200}),
    ("post", "/api/targets", {"camera": "left", "points": [[300, 200]]}),
    ("post", "/api/path", {"camera": "left", "points": [[300, 200], [320, 200]],
                           "speed_px_s": 50}),
    ("post", "/api/servo/start", None), ("post", "/api/servo/stop", None),
    ("post", "/api/stop", None), ("post", "/api/clear", None), ("post", "/api/undo", None),
    ("get", "/api/config", None), ("patch", "/api/config", {"gain": 5}),
    ("get", "/api/telemetry", None), ("get", "/api/frames/left.jpg", None),
    ("get", "/api/stream/left", None),
]


@pytest.mark.parametrize(("method", "url", "body"), ROUTES)
def test_every_api_route_needs_the_token(client, method, url, body):
    kw = {"json": body} if body is not None else {}
    r = getattr(client, method)(url, **kw)
    assert r.status_code == 401, r.text
    r = getattr(client, method)(url, headers={"Authorization": "Bearer wrong-token"}, **kw)
    assert r.status_code == 403, r.text
    r = getattr(client, method)(url + ("&" if "?" in url else "?") + "token=nope", **kw)
    assert r.status_code == 403


def test_page_is_served_without_token(client):
    r = client.get("/")
    assert r.status_code == 200 and "<html" in r.text.lower()


def test_state_has_the_documented_fields(client):
    s = _wait(client, lambda s: s["loop_hz"] > 0 and s["fps"] > 0)
    for k in ("mode", "servo", "law", "gain", "spots", "targets", "error_px", "loop_hz",
              "fps", "t"):
        assert k in s
    assert set(s["spots"]) == {"left", "right"}
    assert s["loop_hz"] > 100 and s["fps"] >= 25


def test_state_gives_each_spots_exposure_advice(client):
    """The simulated spot is clipped over about half of its pixels: "saturated"."""
    s = _wait(client, lambda s: all(s["cameras"][c]["spot"] for c in ("left", "right")))
    for cam in ("left", "right"):
        spot = s["cameras"][cam]["spot"]
        assert set(spot) == {"saturation", "contrast", "advice"}
        assert 0.25 < spot["saturation"] <= 1.0 and spot["contrast"] > 0.25
        assert spot["advice"] == "saturated"


def test_click_target_converges_in_both_images(client):
    r = client.post("/api/target", json={"camera": "left", "u": 250.0, "v": 190.0}, headers=H)
    assert r.status_code == 200, r.text
    tg = r.json()["targets"]
    assert tg["left"] == {"u": 250.0, "v": 190.0}
    assert 150 < tg["right"]["u"] < 350  # matched along the epipolar line
    s = _wait(client, lambda s: s["servo"] == "converged")
    errs = _errors(s)
    assert max(errs.values()) < 0.2, errs
    # The left target is exactly the click.
    assert s["targets"]["left"]["u"] == pytest.approx(250.0)


def test_mono_target_converges(client):
    assert client.patch("/api/config", json={"mode": "mono"}, headers=H).status_code == 200
    s = _state(client)
    assert set(s["spots"]) == {"left"}
    r = client.post("/api/target", json={"camera": "left", "u": 380.0, "v": 300.0}, headers=H)
    assert r.status_code == 200, r.text
    assert set(r.json()["targets"]) == {"left"}
    s = _wait(client, lambda s: s["servo"] == "converged")
    assert _errors(s)["left"] < 0.2
    r = client.post("/api/target", json={"camera": "right", "u": 380.0, "v": 300.0}, headers=H)
    assert r.status_code == 409 and "mono" in r.json()["detail"]


def test_targets_are_visited_in_order(client):
    pts = [[260.0, 200.0], [380.0, 210.0], [320.0, 300.0]]
    t0 = _state(client)["t"]
    r = client.post("/api/targets", json={"camera": "left", "points": pts}, headers=H)
    assert r.status_code == 200, r.text
    _wait(client, lambda s: s["servo"] == "converged" and s["pending_goals"] == 1
          and abs(s["targets"]["left"]["u"] - 320.0) < 1e-6, timeout_s=25)
    recs = client.get("/api/telemetry", params={"since": t0, "max_records": 5000},
                      headers=H).json()["records"]
    order = []
    for rec in recs:
        tl = rec["targets"]["left"]
        if tl is not None and (not order or order[-1] != (tl["u"], tl["v"])):
            order.append((tl["u"], tl["v"]))
    assert order == [tuple(p) for p in pts]
    # Each target was reached (error under tolerance) before the next one started.
    for (u, v) in [tuple(p) for p in pts[:-1]]:
        last = [r for r in recs if r["targets"]["left"] == {"u": u, "v": v}][-1]
        assert last["error_px"] < 0.2


def _follow(client, points, speed, timeout_s=40.0):
    t0 = _state(client)["t"]
    r = client.post("/api/path", json={"camera": "left", "points": points,
                                       "speed_px_s": speed}, headers=H)
    assert r.status_code == 200, r.text
    path = np.array(r.json()["paths"]["left"])
    _wait(client, lambda s: s["servo"] == "converged" and s["pending_goals"] == 1,
          timeout_s=timeout_s)
    recs = client.get("/api/telemetry", params={"since": t0, "max_records": 5000},
                      headers=H).json()["records"]
    # Keep the records of the path goal itself (after the spot reached the start).
    first = next(i for i, rec in enumerate(recs) if rec["event"] == "goal_reached")
    recs = [rec for rec in recs[first:] if rec["spots"]["left"] is not None]
    t = np.array([rec["t"] for rec in recs])
    traj = np.array([[rec["spots"]["left"]["u"], rec["spots"]["left"]["v"]] for rec in recs])
    return path_tracking_stats(t, traj, path, speed)


def test_l_shaped_path_is_followed_at_constant_speed(client):
    stats = _follow(client, [[240, 180], [400, 180], [400, 320]], 100.0)
    print("L path:", stats)
    assert stats["cross_track_mean_px"] < 1.0
    assert stats["speed_error_rel"] < 0.05


def test_curved_path_is_followed_at_constant_speed(client):
    a = np.linspace(0, 1.5 * np.pi, 60)
    pts = np.column_stack([320 + 70 * np.cos(a), 240 + 70 * np.sin(a)]).tolist()
    stats = _follow(client, pts, 100.0)
    print("curved path:", stats)
    assert stats["cross_track_mean_px"] < 1.0
    assert stats["speed_error_rel"] < 0.05


def test_circle_pattern_is_scanned_on_its_circle(client):
    """``POST /api/pattern``: a circle (size = diameter) placed by its centre, followed like a
    path. Its geometry is checked against the circle itself, the spot against the path."""
    body = {"camera": "left", "kind": "circle", "center": [320, 235], "size_px": 80,
            "speed_px_s": 100, "passes": 1}
    r = client.post("/api/pattern", json={**body, "preview": True}, headers=H)
    assert r.status_code == 200, r.text
    left = np.array(r.json()["paths"]["left"])
    radius = np.hypot(*(left - [320, 235]).T)
    np.testing.assert_allclose(radius, 40.0, atol=0.1)  # every vertex on the circle
    turned = np.unwrap(np.arctan2(*(left - [320, 235]).T[::-1]))
    assert abs(abs(turned[-1] - turned[0]) - 2 * np.pi) < 0.05  # one full turn
    assert r.json()["pattern"] == "circle" and _state(client)["pending_goals"] == 0
    t0 = _state(client)["t"]
    r = client.post("/api/pattern", json=body, headers=H)
    assert r.status_code == 200, r.text
    _wait(client, lambda s: s["servo"] == "converged" and s["pending_goals"] == 1,
          timeout_s=40.0)
    recs = client.get("/api/telemetry", params={"since": t0, "max_records": 5000},
                      headers=H).json()["records"]
    first = next(i for i, rec in enumerate(recs) if rec["event"] == "goal_reached")
    traj = np.array([[rec["spots"]["left"]["u"], rec["spots"]["left"]["v"]]
                     for rec in recs[first:] if rec["spots"]["left"] is not None])
    off = np.abs(np.hypot(*(traj - [320, 235]).T) - 40.0)
    assert off.mean() < 0.5 and off.max() < 1.5, (off.mean(), off.max())


@pytest.mark.parametrize(("extra", "needle"), [
    ({"kind": "circle", "size_px": 40, "spacing_px": 60}, "spacing_px"),
    ({"kind": "line", "size_px": 40, "passes": 0}, "passes"),
    ({"kind": "line", "size_px": -5}, "size_px"),
    ({"kind": "circle", "size_px": 40, "size_mm": 2}, "size_px"),
    ({"kind": "spiral", "size_px": 60, "speed_px_s": 1999}, "speed_px_s"),
    ({"kind": "raster", "spacing_px": 5}, "polygon"),
    ({"kind": "star", "size_px": 40}, "kind"),
])
def test_bad_pattern_is_refused_naming_the_field(client, extra, needle):
    body = {"camera": "left", "center": [320, 235], "speed_px_s": 100, **extra}
    r = client.post("/api/pattern", json=body, headers=H)
    assert r.status_code == 422, r.text
    assert needle in str(r.json()["detail"]), r.json()
    assert _state(client)["pending_goals"] == 0  # nothing half-installed


def test_pattern_crossing_a_zone_is_refused(client):
    z = client.post("/api/zones", json={"camera": "left", "points": [[355, 225], [375, 225],
                                                                      [375, 245], [355, 245]]},
                    headers=H)
    assert z.status_code == 200, z.text
    try:
        r = client.post("/api/pattern", json={"camera": "left", "kind": "raster",
                                              "center": [0, 0], "spacing_px": 8,
                                              "speed_px_s": 100,
                                              "polygon": [[300, 210], [380, 210], [380, 260],
                                                          [300, 260]]}, headers=H)
        assert r.status_code == 409 and "no-fire zone" in r.json()["detail"], r.text
        assert _state(client)["pending_goals"] == 0
    finally:
        client.delete("/api/zones", headers=H)


def test_path_preview_does_not_start(client):
    s0 = _state(client)
    r = client.post("/api/path", json={"camera": "left", "points": [[250, 200], [350, 200]],
                                       "speed_px_s": 80, "preview": True}, headers=H)
    assert r.status_code == 200
    body = r.json()
    assert body["preview"] and len(body["paths"]["left"]) > 40 and "right" in body["paths"]
    assert body["length_px"] == pytest.approx(100.0, abs=0.5)
    assert _state(client)["pending_goals"] == s0["pending_goals"] == 0


@pytest.mark.parametrize(("url", "body", "status", "needle"), [
    ("/api/target", {"camera": "left", "u": 700, "v": 100}, 422, "outside"),
    ("/api/target", {"camera": "left", "u": -3, "v": 100}, 422, "outside"),
    ("/api/target", {"camera": "middle", "u": 10, "v": 10}, 422, "camera"),
    ("/api/target", {"camera": "left", "u": "x", "v": 10}, 422, "u"),
    ("/api/target", {"camera": "left", "v": 10}, 422, "u"),
    ("/api/target", {"camera": "left", "u": 5, "v": 240}, 409, "not visible"),
    ("/api/target", {"camera": "left", "u": 620, "v": 240}, 409, "not visible"),
    ("/api/targets", {"camera": "left", "points": []}, 422, "points"),
    ("/api/targets", {"camera": "left", "points": [[1, 2, 3]]}, 422, "points"),
    ("/api/targets", {"camera": "left", "points": [[300, 200], [5, 240]]}, 409, "target 1"),
    ("/api/path", {"camera": "left", "points": [[300, 200]], "speed_px_s": 50}, 422,
     "points"),
    ("/api/path", {"camera": "left", "points": [[300, 200], [310, 200]], "speed_px_s": 0},
     422, "speed"),
    ("/api/path", {"camera": "left", "points": [[300, 200], [310, 200]]}, 422, "speed"),
    ("/api/path", {"camera": "left", "points": [[300, 200], [300, 200]], "speed_px_s": 5},
     422, "zero length"),
    ("/api/path", {"camera": "left", "points": [[300, 200]] * 2001, "speed_px_s": 5}, 422,
     "points"),
    ("/api/path", {"camera": "left", "points": [[300, 200], [5, 240]], "speed_px_s": 50},
     409, "path point"),
])
def test_bad_input_is_refused_and_the_loop_keeps_running(client, url, body, status, needle):
    t0 = _state(client)["t"]
    r = client.post(url, json=body, headers=H)
    assert r.status_code == status, r.text
    assert needle in str(r.json()["detail"])
    s = _wait(client, lambda s: s["t"] > t0 + 0.02, timeout_s=3)
    assert s["pending_goals"] == 0  # nothing half-installed


def test_unreachable_target_is_refused(client):
    """A point whose mirror angle exceeds the actuator's limit: 409 with the reason."""
    client.patch("/api/config", json={"mode": "mono"}, headers=H)
    r = client.post("/api/target", json={"camera": "left", "u": 60, "v": 25}, headers=H)
    assert r.status_code == 409 and "not reachable" in r.json()["detail"], r.text


def test_config_patch(client):
    r = client.patch("/api/config", json={"law": "linear", "gain": 7.5}, headers=H)
    assert r.status_code == 200 and r.json()["law"] == "linear" and r.json()["gain"] == 7.5
    for bad in ({"gain": -1}, {"gain": "fast"}, {"law": "pid"}, {"mode": "tri"},
                {"tolerance_px": 0}, {"bogus": 1}):
        assert client.patch("/api/config", json=bad, headers=H).status_code == 422
    assert client.get("/api/config", headers=H).json()["gain"] == 7.5  # unchanged


def test_stop_holds_and_clears(client):
    client.post("/api/targets", json={"camera": "left", "points": [[260, 200], [380, 260]]},
                headers=H)
    r = client.post("/api/stop", headers=H)
    assert r.status_code == 200
    s = _state(client)
    assert s["servo"] == "stopped" and s["pending_goals"] == 0 and not s["enabled"]
    assert s["laser"] == "standby" and [f["code"] for f in s["faults"]] == ["stop"]
    m0 = s["mirror_rad"]
    time.sleep(0.2)
    assert np.allclose(_state(client)["mirror_rad"], m0, atol=1e-5)  # held
    assert client.post("/api/undo", headers=H).status_code == 409
    # The stop latches: no target, no start, no arming until it is reset.
    for url, body in (("/api/target", {"camera": "left", "u": 300, "v": 240}),
                      ("/api/servo/start", None), ("/api/laser/arm", None)):
        r = client.post(url, json=body, headers=H)
        assert r.status_code == 409 and "stop" in r.json()["detail"], (url, r.text)
    r = client.post("/api/stop/reset", headers=H)
    assert r.status_code == 200 and r.json()["cleared"] == ["stop"]
    s = _state(client)
    assert s["servo"] == "idle" and s["faults"] == [] and s["laser"] == "standby"
    assert client.post("/api/target", json={"camera": "left", "u": 300, "v": 240},
                       headers=H).status_code == 200


def test_frames_and_stream(client):
    r = client.get("/api/frames/right.jpg", headers=H)
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (480, 640, 3)
    assert client.get("/api/frames/middle.jpg", headers=H).status_code == 404
    with client.stream("GET", f"/api/stream/left?token={TOKEN}") as resp:
        assert resp.status_code == 200
        assert resp.headers["content-type"].startswith("multipart/x-mixed-replace")
        buf = b""
        for chunk in resp.iter_bytes():
            buf += chunk
            if buf.count(b"--frame") >= 2:
                break
    assert b"Content-Type: image/jpeg" in buf


def test_websocket_telemetry_rate_and_commands(client):
    with client.websocket_connect(f"/ws?token={TOKEN}&client=tester") as ws:
        n, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < 1.0:
            msg = ws.receive_json()
            if msg["type"] == "telemetry":
                n += 1
        rate = n / (time.monotonic() - t0)
        print("telemetry rate", rate)
        assert rate >= 30
        for k in ("t", "spots", "targets", "errors", "omega", "mirror_rad", "servo"):
            assert k in msg
        ws.send_json({"type": "target", "id": 7, "camera": "left", "u": 300, "v": 220})
        reply = _next_reply(ws)
        assert reply["id"] == 7 and reply["ok"], reply
        ws.send_json({"type": "target", "id": 8, "camera": "left", "u": 3000, "v": 220})
        reply = _next_reply(ws)
        assert reply["id"] == 8 and not reply["ok"] and reply["status"] == 422
        ws.send_json({"type": "warp", "id": 9})
        reply = _next_reply(ws)
        assert not reply["ok"] and "unknown command" in reply["error"]
        ws.send_text("{not json")
        reply = _next_reply(ws)
        assert not reply["ok"] and reply["status"] == 422


def _next_reply(ws):
    for _ in range(500):
        msg = ws.receive_json()
        if msg["type"] == "reply":
            return msg
    raise AssertionError("no reply")


def test_websocket_needs_token(client):
    from starlette.websockets import WebSocketDisconnect

    for url in ("/ws", "/ws?token=wrong"):
        with pytest.raises(WebSocketDisconnect) as exc, client.websocket_connect(url) as ws:
            ws.receive_json()
        assert exc.value.code == 1008


def test_websocket_reads_ahead_and_stamps_each_message_on_arrival(client, console,
                                                                  monkeypatch):
    """While one message is being answered the socket is still read: a heartbeat sent
    behind a slow answer counts from its arrival (the presence timeout too), the replies
    keep their order, and what was sent before closing is still carried out."""
    from app.api.commands import CommandExecutor

    seen: dict[str, tuple[float, float, float]] = {}  # id -> (received_s, start, end)
    original = CommandExecutor.handle_message

    def slow_first(self, raw, client_id, *, received_s=None):
        start = time.monotonic()
        if '"slow"' in raw:
            time.sleep(0.4)
        reply = original(self, raw, client_id, received_s=received_s)
        seen[str(reply["id"])] = (received_s, start, time.monotonic())
        return reply

    monkeypatch.setattr(CommandExecutor, "handle_message", slow_first)
    with client.websocket_connect(f"/ws?token={TOKEN}&client=tester&role=presence") as ws:
        ws.send_json({"type": "state", "id": "slow"})
        time.sleep(0.05)
        ws.send_json({"type": "heartbeat", "id": "hb", "fire": False})
        assert [ws.receive_json()["id"] for _ in range(2)] == ["slow", "hb"]
        hb_received, hb_start, _ = seen["hb"]
        slow_received, _, slow_end = seen["slow"]
        assert slow_received < hb_received < slow_end - 0.3  # read while "slow" ran
        assert hb_start >= slow_end  # but carried out after it, in order
        before_s = time.monotonic()
        age_ms = console.heartbeat_summary()["age_ms"]  # from its arrival, rounded to 0.1
        assert age_ms >= (before_s - hb_received) * 1e3 - 0.1, age_ms
        assert not console.loop.interlock.presence(hb_received + 0.31)
        ws.send_json({"type": "stop", "id": "last"})
    _wait(client, lambda s: s["servo"] == "stopped" or "stop" in
          [f["code"] for f in s["faults"]])
    assert "last" in seen
