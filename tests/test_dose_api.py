"""The dose through the console's API: settings and their errors, emission counted, the
fluence limit enforced, the heat-map overlay."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.runtime import Console, ConsoleOptions
from servo.report import write_report

from ._waits import wait_for

TOKEN = "dose-test-token"
H = {"Authorization": f"Bearer {TOKEN}", "X-Client-Id": "surgeon"}


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    db = tmp_path_factory.mktemp("dose") / "sessions.sqlite"
    con = Console(ConsoleOptions(mode="stereo", images=False, db_path=str(db)))
    con.start()
    yield con
    con.stop()


@pytest.fixture(scope="module")
def client(console):
    with TestClient(create_app(console, token=TOKEN, allowed_hosts=["testserver"])) as c:
        yield c


def test_settings_and_their_errors(client):
    s = client.get("/api/state", headers=H).json()["dose"]
    assert s["available"] is True and s["power_w"] == 2.0 and s["spot_diameter_mm"] == 0.5
    r = client.patch("/api/dose", json={"power_w": 3.0, "spot_diameter_mm": 0.4,
                                        "max_fluence_j_cm2": 500.0}, headers=H)
    assert r.status_code == 200, r.text
    assert (r.json()["power_w"], r.json()["spot_diameter_mm"],
            r.json()["max_fluence_j_cm2"]) == (3.0, 0.4, 500.0)
    for body, field in (({"power_w": -1}, "power_w"), ({"spot_diameter_mm": 0}, "spot_diameter_mm"),
                        ({"profile": "square"}, "profile"),
                        ({"max_fluence_j_cm2": 0}, "max_fluence_j_cm2"),
                        ({"power_w": None}, "power_w"), ({"watts": 2}, "watts")):
        r = client.patch("/api/dose", json=body, headers=H)
        assert r.status_code == 422 and field in r.text, (body, r.text)
    after = client.get("/api/dose?stride=50", headers=H).json()
    assert (after["power_w"], after["max_fluence_j_cm2"]) == (3.0, 500.0)  # nothing changed
    r = client.patch("/api/dose", json={"max_fluence_j_cm2": None, "power_w": 2.0,
                                        "spot_diameter_mm": 0.5}, headers=H)
    assert r.status_code == 200 and r.json()["max_fluence_j_cm2"] is None
    grid = after["grid"]
    assert grid["shape"] == [8, 8] and grid["cell_mm"] == pytest.approx(2.5)
    assert client.get("/api/dose?stride=0", headers=H).status_code == 422
    assert client.get("/api/dose/overlay/middle.png", headers=H).status_code == 422


def _fire(client, console, seconds):
    """Heartbeats with fire=true every 50 ms for ``seconds`` once emitting."""
    t_end = None
    while True:
        r = client.post("/api/heartbeat", json={"fire": True}, headers=H)
        assert r.status_code == 200, r.text
        if t_end is None and console.loop.laser == "emitting":
            t_end = time.monotonic() + seconds
        if t_end is not None and time.monotonic() > t_end:
            break
        time.sleep(0.05)
    client.post("/api/heartbeat", json={"fire": False}, headers=H)


def test_emission_is_counted_limited_and_drawn(client, console):
    assert client.delete("/api/dose", headers=H).json()["energy_j"] == 0.0
    r = client.post("/api/target", json={"camera": "left", "u": 300, "v": 250}, headers=H)
    assert r.status_code == 200, r.text
    wait_for(lambda: console.loop.state == "converged", 10.0, "converged")
    client.post("/api/heartbeat", json={"fire": False}, headers=H)
    assert client.post("/api/laser/arm", headers=H).status_code == 200
    _fire(client, console, 0.3)
    # STANDBY while reading (the reads outlast the 300 ms presence timeout anyway).
    assert client.post("/api/laser/disarm", headers=H).json()["laser"] == "standby"
    d = client.get("/api/dose?stride=1", headers=H).json()
    assert d["emitting_s"] > 0.25
    assert d["energy_j"] == pytest.approx(2.0 * d["emitting_s"], rel=1e-3)
    area_cm2 = np.pi * 0.25**2 / 100
    # Held on the target: the cell under the spot got P t / area (to the mirror's jitter).
    assert d["at_spot_j_cm2"] == pytest.approx(2.0 * d["emitting_s"] / area_cm2, rel=0.05)
    F = np.array(d["grid"]["fluence_j_cm2"])
    assert F.sum() * (d["grid"]["cell_mm"] ** 2 / 100) == pytest.approx(d["energy_j"], rel=0.05)

    # The heat map lies over the spot in both images.
    for cam in ("left", "right"):
        r = client.get(f"/api/dose/overlay/{cam}.png", headers=H)
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.shape == (480, 640, 4)
        ys, xs = np.nonzero(img[..., 3])
        spot = console.state()["spots"][cam]
        assert abs(xs.mean() - spot["u"]) < 1.5 and abs(ys.mean() - spot["v"]) < 1.5

    # A limit just above what is there: emission stops at it, with the reason.
    limit = d["peak_j_cm2"] * 1.5
    client.patch("/api/dose", json={"max_fluence_j_cm2": limit}, headers=H)
    client.post("/api/heartbeat", json={"fire": False}, headers=H)
    assert client.post("/api/laser/arm", headers=H).status_code == 200
    t0 = time.monotonic()
    c0 = console.last_telemetry().t_s
    while time.monotonic() - t0 < 2.0:
        client.post("/api/heartbeat", json={"fire": True}, headers=H)
        time.sleep(0.05)
    st = client.get("/api/state", headers=H).json()
    client.post("/api/heartbeat", json={"fire": False}, headers=H)
    client.post("/api/laser/disarm", headers=H)
    assert st["laser"] == "ready", st["laser"]
    assert st["fire_conditions"]["under_fluence_limit"] is False, (st["fire_conditions"],
                                                                   st["dose"])
    assert st["dose"]["limit_reached"] is True and "fluence limit" in st["dose"]["problem"]
    # Held to the limit unless a step came later than the check looked ahead (4 periods):
    # then by at most that step's emission.
    clocks = np.array([t.clock_s for t in console.history(c0)])
    late_s = max(0.0, float(np.max(np.diff(clocks))) - 0.008) if len(clocks) > 1 else 0.0
    assert st["dose"]["peak_j_cm2"] <= limit + 2.0 * late_s / area_cm2 + 1e-6
    assert st["dose"]["peak_j_cm2"] > 0.97 * limit
    client.patch("/api/dose", json={"max_fluence_j_cm2": None}, headers=H)

    # The session report has the dose after the last stroke.
    console.recorder.flush(timeout_s=5.0)
    console.wait_dose_map()
    rep = write_report(console.options.db_path, console.recorder.session_id,
                       Path(console.options.db_path).parent / "report")
    assert rep["dose"]["strokes"] >= 2
    assert rep["dose"]["energy_j"] == pytest.approx(st["dose"]["energy_j"], rel=0.02)
    assert rep["dose"]["peak_j_cm2"] == pytest.approx(st["dose"]["peak_j_cm2"], rel=0.02)
    assert any(f.endswith("dose.png") for f in rep["files"])
    dose_png = cv2.imread(next(f for f in rep["files"] if f.endswith("dose.png")))
    assert dose_png is not None and dose_png.shape[0] > 100
