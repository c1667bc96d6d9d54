"""Timing of a path: the speed profile along it, under the mirror's rate and acceleration
limits, decoupled from its geometry (as in Seon et al., T-RO 2015).

A path is a polyline; its *geometry* is followed exactly whatever the speed (the desired
point never leaves the polyline), and only the time law ``s(t)`` (arc length along the
lead camera's path) is shaped:

- on each segment the desired point cruises at the segment's speed (``speed_px_s``, or the
  pixel speed that gives ``speed_mm_s`` on the tissue, see :class:`servo.goals.PathGoal`);
- it starts and ends at rest, and accelerates and decelerates at most at ``accel_px_s2``;
- at a vertex where the path turns by ``theta`` the velocity changes direction at once, a
  jump of ``2 v sin(theta / 2)``; the loop realises it within one period, so the speed at
  the vertex is capped at ``v_c = accel_px_s2 * period_s / (2 sin(theta / 2))``: a corner is
  turned slowly, never cut.

Mirror limits, in pixels
------------------------
:class:`MirrorLimits` converts the driver's limits (mechanical mirror angles, per axis) to
the lead image with ``px_per_rad``, the *smallest* image displacement per radian of either
axis (a conservative scale: the spot moves at least that fast per rad), estimated from the
calibration by :func:`image_gain_px_per_rad` (about 1470 px/rad on the Table II bench).

- Rate: the profile never asks for more than ``rate_fraction`` (0.5) of the mirror driver's
  safety rate limit (``MirrorDriver.max_rate_rad_s``, 2.5 rad/s on the simulated bench, well
  under its amplifier's 20 rad/s slew), leaving the other half to the feedback that
  corrects errors on the way: 1.25 rad/s, about 1800 px/s.
- Acceleration: the driver has no acceleration limit of its own; the platform follows its
  setpoint through a first-order lag of bandwidth ``bandwidth_hz`` (250 Hz, tau = 0.64 ms).
  A velocity change ``dq`` within one period leaves the mirror behind its command by
  ``tau dq``. ``DEFAULT_ACCEL_RAD_S2 = 20 rad/s^2`` keeps that under ``tau * 20 * 0.002 =
  2.5e-5 rad``, about 0.04 px (0.002 mm) per period at 1470 px/rad: small against the
  0.1 px goal. It gives ~29 000 px/s^2: from 100 px/s a stop takes 3.4 ms and 0.17 px, and a
  90 deg corner is turned at ~42 px/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DEFAULT_ACCEL_RAD_S2",
    "DEFAULT_MAX_RATE_RAD_S",
    "MirrorLimits",
    "SpeedProfile",
    "image_gain_px_per_rad",
]

DEFAULT_ACCEL_RAD_S2 = 20.0
DEFAULT_MAX_RATE_RAD_S = 2.5  # the simulated bench's safety rate limit (servo.sim.mirror)


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return v


@dataclass(frozen=True)
class MirrorLimits:
    """What the spot can do in the lead image: top speed (px/s), acceleration (px/s^2), and
    the loop period over which a corner's velocity jump is realised."""

    max_speed_px_s: float
    accel_px_s2: float
    period_s: float = 0.002

    def __post_init__(self) -> None:
        for name in ("max_speed_px_s", "accel_px_s2", "period_s"):
            _positive(name, getattr(self, name))

    @classmethod
    def from_rate(cls, max_rate_rad_s: float, px_per_rad: float, *, period_s: float = 0.002,
                  accel_rad_s2: float = DEFAULT_ACCEL_RAD_S2,
                  rate_fraction: float = 0.5) -> MirrorLimits:
        """From the mirror's rate limit per axis (rad/s) and the image scale (px per rad of
        the mirror's slower axis, :func:`image_gain_px_per_rad`)."""
        g = _positive("px_per_rad", px_per_rad)
        if not 0 < rate_fraction <= 1:
            raise ValueError(f"rate_fraction must be in (0, 1], got {rate_fraction!r}")
        rate = rate_fraction * _positive("max_rate_rad_s", max_rate_rad_s)
        return cls(max_speed_px_s=rate * g, accel_px_s2=_positive("accel_rad_s2",
                                                                  accel_rad_s2) * g,
                   period_s=period_s)

    @classmethod
    def from_driver(cls, driver, px_per_rad: float, **kwargs) -> MirrorLimits:
        """From a :class:`servo.devices.MirrorDriver`'s rate limit (:meth:`from_rate`)."""
        return cls.from_rate(driver.max_rate_rad_s, px_per_rad, **kwargs)

    def corner_speed_px_s(self, turn_rad: float) -> float:
        """Highest speed at a vertex where the path turns by ``turn_rad`` (inf when straight)."""
        s = math.sin(0.5 * abs(turn_rad))
        return math.inf if s < 1e-12 else self.accel_px_s2 * self.period_s / (2.0 * s)


def image_gain_px_per_rad(K: np.ndarray, c_R_m: np.ndarray, kinematics,
                          angles_rad=(0.0, 0.0)) -> float:
    """Smallest image displacement (px) per rad of one mirror axis near ``angles_rad``, with
    the rotation model ``x = c_R_m m_z`` (the calibration's ``c_R_m``, the camera's ``K``):
    the smallest singular value of ``d p / d q``."""
    q = np.asarray(angles_rad, float)
    z, J = kinematics.beam_and_jacobian(q)
    X = np.asarray(c_R_m, float) @ z
    Kx = np.asarray(K, float) @ X
    # d(pixel)/d(X): projection of a direction X through K
    P = np.array([[Kx[2], 0.0, -Kx[0]], [0.0, Kx[2], -Kx[1]]]) / Kx[2] ** 2
    Jp = P @ np.asarray(K, float) @ np.asarray(c_R_m, float) @ J
    return float(np.linalg.svd(Jp, compute_uv=False)[-1])


class SpeedProfile:
    """The time law ``s(t)`` along a polyline of vertex arc lengths ``s`` (N,) (lead px).

    Parameters
    ----------
    s : (N,) non-decreasing arc length of each vertex.
    cruise : (N - 1,) cruise speed per segment (px/s).
    vertex_cap : (N,) highest speed at each vertex (px/s; ``inf``: none); the ends are 0.
    accel : acceleration limit (px/s^2).

    Each segment is run as accelerate / cruise / decelerate (or accelerate / decelerate when
    it is too short to reach its cruise speed), with vertex speeds from the usual forward and
    backward passes (the fastest profile that respects every cap and the acceleration).
    """

    def __init__(self, s: np.ndarray, cruise: np.ndarray, vertex_cap: np.ndarray,
                 accel: float) -> None:
        s = np.asarray(s, float)
        cruise = np.asarray(cruise, float)
        cap = np.asarray(vertex_cap, float).copy()
        a = _positive("accel", accel)
        n = len(s)
        if n < 2 or cruise.shape != (n - 1,) or cap.shape != (n,):
            raise ValueError("s (N >= 2), cruise (N - 1) and vertex_cap (N) do not match")
        if not np.all(np.diff(s) >= 0) or not (np.all(np.isfinite(cruise)) and
                                                np.all(cruise > 0)):
            raise ValueError("s must be non-decreasing and cruise speeds positive and finite")
        L = np.diff(s)
        cap[0] = cap[-1] = 0.0
        v = np.minimum(cap, np.concatenate([[np.inf], cruise]))
        v = np.minimum(v, np.concatenate([cruise, [np.inf]]))
        for i in range(1, n):  # forward: reachable from the previous vertex
            v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * a * L[i - 1]))
        for i in range(n - 2, -1, -1):  # backward: can stop in time for the next
            v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * a * L[i]))
        self.accel = a
        self.vertex_speed = v
        t0, s0, v0, acc, dur, nominal = [], [], [], [], [], []
        t = 0.0

        def phase(start_s: float, speed: float, acc_: float, d: float, nom: float) -> None:
            nonlocal t
            if d <= 0:
                return
            t0.append(t)
            s0.append(start_s)
            v0.append(speed)
            acc.append(acc_)
            dur.append(d)
            nominal.append(nom)
            t += d

        for i in range(n - 1):
            if L[i] <= 0:
                continue
            va, vb, vm = v[i], v[i + 1], cruise[i]
            d1 = (vm * vm - va * va) / (2 * a)
            d2 = (vm * vm - vb * vb) / (2 * a)
            if d1 + d2 <= L[i]:
                phase(s[i], va, a, (vm - va) / a, vm)
                phase(s[i] + d1, vm, 0.0, (L[i] - d1 - d2) / vm, vm)
                phase(s[i] + L[i] - d2, vm, -a, (vm - vb) / a, vm)
            else:
                vp = math.sqrt(max((2 * a * L[i] + va * va + vb * vb) / 2, 0.0))
                dp = (vp * vp - va * va) / (2 * a)
                phase(s[i], va, a, max(vp - va, 0.0) / a, vm)
                phase(s[i] + dp, vp, -a, max(vp - vb, 0.0) / a, vm)
        self._t0 = np.array(t0)
        self._s0 = np.array(s0)
        self._v0 = np.array(v0)
        self._a = np.array(acc)
        self._dur = np.array(dur)
        self._nominal = np.array(nominal)
        self.length = float(s[-1])
        self.duration_s = t

    def at(self, t: float) -> tuple[float, float]:
        """Arc length (px) and speed (px/s) at time ``t`` (s) since the start; clamped: 0 at
        rest before the start, the path's end at rest after ``duration_s``."""
        if t <= 0 or len(self._t0) == 0:
            return 0.0, 0.0
        if t >= self.duration_s:
            return self.length, 0.0
        k = int(np.searchsorted(self._t0, t, side="right") - 1)
        tau = min(t - self._t0[k], self._dur[k])
        a = self._a[k]
        s = self._s0[k] + self._v0[k] * tau + 0.5 * a * tau * tau
        return min(float(s), self.length), float(self._v0[k] + a * tau)

    def nominal_intervals(self, tol: float = 0.01) -> list[tuple[float, float]]:
        """Time intervals (s) during which the speed is within ``tol`` of its segment's cruise
        speed (outside the deliberate slow-downs at the ends and the corners)."""
        out: list[tuple[float, float]] = []
        for t0, v0, a, d, vm in zip(self._t0, self._v0, self._a, self._dur, self._nominal,
                                    strict=True):
            thr = (1.0 - tol) * vm  # the speed is linear in time within a phase
            if a == 0:
                seg = (t0, t0 + d) if v0 >= thr else None
            elif a > 0:
                ts = max((thr - v0) / a, 0.0)
                seg = (t0 + ts, t0 + d) if ts < d else None
            else:
                ts = min((v0 - thr) / -a, d)
                seg = (t0, t0 + ts) if ts > 0 else None
            if seg is None:
                continue
            if out and abs(out[-1][1] - seg[0]) < 1e-9:
                out[-1] = (out[-1][0], seg[1])
            else:
                out.append(seg)
        return out
