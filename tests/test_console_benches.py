"""The console started on a bench file, as a user starts it (``python -m app --bench FILE``):
on ``benches/emulated-basler.toml`` the frames come through pylon's emulated cameras, are
detected, streamed to the page's panes, counted per camera and recorded."""

from __future__ import annotations

import json
import secrets
import sqlite3
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from ._net import free_port

ROOT = Path(__file__).resolve().parents[1]


def _get(url: str, token: str, timeout: float = 5.0):
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
    return urllib.request.urlopen(req, timeout=timeout)


@pytest.fixture
def emulated_console(tmp_path):
    pytest.importorskip("pypylon")
    port, token, db = free_port(), secrets.token_urlsafe(12), tmp_path / "s.sqlite"
    log = (tmp_path / "console.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "--bench", "benches/emulated-basler.toml",
         "--no-viser", "--port", str(port), f"--token={token}", "--db", str(db)],
        cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    t_end = time.monotonic() + 120
    while True:
        try:
            _get(f"{base}/api/state", token, 2.0).read()
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > t_end:
                proc.kill()
                raise AssertionError((tmp_path / "console.log").read_text()) from None
            time.sleep(0.3)
    yield base, token, db, proc
    proc.terminate()
    proc.wait(timeout=20)
    log.close()


def test_console_on_pylon_emulated_cameras(emulated_console):
    base, token, db, proc = emulated_console
    seen = {"left": 0, "right": 0}
    for _ in range(40):
        st = json.loads(_get(f"{base}/api/state", token).read())
        for c in seen:
            seen[c] += st["spots"][c] is not None
        time.sleep(0.05)
    assert min(seen.values()) >= 30, seen  # the spot in the emulated frames is detected
    info = json.loads(_get(f"{base}/api/info", token).read())
    assert info["cameras"]["left"] == {"width": 640, "height": 480}
    cams = st["cameras"]
    assert set(cams) == {"left", "right"} and cams["left"]["frames"] > 10
    assert cams["left"]["age_ms"] is not None
    # The page's pane stream: a JPEG of the emulated camera.
    with _get(f"{base}/api/stream/left", token) as r:
        head = r.read(4096)
    assert b"image/jpeg" in head and b"\xff\xd8" in head
    proc.terminate()
    assert proc.wait(timeout=20) == 0
    with sqlite3.connect(db) as con:
        meta = json.loads(con.execute("SELECT meta_json FROM sessions").fetchone()[0])
        n, n_spots = con.execute("SELECT count(*), count(left_u) FROM telemetry").fetchone()
    assert meta["bench"].startswith("pylon-emulated")
    assert n > 100 and n_spots > 0.5 * n, (n, n_spots)
