"""Basler cameras through ``pypylon`` (BSD; its wheel bundles the pylon runtime).

``pip install pypylon``. ``pypylon`` is imported on first use (constructing a
:class:`PylonCamera`, or :func:`pylon_module`), never at module import.

Emulation
---------
pylon offers emulated cameras ("Basler Emulation", serials ``0815-0000``, ``0815-0001``, ...)
when the environment variable ``PYLON_CAMEMU`` holds their number. It **must be set before
pypylon is first imported** (Basler documents it as read when pylon initialises; the pypylon
26.10 here happens to read it again at each enumeration, which is not promised):
``PylonCamera(emulate=True)`` (or :func:`enable_emulation`) sets it before importing pypylon,
and refuses with a clear ``RuntimeError`` when pypylon was imported earlier without enough
emulated cameras. ``image_source`` (an image file or a folder) makes an emulated camera serve
those images (``ImageFileMode=On``, ``ImageFilename``, ``TestImageSelector=Off``); these nodes
cannot be written while grabbing, so they are set before grabbing starts.

Timestamps
----------
A Basler camera stamps each frame (``GrabResult.TimeStamp``) with its own clock at the start
of exposure: ticks of ``GevTimestampTickFrequency`` Hz on GigE cameras, nanoseconds on USB3
cameras. That clock is mapped onto the bench clock (``time.monotonic()``) by an offset, the
smallest ``arrival - camera time`` over the last frames (the fastest frame's arrival: the
end of its exposure plus the fastest transfer), and half the exposure is subtracted to give
the exposure's middle: ``stamp_s = TimeStamp / f + offset - exposure / 2``, late by the fastest
transfer time (the same for both cameras of a pair, so it cancels in the skew). The emulator
stamps nothing (0): its frames are stamped with their arrival time
(:attr:`PylonCamera.stamp_source` tells which).

Dropped frames: a failed grab result (incomplete, lost packets) counts as dropped; so does a
gap in the device's frame counter (``BlockID``), and images the grab engine skipped
(``GetNumberOfSkippedImages``). ``seq`` follows ``BlockID``, so a gap shows in ``seq`` too.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from servo.devices import CameraStats, Frame
from servo.hardware._common import StatsCounter, check_optional_positive, check_positive

__all__ = ["TRIGGERS", "PylonCamera", "enable_emulation", "list_devices", "pylon_module"]

TRIGGERS = ("free", "software", "hardware")
"""``free``: free run at ``fps`` (or as fast as the exposure allows); ``software``: each
:meth:`PylonCamera.read` (or :meth:`PylonCamera.trigger`) fires a software trigger;
``hardware``: the frame starts on an edge of ``trigger_source`` (``Line1``: one pulse wired
to both cameras exposes them together)."""

_INVALID_BLOCK_ID = 0xFFFFFFFFFFFFFFFF
_GIGE_BLOCK_ID_WRAP = 0xFFFF  # 16-bit block IDs (GigE without extended IDs) skip 0 on wrap
_OFFSET_WINDOW = 200          # frames over which the clock offset's minimum is taken


def enable_emulation(n_cameras: int = 2) -> None:
    """Ask pylon for ``n_cameras`` emulated cameras: sets ``PYLON_CAMEMU`` before pypylon is
    imported. Raises ``RuntimeError`` when pypylon is already imported with fewer."""
    if int(n_cameras) < 1:
        raise ValueError(f"n_cameras must be >= 1, got {n_cameras!r}")
    current = os.environ.get("PYLON_CAMEMU", "")
    if current.isdigit() and int(current) >= n_cameras:
        return
    # After pypylon's import this may be too late (checked when the camera is opened).
    os.environ["PYLON_CAMEMU"] = str(int(n_cameras))


def pylon_module():
    """``pypylon.pylon``, imported now; ``RuntimeError`` naming the package when missing."""
    try:
        from pypylon import pylon
    except ImportError as exc:
        raise RuntimeError("the pylon backend needs pypylon: pip install pypylon") from exc
    return pylon


def list_devices() -> list[dict[str, str]]:
    """The cameras pylon sees: ``[{"serial", "model", "class", "name"}, ...]``."""
    pylon = pylon_module()
    return [{"serial": d.GetSerialNumber(), "model": d.GetModelName(),
             "class": d.GetDeviceClass(), "name": d.GetFriendlyName()}
            for d in pylon.TlFactory.GetInstance().EnumerateDevices()]


class PylonCamera:
    """One Basler camera (:class:`servo.devices.Camera`).

    Parameters
    ----------
    serial : the camera's serial number; or
    index : the n-th camera pylon enumerates (default 0 when no serial is given; with
        ``emulate`` the n-th *emulated* camera).
    exposure_us : exposure time (µs); auto exposure off.
    gain_db : gain (dB); auto gain off.
    width_px, height_px, offset_x_px, offset_y_px : region of interest (px); with an
        ``image_source`` and no size, the size of its first image.
    fps : free-run frame rate (Hz; ``AcquisitionFrameRate``); ``None``: as fast as it goes.
    trigger : one of :data:`TRIGGERS`.
    trigger_source : the input line of a hardware trigger (``Line1``...).
    trigger_activation : ``RisingEdge`` (default), ``FallingEdge``...
    pixel_format : e.g. ``Mono8`` (default: the camera's); RGB formats are returned BGR,
        Bayer formats raw (H, W).
    emulate : use pylon's emulated cameras (sets ``PYLON_CAMEMU``, see the module doc).
    n_emulated : how many emulated cameras pylon offers (``PYLON_CAMEMU``).
    image_source : emulation only: an image file or folder the emulated camera serves.

    Raises
    ------
    ValueError
        Bad arguments, named (unknown trigger, missing image_source...).
    RuntimeError
        pypylon missing, no such camera, or a setting the camera refuses (named).
    """

    def __init__(self, *, serial: str | None = None, index: int | None = None,
                 exposure_us: float | None = None, gain_db: float | None = None,
                 width_px: int | None = None, height_px: int | None = None,
                 offset_x_px: int = 0, offset_y_px: int = 0, fps: float | None = None,
                 trigger: str = "free", trigger_source: str = "Line1",
                 trigger_activation: str = "RisingEdge", pixel_format: str | None = None,
                 emulate: bool = False, n_emulated: int = 2,
                 image_source: str | Path | None = None) -> None:
        if trigger not in TRIGGERS:
            raise ValueError(f"trigger must be one of {TRIGGERS}, got {trigger!r}")
        if serial is not None and index is not None:
            raise ValueError("serial and index: give one or neither")
        if index is not None and (isinstance(index, bool) or int(index) < 0):
            raise ValueError(f"index must be >= 0, got {index!r}")
        exposure_us = check_optional_positive("exposure_us", exposure_us)
        fps = check_optional_positive("fps", fps)
        for name, v in (("width_px", width_px), ("height_px", height_px)):
            if v is not None:
                check_positive(name, v)
        for name, v in (("offset_x_px", offset_x_px), ("offset_y_px", offset_y_px)):
            if int(v) < 0:
                raise ValueError(f"{name} must be >= 0, got {v!r}")
        if gain_db is not None and not np.isfinite(float(gain_db)):
            raise ValueError(f"gain_db must be finite, got {gain_db!r}")
        if image_source is not None:
            if not emulate:
                raise ValueError("image_source needs emulate=True (a real camera images light)")
            image_source = Path(image_source)
            if not image_source.exists():
                raise ValueError(f"image_source {str(image_source)!r} does not exist")
            if width_px is None and height_px is None:
                width_px, height_px = _first_image_size(image_source)
        if emulate:
            enable_emulation(n_emulated)
        pylon = pylon_module()
        self._pylon = pylon
        self._trigger = trigger
        self._exposure_us = exposure_us
        self._cam = self._open(pylon, serial=serial, index=index, emulate=emulate,
                               n_emulated=n_emulated)
        self.device_name = self._cam.GetDeviceInfo().GetFriendlyName()
        self.settings: dict[str, object] = {}
        """What the camera accepted (read back after writing), by node name."""
        try:
            self._configure(exposure_us=exposure_us, gain_db=gain_db, width_px=width_px,
                            height_px=height_px, offset_x_px=int(offset_x_px),
                            offset_y_px=int(offset_y_px), fps=fps, trigger=trigger,
                            trigger_source=trigger_source,
                            trigger_activation=trigger_activation, pixel_format=pixel_format,
                            image_source=image_source)
            self._tick_hz = self._tick_frequency_hz()
            self._size_px = (int(self._cam.Width.Value), int(self._cam.Height.Value))
            self._rgb = str(self._cam.PixelFormat.Value).startswith("RGB")
            self._cam.StartGrabbing(pylon.GrabStrategy_LatestImageOnly)
        except Exception:
            self._cam.Close()
            raise
        self._lock = threading.Lock()
        self._stats = StatsCounter()
        self._offsets_s: deque[float] = deque(maxlen=_OFFSET_WINDOW)
        self._last_block: int | None = None
        self._seq = -1
        self._closed = False
        self.stamp_source = "arrival"
        """``"camera"`` when the last stamp came from the camera's clock, else ``"arrival"``."""

    # -- Camera ------------------------------------------------------------------------------

    @property
    def image_size_px(self) -> tuple[int, int]:
        """(width, height) in px (the ROI)."""
        return self._size_px

    def trigger(self, timeout_s: float = 0.1) -> bool:
        """Fire one software trigger (``trigger="software"``); False when the camera was not
        ready within ``timeout_s``."""
        if self._trigger != "software":
            raise RuntimeError(f"{self.device_name}: trigger() needs trigger='software'")
        ms = max(1, int(timeout_s * 1e3))
        if not self._cam.WaitForFrameTriggerReady(ms, self._pylon.TimeoutHandling_Return):
            return False
        self._cam.ExecuteSoftwareTrigger()
        return True

    def read(self, timeout_s: float) -> Frame | None:
        """The newest frame not returned before, waiting at most ``timeout_s``; in software
        trigger mode it fires the trigger first."""
        pylon = self._pylon
        with self._lock:
            if self._closed:
                raise RuntimeError(f"{self.device_name}: closed")
            deadline_s = time.monotonic() + max(0.0, float(timeout_s))
            try:
                if self._trigger == "software":
                    self.trigger(timeout_s)
                while True:
                    ms = max(0, int((deadline_s - time.monotonic()) * 1e3))
                    res = self._cam.RetrieveResult(ms, pylon.TimeoutHandling_Return)
                    if res is None or not res.IsValid():
                        return None
                    try:
                        frame = self._convert(res)
                    finally:
                        res.Release()
                    if frame is not None:
                        return frame
                    if time.monotonic() >= deadline_s:
                        return None
            except Exception as exc:
                if isinstance(exc, RuntimeError | ValueError):
                    raise
                raise RuntimeError(f"{self.device_name}: {type(exc).__name__}: {exc}") from exc

    def stats(self) -> CameraStats:
        return self._stats.snapshot()

    def close(self) -> None:
        """Stop grabbing and close the device; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._cam.StopGrabbing()
            finally:
                self._cam.Close()

    # -- internals ---------------------------------------------------------------------------

    @staticmethod
    def _open(pylon, *, serial, index, emulate, n_emulated):
        tlf = pylon.TlFactory.GetInstance()
        devices = list(tlf.EnumerateDevices())
        if emulate:
            devices = [d for d in devices if d.GetDeviceClass() == "BaslerCamEmu"]
            if not devices:
                raise RuntimeError(
                    "pylon offers no emulated camera: PYLON_CAMEMU must be set before pypylon "
                    "is first imported (construct the camera, or call enable_emulation(), "
                    "before anything imports pypylon)")
        if serial is not None:
            chosen = [d for d in devices if d.GetSerialNumber() == str(serial)]
            if not chosen:
                seen = [d.GetSerialNumber() for d in devices]
                raise RuntimeError(f"serial {serial!r}: no such camera (pylon sees {seen})")
            info = chosen[0]
        else:
            i = 0 if index is None else int(index)
            if i >= len(devices):
                what = "emulated cameras" if emulate else "cameras"
                hint = (f" (PYLON_CAMEMU={os.environ.get('PYLON_CAMEMU')}, n_emulated="
                        f"{n_emulated})" if emulate else "")
                raise RuntimeError(f"index {i}: pylon sees {len(devices)} {what}{hint}")
            info = devices[i]
        try:
            cam = pylon.InstantCamera(tlf.CreateDevice(info))
            cam.Open()
        except Exception as exc:
            raise RuntimeError(f"{info.GetFriendlyName()}: cannot open ({exc})") from exc
        return cam

    def _node(self, *names: str):
        """The first of ``names`` the camera has (SFNC 1 and 2 name some nodes differently)."""
        from pypylon import genicam

        nodemap = self._cam.GetNodeMap()
        for name in names:
            node = nodemap.GetNode(name)
            if node is not None and genicam.IsAvailable(node):
                return name, node
        return None, None

    def _set(self, names: tuple[str, ...], value, *, what: str):
        """Write ``value`` to the first available node of ``names``; record the read-back."""
        from pypylon import genicam

        name, node = self._node(*names)
        if node is None:
            raise RuntimeError(f"{self.device_name}: {what}: the camera has none of {names}")
        if not genicam.IsWritable(node):
            raise RuntimeError(f"{self.device_name}: {what}: {name} is not writable now")
        try:
            node.SetValue(value)
        except Exception as exc:
            raise RuntimeError(f"{self.device_name}: {what}={value!r} refused by {name}: "
                               f"{exc}") from exc
        self.settings[name] = node.GetValue()
        return self.settings[name]

    def _configure(self, *, exposure_us, gain_db, width_px, height_px, offset_x_px,
                   offset_y_px, fps, trigger, trigger_source, trigger_activation,
                   pixel_format, image_source) -> None:
        if image_source is not None:
            # Before grabbing: the emulator refuses these nodes while it grabs.
            self._set(("ImageFilename",), str(image_source), what="image_source")
            self._set(("ImageFileMode",), "On", what="image_source")
            self._set(("TestImageSelector",), "Off", what="image_source")
        if pixel_format is not None:
            self._set(("PixelFormat",), pixel_format, what="pixel_format")
        if width_px is not None or height_px is not None:
            # Offsets first to 0 so that any size up to the sensor's fits, then size, offsets.
            for name in ("OffsetX", "OffsetY"):
                self._set((name,), 0, what="roi")
            if width_px is not None:
                self._set(("Width",), int(width_px), what="width_px")
            if height_px is not None:
                self._set(("Height",), int(height_px), what="height_px")
        if offset_x_px:
            self._set(("OffsetX",), offset_x_px, what="offset_x_px")
        if offset_y_px:
            self._set(("OffsetY",), offset_y_px, what="offset_y_px")
        if exposure_us is not None:
            if self._node("ExposureAuto")[1] is not None:
                self._set(("ExposureAuto",), "Off", what="exposure_us")
            self._set(("ExposureTime", "ExposureTimeAbs"), float(exposure_us),
                      what="exposure_us")
        if gain_db is not None:
            if self._node("GainAuto")[1] is not None:
                self._set(("GainAuto",), "Off", what="gain_db")
            self._set(("Gain", "GainAbs"), float(gain_db), what="gain_db")
        if fps is not None:
            self._set(("AcquisitionFrameRateEnable",), True, what="fps")
            self._set(("AcquisitionFrameRate", "AcquisitionFrameRateAbs"), float(fps),
                      what="fps")
        self._set(("TriggerSelector",), "FrameStart", what="trigger")
        if trigger == "free":
            self._set(("TriggerMode",), "Off", what="trigger")
        else:
            source = "Software" if trigger == "software" else trigger_source
            self._set(("TriggerMode",), "On", what="trigger")
            self._set(("TriggerSource",), source, what="trigger_source")
            if trigger == "hardware":
                self._set(("TriggerActivation",), trigger_activation,
                          what="trigger_activation")
        if self._exposure_us is None:
            name, node = self._node("ExposureTime", "ExposureTimeAbs")
            self._exposure_us = float(node.GetValue()) if node is not None else 0.0

    def _tick_frequency_hz(self) -> float:
        _, node = self._node("GevTimestampTickFrequency")
        return float(node.GetValue()) if node is not None else 1e9  # USB3: ns

    def _convert(self, res) -> Frame | None:
        """A Frame from a grab result (None for a failed one, counted as dropped)."""
        arrival_s = time.monotonic()
        block = int(res.BlockID)
        delta = 1
        if block != _INVALID_BLOCK_ID:
            if self._last_block is not None:
                delta = block - self._last_block
                if delta <= 0:  # a 16-bit counter wrapped (it skips 0), or the camera restarted
                    delta = (block + _GIGE_BLOCK_ID_WRAP - self._last_block
                             if self._last_block > _GIGE_BLOCK_ID_WRAP // 2 else 1)
            self._last_block = block
        skipped = int(res.GetNumberOfSkippedImages())
        if block == _INVALID_BLOCK_ID:
            delta += skipped  # no device counter: the grab engine's skip count is all we have
        self._seq += max(1, delta)
        self._stats.add(dropped=max(0, delta - 1) if block != _INVALID_BLOCK_ID else skipped)
        if not res.GrabSucceeded():
            self._stats.add(dropped=1)
            return None
        image = res.Array
        if self._rgb and image.ndim == 3:
            image = np.ascontiguousarray(image[:, :, ::-1])
        ticks = int(res.TimeStamp)
        if ticks > 0:
            cam_s = ticks / self._tick_hz
            self._offsets_s.append(arrival_s - cam_s)
            stamp_s = cam_s + min(self._offsets_s) - 0.5 * self._exposure_us * 1e-6
            self.stamp_source = "camera"
        else:
            stamp_s = arrival_s
            self.stamp_source = "arrival"
        self._stats.add(frames=1)
        return Frame(image=image, stamp_s=stamp_s, seq=self._seq)


def _first_image_size(source: Path) -> tuple[int, int]:
    import cv2

    from servo.hardware.opencv import IMAGE_SUFFIXES

    files = ([source] if source.is_file() else
             sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES))
    image = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED) if files else None
    if image is None:
        raise ValueError(f"image_source {str(source)!r}: no readable image")
    return int(image.shape[1]), int(image.shape[0])
