"""Tip/tilt steering mirror: its kinematics, and the limits every driver shares.

The paper's actuator is a piezo tip/tilt platform (three piezos at 120 deg, push/pull pairs,
one pivot for two orthogonal axes) behind an analog controller fed by a DAC (Section 5.1).
:class:`TipTiltGeometry` gives the beam direction as a function of the two mirror angles and
its Jacobian. :class:`LimitedMirror` is the :class:`servo.devices.MirrorDriver` the loop
talks to, in front of any :class:`servo.devices.MirrorOutput` backend (the simulated chain
in :mod:`servo.sim.mirror`, a DAQ, a piezo controller): the angle clamp and the safety rate
limit are enforced here, once, never re-implemented by a backend.

Frames: ``w`` is the bench (world) frame; ``m`` is the steering-mirror frame of the paper's
"virtual camera" (eq. 13): origin at the pivot, ``m_z`` axis along the beam at rest.
"""

from __future__ import annotations

import math

import numpy as np

from .devices import DriverStatus, MirrorDriver, MirrorOutput
from .geometry import check_vector, skew, unit

__all__ = [
    "DriverStatus",
    "LimitedMirror",
    "MirrorDriver",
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


class LimitedMirror:
    """The mirror driver of every bench: clamps and rate limit in front of a backend.

    :meth:`command_angles` clamps the request to ``[-angle_limit_rad, angle_limit_rad]``
    intersected with the output's own range (:attr:`servo.devices.MirrorOutput.range_rad`);
    per :meth:`advance` (once per loop period) the setpoint moves toward the request at most
    ``max_rate_rad_s * dt_s`` per axis, and is written to the output: one write per step.
    Limits hit are reported in :class:`DriverStatus`, never hidden.

    Parameters
    ----------
    output : the backend.
    angle_limit_rad : mechanical angle limit per axis (rad, > 0).
    max_rate_rad_s : safety rate limit per axis (rad/s, > 0), well under the actuator's
        physical slew.
    """

    def __init__(self, output: MirrorOutput, *, angle_limit_rad: float,
                 max_rate_rad_s: float) -> None:
        self.output = output
        self.angle_limit_rad = angle_limit_rad
        self.max_rate_rad_s = _positive("max_rate_rad_s", max_rate_rad_s)
        self._limited = False
        self._rated = False
        self._held = False
        self._closed = False
        self._cmd = self._clamp(np.asarray(output.read_angles(), float))
        self._limited = False
        self._req = self._cmd.copy()

    @property
    def angle_limit_rad(self) -> float:
        return self._angle_limit_rad

    @angle_limit_rad.setter
    def angle_limit_rad(self, value: float) -> None:
        # Settable: a bench may be narrowed at run time (and tests inject limits this way).
        self._angle_limit_rad = _positive("angle_limit_rad", value)

    def range_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """(low (2,), high (2,)): the angle limit intersected with the output's range."""
        lo_o, hi_o = (np.asarray(a, float) for a in self.output.range_rad)
        lim = self._angle_limit_rad
        return np.maximum(lo_o, -lim), np.minimum(hi_o, lim)

    def _clamp(self, q: np.ndarray) -> np.ndarray:
        lo, hi = self.range_rad()
        clamped = np.clip(q, lo, hi)
        self._limited = bool(np.any(np.abs(clamped - q) > 1e-15))
        return clamped

    # -- MirrorDriver ------------------------------------------------------------------------
    @property
    def angles_rad(self) -> np.ndarray:
        return np.asarray(self.output.read_angles(), float).copy()

    @property
    def command_rad(self) -> np.ndarray:
        return self._cmd.copy()

    @property
    def output_v(self) -> np.ndarray:
        """The output's last value (2,) in its own unit (volts on a DAQ)."""
        return np.asarray(self.output.output_v, float).copy()

    @property
    def requested_rad(self) -> np.ndarray:
        """The last request after the clamp (the setpoint moves toward it)."""
        return self._req.copy()

    def command_angles(self, angles_rad: np.ndarray) -> DriverStatus:
        q = check_vector(angles_rad, "angles_rad", size=2)
        self._held = False
        self._req = self._clamp(q)
        return self.status()

    def hold(self) -> DriverStatus:
        # Hold where the mirror is now, not where the last command wanted it; written at once.
        self._cmd = self._clamp(np.asarray(self.output.read_angles(), float))
        self._req = self._cmd.copy()
        self._rated = False
        self._held = True
        if not self._closed:
            self.output.write_angles(self._cmd)
        return self.status()

    def advance(self, dt_s: float) -> None:
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be positive and finite, got {dt_s!r}")
        max_step = self.max_rate_rad_s * dt_s
        want = self._req - self._cmd
        self._rated = bool(np.any(np.abs(want) > max_step + 1e-15))
        self._cmd = self._cmd + np.clip(want, -max_step, max_step)
        if not self._closed:
            self.output.write_angles(self._cmd)
        self.output.advance(dt_s)

    def settled(self, tol_rad: float = 1e-5) -> bool:
        """Setpoint at the request and the mirror there (within ``tol_rad``)."""
        return bool(np.all(np.abs(self._cmd - self._req) < 1e-15) and np.all(
            np.abs(self.angles_rad - self._cmd) < tol_rad))

    def _output_slew_limited(self) -> bool:
        """Whether the output itself limited the last move (simulated slew); hardware
        outputs do not say."""
        return False

    def status(self) -> DriverStatus:
        return DriverStatus(
            command_rad=tuple(self._cmd.tolist()),
            output_v=tuple(np.asarray(self.output.output_v, float).tolist()),
            angles_rad=tuple(self.angles_rad.tolist()),
            at_limit=self._limited,
            slew_limited=self._output_slew_limited(),
            held=self._held,
            rate_limited=self._rated,
            requested_rad=tuple(self._req.tolist()),
        )

    def close(self) -> None:
        """Hold, then release the output (it keeps its last value); idempotent."""
        if self._closed:
            return
        self.hold()
        self._closed = True
        self.output.close()


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return v
