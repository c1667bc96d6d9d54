"""The devices a bench is made of, as the servo loop needs them.

Every member listed here is required: the loop never probes for optional ones. A backend
(``servo.hardware.*``) or a simulation (``servo.sim``) implements one role:

- :class:`CameraSet`: the stereo (or single) camera set; :meth:`CameraSet.grab` returns the
  latest :class:`Frame` per camera, each with its own timestamp and sequence number.
- :class:`Camera`: one camera of a set (a backend grabs from one device); a
  :class:`servo.hardware.pairing.PairedCameras` pairs two of them by timestamp.
- :class:`MirrorOutput`: the raw tip/tilt output (volts on a DAQ, a piezo controller).
  Backends write what they are given: the clamps and the rate limit are applied in front of
  every backend by :class:`servo.mirror.LimitedMirror`, which is the :class:`MirrorDriver`
  the loop talks to.
- :class:`TreatmentLaser`: the treatment laser's emission gate (the aiming beam stays on).
- :class:`Bench`: the above together with the mirror's kinematics.

Ground truth (where the spot really is) exists only in simulation: :class:`GroundTruth`
is used by simulations and tests, never by the loop on a real bench.

Times are seconds of the bench clock: ``time.monotonic()`` on hardware, simulated time in
simulation. Pixel convention: (0, 0) is the centre of the top-left pixel (OpenCV's).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "Bench",
    "Camera",
    "CameraSet",
    "CameraStats",
    "DriverStatus",
    "Frame",
    "GroundTruth",
    "MirrorDriver",
    "MirrorOutput",
    "TreatmentLaser",
]


@dataclass(frozen=True, eq=False)
class Frame:
    """One exposure of one camera.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) array as the camera delivers it (uint8, uint16 or float;
        BGR for colour; raw Bayer is (H, W)).
    stamp_s : time of the exposure's middle on the bench clock (s).
    seq : the camera's frame counter (one per exposure; a camera slower than the loop
        returns the same :class:`Frame` object, same ``seq``, until its next exposure).
    """

    image: np.ndarray
    stamp_s: float
    seq: int


@dataclass(frozen=True)
class CameraStats:
    """Counters of one camera since it was opened (shown in the page and in ``--check``).

    ``dropped``: exposures the device reports lost (or a gap in its frame counter);
    ``late``: frames that arrived more than the pairing's maximum skew after their mate
    (stereo) or later than one frame period after the previous one; ``skew_s``: the last
    pair's timestamp difference (this camera minus the lead camera; 0 for the lead or mono).
    """

    frames: int = 0
    dropped: int = 0
    late: int = 0
    skew_s: float = 0.0

    def to_json(self) -> dict:
        return {"frames": self.frames, "dropped": self.dropped, "late": self.late,
                "skew_ms": round(self.skew_s * 1e3, 3)}


@runtime_checkable
class Camera(Protocol):
    """One camera (one device)."""

    @property
    def image_size_px(self) -> tuple[int, int]:
        """(width, height) of the frames."""
        ...

    def read(self, timeout_s: float) -> Frame | None:
        """The newest frame not returned before, waiting at most ``timeout_s``; ``None``
        when none came. Raises ``RuntimeError`` (with the device's message) when the device
        failed."""
        ...

    def stats(self) -> CameraStats: ...

    def close(self) -> None: ...


@runtime_checkable
class CameraSet(Protocol):
    """The cameras of a bench, by name (``"left"``, ``"right"``)."""

    @property
    def camera_names(self) -> list[str]: ...

    def image_size_px(self, camera: str) -> tuple[int, int]:
        """(width, height) of ``camera``'s frames."""
        ...

    def intrinsics(self, camera: str) -> np.ndarray:
        """``K`` (3, 3) of ``camera`` in pixels (the mono law needs it)."""
        ...

    def grab(self) -> dict[str, Frame]:
        """The latest frame of every camera. Never blocks longer than one loop period; a
        camera with nothing new gives its last frame again (same object)."""
        ...

    def frame_ages_s(self) -> dict[str, float]:
        """Age (s) of each camera's last frame, on the bench clock."""
        ...

    def stats(self) -> dict[str, CameraStats]: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class DriverStatus:
    """What the driver did with the last command: limits hit are reported, not hidden."""

    command_rad: tuple[float, float]
    output_v: tuple[float, float]
    angles_rad: tuple[float, float]
    at_limit: bool
    slew_limited: bool
    held: bool
    rate_limited: bool = False
    requested_rad: tuple[float, float] | None = None


@runtime_checkable
class MirrorOutput(Protocol):
    """A tip/tilt output as a backend drives it. It writes what it is told (already clamped
    and rate-limited by :class:`servo.mirror.LimitedMirror`) and refuses, with
    ``ValueError``, what is outside :attr:`range_rad` (a second line of defence)."""

    @property
    def range_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """(low (2,), high (2,)) mechanical angles the output can reach (from its voltage
        or travel limits)."""
        ...

    def write_angles(self, angles_rad: np.ndarray) -> None:
        """Output (tip, tilt) in rad, once per loop step."""
        ...

    def read_angles(self) -> np.ndarray:
        """Measured angles (2,) where a position sensor is wired, else the last written."""
        ...

    @property
    def output_v(self) -> np.ndarray:
        """The last output (2,) in the backend's own unit (volts; µrad for PI)."""
        ...

    def advance(self, dt_s: float) -> None:
        """``dt_s`` of time passed (simulation: mechanics); hardware does nothing."""
        ...

    def close(self) -> None:
        """Stop driving: hardware holds its last output (never jumps to zero)."""
        ...


@runtime_checkable
class MirrorDriver(Protocol):
    """What the servo loop needs from the tip/tilt actuator (:class:`servo.mirror.
    LimitedMirror` over any :class:`MirrorOutput`)."""

    @property
    def angles_rad(self) -> np.ndarray:
        """Measured (or best known) mechanical angles (tip, tilt)."""
        ...

    @property
    def command_rad(self) -> np.ndarray:
        """The setpoint: last command after the clamp and the rate limit."""
        ...

    @property
    def angle_limit_rad(self) -> float: ...

    @property
    def max_rate_rad_s(self) -> float:
        """The rate limit applied per axis (the slower of the safety limit and the output's
        physical slew)."""
        ...

    def command_angles(self, angles_rad: np.ndarray) -> DriverStatus:
        """Ask for new angles; the driver enforces its limits and reports them."""
        ...

    def hold(self) -> DriverStatus:
        """Stop moving: command the present position."""
        ...

    def advance(self, dt_s: float) -> None:
        """One period passed: move the setpoint toward the request and write it."""
        ...

    def settled(self, tol_rad: float = 1e-5) -> bool: ...

    def status(self) -> DriverStatus: ...

    def close(self) -> None: ...


@runtime_checkable
class TreatmentLaser(Protocol):
    """The treatment laser's emission gate (hardware: the laser's remote interlock input,
    e.g. a DAQ digital line). Only :class:`servo.safety.LaserInterlock` switches it."""

    def set_emission(self, on: bool) -> None: ...

    @property
    def emitting(self) -> bool: ...

    def advance(self, dt_s: float) -> None: ...

    def close(self) -> None:
        """Emission off, for good."""
        ...


@runtime_checkable
class Bench(Protocol):
    """Cameras, mirror, treatment laser and the mirror's kinematics."""

    @property
    def name(self) -> str:
        """What the bench is (shown in the page and recorded)."""
        ...

    @property
    def cameras(self) -> CameraSet: ...

    @property
    def driver(self) -> MirrorDriver: ...

    @property
    def treatment(self) -> TreatmentLaser: ...

    @property
    def kinematics(self):
        """The tip/tilt model (:class:`servo.mirror.TipTiltGeometry`)."""
        ...

    def m_z(self) -> np.ndarray:
        """Beam direction (3,) in the mirror frame from the driver's measured angles (the
        steering mirror as a virtual camera, eq. 13)."""
        ...

    def advance(self, dt_s: float) -> None:
        """One loop period passed (driver write, laser bookkeeping, simulated time)."""
        ...

    def close(self) -> None:
        """Laser off, mirror held, devices released; safe to call twice."""
        ...


@runtime_checkable
class GroundTruth(Protocol):
    """Where the spot really is: simulations only (tests, figures, geometry-only runs)."""

    def ideal_spots(self) -> Mapping[str, np.ndarray | None]:
        """Exact spot pixels per camera (None when not visible)."""
        ...
