"""Camera images of a recorded session: image streams beside the SQLite file.

An :class:`ImageRecorder` samples the console's latest frames (default 10 frames/s per
camera, or every N-th camera frame) and writes them, in its own thread behind a bounded
queue (the loop never waits; frames that find it full are dropped and counted), to
``<db dir>/<db name>-images/<session id>/<camera>-<segment>.mjpeg``: each frame is one complete
JPEG (or PNG) file appended to the segment, written and flushed by this module. Every stored
frame gets a row in the database's ``frames`` table (loop time ``t_s``, loop ``iteration``,
per-camera ``frame_index``, segment, byte ``offset`` and ``nbytes`` in the segment), every
segment file a row in ``image_segments``: images and telemetry line up on ``iteration``,
and any frame is read back without decoding the others (seek, replay, export).

Codecs (measured on this project's 2-core machine, 640x480 BGR frames of the simulated
bench, which carry sensor noise): ``jpeg`` (default, quality 90: about 8 ms and 36 kB a
frame, mean error 1.8 grey levels, max 32 on the noise) and ``png`` (lossless: 350 ms and
490 kB a frame: far too slow for two cameras at 10 frames/s here; for a faster machine
or a low rate). FFmpeg's FFV1 through :class:`cv2.VideoWriter` was measured too (94 ms a
frame) and rejected, as was letting :class:`cv2.VideoWriter` write the files: it reports
no write error (a full disk goes unnoticed) and buffers 256 kB (a crash loses ~17 frames).
A ``.mjpeg`` segment is a plain MJPEG stream: ``ffplay -f mjpeg FILE`` or VLC play it.

Crash safety: a frame's row is queued only once its bytes are written and flushed, and
rows are committed about once a second, so a ``kill -9`` loses at most the last second of
rows (their images stay in the file, unindexed). A row whose bytes are not all in the file
(power loss) is removed by :func:`recover`, which the next recorder runs at start.
Segments (``segment_s`` of wall-clock time each) keep files small and let :func:`prune` work.

Disk: :func:`prune` keeps the image folders of all sessions under a size and/or age limit,
oldest session first, never the running one (telemetry and the audit log stay in the
database: the audit is append-only). A write error (``ENOSPC``, ``EFBIG``, or less than
``min_free_bytes`` left before a segment starts) stops image recording: the segments are
closed, every frame already written stays indexed and readable, :attr:`ImageRecorder.error`
gives the reason and ``on_failure`` is called once.
"""

from __future__ import annotations

import errno
import logging
import os
import queue
import shutil
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final, Protocol

import cv2
import numpy as np

__all__ = ["CODECS", "ImageRecorder", "SegmentWriter", "StreamWriter", "cameras", "decode",
           "frame_counts", "frame_rows", "iter_images", "prune", "read_encoded", "recover",
           "segments", "session_dir", "sessions_root"]

log = logging.getLogger(__name__)

#: codec name -> (cv2.imencode extension, file suffix, encode parameters)
CODECS: Final = {"jpeg": (".jpg", ".mjpeg", (cv2.IMWRITE_JPEG_QUALITY, 90)),
                 "png": (".png", ".pngs", (cv2.IMWRITE_PNG_COMPRESSION, 1))}


def sessions_root(db_path: str | Path) -> Path:
    """The folder holding every session's images: ``<db dir>/<db name>-images`` (two
    databases in one folder do not share it)."""
    p = Path(db_path)
    return p.parent / f"{p.stem}-images"


def session_dir(db_path: str | Path, session_id: int) -> Path:
    """The folder of one session's images."""
    return sessions_root(db_path) / str(int(session_id))


def _now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="microseconds")


def _connect(db_path: str | Path) -> sqlite3.Connection:
    conn = sqlite3.connect(db_path, timeout=10.0, isolation_level=None,
                           check_same_thread=False)
    conn.execute("PRAGMA synchronous=NORMAL")
    return conn


class SegmentWriter(Protocol):
    """What :class:`ImageRecorder` writes a segment through (:class:`StreamWriter`; tests
    inject failing ones). ``write`` returns the frame's ``(offset, nbytes)``."""

    def write(self, image: np.ndarray) -> tuple[int, int]: ...
    def release(self) -> None: ...


class StreamWriter:
    """Encoded frames appended to one file, each flushed to the OS at once (a crash of the
    process loses nothing written). OSError (ENOSPC, EFBIG, ...) propagates."""

    def __init__(self, path: Path, codec: str) -> None:
        self.ext, _, params = CODECS[codec]
        self.params = list(params)
        self.path = path
        self._f = open(path, "xb")  # noqa: SIM115 (closed in release)
        self._offset = 0

    def write(self, image: np.ndarray) -> tuple[int, int]:
        ok, buf = cv2.imencode(self.ext, image, self.params)
        if not ok:
            raise ValueError(f"cannot encode a {image.shape} {image.dtype} image")
        data = buf.tobytes()
        offset = self._offset
        try:
            self._f.write(data)
            self._f.flush()
        except OSError:
            self._offset = self._f.tell() if not self._f.closed else offset
            raise
        self._offset += len(data)
        return offset, len(data)

    def release(self) -> None:
        try:
            self._f.close()
        except OSError:  # the buffer could not be written: already reported by write
            pass


WriterFactory = Callable[[Path, str], SegmentWriter]


@dataclass
class _Segment:
    camera: str
    index: int
    path: Path
    writer: SegmentWriter
    t0_s: float
    n: int = 0


def _to_uint8(image: np.ndarray) -> np.ndarray:
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        return (image >> 8).astype(np.uint8)
    return np.clip(np.asarray(image, float) * (255.0 if image.max() <= 1.0 else 1.0),
                   0, 255).astype(np.uint8)


class ImageRecorder:
    """Record the cameras' images of one session (see the module docstring).

    Parameters
    ----------
    db_path : the sessions database (its ``frames`` / ``image_segments`` tables must exist:
        open it with a :class:`servo.recording.SessionRecorder` first).
    session_id : the running session.
    source : returns ``(frames, telemetry)``: the latest image per camera and the loop
        record of the same step (``t_s`` and ``iteration`` are used), or ``(.., None)``.
    fps : images per second per camera (ignored with ``every_n``).
    every_n : store every N-th new camera frame instead (the source is polled at 200 Hz).
    codec : ``"jpeg"`` or ``"png"`` (:data:`CODECS`).
    segment_s : wall-clock seconds per segment file.
    max_queue : frames waiting for the writer; beyond it frames are dropped (counted).
    max_bytes, max_age_s : disk limits of all sessions' images (:func:`prune`), applied at
        start and after every segment.
    min_free_bytes : less free space than this on the images' file system is a full disk.
    on_failure : called once (from the writer thread) with the message when recording stops
        on an error.
    writer_factory : makes a :class:`SegmentWriter` (tests).
    """

    def __init__(self, db_path: str | Path, session_id: int, source: Callable[[], tuple[
            dict[str, np.ndarray], Any]], *, fps: float = 10.0, every_n: int | None = None,
            codec: str = "jpeg", segment_s: float = 5.0, max_queue: int = 16,
            max_bytes: int | None = None, max_age_s: float | None = None,
            min_free_bytes: int = 64 << 20, on_failure: Callable[[str], None] | None = None,
            writer_factory: WriterFactory | None = None) -> None:
        if codec not in CODECS:
            raise ValueError(f"codec must be one of {sorted(CODECS)}, got {codec!r}")
        if not (fps > 0 and np.isfinite(fps)):
            raise ValueError(f"fps must be positive, got {fps!r}")
        if every_n is not None and every_n < 1:
            raise ValueError(f"every_n must be >= 1, got {every_n!r}")
        self.db_path = Path(db_path)
        self.session_id = int(session_id)
        self.dir = session_dir(db_path, session_id)
        self.source = source
        self.fps = float(fps)
        self.every_n = every_n
        self.codec = codec
        self.segment_s = float(segment_s)
        self.max_bytes = max_bytes
        self.max_age_s = max_age_s
        self.min_free_bytes = int(min_free_bytes)
        self.on_failure = on_failure
        self._factory: WriterFactory = writer_factory or StreamWriter
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.dropped = 0
        self.written = 0
        self.error: str | None = None
        self._segments: dict[str, _Segment] = {}
        self._next_segment: dict[str, int] = {}
        self._frame_index: dict[str, int] = {}
        self._rows: list[tuple] = []
        self._last_commit = 0.0
        self._conn: sqlite3.Connection | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> ImageRecorder:
        if self.dir.is_dir() and any(self.dir.iterdir()):
            # Files of a session with this id in a database since deleted or replaced (ids
            # restart at 1): kept aside, never overwritten; prune removes them first.
            aside = self.dir.with_name(f"orphan-{self.session_id}-{time.time_ns()}")
            self.dir.rename(aside)
            log.warning("%s held images unknown to %s: moved to %s", self.dir, self.db_path,
                        aside)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._conn = _connect(self.db_path)
        recover(self.db_path, conn=self._conn, skip={self.session_id})
        self._prune()
        for target, name in ((self._sample, "image-sampler"), (self._write, "image-writer")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop sampling, write what is queued, close the segments. Idempotent."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout_s)
        self._threads.clear()
        if self._conn is not None:
            self._close_all()
            self._conn.close()
            self._conn = None

    @property
    def recording(self) -> bool:
        return bool(self._threads) and self.error is None and not self._stop.is_set()

    def status(self) -> dict:
        return {"dir": str(self.dir), "codec": self.codec, "fps": self.fps,
                "every_n": self.every_n, "written": self.written, "dropped": self.dropped,
                "error": self.error}

    # -- sampler thread (cheap: identity checks and one copy per stored frame) ---------------
    def _snapshot(self) -> tuple[dict[str, np.ndarray], Any]:
        """Frames and telemetry of the same loop step: re-read until the record did not
        change around the frames (the console publishes both together)."""
        for _ in range(10):
            frames, tel = self.source()
            _, tel2 = self.source()
            if tel2 is tel:
                return frames, tel
        return frames, tel2

    def _sample(self) -> None:
        period = 0.005 if self.every_n else 1.0 / self.fps
        last: dict[str, np.ndarray] = {}  # held: an id() of a freed array can come back
        seen: dict[str, int] = {}
        next_t = time.monotonic()
        while not self._stop.is_set() and self.error is None:
            try:
                frames, tel = self._snapshot()
                if tel is not None:
                    for cam, img in frames.items():
                        if last.get(cam) is img:
                            continue  # no new exposure since the last look
                        last[cam] = img
                        seen[cam] = seen.get(cam, 0) + 1
                        if self.every_n and (seen[cam] - 1) % self.every_n:
                            continue
                        try:
                            self._queue.put_nowait((cam, np.array(img, copy=True),
                                                    float(tel.t_s), int(tel.iteration)))
                        except queue.Full:
                            self.dropped += 1
            except Exception:  # never take the console down
                log.exception("image sampler failed")
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()

    # -- writer thread -----------------------------------------------------------------------
    def _write(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=0.2)
            except queue.Empty:
                if self._stop.is_set():
                    return
                self._maybe_commit()
                continue
            if self.error is not None:
                continue  # drain: recording stopped
            try:
                self._store(*item)
                self._maybe_commit()
            except OSError as exc:
                self._fail(exc)
            except Exception as exc:
                log.exception("image writer failed")
                self._fail(exc)

    def _store(self, cam: str, img: np.ndarray, t_s: float, iteration: int) -> None:
        img = _to_uint8(img)
        seg = self._segments.get(cam)
        now = time.monotonic()  # segments by wall time (the loop time may run slow)
        if seg is not None and now - seg.t0_s >= self.segment_s:
            self._close(seg)
            seg = None
            self._prune()
        if seg is None:
            self._check_space()
            seg = self._open(cam, now)
        offset, nbytes = seg.writer.write(img)
        idx = self._frame_index.get(cam, 0)
        self._frame_index[cam] = idx + 1
        self._rows.append((self.session_id, cam, idx, t_s, iteration, seg.index, seg.n,
                           offset, nbytes))
        seg.n += 1
        self.written += 1

    def _check_space(self) -> None:
        free = shutil.disk_usage(self.dir).free
        if free < self.min_free_bytes:
            raise OSError(errno.ENOSPC, f"{free >> 20} MB left (< {self.min_free_bytes >> 20} "
                          "MB reserve)", str(self.dir))

    def _open(self, cam: str, t0: float) -> _Segment:
        k = self._next_segment.get(cam, 0)
        self._next_segment[cam] = k + 1
        path = self.dir / f"{cam}-{k:04d}{CODECS[self.codec][1]}"
        writer = self._factory(path, self.codec)
        assert self._conn is not None
        self._conn.execute(
            "INSERT INTO image_segments (session_id, camera, segment, path, codec, "
            "started_utc) VALUES (?, ?, ?, ?, ?, ?)",
            (self.session_id, cam, k, str(path.relative_to(self.db_path.parent)), self.codec,
             _now_utc()))
        seg = _Segment(cam, k, path, writer, t0)
        self._segments[cam] = seg
        return seg

    def _maybe_commit(self, force: bool = False) -> None:
        now = time.monotonic()
        if self._rows and (force or now - self._last_commit >= 1.0):
            assert self._conn is not None
            rows, self._rows = self._rows, []
            self._conn.executemany(
                "INSERT INTO frames (session_id, camera, frame_index, t_s, iteration, "
                "segment, segment_frame, offset, nbytes) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                rows)
            self._last_commit = now

    def _close(self, seg: _Segment, state: str = "closed") -> None:
        self._segments.pop(seg.camera, None)
        try:
            seg.writer.release()
        except Exception:
            log.exception("closing %s failed", seg.path)
        self._maybe_commit(force=True)
        assert self._conn is not None
        self._conn.execute("UPDATE image_segments SET n_frames = ?, state = ? WHERE "
                           "session_id = ? AND camera = ? AND segment = ?",
                           (seg.n, state, self.session_id, seg.camera, seg.index))

    def _close_all(self) -> None:
        for seg in list(self._segments.values()):
            try:
                self._close(seg)
            except Exception:
                log.exception("closing image segment failed")
        if self._rows:
            try:
                self._maybe_commit(force=True)
            except Exception:
                log.exception("writing frame rows failed")

    def _fail(self, exc: BaseException) -> None:
        if self.error is not None:
            return
        reason = "disk full" if getattr(exc, "errno", None) in (errno.ENOSPC, errno.EFBIG) \
            else "write error"
        self.error = (f"image recording stopped ({reason}: {exc}); images up to "
                      f"t={self._rows[-1][3] if self._rows else 0:.1f} s are kept")
        log.error("%s", self.error)
        # Keep what the open segments hold: close them and index every frame written (the
        # frame that failed has no row; a row whose bytes are not all there is removed).
        for seg in list(self._segments.values()):
            try:
                self._close(seg, state="failed")
                _trim_segment(self._conn, self.db_path, self.session_id, seg.camera,
                              seg.index, "failed")
            except Exception:
                log.exception("closing image segment after a failure")
        if self.on_failure is not None:
            try:
                self.on_failure(self.error)
            except Exception:
                log.exception("image recording on_failure callback failed")

    def _prune(self) -> None:
        if self.max_bytes is None and self.max_age_s is None:
            return
        try:
            removed = prune(self.db_path, max_bytes=self.max_bytes, max_age_s=self.max_age_s,
                            keep={self.session_id}, conn=self._conn)
        except Exception:
            log.exception("pruning old session images failed")
            return
        for sid in removed:
            assert self._conn is not None
            self._conn.execute(
                "INSERT INTO events (session_id, t_utc, t_s, kind, code, detail) VALUES "
                "(?, ?, NULL, 'images', 'pruned', ?)",
                (self.session_id, _now_utc(), f"images of session {sid} removed (disk limit)"))


# -- crash recovery and disk limits ----------------------------------------------------------
def _trim_segment(conn: sqlite3.Connection | None, db_path: Path, session_id: int,
                  camera: str, segment: int, state: str) -> int:
    """Keep the frame rows whose bytes are all in the segment file; returns their number."""
    assert conn is not None
    row = conn.execute("SELECT path FROM image_segments WHERE session_id = ? AND camera = ? "
                       "AND segment = ?", (session_id, camera, segment)).fetchone()
    path = db_path.parent / row[0] if row else None
    size = path.stat().st_size if path is not None and path.is_file() else 0
    conn.execute("DELETE FROM frames WHERE session_id = ? AND camera = ? AND segment = ? AND "
                 "offset + nbytes > ?", (session_id, camera, segment, size))
    n = conn.execute("SELECT COUNT(*) FROM frames WHERE session_id = ? AND camera = ? AND "
                     "segment = ?", (session_id, camera, segment)).fetchone()[0]
    conn.execute("UPDATE image_segments SET n_frames = ?, state = ? WHERE session_id = ? AND "
                 "camera = ? AND segment = ?", (n, state, session_id, camera, segment))
    return n


def recover(db_path: str | Path, *, conn: sqlite3.Connection | None = None,
            skip: set[int] | frozenset[int] = frozenset()) -> list[tuple[int, str, int, int]]:
    """Finish the segments a crash left open: keep the rows of the frames whose bytes are
    in the file, mark them ``recovered``. Returns ``(session, camera, segment, frames
    kept)`` for each segment recovered."""
    own = conn is None
    c = conn or _connect(db_path)
    try:
        rows = c.execute("SELECT session_id, camera, segment FROM image_segments WHERE "
                         "state = 'open'").fetchall()
        out = []
        for sid, cam, seg in rows:
            if sid in skip:
                continue
            n = _trim_segment(c, Path(db_path), sid, cam, seg, "recovered")
            log.warning("recovered image segment %s/%s-%04d: %d frames readable", sid, cam,
                        seg, n)
            out.append((sid, cam, seg, n))
        return out
    finally:
        if own:
            c.close()


def _dir_bytes(path: Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += (Path(root) / f).stat().st_size
            except OSError:
                pass
    return total


def prune(db_path: str | Path, *, max_bytes: int | None = None,
          max_age_s: float | None = None, keep: set[int] | frozenset[int] = frozenset(),
          conn: sqlite3.Connection | None = None, now: float | None = None) -> list[int]:
    """Remove whole sessions' image folders, oldest session first, until all of them take
    at most ``max_bytes`` and none is older than ``max_age_s`` (by folder time); the
    sessions in ``keep`` are never removed. Their ``frames`` / ``image_segments`` rows are
    deleted too (telemetry, events and the audit stay). Returns the sessions removed."""
    root = sessions_root(db_path)
    if not root.is_dir():
        return []
    # orphan folders (images of a database since replaced) go first, then by session id
    dirs = sorted((int(p.name) if p.name.isdigit() else -1, p) for p in root.iterdir()
                  if p.is_dir() and (p.name.isdigit() or p.name.startswith("orphan-")))
    sizes = {p: _dir_bytes(p) for _, p in dirs}
    total = sum(sizes.values())
    now = time.time() if now is None else now
    removed = []
    for sid, p in dirs:
        if sid in keep:
            continue
        too_old = max_age_s is not None and now - p.stat().st_mtime > max_age_s
        too_big = max_bytes is not None and total > max_bytes
        if not (too_old or too_big):
            continue
        shutil.rmtree(p, ignore_errors=True)
        total -= sizes[p]
        if sid >= 0:
            removed.append(sid)
    if removed:
        own = conn is None
        c = conn or _connect(db_path)
        try:
            for sid in removed:
                c.execute("DELETE FROM frames WHERE session_id = ?", (sid,))
                c.execute("DELETE FROM image_segments WHERE session_id = ?", (sid,))
        finally:
            if own:
                c.close()
        log.info("removed the images of sessions %s (disk limit)", removed)
    return removed


# -- read side -------------------------------------------------------------------------------
def _ro(db_path: str | Path) -> sqlite3.Connection:
    from .recording import _connect_ro
    return _connect_ro(db_path)


def _has_tables(conn: sqlite3.Connection) -> bool:
    return conn.execute("SELECT 1 FROM sqlite_master WHERE name = 'frames'").fetchone() \
        is not None


def segments(db_path: str | Path, session_id: int) -> list[dict[str, Any]]:
    """A session's image segments (camera, segment, path, codec, n_frames, state)."""
    conn = _ro(db_path)
    try:
        if not _has_tables(conn):
            return []
        rows = conn.execute(
            "SELECT camera, segment, path, codec, n_frames, state FROM image_segments "
            "WHERE session_id = ? ORDER BY camera, segment", (session_id,)).fetchall()
    finally:
        conn.close()
    keys = ("camera", "segment", "path", "codec", "n_frames", "state")
    return [dict(zip(keys, r, strict=True)) for r in rows]


_FRAME_KEYS: Final = ("camera", "frame_index", "t_s", "iteration", "segment",
                      "segment_frame", "offset", "nbytes", "path", "codec")


def frame_rows(db_path: str | Path, session_id: int, camera: str | None = None
               ) -> list[dict[str, Any]]:
    """A session's stored frames (with their segment's ``path`` relative to the database's
    folder and ``codec``), per camera in frame order."""
    conn = _ro(db_path)
    try:
        if not _has_tables(conn):
            return []
        rows = conn.execute(
            "SELECT f.camera, f.frame_index, f.t_s, f.iteration, f.segment, f.segment_frame, "
            "f.offset, f.nbytes, s.path, s.codec FROM frames f JOIN image_segments s ON "
            "s.session_id = f.session_id AND s.camera = f.camera AND s.segment = f.segment "
            "WHERE f.session_id = ? AND (? IS NULL OR f.camera = ?) "
            "ORDER BY f.camera, f.frame_index", (session_id, camera, camera)).fetchall()
    finally:
        conn.close()
    return [dict(zip(_FRAME_KEYS, r, strict=True)) for r in rows]


def frame_counts(db_path: str | Path) -> dict[int, int]:
    """Stored frames per session (sessions without images are absent)."""
    conn = _ro(db_path)
    try:
        if not _has_tables(conn):
            return {}
        return dict(conn.execute("SELECT session_id, COUNT(*) FROM frames GROUP BY "
                                 "session_id").fetchall())
    finally:
        conn.close()


def cameras(db_path: str | Path, session_id: int) -> list[str]:
    """The cameras with stored images in a session."""
    return sorted({s["camera"] for s in segments(db_path, session_id)})


def read_encoded(db_path: str | Path, row: dict[str, Any]) -> bytes:
    """The encoded bytes (JPEG or PNG file) of one frame row."""
    with open(Path(db_path).parent / row["path"], "rb") as f:
        f.seek(row["offset"])
        data = f.read(row["nbytes"])
    if len(data) != row["nbytes"]:
        raise OSError(f"{row['path']}: frame {row['segment_frame']} is cut short")
    return data


def decode(data: bytes) -> np.ndarray:
    """An encoded frame as an image (BGR or grey, as recorded)."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("the frame does not decode")
    return img


def iter_images(db_path: str | Path, session_id: int, camera: str
                ) -> Iterator[tuple[dict[str, Any], np.ndarray]]:
    """``(frame row, image)`` for each stored frame of ``camera``, in order."""
    for row in frame_rows(db_path, session_id, camera):
        yield row, decode(read_encoded(db_path, row))
