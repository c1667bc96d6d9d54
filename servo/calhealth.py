"""Calibration health while servoing: the epipolar residual of the detected spots.

With a valid weak calibration every detected spot lies on the epipolar line of the beam
direction that made it: ``m_z^T F_c x_c = 0`` (the stereo law's constraint, eqs. 31-33). The
distance (px) of the spot to that line (:func:`servo.calibration.epipolar_residuals_px`) is
detector noise (~0.1 px) while the calibration holds; a camera that was bumped, or a mirror
mount that slipped, moves every spot off its line by the same few pixels. The stereo law then
fights itself (the two errors cannot both vanish) and the laser must not fire.

:class:`CalibrationHealth` keeps, per camera, the residuals of the last ``window`` complete
pairs (every calibrated camera saw the spot) and compares the worst camera's median (robust
to a wrong detection now and then) with ``limit_px``, with hysteresis: it turns not-ok above
``limit_px`` and ok again only below ``clear_px``. It is pure: the loop calls
:meth:`CalibrationHealth.update` with what it already has, and reads :attr:`ok`.

The residual assumes ``m_z`` is the beam of the exposure: while the mirror moves fast the
frame lags the angles; the median over ``window`` pairs absorbs short moves, and the caller
may skip pairs taken while slewing.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from collections.abc import Mapping

import numpy as np

from .calibration import Calibration, epipolar_residuals_px

__all__ = ["CalibrationHealth"]


class CalibrationHealth:
    """Runtime monitor of the epipolar residual (px) of each detected spot pair.

    Parameters
    ----------
    calibration : the weak calibration in use (``F_c``, ``K_c`` per camera).
    limit_px : the worst camera's median residual above which the calibration is reported
        drifted (default 2.0 px: the interlock's firing tolerance; noise is ~0.1 px).
    clear_px : it is reported ok again only below this (default ``0.75 * limit_px``).
    window : number of recent complete pairs the median is taken over.
    min_pairs : pairs needed before a verdict; until then :attr:`ok` stays as it was (True
        at the start: the calibration was accepted when loaded).

    Raises
    ------
    ValueError : an argument out of range (named).
    """

    def __init__(self, calibration: Calibration, *, limit_px: float = 2.0,
                 clear_px: float | None = None, window: int = 25, min_pairs: int = 5) -> None:
        if not isinstance(calibration, Calibration) or not calibration.cameras:
            raise ValueError("calibration must be a servo.calibration.Calibration with cameras")
        if not (math.isfinite(limit_px) and limit_px > 0):
            raise ValueError(f"limit_px must be positive and finite, got {limit_px!r}")
        clear = 0.75 * limit_px if clear_px is None else float(clear_px)
        if not (math.isfinite(clear) and 0 < clear <= limit_px):
            raise ValueError(f"clear_px must be in (0, limit_px], got {clear_px!r}")
        if not (isinstance(window, int) and window >= 1):
            raise ValueError(f"window must be an integer >= 1, got {window!r}")
        if not (isinstance(min_pairs, int) and 1 <= min_pairs <= window):
            raise ValueError(f"min_pairs must be an integer in [1, window], got {min_pairs!r}")
        self.limit_px = float(limit_px)
        self.clear_px = clear
        self.window = window
        self.min_pairs = min_pairs
        self._cams = {c: (np.asarray(cc.F, float), np.asarray(cc.K, float))
                      for c, cc in calibration.cameras.items()}
        self._res: dict[str, deque[float]] = {c: deque(maxlen=window) for c in self._cams}
        self._ok = True
        self._pairs = 0

    @property
    def cameras(self) -> list[str]:
        return list(self._cams)

    def reset(self) -> None:
        """Forget the residuals (after a recalibration) and report ok."""
        for d in self._res.values():
            d.clear()
        self._ok = True
        self._pairs = 0

    def update(self, m_z: np.ndarray, uv_left: np.ndarray | None,
               uv_right: np.ndarray | None = None) -> None:
        """One loop step: the beam direction ``m_z`` (3,) (mirror frame) and the detected
        spots (2,) in px (None when lost). Steps where a calibrated camera lost the spot are
        not counted."""
        self.update_spots(m_z, {"left": uv_left, "right": uv_right})

    def update_spots(self, m_z: np.ndarray, spots_px: Mapping[str, np.ndarray | None]) -> None:
        """:meth:`update` for any camera names: ``spots_px`` camera -> (2,) px or None."""
        z = np.asarray(m_z, float)
        if z.shape != (3,) or not np.all(np.isfinite(z)) or np.linalg.norm(z) == 0:
            raise ValueError(f"m_z must be a finite non-zero 3-vector, got {m_z!r}")
        uvs = {}
        for c in self._cams:
            uv = spots_px.get(c)
            if uv is None:
                return  # an incomplete pair
            uv = np.asarray(uv, float)
            if uv.shape != (2,) or not np.all(np.isfinite(uv)):
                raise ValueError(f"uv_{c} must be a finite (2,) pixel or None, got {uv!r}")
            uvs[c] = uv
        for c, (F, K) in self._cams.items():
            self._res[c].append(float(epipolar_residuals_px(F, K, z[None], uvs[c][None])[0]))
        self._pairs += 1
        if len(next(iter(self._res.values()))) >= self.min_pairs:
            r = self.residual_px
            if self._ok and r > self.limit_px:
                self._ok = False
            elif not self._ok and r < self.clear_px:
                self._ok = True

    @property
    def residuals_px(self) -> dict[str, float | None]:
        """Median residual (px) per camera over the window (None before any pair)."""
        # statistics.median: the same value as numpy's, ~10 x faster on these few values
        # (read by the loop at every pair and by each telemetry message).
        return {c: (float(statistics.median(d)) if d else None) for c, d in self._res.items()}

    @property
    def residual_px(self) -> float | None:
        """The worst camera's median residual (px), None before any pair."""
        vals = [v for v in self.residuals_px.values() if v is not None]
        return max(vals) if vals else None

    @property
    def worst_camera(self) -> str | None:
        r = self.residuals_px
        known = {c: v for c, v in r.items() if v is not None}
        return max(known, key=known.get) if known else None

    @property
    def ok(self) -> bool:
        """False from when the residual passed ``limit_px`` until it is back below
        ``clear_px``; the laser must not be armed while False."""
        return self._ok

    @property
    def n_pairs(self) -> int:
        """Complete pairs seen since the start (or :meth:`reset`)."""
        return self._pairs

    @property
    def message(self) -> str:
        r = self.residual_px
        if r is None:
            return "calibration health: no spot pairs yet"
        if not self._ok:
            return (f"calibration drifted: epipolar residual {r:.1f} px > {self.limit_px:.1f} px "
                    f"in camera {self.worst_camera!r} (a camera was bumped?) - recalibrate")
        return f"calibration ok: epipolar residual {r:.2f} px (limit {self.limit_px:.1f} px)"

    def to_json(self) -> dict:
        r = self.residual_px
        return {
            "ok": self._ok,
            "residual_px": None if r is None else round(r, 3),
            "per_camera_px": {c: None if v is None else round(v, 3)
                              for c, v in self.residuals_px.items()},
            "limit_px": self.limit_px,
            "clear_px": self.clear_px,
            "window": self.window,
            "n_pairs": self._pairs,
            "message": self.message,
        }
