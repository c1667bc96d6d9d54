"""Physiological motion of the simulated tissue: breathing, pulsation, drift, bending.

The paper leaves tissue motion to future work (Section 6); a clinical console meets it at
once. :class:`TissueMotion` gives, at a time, a rigid displacement of the whole fold and a
small bending of its surface; :class:`MovingSurface` applies it to a rest surface
(:mod:`servo.sim.surfaces`) so that everything that ray traces the tissue (the beam's hit
point, the rendered images, the ground truth of a tissue point) sees the same moving fold.

Material coordinates: a point of the tissue is named by its rest-pose texture coordinates
``(s, t)`` in mm (:meth:`Surface.texture_coords`); it keeps them while the tissue moves, so
"where the clicked tissue point is now" is :meth:`MovingSurface.material2world_mm`.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .surfaces import Surface

__all__ = ["MAX_AMPLITUDE_MM", "MOTION_PRESETS", "MovingSurface", "TissueMotion",
           "amplitude_problem", "tissue_motion"]

MotionPreset = Literal["none", "breathing", "pulse", "all"]
MOTION_PRESETS: tuple[str, ...] = ("none", "breathing", "pulse", "all")


# The largest amplitude (mm) of any motion term (and drift rate, mm/s) accepted.
MAX_AMPLITUDE_MM = 10.0


@dataclass(frozen=True)
class TissueMotion:
    """Periodic motion of the fold, in the rest surface's frame (s, t in-plane, n normal).

    Amplitudes are peak displacements (half of peak-to-peak), in mm; frequencies in Hz.

    - breathing: ``breathing_mm`` at ``breathing_hz`` along ``breathing_dir`` (s, t, n):
      mostly across the fold (the folds open and close), partly in depth;
    - pulsation: ``pulse_mm`` at ``pulse_hz`` along ``pulse_dir``, a sharper waveform
      (a raised cosine, as a pulse wave);
    - drift: ``drift_mm_s`` along ``drift_dir``, turning back every ``drift_period_s`` (a
      triangle wave, so that a long run does not walk off the fold);
    - bending: the surface bulges along its normal by ``bend_mm`` at the centre, falling as
      a Gaussian of width ``bend_width_mm``, in phase with breathing (the fold is not a rigid
      plate: points move by different amounts).
    """

    breathing_mm: float = 0.0
    breathing_hz: float = 0.25
    breathing_dir: tuple[float, float, float] = (0.8, 0.2, 0.56)
    pulse_mm: float = 0.0
    pulse_hz: float = 1.2
    pulse_dir: tuple[float, float, float] = (0.3, 0.6, 0.74)
    drift_mm_s: float = 0.0
    drift_dir: tuple[float, float, float] = (0.0, 1.0, 0.0)
    drift_period_s: float = 40.0
    bend_mm: float = 0.0
    bend_width_mm: float = 6.0

    def __post_init__(self) -> None:
        for name in ("breathing_mm", "pulse_mm", "drift_mm_s", "bend_mm"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v)
                    and 0 <= v <= MAX_AMPLITUDE_MM):
                raise ValueError(f"{name} must be in [0, {MAX_AMPLITUDE_MM:g}], got {v!r}")
        for name in ("breathing_hz", "pulse_hz"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 < v <= 10):
                raise ValueError(f"{name} must be in (0, 10] Hz, got {v!r}")
        for name in ("drift_period_s", "bend_width_mm"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        for name in ("breathing_dir", "pulse_dir", "drift_dir"):
            d = np.asarray(getattr(self, name), float)
            if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
                raise ValueError(f"{name} must be a non-zero 3-vector, got {d.tolist()!r}")

    @property
    def moving(self) -> bool:
        return any((self.breathing_mm, self.pulse_mm, self.drift_mm_s, self.bend_mm))

    def _phase_breathing(self, t_s: float) -> float:
        return math.sin(2 * math.pi * self.breathing_hz * t_s)

    def offset_stn_mm(self, t_s: float) -> np.ndarray:
        """Rigid displacement (3,) of the fold at ``t_s``, in (s, t, n) components (mm)."""
        d = np.zeros(3)
        if self.breathing_mm:
            d += self.breathing_mm * self._phase_breathing(t_s) * _unit(self.breathing_dir)
        if self.pulse_mm:
            # Raised cosine to the 4th: a short systolic push, a long rest, within [-1, 1].
            c = 0.5 * (1 + math.cos(2 * math.pi * self.pulse_hz * t_s))
            d += self.pulse_mm * (2 * c**4 - 1) * _unit(self.pulse_dir)
        if self.drift_mm_s:
            p = self.drift_period_s
            tri = abs((((t_s + p / 4) / p) % 1.0) * 2 - 1) * 2 - 1  # 0 at t = 0, -1 .. 1
            d += self.drift_mm_s * p / 4 * -tri * _unit(self.drift_dir)
        return d

    def bend_mm_at(self, st_mm: np.ndarray, t_s: float) -> np.ndarray:
        """Normal displacement (N,) mm of material points ``st_mm`` (N, 2) from bending."""
        if not self.bend_mm:
            return np.zeros(len(st_mm))
        r2 = (np.asarray(st_mm, float) ** 2).sum(axis=-1)
        amp = self.bend_mm * 0.5 * (1 + self._phase_breathing(t_s))  # 0 .. bend_mm
        return amp * np.exp(-0.5 * r2 / self.bend_width_mm**2)


def amplitude_problem(*, breathing_mm: float, pulse_mm: float) -> str | None:
    """What is wrong with the command lines' ``--breathing-mm`` / ``--pulse-mm`` (the checks
    of :class:`TissueMotion`, named as the options), or None."""
    for option, v in (("--breathing-mm", breathing_mm), ("--pulse-mm", pulse_mm)):
        if not (isinstance(v, int | float) and math.isfinite(v) and 0 <= v <= MAX_AMPLITUDE_MM):
            return f"{option} must be in [0, {MAX_AMPLITUDE_MM:g}] mm, got {v!r}"
    return None


def tissue_motion(preset: MotionPreset | str, *, breathing_mm: float = 2.0,
                  pulse_mm: float = 0.2, drift_mm_s: float = 0.05,
                  bend_mm: float | None = None) -> TissueMotion | None:
    """The motion of a ``--tissue-motion`` preset: ``"none"`` (None), ``"breathing"``
    (breathing and its bending), ``"pulse"`` (pulsation), ``"all"`` (both, and a slow
    drift of ``drift_mm_s``, back and forth over 40 s: 0.5 mm each way by default).
    ``bend_mm`` defaults to 10 % of ``breathing_mm``."""
    if preset not in MOTION_PRESETS:
        raise ValueError(f"tissue motion must be one of {list(MOTION_PRESETS)}, got {preset!r}")
    if preset == "none":
        return None
    bend = 0.1 * breathing_mm if bend_mm is None else bend_mm
    breath = preset in ("breathing", "all")
    return TissueMotion(breathing_mm=breathing_mm if breath else 0.0,
                        pulse_mm=pulse_mm if preset in ("pulse", "all") else 0.0,
                        drift_mm_s=drift_mm_s if preset == "all" else 0.0,
                        bend_mm=bend if breath else 0.0)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


class MovingSurface(Surface):
    """A rest :class:`Surface` moved by a :class:`TissueMotion`; :attr:`time_s` is set by the
    bench as its clock advances.

    The intersection shifts the rays into the rest pose (the rigid part, exact) and then
    corrects for the bending along the normal by two fixed-point steps: on a plane the
    error is the bending's slope squared (1e-6 mm for the default 0.2 mm bulge); on a cap,
    whose normal turns away from the fold's axis, about 1e-4 mm.
    """

    def __init__(self, rest: Surface, motion: TissueMotion, *, time_s: float = 0.0) -> None:
        self.rest = rest
        self.motion = motion
        self.half_size_mm = rest.half_size_mm
        self.time_s = float(time_s)

    @property
    def frame(self):  # the rest frame, displaced: centre moved, axes unchanged
        f = self.rest.frame
        out = copy.copy(f)
        object.__setattr__(out, "centre_mm", f.centre_mm + self.offset_mm())
        return out

    def offset_mm(self, t_s: float | None = None) -> np.ndarray:
        """World displacement (3,) of the rigid part at ``t_s`` (default now)."""
        f = self.rest.frame
        s, t, n = self.motion.offset_stn_mm(self.time_s if t_s is None else t_s)
        return s * f.axis_s + t * f.axis_t + n * f.normal

    def intersect(self, origins_mm: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        o = np.atleast_2d(origins_mm) - self.offset_mm()
        d = np.atleast_2d(dirs)
        t = self.rest.intersect(o, d)
        if not self.motion.bend_mm:
            return t
        n = self.rest.frame.normal
        dn = d @ n
        t0 = t
        for _ in range(2):
            X = o + np.nan_to_num(t)[:, None] * d
            w = self.motion.bend_mm_at(self.rest.texture_coords(X), self.time_s)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = t0 + w / dn
        return t

    def normal_at(self, X_mm: np.ndarray) -> np.ndarray:
        return self.rest.normal_at(np.atleast_2d(X_mm) - self.offset_mm())

    def texture_coords(self, X_mm: np.ndarray) -> np.ndarray:
        """Material coordinates (N, 2) mm of world points on the moving surface."""
        return self.rest.texture_coords(np.atleast_2d(X_mm) - self.offset_mm())

    def _inside(self, X_mm: np.ndarray) -> np.ndarray:
        return self.rest._inside(np.atleast_2d(X_mm) - self.offset_mm())

    def shifted(self, offset_mm: float) -> MovingSurface:
        return MovingSurface(self.rest.shifted(offset_mm), self.motion, time_s=self.time_s)

    def material2world_mm(self, st_mm: np.ndarray, t_s: float | None = None) -> np.ndarray:
        """World positions (N, 3) mm at ``t_s`` (default now) of material points (N, 2).

        The point of the rest surface above ``(s, t)`` (dropped along the normal, as the
        texture is), displaced rigidly and bent along the normal."""
        t_s = self.time_s if t_s is None else t_s
        st = np.atleast_2d(np.asarray(st_mm, float))
        f = self.rest.frame
        base = f.centre_mm + st[:, :1] * f.axis_s + st[:, 1:2] * f.axis_t
        origins = base + 50.0 * f.normal
        hit = self.rest.intersect(origins, np.broadcast_to(-f.normal, origins.shape))
        rest_X = origins - hit[:, None] * f.normal
        w = self.motion.bend_mm_at(st, t_s)
        return rest_X + self.offset_mm(t_s) + w[:, None] * f.normal
