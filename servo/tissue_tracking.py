"""Targets, paths and zones that stay on moving tissue: tracking by the tissue's texture.

The paper servos to fixed pixels (Section 3); the vocal folds move with breathing and the
heartbeat, so a pixel clicked on the tissue is soon somewhere else. Here each camera's
tissue is tracked by its texture, and whatever the surgeon drew is *anchored* to it:

- :class:`Anchor`: points drawn at some moment (a target, a path, a zone) in each camera;
- :class:`ImageTracker` (one anchor, one camera): corner features of the tissue around the
  drawn points, chosen in the frame they were drawn on (its *reference*), are followed in
  every new frame by Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``) **from the reference**,
  not from the previous frame, so that their positions do not drift over a long session;
  each is checked forward-backward, and the ones near the laser spot are left out (the
  spot would drag them);
- their local affine map ``A_t`` (drawn -> now, ``cv2.estimateAffine2D`` with RANSAC)
  carries the drawn points, ``A_t p``, and their velocity ``dA/dt p`` is fed forward to the
  control law (:mod:`servo.goals`);
- an anchor is *lost* when too few features around it track, or they disagree with one
  affine map (an instrument over the tissue, smoke, a reflection): the loop then does not
  emit (:class:`servo.safety.FireConditions` ``anchored``) until it is found again or
  drawn again;
- :class:`AnchoredGoal`: any goal (:mod:`servo.goals`) whose pixels move with an anchor.

Everything is pure NumPy/OpenCV; :class:`TissueTracker` keeps the last frames (0.4 s of
them: a click is anchored on the frame the page showed), makes anchors on them and follows
the anchors in use into each new frame set, in the caller's thread or in one of its own.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

__all__ = ["Anchor", "AnchorError", "AnchoredGoal", "ImageTracker", "TissueTracker",
           "TrackingConfig", "to_grey"]


class AnchorError(Exception):
    """An anchor cannot be placed (too little texture around the points)."""


@dataclass(frozen=True)
class TrackingConfig:
    """Settings of the texture tracking (pixels of a 640x480 image, about 20 px/mm).

    max_features : corners chosen per anchor and camera in the frame it was drawn on
        (``cv2.goodFeaturesToTrack``), within ``radius_px`` of what was drawn.
    min_distance_px : least distance between two of them.
    win_px, levels : the Lucas-Kanade window and pyramid levels (up to 2**levels * win / 2
        px of motion between the reference and a frame is found: about 120 px; a search,
        :meth:`ImageTracker.recover`, is bounded by its 90 px crop, 4.5 mm).
        15 px and 32 features: the same accuracy as 21 px and 48 (``tools.motion_benchmark``:
        0.011 mm RMS held, 0.006 mm on a path) at three quarters of the time.
    fb_max_px : forward-backward error above which a feature is not used in a frame.
    spot_mask_px : features closer than this to the laser spot (in the frame, or in the
        reference image) are not used (the spot would drag their window).
    radius_px : the features within this distance of an anchor's points make its map.
    min_inliers : fewer RANSAC inliers than this and the anchor is lost.
    max_rms_px : the inliers' RMS distance from the fitted map above which it is lost.
    max_epipolar_change_px : in stereo, how much the left and right anchors of the same
        drawn points may drift apart across the epipolar geometry (the change of their
        distance to each other's epipolar line since they were drawn) before the anchor
        is lost: each image tracks on its own, and a pair that stops meeting the epipolar
        constraint no longer names one tissue point.
    min_grey : darker pixels are not tissue (the endoscope's housing, beyond the fold).
    """

    max_features: int = 32
    quality: float = 0.01
    min_distance_px: float = 6.0
    win_px: int = 15
    levels: int = 4
    fb_max_px: float = 0.25
    spot_mask_px: float = 18.0
    radius_px: float = 45.0
    min_inliers: int = 8
    max_rms_px: float = 0.5
    max_epipolar_change_px: float = 1.5
    min_grey: int = 45

    def __post_init__(self) -> None:
        for name in ("min_distance_px", "fb_max_px", "spot_mask_px", "radius_px",
                     "max_rms_px", "quality", "max_epipolar_change_px"):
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
    """The texture around points drawn on one camera's image, followed from the frame they
    were drawn on (its *reference*).

    Positions are pixels (OpenCV convention). Made with the reference frame, the drawn
    points and where the spot was; then :meth:`update` with every new frame. The features
    are followed from the reference (no drift), predicted from their last velocity, in a
    crop around them (about 0.3 ms); those that slip are searched again with the full
    pyramid (:meth:`recover`).
    """

    def __init__(self, grey: np.ndarray, points_px: np.ndarray, t_s: float, *,
                 spot_px: np.ndarray | None = None, config: TrackingConfig | None = None,
                 reference: np.ndarray | None = None) -> None:
        self.config = c = config or TrackingConfig()
        pts = np.asarray(points_px, np.float32).reshape(-1, 2)
        self.reference = band_pass(grey) if reference is None else reference
        mask = cv2.inRange(grey, c.min_grey, 255)
        # A window's half-width away from the dark edge (the housing does not move).
        mask = cv2.erode(mask, np.ones((c.win_px, c.win_px), np.uint8))
        if spot_px is not None:
            cv2.circle(mask, (int(round(spot_px[0])), int(round(spot_px[1]))),
                       int(math.ceil(c.spot_mask_px)), 0, -1)
        region = np.zeros_like(mask)
        if len(pts) == 1:
            cv2.circle(region, tuple(int(round(x)) for x in pts[0]), int(c.radius_px), 255, -1)
        else:
            cv2.polylines(region, [np.round(pts).astype(np.int32).reshape(-1, 1, 2)], False,
                          255, int(2 * c.radius_px))
        corners = cv2.goodFeaturesToTrack(self.reference, c.max_features, c.quality,
                                          c.min_distance_px, mask=cv2.bitwise_and(mask, region),
                                          blockSize=7)
        f = np.zeros((0, 2), np.float32) if corners is None else corners.reshape(-1, 2)
        self.ref_pts = f.astype(np.float32)  # (N, 2) in the reference image
        self.pts = self.ref_pts.copy()  # (N, 2) now (last good estimate)
        self.vel = np.zeros_like(self.pts)  # (N, 2) px/s, between their last two frames
        self.good = np.ones(len(f), bool)  # tracked in the last frame
        self._seen_s = np.full(len(f), float(t_s))
        self.last = grey
        self.t_s = float(t_s)

    def _lk(self, levels: int):
        c = self.config
        return dict(winSize=(c.win_px, c.win_px), maxLevel=levels,
                    criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.01))

    def update(self, image: np.ndarray, t_s: float, *, spot_px: np.ndarray | None = None,
               predicted: np.ndarray | None = None) -> None:
        """Follow the features into ``image`` (grey or BGR uint8, the frame exposed at
        ``t_s``; only the part around them is converted). ``predicted``: the affine map
        (2, 3) reference -> this frame expected from the anchor's motion, for the features
        not tracked in the last frame (near the spot, hidden)."""
        if image.shape[:2] != self.reference.shape:
            raise ValueError(f"frame is {image.shape[:2]}, the reference "
                             f"{self.reference.shape}")
        was_good = self.good
        self.good = np.zeros(len(self.ref_pts), bool)
        self.last = image
        if len(self.ref_pts):
            dt = t_s - self._seen_s
            guess = self.pts + self.vel * np.clip(dt, 0.0, 0.05)[:, None]
            if predicted is not None and not was_good.all():
                # Not seen last frame: where the anchor's motion has carried them (their own
                # last position may be far behind, and would widen the crop).
                guess[~was_good] = _affine_apply(predicted, self.ref_pts[~was_good])
            idx = np.arange(len(self.ref_pts))
            if spot_px is not None:  # those under the spot are not used: not tracked either
                far = np.linalg.norm(guess - np.asarray(spot_px, float), axis=1) \
                    > self.config.spot_mask_px
                idx, guess = idx[far], guess[far]
            # Predicted from each feature's last velocity (well under a pixel off at 100
            # frames/s): no pyramid; one that slips is searched again with it (recover).
            if len(idx):
                self._track(image, idx, guess.astype(np.float32), t_s, spot_px, levels=0,
                            margin_px=12)
        self.t_s = float(t_s)

    def recover(self, *, spot_px: np.ndarray | None = None) -> None:
        """Search again, in the last frame, for the features not tracked in it (the full
        pyramid, up to about 90 px from where they were last seen): after they were hidden
        for a while, or the tissue moved faster than predicted."""
        stale = np.flatnonzero(~self.good)
        if len(stale):
            self._track(self.last, stale, self.pts[stale], self.t_s, spot_px,
                        levels=self.config.levels, margin_px=90)

    def _track(self, image: np.ndarray, idx: np.ndarray, guess: np.ndarray, t_s: float,
               spot_px, *, levels: int, margin_px: int) -> None:
        c = self.config
        h, w = image.shape[:2]
        ref_pts = self.ref_pts[idx]
        # One crop of both images (LK wants equal sizes) around the features in the
        # reference and where they are expected now: the window, the search margin, and
        # 9 px more for the band-pass's reach.
        pad = c.win_px // 2 + 2 + margin_px + 9
        raw, o = _crop(image, np.vstack([ref_pts, guess]), pad)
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

    def local_map(self) -> tuple[np.ndarray | None, int, float]:
        """The affine map (2, 3) reference -> now fitted (RANSAC) to the features tracked in
        the last frame, with the number of inliers and their RMS residual (px). None when
        fewer than ``min_inliers`` are tracked."""
        c = self.config
        n = int(self.good.sum())
        if n < c.min_inliers:
            return None, n, math.inf
        src, dst = self.ref_pts[self.good], self.pts[self.good]
        # RANSAC picks the inliers; the map is then their least-squares fit (the affine map
        # is linear in its parameters, so this is what OpenCV's Levenberg-Marquardt refine
        # converges to, at a tenth of its cost: 6 against 60 us).
        A, inl = cv2.estimateAffine2D(src, dst, method=cv2.RANSAC,
                                      ransacReprojThreshold=3 * c.max_rms_px, refineIters=0)
        if A is None:
            return None, 0, math.inf
        inl = inl.ravel().astype(bool)
        k = int(inl.sum())
        if k < c.min_inliers:
            return None, k, math.inf
        X = np.column_stack([src[inl], np.ones(k, np.float32)]).astype(float)
        A = np.linalg.lstsq(X, dst[inl].astype(float), rcond=None)[0].T
        # The residual says whether one affine map explains the inliers.
        res = _affine_apply(A, src[inl]) - dst[inl]
        return A, k, float(np.sqrt((res**2).sum(axis=1).mean()))


def _crop(image: np.ndarray, pts: np.ndarray, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """The part of ``image`` around points (N, 2), ``pad`` px beyond them, and its origin
    (2,) (x, y)."""
    h, w = image.shape[:2]
    lo = np.floor(pts.min(axis=0)).astype(int) - pad
    hi = np.ceil(pts.max(axis=0)).astype(int) + pad + 1
    x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    x1, y1 = min(int(hi[0]), w), min(int(hi[1]), h)
    return image[y0:y1, x0:x1], np.array([x0, y0], float)


@dataclass
class _CameraAnchor:
    tracker: ImageTracker  # its features, from the frame it was drawn on
    # The last fit, replaced as one tuple (a tracking thread writes it, the loop reads it):
    # A (2, 3) drawn -> the frame at t_s, its rate A_dot (per second), t_s.
    fit: tuple[np.ndarray, np.ndarray, float] = (np.eye(2, 3), np.zeros((2, 3)), 0.0)
    inliers: int = 0
    rms_px: float = 0.0


class Anchor:
    """Points drawn on the tissue (per camera (N, 2) pixels of the frame they were drawn
    on) that move with it. Made by :meth:`TissueTracker.anchor`.

    ``ok`` is False while it is lost (``reason`` says why), or while its last fit is more
    than ``max_lag_s`` behind the newest frame (a tracking thread starved of CPU: the
    extrapolation of a fit is good for a few frames, not for a breath); its maps then keep
    their last good values (and no velocity), so what uses it stands still rather than
    jumping or running on.
    """

    def __init__(self, parts: dict[str, _CameraAnchor], label: str,
                 frame_s: Mapping[str, float] | None = None,
                 drawn: Mapping[str, np.ndarray] | None = None, *,
                 max_lag_s: float = 0.05) -> None:
        self._parts = parts
        self._drawn = dict(drawn or {})  # camera -> (N, 2) the drawn points
        self._epipolar0: np.ndarray | None = None  # their epipolar distances when drawn
        self.label = label
        self.max_lag_s = max_lag_s
        self.tracked = True  # the last fit held (set by the tracker)
        self.lost_reason = ""  # why it did not
        # The last frame's exposure time per camera (the tracker's): the maps are given
        # there, extrapolated from the last fit when the tracking runs a frame behind.
        self._frame_s = frame_s if frame_s is not None else {}

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self._parts)

    def lag_s(self) -> float:
        """How far (s, camera clock) the last fit is behind the newest frame."""
        return max((self._frame_s.get(c, p.fit[2]) - p.fit[2] for c, p in self._parts.items()),
                   default=0.0)

    @property
    def ok(self) -> bool:
        return self.tracked and self.lag_s() <= self.max_lag_s

    @property
    def reason(self) -> str:
        if not self.tracked:
            return self.lost_reason
        lag = self.lag_s()
        if lag > self.max_lag_s:
            return (f"{self.label}: tissue tracking {lag * 1e3:.0f} ms behind the camera "
                    f"(more than {self.max_lag_s * 1e3:.0f} ms)")
        return ""

    def _A(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        A, A_dot, t = self._parts[camera].fit
        if not self.tracked:
            return A, np.zeros((2, 3))
        # Extrapolated to the newest frame, at most max_lag_s (beyond it: not ok, held).
        dt = min(self._frame_s.get(camera, t) - t, self.max_lag_s)
        return (A + A_dot * dt if dt > 0 else A), A_dot

    def affine(self, camera: str) -> np.ndarray:
        """The map (2, 3) from the frame it was drawn on to the last frame, in ``camera``
        (pixels: ``p_now = A[:, :2] p_drawn + A[:, 2]``)."""
        return self._A(camera)[0].copy()

    def map(self, camera: str, drawn_px: np.ndarray) -> np.ndarray:
        """Where pixels drawn at placement (N, 2) or (2,) are in the last frame (same
        shape)."""
        x = np.asarray(drawn_px, float)
        return _affine_apply(self._A(camera)[0], x.reshape(-1, 2)).reshape(x.shape)

    def unmap(self, camera: str, now_px: np.ndarray) -> np.ndarray:
        """The drawn pixels (same shape) of pixels given where the tissue is now (a
        correction clicked on the present image): the inverse of :meth:`map`."""
        x = np.asarray(now_px, float)
        inv = _affine_inverse(self._A(camera)[0])
        return _affine_apply(inv, x.reshape(-1, 2)).reshape(x.shape)

    def velocity(self, camera: str, drawn_px: np.ndarray, drawn_velocity_px_s=None
                 ) -> np.ndarray:
        """Image velocity (px/s) now of drawn pixels (N, 2) or (2,) that themselves move
        at ``drawn_velocity_px_s`` in the drawn image (a path's desired point): the
        tissue's motion plus the drawn motion carried by the map."""
        A, A_dot = self._A(camera)
        x = np.asarray(drawn_px, float).reshape(-1, 2)
        v = _affine_apply(A_dot, x) if self.ok else np.zeros_like(x)
        if drawn_velocity_px_s is not None:
            v = v + np.asarray(drawn_velocity_px_s, float).reshape(-1, 2) @ A[:, :2].T
        return v.reshape(np.shape(drawn_px))

    def quality(self) -> dict[str, dict]:
        return {c: {"inliers": p.inliers, "rms_px": round(p.rms_px, 3)}
                for c, p in self._parts.items()}

    def to_json(self) -> dict:
        return {"label": self.label, "ok": self.ok, "reason": self.reason,
                "cameras": self.quality()}


class TissueTracker:
    """The tissue tracking of a set of cameras: the last frames, and the anchors made on
    them, updated by :meth:`update` with each new frame set.

    Parameters
    ----------
    cameras : the camera names tracked.
    config : :class:`TrackingConfig`.
    threaded : track in a thread of its own (:meth:`update`).
    F_left_right : the fundamental matrix in pixels (``p_right^T F p_left = 0``): with it,
        an anchor drawn in both images is lost when the pair drifts off the epipolar
        geometry (``max_epipolar_change_px``).
    """

    def __init__(self, cameras: tuple[str, ...], config: TrackingConfig | None = None, *,
                 threaded: bool = False, F_left_right: np.ndarray | None = None,
                 history: int = 40) -> None:
        self.config = config or TrackingConfig()
        # p_right^T F p_left = 0 (pixels): the stereo check of anchors drawn in both images.
        self.F_left_right = None if F_left_right is None else np.asarray(F_left_right, float)
        self._cameras = tuple(cameras)
        self.threaded = threaded
        self._executor = None
        self._job = None
        self.skipped = 0  # frames not tracked: the thread was still on the one before
        self._frame_s: dict[str, float] = {}
        self._last: dict[str, tuple[np.ndarray, float]] = {}  # camera -> (image, t_s)
        # The last frames (and spots) for anchors drawn on a frame a page showed a moment
        # ago: 40 frame sets, 0.4 s at 100 frames/s.
        self._history: deque[tuple[dict, dict]] = deque(maxlen=history)
        self._reference: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # frame, band-passed
        self._spots: dict[str, np.ndarray | None] = {}
        self.last_update_s = 0.0  # compute time of the last update (s)

    @property
    def cameras(self) -> tuple[str, ...]:
        return self._cameras

    def update(self, images: Mapping[str, np.ndarray], t_s: Mapping[str, float],
               spots_px: Mapping[str, np.ndarray | None], *,
               anchors: list[Anchor] | tuple[Anchor, ...] = ()) -> None:
        """A new frame per camera (BGR or grey uint8, kept), exposed at ``t_s``,
        with the spot seen in it; ``anchors`` (those in use) followed into it and refit.
        Anchors left out keep their last map: brought back into use later, they are
        searched for again.

        ``threaded``: the following runs in the tracker's own thread (OpenCV releases the
        GIL: the loop goes on meanwhile); until it is done the anchors' maps are their last
        fit extrapolated to this frame's time. A frame that comes while the thread is
        still busy is not tracked (``skipped``). An exception in the thread is raised here,
        at the next call."""
        for c in self._cameras:
            # Kept, not copied: a frame, once grabbed, is not written again (the loop, the
            # streams and the recorder hold it too).
            self._last[c] = (images[c], float(t_s[c]))
            self._frame_s[c] = float(t_s[c])
        self._spots = spots = {c: spots_px.get(c) for c in self._cameras}
        frames = dict(self._last)
        self._history.append((frames, spots))
        if not self.threaded:
            self._follow(frames, spots, list(anchors))
            return
        if self._job is not None:
            if not self._job.done():
                self.skipped += 1
                return
            self._job.result()  # raises what the thread raised
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(1, thread_name_prefix="tissue-tracking")
        self._job = self._executor.submit(self._follow, frames, spots, list(anchors))

    def close(self) -> None:
        """Stop the tracking thread (threaded mode)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    def _follow(self, frames, spots, anchors: list[Anchor]) -> None:
        import time as _time

        t0 = _time.perf_counter()
        for a in anchors:
            for c, part in a._parts.items():
                image, t = frames[c]
                A, A_dot, t_fit = part.fit
                part.tracker.update(image, t, spot_px=spots.get(c),
                                    predicted=A + A_dot * max(0.0, t - t_fit))
            self._refit(a)
            if not a.tracked:  # hidden for a while, or moved faster than predicted: search wider
                for c, part in a._parts.items():
                    part.tracker.recover(spot_px=spots.get(c))
                self._refit(a)
        self.last_update_s = _time.perf_counter() - t0

    def _refit(self, anchor: Anchor) -> None:
        lost = []
        for c, part in anchor._parts.items():
            tr = part.tracker
            A, n, rms = tr.local_map()
            part.inliers, part.rms_px = n, (rms if math.isfinite(rms) else 0.0)
            if A is None or rms > self.config.max_rms_px:
                lost.append(f"{c} image: {n} features tracked, {self.config.min_inliers} "
                            "needed" if A is None else
                            f"{c} image: the tissue around it does not move as one "
                            f"({rms:.2f} px RMS)")
                part.fit = (part.fit[0], np.zeros((2, 3)), part.fit[2])
                continue
            A0, A_dot, t0 = part.fit
            dt = tr.t_s - t0
            part.fit = (A, (A - A0) / dt if dt > 0 else A_dot, tr.t_s)
        if not lost:
            drift = self._epipolar_drift(anchor)
            if drift is not None and drift > self.config.max_epipolar_change_px:
                lost.append(f"the left and right images disagree: the pair moved {drift:.1f}"
                            " px off the epipolar geometry")
        anchor.tracked = not lost
        anchor.lost_reason = "" if not lost else (f"{anchor.label}: tissue tracking lost ("
                                                  + "; ".join(lost) + ")")

    def _epipolar_distances(self, anchor: Anchor, pairs: Mapping[str, np.ndarray]
                            ) -> np.ndarray:
        F = self.F_left_right
        left = np.column_stack([pairs["left"], np.ones(len(pairs["left"]))])
        right = np.column_stack([pairs["right"], np.ones(len(pairs["right"]))])
        lines = left @ F.T  # epipolar lines in the right image
        return np.einsum("ij,ij->i", right, lines) / np.hypot(lines[:, 0], lines[:, 1])

    def _epipolar_drift(self, anchor: Anchor) -> float | None:
        """How far (px) the anchor's left/right pair moved off the epipolar geometry since
        it was drawn (None: not a stereo anchor, or no F)."""
        d = anchor._drawn
        if self.F_left_right is None or not {"left", "right"} <= set(d) or \
                len(d["left"]) != len(d["right"]):
            return None
        if anchor._epipolar0 is None:
            anchor._epipolar0 = self._epipolar_distances(anchor, d)
        now = {c: anchor.map(c, d[c]) for c in ("left", "right")}
        return float(np.abs(self._epipolar_distances(anchor, now) - anchor._epipolar0).max())

    def _frames_at(self, at_s: float | None) -> tuple[dict, dict]:
        """The frame set (and spots) exposed at ``at_s`` (the last one at or before it, in
        the history), the last one by default or when it is older than the history."""
        if at_s is not None:
            for frames, spots in reversed(self._history):
                if all(t <= at_s + 1e-9 for _, t in frames.values()):
                    return frames, spots
        return self._last, self._spots

    def anchor(self, drawn_px: Mapping[str, np.ndarray], *, label: str = "target",
               at_s: float | None = None, radius_px: float | None = None) -> Anchor:
        """Anchor points drawn on the frames exposed at ``at_s`` (default the last ones;
        a page's click is drawn on the frame it showed, a moment older) (per camera (N, 2)
        or (2,) px) to the tissue around them. Raises :class:`AnchorError` when no frame
        has come yet or too little texture is there (the features within ``radius_px``,
        or twice that when those are too few; ``radius_px`` instead of the configuration's:
        a wider field)."""
        c_ = self.config if radius_px is None else replace(self.config, radius_px=radius_px)
        parts = {}
        frames, spots = self._frames_at(at_s)
        for c, pts in drawn_px.items():
            if c not in self._cameras:
                raise AnchorError(f"camera {c!r} is not tracked")
            if c not in frames:
                raise AnchorError("no camera frame tracked yet")
            image, t = frames[c]
            grey = to_grey(image)
            ref = self._reference.get(c)
            if ref is None or ref[0] is not image:  # anchors drawn on one frame share it
                ref = (image, band_pass(grey))
                self._reference[c] = ref
            x = np.asarray(pts, float).reshape(-1, 2)
            for radius in (c_.radius_px, 2 * c_.radius_px):
                cfg = replace(c_, radius_px=radius)
                tr = ImageTracker(grey, x, t, spot_px=spots.get(c), config=cfg,
                                  reference=ref[1])
                if len(tr.ref_pts) >= 2 * c_.min_inliers:
                    break
            if len(tr.ref_pts) < c_.min_inliers:
                raise AnchorError(
                    f"{label}: too little tissue texture around it in the {c} image "
                    f"({len(tr.ref_pts)} features within {2 * c_.radius_px:.0f} px, "
                    f"{c_.min_inliers} needed)")
            parts[c] = _CameraAnchor(tr, fit=(np.eye(2, 3), np.zeros((2, 3)), t),
                                     inliers=len(tr.ref_pts))
        return Anchor(parts, label, self._frame_s,
                      {c: np.asarray(p, float).reshape(-1, 2) for c, p in drawn_px.items()})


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
