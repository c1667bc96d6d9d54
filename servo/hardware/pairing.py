"""Pair the frames of one or two :class:`~servo.devices.Camera` into a
:class:`~servo.devices.CameraSet` by timestamp.

One reader thread per camera calls ``camera.read(timeout)`` in a loop and hands each new frame
to the pairing, under one short lock; :meth:`PairedCameras.grab` only copies the newest pair
out, so it never waits on a device.

Pairing (stereo): a new frame of one camera is paired with the pending frame of the other
camera nearest in time when their stamps differ by at most ``max_skew_s``. A frame that can no
longer be paired (the other camera has delivered a frame more than ``max_skew_s`` newer than it)
leaves the pending queue and counts as *late* for its own camera: its mate came more than
``max_skew_s`` apart, or was lost (the other camera then also counts it in *dropped*). While the
other camera is silent nothing is counted late: its frames just age.

Counters per camera (:class:`~servo.devices.CameraStats`): ``frames`` received by the reader;
``dropped`` = the larger of the gaps in ``seq`` seen by the reader and the camera's own
``stats().dropped`` (two views of the same lost exposures, so they are not added); ``late`` as
above (mono: a frame whose interval to the previous one, with no ``seq`` gap, exceeds 1.5 times
the median recent interval); ``skew_s`` of the last pair (this camera minus the lead).
"""

from __future__ import annotations

import statistics
import threading
import time
from collections import deque
from collections.abc import Mapping

import numpy as np

from servo.devices import Camera, CameraStats, Frame
from servo.hardware._common import check_positive

__all__ = ["PairedCameras", "nominal_intrinsics"]

# Mono lateness: an interval this many times the median recent interval is late.
_MONO_LATE_FACTOR = 1.5
_MONO_INTERVALS = 16


def nominal_intrinsics(image_size_px: tuple[int, int]) -> np.ndarray:
    """A *nominal* ``K`` (3, 3) from the image size alone, for a camera with no calibration.

    Focal length = image width in px (a horizontal field of view of about 53 degrees), square
    pixels, principal point at the image centre ``((W - 1) / 2, (H - 1) / 2)`` (OpenCV's pixel
    convention). It is a placeholder that lets the mono law run, not a calibration: give the
    calibrated ``K`` wherever the mono law's accuracy matters.

    Parameters
    ----------
    image_size_px : (width, height) in px.
    """
    w, h = (int(v) for v in image_size_px)
    if w <= 0 or h <= 0:
        raise ValueError(f"image_size_px must be positive, got {image_size_px!r}")
    f_px = float(w)
    return np.array([[f_px, 0.0, (w - 1) / 2.0], [0.0, f_px, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def _check_k(name: str, k: np.ndarray) -> np.ndarray:
    k_arr = np.asarray(k, dtype=float)
    if k_arr.shape != (3, 3) or not np.all(np.isfinite(k_arr)):
        raise ValueError(f"intrinsics[{name!r}] must be a finite (3, 3) array, got shape "
                         f"{k_arr.shape}")
    if k_arr[0, 0] <= 0 or k_arr[1, 1] <= 0 or not np.allclose(k_arr[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"intrinsics[{name!r}] must have fx, fy > 0 and last row (0, 0, 1)")
    return k_arr


class PairedCameras:
    """A :class:`~servo.devices.CameraSet` over one or two cameras, frames paired by timestamp.

    Takes ownership of the cameras: :meth:`close` (and a failed construction) closes them.
    The constructor starts the readers and waits for the first pair, so :meth:`grab` always
    has frames to return.

    Parameters
    ----------
    cameras : name -> :class:`~servo.devices.Camera`, one or two of them; ``lead`` must be
        one of the names (the lead's stamp orders the pairs; skews are relative to it).
    intrinsics : name -> ``K`` (3, 3) in px; a camera not given gets
        :func:`nominal_intrinsics` of its image size (see :attr:`intrinsics_nominal`).
    max_skew_s : largest stamp difference (s) of a pair; > 0. Hardware-triggered cameras pair
        within a fraction of a millisecond; free-running ones need about half a frame period.
    lead : the lead camera's name.
    read_timeout_s : timeout of each ``camera.read`` call (s): how fast a reader notices
        :meth:`close`.
    start_timeout_s : how long the constructor waits for the first pair (s).
    pending_frames : unpaired frames kept per camera while waiting for a mate.

    Raises
    ------
    ValueError
        Bad arguments (named).
    RuntimeError
        A camera failed, or no pair came within ``start_timeout_s`` (the cameras are closed).
    """

    def __init__(self, cameras: Mapping[str, Camera], *,
                 intrinsics: Mapping[str, np.ndarray] | None = None, max_skew_s: float = 0.002,
                 lead: str = "left", read_timeout_s: float = 0.05, start_timeout_s: float = 5.0,
                 pending_frames: int = 16) -> None:
        if not isinstance(cameras, Mapping) or not 1 <= len(cameras) <= 2:
            raise ValueError("cameras must be a mapping of one or two name -> Camera")
        for name, cam in cameras.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"cameras: names must be non-empty strings, got {name!r}")
            if not isinstance(cam, Camera):
                raise ValueError(f"cameras[{name!r}] does not implement servo.devices.Camera")
        if lead not in cameras:
            raise ValueError(f"lead {lead!r} is not one of the cameras {sorted(cameras)}")
        self._max_skew_s = check_positive("max_skew_s", max_skew_s)
        self._read_timeout_s = check_positive("read_timeout_s", read_timeout_s)
        start_timeout_s = check_positive("start_timeout_s", start_timeout_s)
        if int(pending_frames) < 1:
            raise ValueError(f"pending_frames must be >= 1, got {pending_frames!r}")
        self._names = [lead] + [n for n in cameras if n != lead]
        self._cams = {n: cameras[n] for n in self._names}
        self._sizes = {n: tuple(int(v) for v in self._cams[n].image_size_px) for n in self._names}
        intrinsics = dict(intrinsics or {})
        unknown = set(intrinsics) - set(self._names)
        if unknown:
            raise ValueError(f"intrinsics: unknown cameras {sorted(unknown)}")
        self._k = {n: (_check_k(n, intrinsics[n]) if n in intrinsics
                       else nominal_intrinsics(self._sizes[n])) for n in self._names}
        self.intrinsics_nominal = {n: n not in intrinsics for n in self._names}
        """name -> True where ``K`` is the nominal one of :func:`nominal_intrinsics`."""

        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._pending: dict[str, deque[Frame]] = {
            n: deque(maxlen=int(pending_frames)) for n in self._names}
        self._newest_stamp_s: dict[str, float | None] = dict.fromkeys(self._names)
        self._last_seq: dict[str, int | None] = dict.fromkeys(self._names)
        self._frames = dict.fromkeys(self._names, 0)
        self._gaps = dict.fromkeys(self._names, 0)
        self._late = dict.fromkeys(self._names, 0)
        self._skew_s = dict.fromkeys(self._names, 0.0)
        self._errors: dict[str, str | None] = dict.fromkeys(self._names)
        self._intervals_s: deque[float] = deque(maxlen=_MONO_INTERVALS)
        self._pair: dict[str, Frame] | None = None
        self._stop = threading.Event()
        self._closed = False
        self._threads = [threading.Thread(target=self._reader, args=(n,), daemon=True,
                                          name=f"camera-reader-{n}") for n in self._names]
        for t in self._threads:
            t.start()
        try:
            self._wait_first_pair(start_timeout_s)
        except BaseException:
            self.close()
            raise

    # -- CameraSet ----------------------------------------------------------------------------

    @property
    def camera_names(self) -> list[str]:
        """The names, lead first."""
        return list(self._names)

    def image_size_px(self, camera: str) -> tuple[int, int]:
        """(width, height) of ``camera``'s frames in px."""
        return self._sizes[self._known(camera)]

    def intrinsics(self, camera: str) -> np.ndarray:
        """``K`` (3, 3) in px of ``camera`` (a copy)."""
        return self._k[self._known(camera)].copy()

    def grab(self) -> dict[str, Frame]:
        """The newest pair (name -> :class:`~servo.devices.Frame`); the same objects again when
        no newer pair came. Takes the lock only to copy references: returns in microseconds.

        Raises
        ------
        RuntimeError
            A camera's ``read`` raised; the message names the camera and carries its error.
        """
        with self._lock:
            for name in self._names:
                if self._errors[name] is not None:
                    raise RuntimeError(f"camera {name!r} failed: {self._errors[name]}")
            assert self._pair is not None  # the constructor waited for it
            return dict(self._pair)

    def frame_ages_s(self) -> dict[str, float]:
        """Age (s, ``time.monotonic()`` minus the stamp) of each frame :meth:`grab` returns.

        These are the ages of the frames the loop uses: when a camera stops delivering, its
        pair stops advancing and the ages grow (the loop's ``stale_frame``); :meth:`stats`'s
        ``frames`` shows which camera stopped.
        """
        now_s = time.monotonic()
        with self._lock:
            pair = dict(self._pair or {})
        return {n: now_s - pair[n].stamp_s for n in self._names if n in pair}

    def stats(self) -> dict[str, CameraStats]:
        """name -> :class:`~servo.devices.CameraStats` since the cameras were opened."""
        own = {}
        for name, cam in self._cams.items():
            try:
                own[name] = cam.stats()
            except Exception:  # a failed device's counters: the reader's view is still right
                own[name] = CameraStats()
        with self._lock:
            return {n: CameraStats(frames=self._frames[n],
                                   dropped=max(self._gaps[n], own[n].dropped),
                                   late=max(self._late[n], own[n].late),
                                   skew_s=self._skew_s[n]) for n in self._names}

    def close(self) -> None:
        """Stop the readers and close the cameras; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=self._read_timeout_s + 2.0)
        for cam in self._cams.values():
            try:
                cam.close()
            except Exception:  # closing the others matters more than one camera's complaint
                pass

    def __enter__(self) -> PairedCameras:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------------------

    def _known(self, camera: str) -> str:
        if camera not in self._cams:
            raise ValueError(f"camera {camera!r} is not one of {self._names}")
        return camera

    def _wait_first_pair(self, timeout_s: float) -> None:
        deadline_s = time.monotonic() + timeout_s
        with self._cond:
            while self._pair is None:
                for name in self._names:
                    if self._errors[name] is not None:
                        raise RuntimeError(f"camera {name!r} failed: {self._errors[name]}")
                left_s = deadline_s - time.monotonic()
                if left_s <= 0:
                    silent = [n for n in self._names if self._frames[n] == 0]
                    why = (f"no frame from {silent}" if silent
                           else f"no two frames within max_skew_s={self._max_skew_s} s")
                    raise RuntimeError(f"cameras: no frame pair within {timeout_s} s ({why})")
                self._cond.wait(left_s)

    def _reader(self, name: str) -> None:
        cam = self._cams[name]
        while not self._stop.is_set():
            t0_s = time.monotonic()
            try:
                frame = cam.read(self._read_timeout_s)
            except Exception as exc:  # kept for grab(): the loop turns it into internal_error
                with self._cond:
                    self._errors[name] = f"{type(exc).__name__}: {exc}"
                    self._cond.notify_all()
                return
            if frame is None:
                if time.monotonic() - t0_s < 1e-3:  # a camera that does not wait: do not spin
                    self._stop.wait(1e-3)
                continue
            with self._cond:
                self._on_frame(name, frame)
                self._cond.notify_all()

    def _on_frame(self, name: str, frame: Frame) -> None:
        """Count and pair one new frame (called with the lock held)."""
        last = self._last_seq[name]
        if last is not None and frame.seq <= last:
            return  # the same frame again (a camera slower than its reader)
        if last is not None:
            self._gaps[name] += frame.seq - last - 1
        self._last_seq[name] = frame.seq
        self._frames[name] += 1
        prev_stamp_s = self._newest_stamp_s[name]
        self._newest_stamp_s[name] = frame.stamp_s
        if len(self._names) == 1:
            self._mono(name, frame, prev_stamp_s, consecutive=last is not None
                       and frame.seq == last + 1)
            return
        other = self._names[1] if name == self._names[0] else self._names[0]
        skew = self._max_skew_s
        pend_o = self._pending[other]
        while pend_o and pend_o[0].stamp_s < frame.stamp_s - skew:
            pend_o.popleft()  # no later frame of ours can come close enough
            self._late[other] += 1
        mate = min(pend_o, key=lambda f: abs(f.stamp_s - frame.stamp_s), default=None)
        if mate is not None and abs(mate.stamp_s - frame.stamp_s) <= skew:
            while pend_o[0] is not mate:  # older than the chosen mate: left unpaired
                pend_o.popleft()
                self._late[other] += 1
            pend_o.popleft()
            self._set_pair({name: frame, other: mate})
        else:
            self._pending[name].append(frame)
        newest_o = self._newest_stamp_s[other]
        pend = self._pending[name]
        while newest_o is not None and pend and pend[0].stamp_s < newest_o - skew:
            pend.popleft()
            self._late[name] += 1

    def _set_pair(self, pair: dict[str, Frame]) -> None:
        lead = self._names[0]
        if self._pair is not None and pair[lead].stamp_s <= self._pair[lead].stamp_s:
            return  # an older pair completed late: keep the newer one
        self._pair = pair
        for n in self._names:
            self._skew_s[n] = pair[n].stamp_s - pair[lead].stamp_s

    def _mono(self, name: str, frame: Frame, prev_stamp_s: float | None, *,
              consecutive: bool) -> None:
        if prev_stamp_s is not None and consecutive:
            interval_s = frame.stamp_s - prev_stamp_s
            if (len(self._intervals_s) >= 4
                    and interval_s > _MONO_LATE_FACTOR * statistics.median(self._intervals_s)):
                self._late[name] += 1
            self._intervals_s.append(interval_s)
        self._pair = {name: frame}
        self._skew_s[name] = 0.0
