"""Moving tissue through the API (issue 13): the console on a breathing simulated bench,
tissue tracking on by default; the ground truth in ``GET /api/state`` (TestClient, real
background loop)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.runtime import Console, ConsoleOptions
from servo.assemble import sim_bench

from ._spots import ring_mask
from ._waits import api_state, wait_api_state

TOKEN = "test-token-123"
H = {"Authorization": f"Bearer {TOKEN}", "X-Client-Id": "tester"}


@pytest.fixture(scope="module")
def console():
    con = Console(ConsoleOptions(mode="stereo"), bench=sim_bench(tissue_motion="all"))
    con.start()
    yield con
    con.stop()


@pytest.fixture(scope="module")
def client(console):
    with TestClient(create_app(console, token=TOKEN, allowed_hosts=["testserver"])) as c:
        yield c


def _state(client):
    return api_state(client, H)


def _wait(client, pred, timeout_s=20.0):
    return wait_api_state(client, pred, headers=H, timeout_s=timeout_s)


def test_state_says_tracking_is_on_and_gives_the_truth(client):
    s = _state(client)
    assert s["tissue_tracking"] is True and s["fire_conditions"]["anchored"] is True
    assert s["truth"]["target_mm"] is None and len(s["truth"]["spot_mm"]) == 3


def test_a_clicked_target_stays_on_the_tissue_through_the_api(client):
    r = client.post("/api/target", json={"camera": "left", "u": 300.0, "v": 260.0}, headers=H)
    assert r.status_code == 200, r.text
    _wait(client, lambda s: s["servo"] == "converged")
    err, lefts = [], []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 4.0:
        s = _state(client)
        tr = s["truth"]
        err.append(float(np.linalg.norm(np.subtract(tr["target_mm"], tr["spot_mm"]))))
        lefts.append((s["targets"]["left"]["u"], s["targets"]["left"]["v"]))
        time.sleep(0.03)
    assert max(err) < 0.15, max(err)
    assert s["anchors"] and s["anchors"][0]["ok"] and s["anchors"][0]["label"] == "target"
    # The desired spot moved with the tissue (bench time runs with the loop's steps).
    assert np.ptp(np.array(lefts), axis=0).max() > 2.0


def test_a_zone_moves_with_the_tissue_through_the_api(client):
    poly = [[350, 230], [400, 230], [400, 280], [350, 280]]
    r = client.post("/api/zones", json={"camera": "left", "points": poly}, headers=H)
    assert r.status_code == 200, r.text
    seen = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 3.0:
        seen.append(np.array(_state(client)["zones"][0]["points"]))
        time.sleep(0.05)
    assert max(float(np.abs(p - seen[0]).max()) for p in seen) > 2.0
    assert client.delete("/api/zones", headers=H).status_code == 200


def test_a_lost_anchor_is_shown_until_it_is_found_or_placed_again(client, console):
    r = client.post("/api/target", json={"camera": "left", "u": 310.0, "v": 250.0}, headers=H)
    assert r.status_code == 200, r.text
    s = _wait(client, lambda s: s["servo"] == "converged")
    sim = console.opened.sim
    for c in ("left", "right"):  # an instrument over the tissue around it
        sim.covers[c] = ring_mask(s["spots"][c]["u"], s["spots"][c]["v"], 25, 120)
    try:
        s = _wait(client, lambda s: not s["fire_conditions"]["anchored"])
        assert not s["anchors"][0]["ok"] and "tissue tracking lost" in s["anchors"][0]["reason"]
        assert any("tissue tracking lost" in w and "place it again" in w
                   for w in s["warnings"]), s["warnings"]
        time.sleep(5.5)  # longer than a passing warning lasts: still shown
        s = _state(client)
        assert any("tissue tracking lost" in w for w in s["warnings"]), s["warnings"]
    finally:
        sim.covers.clear()
    s = _wait(client, lambda s: s["fire_conditions"]["anchored"])
    assert not any("tissue tracking lost" in w for w in s["warnings"])


def test_a_followed_path_is_shown_where_the_tissue_carried_it(client, console):
    assert console.live_status()["moving_path"] is None  # no path: the page draws none
    pts = [[260.0 + 4 * k, 250.0 + 10 * np.sin(k / 6)] for k in range(40)]
    r = client.post("/api/path", json={"camera": "left", "points": pts, "speed_px_s": 40.0},
                    headers=H)
    assert r.status_code == 200, r.text
    first = console.live_status()["moving_path"]
    assert set(first) == {"left", "right"} and len(first["left"]) >= 2
    time.sleep(0.6)
    later = console.live_status()["moving_path"]
    assert later is not None
    moved = np.abs(np.array(later["left"]) - np.array(first["left"])).max()
    assert moved > 0.5, moved
    client.post("/api/clear", headers=H)


def test_the_dose_stays_on_the_breathing_tissue_through_the_api(client, console):
    """Emission on a clicked target of the breathing fold: the dose map is fixed to the
    tissue (``fixed_to_tissue``), and its peak is the held spot's P t / area (on the fixed
    plane it would be smeared over the motion)."""
    r = client.post("/api/target", json={"camera": "left", "u": 300.0, "v": 260.0}, headers=H)
    assert r.status_code == 200, r.text
    _wait(client, lambda s: s["servo"] == "converged")
    assert client.delete("/api/dose", headers=H).status_code == 200
    client.post("/api/heartbeat", json={"fire": False}, headers=H)
    assert client.post("/api/laser/arm", headers=H).status_code == 200
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:
            client.post("/api/heartbeat", json={"fire": True}, headers=H)
            time.sleep(0.05)
    finally:
        client.post("/api/heartbeat", json={"fire": False}, headers=H)
        client.post("/api/laser/disarm", headers=H)
    d = _state(client)["dose"]
    assert d["fixed_to_tissue"] == {"ok": True, "reason": ""}, d
    assert d["emitting_s"] > 0.2, d
    area_cm2 = np.pi * (d["spot_diameter_mm"] / 2) ** 2 / 100.0
    assert d["peak_j_cm2"] == pytest.approx(d["power_w"] * d["emitting_s"] / area_cm2,
                                            rel=0.05), d
    png = client.get("/api/dose/overlay/left.png", headers=H)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    # The map's tissue covered: the banner says the dose is not mapped, as long as it lasts.
    sim = console.opened.sim
    spots = _state(client)["spots"]
    try:
        for c in ("left", "right"):
            sim.covers[c] = ring_mask(spots[c]["u"], spots[c]["v"], 25, 200)
        s = _wait(client, lambda s: any("dose map: tissue tracking lost" in w
                                        for w in s["warnings"]))
        assert s["dose"]["fixed_to_tissue"]["ok"] is False
    finally:
        sim.covers.clear()
    _wait(client, lambda s: s["dose"]["fixed_to_tissue"]["ok"])
    client.post("/api/clear", headers=H)
