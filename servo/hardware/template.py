"""Template for a new backend (after ViSP's ``vpRobotTemplate``): copy this file to
``servo/hardware/<vendor>.py``, rename the classes, and replace each ``# VENDOR:`` block with
the vendor library's calls. The templates run as they are (a synthetic camera, a mirror that
remembers what it was told), so a copy is testable before any hardware is at hand.

Rules every backend follows
---------------------------
1. Import the vendor library *inside* the constructor (or a ``_module()`` helper), never at
   module level, and turn its ``ImportError`` into ``RuntimeError("... pip install X")``:
   ``import servo.hardware.<vendor>`` must work where the library is missing.
2. Bad arguments: ``ValueError`` naming the argument, raised before any device is touched.
3. Report what the device accepted (read it back after setting), never what was asked.
4. Times are ``time.monotonic()`` seconds; map the device's clock onto it (see
   :mod:`servo.hardware.pylon`).
5. ``close()`` releases the device and is safe to call twice.

A camera: :class:`servo.devices.Camera`
--------------------------------------
- ``image_size_px`` -> (width, height) of the frames;
- ``read(timeout_s)`` -> the newest :class:`~servo.devices.Frame` not returned before (image
  (H, W) grey or (H, W, 3) BGR; ``stamp_s`` the exposure's middle on the bench clock; ``seq``
  the device's frame counter, so that lost frames show as gaps), or ``None`` after at most
  ``timeout_s``; ``RuntimeError`` with the device's message when it failed;
- ``stats()`` -> :class:`~servo.devices.CameraStats` (frames, dropped as the device reports);
- ``close()``.
:class:`servo.hardware.pairing.PairedCameras` turns one or two cameras into the
:class:`~servo.devices.CameraSet` the loop uses: a camera backend never pairs or threads.

A mirror: :class:`servo.devices.MirrorOutput`
---------------------------------------------
- ``range_rad`` -> (low (2,), high (2,)) the output can reach (from its volt/travel limits);
- ``write_angles(angles_rad)`` writes (tip, tilt) once per loop step, and refuses with
  ``ValueError`` what is outside ``range_rad`` (a second line of defence: the clamps and the
  rate limit live in :class:`servo.mirror.LimitedMirror`, in front of every backend, never
  in a backend);
- ``read_angles()`` -> the measured angles where a position sensor is wired, else the last
  written;
- ``output_v`` -> the last output in the backend's own unit (volts, µrad for PI);
- ``advance(dt_s)`` does nothing on hardware;
- ``close()`` stops driving and holds the last output (never jumps to zero).
"""

from __future__ import annotations

import time

import numpy as np

from servo.devices import CameraStats, Frame
from servo.hardware._common import StatsCounter, check_positive

__all__ = ["TemplateCamera", "TemplateMirrorOutput"]


class TemplateCamera:
    """A camera backend skeleton; as it stands, a synthetic grey camera at ``fps``.

    Parameters
    ----------
    width_px, height_px : frame size (px).
    fps : frame rate (Hz).
    """

    def __init__(self, *, width_px: int = 640, height_px: int = 480, fps: float = 30.0
                 ) -> None:
        check_positive("width_px", width_px)
        check_positive("height_px", height_px)
        self._period_s = 1.0 / check_positive("fps", fps)
        # VENDOR: import the library here, open the device, set size/exposure/trigger,
        # read the values back, start acquisition.
        self._size_px = (int(width_px), int(height_px))
        self._stats = StatsCounter()
        self._seq = -1
        self._next_s = time.monotonic()
        self._closed = False

    @property
    def image_size_px(self) -> tuple[int, int]:
        return self._size_px

    def read(self, timeout_s: float) -> Frame | None:
        if self._closed:
            raise RuntimeError("template camera: closed")
        # VENDOR: wait for the device's next buffer (at most timeout_s), map its timestamp
        # onto time.monotonic(), take seq from its frame counter, count its failures.
        wait_s = self._next_s - time.monotonic()
        if wait_s > timeout_s:
            time.sleep(max(0.0, timeout_s))
            return None
        time.sleep(max(0.0, wait_s))
        self._next_s += self._period_s
        self._seq += 1
        self._stats.add(frames=1)
        image = np.full((self._size_px[1], self._size_px[0]), self._seq % 256, np.uint8)
        return Frame(image=image, stamp_s=time.monotonic(), seq=self._seq)

    def stats(self) -> CameraStats:
        return self._stats.snapshot()

    def close(self) -> None:
        # VENDOR: stop acquisition, release the device (once).
        self._closed = True


class TemplateMirrorOutput:
    """A mirror backend skeleton; as it stands, an output that remembers what it was told.

    Parameters
    ----------
    range_rad : the symmetric mechanical range per axis (rad), > 0.
    volts_per_rad : the output's scale (V/rad), for :attr:`output_v`.
    """

    def __init__(self, *, range_rad: float = 0.02, volts_per_rad: float = 500.0) -> None:
        r = check_positive("range_rad", range_rad)
        self._volts_per_rad = check_positive("volts_per_rad", volts_per_rad)
        self._low, self._high = np.full(2, -r), np.full(2, r)
        # VENDOR: import the library, open the channels, read the present position and
        # start from it (never from zero: the mirror must not jump).
        self._angles_rad = np.zeros(2)

    @property
    def range_rad(self) -> tuple[np.ndarray, np.ndarray]:
        return self._low.copy(), self._high.copy()

    def write_angles(self, angles_rad: np.ndarray) -> None:
        a = np.asarray(angles_rad, dtype=float)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"angles_rad must be finite (2,), got {angles_rad!r}")
        if np.any(a < self._low) or np.any(a > self._high):
            raise ValueError(f"angles_rad {a.tolist()} outside range_rad "
                             f"{self._low.tolist()}..{self._high.tolist()}")
        # VENDOR: convert to the output's unit (offset, sign per axis) and write once.
        self._angles_rad = a.copy()

    def read_angles(self) -> np.ndarray:
        # VENDOR: read the position sensor where one is wired.
        return self._angles_rad.copy()

    @property
    def output_v(self) -> np.ndarray:
        return self._angles_rad * self._volts_per_rad

    def advance(self, dt_s: float) -> None:
        """Hardware: nothing (time passes by itself)."""

    def close(self) -> None:
        # VENDOR: stop writing, leave the output where it is, release the channels.
        pass
