"""Control laws: beam angular velocity from image errors (paper Sections 3.6-3.8).

All laws return ``omega`` (3,), the angular velocity of the *beam* in the steering-mirror
frame ``m`` in rad/s, orthogonal to the beam ``m_z``; the beam then moves as
``m_z_dot = omega x m_z`` (eq. 28). :meth:`servo.mirror.TipTiltGeometry.rates_from_omega`
turns it into axis rates.

Inputs are unit bearings ``x = K^-1 p / |K^-1 p|`` (eq. 7) in the camera frame. Bad shapes,
non-finite values and zero vectors raise ValueError naming the argument.

Monocular geodesic law: derivation (replaces the printed eq. 30, which does not converge)
-------------------------------------------------------------------------------------
With the pseudo-control of eq. (20), ``x_dot = zeta x x`` with ``zeta = lambda e_geo`` and
``e_geo = x x x*`` (eq. 19), ``x`` slides along the great circle through ``x*``:
``x_dot = lambda (x* - (x . x*) x)``, so the angle ``theta`` between them obeys
``theta_dot = -lambda sin(theta)`` and a great circle projects to a straight image line.

In the virtual scene (eqs. 17-18) the camera and the steering mirror look at the same
virtual spot ``X_R``. Neglecting their separation against the depth (eq. 27's ``lambda' =
lambda delta_c / delta_m``), the spot bearings are related by the fixed rotation
``x = c_R_m m_z``. The beam moves as ``m_z_dot = omega x m_z`` (eq. 28), hence
``x_dot = (c_R_m omega) x x``. Equating with ``zeta x x`` gives ``c_R_m omega = zeta`` up to a
component along ``x`` that does not move ``x``:

    omega = lambda' m_R_c e_geo,   with its component along m_z removed.

(The printed eq. 30, ``omega = -lambda' e_geo x z``, makes omega orthogonal to the rotation
axis it should be: the spot orbits the target instead of converging.)

Stereo law (eqs. 31-38)
-----------------------
Epipolar constraint of camera ``c`` with the steering mirror seen as a camera of bearing
``m_z`` (eq. 13): ``m_z^T F_c x_c = 0``. Its time derivative with ``m_z_dot = omega x m_z``:

    omega . (m_z x F_c x_c) = -m_z^T F_c x_dot_c,      c = L, R,

and ``omega . m_z = 0``: a 3x3 linear system (eq. 34 is its closed form). The desired image
motions come from the geodesic errors (eqs. 35-38, mu = 0):
``x_dot_c = -lambda x*_c x e_c = -lambda (x_c - (x_c . x*_c) x*_c)``.
Only F_L, F_R and m_z enter: no pose, no depth, no auxiliary-mirror location.

Tracking a moving desired point: velocity feed-forward
------------------------------------------------------
When the desired bearing moves, ``x*(t)`` with a known velocity ``x*_dot`` (tangent to the
sphere at ``x*``; the loop gets it from the goal's pixel velocity ``p*_dot`` as ``x*_dot =
(I - x* x*^T) K^-1 (p*_dot, 0) / |K^-1 (p*, 1)|``), a law that only closes on the error lags
``|x*_dot| / lambda`` behind (10 px at 100 px/s and lambda = 10/s). Each law takes an optional
``x*_dot`` and asks for the image motion

    x_dot = x*_dot + (the law's feedback term),

so the error ``e = x - x*`` obeys ``e_dot = -lambda e`` to first order whatever ``x*_dot``:
the spot moves with the desired point and the error left is that of the feedback alone.

- Stereo (eqs. 31-38): ``x_dot_c = x*_dot_c - lambda (x_c - (x_c . x*_c) x*_c)`` into the same
  3x3 system. The system fixes omega from the components of ``x_dot_L``, ``x_dot_R`` across
  their epipolar lines (``z^T F_c x_dot_c``); the components along them are what the tissue
  depth imposes. They agree with the asked ones when the moving pair is epipolar-consistent
  at every instant, i.e. ``(x*_L(t), x*_R(t))`` are the images of one moving tissue point.
  :class:`servo.goals.PathGoal` keeps it so: the follower path is matched to the lead's
  vertex by vertex and both desired points advance at the same fraction of each segment, so
  they are the images of the same point of the segment (to the curvature of the segment's
  image, negligible for vertices a few px apart); their velocities are the same fraction
  per second of matched segments.
- Mono geodesic: with ``x_dot = Omega x x``, ``Omega = c_R_m omega`` (module derivation
  above), the least ``Omega`` giving the tangent motion ``v = lambda (x* - (x . x*) x) +
  x*_dot`` is ``Omega = x x v = lambda e_geo + x x x*_dot``, hence
  ``omega = m_R_c (lambda e_geo + x x x*_dot)``, its component along ``m_z`` removed.
- Adaptive mono (Broyden): the feed-forward goes through the estimated Jacobian like the
  feedback, ``m_z_dot = A^-1 B_x (lambda (x* - (x . x*) x) + x*_dot)``: the rotation model
  is refined where the camera-pivot parallax makes it wrong, and a wrong feed-forward would
  otherwise leave a lag proportional to the speed.
- Linear laws (normalised coordinates ``s = (x1/x3, x2/x3)``): ``s_dot = s*_dot - lambda (s -
  s*)`` with ``s*_dot = (x*_dot_12 - s* x*_dot_3) / x*_3``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "AdaptiveMonoGeodesicLaw",
    "MonoGeodesicLaw",
    "MonoLinearLaw",
    "StereoEpipolarLaw",
    "StereoLinearLaw",
    "geodesic_error",
]


def _array3(value: object, name: str) -> np.ndarray:
    """``value`` as a float (3,) array; ValueError naming ``name`` otherwise."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric 3-vector") from exc
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    return arr


def _vec3(value: object, name: str) -> np.ndarray:
    arr = _array3(value, name)
    n = math.sqrt(arr[0] * arr[0] + arr[1] * arr[1] + arr[2] * arr[2])
    if not math.isfinite(n):
        raise ValueError(f"{name} must be finite")
    if n == 0.0:
        raise ValueError(f"{name} must not be the zero vector")
    return arr / n


def _image_bearing(value: object, name: str) -> np.ndarray:
    x = _vec3(value, name)
    if x[2] <= 0.0:
        raise ValueError(f"{name} must point in front of the camera (positive z)")
    return x


def _matrix3(value: object, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric 3x3 matrix") from exc
    if arr.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    if not np.any(arr):
        raise ValueError(f"{name} must not be zero")
    return arr


def _gain(value: object) -> float:
    try:
        g = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError("gain must be a number") from exc
    if not (math.isfinite(g) and g > 0.0):
        raise ValueError(f"gain must be positive and finite, got {value!r}")
    return g


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross has a large fixed overhead for single 3-vectors; this is ~10x faster.
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def geodesic_error(x: np.ndarray, x_star: np.ndarray) -> np.ndarray:
    """Geodesic error ``e_geo = x x x*`` (eqs. 19, 35): the axis of the shortest arc from ``x``
    to ``x*`` scaled by the sine of its angle."""
    return _cross(x, x_star)


def _rate(value: object, name: str) -> np.ndarray:
    """An optional bearing velocity (3,) (the desired point's ``x*_dot``): zeros when None."""
    if value is None:
        return np.zeros(3)
    arr = _array3(value, name)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def _normalised_rate(x_star: np.ndarray, x_star_dot: np.ndarray) -> np.ndarray:
    """``d/dt (x*_1 / x*_3, x*_2 / x*_3, 1)`` = (s*_dot, 0)."""
    s = x_star / x_star[2]
    return np.array([(x_star_dot[0] - s[0] * x_star_dot[2]) / x_star[2],
                     (x_star_dot[1] - s[1] * x_star_dot[2]) / x_star[2], 0.0])


def _remove_along(omega: np.ndarray, z: np.ndarray) -> np.ndarray:
    return omega - (omega @ z) * z


def _solve_epipolar(
    z: np.ndarray,
    F_left: np.ndarray,
    x_left: np.ndarray,
    xdot_left: np.ndarray,
    F_right: np.ndarray,
    x_right: np.ndarray,
    xdot_right: np.ndarray,
) -> np.ndarray:
    """omega (3,) from ``omega . (z x F_c x_c) = -z^T F_c xdot_c`` (c = L, R), ``omega . z = 0``.

    Closed form by Cramer's rule (the rows' cross products), as in eq. (34).
    """
    a1 = _cross(z, F_left @ x_left)
    a2 = _cross(z, F_right @ x_right)
    b1 = -(z @ (F_left @ xdot_left))
    b2 = -(z @ (F_right @ xdot_right))
    a2xz = _cross(a2, z)
    zxa1 = _cross(z, a1)
    det = a1 @ a2xz
    scale = math.sqrt((a1 @ a1) * (a2 @ a2))
    if not abs(det) > 1e-9 * scale:
        raise ValueError(
            "epipolar geometry is degenerate here: the two epipolar constraints are parallel"
        )
    return (b1 * a2xz + b2 * zxa1) / det


class MonoGeodesicLaw:
    """Monocular geodesic law (eqs. 19-29, with the corrected eq. 30; see module docstring).

    Parameters
    ----------
    gain : lambda' > 0 in 1/s: the exponential decay rate of the image error.
    c_R_m : (3, 3) rotation from the steering-mirror frame to the camera frame; a rough
        estimate is enough (identity when the camera and the beam look the same way).
    """

    def __init__(self, gain: float, c_R_m: np.ndarray | None = None) -> None:
        self.gain = _gain(gain)
        R = np.eye(3) if c_R_m is None else _matrix3(c_R_m, "c_R_m")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("c_R_m must be a rotation matrix")
        self.c_R_m = R
        self.m_R_c = R.T.copy()

    def omega(self, x: np.ndarray, x_star: np.ndarray, m_z: np.ndarray,
              x_star_dot: np.ndarray | None = None) -> np.ndarray:
        """Beam angular velocity (3,) in rad/s, mirror frame.

        Parameters
        ----------
        x, x_star : (3,) current and desired unit bearings of the spot, camera frame.
        m_z : (3,) unit beam direction, mirror frame.
        x_star_dot : (3,) velocity of the desired bearing (1/s), fed forward; None: a fixed
            desired point.
        """
        x = _image_bearing(x, "x")
        x_star = _image_bearing(x_star, "x_star")
        z = _vec3(m_z, "m_z")
        w = self.gain * geodesic_error(x, x_star)
        if x_star_dot is not None:
            w = w + _cross(x, _rate(x_star_dot, "x_star_dot"))
        return _remove_along(self.m_R_c @ w, z)


class _StereoLaw:
    """Shared constructor of the stereo laws: two fundamental matrices and a gain."""

    def __init__(self, F_left: np.ndarray, F_right: np.ndarray, gain: float) -> None:
        self.F_left = _matrix3(F_left, "F_left")
        self.F_right = _matrix3(F_right, "F_right")
        self.gain = _gain(gain)


class StereoEpipolarLaw(_StereoLaw):
    """Stereo ("trifocal") geodesic law, eqs. (31)-(38), from fundamental matrices only.

    Parameters
    ----------
    F_left, F_right : (3, 3) fundamental matrices between the steering mirror and each camera
        on unit bearings, ``m_z^T F_c x_c = 0`` (from :mod:`servo.calibration`).
    gain : lambda > 0 in 1/s.
    """

    def omega(
        self,
        x_left: np.ndarray,
        x_right: np.ndarray,
        x_left_star: np.ndarray,
        x_right_star: np.ndarray,
        m_z: np.ndarray,
        x_left_star_dot: np.ndarray | None = None,
        x_right_star_dot: np.ndarray | None = None,
    ) -> np.ndarray:
        """Beam angular velocity (3,) in rad/s in the mirror frame.

        The desired pair ``(x_left_star, x_right_star)`` must be epipolar-consistent (the two
        images of one point), otherwise the two errors fight; so must a moving pair with its
        velocities ``x_*_star_dot`` (fed forward, see the module docstring).
        """
        xl = _image_bearing(x_left, "x_left")
        xr = _image_bearing(x_right, "x_right")
        xls = _image_bearing(x_left_star, "x_left_star")
        xrs = _image_bearing(x_right_star, "x_right_star")
        z = _vec3(m_z, "m_z")
        lam = self.gain
        xdot_l = -lam * (xl - (xl @ xls) * xls)  # eq. (38), mu = 0
        xdot_r = -lam * (xr - (xr @ xrs) * xrs)
        if x_left_star_dot is not None:
            xdot_l = xdot_l + _rate(x_left_star_dot, "x_left_star_dot")
        if x_right_star_dot is not None:
            xdot_r = xdot_r + _rate(x_right_star_dot, "x_right_star_dot")
        return _solve_epipolar(z, self.F_left, xl, xdot_l, self.F_right, xr, xdot_r)


def _normalised(x: np.ndarray) -> np.ndarray:
    return x / x[2]


class MonoLinearLaw:
    """Baseline of the earlier work (ref. [9]): exponential decay of the *linear* error in
    normalised image coordinates ``s = (x1/x3, x2/x3)``, ``s_dot = -lambda (s - s*)``.

    Under ``x_dot = Omega x x`` with ``Omega = c_R_m omega``, ``s_dot = L Omega`` with
    ``L = (1/x3) [I_2 | -s] (-[x]x)``; ``Omega`` is the least-norm solution.
    """

    def __init__(self, gain: float, c_R_m: np.ndarray | None = None) -> None:
        self._geo = MonoGeodesicLaw(gain, c_R_m)
        self.gain = self._geo.gain
        self.c_R_m = self._geo.c_R_m

    def omega(self, x: np.ndarray, x_star: np.ndarray, m_z: np.ndarray,
              x_star_dot: np.ndarray | None = None) -> np.ndarray:
        x = _image_bearing(x, "x")
        x_star = _image_bearing(x_star, "x_star")
        z = _vec3(m_z, "m_z")
        s = _normalised(x)
        s_dot = -self.gain * (s[:2] - _normalised(x_star)[:2])
        if x_star_dot is not None:
            s_dot = s_dot + _normalised_rate(x_star, _rate(x_star_dot, "x_star_dot"))[:2]
        x_n = s  # the interaction matrix is homogeneous of degree 0 in x: use x3 = 1
        L = np.array([[1.0, 0.0, -x_n[0]], [0.0, 1.0, -x_n[1]]]) @ np.array(
            [[0.0, x_n[2], -x_n[1]], [-x_n[2], 0.0, x_n[0]], [x_n[1], -x_n[0], 0.0]]
        )
        Omega = L.T @ np.linalg.solve(L @ L.T, s_dot)
        return _remove_along(self._geo.m_R_c @ Omega, z)


class StereoLinearLaw(_StereoLaw):
    """Baseline stereo law of ref. [9]: the same epipolar system as :class:`StereoEpipolarLaw`
    driven by linear errors in normalised coordinates, ``x = (s, 1)``, ``x_dot = (-lambda (s -
    s*), 0)``."""

    def omega(
        self,
        x_left: np.ndarray,
        x_right: np.ndarray,
        x_left_star: np.ndarray,
        x_right_star: np.ndarray,
        m_z: np.ndarray,
        x_left_star_dot: np.ndarray | None = None,
        x_right_star_dot: np.ndarray | None = None,
    ) -> np.ndarray:
        sl = _normalised(_image_bearing(x_left, "x_left"))
        sr = _normalised(_image_bearing(x_right, "x_right"))
        xls = _image_bearing(x_left_star, "x_left_star")
        xrs = _image_bearing(x_right_star, "x_right_star")
        sls, srs = _normalised(xls), _normalised(xrs)
        z = _vec3(m_z, "m_z")
        sdot_l = -self.gain * (sl - sls)  # third component is 0: s stays on the plane x3 = 1
        sdot_r = -self.gain * (sr - srs)
        if x_left_star_dot is not None:
            sdot_l = sdot_l + _normalised_rate(xls, _rate(x_left_star_dot, "x_left_star_dot"))
        if x_right_star_dot is not None:
            sdot_r = sdot_r + _normalised_rate(xrs, _rate(x_right_star_dot,
                                                          "x_right_star_dot"))
        return _solve_epipolar(z, self.F_left, sl, sdot_l, self.F_right, sr, sdot_r)


def _tangent_basis(v: np.ndarray) -> np.ndarray:
    """Two unit vectors (2, 3) spanning the plane orthogonal to the unit vector ``v``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(v[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _cross(v, a)
    e1 /= math.sqrt(e1 @ e1)
    return np.stack([e1, _cross(v, e1)])


class AdaptiveMonoGeodesicLaw:
    """Monocular geodesic law with the image Jacobian estimated on line (Broyden).

    :class:`MonoGeodesicLaw` assumes ``x = c_R_m m_z`` (camera at the pivot). With the
    camera a few mm from the pivot and a tilted tissue, the spot also slides along the
    camera's epipolar line as its depth changes; that term is the ``k x`` of eq. (23), which
    the paper suggests "to estimate and compensate for the surface shape". Here the 2x2 map
    ``A`` from beam motion to image motion (both in tangent planes of their unit spheres) is
    started at the rotation model ``c_R_m`` and refined each period from the measured beam
    motion ``dz`` and spot motion ``dx``: ``A += (dx - A dz) dz^T / |dz|^2`` (only when the
    beam moved more than ``min_step_rad``, so detection noise does not drive it). The
    desired image motion is that of eq. (20), ``x_dot = lambda (x* - (x . x*) x)``, and
    ``omega = m_z x m_z_dot`` with ``m_z_dot = A^-1 x_dot``.

    Same interface as :class:`MonoGeodesicLaw`; call :meth:`reset` when the geometry changes.
    """

    def __init__(self, gain: float, c_R_m: np.ndarray | None = None, *,
                 min_step_rad: float = 1e-3) -> None:
        self._base = MonoGeodesicLaw(gain, c_R_m)
        self.gain = self._base.gain
        self.c_R_m = self._base.c_R_m
        if not (math.isfinite(min_step_rad) and min_step_rad > 0):
            raise ValueError("min_step_rad must be positive and finite")
        self.min_step_rad = float(min_step_rad)
        self.reset()

    def reset(self) -> None:
        self.A: np.ndarray | None = None
        self._prev: tuple[np.ndarray, np.ndarray] | None = None

    def omega(self, x: np.ndarray, x_star: np.ndarray, m_z: np.ndarray,
              x_star_dot: np.ndarray | None = None) -> np.ndarray:
        x = _image_bearing(x, "x")
        x_star = _image_bearing(x_star, "x_star")
        z = _vec3(m_z, "m_z")
        Bx, Bz = _tangent_basis(x), _tangent_basis(z)
        if self.A is None:
            self.A = Bx @ self.c_R_m @ Bz.T
        elif self._prev is not None:
            xp, zp = self._prev
            dz = Bz @ (z - zp)
            n2 = dz @ dz
            if n2 > self.min_step_rad**2:
                dx = Bx @ (x - xp)
                A_new = self.A + np.outer(dx - self.A @ dz, dz) / n2
                if abs(np.linalg.det(A_new)) > 0.25:  # a glitch must not make A singular
                    self.A = A_new
        if self._prev is None or np.linalg.norm(Bz @ (z - self._prev[1])) > self.min_step_rad:
            self._prev = (x, z)
        x_dot = self.gain * (x_star - (x @ x_star) * x)
        if x_star_dot is not None:  # through the estimated Jacobian, like the feedback
            x_dot = x_dot + _rate(x_star_dot, "x_star_dot")
        z_dot = Bz.T @ np.linalg.solve(self.A, Bx @ x_dot)
        return _cross(z, z_dot)
