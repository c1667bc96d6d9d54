"""GenICam cameras (GigE Vision, USB3 Vision, any vendor) through Aravis, without a vendor SDK.

Needs Aravis's GObject introspection data and PyGObject, imported on first use:

- Debian: ``apt-get install gir1.2-aravis-0.8`` (``aravis-tools`` for ``arv-tool-0.8``);
- PyGObject in the project's environment: ``pip install "PyGObject<3.51"`` builds against
  ``libgirepository1.0-dev`` and ``libcairo2-dev`` (Debian 12's GLib 2.74: PyGObject 3.51 and
  later need ``girepository-2.0`` from GLib 2.80).

Aravis's fake camera (``fake=True``: interface ``Fake``, device ``Fake_1``) serves a test
pattern, for tests without hardware.

Stamps: each buffer's device timestamp (ns of the camera's clock; the fake camera uses the
host's wall clock) is mapped onto ``time.monotonic()`` by the smallest ``arrival - device
time`` over the last frames, plus half the exposure (the exposure's middle). ``seq`` follows
the buffer's frame ID (16-bit on GigE, unwrapped); a gap, a failed buffer and a frame replaced
by a newer one before it was read count as dropped.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

from servo.devices import CameraStats, Frame
from servo.hardware._common import StatsCounter, check_optional_positive, check_positive

__all__ = ["TRIGGERS", "AravisCamera", "aravis_module"]

TRIGGERS = ("free", "software", "hardware")
_OFFSET_WINDOW = 200
_FRAME_ID_WRAP = 0xFFFF


def aravis_module():
    """``gi.repository.Aravis`` 0.8, imported now; ``RuntimeError`` naming what to install."""
    try:
        import gi
    except ImportError as exc:
        raise RuntimeError('the aravis backend needs PyGObject: pip install "PyGObject<3.51" '
                           "(with libgirepository1.0-dev and libcairo2-dev) and Debian's "
                           "gir1.2-aravis-0.8") from exc
    try:
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ValueError, ImportError) as exc:
        raise RuntimeError("the aravis backend needs Aravis 0.8's introspection data: "
                           "apt-get install gir1.2-aravis-0.8") from exc
    return Aravis


class AravisCamera:
    """One GenICam camera through Aravis (:class:`servo.devices.Camera`).

    Parameters
    ----------
    device_id : Aravis's device id (``arv-tool-0.8`` lists them, e.g. ``Basler-21234567``);
        ``None``: the first camera found.
    fake : use Aravis's fake camera (no hardware).
    exposure_us : exposure time (µs).
    gain_db : gain (dB).
    width_px, height_px, offset_x_px, offset_y_px : region of interest (px).
    fps : free-run frame rate (Hz).
    trigger : ``free`` | ``software`` | ``hardware``.
    trigger_source : input line of a hardware trigger (``Line1``...).
    n_buffers : stream buffers queued to the driver.

    Raises
    ------
    ValueError
        Bad arguments (named).
    RuntimeError
        PyGObject/Aravis missing (what to install), or the camera cannot be opened.
    """

    def __init__(self, *, device_id: str | None = None, fake: bool = False,
                 exposure_us: float | None = None, gain_db: float | None = None,
                 width_px: int | None = None, height_px: int | None = None,
                 offset_x_px: int = 0, offset_y_px: int = 0, fps: float | None = None,
                 trigger: str = "free", trigger_source: str = "Line1",
                 n_buffers: int = 8) -> None:
        if trigger not in TRIGGERS:
            raise ValueError(f"trigger must be one of {TRIGGERS}, got {trigger!r}")
        if fake and device_id is not None:
            raise ValueError("device_id and fake: give one")
        exposure_us = check_optional_positive("exposure_us", exposure_us)
        fps = check_optional_positive("fps", fps)
        for name, v in (("width_px", width_px), ("height_px", height_px)):
            if v is not None:
                check_positive(name, v)
        for name, v in (("offset_x_px", offset_x_px), ("offset_y_px", offset_y_px)):
            if int(v) < 0:
                raise ValueError(f"{name} must be >= 0, got {v!r}")
        if int(n_buffers) < 2:
            raise ValueError(f"n_buffers must be >= 2, got {n_buffers!r}")
        aravis = aravis_module()
        self._arv = aravis
        if fake:
            aravis.enable_interface("Fake")
            device_id = "Fake_1"
        try:
            self._cam = aravis.Camera.new(device_id)
        except Exception as exc:
            raise RuntimeError(f"aravis: cannot open {device_id or 'the first camera'}: {exc}"
                               ) from exc
        self.device_name = f"{self._cam.get_vendor_name()} {self._cam.get_model_name()} " \
                           f"({self._cam.get_device_serial_number()})"
        cam = self._cam
        try:
            if width_px is not None or height_px is not None:
                _, _, w0, h0 = cam.get_region()
                cam.set_region(int(offset_x_px), int(offset_y_px), int(width_px or w0),
                               int(height_px or h0))
            if exposure_us is not None:
                cam.set_exposure_time_auto(aravis.Auto.OFF)
                cam.set_exposure_time(exposure_us)
            if gain_db is not None:
                cam.set_gain_auto(aravis.Auto.OFF)
                cam.set_gain(float(gain_db))
            if trigger == "free":
                cam.clear_triggers()
                if fps is not None:
                    cam.set_frame_rate(fps)
            elif trigger == "software":
                cam.set_trigger("Software")
            else:
                cam.set_trigger(trigger_source)
            x, y, w, h = cam.get_region()
            self.settings = {"region_px": (x, y, w, h), "exposure_us": cam.get_exposure_time(),
                             "gain_db": cam.get_gain(), "fps": cam.get_frame_rate(),
                             "trigger": trigger, "pixel_format": cam.get_pixel_format_as_string()}
            """What the camera reports it uses, read back after setting."""
            self._size_px = (int(w), int(h))
            self._exposure_s = float(cam.get_exposure_time()) * 1e-6
            self._stream = cam.create_stream(None, None)
            payload = cam.get_payload()
            for _ in range(int(n_buffers)):
                self._stream.push_buffer(aravis.Buffer.new_allocate(payload))
            cam.set_acquisition_mode(aravis.AcquisitionMode.CONTINUOUS)
            cam.start_acquisition()
        except Exception as exc:
            if isinstance(exc, ValueError | RuntimeError):
                raise
            raise RuntimeError(f"{self.device_name}: {exc}") from exc
        self._trigger = trigger
        self._lock = threading.Lock()
        self._stats = StatsCounter()
        self._offsets_s: deque[float] = deque(maxlen=_OFFSET_WINDOW)
        self._last_id: int | None = None
        self._seq = -1
        self._closed = False

    @property
    def image_size_px(self) -> tuple[int, int]:
        """(width, height) in px."""
        return self._size_px

    def read(self, timeout_s: float) -> Frame | None:
        """The newest frame not returned before, waiting at most ``timeout_s``."""
        with self._lock:
            if self._closed:
                raise RuntimeError(f"{self.device_name}: closed")
            try:
                if self._trigger == "software":
                    self._cam.software_trigger()
                buf = self._stream.timeout_pop_buffer(max(0, int(float(timeout_s) * 1e6)))
                if buf is None:
                    return None
                newest = [buf]
                while (more := self._stream.try_pop_buffer()) is not None:
                    newest.append(more)  # queued while nobody read: keep the newest
                frame = None
                for b in newest:
                    f = self._convert(b)
                    if f is not None:
                        if frame is not None:
                            self._stats.add(dropped=1)
                        frame = f
                    self._stream.push_buffer(b)
                return frame
            except Exception as exc:
                if isinstance(exc, RuntimeError):
                    raise
                raise RuntimeError(f"{self.device_name}: {type(exc).__name__}: {exc}") from exc

    def stats(self) -> CameraStats:
        return self._stats.snapshot()

    def close(self) -> None:
        """Stop acquisition and release the camera; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._cam.stop_acquisition()
            finally:
                self._stream = None
                self._cam = None

    def _convert(self, buf) -> Frame | None:
        arrival_s = time.monotonic()
        frame_id = int(buf.get_frame_id())
        delta = 1
        if self._last_id is not None:
            delta = frame_id - self._last_id
            if delta <= 0:  # a 16-bit frame ID wrapped (GigE skips 0), or the camera restarted
                delta = (frame_id + _FRAME_ID_WRAP - self._last_id
                         if self._last_id > _FRAME_ID_WRAP // 2 else 1)
        self._last_id = frame_id
        self._seq += delta
        self._stats.add(dropped=delta - 1)
        if buf.get_status() != self._arv.BufferStatus.SUCCESS:
            self._stats.add(dropped=1)
            return None
        w, h = int(buf.get_image_width()), int(buf.get_image_height())
        data = np.frombuffer(buf.get_data(), dtype=np.uint8)
        bits = (int(buf.get_image_pixel_format()) >> 16) & 0xFF  # PFNC: bits per pixel
        if bits == 8 and data.size == w * h:
            image = data.reshape(h, w).copy()
        elif bits == 16 and data.size == 2 * w * h:
            image = data.view(np.uint16).reshape(h, w).copy()
        elif bits == 24 and data.size == 3 * w * h:
            image = data.reshape(h, w, 3).copy()  # the pixel format says RGB or BGR
        else:
            raise RuntimeError(f"{self.device_name}: unsupported pixel format "
                               f"{hex(int(buf.get_image_pixel_format()))}")
        device_s = int(buf.get_timestamp()) * 1e-9
        if device_s > 0:
            self._offsets_s.append(arrival_s - device_s)
            stamp_s = device_s + min(self._offsets_s) - 0.5 * self._exposure_s
        else:
            stamp_s = arrival_s
        self._stats.add(frames=1)
        return Frame(image=image, stamp_s=stamp_s, seq=self._seq)
