"""Export a recorded session to MCAP (ROS 2 profile), CSV or HDF5.

    python -m servo.export SESSION|latest [--db PATH] --format mcap|csv|hdf5 --out FILE

``SESSION`` is a session id or ``latest``; ``--db`` defaults to
:func:`servo.recording.default_db_path`. The file is written under a temporary name in the
output's folder and renamed when complete: a failed export never leaves a file that looks
complete. Exit code 2 (reason on stderr) for a missing database, an unknown session or
format, or an output that cannot be written.

MCAP (``ros2`` profile, CDR messages; opens in Foxglove and ``ros2 bag``; no ROS needed).
Log and header times are the session's wall-clock start plus the loop time since the first
telemetry row, so images and telemetry share one time base. Topics (CRTK / dVRK naming):

===================================== ================================ ========================
topic                                 type                             when
===================================== ================================ ========================
``/mirror/measured_js``               ``sensor_msgs/msg/JointState``   every loop period
``/mirror/servo_jp``                  ``sensor_msgs/msg/JointState``   every loop period
``/stereo/<camera>/image_raw/compressed`` ``sensor_msgs/msg/CompressedImage`` every stored frame
``/stereo/<camera>/spot``             ``geometry_msgs/msg/PointStamped`` each period it is seen
``/stereo/<camera>/target``           ``geometry_msgs/msg/PointStamped`` each period one is set
``/laser/state``                      ``std_msgs/msg/String``          at start and each change
``/servo/state``                      ``std_msgs/msg/String``          at start and each change
``/faults``                           ``std_msgs/msg/String``          each fault event
``/events``                           ``std_msgs/msg/String``          each event (JSON)
===================================== ================================ ========================

Joint names are ``tip`` and ``tilt`` (rad). Points are pixels: ``x`` = u (right), ``y`` = v
(down), ``z`` = 0, ``frame_id`` the camera (``left`` / ``right``), (0, 0) the centre of the
top-left pixel. Images carry the recorded JPEG (``format`` ``"jpeg"``) or PNG bytes as
stored, not re-encoded.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from datetime import datetime
from pathlib import Path
from typing import IO, Final

import numpy as np

from . import imagestore
from .recording import (
    TELEMETRY_COLUMNS,
    default_db_path,
    events,
    iter_telemetry_csv,
    session_info,
    telemetry_arrays,
)
from .report import SessionError, session_arg
from .report import resolve_session as report_resolve_session

__all__ = ["FORMATS", "MSGDEFS", "TOPICS", "export_session", "main", "write_csv",
           "write_hdf5", "write_mcap"]

FORMATS: Final = ("mcap", "csv", "hdf5")
_SEP: Final = "\n" + "=" * 80 + "\n"
_TIME: Final = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
_HEADER: Final = ("MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
                  + _SEP + _TIME)
#: ROS 2 message definitions, with their nested types concatenated as rosbag2 does.
MSGDEFS: Final = {
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort" + _SEP + _HEADER),
    "sensor_msgs/msg/CompressedImage": (
        "std_msgs/Header header\nstring format\nuint8[] data" + _SEP + _HEADER),
    "geometry_msgs/msg/PointStamped": (
        "std_msgs/Header header\ngeometry_msgs/Point point" + _SEP + _HEADER + _SEP
        + "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z"),
    "std_msgs/msg/String": "string data",
}
TOPICS: Final = {
    "measured_js": "/mirror/measured_js", "servo_jp": "/mirror/servo_jp",
    "laser": "/laser/state", "servo": "/servo/state", "faults": "/faults",
    "events": "/events",
}


def image_topic(camera: str) -> str:
    return f"/stereo/{camera}/image_raw/compressed"


class ExportError(Exception):
    """An export that cannot be made (the CLI's exit code 2)."""


def _epoch_ns(utc: str) -> int:
    return int(datetime.fromisoformat(utc).timestamp() * 1e9)


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def write_mcap(db: Path, session_id: int, out: IO[bytes]) -> dict[str, int]:
    """Write one session as ROS 2 MCAP to a binary file object; returns messages per
    topic."""
    from mcap_ros2.writer import Writer

    info = session_info(db, session_id)
    tel = telemetry_arrays(db, session_id)
    t = tel["t_s"]
    t0 = float(t[0]) if len(t) else 0.0
    base = _epoch_ns(info["started_utc"])

    def ns(t_s: float) -> int:
        return base + round((t_s - t0) * 1e9)

    counts: dict[str, int] = {}
    w = Writer(out)
    schemas = {k: w.register_msgdef(k, v) for k, v in MSGDEFS.items()}

    def put(topic: str, kind: str, msg: dict, when: int) -> None:
        w.write_message(topic, schemas[kind], msg, log_time=when, publish_time=when,
                        sequence=counts.get(topic, 0))
        counts[topic] = counts.get(topic, 0) + 1

    js, pt, st = ("sensor_msgs/msg/JointState", "geometry_msgs/msg/PointStamped",
                  "std_msgs/msg/String")
    cams = [c for c in ("left", "right") if np.any(np.isfinite(tel[f"{c}_u"]))
            or np.any(np.isfinite(tel[f"{c}_target_u"]))]
    cols = {k: tel[k].tolist() for k in TELEMETRY_COLUMNS}
    last = {"laser": None, "servo": None}
    for i in range(len(t)):
        when = ns(cols["t_s"][i])
        header = {"stamp": _stamp(when), "frame_id": "mirror"}
        put(TOPICS["measured_js"], js, {
            "header": header, "name": ["tip", "tilt"],
            "position": [cols["mirror_tip_rad"][i], cols["mirror_tilt_rad"][i]],
            "velocity": [], "effort": []}, when)
        put(TOPICS["servo_jp"], js, {
            "header": header, "name": ["tip", "tilt"],
            "position": [cols["command_tip_rad"][i], cols["command_tilt_rad"][i]],
            "velocity": [], "effort": []}, when)
        for c in cams:
            for what, (ku, kv) in (("spot", (f"{c}_u", f"{c}_v")),
                                   ("target", (f"{c}_target_u", f"{c}_target_v"))):
                u, v = cols[ku][i], cols[kv][i]
                if math.isfinite(u) and math.isfinite(v):
                    put(f"/stereo/{c}/{what}", pt, {
                        "header": {"stamp": _stamp(when), "frame_id": c},
                        "point": {"x": u, "y": v, "z": 0.0}}, when)
        for key, col in (("laser", "laser"), ("servo", "state")):
            if cols[col][i] != last[key]:
                last[key] = cols[col][i]
                put(TOPICS[key], st, {"data": str(cols[col][i])}, when)
    for e in events(db, session_id):
        when = ns(e["t_s"] if e["t_s"] is not None else t0)
        put(TOPICS["events"], st, {"data": json.dumps(
            {k: e[k] for k in ("t_utc", "t_s", "kind", "code", "detail")})}, when)
        if e["kind"] == "fault":
            put(TOPICS["faults"], st, {"data": f"{e['code']}: {e['detail']}"}, when)
    ci = "sensor_msgs/msg/CompressedImage"
    for c in imagestore.cameras(db, session_id):
        for row in imagestore.frame_rows(db, session_id, c):
            when = ns(row["t_s"])
            put(image_topic(c), ci, {
                "header": {"stamp": _stamp(when), "frame_id": c},
                "format": "jpeg" if row["codec"] == "jpeg" else "png",
                "data": imagestore.read_encoded(db, row)}, when)
    w.add_metadata("session", {"id": str(session_id), "started_utc": info["started_utc"],
                               "ended_utc": str(info["ended_utc"]),
                               "mode": str(info["mode"]),
                               "pixels": "x=u (right), y=v (down), z=0, frame_id=camera"})
    w.finish()
    return counts


def write_csv(db: Path, session_id: int, out: IO[bytes]) -> dict[str, int]:
    """The telemetry table as CSV (like ``GET /api/sessions/{id}/telemetry.csv``)."""
    n = 0
    for chunk in iter_telemetry_csv(db, session_id):
        out.write(chunk.encode())
        n += chunk.count("\n")
    return {"lines": n}


def write_hdf5(db: Path, session_id: int, out: IO[bytes]) -> dict[str, int]:
    """``/telemetry/<column>`` datasets (loop order; strings UTF-8), ``/images/<camera>/``
    ``images`` (N, H, W[, 3] uint8, decoded), ``t_s``, ``iteration``, ``frame_index``;
    ``/events/<field>``; the session's JSON in the root's ``session`` attribute."""
    import h5py

    info = session_info(db, session_id)
    tel = telemetry_arrays(db, session_id)
    text = h5py.string_dtype()
    counts: dict[str, int] = {}
    with h5py.File(out, "w") as f:
        f.attrs["session"] = json.dumps(info, default=str)
        g = f.create_group("telemetry")
        for k, arr in tel.items():
            if arr.dtype == object:
                g.create_dataset(k, data=np.array(["" if x is None else x for x in arr],
                                                  dtype=object), dtype=text)
            else:
                g.create_dataset(k, data=arr)
        counts["telemetry"] = len(tel["t_s"])
        ev = events(db, session_id)
        ge = f.create_group("events")
        ge.create_dataset("t_s", data=np.array(
            [np.nan if e["t_s"] is None else e["t_s"] for e in ev], float))
        for k in ("t_utc", "kind", "code", "detail"):
            ge.create_dataset(k, data=np.array([e[k] for e in ev], dtype=object), dtype=text)
        gi = f.create_group("images")
        for c in imagestore.cameras(db, session_id):
            rows = imagestore.frame_rows(db, session_id, c)
            gc = gi.create_group(c)
            for k in ("t_s", "iteration", "frame_index"):
                gc.create_dataset(k, data=np.array([r[k] for r in rows]))
            ds = None
            for j, (_, img) in enumerate(imagestore.iter_images(db, session_id, c)):
                if ds is None:
                    ds = gc.create_dataset("images", shape=(len(rows), *img.shape),
                                           dtype=np.uint8, chunks=(1, *img.shape))
                ds[j] = img
            counts[c] = len(rows)
    return counts


_WRITERS: Final[dict[str, Callable[[Path, int, IO[bytes]], dict[str, int]]]] = {
    "mcap": write_mcap, "csv": write_csv, "hdf5": write_hdf5}


def export_session(db: Path, session_id: int, fmt: str, out: Path) -> dict[str, int]:
    """Write ``out`` atomically (temporary file in its folder, renamed when complete).

    Raises
    ------
    ExportError
        Unknown format, or ``out`` cannot be written (the temporary file is removed).
    KeyError
        Unknown session.
    """
    if fmt not in _WRITERS:
        raise ExportError(f"unknown format {fmt!r} (formats: {', '.join(FORMATS)})")
    session_info(db, session_id)  # KeyError before anything is created
    out = Path(out)
    try:
        fd, tmp = tempfile.mkstemp(dir=out.parent if str(out.parent) else ".",
                                   prefix=f".{out.name}.", suffix=".partial")
    except OSError as exc:
        raise ExportError(f"cannot write {out}: {exc.strerror or exc}") from exc
    try:
        with os.fdopen(fd, "w+b") as f:  # h5py reads back what it writes
            counts = _WRITERS[fmt](db, session_id, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise ExportError(f"cannot write {out}: {exc}") from exc
        raise
    return counts


def resolve_session(db: Path, session: int | str) -> int:
    """A session id from an id or ``latest`` (ExportError with the reason; see
    :func:`servo.report.resolve_session`)."""
    try:
        return report_resolve_session(db, session)
    except SessionError as exc:
        raise ExportError(str(exc)) from exc


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m servo.export", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", type=session_arg, metavar="SESSION",
                    help="session id, or 'latest'")
    ap.add_argument("--db", type=Path, default=None,
                    help=f"sessions database (default {default_db_path()})")
    ap.add_argument("--format", required=True, choices=FORMATS)
    ap.add_argument("--out", type=Path, required=True, help="the file to write")
    args = ap.parse_args(argv)
    db: Path = args.db if args.db is not None else default_db_path()
    try:
        sid = resolve_session(db, args.session)
        counts = export_session(db, sid, args.format, args.out)
    except ExportError as exc:
        print(f"servo.export: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"session_id": sid, "format": args.format, "out": str(args.out),
                      "messages": counts}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
