"""The web panes' JPEG frames, encoded in their own thread, and the rate meters.

:class:`JpegEncoder` encodes the latest camera frames at the camera rate (never the loop's
business: the loop only publishes its frames) and lets MJPEG streams wait for the next one.
:class:`RateMeter` counts events per second (loop steps, encoded frames).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import cv2
import numpy as np

__all__ = ["JpegEncoder", "RateMeter"]


class RateMeter:
    """Events per second, refreshed every ``window_s`` (loop rate, frame rate).

    Parameters
    ----------
    window_s : float
        The averaging window (s); ``hz`` is 0 until the first window has passed.
    """

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self.hz = 0.0
        self._t0 = time.perf_counter()
        self._n = 0

    def tick(self, now: float) -> None:
        """One event at ``now`` (``time.perf_counter()`` seconds)."""
        self._n += 1
        if now - self._t0 >= self.window_s:
            self.hz = self._n / (now - self._t0)
            self._t0, self._n = now, 0


class JpegEncoder:
    """A thread JPEG-encoding ``source()``'s frames (camera -> BGR image) ``fps`` times a
    second.

    Parameters
    ----------
    source : callable
        Returns the latest frames (a dict the encoder may keep), or ``(frames, stamps)``
        with their exposure times (camera -> s, the bench clock: what :meth:`shown_s`
        reports); called from the thread.
    fps : float
        Encoding rate (Hz).
    quality : int
        JPEG quality (0-100).
    """

    def __init__(self, source: Callable[[], dict[str, np.ndarray] | tuple[dict, dict]], *,
                 fps: float, quality: int) -> None:
        self._source = source
        self._shown: dict[str, float] = {}
        self.fps = fps
        self.quality = quality
        self.seq = 0  #: incremented at every encoded set of frames
        self._jpeg: dict[str, bytes] = {}
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self._rate = RateMeter(1.0)
        self._thread: threading.Thread | None = None

    @property
    def hz(self) -> float:
        """Frames encoded per second (measured)."""
        return self._rate.hz

    def start(self) -> None:
        """Start the thread (named ``frames``)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="frames", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread and wake every waiting stream."""
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            self._thread = None

    def shown_s(self, camera: str) -> float | None:
        """The exposure time of ``camera``'s last encoded frame: what a page watching the
        stream shows (None before the first, or when the source gives no stamps)."""
        with self._cv:
            return self._shown.get(camera)

    def latest(self, camera: str) -> bytes | None:
        """The last JPEG of ``camera`` (None before the first)."""
        with self._cv:
            return self._jpeg.get(camera)

    def wait(self, camera: str, after_seq: int, timeout_s: float = 1.0
             ) -> tuple[int, bytes | None]:
        """Block until a frame newer than ``after_seq`` (for MJPEG streams), the stop, or
        ``timeout_s``; returns the sequence number and ``camera``'s JPEG."""
        with self._cv:
            self._cv.wait_for(lambda: self.seq > after_seq or self._stop.is_set(),
                              timeout=timeout_s)
            return self.seq, self._jpeg.get(camera)

    def _run(self) -> None:
        interval = 1.0 / self.fps
        params = [int(cv2.IMWRITE_JPEG_QUALITY), int(self.quality)]
        t_next = time.perf_counter()
        while not self._stop.is_set():
            frames, stamps = self._source(), {}
            if isinstance(frames, tuple):
                frames, stamps = frames
            jpeg = {}
            for c, img in frames.items():
                ok, buf = cv2.imencode(".jpg", img, params)
                if ok:
                    jpeg[c] = buf.tobytes()
            with self._cv:
                self._jpeg = jpeg
                self._shown = {c: t for c, t in stamps.items() if c in jpeg}
                self.seq += 1
                self._cv.notify_all()
            self._rate.tick(time.perf_counter())
            t_next += interval
            time.sleep(max(0.0, t_next - time.perf_counter()))
            if time.perf_counter() - t_next > 5 * interval:
                t_next = time.perf_counter()
