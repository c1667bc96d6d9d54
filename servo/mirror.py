"""Tip/tilt steering mirror: its kinematics and the driver that moves it.

The paper's actuator is a piezo tip/tilt platform (three piezos at 120 deg, push/pull pairs,
one pivot for two orthogonal axes) behind an analog controller fed by a DAC (Section 5.1).
:class:`TipTiltGeometry` gives the beam direction as a function of the two mirror angles and
its Jacobian; :class:`SimulatedMirrorDriver` reproduces the electrical chain (angle <->
voltage, limits, slew rate, DAC quantisation, first-order mechanics). Hardware drivers
implement the same :class:`MirrorDriver` protocol.

Frames: ``w`` is the bench (world) frame; ``m`` is the steering-mirror frame of the paper's
"virtual camera" (eq. 13): origin at the pivot, ``m_z`` axis along the beam at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from .geometry import check_vector, skew, unit

__all__ = [
    "DriverConfig",
    "DriverStatus",
    "MirrorDriver",
    "SimulatedMirrorDriver",
    "TipTiltGeometry",
]


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


class TipTiltGeometry:
    """Beam direction after a two-axis mirror with a common pivot.

    The mirror normal is ``n(a, b) = R(axis_tip, a) R(axis_tilt, b) n0`` (tilt axis carried by
    the tip axis, as on a gimbal). The beam is the incoming direction reflected about ``n``:
    ``z = d - 2 (d . n) n``. A mirror turn of ``a`` about an axis perpendicular to the plane of
    incidence turns the beam by ``2 a``; about an in-plane axis by ``2 a cos(incidence)``
    to first order (the Jacobian below is exact).

    Parameters
    ----------
    pivot_mm : (3,) pivot in the world frame.
    incoming : (3,) unit direction of the laser arriving on the mirror (world frame).
    rest_beam : (3,) unit beam direction with both angles at zero (world frame).
    m_y_hint : (3,) direction the mirror frame's y axis should follow (image rows of the
        virtual camera); with the cameras' "down" it makes ``c_R_m`` close to identity.
    """

    def __init__(
        self,
        pivot_mm: np.ndarray,
        incoming: np.ndarray,
        rest_beam: np.ndarray,
        *,
        m_y_hint: np.ndarray = (0.0, 1.0, 0.0),
    ):
        self.pivot_mm = check_vector(pivot_mm, "pivot_mm")
        self.w_incoming = unit(check_vector(incoming, "incoming", nonzero=True), "incoming")
        w_rest = unit(check_vector(rest_beam, "rest_beam", nonzero=True), "rest_beam")
        if abs(self.w_incoming @ w_rest) > 0.999:
            raise ValueError("rest_beam must not be (anti)parallel to incoming")
        self.w_n0 = unit(w_rest - self.w_incoming, "mirror normal")
        # Tip axis: perpendicular to the plane of incidence (beam turns by exactly 2a).
        self.w_axis_tip = unit(np.cross(self.w_incoming, w_rest), "tip axis")
        self.w_axis_tilt = np.cross(self.w_n0, self.w_axis_tip)
        # Mirror frame m: a "virtual camera" looking along the rest beam, rows along m_y_hint.
        mx = unit(np.cross(np.asarray(m_y_hint, float), w_rest), "m_y_hint x rest_beam")
        self.w_R_m = np.column_stack([mx, np.cross(w_rest, mx), w_rest])
        self.m_R_w = self.w_R_m.T.copy()
        self._I = np.eye(3)
        self._k_tip = skew(self.w_axis_tip)
        self._k_tip2 = self._k_tip @ self._k_tip
        self._k_tilt = skew(self.w_axis_tilt)
        self._k_tilt2 = self._k_tilt @ self._k_tilt

    def _rotations(self, angles_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Rodrigues with the axes' cross-product matrices precomputed: this runs every period.
        a, b = float(angles_rad[0]), float(angles_rad[1])
        R_tip = self._I + math.sin(a) * self._k_tip + (1.0 - math.cos(a)) * self._k_tip2
        R_tilt = self._I + math.sin(b) * self._k_tilt + (1.0 - math.cos(b)) * self._k_tilt2
        return R_tip, R_tilt

    def w_normal(self, angles_rad: np.ndarray) -> np.ndarray:
        """Mirror normal (3,) in the world frame for angles (tip, tilt)."""
        R_tip, R_tilt = self._rotations(angles_rad)
        return R_tip @ (R_tilt @ self.w_n0)

    def beam_direction(self, angles_rad: np.ndarray) -> np.ndarray:
        """Unit beam direction ``m_z`` (3,) in the mirror frame for angles (tip, tilt) in rad."""
        n = self.w_normal(angles_rad)
        d = self.w_incoming
        return self.m_R_w @ (d - 2.0 * (d @ n) * n)

    def beam_and_jacobian(self, angles_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``m_z`` (3,) and ``d m_z / d(tip, tilt)`` (3, 2), exact.

        With ``n`` rotated by ``dn = axis x n da``, the beam changes by
        ``dz = -2 ((d . dn) n + (d . n) dn)``.
        """
        R_tip, R_tilt = self._rotations(angles_rad)
        n = R_tip @ (R_tilt @ self.w_n0)
        d = self.w_incoming
        dn_ = d @ n
        z = self.m_R_w @ (d - 2.0 * dn_ * n)
        tilt_axis = R_tip @ self.w_axis_tilt
        J = np.empty((3, 2))
        for k, axis in enumerate((self.w_axis_tip, tilt_axis)):
            dn = _cross3(axis, n)
            J[:, k] = -2.0 * ((d @ dn) * n + dn_ * dn)
        return z, self.m_R_w @ J

    def jacobian(self, angles_rad: np.ndarray) -> np.ndarray:
        """``d m_z / d(tip, tilt)`` (3, 2), exact (see :meth:`beam_and_jacobian`)."""
        return self.beam_and_jacobian(angles_rad)[1]

    def rates_from_omega(self, omega_m: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
        """Axis rates (2,) in rad/s that realise the beam angular velocity ``omega_m`` (3,).

        The beam moves as ``m_z_dot = omega x m_z`` (eq. 28); the two axis rates are the
        least-squares solution of ``J q_dot = omega x m_z`` (normal equations, 2x2). The
        component of omega along ``m_z`` spins the beam about itself and is not realisable
        (nor needed).
        """
        z, J = self.beam_and_jacobian(angles_rad)
        zdot = _cross3(np.asarray(omega_m, float), z)
        a, b, c = J[:, 0] @ J[:, 0], J[:, 0] @ J[:, 1], J[:, 1] @ J[:, 1]
        r0, r1 = J[:, 0] @ zdot, J[:, 1] @ zdot
        det = a * c - b * b
        return np.array([(c * r0 - b * r1) / det, (a * r1 - b * r0) / det])

    def angles_for_direction(self, m_z_target: np.ndarray, *, iterations: int = 20) -> np.ndarray:
        """Angles (2,) that point the beam along ``m_z_target`` (Gauss-Newton); ValueError when
        the direction is not reachable to 1e-9 rad with real angles."""
        target = unit(check_vector(m_z_target, "m_z_target", nonzero=True), "m_z_target")
        q = np.zeros(2)
        for _ in range(iterations):
            r = target - self.beam_direction(q)
            if np.linalg.norm(r) < 1e-12:
                break
            dq, *_ = np.linalg.lstsq(self.jacobian(q), r, rcond=None)
            q = q + dq
        if np.linalg.norm(target - self.beam_direction(q)) > 1e-9:
            raise ValueError("m_z_target is not reachable by the tip/tilt mirror")
        return q


@dataclass(frozen=True)
class DriverConfig:
    """Electrical and mechanical parameters of the tip/tilt chain (both axes alike).

    Angles are mechanical mirror angles; the beam turns by about twice as much.
    ``angle = gain_rad_per_v * (voltage - offset_v)`` per axis.

    Limits the driver enforces whatever it is asked: commands are clamped to
    ``voltage_range_v`` and ``angle_limit_rad``; the setpoint then moves toward the request at
    most ``max_rate_rad_s`` (per axis, per step: ``max_rate_rad_s * dt_s``), a safety rate
    limit well under the amplifier's physical ``slew_rad_s``. A 200 px move at gain 10 needs
    0.77 rad/s; the whole range at gain 10, 1.9 rad/s.
    """

    gain_rad_per_v: float = 0.01
    offset_v: tuple[float, float] = (0.0, 0.0)
    voltage_range_v: tuple[float, float] = (-10.0, 10.0)
    angle_limit_rad: float = 0.095
    slew_rad_s: float = 20.0
    max_rate_rad_s: float = 2.5
    dac_bits: int = 16
    bandwidth_hz: float = 250.0

    def __post_init__(self) -> None:
        lo, hi = self.voltage_range_v
        checks = {
            "gain_rad_per_v": self.gain_rad_per_v > 0,
            "voltage_range_v": lo < hi,
            "angle_limit_rad": self.angle_limit_rad > 0,
            "slew_rad_s": self.slew_rad_s > 0,
            "max_rate_rad_s": self.max_rate_rad_s > 0,
            "dac_bits": 1 <= self.dac_bits <= 32,
            "bandwidth_hz": self.bandwidth_hz > 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"{name} is out of range: {getattr(self, name)!r}")
        if not all(np.isfinite(self.offset_v)) or len(self.offset_v) != 2:
            raise ValueError("offset_v must be two finite voltages")

    @property
    def lsb_v(self) -> float:
        """One DAC step in volts."""
        lo, hi = self.voltage_range_v
        return (hi - lo) / (2**self.dac_bits - 1)

    def angles2volts(self, angles_rad: np.ndarray) -> np.ndarray:
        return np.asarray(angles_rad, float) / self.gain_rad_per_v + np.asarray(self.offset_v)

    def volts2angles(self, volts_v: np.ndarray) -> np.ndarray:
        return self.gain_rad_per_v * (np.asarray(volts_v, float) - np.asarray(self.offset_v))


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
class MirrorDriver(Protocol):
    """What the servo loop needs from a tip/tilt actuator (simulated or hardware)."""

    @property
    def angles_rad(self) -> np.ndarray:
        """Measured (or best known) mechanical angles (tip, tilt)."""
        ...

    @property
    def command_rad(self) -> np.ndarray:
        """The setpoint: last command after the clamp and the rate limit."""
        ...

    def command_angles(self, angles_rad: np.ndarray) -> DriverStatus:
        """Ask for new angles; the driver enforces its limits and reports them."""
        ...

    def hold(self) -> DriverStatus:
        """Stop moving: command the present position."""
        ...

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` of time pass (simulation); hardware drivers do nothing."""
        ...

    def status(self) -> DriverStatus: ...


@dataclass
class SimulatedMirrorDriver:
    """Simulated piezo tip/tilt platform + analog controller + DAC.

    :meth:`command_angles` clamps the request to the range. Per :meth:`advance`: the setpoint
    moves toward the request at most at ``max_rate_rad_s`` (the safety rate limit), the output
    voltage toward the setpoint at most at the slew rate, is quantised to the DAC step, and
    the mirror follows through a first-order lag of bandwidth ``bandwidth_hz``.
    """

    config: DriverConfig = field(default_factory=DriverConfig)
    initial_rad: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        q0 = check_vector(self.initial_rad, "initial_rad", size=2)
        self._limited = False
        self._slewed = False
        self._rated = False
        self._held = False
        self._cmd_v = self._clamp_volts(self.config.angles2volts(q0))
        self._req_v = self._cmd_v.copy()
        self._out_v = self._quantise(self._cmd_v)
        self._angles = self.config.volts2angles(self._out_v)

    # -- helpers -------------------------------------------------------------------------
    def _clamp_volts(self, v: np.ndarray) -> np.ndarray:
        cfg = self.config
        lo, hi = cfg.voltage_range_v
        a_lo = cfg.angles2volts(np.full(2, -cfg.angle_limit_rad))
        a_hi = cfg.angles2volts(np.full(2, cfg.angle_limit_rad))
        v_lo = np.maximum(lo, np.minimum(a_lo, a_hi))
        v_hi = np.minimum(hi, np.maximum(a_lo, a_hi))
        clamped = np.clip(v, v_lo, v_hi)
        self._limited = bool(np.any(np.abs(clamped - v) > 1e-12))
        return clamped

    def _quantise(self, v: np.ndarray) -> np.ndarray:
        lo = self.config.voltage_range_v[0]
        lsb = self.config.lsb_v
        return lo + np.round((v - lo) / lsb) * lsb

    # -- protocol ------------------------------------------------------------------------
    @property
    def angles_rad(self) -> np.ndarray:
        return self._angles.copy()

    @property
    def command_rad(self) -> np.ndarray:
        return self.config.volts2angles(self._cmd_v)

    @property
    def output_v(self) -> np.ndarray:
        return self._out_v.copy()

    def command_angles(self, angles_rad: np.ndarray) -> DriverStatus:
        q = check_vector(angles_rad, "angles_rad", size=2)
        self._held = False
        self._req_v = self._clamp_volts(self.config.angles2volts(q))
        return self.status()

    @property
    def requested_rad(self) -> np.ndarray:
        """The last request after the clamp (the setpoint moves toward it)."""
        return self.config.volts2angles(self._req_v)

    def settled(self, tol_rad: float = 1e-5) -> bool:
        """Setpoint at the request and the mirror there (within ``tol_rad``)."""
        return bool(np.all(np.abs(self._cmd_v - self._req_v) < 1e-12) and np.all(
            np.abs(self._angles - self.command_rad) < tol_rad))

    def hold(self) -> DriverStatus:
        # Hold where the mirror is now, not where the last command wanted it.
        self._cmd_v = self._clamp_volts(self.config.angles2volts(self._angles))
        self._req_v = self._cmd_v.copy()
        self._out_v = self._quantise(self._cmd_v)
        self._rated = False
        self._held = True
        return self.status()

    def advance(self, dt_s: float) -> None:
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be positive and finite, got {dt_s!r}")
        cfg = self.config
        max_set_v = cfg.max_rate_rad_s / cfg.gain_rad_per_v * dt_s
        want = self._req_v - self._cmd_v
        self._rated = bool(np.any(np.abs(want) > max_set_v + 1e-12))
        self._cmd_v = self._cmd_v + np.clip(want, -max_set_v, max_set_v)
        max_step_v = cfg.slew_rad_s / cfg.gain_rad_per_v * dt_s
        step = np.clip(self._cmd_v - self._out_v, -max_step_v, max_step_v)
        self._slewed = bool(np.any(np.abs(step) < np.abs(self._cmd_v - self._out_v) - 1e-12))
        self._out_v = self._quantise(self._out_v + step)
        target = cfg.volts2angles(self._out_v)
        alpha = 1.0 - math.exp(-2.0 * math.pi * cfg.bandwidth_hz * dt_s)
        self._angles = self._angles + alpha * (target - self._angles)

    def status(self) -> DriverStatus:
        return DriverStatus(
            command_rad=tuple(self.command_rad.tolist()),
            output_v=tuple(self._out_v.tolist()),
            angles_rad=tuple(self._angles.tolist()),
            at_limit=self._limited,
            slew_limited=self._slewed,
            held=self._held,
            rate_limited=self._rated,
            requested_rad=tuple(self.requested_rad.tolist()),
        )
