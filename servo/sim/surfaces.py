"""Tissue surfaces of the simulated bench: the paper's planar patch and a curved fold.

Each surface is given in the world frame by a centre, a unit normal pointing towards the
light (the auxiliary mirror) and two in-plane axes; ``(s, t)`` in millimetres along those
axes are the texture coordinates. Ray intersection is closed form, vectorised over rays.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from ..geometry import unit

__all__ = ["PlanarPatch", "SphericalCap", "Surface"]


@dataclass(frozen=True)
class _Frame:
    centre_mm: np.ndarray
    normal: np.ndarray
    axis_s: np.ndarray
    axis_t: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        n = unit(self.normal, "normal")
        s = unit(self.axis_s - (self.axis_s @ n) * n, "axis_s")
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "axis_s", s)
        object.__setattr__(self, "axis_t", np.cross(n, s))
        object.__setattr__(self, "centre_mm", np.asarray(self.centre_mm, dtype=float))


class Surface:
    """Common interface: ``intersect``, ``normal_at``, ``texture_coords``."""

    frame: _Frame
    half_size_mm: tuple[float, float]

    def _place(self, centre_mm: np.ndarray, normal: np.ndarray, axis_s: np.ndarray,
               half_size_mm: tuple[float, float]) -> None:
        self.frame = _Frame(np.asarray(centre_mm, float), np.asarray(normal, float),
                            np.asarray(axis_s, float))
        self.half_size_mm = half_size_mm

    def intersect(self, origins_mm: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameters ``t`` (N,) of the first hit in front of each origin, NaN on a miss.

        origins_mm, dirs : (N, 3) in the world frame; dirs need not be unit.
        """
        raise NotImplementedError

    def normal_at(self, X_mm: np.ndarray) -> np.ndarray:
        """Outward unit normals (N, 3) at surface points (N, 3)."""
        raise NotImplementedError

    def texture_coords(self, X_mm: np.ndarray) -> np.ndarray:
        """(s, t) in mm (N, 2): coordinates of the points projected on the base plane."""
        d = np.atleast_2d(X_mm) - self.frame.centre_mm
        return np.stack([d @ self.frame.axis_s, d @ self.frame.axis_t], axis=-1)

    def _inside(self, X_mm: np.ndarray) -> np.ndarray:
        st = self.texture_coords(X_mm)
        hs, ht = self.half_size_mm
        return (np.abs(st[:, 0]) <= hs) & (np.abs(st[:, 1]) <= ht)

    def shifted(self, offset_mm: float) -> Surface:
        """A copy moved by ``offset_mm`` along its normal (a calibration target at another
        depth)."""
        out = copy.copy(self)
        f = self.frame
        out.frame = _Frame(f.centre_mm + offset_mm * f.normal, f.normal, f.axis_s)
        if isinstance(out, SphericalCap):
            out.sphere_centre_mm = out.frame.centre_mm - out.radius_mm * out.frame.normal
        return out

    def sample_grid(self, n: int = 21) -> tuple[np.ndarray, np.ndarray]:
        """Mesh of the surface for display: vertices (n*n, 3) and triangle faces (M, 3)."""
        hs, ht = self.half_size_mm
        s, t = np.meshgrid(np.linspace(-hs, hs, n), np.linspace(-ht, ht, n), indexing="xy")
        f = self.frame
        base = f.centre_mm + s[..., None] * f.axis_s + t[..., None] * f.axis_t
        base = base.reshape(-1, 3)
        # Drop each base point on the surface along the normal.
        origins = base + 50.0 * f.normal
        hit_t = self.intersect(origins, np.broadcast_to(-f.normal, origins.shape))
        verts = origins - np.nan_to_num(hit_t, nan=50.0)[:, None] * f.normal
        idx = np.arange(n * n).reshape(n, n)
        a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
        faces = np.concatenate(
            [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
        )
        return verts, faces


class PlanarPatch(Surface):
    """Rectangular planar patch (the paper's simplified vocal fold, Section 4.1).

    Parameters
    ----------
    centre_mm : (3,) centre in the world frame.
    normal : (3,) unit normal on the lit side.
    axis_s : (3,) first in-plane axis (projected onto the plane).
    half_size_mm : half extents along ``axis_s`` and ``axis_t``.
    """

    def __init__(
        self,
        centre_mm: np.ndarray,
        normal: np.ndarray,
        axis_s: np.ndarray,
        half_size_mm: tuple[float, float] = (12.0, 12.0),
    ) -> None:
        self._place(centre_mm, normal, axis_s, half_size_mm)

    def intersect(self, origins_mm: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        o = np.atleast_2d(origins_mm)
        d = np.atleast_2d(dirs)
        n = self.frame.normal
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.frame.centre_mm - o) @ n) / denom
        ok = (denom < 0) & (t > 1e-9)  # only the lit side is hit
        t = np.where(ok, t, np.nan)
        X = o + np.nan_to_num(t)[:, None] * d
        return np.where(ok & self._inside(X), t, np.nan)

    def normal_at(self, X_mm: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.frame.normal, np.atleast_2d(X_mm).shape).copy()


class SphericalCap(Surface):
    """A bulging fold: the cap of a sphere of radius ``radius_mm`` whose apex is ``centre_mm``,
    bulging along ``normal``, cut by the rectangle ``half_size_mm`` of the base plane."""

    def __init__(
        self,
        centre_mm: np.ndarray,
        normal: np.ndarray,
        axis_s: np.ndarray,
        half_size_mm: tuple[float, float] = (12.0, 12.0),
        radius_mm: float = 30.0,
    ) -> None:
        if not radius_mm > max(half_size_mm):
            raise ValueError("radius_mm must exceed the half sizes of the cap")
        self._place(centre_mm, normal, axis_s, half_size_mm)
        self.radius_mm = float(radius_mm)
        self.sphere_centre_mm = self.frame.centre_mm - self.radius_mm * self.frame.normal

    def intersect(self, origins_mm: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        o = np.atleast_2d(origins_mm)
        d = np.atleast_2d(dirs)
        oc = o - self.sphere_centre_mm
        a = np.einsum("ij,ij->i", d, d)
        b = np.einsum("ij,ij->i", oc, d)
        c = np.einsum("ij,ij->i", oc, oc) - self.radius_mm**2
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / a  # nearer root: the outer side of the sphere
        ok = (disc >= 0) & (t > 1e-9)
        X = o + np.nan_to_num(t)[:, None] * d
        # Keep the half of the sphere that faces the lit side, inside the rectangle.
        ok &= ((X - self.sphere_centre_mm) @ self.frame.normal) > 0
        return np.where(ok & self._inside(X), t, np.nan)

    def normal_at(self, X_mm: np.ndarray) -> np.ndarray:
        return unit(np.atleast_2d(X_mm) - self.sphere_centre_mm, "X_mm")
