"""The tissue under the laser spot, learned from the frames in which the spot was elsewhere.

Why. :class:`servo.detect.SpotDetector` takes a spot's local background to be a plane
through its measurement window's border. Texture and vessels *under* the spot are not on
that plane, and they move the centroid: on the rendered bench's tissue the error of a
spot moved along a 20 px line drifts by 0.09-0.28 px (against 0.04 px with the true
background subtracted), and a path follower that follows the detected spot then runs up
to a few percent fast or slow over a short segment (issue 12).

What. While the laser moves, the pixels it is about to cover were seen without it a
moment earlier. :class:`SpotBackground` keeps, per pixel of the detector's signal
channel, the mean of the frames in which the pixel was clear of the spot: a square of
``update_half_px`` around each detected spot, minus a disk of ``exclusion_sigmas`` spot
sigmas (at least ``exclusion_min_px``) around it. A pixel is *known* after ``min_count``
such frames; the mean is exact for the first ``1 / rate`` frames, then an exponential
average at ``rate`` (a slowly changing exposure or scene is followed). A pixel brighter
than its mean by ``reject_sigmas`` noise sigmas is not learned (it may hold a spot the
detector did not report); when the known pixels of the square no longer match the frame
(median misfit over ``changed_sigmas`` noise sigmas: the tissue moved, the exposure changed)
the square is learned again from scratch. A frame is learned once the spot moved
``step_px`` since the last one learned (or after ``every_frames`` frames): the cost follows
the spot's motion, not the frame rate.

How it is used. The detector subtracts the learned background from a measurement window
only when every pixel of the window is known *and* the result fits the window's border
better than the plane does (a smaller robust residual) and about as well as it did before
(``DetectorConfig.learned_misfit`` times :attr:`SpotBackground.noise_estimate`): moving
tissue, a changed exposure or a new scene make the learned background fit worse, and the
plane is used, as without it. A spot that stands still never uncovers its own window: it is measured
with the plane, as before.

Frames: the arrays are the detector's signal channel (H, W), float grey levels 0..255;
pixel (0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

__all__ = ["BackgroundConfig", "SpotBackground"]


@dataclass(frozen=True)
class BackgroundConfig:
    """Tuning of :class:`SpotBackground` (see the module docstring).

    Raises
    ------
    ValueError
        If a value is out of range; the message names the field.
    """

    update_half_px: int = 32
    step_px: float = 0.5  # learn when the spot moved this far since the last time ...
    every_frames: int = 8  # ... or after this many frames
    exclusion_sigmas: float = 6.0
    exclusion_min_px: float = 8.0
    min_count: int = 4
    rate: float = 1.0 / 16.0
    reject_sigmas: float = 6.0
    noise_floor: float = 1.0  # grey levels: the reject test's noise is at least this
    # The known pixels' misfit |frame - learned| (a robust sigma: median / 0.674) above this
    # many noise sigmas: the tissue moved or the exposure changed; the square is learned
    # again (pure noise: ~1).
    changed_sigmas: float = 2.0

    def __post_init__(self) -> None:
        if not isinstance(self.update_half_px, int) or self.update_half_px < 4:
            raise ValueError(f"update_half_px must be an integer >= 4, got {self.update_half_px!r}")
        if not isinstance(self.every_frames, int) or self.every_frames < 1:
            raise ValueError(f"every_frames must be an integer >= 1, got {self.every_frames!r}")
        if not isinstance(self.min_count, int) or not 1 <= self.min_count <= 255:
            raise ValueError(f"min_count must be an integer in 1..255, got {self.min_count!r}")
        for name in ("step_px", "exclusion_sigmas", "exclusion_min_px", "reject_sigmas",
                     "noise_floor", "changed_sigmas"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.rate, (int, float)) and 1.0 / 255.0 <= self.rate <= 1.0):
            raise ValueError(f"rate must be in [1/255, 1], got {self.rate!r}")
        if self.exclusion_min_px >= self.update_half_px:
            raise ValueError("exclusion_min_px must be smaller than update_half_px")


@lru_cache(maxsize=64)
def _outside_disk(half_px: int, radius_px: float) -> np.ndarray:
    """(2 half + 1)^2 bool mask, True outside the disk of ``radius_px`` about the centre."""
    d = np.arange(-half_px, half_px + 1, dtype=np.float32)
    mask = (d[None, :] ** 2 + d[:, None] ** 2) > radius_px**2
    mask.setflags(write=False)
    return mask


class SpotBackground:
    """Per-pixel background of one camera's signal channel, learned around the spot.

    Parameters
    ----------
    config : BackgroundConfig, optional
    """

    def __init__(self, config: BackgroundConfig | None = None) -> None:
        if config is not None and not isinstance(config, BackgroundConfig):
            raise ValueError(f"config must be a BackgroundConfig, got {type(config).__name__}")
        self.config = config or BackgroundConfig()
        # The sensor noise (grey levels) seen in the last measurement made against the
        # learned background (set by the detector); None until there is one.
        self.noise_estimate: float | None = None
        self._learned_at: tuple[float, float] | None = None  # the spot at the last learning
        self._frames_since = 0
        self._mean: np.ndarray | None = None  # (H, W) float32
        self._count: np.ndarray | None = None  # (H, W) uint8: spot-free frames seen (capped)
        # Counting stops once the step is ``rate`` (and min_count is reached): uint8 holds it.
        self._count_cap = max(self.config.min_count, math.ceil(1.0 / self.config.rate))
        n = np.arange(256, dtype=np.float32)
        self._steps = np.maximum(1.0 / (n + 1.0), np.float32(self.config.rate)).astype(
            np.float32).reshape(1, 256)

    def reset(self) -> None:
        """Forget everything (a new scene, another exposure)."""
        self._mean = None
        self._count = None
        self.noise_estimate = None
        self._learned_at = None
        self._frames_since = 0

    def note_noise(self, noise: float) -> None:
        """The border residual (noise sigma, grey levels) of a measurement made against the
        learned background: its running mean is :attr:`noise_estimate`."""
        if self.noise_estimate is None:
            self.noise_estimate = float(noise)
        else:
            self.noise_estimate += 0.05 * (float(noise) - self.noise_estimate)

    @property
    def known_fraction(self) -> float:
        """Fraction of the frame's pixels known (0 before the first frame)."""
        if self._count is None:
            return 0.0
        return float(np.count_nonzero(self._count >= self.config.min_count)) / self._count.size

    def learn(self, signal: np.ndarray, u_px: float, v_px: float, *, sigma_px: float,
              noise: float) -> None:
        """Learn from one frame whose spot is at (``u_px``, ``v_px``).

        Parameters
        ----------
        signal : (H, W) array, the detector's signal channel of the frame.
        u_px, v_px : the spot's centre in this frame.
        sigma_px : the spot's major-axis sigma (sets the disk that is not learned).
        noise : the frame's noise sigma near the spot (grey levels).
        """
        cfg = self.config
        h, w = signal.shape
        if self._mean is None or self._mean.shape != (h, w):
            self._mean = np.zeros((h, w), np.float32)
            self._count = np.zeros((h, w), np.uint8)
            self._learned_at = None
        # A frame adds little where the spot has not moved: learn once per step_px of
        # travel (or every_frames frames), so the cost follows the motion, not the frame
        # rate.
        self._frames_since += 1
        if self._learned_at is not None and self._frames_since < cfg.every_frames and \
                math.hypot(u_px - self._learned_at[0], v_px - self._learned_at[1]) < cfg.step_px:
            return
        self._learned_at = (u_px, v_px)
        self._frames_since = 0
        half = cfg.update_half_px
        cu, cv = round(u_px), round(v_px)
        x0, x1 = max(cu - half, 0), min(cu + half + 1, w)
        y0, y1 = max(cv - half, 0), min(cv + half + 1, h)
        if x0 >= x1 or y0 >= y1:
            return
        radius = max(cfg.exclusion_min_px, cfg.exclusion_sigmas * sigma_px)
        radius = min(radius, half - 1.0)
        outside = _outside_disk(half, round(radius, 1))
        outside = outside[y0 - (cv - half):y1 - (cv - half), x0 - (cu - half):x1 - (cu - half)]
        mean = self._mean[y0:y1, x0:x1]
        count = self._count[y0:y1, x0:x1]
        delta = np.subtract(signal[y0:y1, x0:x1], mean, dtype=np.float32)
        # The noise of the frame, not of the texture: the learned residual's when known.
        if self.noise_estimate is not None:
            noise = min(noise, self.noise_estimate)
        noise = max(noise, cfg.noise_floor)
        known = count > 0
        known &= outside
        misfit = np.abs(delta[known])
        if misfit.size:
            # The median misfit (a spot or a glint on a few pixels does not move it); the
            # median of |N(0, sigma)| is 0.674 sigma.
            mid = misfit.size // 2
            if float(np.partition(misfit, mid)[mid]) > 0.674 * cfg.changed_sigmas * noise:
                # The known tissue here no longer matches (it moved, the exposure or the
                # scene changed): start again here, the noise seen against it too (a new
                # gain may have changed it).
                count[...] = 0
                self.noise_estimate = None
        take = delta < cfg.reject_sigmas * noise
        take |= count == 0
        take &= outside
        # Step 1 / (n + 1) (the exact mean) until it falls to ``rate``; 0 where not taken.
        step = cv2.LUT(count, self._steps)
        step *= take
        delta *= step
        mean += delta
        count += take & (count < self._count_cap)

    def window(self, x0: int, y0: int, x1: int, y1: int, shape: tuple[int, int]
               ) -> np.ndarray | None:
        """The learned background of rows ``y0:y1`` and columns ``x0:x1`` (a view, float32),
        or None when a pixel of it is not known yet or the frame's ``shape`` changed."""
        if self._mean is None or self._mean.shape != tuple(shape):
            return None
        if int(self._count[y0:y1, x0:x1].min()) < self.config.min_count:
            return None
        return self._mean[y0:y1, x0:x1]
