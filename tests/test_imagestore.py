"""Camera images in the session (servo.imagestore): rows line up, bounded queue, full disk,
kill -9 and recovery, disk limit, schema migration."""

from __future__ import annotations

import errno
import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from servo import imagestore, recording
from servo.imagestore import ImageRecorder, StreamWriter

ROOT = Path(__file__).resolve().parent.parent


class FakeSource:
    """Frames whose grey level encodes the loop iteration (a new array each step)."""

    def __init__(self, shape=(48, 64, 3), noise=False) -> None:
        self.it = 0
        self.shape = shape
        self.noise = noise
        self.rng = np.random.default_rng(0)

    def step(self) -> None:
        self.it += 1

    def __call__(self):
        it = self.it
        level = 20 + (it % 200)
        if self.noise:
            img = self.rng.integers(0, 255, self.shape, dtype=np.uint8)
        else:
            img = np.full(self.shape, level, np.uint8)
        return {"left": img, "right": img.copy()}, SimpleNamespace(t_s=it * 0.002, iteration=it)


def _db(tmp_path: Path) -> tuple[Path, int]:
    db = tmp_path / "s.sqlite"
    rec = recording.SessionRecorder(db)
    sid = rec.start_session(config={"mode": "stereo"}, calibration=None)
    rec.close()
    return db, sid


def _run(source, seconds: float, period: float = 0.002) -> None:
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        source.step()
        time.sleep(period)


def test_frames_line_up_with_iterations_and_decode(tmp_path):
    db, sid = _db(tmp_path)
    src = FakeSource()
    rec = ImageRecorder(db, sid, src, fps=40.0, segment_s=0.3).start()
    _run(src, 1.5)
    rec.stop()
    assert rec.error is None and rec.written > 20
    segs = imagestore.segments(db, sid)
    assert {s["camera"] for s in segs} == {"left", "right"}
    assert sum(s["camera"] == "left" for s in segs) >= 3  # segmented
    assert all(s["state"] == "closed" for s in segs)
    n = 0
    for c in ("left", "right"):
        rows = list(imagestore.iter_images(db, sid, c))
        assert [r["frame_index"] for r, _ in rows] == list(range(len(rows)))
        for row, img in rows:
            # the stored image is the frame of the loop iteration its row names
            assert abs(float(img.mean()) - (20 + row["iteration"] % 200)) < 1.5
            assert row["t_s"] == pytest.approx(row["iteration"] * 0.002)
        n += len(rows)
    assert n == rec.written
    assert (db.parent / "s-images" / str(sid)).is_dir()


def test_queue_full_drops_frames_and_never_blocks(tmp_path):
    db, sid = _db(tmp_path)

    class Slow(StreamWriter):
        def write(self, image):
            time.sleep(0.2)
            return super().write(image)

    src = FakeSource()
    rec = ImageRecorder(db, sid, src, fps=100.0, max_queue=2, writer_factory=Slow).start()
    t0 = time.monotonic()
    _run(src, 1.0)
    assert time.monotonic() - t0 < 1.5
    rec.stop()
    assert rec.dropped > 0
    assert rec.status()["dropped"] == rec.dropped


def test_full_disk_stops_images_keeps_what_was_written(tmp_path):
    db, sid = _db(tmp_path)

    class Full(StreamWriter):
        n = 0

        def write(self, image):
            Full.n += 1
            if Full.n > 10:
                raise OSError(errno.ENOSPC, "No space left on device", str(self.path))
            return super().write(image)

    messages = []
    src = FakeSource()
    rec = ImageRecorder(db, sid, src, fps=40.0, writer_factory=Full,
                        on_failure=messages.append).start()
    _run(src, 1.0)
    assert rec.error is not None and "disk full" in rec.error
    assert "No space left on device" in rec.error
    assert messages == [rec.error]  # once
    rec.stop()
    rows = imagestore.frame_rows(db, sid)
    assert len(rows) == 10
    assert all(s["state"] == "failed" for s in imagestore.segments(db, sid))
    for c in ("left", "right"):
        for row, img in imagestore.iter_images(db, sid, c):
            assert abs(float(img.mean()) - (20 + row["iteration"] % 200)) < 1.5


CHILD_FSIZE = textwrap.dedent("""
    import json, resource, signal, sys, time
    from pathlib import Path
    sys.path.insert(0, {root!r})
    from tests.test_imagestore import FakeSource, _run
    from servo.imagestore import ImageRecorder
    db, sid = Path(sys.argv[1]), int(sys.argv[2])
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a kill
    resource.setrlimit(resource.RLIMIT_FSIZE, (400_000, 400_000))
    src = FakeSource(shape=(240, 320, 3), noise=True)
    rec = ImageRecorder(db, sid, src, fps=30.0, segment_s=100.0).start()
    _run(src, 2.5)
    rec.stop()
    print(json.dumps({{"error": rec.error, "written": rec.written}}))
""")


def test_file_size_limit_in_a_subprocess(tmp_path):
    """A real EFBIG from the kernel (RLIMIT_FSIZE): a clear message, no crash, every frame
    indexed before the limit decodes."""
    db, sid = _db(tmp_path)
    out = subprocess.run([sys.executable, "-c", CHILD_FSIZE.format(root=str(ROOT)),
                          str(db), str(sid)], capture_output=True, text=True, timeout=120,
                         cwd=ROOT)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["error"] is not None and "disk full" in res["error"], res
    assert "File too large" in res["error"]
    rows = imagestore.frame_rows(db, sid)
    assert rows
    for c in ("left", "right"):
        for _, img in imagestore.iter_images(db, sid, c):
            assert img.shape == (240, 320, 3)
    for s in imagestore.segments(db, sid):
        assert (db.parent / s["path"]).stat().st_size <= 400_000


CHILD_CONSOLE = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    from app.runtime import Console, ConsoleOptions
    c = Console(ConsoleOptions(db_path=sys.argv[1], image_fps=20.0, image_segment_s=0.5))
    c.start()
    print("started", flush=True)
    time.sleep(600)
""")


def _frames_committed(db: Path) -> int:
    try:
        conn = sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True, timeout=5)
        try:
            return conn.execute("SELECT COUNT(*) FROM frames").fetchone()[0]
        finally:
            conn.close()
    except sqlite3.Error:
        return 0


def test_kill9_while_recording_images_then_next_start_recovers(tmp_path):
    from app.runtime import Console, ConsoleOptions

    db = tmp_path / "k.sqlite"
    proc = subprocess.Popen([sys.executable, "-c", CHILD_CONSOLE.format(root=str(ROOT)),
                             str(db)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == b"started"
        t0 = time.monotonic()
        while _frames_committed(db) < 30 and time.monotonic() - t0 < 60:
            time.sleep(0.2)
        assert _frames_committed(db) >= 30
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    # Readable as left by the crash: every indexed frame decodes.
    (s,) = recording.list_sessions(db)
    assert s["ended_utc"] is None and s["n_telemetry"] > 0
    segs = imagestore.segments(db, s["id"])
    assert any(x["state"] == "open" for x in segs)  # the crash left segments open
    n = 0
    for c in ("left", "right"):
        for _, img in imagestore.iter_images(db, s["id"], c):
            assert img.shape == (480, 640, 3)
            n += 1
    assert n >= 30
    # The next start recovers them and records a new session with images.
    con = Console(ConsoleOptions(db_path=str(db), image_fps=20.0)).start()
    try:
        time.sleep(1.5)
        assert con.state()["recording"]["problem"] is None
    finally:
        con.stop()
    segs = imagestore.segments(db, s["id"])
    assert segs and all(x["state"] in ("closed", "recovered") for x in segs)
    assert len(list(imagestore.iter_images(db, s["id"], "left"))) > 0
    new = recording.list_sessions(db)[0]
    assert new["id"] == s["id"] + 1 and new["ended_utc"] is not None
    assert imagestore.frame_rows(db, new["id"])


def test_console_full_disk_keeps_servoing_refuses_arming(tmp_path, monkeypatch):
    from app.runtime import CommandError, Console, ConsoleOptions

    class Full(StreamWriter):
        def write(self, image):
            raise OSError(errno.ENOSPC, "No space left on device", str(self.path))

    monkeypatch.setattr(imagestore, "StreamWriter", Full)
    con = Console(ConsoleOptions(db_path=str(tmp_path / "f.sqlite"))).start()
    try:
        t0 = time.monotonic()
        while con.images.error is None and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        st = con.state()
        assert "disk full" in st["recording"]["problem"]
        assert any("disk full" in w and "laser cannot be armed" in w for w in st["warnings"])
        with pytest.raises(CommandError) as exc:
            con.arm()
        assert exc.value.status == 409 and "disk full" in exc.value.message
        it = con.last_telemetry().iteration
        time.sleep(0.3)
        assert con.last_telemetry().iteration > it  # the loop goes on
        assert con.running
    finally:
        con.stop()
    db = tmp_path / "f.sqlite"
    evts = recording.events(db, 1)
    assert any(e["code"] == "images_failed" for e in evts)
    assert recording.list_sessions(db)[0]["n_telemetry"] > 0  # telemetry still recorded


def test_prune_oldest_first_never_the_running_one(tmp_path):
    db, _ = _db(tmp_path)
    root = imagestore.sessions_root(db)
    for sid in (1, 2, 3, 4):
        d = root / str(sid)
        d.mkdir(parents=True)
        (d / "left-0000.mjpeg").write_bytes(b"\0" * 1_000_000)
    assert imagestore.prune(db, max_bytes=2_500_000, keep={1}) == [2, 3]
    assert sorted(p.name for p in root.iterdir()) == ["1", "4"]
    old = time.time() - 10 * 86400
    os.utime(root / "4", (old, old))
    os.utime(root / "1", (old, old))
    assert imagestore.prune(db, max_age_s=86400, keep={1}) == [4]
    assert (root / "1").is_dir()


def test_stale_folder_of_a_replaced_database_is_moved_aside(tmp_path):
    db, sid = _db(tmp_path)
    stale = imagestore.session_dir(db, sid)
    stale.mkdir(parents=True)
    (stale / "left-0000.mjpeg").write_bytes(b"old")
    src = FakeSource()
    rec = ImageRecorder(db, sid, src, fps=40.0).start()
    _run(src, 0.5)
    rec.stop()
    assert rec.error is None and imagestore.frame_rows(db, sid)
    (orphan,) = [p for p in stale.parent.iterdir() if p.name.startswith("orphan-")]
    assert (orphan / "left-0000.mjpeg").read_bytes() == b"old"
    assert imagestore.prune(db, max_bytes=0, keep={sid}) == []  # orphans go first
    assert not orphan.exists() and stale.is_dir()


def test_schema_1_files_are_read_and_migrated(tmp_path):
    db, sid = _db(tmp_path)
    conn = sqlite3.connect(db)
    conn.executescript("DROP TABLE frames; DROP TABLE image_segments; PRAGMA user_version=1;")
    conn.close()
    assert recording.list_sessions(db)[0]["id"] == sid  # version 1 is readable
    assert imagestore.segments(db, sid) == [] and imagestore.frame_rows(db, sid) == []
    recording.SessionRecorder(db).close()  # a recorder migrates it
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == recording.SCHEMA_VERSION == 2
    names = {r[0] for r in conn.execute("SELECT name FROM sqlite_master")}
    conn.close()
    assert {"frames", "image_segments", "telemetry", "audit"} <= names
    assert recording.list_sessions(db)[0]["id"] == sid
