"""Session export (servo.export): MCAP round trip, CSV, HDF5, the HTTP download, errors."""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from fastapi.testclient import TestClient
from mcap_ros2.reader import read_ros2_messages

from app.api import create_app
from app.runtime import Console, ConsoleOptions
from servo import export, imagestore, recording
from servo.imagestore import StreamWriter

TOKEN = "export-token-123"
H = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A short simulated session with images; the frames given to the writer are kept."""
    originals: dict[tuple[str, int], np.ndarray] = {}

    class Keeping(StreamWriter):
        def write(self, image):
            offset, n = super().write(image)
            originals[(self.path.name, offset)] = image.copy()
            return offset, n

    mp = pytest.MonkeyPatch()
    mp.setattr(imagestore, "StreamWriter", Keeping)
    db = tmp_path_factory.mktemp("export") / "e.sqlite"
    con = Console(ConsoleOptions(db_path=str(db), image_fps=10.0, image_segment_s=1.0))
    con.start()
    try:
        try:
            con.set_target("left", 330.0, 250.0)
        except Exception:
            pass
        # a few seconds, longer on a loaded machine: enough rows and frames to compare
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30 and not (
                time.monotonic() - t0 > 3 and con.last_telemetry().iteration > 100
                and con.images.written >= 40):
            time.sleep(0.1)
    finally:
        con.stop()
        mp.undo()
    sid = recording.list_sessions(db)[0]["id"]
    return db, sid, con, originals


def _ns(db, sid):
    info = recording.session_info(db, sid)
    tel = recording.telemetry_arrays(db, sid)
    return export._epoch_ns(info["started_utc"]), float(tel["t_s"][0]), tel


def test_mcap_round_trip(session, tmp_path):
    db, sid, _, originals = session
    out = tmp_path / "s.mcap"
    assert export.main([str(sid), "--db", str(db), "--format", "mcap", "--out", str(out)]) == 0
    base, t0, tel = _ns(db, sid)
    msgs: dict[str, list] = {}
    for m in read_ros2_messages(str(out)):
        msgs.setdefault(m.channel.topic, []).append(m)
    n = len(tel["t_s"])
    assert n > 50
    # every telemetry period, measured and commanded, in rad, on the session's time base
    for topic, cols in (("/mirror/measured_js", ("mirror_tip_rad", "mirror_tilt_rad")),
                        ("/mirror/servo_jp", ("command_tip_rad", "command_tilt_rad"))):
        ms = msgs[topic]
        assert len(ms) == n
        assert [m.schema.name for m in ms[:1]] == ["sensor_msgs/msg/JointState"]
        want = base + np.round((tel["t_s"] - t0) * 1e9).astype(np.int64)
        assert [m.log_time_ns for m in ms] == want.tolist()
        assert list(ms[0].ros_msg.name) == ["tip", "tilt"]
        pos = np.array([m.ros_msg.position for m in ms])
        assert np.array_equal(pos, np.column_stack([tel[cols[0]], tel[cols[1]]]))
    # spots per camera in pixels (x = u, y = v, z = 0, frame_id = camera)
    spots = msgs["/stereo/left/spot"]
    seen = np.isfinite(tel["left_u"])
    assert len(spots) == int(seen.sum())
    assert spots[0].ros_msg.header.frame_id == "left"
    assert spots[0].ros_msg.point.x == tel["left_u"][seen][0]
    assert spots[0].ros_msg.point.z == 0.0
    assert msgs["/laser/state"][0].ros_msg.data == tel["laser"][0]
    # images: one message per stored frame, stamps of the SQLite rows, decoding to the frames
    for cam in ("left", "right"):
        rows = imagestore.frame_rows(db, sid, cam)
        ims = msgs[export.image_topic(cam)]
        assert len(rows) >= 15 and len(ims) == len(rows)
        assert ims[0].schema.name == "sensor_msgs/msg/CompressedImage"
        for row, m in zip(rows, ims, strict=True):
            stamp = m.ros_msg.header.stamp
            assert stamp.sec * 1_000_000_000 + stamp.nanosec == m.log_time_ns
            assert m.log_time_ns == base + round((row["t_s"] - t0) * 1e9)
            assert m.ros_msg.format == "jpeg" and m.ros_msg.header.frame_id == cam
            img = cv2.imdecode(np.frombuffer(bytes(m.ros_msg.data), np.uint8),
                               cv2.IMREAD_UNCHANGED)
            orig = originals[(Path(row["path"]).name, row["offset"])]
            err = np.abs(img.astype(int) - orig.astype(int))
            assert err.mean() < 3.0 and np.percentile(err, 99) < 20  # JPEG quality 90
    # the image's loop iteration has a telemetry row at the same time
    it = {int(i): t for i, t in zip(tel["iteration"], tel["t_s"], strict=True)}
    for row in imagestore.frame_rows(db, sid):
        assert it[row["iteration"]] == row["t_s"]


def test_csv_and_hdf5(session, tmp_path):
    db, sid, _, _ = session
    tel = recording.telemetry_arrays(db, sid)
    csv = tmp_path / "s.csv"
    assert export.main([str(sid), "--db", str(db), "--format", "csv", "--out", str(csv)]) == 0
    lines = csv.read_text().splitlines()
    assert lines[0].split(",") == list(recording.TELEMETRY_COLUMNS)
    assert len(lines) == len(tel["t_s"]) + 1
    h5 = tmp_path / "s.h5"
    assert export.main(["latest", "--db", str(db), "--format", "hdf5", "--out", str(h5)]) == 0
    with h5py.File(h5) as f:
        assert np.array_equal(f["telemetry/t_s"][:], tel["t_s"])
        assert f["telemetry/laser"][0].decode() == tel["laser"][0]
        for cam in ("left", "right"):
            rows = imagestore.frame_rows(db, sid, cam)
            assert f[f"images/{cam}/images"].shape == (len(rows), 480, 640, 3)
            assert f[f"images/{cam}/t_s"][:].tolist() == [r["t_s"] for r in rows]
            first = next(imagestore.iter_images(db, sid, cam))[1]
            assert np.array_equal(f[f"images/{cam}/images"][0], first)


def test_export_errors_exit_2_and_leave_no_file(session, tmp_path, capsys):
    db, sid, _, _ = session
    out = tmp_path / "x.mcap"
    assert export.main(["999", "--db", str(db), "--format", "mcap", "--out", str(out)]) == 2
    assert "no session 999" in capsys.readouterr().err
    assert export.main(["1", "--db", str(tmp_path / "none.sqlite"), "--format", "mcap",
                        "--out", str(out)]) == 2
    assert "no sessions database" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        export.main([str(sid), "--db", str(db), "--format", "bag", "--out", str(out)])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
    bad = tmp_path / "missing-dir" / "x.mcap"
    assert export.main([str(sid), "--db", str(db), "--format", "mcap", "--out", str(bad)]) == 2
    assert "cannot write" in capsys.readouterr().err
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not os.access(ro, os.W_OK):  # not root
            assert export.main([str(sid), "--db", str(db), "--format", "csv", "--out",
                                str(ro / "x.csv")]) == 2
    finally:
        ro.chmod(0o700)
    assert list(tmp_path.iterdir()) == [ro]  # nothing written


def test_a_failing_export_leaves_no_partial_file(session, tmp_path, monkeypatch):
    db, sid, _, _ = session

    def broken(db, sid, f):
        f.write(b"half a file")
        raise OSError(28, "No space left on device")

    monkeypatch.setitem(export._WRITERS, "mcap", broken)
    out = tmp_path / "x.mcap"
    assert export.main([str(sid), "--db", str(db), "--format", "mcap", "--out", str(out)]) == 2
    assert list(tmp_path.iterdir()) == []


def test_http_export_mcap(session):
    db, sid, con, _ = session
    with TestClient(create_app(con, token=TOKEN, allowed_hosts=["testserver"])) as c:
        assert c.get(f"/api/sessions/{sid}/export.mcap").status_code == 401
        assert c.get("/api/sessions/999/export.mcap", headers=H).status_code == 404
        r = c.get(f"/api/sessions/{sid}/export.mcap", headers=H)
        assert r.status_code == 200
        assert "attachment" in r.headers["content-disposition"]
        topics = {m.channel.topic for m in read_ros2_messages(io.BytesIO(
            r.content))}
        assert {"/mirror/measured_js", "/stereo/left/image_raw/compressed"} <= topics
        listed = c.get("/api/sessions", headers=H).json()["sessions"][0]
        assert {"emission_s", "n_faults", "duration_s"} <= set(listed)


def test_http_replay_data_and_frames(session):
    db, sid, con, _ = session
    with TestClient(create_app(con, token=TOKEN, allowed_hosts=["testserver"])) as c:
        # A rate under 0.1/s is refused (a tiny one overflowed the thinning step: fuzzer).
        assert c.get(f"/api/sessions/{sid}/replay.json?hz=1e-300", headers=H).status_code == 422
        r = c.get(f"/api/sessions/{sid}/replay.json?hz=50", headers=H)
        assert r.status_code == 200
        d = r.json()
        t = d["telemetry"]["t_s"]
        assert len(t) >= 5 and t == sorted(t)
        assert {"left", "right"} <= set(d["frames"])
        rows = imagestore.frame_rows(db, sid, "left")
        assert d["frames"]["left"][0] == [0, rows[0]["t_s"], rows[0]["iteration"]]
        r = c.get(f"/api/sessions/{sid}/frames/left/1", headers=H)
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        assert r.content == imagestore.read_encoded(db, rows[1])
        assert c.get(f"/api/sessions/{sid}/frames/left/99999", headers=H).status_code == 404
        assert c.get(f"/api/sessions/{sid}/frames/top/0", headers=H).status_code == 404
        assert c.get("/api/sessions/999/replay.json", headers=H).status_code == 404
        assert c.get(f"/api/sessions/{sid}/frames/left/0").status_code == 401
