"""Session recording (servo.recording) and the report command (servo.report)."""

from __future__ import annotations

import csv
import io
import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from servo.loop import LoopConfig, ServoLoop, Telemetry
from servo.recording import (
    TELEMETRY_COLUMNS,
    SessionRecorder,
    audit_log,
    default_db_path,
    events,
    iter_telemetry_csv,
    list_sessions,
    session_info,
    telemetry_arrays,
    telemetry_row,
)
from servo.report import main as report_main
from servo.sim import SimulatedBench

from ._json import loads_strict

REPO = Path(__file__).resolve().parents[1]


def _loop_records(n: int = 500) -> list[Telemetry]:
    """A short geometry-only stereo run, with the laser and fault fields filled in."""
    bench = SimulatedBench(render=None, initial_rad=(0.03, -0.04))
    target = SimulatedBench(bench.rig, render=None, initial_rad=(-0.02, 0.03)).ideal_spots()
    loop = ServoLoop(bench, bench.rig.steering, calibration=bench.calibrate(),
                     config=LoopConfig(mode="stereo"))
    loop.set_target({"left": target["left"], "right": target["right"]})
    loop.start()
    recs = loop.run(n)
    recs[n // 2:] = [replace(r, laser="emitting") for r in recs[n // 2:]]
    recs[-10:] = [replace(r, laser="standby", faults=("watchdog", "spot_lost"))
                  for r in recs[-10:]]
    return recs


@pytest.fixture(scope="module")
def records() -> list[Telemetry]:
    return _loop_records()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, records):
    """A database with two sessions: an empty one, then the loop run (+ events, audit)."""
    db = tmp_path_factory.mktemp("rec") / "deep" / "sessions.sqlite"
    with SessionRecorder(db, flush_interval_s=0.05) as rec:
        rec.audit(client="boot", command="startup", args=None, ok=True, status=200,
                  result="no session yet")
        first = rec.start_session(config={"mode": "mono"}, calibration=None)
        rec.end_session()
        sid = rec.start_session(config={"mode": "stereo", "gain": 10.0, "F": np.eye(3)},
                                calibration={"cameras": {}}, meta={"operator": "test"})
        for i, r in enumerate(records):
            rec.telemetry(r)
            if i == len(records) // 2:
                rec.event("laser", "emitting", "footswitch pressed")
        rec.event("fault", "watchdog", "loop late", t_s=records[-10].t_s)
        rec.audit(client="127.0.0.1", command="target", args={"camera": "left", "u": 1.5},
                  ok=True, status=200, result="ok")
        rec.audit(client="127.0.0.1", command="target", args={"camera": "top"}, ok=False,
                  status=422, result="unknown camera")
        assert rec.flush()
        assert rec.dropped == 0
        assert rec.rows_written == len(records) + 5
    return db, first, sid


def test_default_db_path(monkeypatch, tmp_path):
    monkeypatch.setenv("LASER_CONSOLE_DB", str(tmp_path / "x.sqlite"))
    assert default_db_path() == tmp_path / "x.sqlite"
    monkeypatch.delenv("LASER_CONSOLE_DB")
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    assert default_db_path() == tmp_path / "laser-console" / "sessions.sqlite"
    monkeypatch.delenv("XDG_DATA_HOME")
    assert default_db_path() == (Path.home() / ".local/share/laser-console/sessions.sqlite")


def test_round_trip_arrays_and_csv(recorded, records):
    db, _, sid = recorded
    arrays = telemetry_arrays(db, sid)
    assert list(arrays) == list(TELEMETRY_COLUMNS)
    expected = [telemetry_row(r) for r in records]
    for j, name in enumerate(TELEMETRY_COLUMNS):
        col = [row[j] for row in expected]
        got = arrays[name]
        assert len(got) == len(records), name
        if got.dtype == object:
            assert list(got) == col, name
        else:
            want = np.array([np.nan if v is None else v for v in col], float)
            np.testing.assert_array_equal(got, want, err_msg=name)  # exact, NaN for NULL
    assert arrays["iteration"].dtype == np.int64
    assert np.isnan(arrays["error_px"]).sum() == sum(r.error_px is None for r in records)
    assert arrays["faults"][-1] == "watchdog,spot_lost" and arrays["faults"][0] == ""

    chunks = list(iter_telemetry_csv(db, sid, chunk_rows=128))
    assert chunks[0].rstrip("\r\n").split(",") == list(TELEMETRY_COLUMNS)
    assert len(chunks) == 1 + math.ceil(len(records) / 128)
    rows = list(csv.reader(io.StringIO("".join(chunks))))
    assert rows[0] == list(TELEMETRY_COLUMNS) and len(rows) == 1 + len(records)
    for rec_row, csv_row in zip(expected, rows[1:], strict=True):
        for v, text in zip(rec_row, csv_row, strict=True):
            if v is None:
                assert text == ""
            elif isinstance(v, str):
                assert text == v
            else:
                assert float(text) == v  # floats are written exactly


def test_sessions_listing_info_events_audit(recorded, records):
    db, first, sid = recorded
    listed = list_sessions(db)
    assert [s["id"] for s in listed] == [sid, first]  # newest first
    s, f = listed
    assert (s["n_telemetry"], s["n_events"], s["n_audit"]) == (len(records), 2, 2)
    assert s["duration_s"] == pytest.approx(records[-1].t_s - records[0].t_s)
    assert s["mode"] == "stereo" and s["ended_utc"] and s["started_utc"] < s["ended_utc"]
    assert (f["n_telemetry"], f["duration_s"], f["mode"]) == (0, None, "mono")
    info = session_info(db, sid)
    assert info["config"]["F"] == np.eye(3).tolist() and info["meta"] == {"operator": "test"}
    assert info["calibration"] == {"cameras": {}}
    with pytest.raises(KeyError):
        session_info(db, 999)
    evts = events(db, sid)
    assert [(e["kind"], e["code"]) for e in evts] == [("laser", "emitting"),
                                                      ("fault", "watchdog")]
    assert evts[0]["t_s"] == records[len(records) // 2].t_s  # default: last telemetry t_s
    assert evts[1]["t_s"] == records[-10].t_s and evts[1]["t_utc"].endswith("+00:00")
    log = audit_log(db, sid)
    assert [a["ok"] for a in log] == [False, True]  # newest first
    assert log[1]["args"] == {"camera": "left", "u": 1.5} and log[0]["status"] == 422
    assert len(audit_log(db, sid, limit=1)) == 1
    boot = audit_log(db, None)  # logged before any session: session_id NULL
    assert [a["command"] for a in boot] == ["startup"] and boot[0]["session_id"] is None
    for reader in (events, audit_log, telemetry_arrays):
        with pytest.raises(KeyError):
            reader(db, 999)
    with pytest.raises(FileNotFoundError):
        list_sessions(db.parent / "missing.sqlite")


def test_csv_unknown_session_raises_before_yielding(recorded):
    db, _, _ = recorded
    with pytest.raises(KeyError):
        iter_telemetry_csv(db, 999)  # the call itself raises, not the first next()


def test_audit_log_is_append_only(recorded):
    db, _, sid = recorded
    conn = sqlite3.connect(db)
    try:
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute("UPDATE audit SET ok = 1 WHERE ok = 0")
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute("DELETE FROM audit")
        conn.rollback()
        assert conn.execute("SELECT COUNT(*) FROM audit").fetchone()[0] == 3
        conn.execute("INSERT INTO audit (session_id, t_utc, client, command, ok, status, "
                     "result) VALUES (?, 'now', 'test', 'x', 1, 200, 'ok')", (sid,))
        conn.rollback()  # inserting stays possible; leave the shared database as it was
    finally:
        conn.close()


def test_session_lifecycle(tmp_path, records):
    db = tmp_path / "s.sqlite"
    rec = SessionRecorder(db)
    assert rec.session_id is None
    rec.telemetry(records[0])  # no session open: not recorded
    sid = rec.start_session(config={}, calibration=None)
    assert rec.session_id == sid
    with pytest.raises(RuntimeError, match="open"):
        rec.start_session(config={}, calibration=None)
    rec.telemetry(records[1])
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    conn.close()
    assert list_sessions(db)[0]["ended_utc"] is None  # open session readable meanwhile
    rec.close()
    rec.close()  # idempotent
    rec.telemetry(records[2])  # ignored after close
    (s,) = list_sessions(db)
    assert s["n_telemetry"] == 1 and s["ended_utc"] is not None
    assert telemetry_arrays(db, sid)["iteration"].tolist() == [records[1].iteration]
    with pytest.raises(RuntimeError, match="closed"):
        rec.start_session(config={}, calibration=None)
    with SessionRecorder(db) as again:  # the schema is reused, ids continue
        assert again.start_session(config={}, calibration=None) == sid + 1
    with pytest.raises(ValueError):
        SessionRecorder(db, flush_interval_s=0)


def test_telemetry_never_blocks_and_counts_drops(tmp_path, records):
    db = tmp_path / "drop.sqlite"
    rec = SessionRecorder(db, flush_interval_s=60.0, max_queue=10)  # writer asleep
    try:
        rec.start_session(config={}, calibration=None)
        for i in range(10_000):
            rec.telemetry(records[i % len(records)])
        assert rec.dropped == 10_000 - 10
        rec.event("fault", "queue_full")  # events and audit rows are never dropped
        rec.audit(client="t", command="stop", args={}, ok=True, status=200, result="ok")
        assert rec.flush()
        assert rec.rows_written == 12
        assert rec.dropped == 10_000 - 10
        for i in range(5):  # room again after the flush
            rec.telemetry(records[i])
        assert rec.dropped == 10_000 - 10
    finally:
        rec.close()
    assert list_sessions(db)[0]["n_telemetry"] == 15


_CHILD = textwrap.dedent("""
    import sys, time
    from servo.loop import Telemetry
    from servo.recording import SessionRecorder

    rec = SessionRecorder(sys.argv[1], flush_interval_s=0.25)
    rec.start_session(config={"mode": "stereo"}, calibration=None)
    none = {"left": None, "right": None}
    t0 = time.monotonic()
    print(f"start {t0!r}", flush=True)
    i = 0
    while True:  # ~500 Hz until killed (or 10 s)
        t = time.monotonic() - t0
        if t > 10.0:
            break
        rec.telemetry(Telemetry(t_s=t, iteration=i, state="servoing", mode="stereo",
                                spots=none, targets=none, errors_px=none, error_px=None,
                                omega_rad_s=(0.0, 0.0, 0.0), mirror_rad=(0.0, 0.0),
                                command_rad=(0.0, 0.0), output_v=(0.0, 0.0),
                                detect_s=0.0, control_s=0.0))
        i += 1
        time.sleep(max(0.0, t0 + 0.002 * i - time.monotonic()))
""")


def test_kill_9_loses_at_most_the_last_flush_interval(tmp_path):
    """SIGKILL a recording process: what was committed (every 0.25 s) survives, so the
    newest stored row is less than 1 s (the claim: ~0.25 s + scheduling) before the kill."""
    db = tmp_path / "crash.sqlite"
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(db)], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = child.stdout.readline()
        assert line.startswith("start "), child.stderr.read()
        t0 = float(line.split()[1])  # CLOCK_MONOTONIC is shared by all processes
        time.sleep(max(0.0, t0 + 1.6 - time.monotonic()))
        elapsed_s = time.monotonic() - t0
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(10) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
        child.stdout.close()
        child.stderr.close()
    (s,) = list_sessions(db)  # read-only open recovers the WAL left by the crash
    tel = telemetry_arrays(db, s["id"])
    assert s["ended_utc"] is None and s["n_telemetry"] > 0
    lost_s = elapsed_s - float(tel["t_s"].max())
    assert -0.01 < lost_s < 1.0, f"lost {lost_s:.3f} s of telemetry"
    assert tel["iteration"].tolist() == list(range(len(tel["iteration"])))  # no gap
    assert np.all(np.diff(tel["t_s"]) > 0)


def _run_report(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "servo.report", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120, check=False)


def test_report_writes_figures_and_summary(recorded, records, tmp_path):
    db, _, sid = recorded
    out = tmp_path / "report"
    r = _run_report("latest", "--db", str(db), "--out", str(out))
    assert r.returncode == 0, r.stderr
    summary = loads_strict(r.stdout)
    assert summary["session_id"] == sid and summary["n_rows"] == len(records)
    assert summary["n_faults"] == 1
    assert summary["duration_s"] == pytest.approx(records[-1].t_s - records[0].t_s)
    final = [r.error_px for r in records if r.error_px is not None][-1]
    assert summary["final_error_px"] == pytest.approx(final)
    names = ["image_left.png", "image_right.png", "error.png", "velocity.png", "laser.png"]
    assert sorted(Path(p).name for p in summary["files"]) == sorted(names)
    for name in names:
        img = cv2.imread(str(out / name))
        assert img is not None, name
        h, w = img.shape[:2]
        assert 200 <= h <= 2000 and 300 <= w <= 2000, (name, img.shape)
        assert img.std() > 5, name  # not blank


def test_report_errors(recorded, tmp_path, capsys):
    db, _, _ = recorded
    assert report_main(["999", "--db", str(db), "--out", str(tmp_path)]) == 2
    assert "no session 999" in capsys.readouterr().err
    assert report_main(["1", "--db", str(tmp_path / "missing.sqlite"),
                        "--out", str(tmp_path)]) == 2
    assert "no sessions database" in capsys.readouterr().err
    (tmp_path / "junk.sqlite").write_bytes(b"not a database at all" * 100)
    assert report_main(["latest", "--db", str(tmp_path / "junk.sqlite"),
                        "--out", str(tmp_path / "out")]) == 2
    assert "cannot read" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        report_main(["soon", "--db", str(db)])
    assert exc.value.code == 2
    assert not (tmp_path / "out").exists()  # nothing written
