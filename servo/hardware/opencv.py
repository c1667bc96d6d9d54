"""OpenCV camera backends: a V4L2/UVC device through ``cv2.VideoCapture``, and a video file or
an image folder played at its own frame rate (demonstrations, tests).

Both implement :class:`servo.devices.Camera`. Colour frames are BGR (H, W, 3) uint8 (OpenCV's
order); grey images of a folder stay (H, W). Stamps are ``time.monotonic()`` seconds.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np

from servo.devices import CameraStats, Frame
from servo.hardware._common import StatsCounter, check_optional_positive, check_positive

__all__ = ["IMAGE_SUFFIXES", "FileCamera", "OpenCVCamera"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
"""The file names an image folder is made of (case-insensitive); others are ignored."""

_FOLDER_DEFAULT_FPS = 30.0


def _as_bgr_or_grey(image: np.ndarray) -> np.ndarray:
    """(H, W) stays grey; (H, W, 1) becomes (H, W); BGRA drops alpha."""
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


class FileCamera:
    """A video file or an image folder delivered as a camera at ``fps`` frames per second.

    Exposure ``k`` is due at ``t0 + k / fps`` (``t0``: the first :meth:`read`); :meth:`read`
    waits for the next due frame. A reader that falls behind skips the frames whose time has
    passed, as a real camera would: they count as ``dropped`` and ``seq`` jumps over them.
    ``seq`` counts exposures since opening (it keeps increasing across loops); ``stamp_s`` is
    ``time.monotonic()`` at delivery.

    Parameters
    ----------
    source : a video file (anything ``cv2.VideoCapture`` decodes) or a folder of images
        (:data:`IMAGE_SUFFIXES`, played in sorted name order, all of one size).
    fps : frame rate (Hz, > 0); default: the video's own rate, or 30 for a folder.
    loop : start again at the end; otherwise, once the last frame is delivered, :meth:`read`
        waits ``timeout_s`` and returns ``None`` for ever (a camera that stopped).

    Raises
    ------
    ValueError
        ``source`` missing, empty, unreadable or of mixed sizes; ``fps`` not > 0.
    """

    def __init__(self, source: str | Path, *, fps: float | None = None, loop: bool = True
                 ) -> None:
        self._source = Path(source)
        if not self._source.exists():
            raise ValueError(f"source {str(source)!r} does not exist")
        fps = check_optional_positive("fps", fps)
        self._loop = bool(loop)
        self._files: list[Path] | None = None
        self._cap: cv2.VideoCapture | None = None
        if self._source.is_dir():
            self._files = sorted(p for p in self._source.iterdir()
                                 if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._files:
                raise ValueError(f"source {str(source)!r}: no image ({', '.join(IMAGE_SUFFIXES)})")
            first = self._imread(self._files[0])
            self._fps = fps if fps is not None else _FOLDER_DEFAULT_FPS
        else:
            self._cap = self._open_video()
            ok, first = self._cap.read()
            if not ok or first is None:
                self._cap.release()
                raise ValueError(f"source {str(source)!r}: cannot decode a frame")
            first = _as_bgr_or_grey(first)
            file_fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
            if fps is None and not file_fps > 0:
                self._cap.release()
                raise ValueError(f"source {str(source)!r} reports no frame rate: give fps")
            self._fps = fps if fps is not None else file_fps
        self._size_px = (int(first.shape[1]), int(first.shape[0]))
        self._first: np.ndarray | None = first  # the decoded frame 0, not wasted
        self._index = 0          # next frame of the source to deliver
        self._seq = -1           # exposures since opening, last delivered
        self._t0_s: float | None = None
        self._ended = False
        self._closed = False
        self._stats = StatsCounter()

    # -- Camera ------------------------------------------------------------------------------

    @property
    def image_size_px(self) -> tuple[int, int]:
        """(width, height) in px."""
        return self._size_px

    @property
    def fps(self) -> float:
        """The delivery rate (Hz)."""
        return self._fps

    def read(self, timeout_s: float) -> Frame | None:
        """The next due frame, waiting at most ``timeout_s``; ``None`` when none is due by then
        (or the source ended)."""
        if self._closed:
            raise RuntimeError(f"camera {str(self._source)!r} is closed")
        timeout_s = max(0.0, float(timeout_s))
        if self._ended:
            time.sleep(timeout_s)
            return None
        now_s = time.monotonic()
        if self._t0_s is None:
            self._t0_s = now_s
        period_s = 1.0 / self._fps
        k = self._seq + 1                        # the next exposure
        due_s = self._t0_s + k * period_s
        if due_s > now_s:
            if due_s - now_s > timeout_s:
                time.sleep(timeout_s)
                return None
            time.sleep(due_s - now_s)
            now_s = time.monotonic()
        # The newest exposure whose time has come; the ones before it were missed.
        newest = max(k, int((now_s - self._t0_s) / period_s + 1e-9))
        skipped = newest - k
        image = self._advance(skipped)
        if image is None:
            self._ended = True
            return None
        self._seq = newest
        self._stats.add(frames=1, dropped=skipped)
        return Frame(image=image, stamp_s=time.monotonic(), seq=newest)

    def stats(self) -> CameraStats:
        return self._stats.snapshot()

    def close(self) -> None:
        """Release the file; safe to call twice."""
        self._closed = True
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    # -- internals ---------------------------------------------------------------------------

    def _open_video(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self._source))
        if not cap.isOpened():
            raise ValueError(f"source {str(self._source)!r}: not a video OpenCV can open")
        return cap

    def _imread(self, path: Path) -> np.ndarray:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise ValueError(f"source: cannot read image {str(path)!r}")
        image = _as_bgr_or_grey(image)
        size = getattr(self, "_size_px", None)
        if size is not None and (image.shape[1], image.shape[0]) != size:
            raise ValueError(f"source: {str(path)!r} is {image.shape[1]}x{image.shape[0]}, "
                             f"the folder's first image {size[0]}x{size[1]}")
        return image

    def _advance(self, skipped: int) -> np.ndarray | None:
        """Skip ``skipped`` frames of the source and return the next one (None at the end)."""
        if self._files is not None:
            n = len(self._files)
            index = self._index + skipped
            if index >= n and not self._loop:
                return None
            index %= n
            self._index = index + 1
            if index == 0 and self._first is not None:
                image, self._first = self._first, None
                return image
            return self._imread(self._files[index])
        assert self._cap is not None
        for _ in range(skipped + 1):
            if self._first is not None:  # frame 0 was decoded by the constructor
                image, self._first = self._first, None
                continue
            ok, image = self._cap.read()
            if not ok:
                if not self._loop or self._index == 0:
                    return None
                self._cap.release()
                self._cap = self._open_video()
                self._index = 0
                ok, image = self._cap.read()
                if not ok:
                    return None
            self._index += 1
        return _as_bgr_or_grey(image)


class OpenCVCamera:
    """A camera through ``cv2.VideoCapture``: a V4L2/UVC device by index or path.

    A grab thread reads the device continuously (``VideoCapture.read`` blocks and has no
    timeout) and keeps the newest frame; :meth:`read` waits for one not returned before.
    Frames the grab thread replaced before they were read count as ``dropped`` (``seq`` jumps).

    The requested ``width_px``, ``height_px``, ``fps`` and ``exposure_us`` are set where the
    driver allows; :attr:`settings` reports what the device *accepted* (read back after
    setting; the image size is the first frame's). Nothing is assumed to have worked.

    Stamps: V4L2 gives each buffer a kernel timestamp (``CAP_PROP_POS_MSEC``), normally on
    ``CLOCK_MONOTONIC``, the clock of ``time.monotonic()`` on Linux: it is used when it is
    plausible (not in the future, less than 1 s old); otherwise the stamp is the arrival time
    (:attr:`stamp_source` tells which).

    Parameters
    ----------
    device : a device index (``0`` for ``/dev/video0``) or a path (``/dev/video2``, or any
        source OpenCV opens with ``api``, e.g. a stream URL or a video file).
    width_px, height_px : requested frame size (both or neither).
    fps : requested frame rate (Hz).
    exposure_us : requested exposure (µs); switches auto exposure off. V4L2 counts
        ``exposure_absolute`` in 100 µs units, so the accepted value is a multiple of 100 µs.
    api : ``"v4l2"`` (default on an index or a ``/dev/`` path) or ``"any"`` (OpenCV chooses).
    open_timeout_s : how long to wait for the first frame (s).

    Raises
    ------
    ValueError
        Bad arguments (named), or a path that does not exist.
    RuntimeError
        The device cannot be opened or delivers no frame.
    """

    def __init__(self, device: int | str, *, width_px: int | None = None,
                 height_px: int | None = None, fps: float | None = None,
                 exposure_us: float | None = None, api: str | None = None,
                 open_timeout_s: float = 5.0) -> None:
        if isinstance(device, bool) or not isinstance(device, int | str):
            raise ValueError(f"device must be an index or a path, got {device!r}")
        if isinstance(device, int) and device < 0:
            raise ValueError(f"device index must be >= 0, got {device}")
        if isinstance(device, str) and device.startswith("/") and not Path(device).exists():
            raise ValueError(f"device {device!r} does not exist")
        if (width_px is None) != (height_px is None):
            raise ValueError("width_px and height_px: give both or neither")
        if width_px is not None:
            check_positive("width_px", width_px)
            check_positive("height_px", height_px)
        fps = check_optional_positive("fps", fps)
        exposure_us = check_optional_positive("exposure_us", exposure_us)
        open_timeout_s = check_positive("open_timeout_s", open_timeout_s)
        is_v4l2 = isinstance(device, int) or device.startswith("/dev/")
        api = api or ("v4l2" if is_v4l2 else "any")
        apis = {"v4l2": cv2.CAP_V4L2, "any": cv2.CAP_ANY}
        if api not in apis:
            raise ValueError(f"api must be one of {sorted(apis)}, got {api!r}")
        self._device = device
        self._cap = cv2.VideoCapture(device, apis[api])
        if not self._cap.isOpened():
            raise RuntimeError(f"device {device!r}: cv2.VideoCapture cannot open it ({api})")
        requested: dict[str, float | int | None] = {
            "width_px": width_px, "height_px": height_px, "fps": fps, "exposure_us": exposure_us}
        if width_px is not None:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(width_px))
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(height_px))
        if fps is not None:
            self._cap.set(cv2.CAP_PROP_FPS, fps)
        if exposure_us is not None:
            self._cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2: 1 = manual, 3 = auto
            self._cap.set(cv2.CAP_PROP_EXPOSURE, exposure_us / 100.0)
        self._requested = requested
        self._stats = StatsCounter()
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._returned_seq = -1
        self._error: str | None = None
        self._stop = threading.Event()
        self._seq = -1
        self.stamp_source = "arrival"
        """``"device"`` when the last stamp came from the V4L2 buffer, else ``"arrival"``."""
        self._thread = threading.Thread(target=self._grab_loop, daemon=True,
                                        name=f"opencv-grab-{device}")
        self._thread.start()
        deadline_s = time.monotonic() + open_timeout_s
        with self._cond:
            while self._latest is None and self._error is None:
                if not self._cond.wait(max(0.0, deadline_s - time.monotonic())):
                    break
            first, error = self._latest, self._error
        if first is None:
            self.close()
            raise RuntimeError(f"device {device!r}: no frame within {open_timeout_s} s"
                               + (f" ({error})" if error else ""))
        self._size_px = (int(first.image.shape[1]), int(first.image.shape[0]))
        exp = self._cap.get(cv2.CAP_PROP_EXPOSURE)
        self.settings: dict[str, dict[str, float | int | None]] = {
            "requested": requested,
            "accepted": {"width_px": self._size_px[0], "height_px": self._size_px[1],
                         "fps": float(self._cap.get(cv2.CAP_PROP_FPS)) or None,
                         "exposure_us": (float(exp) * 100.0
                                         if exposure_us is not None and exp > 0 else None)},
        }
        """``{"requested": {...}, "accepted": {...}}``: what was asked and what the device
        reports it uses (``None``: the driver does not say)."""

    @property
    def image_size_px(self) -> tuple[int, int]:
        """(width, height) in px of the frames actually delivered."""
        return self._size_px

    def read(self, timeout_s: float) -> Frame | None:
        """The newest frame not returned before, waiting at most ``timeout_s``.

        Raises RuntimeError once the device stopped delivering (unplugged, end of a video
        file); a frame it delivered before that and nobody read yet is returned first: it
        was captured before the failure, and the next call raises."""
        deadline_s = time.monotonic() + max(0.0, float(timeout_s))
        with self._cond:
            while True:
                if self._latest is not None and self._latest.seq > self._returned_seq:
                    self._returned_seq = self._latest.seq
                    return self._latest
                if self._error is not None:
                    raise RuntimeError(f"device {self._device!r}: {self._error}")
                left_s = deadline_s - time.monotonic()
                if left_s <= 0:
                    return None
                self._cond.wait(left_s)

    def stats(self) -> CameraStats:
        return self._stats.snapshot()

    def close(self) -> None:
        """Stop the grab thread and release the device; safe to call twice."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        if self._cap is not None:
            self._cap.release()

    def _grab_loop(self) -> None:
        while not self._stop.is_set():
            ok, image = self._cap.read()
            arrival_s = time.monotonic()
            if self._stop.is_set():
                return
            if not ok or image is None:
                with self._cond:
                    self._error = "the device delivered no frame (unplugged or stopped?)"
                    self._cond.notify_all()
                return
            stamp_s = arrival_s
            pos_ms = self._cap.get(cv2.CAP_PROP_POS_MSEC)
            if 0.0 < arrival_s - pos_ms / 1e3 < 1.0:
                stamp_s, self.stamp_source = pos_ms / 1e3, "device"
            else:
                self.stamp_source = "arrival"
            with self._cond:
                self._seq += 1
                if self._latest is not None and self._latest.seq > self._returned_seq:
                    self._stats.add(dropped=1)  # replaced before anyone read it
                self._latest = Frame(image=_as_bgr_or_grey(image), stamp_s=stamp_s,
                                     seq=self._seq)
                self._stats.add(frames=1)
                self._cond.notify_all()
