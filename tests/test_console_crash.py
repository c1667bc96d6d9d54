"""The real console process, recording to SQLite, killed with SIGKILL mid-session: the file
holds the session's configuration, calibration, audit log and telemetry up to the last
second before the kill; ``python -m servo.report`` turns it into figures."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import cv2

from servo import recording

from ._json import loads_strict
from ._net import free_port

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "crash-test-token"


def _call(port: int, method: str, path: str, body: object | None = None) -> dict:
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}{path}", method=method,
        data=None if body is None else json.dumps(body).encode(),
        headers={"Authorization": f"Bearer {TOKEN}", "X-Client-Id": "crash-test",
                 "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def test_kill_9_loses_at_most_the_last_second(tmp_path):
    db = tmp_path / "sessions.sqlite"
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "--no-viser", "--port", str(port), "--token", TOKEN,
         "--db", str(db)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None, proc.stdout.read().decode()
            try:
                _call(port, "GET", "/api/state")
                break
            except OSError:
                assert time.monotonic() < deadline, "console did not start"
                time.sleep(0.25)
        _call(port, "POST", "/api/target", {"camera": "left", "u": 300, "v": 240})
        _call(port, "POST", "/api/zones", {"camera": "left",
                                           "points": [[500, 60], [560, 60], [530, 110]]})
        time.sleep(2.0)
        _call(port, "POST", "/api/path", {"camera": "left", "points": [[300, 240], [380, 240]],
                                          "speed_px_s": 80})
        time.sleep(1.0)
        t_seen = _call(port, "GET", "/api/state")["t"]  # loop time just before the kill
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

    sessions = recording.list_sessions(db)
    assert len(sessions) == 1 and sessions[0]["ended_utc"] is None  # it never closed
    sid = sessions[0]["id"]
    info = recording.session_info(db, sid)
    assert info["config"]["loop"]["mode"] == "stereo" and info["calibration"]["cameras"]
    cols = recording.telemetry_arrays(db, sid)
    t = cols["t_s"]
    lost_s = t_seen - t.max()
    print(f"kill -9: last recorded t {t.max():.3f} s, seen {t_seen:.3f} s, lost {lost_s:.3f} s,"
          f" rows {len(t)}")
    assert lost_s < 1.0
    # At the loop rate, with nothing missing in between.
    assert len(t) >= 0.9 * (t.max() - t.min()) / 0.002
    audit = recording.audit_log(db, sid)
    assert {a["command"] for a in audit} >= {"target", "zone_add", "path"}
    assert all(a["client"] == "crash-test" for a in audit)
    with sqlite3.connect(db) as conn:  # append-only even for whoever opens the file
        try:
            conn.execute("DELETE FROM audit")
            raise AssertionError("audit rows could be deleted")
        except sqlite3.DatabaseError as exc:
            assert "append-only" in str(exc)

    out = tmp_path / "report"
    r = subprocess.run([sys.executable, "-m", "servo.report", str(sid), "--db", str(db),
                        "--out", str(out)], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    summary = loads_strict(r.stdout)
    assert summary["session_id"] == sid and summary["n_rows"] == len(t)
    for name in ("image_left.png", "image_right.png", "error.png", "laser.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 200, name
