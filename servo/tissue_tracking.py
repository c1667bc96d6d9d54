"""Targets, paths and zones that stay on moving tissue: tracking by the tissue's texture.

The paper servos to fixed pixels (Section 3); the vocal folds move with breathing and the
heartbeat, so a pixel clicked on the tissue is soon somewhere else. Here each camera's
tissue is tracked by its texture, and whatever the surgeon drew is *anchored* to it:

- :class:`ImageTracker` (one camera): corner features of the tissue, chosen in a
  *reference* image, are followed in every new frame by pyramidal Lucas-Kanade
  (``cv2.calcOpticalFlowPyrLK``) **from the reference image**, not from the previous frame,
  so that their positions do not drift over a long session; each is checked
  forward-backward, and the ones near the laser spot are left out (the spot would drag
  them);
- :class:`Anchor`: points drawn at some moment (a target, a path, a zone) in each camera;
  the features around them (within ``radius_px``) give a local affine map
  ``A_t`` (reference -> now, ``cv2.estimateAffine2D`` with RANSAC), so the drawn points
  now are ``A_t A_0^-1 p`` (``A_0``: the map when they were drawn), and their velocity
  ``dA/dt A_0^-1 p`` is fed forward to the control law (:mod:`servo.goals`);
- an anchor is *lost* when too few features around it track, or they disagree with one
  affine map (an instrument over the tissue, smoke, a reflection): the loop then does not
  emit (:class:`servo.safety.FireConditions` ``anchored``) until it is found again or
  drawn again;
- :class:`AnchoredGoal`: any goal (:mod:`servo.goals`) whose pixels move with an anchor.

Everything is pure NumPy/OpenCV, in the caller's thread; :class:`TissueTracker` holds one
:class:`ImageTracker` per camera and updates every live anchor on each new frame pair.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["Anchor", "AnchorError", "AnchoredGoal", "ImageTracker", "TissueTracker",
           "TrackingConfig", "to_grey"]


class AnchorError(Exception):
    """An anchor cannot be placed (too little texture around the points)."""


@dataclass(frozen=True)
class TrackingConfig:
    """Settings of the texture tracking (pixels of a 640x480 image, about 20 px/mm).

    max_features : corners chosen in the reference image (``cv2.goodFeaturesToTrack``).
    min_distance_px : least distance between two of them.
    win_px, levels : the Lucas-Kanade window and pyramid levels (up to 2**levels * win / 2
        px of motion between the reference and a frame is found: about 80 px, 4 mm).
    fb_max_px : forward-backward error above which a feature is not used in a frame.
    spot_mask_px : features closer than this to the laser spot (in the frame, or in the
        reference image) are not used (the spot would drag their window).
    radius_px : the features within this distance of an anchor's points make its map.
    min_inliers : fewer RANSAC inliers than this and the anchor is lost.
    max_rms_px : the inliers' RMS distance from the fitted map above which it is lost.
    min_grey : darker pixels are not tissue (the endoscope's housing, beyond the fold).
    """

    max_features: int = 1200
    quality: float = 0.01
    min_distance_px: float = 6.0
    win_px: int = 21
    levels: int = 3
    fb_max_px: float = 0.25
    spot_mask_px: float = 18.0
    radius_px: float = 45.0
    min_inliers: int = 8
    max_rms_px: float = 0.5
    min_grey: int = 45

    def __post_init__(self) -> None:
        for name in ("min_distance_px", "fb_max_px", "spot_mask_px", "radius_px",
                     "max_rms_px", "quality"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        for name in ("max_features", "win_px", "levels", "min_inliers"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.min_inliers < 3:
            raise ValueError("min_inliers must be >= 3 (an affine map has 6 parameters)")


def to_grey(image: np.ndarray) -> np.ndarray:
    """uint8 grey (H, W) of a BGR (H, W, 3) or grey (H, W) uint8 image."""
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 2:
        return image
    raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {image.shape}")


def band_pass(grey: np.ndarray) -> np.ndarray:
    """The image the features are tracked in (H, W) uint8: ``128 + 3 (G_1.2 - box_17)``.

    Lucas-Kanade assumes a pattern that keeps its grey levels; the tissue's light does not
    move with it (the lamp, the vignetting and the shading are the endoscope's), and a fold
    moved by 2 mm is a few per cent darker or brighter. The band-pass keeps the texture and
    drops that slow shading (forward-backward error on the simulated fold 2 mm away from
    its reference pose: median 0.52 px on grey levels, 0.013 px band-passed), and the small
    blur takes the sensor noise off the corners."""
    fine = cv2.GaussianBlur(grey, (5, 5), 1.2)
    coarse = cv2.blur(grey, (17, 17))
    return cv2.addWeighted(fine, 3.0, coarse, -3.0, 128.0)


def _affine_apply(A: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ A[:, :2].T + A[:, 2]


def _affine_inverse(A: np.ndarray) -> np.ndarray:
    L = np.linalg.inv(A[:, :2])
    return np.hstack([L, -(L @ A[:, 2])[:, None]])


class ImageTracker:
    """Texture features of one camera's tissue, followed from a reference image.

    Positions are pixels (OpenCV convention). :meth:`start` picks the reference; then
    :meth:`update` with every new frame. Only the features near live anchors are followed
    in every frame (in a crop around them: about 0.3 ms); :meth:`track_all` brings the
    others up to date when a new anchor needs them.
    """

    def __init__(self, config: TrackingConfig | None = None) -> None:
        self.config = config or TrackingConfig()
        self.reference: np.ndarray | None = None  # band-passed (band_pass)
        self.ref_pts = np.zeros((0, 2), np.float32)  # (N, 2) in the reference image
        self.pts = np.zeros((0, 2), np.float32)  # (N, 2) now (last good estimate)
        self.vel = np.zeros((0, 2), np.float32)  # (N, 2) px/s, between their last two frames
        self.good = np.zeros(0, bool)  # tracked in the last frame
        self._seen_s = np.zeros(0)  # when each was last tracked
        self.last: np.ndarray | None = None  # the last frame (grey or BGR, as given)
        self.t_s: float | None = None
        self.frames = 0

    @property
    def started(self) -> bool:
        return self.reference is not None

    def _lk(self, levels: int):
        c = self.config
        return dict(winSize=(c.win_px, c.win_px), maxLevel=levels,
                    criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.01))

    def start(self, grey: np.ndarray, t_s: float, *, spot_px: np.ndarray | None = None
              ) -> None:
        """Take ``grey`` (H, W) uint8 as the reference image and choose its features."""
        c = self.config
        mask = cv2.inRange(grey, c.min_grey, 255)
        # Keep a window's half-width away from the dark edge (the housing is static).
        mask = cv2.erode(mask, np.ones((c.win_px, c.win_px), np.uint8))
        if spot_px is not None:
            cv2.circle(mask, (int(round(spot_px[0])), int(round(spot_px[1]))),
                       int(math.ceil(c.spot_mask_px)), 0, -1)
        ref = band_pass(grey)
        corners = cv2.goodFeaturesToTrack(ref, c.max_features, c.quality, c.min_distance_px,
                                          mask=mask, blockSize=7)
        pts = np.zeros((0, 2), np.float32) if corners is None else corners.reshape(-1, 2)
        self.reference = ref
        self.ref_pts = pts.astype(np.float32)
        self.pts = self.ref_pts.copy()
        self.vel = np.zeros_like(self.pts)
        self.good = np.ones(len(pts), bool)
        self._seen_s = np.full(len(pts), float(t_s))
        self.last = grey.copy()
        self.t_s = float(t_s)
        self.frames = 0

    def update(self, image: np.ndarray, t_s: float, *, spot_px: np.ndarray | None = None,
               active: np.ndarray | None = None) -> None:
        """Follow the features ``active`` (indices; default all) into ``image`` (grey or
        BGR uint8, the frame exposed at ``t_s``; only the part around them is converted);
        the others are marked not tracked in this frame."""
        if not self.started:
            raise RuntimeError("ImageTracker.update before start")
        if image.shape[:2] != self.reference.shape:
            raise ValueError(f"frame is {image.shape[:2]}, the reference "
                             f"{self.reference.shape}")
        idx = np.arange(len(self.ref_pts)) if active is None else np.asarray(active, int)
        self.good = np.zeros(len(self.ref_pts), bool)
        self.last = image.copy()
        grey = image
        if len(idx):
            dt = t_s - self._seen_s[idx]
            guess = self.pts[idx] + self.vel[idx] * np.clip(dt, 0.0, 0.05)[:, None]
            # Predicted from each feature's last velocity (well under a pixel off at 100
            # frames/s): no pyramid; one that slips is searched again with it (recover).
            self._track(grey, idx, guess.astype(np.float32), t_s, spot_px,
                        levels=0, margin_px=12)
        self.t_s, self.frames = float(t_s), self.frames + 1

    def recover(self, idx: np.ndarray, *, spot_px: np.ndarray | None = None) -> None:
        """Search again, in the last frame, for features ``idx`` that were not tracked in it
        (the full pyramid, up to about 80 px from where they were last seen): after they
        were hidden for a while, or the tissue moved faster than predicted."""
        if not self.started or self.t_s is None:
            return
        stale = np.asarray(idx, int)
        stale = stale[~self.good[stale]]
        if len(stale):
            self._track(self.last, stale, self.pts[stale], self.t_s, spot_px,
                        levels=self.config.levels, margin_px=90)

    def track_all(self, *, spot_px: np.ndarray | None = None) -> None:
        """Bring every feature up to date in the last frame. Features not followed for a
        while may be far from where they were: a sparse sample is searched with the full
        pyramid first, and the affine map of the whole view it gives predicts the rest."""
        if not self.started or self.t_s is None or not len(self.ref_pts):
            return
        stale = np.flatnonzero(~self.good)
        if not len(stale):
            return
        sample = stale[:: max(1, len(stale) // 60)]
        self._track(self.last, sample, self.pts[sample], self.t_s, spot_px,
                    levels=self.config.levels, margin_px=None)
        ok = np.flatnonzero(self.good)
        rest = np.flatnonzero(~self.good)
        if len(ok) >= 6 and len(rest):
            A, _ = cv2.estimateAffine2D(self.ref_pts[ok], self.pts[ok], method=cv2.RANSAC,
                                        ransacReprojThreshold=2.0)
            if A is not None:
                guess = _affine_apply(A, self.ref_pts[rest]).astype(np.float32)
                self._track(self.last, rest, guess, self.t_s, spot_px, levels=1,
                            margin_px=None)
                rest = np.flatnonzero(~self.good)
        if len(rest):
            self._track(self.last, rest, self.pts[rest], self.t_s, spot_px,
                        levels=self.config.levels, margin_px=None)

    def _track(self, grey: np.ndarray, idx: np.ndarray, guess: np.ndarray, t_s: float,
               spot_px, *, levels: int, margin_px: int | None) -> None:
        c = self.config
        h, w = grey.shape[:2]
        ref_pts = self.ref_pts[idx]
        if margin_px is None:
            r0, cur, o = self.reference, band_pass(to_grey(grey)), np.zeros(2)
        else:
            # One crop of both images (LK wants equal sizes) around the features in the
            # reference and where they are expected now: the window, the search margin,
            # and 9 px more for the band-pass, cut off after it.
            pad = c.win_px // 2 + 2 + margin_px + 9
            raw, o = _crop(grey, np.vstack([ref_pts, guess]), pad)
            x0, y0 = int(o[0]), int(o[1])
            r0 = self.reference[y0:y0 + raw.shape[0], x0:x0 + raw.shape[1]]
            cur = band_pass(to_grey(raw))
        lk = self._lk(levels)
        p0 = (ref_pts - o).reshape(-1, 1, 2).astype(np.float32)
        g0 = (guess - o).reshape(-1, 1, 2).astype(np.float32)
        fwd, st1, _ = cv2.calcOpticalFlowPyrLK(r0, cur, p0, g0,
                                               flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, r0, fwd, p0.copy(),
                                                flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        fwd = fwd.reshape(-1, 2) + o
        fb = np.linalg.norm(back.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
        good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < c.fb_max_px)
        good &= (fwd[:, 0] >= 0) & (fwd[:, 0] <= w - 1) & (fwd[:, 1] >= 0) & (fwd[:, 1] <= h - 1)
        if spot_px is not None:
            good &= np.linalg.norm(fwd - np.asarray(spot_px, np.float32), axis=1) \
                > c.spot_mask_px
        ok = idx[good]
        dt = t_s - self._seen_s[ok]
        moved = dt > 0
        self.vel[ok[moved]] = (fwd[good][moved] - self.pts[ok[moved]]) / dt[moved, None]
        self.pts[ok] = fwd[good]
        self._seen_s[ok] = t_s
        self.good[ok] = True

    def local_map(self, points_px: np.ndarray, *, now: bool = False,
                  among: np.ndarray | None = None) -> tuple[np.ndarray | None, int, float]:
        """The affine map (2, 3) reference -> now fitted to the features tracked in the last
        frame within ``radius_px`` of any of ``points_px`` (N, 2): reference-image pixels,
        or pixels of the last frame with ``now``; with the number of inliers and their RMS
        residual (px). None when fewer than ``min_inliers`` features are there. ``among``:
        only these feature indices."""
        c = self.config
        near = _near(self.pts if now else self.ref_pts, np.asarray(points_px, np.float32),
                     c.radius_px)
        sel = near & self.good
        if among is not None:
            only = np.zeros(len(sel), bool)
            only[among] = True
            sel &= only
        n = int(sel.sum())
        if n < c.min_inliers:
            return None, n, math.inf
        src, dst = self.ref_pts[sel], self.pts[sel]
        A, inl = cv2.estimateAffine2D(src, dst, method=cv2.RANSAC,
                                      ransacReprojThreshold=3 * c.max_rms_px, refineIters=10)
        if A is None:
            return None, 0, math.inf
        inl = inl.ravel().astype(bool)
        k = int(inl.sum())
        if k < c.min_inliers:
            return None, k, math.inf
        # The residual says whether one affine map explains the inliers.
        res = _affine_apply(A, src[inl]) - dst[inl]
        return A, k, float(np.sqrt((res**2).sum(axis=1).mean()))

    def features_near(self, ref_points_px: np.ndarray) -> np.ndarray:
        """Indices of the reference features within ``radius_px`` of the points (reference
        image)."""
        return np.flatnonzero(_near(self.ref_pts, np.asarray(ref_points_px, np.float32),
                                    self.config.radius_px))


def _crop(image: np.ndarray, pts: np.ndarray, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """The part of ``image`` around points (N, 2), ``pad`` px beyond them, and its origin
    (2,) (x, y)."""
    h, w = image.shape[:2]
    lo = np.floor(pts.min(axis=0)).astype(int) - pad
    hi = np.ceil(pts.max(axis=0)).astype(int) + pad + 1
    x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    x1, y1 = min(int(hi[0]), w), min(int(hi[1]), h)
    return image[y0:y1, x0:x1], np.array([x0, y0], float)


def _near(pts: np.ndarray, anchors: np.ndarray, radius: float) -> np.ndarray:
    """(N,) whether each of ``pts`` (N, 2) is within ``radius`` of a point of the
    polyline/polygon through ``anchors`` (M, 2) (of its vertices when M = 1)."""
    if len(pts) == 0:
        return np.zeros(0, bool)
    a = anchors.reshape(-1, 2).astype(np.float64)
    p = pts.astype(np.float64)
    if len(a) == 1:
        return np.linalg.norm(p - a[0], axis=1) <= radius
    best = np.full(len(p), np.inf)
    for s, e in zip(a[:-1], a[1:], strict=True):
        d = e - s
        L2 = float(d @ d)
        t = np.clip(((p - s) @ d) / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(p))
        best = np.minimum(best, np.linalg.norm(p - (s + t[:, None] * d), axis=1))
    return best <= radius


@dataclass
class _CameraAnchor:
    inv_A0: np.ndarray  # (2, 3): drawn pixels -> reference pixels
    ref_points: np.ndarray  # (N, 2) the drawn points in the reference image
    A: np.ndarray  # (2, 3) reference -> now, last good fit
    features: np.ndarray  # indices of the features that make its map
    A_dot: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))  # per second
    t_s: float = 0.0
    inliers: int = 0
    rms_px: float = 0.0


class Anchor:
    """Points drawn on the tissue (per camera (N, 2) pixels at the moment they were drawn)
    that move with it. Made by :meth:`TissueTracker.anchor`.

    ``ok`` is False while it is lost (``reason`` says why); its maps then keep their last
    good values (and no velocity), so what uses it stands still rather than jumping.
    """

    def __init__(self, parts: dict[str, _CameraAnchor], label: str) -> None:
        self._parts = parts
        self.label = label
        self.ok = True
        self.reason = ""

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self._parts)

    def map(self, camera: str, drawn_px: np.ndarray) -> np.ndarray:
        """Where pixels drawn at placement (N, 2) or (2,) are now (same shape)."""
        p = self._parts[camera]
        x = np.asarray(drawn_px, float)
        ref = _affine_apply(p.inv_A0, x.reshape(-1, 2))
        return _affine_apply(p.A, ref).reshape(x.shape)

    def unmap(self, camera: str, now_px: np.ndarray) -> np.ndarray:
        """The drawn pixels (same shape) of pixels given where the tissue is now (a
        correction clicked on the present image): the inverse of :meth:`map`."""
        p = self._parts[camera]
        x = np.asarray(now_px, float)
        ref = _affine_apply(_affine_inverse(p.A), x.reshape(-1, 2))
        return _affine_apply(_affine_inverse(p.inv_A0), ref).reshape(x.shape)

    def velocity(self, camera: str, drawn_px: np.ndarray, drawn_velocity_px_s=None
                 ) -> np.ndarray:
        """Image velocity (px/s) now of drawn pixels (N, 2) or (2,) that themselves move
        at ``drawn_velocity_px_s`` in the drawn image (a path's desired point): the
        tissue's motion plus the drawn motion carried by the map."""
        p = self._parts[camera]
        x = np.asarray(drawn_px, float)
        ref = _affine_apply(p.inv_A0, x.reshape(-1, 2))
        v = _affine_apply(p.A_dot, ref) if self.ok else np.zeros_like(ref)
        if drawn_velocity_px_s is not None:
            L = p.A[:, :2] @ p.inv_A0[:, :2]
            v = v + np.asarray(drawn_velocity_px_s, float).reshape(-1, 2) @ L.T
        return v.reshape(x.shape)

    def quality(self) -> dict[str, dict]:
        return {c: {"inliers": p.inliers, "rms_px": round(p.rms_px, 3)}
                for c, p in self._parts.items()}

    def to_json(self) -> dict:
        return {"label": self.label, "ok": self.ok, "reason": self.reason,
                "cameras": self.quality()}


class TissueTracker:
    """The tissue tracking of a set of cameras: an :class:`ImageTracker` per camera, and the
    live anchors, updated together by :meth:`update` with each new frame set.

    Parameters
    ----------
    cameras : the camera names tracked.
    config : :class:`TrackingConfig`.
    """

    def __init__(self, cameras: tuple[str, ...], config: TrackingConfig | None = None) -> None:
        self.config = config or TrackingConfig()
        self.trackers = {c: ImageTracker(self.config) for c in cameras}
        self._anchors: weakref.WeakSet[Anchor] = weakref.WeakSet()
        self.last_update_s = 0.0  # compute time of the last update (s)
        self._spots: dict[str, np.ndarray | None] = {}

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.trackers)

    def update(self, images: Mapping[str, np.ndarray], t_s: Mapping[str, float],
               spots_px: Mapping[str, np.ndarray | None]) -> None:
        """Track every camera's features into its new frame (BGR or grey uint8), then
        refit every live anchor. Starts the reference at the first call."""
        import time as _time

        t0 = _time.perf_counter()
        anchors = list(self._anchors)
        for c, tr in self.trackers.items():
            spot = spots_px.get(c)
            if not tr.started:
                tr.start(to_grey(images[c]), t_s[c], spot_px=spot)
                continue
            used = [a._parts[c].features for a in anchors if c in a._parts]
            active = np.unique(np.concatenate(used)) if used else np.zeros(0, int)
            tr.update(images[c], t_s[c], spot_px=spot, active=active)
        self._spots = dict(spots_px)
        for a in anchors:
            self._refit(a)
            if not a.ok:  # hidden for a while, or moved faster than predicted: search wider
                for c, part in a._parts.items():
                    self.trackers[c].recover(part.features, spot_px=self._spots.get(c))
                self._refit(a)
        self.last_update_s = _time.perf_counter() - t0

    def _refit(self, anchor: Anchor) -> None:
        lost = []
        for c, part in anchor._parts.items():
            tr = self.trackers[c]
            A, n, rms = tr.local_map(part.ref_points, among=part.features)
            part.inliers, part.rms_px = n, (rms if math.isfinite(rms) else 0.0)
            if A is None or rms > self.config.max_rms_px:
                lost.append(f"{c} image: {n} features tracked, {self.config.min_inliers} "
                            "needed" if A is None else
                            f"{c} image: the tissue around it does not move as one "
                            f"({rms:.2f} px RMS)")
                part.A_dot = np.zeros((2, 3))
                continue
            dt = (tr.t_s or 0.0) - part.t_s
            if dt > 0:
                part.A_dot = (A - part.A) / dt
            part.A, part.t_s = A, tr.t_s or 0.0
        anchor.ok = not lost
        anchor.reason = "" if not lost else (f"{anchor.label}: tissue tracking lost ("
                                             + "; ".join(lost) + ")")

    def anchor(self, drawn_px: Mapping[str, np.ndarray], *, label: str = "target") -> Anchor:
        """Anchor points drawn in the last frames (per camera (N, 2) or (2,) px) to the
        tissue. Raises :class:`AnchorError` when a camera has not started or too little
        texture is tracked around them."""
        parts = {}
        for c, pts in drawn_px.items():
            if c not in self.trackers:
                raise AnchorError(f"camera {c!r} is not tracked")
            tr = self.trackers[c]
            if not tr.started:
                raise AnchorError("no camera frame tracked yet")
            x = np.asarray(pts, float).reshape(-1, 2)
            tr.track_all(spot_px=self._spots.get(c))
            A0, n, rms = tr.local_map(x, now=True)  # the features around them now
            if A0 is None or rms > self.config.max_rms_px:
                raise AnchorError(
                    f"{label}: too little tissue texture is tracked around it in the {c} "
                    f"image ({n} features within {self.config.radius_px:.0f} px, "
                    f"{self.config.min_inliers} needed)" if A0 is None else
                    f"{label}: the tissue around it in the {c} image does not move as one "
                    f"({rms:.2f} px RMS)")
            inv = _affine_inverse(A0)
            ref = _affine_apply(inv, x)
            parts[c] = _CameraAnchor(inv_A0=inv, ref_points=ref, A=A0,
                                     features=tr.features_near(ref), t_s=tr.t_s or 0.0,
                                     inliers=n, rms_px=rms)
        a = Anchor(parts, label)
        self._anchors.add(a)
        return a

    @property
    def anchors(self) -> list[Anchor]:
        return list(self._anchors)


@dataclass
class AnchoredGoal:
    """A goal (:mod:`servo.goals`) whose pixels, drawn at some moment, move with the tissue.

    ``desired`` maps the inner goal's pixels through the anchor; ``desired_velocity`` adds
    the tissue's image velocity to the inner goal's (carried by the map), so the law feeds
    forward the motion of what the surgeon drew (:mod:`servo.control`).
    """

    inner: object
    anchor: Anchor
    cameras: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        self.cameras = tuple(self.inner.cameras)

    def desired(self, t_rel_s: float, spots) -> dict[str, np.ndarray]:
        want = self.inner.desired(t_rel_s, spots)
        return {c: self.anchor.map(c, want[c]) for c in self.cameras}

    def desired_velocity(self, t_rel_s: float) -> dict[str, np.ndarray]:
        from .goals import desired_velocity

        want = self.inner.desired(t_rel_s, {})
        v = desired_velocity(self.inner, t_rel_s)
        return {c: self.anchor.velocity(c, want[c], v[c]) for c in self.cameras}

    def finished(self, t_rel_s: float) -> bool:
        return self.inner.finished(t_rel_s)

    def map_pixels(self, pixels: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Drawn pixels per camera (N, 2) where they are now."""
        return {c: self.anchor.map(c, p) for c, p in pixels.items()}
