"""Session recording in SQLite: telemetry, events and an append-only audit log.

A :class:`SessionRecorder` is fed from the console's threads and writes one SQLite database
(stdlib :mod:`sqlite3`, WAL journal, ``synchronous=NORMAL``):

- :meth:`SessionRecorder.telemetry` is called from the real-time loop thread (500 Hz). It
  never blocks: it flattens the record to a tuple and appends it to an in-memory queue; when
  the queue is full the record is counted in :attr:`SessionRecorder.dropped` and discarded.
- :meth:`SessionRecorder.event` (faults, laser state changes, ...) and
  :meth:`SessionRecorder.audit` (one row per operator command) are queued the same way.
- A daemon writer thread drains the queue every ``flush_interval_s`` and writes everything
  drained in one transaction (``executemany`` per table). A committed transaction survives
  a ``kill -9`` of the process (WAL + ``synchronous=NORMAL``), so a crash loses at most what
  was queued since the last flush.

Rows are stamped with the session open *when they are queued*: telemetry queued while no
session is open is not recorded; events and audit rows queued while no session is open are
stored with ``session_id`` NULL (see :func:`events` / :func:`audit_log` with
``session_id=None``).

The read side (:func:`list_sessions`, :func:`session_info`, :func:`iter_telemetry_csv`,
:func:`telemetry_arrays`, :func:`events`, :func:`audit_log`) opens its own read-only
connection and can be used while a recorder is writing.

Schema (``PRAGMA user_version`` = :data:`SCHEMA_VERSION`)
----------------------------------------------------------
- ``sessions(id, started_utc, ended_utc, config_json, calibration_json, meta_json)``
- ``telemetry(id, session_id, <TELEMETRY_COLUMNS>)``, indexed on ``(session_id, t_s)``
- ``events(id, session_id, t_utc, t_s, kind, code, detail)``
- ``audit(id, session_id, t_utc, client, command, args_json, ok, status, result)``, made
  append-only by triggers that abort every UPDATE and DELETE.
- ``image_segments`` and ``frames`` (version 2): the camera images stored beside the
  database by :mod:`servo.imagestore`. Opening a version 1 file with a recorder adds them
  (migration); the read side reads version 1 files too.

Times: ``*_utc`` are ISO 8601 wall-clock strings with the UTC offset; ``t_s`` is the servo
loop's time in seconds.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import sqlite3
import threading
from collections import deque
from collections.abc import Iterator, Mapping
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Final

import numpy as np

if TYPE_CHECKING:
    from .loop import Telemetry

__all__ = [
    "SCHEMA_VERSION",
    "TELEMETRY_COLUMNS",
    "SessionRecorder",
    "audit_log",
    "default_db_path",
    "events",
    "iter_telemetry_csv",
    "list_sessions",
    "session_info",
    "telemetry_arrays",
    "telemetry_row",
]

log = logging.getLogger(__name__)

SCHEMA_VERSION: Final = 2
#: Schema versions the read side accepts (1: before the image tables; they read as empty).
READABLE_VERSIONS: Final = frozenset({1, 2})

#: Telemetry columns, in table / CSV order (the table also has ``id`` and ``session_id``).
TELEMETRY_COLUMNS: Final[tuple[str, ...]] = (
    "t_s", "iteration", "state", "mode", "laser", "faults",
    "left_u", "left_v", "right_u", "right_v",
    "left_target_u", "left_target_v", "right_target_u", "right_target_v",
    "left_err_x", "left_err_y", "right_err_x", "right_err_y",
    "error_px", "omega_x", "omega_y", "omega_z",
    "mirror_tip_rad", "mirror_tilt_rad", "command_tip_rad", "command_tilt_rad",
    "volts_tip", "volts_tilt", "detect_s", "control_s", "event",
)
_TEXT_COLUMNS: Final = frozenset({"state", "mode", "laser", "faults", "event"})
_INT_COLUMNS: Final = frozenset({"iteration"})

_COLUMN_DECLS: Final = ", ".join(
    f"{c} {'TEXT' if c in _TEXT_COLUMNS else 'INTEGER' if c in _INT_COLUMNS else 'REAL'}"
    for c in TELEMETRY_COLUMNS)
_SCHEMA: Final[tuple[str, ...]] = (
    """CREATE TABLE IF NOT EXISTS sessions (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        started_utc TEXT NOT NULL,
        ended_utc TEXT,
        config_json TEXT NOT NULL,
        calibration_json TEXT,
        meta_json TEXT)""",
    f"""CREATE TABLE IF NOT EXISTS telemetry (
        id INTEGER PRIMARY KEY,
        session_id INTEGER NOT NULL REFERENCES sessions(id),
        {_COLUMN_DECLS})""",
    "CREATE INDEX IF NOT EXISTS telemetry_session_t ON telemetry(session_id, t_s)",
    """CREATE TABLE IF NOT EXISTS events (
        id INTEGER PRIMARY KEY,
        session_id INTEGER REFERENCES sessions(id),
        t_utc TEXT NOT NULL,
        t_s REAL,
        kind TEXT NOT NULL,
        code TEXT NOT NULL,
        detail TEXT NOT NULL DEFAULT '')""",
    "CREATE INDEX IF NOT EXISTS events_session ON events(session_id)",
    """CREATE TABLE IF NOT EXISTS audit (
        id INTEGER PRIMARY KEY,
        session_id INTEGER REFERENCES sessions(id),
        t_utc TEXT NOT NULL,
        client TEXT NOT NULL,
        command TEXT NOT NULL,
        args_json TEXT,
        ok INTEGER NOT NULL,
        status INTEGER NOT NULL,
        result TEXT NOT NULL)""",
    "CREATE INDEX IF NOT EXISTS audit_session ON audit(session_id)",
    # Version 2: camera images (servo.imagestore). One row per video segment file, one row
    # per stored frame; a v1 file gets them at its first open by a recorder.
    """CREATE TABLE IF NOT EXISTS image_segments (
        id INTEGER PRIMARY KEY,
        session_id INTEGER NOT NULL REFERENCES sessions(id),
        camera TEXT NOT NULL,
        segment INTEGER NOT NULL,
        path TEXT NOT NULL,
        codec TEXT NOT NULL,
        started_utc TEXT NOT NULL,
        n_frames INTEGER NOT NULL DEFAULT 0,
        state TEXT NOT NULL DEFAULT 'open',
        UNIQUE (session_id, camera, segment))""",
    """CREATE TABLE IF NOT EXISTS frames (
        id INTEGER PRIMARY KEY,
        session_id INTEGER NOT NULL REFERENCES sessions(id),
        camera TEXT NOT NULL,
        frame_index INTEGER NOT NULL,
        t_s REAL NOT NULL,
        iteration INTEGER NOT NULL,
        segment INTEGER NOT NULL,
        segment_frame INTEGER NOT NULL,
        offset INTEGER NOT NULL,
        nbytes INTEGER NOT NULL)""",
    "CREATE INDEX IF NOT EXISTS frames_session ON frames(session_id, camera, frame_index)",
    """CREATE TRIGGER IF NOT EXISTS audit_no_update BEFORE UPDATE ON audit
        BEGIN SELECT RAISE(ABORT, 'audit log is append-only'); END""",
    """CREATE TRIGGER IF NOT EXISTS audit_no_delete BEFORE DELETE ON audit
        BEGIN SELECT RAISE(ABORT, 'audit log is append-only'); END""",
)

_INSERT_TELEMETRY: Final = (
    f"INSERT INTO telemetry (session_id, {', '.join(TELEMETRY_COLUMNS)}) "
    f"VALUES ({', '.join('?' * (len(TELEMETRY_COLUMNS) + 1))})"
)
_INSERT_EVENT: Final = (
    "INSERT INTO events (session_id, t_utc, t_s, kind, code, detail) VALUES (?, ?, ?, ?, ?, ?)"
)
_INSERT_AUDIT: Final = (
    "INSERT INTO audit (session_id, t_utc, client, command, args_json, ok, status, result) "
    "VALUES (?, ?, ?, ?, ?, ?, ?, ?)"
)
_INSERTS: Final = (_INSERT_TELEMETRY, _INSERT_EVENT, _INSERT_AUDIT)
_TEL, _EVT, _AUD = 0, 1, 2  # queue item tags (index into _INSERTS)


def default_db_path() -> Path:
    """Where the console keeps its sessions database.

    Returns
    -------
    pathlib.Path
        ``$LASER_CONSOLE_DB`` when set (``~`` expanded); otherwise
        ``$XDG_DATA_HOME/laser-console/sessions.sqlite``, ``XDG_DATA_HOME`` defaulting to
        ``~/.local/share`` (a relative ``XDG_DATA_HOME`` is ignored, as the XDG spec says).
    """
    explicit = os.environ.get("LASER_CONSOLE_DB")
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_DATA_HOME", "")
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".local" / "share"
    return base / "laser-console" / "sessions.sqlite"


def _now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="microseconds")


def _json_default(obj: Any) -> Any:
    """JSON fallback for NumPy arrays / scalars, tuples, sets and paths in config dicts."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, set | frozenset):
        return sorted(obj, key=str)
    return str(obj)


def _dumps(obj: Any) -> str | None:
    return None if obj is None else json.dumps(obj, default=_json_default, allow_nan=True)


def _f(x: float | None) -> float | None:
    """A float for SQLite (NumPy float32 etc. are not bindable); None stays None."""
    return None if x is None else float(x)


def telemetry_row(tel: Telemetry) -> tuple[Any, ...]:
    """Flatten a :class:`servo.loop.Telemetry` record to the values of
    :data:`TELEMETRY_COLUMNS` (None for absent cameras / spots / targets / errors).

    Parameters
    ----------
    tel : servo.loop.Telemetry
        One loop iteration.

    Returns
    -------
    tuple
        One value per column of :data:`TELEMETRY_COLUMNS`, in that order.
    """
    spots, targets, errors = tel.spots, tel.targets, tel.errors_px
    ls, rs = spots.get("left"), spots.get("right")
    lt, rt = targets.get("left"), targets.get("right")
    le, re = errors.get("left"), errors.get("right")
    w, m, c, v = tel.omega_rad_s, tel.mirror_rad, tel.command_rad, tel.output_v
    return (
        float(tel.t_s), int(tel.iteration), tel.state, tel.mode, tel.laser,
        ",".join(tel.faults),
        None if ls is None else float(ls[0]), None if ls is None else float(ls[1]),
        None if rs is None else float(rs[0]), None if rs is None else float(rs[1]),
        None if lt is None else float(lt[0]), None if lt is None else float(lt[1]),
        None if rt is None else float(rt[0]), None if rt is None else float(rt[1]),
        None if le is None else float(le[0]), None if le is None else float(le[1]),
        None if re is None else float(re[0]), None if re is None else float(re[1]),
        _f(tel.error_px), float(w[0]), float(w[1]), float(w[2]),
        float(m[0]), float(m[1]), float(c[0]), float(c[1]), float(v[0]), float(v[1]),
        float(tel.detect_s), float(tel.control_s), tel.event,
    )


class SessionRecorder:
    """Record servo sessions to a SQLite database without ever blocking the loop thread.

    Parameters
    ----------
    path : str or pathlib.Path
        The database file (parent folders are created). See :func:`default_db_path`.
    flush_interval_s : float
        Period of the background writer: everything queued is committed at most this long
        (plus the time of one write) after it was queued.
    max_queue : int
        Largest number of telemetry rows waiting to be written (queued, or kept for a retry
        after a failed write). Beyond it :meth:`telemetry` drops the record and counts it in
        :attr:`dropped`. Events and audit rows are never dropped.

    Notes
    -----
    Thread safety: :meth:`telemetry`, :meth:`event` and :meth:`audit` may be called from any
    thread; they only append to a :class:`collections.deque` (atomic under the GIL) and never
    wait on the database. :meth:`start_session`, :meth:`end_session`, :meth:`flush` and
    :meth:`close` wait (for the writer's current transaction, or for the flush) and must not
    be called from the real-time loop thread.

    A failed write (disk full, database locked by another process, ...) is rolled back and
    retried at the next flush with the same rows; the error is logged and kept in
    :attr:`last_error`. Rows SQLite rejects individually (never expected) are counted in
    :attr:`dropped`.

    Examples
    --------
    >>> with SessionRecorder(tmp / "s.sqlite") as rec:  # doctest: +SKIP
    ...     sid = rec.start_session(config={"mode": "stereo"}, calibration=None)
    ...     for tel in loop.run(500):
    ...         rec.telemetry(tel)
    """

    def __init__(self, path: str | Path, *, flush_interval_s: float = 0.25,
                 max_queue: int = 200_000) -> None:
        if not (isinstance(flush_interval_s, int | float) and math.isfinite(flush_interval_s)
                and flush_interval_s > 0):
            raise ValueError(f"flush_interval_s must be positive, got {flush_interval_s!r}")
        if not (isinstance(max_queue, int) and max_queue >= 1):
            raise ValueError(f"max_queue must be an integer >= 1, got {max_queue!r}")
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self.max_queue = max_queue
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._conn = sqlite3.connect(self.path, timeout=10.0, isolation_level=None,
                                     check_same_thread=False)
        try:
            self._init_db()
        except BaseException:
            self._conn.close()
            raise
        self._db_lock = threading.Lock()  # one user of the connection at a time
        self._queue: deque[tuple[int, tuple[Any, ...]] | threading.Event] = deque()
        self._pending: list[list[tuple[Any, ...]]] = [[], [], []]  # rows kept for a retry
        self._failing = False  # the last commit failed (its rows wait in _pending)
        self._pending_markers: list[threading.Event] = []
        self._backlog_tel = 0  # telemetry rows in _pending (read by telemetry())
        self._drop_lock = threading.Lock()
        self._dropped = 0
        self._rows_written = 0
        self._session_id: int | None = None
        self._last_t_s: float | None = None
        self._closed = False
        self.last_error: BaseException | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._writer, name="session-recorder",
                                        daemon=True)
        self._thread.start()

    def _init_db(self) -> None:
        c = self._conn
        mode = c.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            log.warning("%s: journal mode is %s, not WAL (crash safety is weaker)",
                        self.path, mode)
        c.execute("PRAGMA synchronous=NORMAL")
        version = c.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise RuntimeError(f"{self.path}: schema version {version} is newer than this "
                               f"program's ({SCHEMA_VERSION})")
        if version < SCHEMA_VERSION:
            c.execute("BEGIN IMMEDIATE")
            try:
                for statement in _SCHEMA:
                    c.execute(statement)
                c.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
                c.execute("COMMIT")
            except BaseException:
                c.execute("ROLLBACK")
                raise

    # -- properties --------------------------------------------------------------------------
    @property
    def session_id(self) -> int | None:
        """Id of the open session, None when none is open."""
        return self._session_id

    @property
    def dropped(self) -> int:
        """Telemetry records discarded because the queue was full (plus rows SQLite
        rejected)."""
        return self._dropped

    @property
    def rows_written(self) -> int:
        """Rows committed so far (telemetry + events + audit)."""
        return self._rows_written

    @property
    def write_failing(self) -> bool:
        """Whether the last write failed and rows are waiting for a retry (disk full, ...).
        (Not ``_pending`` itself: the writer fills it while a normal batch is in progress.)"""
        return self._failing

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    # -- sessions ----------------------------------------------------------------------------
    def start_session(self, *, config: Mapping[str, Any], calibration: Mapping[str, Any] | None,
                      meta: Mapping[str, Any] | None = None) -> int:
        """Open a session: insert its ``sessions`` row now (synchronously).

        Parameters
        ----------
        config : mapping
            The loop configuration (JSON-serialisable; NumPy values are converted). Its
            ``"mode"`` is shown by :func:`list_sessions`.
        calibration : mapping or None
            The weak calibration (e.g. :meth:`servo.calibration.Calibration.to_json`).
        meta : mapping, optional
            Anything else (bench, software version, operator, ...). :mod:`servo.report`
            reads ``meta["image_size_px"][camera] = [width, height]`` when present.

        Returns
        -------
        int
            The new session id.

        Raises
        ------
        RuntimeError
            When a session is already open on this recorder, or the recorder is closed.
        """
        if self._closed:
            raise RuntimeError("the recorder is closed")
        if self._session_id is not None:
            raise RuntimeError(f"session {self._session_id} is still open; end it first")
        row = (_now_utc(), _dumps(dict(config)),
               _dumps(None if calibration is None else dict(calibration)),
               _dumps(None if meta is None else dict(meta)))
        with self._db_lock:
            cur = self._conn.execute(
                "INSERT INTO sessions (started_utc, config_json, calibration_json, meta_json) "
                "VALUES (?, ?, ?, ?)", row)
        sid = cur.lastrowid
        assert sid is not None
        self._last_t_s = None
        self._session_id = sid
        return sid

    def end_session(self, timeout_s: float = 5.0) -> int | None:
        """Flush, then close the open session (sets its ``ended_utc``).

        Parameters
        ----------
        timeout_s : float
            How long to wait for the flush.

        Returns
        -------
        int or None
            The id of the session ended, None when none was open.
        """
        sid = self._session_id
        if sid is None:
            return None
        self._session_id = None  # later telemetry() calls are not recorded
        self._last_t_s = None
        self.flush(timeout_s)
        with self._db_lock:
            self._conn.execute("UPDATE sessions SET ended_utc = ? WHERE id = ?",
                               (_now_utc(), sid))
        return sid

    # -- producers (never block) -------------------------------------------------------------
    def telemetry(self, tel: Telemetry) -> None:
        """Queue one loop record; returns at once (safe from the real-time loop thread).

        Parameters
        ----------
        tel : servo.loop.Telemetry
            The record. Not recorded when no session is open; dropped (and counted in
            :attr:`dropped`) when ``max_queue`` rows are already waiting.
        """
        sid = self._session_id
        if sid is None or self._closed:
            return
        if len(self._queue) + self._backlog_tel >= self.max_queue:
            with self._drop_lock:
                self._dropped += 1
            return
        self._last_t_s = tel.t_s
        self._queue.append((_TEL, (sid, *telemetry_row(tel))))

    def event(self, kind: str, code: str, detail: str = "", *, t_s: float | None = None
              ) -> None:
        """Queue an event (fault, laser state change, ...); returns at once.

        Parameters
        ----------
        kind : str
            ``"fault"``, ``"laser"``, ``"servo"``, ``"warning"``, ...
        code : str
            What happened, e.g. a fault code or the new laser state.
        detail : str
            Free text.
        t_s : float, optional
            Loop time of the event; default the ``t_s`` of the last telemetry record queued
            in this session (None before the first).
        """
        if self._closed:
            return
        t = self._last_t_s if t_s is None else float(t_s)
        self._queue.append((_EVT, (self._session_id, _now_utc(), t, str(kind), str(code),
                                   str(detail))))

    def audit(self, *, client: str, command: str, args: Mapping[str, Any] | None, ok: bool,
              status: int, result: str) -> None:
        """Queue one audit-log row (an operator command and its outcome); returns at once.

        Parameters
        ----------
        client : str
            Who sent the command (e.g. remote address, or ``"ws:<id>"``).
        command : str
            The command (route or WebSocket message type).
        args : mapping or None
            Its arguments (stored as JSON).
        ok : bool
            Whether it was honoured.
        status : int
            HTTP-like status (200, 409, 422, ...).
        result : str
            Short outcome text (error detail when not ok).
        """
        if self._closed:
            return
        self._queue.append((_AUD, (self._session_id, _now_utc(), str(client), str(command),
                                   _dumps(None if args is None else dict(args)),
                                   int(bool(ok)), int(status), str(result))))

    # -- writer ------------------------------------------------------------------------------
    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything queued before this call is committed.

        Parameters
        ----------
        timeout_s : float
            Longest wait.

        Returns
        -------
        bool
            True when committed; False on timeout (see :attr:`last_error`).
        """
        if not self._thread.is_alive():
            return not self._queue and not any(self._pending)
        marker = threading.Event()
        self._queue.append(marker)
        self._wake.set()
        return marker.wait(timeout_s)

    def _writer(self) -> None:
        while True:
            self._wake.wait(self.flush_interval_s)
            self._wake.clear()
            stopping = self._stop.is_set()
            try:
                self._write_once()
            except Exception as exc:  # keep recording whatever happens
                self.last_error = exc
                log.exception("session recorder: write failed")
            if stopping:
                return

    def _write_once(self) -> None:
        batch, markers = self._pending, self._pending_markers
        n_tel = 0
        for _ in range(len(self._queue)):  # only what is there now: never starved
            item = self._queue.popleft()
            if isinstance(item, threading.Event):
                markers.append(item)
            else:
                batch[item[0]].append(item[1])
                n_tel += item[0] == _TEL
        self._backlog_tel += n_tel
        if any(batch):
            with self._db_lock:
                if not self._commit(batch):  # kept for a retry at the next flush
                    self._pending, self._pending_markers = batch, markers
                    self._failing = True
                    return
        self._failing = False
        self._pending, self._pending_markers = [[], [], []], []
        self._backlog_tel = 0
        for m in markers:
            m.set()

    def _commit(self, batch: list[list[tuple[Any, ...]]]) -> bool:
        """Write ``batch`` in one transaction. False when it must be retried."""
        c = self._conn
        try:
            c.execute("BEGIN")
            for sql, rows in zip(_INSERTS, batch, strict=True):
                if rows:
                    c.executemany(sql, rows)
            c.execute("COMMIT")
        except sqlite3.OperationalError as exc:  # I/O, disk full, locked: retry the rows
            self._rollback()
            if self.last_error is None or str(exc) != str(self.last_error):
                log.error("session recorder: write failed (%s); retrying", exc)
            self.last_error = exc
            return False
        except sqlite3.Error as exc:  # a row SQLite rejects: save the others one by one
            self._rollback()
            self.last_error = exc
            log.error("session recorder: %s; writing row by row", exc)
            return self._commit_row_by_row(batch)
        self._rows_written += sum(len(r) for r in batch)
        return True

    def _commit_row_by_row(self, batch: list[list[tuple[Any, ...]]]) -> bool:
        c = self._conn
        ok = bad = 0
        try:
            c.execute("BEGIN")
            for sql, rows in zip(_INSERTS, batch, strict=True):
                for row in rows:
                    try:
                        c.execute(sql, row)
                        ok += 1
                    except sqlite3.OperationalError:
                        raise
                    except sqlite3.Error:
                        bad += 1
            c.execute("COMMIT")
        except sqlite3.OperationalError as exc:
            self._rollback()
            self.last_error = exc
            return False
        self._rows_written += ok
        with self._drop_lock:
            self._dropped += bad
        return True

    def _rollback(self) -> None:
        try:
            if self._conn.in_transaction:
                self._conn.execute("ROLLBACK")
        except sqlite3.Error:
            pass

    # -- shutdown ----------------------------------------------------------------------------
    def close(self, timeout_s: float = 5.0) -> None:
        """Flush, end the open session, stop the writer and close the database. Idempotent.

        Parameters
        ----------
        timeout_s : float
            Longest wait for the final flush and for the writer thread.
        """
        if self._closed:
            return
        sid = self._session_id
        self._session_id = None
        self._closed = True  # producers now return at once
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.error("session recorder: writer did not stop within %.1f s", timeout_s)
        with self._db_lock:
            try:
                if sid is not None:
                    self._conn.execute("UPDATE sessions SET ended_utc = ? WHERE id = ?",
                                       (_now_utc(), sid))
            finally:
                self._conn.close()

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


# -- read side -------------------------------------------------------------------------------
def _connect_ro(path: str | Path) -> sqlite3.Connection:
    """A read-only connection (usable while a recorder writes: WAL readers do not block)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no sessions database at {p}")
    conn = sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro", uri=True, timeout=10.0)
    try:
        version = conn.execute("PRAGMA user_version").fetchone()[0]
    except sqlite3.DatabaseError as exc:
        conn.close()
        raise ValueError(f"{p} is not a sessions database ({exc})") from exc
    if version not in READABLE_VERSIONS:
        conn.close()
        raise ValueError(f"{p} is not a sessions database of schema version "
                         f"{'/'.join(map(str, sorted(READABLE_VERSIONS)))} "
                         f"(user_version {version})")
    return conn


def _loads(text: str | None) -> Any:
    return None if text is None else json.loads(text)


_SESSION_SQL: Final = """
SELECT s.id, s.started_utc, s.ended_utc, s.config_json,
    (SELECT COUNT(*) FROM telemetry WHERE session_id = s.id),
    (SELECT COUNT(*) FROM events WHERE session_id = s.id),
    (SELECT COUNT(*) FROM audit WHERE session_id = s.id),
    (SELECT MIN(t_s) FROM telemetry WHERE session_id = s.id),
    (SELECT MAX(t_s) FROM telemetry WHERE session_id = s.id),
    (SELECT COUNT(*) FROM telemetry WHERE session_id = s.id AND laser = 'emitting'),
    (SELECT COUNT(*) FROM events WHERE session_id = s.id AND kind = 'fault')
FROM sessions s
"""


def _session_summary(row: tuple[Any, ...]) -> dict[str, Any]:
    sid, started, ended, config_json, n_tel, n_evt, n_aud, t_min, t_max, n_emit, n_fault = row
    try:
        config = json.loads(config_json)
        mode = config.get("mode") if isinstance(config, dict) else None
    except (TypeError, ValueError):
        mode = None
    return {
        "id": sid, "started_utc": started, "ended_utc": ended,
        "n_telemetry": n_tel, "n_events": n_evt, "n_audit": n_aud,
        "duration_s": None if t_min is None else float(t_max - t_min),
        "mode": mode,
        # rows emitting x the mean row period (the loop records one row per period)
        "emission_s": 0.0 if not n_emit or n_tel < 2 else float(
            n_emit * (t_max - t_min) / (n_tel - 1)),
        "n_faults": n_fault,
    }


def _require_session(conn: sqlite3.Connection, session_id: int) -> None:
    if conn.execute("SELECT 1 FROM sessions WHERE id = ?", (session_id,)).fetchone() is None:
        raise KeyError(f"no session {session_id}")


def list_sessions(path: str | Path) -> list[dict[str, Any]]:
    """All sessions, newest first.

    Parameters
    ----------
    path : str or pathlib.Path
        The database.

    Returns
    -------
    list of dict
        ``id``, ``started_utc``, ``ended_utc`` (None while open, or after a crash),
        ``n_telemetry``, ``n_events``, ``n_audit``, ``duration_s`` (span of the telemetry
        ``t_s``; None without telemetry), ``mode`` (from the config; None if absent),
        ``emission_s`` (rows with the laser emitting times the mean row period) and
        ``n_faults`` (fault events).

    Raises
    ------
    FileNotFoundError
        When there is no database at ``path``.
    ValueError
        When the file is not a sessions database.
    """
    conn = _connect_ro(path)
    try:
        rows = conn.execute(_SESSION_SQL + " ORDER BY s.id DESC").fetchall()
    finally:
        conn.close()
    return [_session_summary(r) for r in rows]


def session_info(path: str | Path, session_id: int) -> dict[str, Any]:
    """One session: the :func:`list_sessions` fields plus its ``config``, ``calibration``
    and ``meta`` (decoded JSON).

    Parameters
    ----------
    path : str or pathlib.Path
        The database.
    session_id : int
        The session.

    Returns
    -------
    dict

    Raises
    ------
    KeyError
        When there is no such session.
    """
    conn = _connect_ro(path)
    try:
        row = conn.execute(_SESSION_SQL + " WHERE s.id = ?", (session_id,)).fetchone()
        if row is None:
            raise KeyError(f"no session {session_id}")
        blobs = conn.execute("SELECT config_json, calibration_json, meta_json FROM sessions "
                             "WHERE id = ?", (session_id,)).fetchone()
    finally:
        conn.close()
    info = _session_summary(row)
    info.update(config=_loads(blobs[0]), calibration=_loads(blobs[1]), meta=_loads(blobs[2]))
    return info


_SELECT_TELEMETRY: Final = (
    f"SELECT {', '.join(TELEMETRY_COLUMNS)} FROM telemetry WHERE session_id = ? "
    "ORDER BY t_s, id"  # the (session_id, t_s) index order: no sort step
)


def iter_telemetry_csv(path: str | Path, session_id: int, *, chunk_rows: int = 5000
                       ) -> Iterator[str]:
    """A session's telemetry as CSV text, in chunks (for streaming a download).

    The session is checked when this function is called, so an unknown session raises
    before anything is yielded (a web handler can answer 404 instead of a broken stream).

    Parameters
    ----------
    path : str or pathlib.Path
        The database.
    session_id : int
        The session.
    chunk_rows : int
        Rows per yielded string.

    Returns
    -------
    Iterator[str]
        First the header line (:data:`TELEMETRY_COLUMNS`), then chunks of ``\\r\\n``-ended
        rows in loop-time order; NULL is written as an empty field, floats exactly
        (``repr``).

    Raises
    ------
    KeyError
        When there is no such session (raised by the call itself).
    """
    if chunk_rows < 1:
        raise ValueError("chunk_rows must be >= 1")
    conn = _connect_ro(path)
    try:
        _require_session(conn, session_id)
    except BaseException:
        conn.close()
        raise
    return _csv_chunks(conn, session_id, chunk_rows)


def _csv_chunks(conn: sqlite3.Connection, session_id: int, chunk_rows: int) -> Iterator[str]:
    try:
        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow(TELEMETRY_COLUMNS)
        yield buf.getvalue()
        cur = conn.execute(_SELECT_TELEMETRY, (session_id,))
        while rows := cur.fetchmany(chunk_rows):
            buf.seek(0)
            buf.truncate()
            writer.writerows(rows)
            yield buf.getvalue()
    finally:
        conn.close()


def telemetry_arrays(path: str | Path, session_id: int) -> dict[str, np.ndarray]:
    """A session's telemetry as one array per column, in loop-time order.

    Parameters
    ----------
    path : str or pathlib.Path
        The database.
    session_id : int
        The session.

    Returns
    -------
    dict of str to numpy.ndarray
        Keys :data:`TELEMETRY_COLUMNS`. Numeric columns are float64 with NaN for NULL
        (``iteration``: int64); ``state``, ``mode``, ``laser``, ``faults`` and ``event``
        are object arrays of str (``event``: None where there was none).

    Raises
    ------
    KeyError
        When there is no such session.
    """
    conn = _connect_ro(path)
    try:
        _require_session(conn, session_id)
        rows = conn.execute(_SELECT_TELEMETRY, (session_id,)).fetchall()
    finally:
        conn.close()
    columns = list(zip(*rows, strict=True)) if rows else [()] * len(TELEMETRY_COLUMNS)
    out: dict[str, np.ndarray] = {}
    for name, values in zip(TELEMETRY_COLUMNS, columns, strict=True):
        if name in _TEXT_COLUMNS:
            arr = np.empty(len(values), dtype=object)
            arr[:] = values
        elif name in _INT_COLUMNS:
            arr = np.array(values, dtype=np.int64)
        else:
            arr = np.array(values, dtype=np.float64)  # None -> NaN
        out[name] = arr
    return out


def events(path: str | Path, session_id: int | None) -> list[dict[str, Any]]:
    """A session's events, oldest first.

    Parameters
    ----------
    path : str or pathlib.Path
        The database.
    session_id : int or None
        The session; None for the events logged while no session was open.

    Returns
    -------
    list of dict
        ``id``, ``session_id``, ``t_utc``, ``t_s`` (loop time, may be None), ``kind``,
        ``code``, ``detail``.

    Raises
    ------
    KeyError
        When there is no such session.
    """
    conn = _connect_ro(path)
    try:
        if session_id is not None:
            _require_session(conn, session_id)
        rows = conn.execute("SELECT id, session_id, t_utc, t_s, kind, code, detail FROM events "
                            "WHERE session_id IS ? ORDER BY id", (session_id,)).fetchall()
    finally:
        conn.close()
    keys = ("id", "session_id", "t_utc", "t_s", "kind", "code", "detail")
    return [dict(zip(keys, r, strict=True)) for r in rows]


def audit_log(path: str | Path, session_id: int | None, *, limit: int | None = 1000
              ) -> list[dict[str, Any]]:
    """A session's audit rows, newest first.

    Parameters
    ----------
    path : str or pathlib.Path
        The database.
    session_id : int or None
        The session; None for the rows logged while no session was open.
    limit : int or None
        At most this many (the newest); None for all.

    Returns
    -------
    list of dict
        ``id``, ``session_id``, ``t_utc``, ``client``, ``command``, ``args`` (decoded JSON),
        ``ok`` (bool), ``status``, ``result``.

    Raises
    ------
    KeyError
        When there is no such session.
    """
    conn = _connect_ro(path)
    try:
        if session_id is not None:
            _require_session(conn, session_id)
        rows = conn.execute(
            "SELECT id, session_id, t_utc, client, command, args_json, ok, status, result "
            "FROM audit WHERE session_id IS ? ORDER BY id DESC LIMIT ?",
            (session_id, -1 if limit is None else int(limit))).fetchall()
    finally:
        conn.close()
    return [{"id": r[0], "session_id": r[1], "t_utc": r[2], "client": r[3], "command": r[4],
             "args": _loads(r[5]), "ok": bool(r[6]), "status": r[7], "result": r[8]}
            for r in rows]
