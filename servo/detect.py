"""Sub-pixel detection and tracking of the laser aiming spot.

The spot is a Gaussian-like blob (sigma ~1-8 px, possibly elliptical, often saturated in its
core) in one channel of an 8-bit image: the green channel of a BGR frame by default, or the
image itself for a grayscale frame.  Pixel convention (OpenCV's): (0, 0) is the *centre* of the
top-left pixel, ``u`` is the column (x) and ``v`` the row (y).

Method
------
Candidates (full frame)
    The signal channel is decimated 2x and a white top-hat (image minus its morphological
    opening by a square larger than the biggest spot) keeps only bright structures smaller than
    a spot: it is blind to illumination gradients, vignetting, large texture blotches and dark
    vessels.  Its peaks are taken in decreasing order; each structure is flood-filled away so
    that the next peak is a different one, and obvious non-spots (too big, too elongated, no
    contrast against a ring around them) are dropped before any measurement.  A candidate is
    centred on its core (above half its peak), or on the core's thickest part when a
    highlight is attached to it.
Measurement (full resolution, in a small window around a candidate)
    * Local background: a plane through the medians of the four 2-px window borders (robust to
      a vessel or highlight crossing the border; a strip covered by one is left out), then
      subtracted.  Where an instrument (lit, but far darker than tissue) covers part of
      the border, the plane goes through the rest.  A window whose border reaches a black
      region (outside the aperture) is rejected.
    * Weights ``clip(S - lo, 0, hi - lo)`` of the background-subtracted signal ``S``, with
      ``lo``/``hi`` fixed fractions of the peak: a saturated core becomes a flat plateau, so the
      level sets of a symmetric spot stay symmetric and the centroid is unbiased whatever the
      spot size, the saturation or the texture under the core.  Only the 4-connected blob
      above ``lo`` around the peak counts, so noise and other structures in the window do not;
      a lopsided blob (a highlight or a ridge touching the spot, an instrument edge cutting
      it) is first reduced to its part that is point-symmetric about the spot's centre.  A
      ring (a defocused beam) whose hole encloses the expected centre is measured as the
      disk it bounds, the hole at full weight.  A saturated plateau with a protrusion (a
      saturated highlight merged with a saturated spot) is split by an opening: the
      highlight and its flanks leave the blob, the rest is made point-symmetric about the
      spot's disc (for the gates), the centre and shape come from a Gaussian fitted to the
      unclipped flank that is left (``ln`` of the signal, a quadratic), and the confidence
      drops with the part of the blob left out.  A spot next to an instrument is measured
      the same way, from a Gaussian fitted to the part the instrument leaves visible (the
      pixels it dims would pull a centroid away from its edge).
    * Weighted centroid and second moments (orientation, elongation); the equivalent Gaussian
      sigma and amplitude come from the weights of the lower and upper half of the ``lo..hi``
      band, which does not need the (unknown, when saturated) true amplitude.
    * Gates: contrast, SNR, isolated blob, size, elongation, compactness and point symmetry
      (specular streaks, a spot merged with a highlight), a split plateau with nothing
      round left and, for colour images, the excess of the signal channel over the two
      others (white highlights; pixels clipped in every channel are left out of a spot that
      does not clip them all).
    * A blob too spread for a spot (a speckled one, broken up by dark grains) is measured
      once more in the window smoothed over a grain.
    * The measurement is repeated once in a window centred on the estimate and sized from the
      spot (reaching where it fades into the noise) when the first window was not.
Inputs
    8-bit grey or BGR frames as they are; 16-bit and float frames with their full scale
    (``white_level``), scaled to 0..255; raw Bayer frames with their pattern (``bayer``).
    Anything else (another dtype, a (H, W, 2) or 1-D array, NaN or infinite values, values
    above the full scale) raises a ValueError naming the problem.
Exposure
    Each spot reports its saturation (fraction of its pixels clipped) and contrast (peak
    over the local background); :func:`exposure_advice` turns them into "saturated" or
    "too_dim" with the figure, by the thresholds of :class:`DetectorConfig`.
Tracking
    :meth:`SpotDetector.detect` first measures the spot where the track predicts it (last
    position plus last motion, window sized from the last spot), then runs the candidate
    search on a small crop around the last position, and falls back to the full frame when
    both yield nothing.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import cv2
import numpy as np

from .spot_background import BackgroundConfig, SpotBackground

__all__ = ["DetectorConfig", "Spot", "SpotDetector", "exposure_advice"]

# OpenCV flood-fill flags (4-connected, fixed range; mask only / fill) and the MAD-to-sigma
# factor of a normal distribution: not tuning parameters.
_MASK_FLAGS = 4 | cv2.FLOODFILL_FIXED_RANGE | cv2.FLOODFILL_MASK_ONLY | (1 << 8)
_FILL_FLAGS = 4 | cv2.FLOODFILL_FIXED_RANGE | (1 << 8)
_MAD_TO_SIGMA = 1.4826
_PUBLIC_OPTIONS = (
    "min_contrast", "min_size_px", "max_size_px", "max_elongation", "min_channel_excess",
    "roi_half_px", "max_candidates",
)
_BAYER = {"BG": cv2.COLOR_BayerBG2BGR, "GB": cv2.COLOR_BayerGB2BGR,
          "RG": cv2.COLOR_BayerRG2BGR, "GR": cv2.COLOR_BayerGR2BGR}


@dataclass(frozen=True)
class DetectorConfig:
    """Every tuning parameter of :class:`SpotDetector`, in one frozen value.

    Grey levels are on the 0-255 scale whatever the input depth (16-bit and float frames are
    scaled to it by their ``white_level``).  The first group are the public options (also
    accepted as keyword arguments of :class:`SpotDetector`); the rest are internal tunings.

    Raises
    ------
    ValueError
        If a public option is out of range; the message names it.
    """

    # ---- public options (see SpotDetector)
    min_contrast: float = 40.0
    min_size_px: float = 0.8
    max_size_px: float = 6.0
    max_elongation: float = 2.0
    min_channel_excess: float = 0.3
    roi_half_px: int = 32
    max_candidates: int = 6
    # ---- exposure advice (see exposure_advice)
    # Advise "saturated" above this fraction of the spot's pixels clipped at full scale...
    advise_max_saturation: float = 0.25
    # ... and "too_dim" below this contrast (peak above the local background, over it).
    advise_min_contrast: float = 0.25
    # ---- measurement window
    # Width of the window border used to estimate the local background plane.
    ring_px: int = 2
    # Weight band of the centroid, as fractions of the background-subtracted peak.  hi stays
    # well below 1 so that a saturated plateau tilted by the illumination gradient is entirely
    # clipped.  lo is lower for small spots: their sampled centroid is less biased with a wider
    # support, and the texture under them matters less (its effect grows as sigma^2).
    lo_frac: float = 0.25
    lo_frac_small: float = 0.1
    small_sigma_px: tuple[float, float] = (1.5, 3.0)  # lo goes from small to lo_frac over this
    hi_frac: float = 0.8
    # The band must also start clear of the noise, in background noise sigmas.
    lo_noise_sigmas: float = 3.0
    # Minimum peak / background noise.
    min_snr: float = 5.0
    # The measurement window reaches where the spot falls to this level (grey levels), so that
    # its border is clear of the spot but as close as possible: texture under the spot that
    # the border plane does not follow grows with the window.  Bounded in sigmas along the
    # major axis.
    tail_level: float = 0.5
    window_sigmas_min: float = 3.0
    window_sigmas: float = 4.5
    # Peak search half size around a seed (px).
    core_half_px: int = 3
    # A first measurement this close to its window's centre and size is final (px), and with
    # a lower weight level this close (fraction of the peak).
    recentre_tolerance_px: int = 1
    resize_tolerance_px: int = 3
    lo_tolerance: float = 0.08
    # Four border strips whose medians disagree with a plane by more than this many noise
    # sigmas (or grey levels) mean one strip is covered by something (a streak, a black
    # region); a three-strip plane replaces the four-strip one when it fits this much better.
    inconsistent_sigmas: float = 3.0
    inconsistent_min: float = 2.0
    three_side_gain: float = 0.7
    # ---- shape gates
    # Allowed excess of the spread ratio over that of an unsaturated Gaussian (the largest for
    # a Gaussian: saturation makes it more compact); spots measure within +0.04, crossing
    # highlights ~+0.15.
    spread_margin: float = 0.08
    # A blob more lopsided than this (Spot.asymmetry) is made point-symmetric before weighting.
    symmetrize_above: float = 0.12
    # Bound on Spot.asymmetry: spots measure < 0.18 (sigma 1.2-5 px, up to 15x saturated), up
    # to ~0.3 when a vessel crosses a faint one; a spot merged with a highlight measures
    # 0.15-1.2, and above 0.3 its centroid is off by 0.5-12 px.
    max_skewness: float = 0.3
    # A blob cut by its window is measured again in a larger one only if it fills this
    # fraction of its bounding box (an ellipse fills pi / 4).
    compact_fill: float = 0.55
    # The thick part of a region: pixels at least this fraction as deep as its deepest one.
    thick_frac: float = 0.6
    # A saturated plateau of at least plateau_min_px pixels whose equivalent radius is below
    # plateau_roundness times its farthest pixel's distance has a highlight merged with it.
    plateau_min_px: int = 12
    plateau_roundness: float = 0.6
    # A plateau filling at least this fraction of its bounding box is an ellipse: not checked
    # further (an ellipse fills pi / 4 = 0.785 of it at any orientation for a circle, less when
    # elongated and tilted).
    plateau_fill: float = 0.72
    # Such a plateau is split by an opening with a disc of this fraction of its deepest
    # pixel's depth (a streak is thinner, the spot's disc survives whole); the highlight's
    # pixels and this many px around them leave the blob, which is then made point-symmetric
    # about the disc's centre, then about the last centroid (at most symmetric_passes times).
    plateau_open_frac: float = 0.7
    highlight_margin_px: int = 2
    symmetric_passes: int = 3
    # A mirrored pair whose clipped weights differ by more than the larger of these (noise
    # sigmas; fraction of the weight range) is left out: one of them is highlight.
    pair_noise_sigmas: float = 5.0
    pair_frac: float = 0.12
    # Its centre then comes from a Gaussian fitted to its unclipped flank, if within this
    # distance of the symmetric part's centroid (px).
    flank_max_shift_px: float = 1.5
    # ---- colour
    # Early colour gate on the peak pixel alone, as a fraction of min_channel_excess (lenient:
    # a saturated spot core with crosstalk is less pure than the spot as a whole).
    peak_excess_frac: float = 0.5
    # A channel at or above this level is taken as clipped (its colour is not measurable, and
    # the pixel counts as saturated); the early gate keeps clear of it (a strong spot's
    # near-white core is noisy).
    clipped_level: float = 250.0
    # A learned background (``learn_background``) is used for a window only if its border
    # residual is under this many times the sensor noise seen against it before (else the
    # tissue moved since it was learned).
    learned_misfit: float = 1.25
    early_clip_level: float = 230.0
    # Pixels this dark are outside the aperture (lit tissue is far brighter, even in a
    # vessel); a window border with more than this fraction of them is rejected.
    black_level: float = 8.0
    max_black_frac: float = 0.05
    # Border pixels below this fraction of the brightest strip's median, but not black, are
    # on an instrument (a vessel darkens tissue to >= ~0.7 of it, an instrument to ~0.1-0.3):
    # beyond max_black_frac of them, the plane goes through the rest of the border, if at
    # least min_lit_frac of it.
    instrument_frac: float = 0.5
    min_lit_frac: float = 0.5
    # ---- candidates (full frame and ROI)
    # Top-hat candidates start at this fraction of min_contrast, below the top-hat of a small
    # spot even after decimation; a candidate structure is zeroed down to region_frac of
    # that, so that its fringe does not come back as further candidates.
    candidate_frac: float = 0.7
    region_frac: float = 0.9
    # Largest candidate structure, in measurement window half sizes (a saturated spot at its
    # largest and most elongated spans ~1.2).
    max_extent_halves: float = 1.3
    # Candidate regions more elongated than this (times max_elongation) are not measured.
    prescreen_elongation_factor: float = 1.5
    # Cheap check before measuring: contrast of a candidate's peak over the median of 8 points
    # on a square ring this far (search pixels) outside it, as a fraction of min_contrast.  It
    # drops the top-hat's false peaks beside dark vessels.
    precheck_gap_px: int = 2
    precheck_frac: float = 0.5
    # Full-frame candidates are searched on the signal decimated by this factor.
    decimation: int = 2
    # Candidates measured in a tracking window.
    roi_candidates: int = 3
    # ---- speckle: a blob too spread for a spot is measured again with the window smoothed
    # by a Gaussian of this sigma (px, about a speckle grain); 0 disables it.
    speckle_smooth_px: float = 1.5
    # ---- rings (a defocused beam): a blob whose enclosed hole holds the expected centre is
    # measured as the disk it bounds, if the hole is at least this fraction of that disk.
    ring_hole_frac: float = 0.05

    def __post_init__(self) -> None:
        _check_real("min_contrast", self.min_contrast, low=1.0, high=255.0)
        _check_real("min_size_px", self.min_size_px, low=0.3, high=50.0)
        _check_real("max_size_px", self.max_size_px, low=self.min_size_px, high=50.0)
        _check_real("max_elongation", self.max_elongation, low=1.0, high=100.0)
        _check_real("min_channel_excess", self.min_channel_excess, low=0.0, high=0.99)
        _check_int("roi_half_px", self.roi_half_px, low=4)
        _check_int("max_candidates", self.max_candidates, low=1)
        _check_real("advise_max_saturation", self.advise_max_saturation, low=0.0, high=1.0)
        _check_real("advise_min_contrast", self.advise_min_contrast, low=0.0)
        _check_int("ring_px", self.ring_px, low=1)
        _check_int("decimation", self.decimation, low=1)
        _check_int("core_half_px", self.core_half_px, low=1)
        _check_int("roi_candidates", self.roi_candidates, low=1)
        if not 0.0 < self.lo_frac_small <= self.lo_frac < self.hi_frac < 1.0:
            raise ValueError("need 0 < lo_frac_small <= lo_frac < hi_frac < 1")




@dataclass(frozen=True)
class Spot:
    """A detected laser spot.

    Attributes
    ----------
    u, v : float
        Sub-pixel centre (px): column and row, (0, 0) at the centre of the top-left pixel.
    size_px : float
        Equivalent Gaussian sigma of the spot (px), ``det(cov_px2) ** 0.25``.
    confidence : float
        Detection quality in 0..1 (contrast, SNR, roundness, colour purity).
    peak : float
        Peak level above the local background (grey levels; saturation limits it).
    amplitude : float
        Amplitude of the equivalent Gaussian above the local background (grey levels);
        above ``peak`` when the spot is saturated.
    area_px : float
        Number of pixels in the measured blob (above the lower weight level).
    cov_px2 : tuple of float
        Equivalent Gaussian covariance ``(c_uu, c_uv, c_vv)`` (px^2).
    elongation : float
        Ratio of major to minor axis (>= 1).
    asymmetry : float
        Normalised third moment of the centroid weights: 0 for a point-symmetric spot.
    noise : float
        Robust standard deviation of the local background residual (grey levels).
    background : float
        Local background level under the spot (grey levels, 0-255 scale).
    saturation : float
        Fraction of the spot's pixels (its blob above the lower weight level) clipped at
        the sensor's full scale (>= ``DetectorConfig.clipped_level``): 0 for an unsaturated
        spot, towards 1 for a flat-topped one.
    contrast : float
        Peak above the local background, over the background (0.1: the spot is 10 % above
        the tissue).

    All grey levels are on the 0-255 scale, whatever the input depth (a 16-bit or float
    frame is scaled by its ``white_level``).
    """

    u: float
    v: float
    size_px: float
    confidence: float
    peak: float
    amplitude: float = 0.0
    area_px: float = 0.0
    cov_px2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    elongation: float = 1.0
    asymmetry: float = 0.0
    noise: float = 0.0
    background: float = 0.0
    saturation: float = 0.0
    contrast: float = 0.0

    @property
    def sigma_major_px(self) -> float:
        """Gaussian sigma along the major axis (px)."""
        cuu, cuv, cvv = self.cov_px2
        half_trace = 0.5 * (cuu + cvv)
        det = cuu * cvv - cuv * cuv
        return math.sqrt(half_trace + math.sqrt(max(half_trace * half_trace - det, 0.0)))


class _Geometry(NamedTuple):
    """Index and coordinate tables of a rows x cols measurement window (cached)."""

    dx: np.ndarray  # column coordinates from the window centre
    dy: np.ndarray  # row coordinates from the window centre
    strips: np.ndarray | None  # (4, n) flat indices of top/bottom/left/right strips if square
    strips_tb: np.ndarray  # (2, n) top and bottom strips (corners excluded)
    strips_lr: np.ndarray  # (2, m) left and right strips (corners excluded)
    ring: np.ndarray  # flat indices of the whole border
    ring_design: np.ndarray  # (3, ring size): 1, x, y of the border pixels
    ring_mask: np.ndarray  # uint8 mask of the border
    half_x: float  # distance from the centre to the left/right strip centres
    half_y: float  # same for the top/bottom strips


class SpotDetector:
    """Sub-pixel laser spot detector with ROI tracking.

    Parameters
    ----------
    channel : int or None, optional
        Channel of a 3-channel (BGR) image holding the spot; None means green (1).  A 2D image
        is always used as is.
    bayer : {"BG", "GB", "RG", "GR"} or None, optional
        Frames are raw Bayer mosaics with this pattern (OpenCV's names: ``"BG"`` is decoded by
        ``cv2.COLOR_BayerBG2BGR``, whose top-left 2x2 block is R G / G B); they are
        demosaiced, then treated as BGR frames.  A raw frame cannot be told from a grey one,
        so the pattern must be given.
    white_level : float or None, optional
        Full scale of 16-bit and float frames (e.g. 4095 for 12-bit data in uint16, 1.0 for
        float frames in 0..1); required for them (it cannot be guessed), and must be None or
        255 for 8-bit frames.  Such frames are scaled to 0..255, so every grey level in the
        options and on :class:`Spot` is on that scale.
    config : DetectorConfig, optional
        Every tuning parameter; the keyword options below override its fields.
    min_contrast : float, optional
        Minimum peak above the local background (grey levels).
    min_size_px, max_size_px : float, optional
        Accepted range of the equivalent Gaussian sigma (px).
    max_elongation : float, optional
        Maximum major/minor axis ratio; specular streaks are more elongated.
    min_channel_excess : float, optional
        Colour images only: minimum weighted fraction of the spot signal by which the spot
        channel exceeds the two others (relative to their local backgrounds).  White specular
        highlights score ~0, the green spot ~0.8.  0 disables the test.
    roi_half_px : int, optional
        Half size of the tracking search window (px).
    max_candidates : int, optional
        Maximum number of full-frame candidates measured per frame (bounds the worst-case time).
    learn_background : bool, optional
        Learn the tissue around the tracked spot from the frames in which the spot was
        elsewhere, and measure against it instead of the border plane where it fits better
        (:mod:`servo.spot_background`; texture under the spot then no longer biases it).
        Learned by :meth:`detect` only (from spots found where their track predicted
        them), kept across :meth:`reset`; ``detector.background.reset()`` forgets it.  For
        one camera looking at one scene.
    background_config : BackgroundConfig, optional
        Its tuning.

    Raises
    ------
    ValueError
        If an argument is out of range; the message names it.

    Notes
    -----
    A spot is reported only when its whole blob and a background border around it (3 to 4.5
    sigma from the centre) lie in the image, clear of black regions, highlights or other
    spots; otherwise the detector returns None rather than a biased position.
    """

    def __init__(
        self,
        *,
        channel: int | None = None,
        bayer: str | None = None,
        white_level: float | None = None,
        config: DetectorConfig | None = None,
        learn_background: bool = False,
        background_config: BackgroundConfig | None = None,
        **options: float,
    ) -> None:
        if channel is not None and (_not_int(channel) or channel not in (0, 1, 2)):
            raise ValueError(f"channel must be None, 0, 1 or 2, got {channel!r}")
        if bayer is not None and bayer not in _BAYER:
            raise ValueError(f"bayer must be None or one of {sorted(_BAYER)}, got {bayer!r}")
        if white_level is not None:
            _check_real("white_level", white_level, low=1e-6)
        if not isinstance(learn_background, bool):
            raise ValueError(f"learn_background must be a bool, got {learn_background!r}")
        if config is not None and not isinstance(config, DetectorConfig):
            raise ValueError(f"config must be a DetectorConfig, got {type(config).__name__}")
        unknown = sorted(set(options) - set(_PUBLIC_OPTIONS))
        if unknown:
            raise TypeError(f"unexpected keyword arguments {unknown}")
        config = config or DetectorConfig()
        if options:
            config = dataclasses.replace(config, **options)
        self.config = config
        self.channel = channel
        self.bayer = bayer
        self.white_level = None if white_level is None else float(white_level)
        # The opening must flatten the largest spot: a square 3.5 sigma wide keeps < 5 % of it.
        side_full_px = _odd(math.ceil(3.5 * self.max_size_px))
        side_dec_px = _odd(math.ceil(side_full_px / self.config.decimation))
        self._kernel_full = cv2.getStructuringElement(cv2.MORPH_RECT, (side_full_px,) * 2)
        self._kernel_dec = cv2.getStructuringElement(cv2.MORPH_RECT, (side_dec_px,) * 2)
        self._kernels: dict[int, np.ndarray] = {}
        self._half_min_px = 2 * self.config.ring_px + 2
        major_px = self.max_size_px * math.sqrt(self.max_elongation)
        self._half_max_px = math.ceil(self.config.window_sigmas * major_px) + self.config.ring_px
        self._last: Spot | None = None
        self._motion = (0.0, 0.0)  # last frame-to-frame displacement of the track (px)
        self.background: SpotBackground | None = SpotBackground(background_config) \
            if learn_background else None

    @property
    def min_contrast(self) -> float:
        return self.config.min_contrast

    @property
    def min_size_px(self) -> float:
        return self.config.min_size_px

    @property
    def max_size_px(self) -> float:
        return self.config.max_size_px

    @property
    def max_elongation(self) -> float:
        return self.config.max_elongation

    @property
    def min_channel_excess(self) -> float:
        return self.config.min_channel_excess

    @property
    def roi_half_px(self) -> int:
        return self.config.roi_half_px

    @property
    def max_candidates(self) -> int:
        return self.config.max_candidates

    # ------------------------------------------------------------------ public API

    @property
    def last(self) -> Spot | None:
        """The last spot returned by :meth:`detect` (None when the track is lost)."""
        return self._last

    def reset(self) -> None:
        """Forget the track: the next :meth:`detect` searches the full frame."""
        self._last = None
        self._motion = (0.0, 0.0)

    def detect(self, image: np.ndarray) -> Spot | None:
        """Detect the spot, tracking it from frame to frame.

        With a track, the spot is first measured directly where it is predicted (last
        position plus last motion), then searched in a ``roi_half_px`` window around the
        last position; a full-frame search is the fallback when both find nothing.
        Updates the track.

        Parameters
        ----------
        image : numpy.ndarray
            (H, W) or (H, W, 3) frame (see the class notes for depths and Bayer).

        Returns
        -------
        Spot or None
            The spot, or None when there is none (never a guess); None also drops the track.

        Raises
        ------
        ValueError
            If ``image`` is not a usable frame; the message names the problem.
        """
        signal, colour = self._prepare(image)
        spot = None
        last = self._last
        predicted = False
        if last is not None:
            spot = self._predicted(signal, colour, last)
            predicted = spot is not None
            if spot is None:
                centre = (round(last.u), round(last.v), self.roi_half_px)
                hint = (last.sigma_major_px, last.size_px, last.amplitude)
                spot = self._roi(signal, colour, centre, hint)
        if spot is None:
            spot = self.detect_full(image)
        self._motion = (0.0, 0.0)
        if spot is not None and last is not None:
            self._motion = (spot.u - last.u, spot.v - last.v)
        self._last = spot
        if predicted and self.background is not None:
            # Only from a spot found where its track said: a re-acquired spot may be a
            # false one, and learning around it would learn the true spot as tissue.
            self.background.learn(signal, spot.u, spot.v, sigma_px=spot.sigma_major_px,
                                  noise=spot.noise)
        return spot

    def _predicted(self, signal: np.ndarray, colour: np.ndarray | None, last: Spot) -> Spot | None:
        """Measure the spot where the track predicts it, in a window sized from the last one.

        The cheapest path (no candidate search): for a spot moving smoothly it is usually a
        single measurement.  A spot that moved further than expected is left to the ROI search.
        """
        du, dv = self._motion
        u, v = round(last.u + du), round(last.v + dv)
        half = self._window_half(last.sigma_major_px, last.amplitude)
        return self._refine(signal, colour, (u, v, half, _lo_frac(self.config, last.size_px)), [])

    def detect_full(self, image: np.ndarray) -> Spot | None:
        """Search the whole frame; does not read or change the tracking state.

        Parameters
        ----------
        image : numpy.ndarray
            (H, W) or (H, W, 3) frame (see the class notes for depths and Bayer).

        Returns
        -------
        Spot or None
            The most confident spot, or None.

        Raises
        ------
        ValueError
            If ``image`` is not a usable frame; the message names the problem.
        """
        signal, colour = self._prepare(image)
        small, phase = _decimate(self.config, signal)
        tophat = cv2.morphologyEx(small, cv2.MORPH_TOPHAT, self._kernel_dec)
        origin = (float(self.config.decimation), phase, phase)
        return self._search(signal, colour, (small, tophat), origin, self.max_candidates)

    def detect_roi(
        self,
        image: np.ndarray,
        u_px: float,
        v_px: float,
        half_px: int | None = None,
        *,
        size_px: float | None = None,
    ) -> Spot | None:
        """Search only a window around ``(u_px, v_px)``; does not change the tracking state.

        Only the window is read from the image (no whole-frame conversion).  The measurement
        of a spot found near the window edge may use pixels just outside it.

        Parameters
        ----------
        image : numpy.ndarray
            (H, W) or (H, W, 3) frame (see the class notes for depths and Bayer).
        u_px, v_px : float
            Window centre (px, column and row).
        half_px : int, optional
            Window half size (px); default ``roi_half_px``.
        size_px : float, optional
            Expected major-axis sigma (px), e.g. from the previous frame: sizes the
            measurement window directly, which usually saves a second measurement pass.

        Returns
        -------
        Spot or None
            The most confident spot found in the window, or None.

        Raises
        ------
        ValueError
            If ``image`` is invalid, or another argument is not a finite number in range.
        """
        signal, colour = self._prepare(image)
        _check_real("u_px", u_px)
        _check_real("v_px", v_px)
        half = self.roi_half_px if half_px is None else half_px
        _check_int("half_px", half, low=4)
        if size_px is not None:
            _check_real("size_px", size_px, low=0.0, high=1e3)
        hint = None if size_px is None else (size_px, size_px, None)
        return self._roi(signal, colour, (round(u_px), round(v_px), half), hint)

    def _roi(
        self,
        signal: np.ndarray,
        colour: np.ndarray | None,
        centre: tuple[int, int, int],
        hint: tuple[float, float, float | None] | None,
    ) -> Spot | None:
        """:meth:`detect_roi` on validated arguments.

        ``centre = (u, v, half)``; ``hint = (sigma_major_px, size_px, amplitude or None)`` of
        the expected spot, if known.
        """
        u, v, half = centre
        height, width = signal.shape
        x0, x1 = max(u - half, 0), min(u + half + 1, width)
        y0, y1 = max(v - half, 0), min(v + half + 1, height)
        if x1 - x0 < 3 or y1 - y0 < 3:
            return None
        crop = np.ascontiguousarray(signal[y0:y1, x0:x1])
        window_half = size_px = None
        kernel = self._kernel_full
        if hint is not None:
            sigma_major_px, size_px, amplitude = hint
            window_half = self._window_half(sigma_major_px, amplitude)
            # A known spot size allows a smaller (cheaper) opening; it is kept generous since
            # the spot may have grown.
            kernel = self._kernel(_odd(math.ceil(6.0 * sigma_major_px)))
        tophat = cv2.morphologyEx(crop, cv2.MORPH_TOPHAT, kernel)
        origin = (1.0, float(x0), float(y0))
        return self._search(
            signal,
            colour,
            (crop, tophat),
            origin,
            self.config.roi_candidates,
            first=True,
            window_half=window_half,
            size_px=size_px,
        )

    def _kernel(self, side_px: int) -> np.ndarray:
        """Square structuring element, at most as large as the full-resolution one (cached)."""
        side_px = min(max(side_px, 7), self._kernel_full.shape[0])
        kernel = self._kernels.get(side_px)
        if kernel is None:
            kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (side_px, side_px))
            self._kernels[side_px] = kernel
        return kernel

    # ------------------------------------------------------------------ candidates

    def _prepare(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Validate; return the signal channel and the colour image (or None).

        8-bit frames are used as they are (the signal is a view); 16-bit and float frames
        are scaled to 0..255 float32 by ``white_level``; a raw Bayer frame is demosaiced.
        Anything else is refused with a ValueError that names what is wrong.
        """
        image = _as_frame(image, self.bayer, self.white_level)
        if image.ndim == 2:
            colour = None
            signal = image
        else:
            colour = image
            signal = image[:, :, 1 if self.channel is None else self.channel]
        return signal, colour

    def _window_half(self, sigma_major_px: float, amplitude: float | None) -> int:
        """Measurement window half size for a spot (major-axis sigma, amplitude if known)."""
        reach = self.config.window_sigmas
        if amplitude is not None and amplitude > self.config.tail_level:
            reach = math.sqrt(2.0 * math.log(amplitude / self.config.tail_level))
            reach = min(max(reach, self.config.window_sigmas_min), self.config.window_sigmas)
        half = math.ceil(reach * sigma_major_px) + self.config.ring_px + 1
        return _clip_int(half, self._half_min_px, self._half_max_px)

    def _search(
        self,
        signal: np.ndarray,
        colour: np.ndarray | None,
        search: tuple[np.ndarray, np.ndarray],
        origin: tuple[float, float, float],
        max_count: int,
        *,
        first: bool = False,
        window_half: int | None = None,
        size_px: float | None = None,
    ) -> Spot | None:
        """Measure the top-hat peaks in decreasing order; return the most confident spot.

        ``search = (base, tophat)``: the (decimated or cropped) signal and its top-hat, which
        is consumed (candidate regions are zeroed).  ``origin = (scale, x_off, y_off)`` maps
        their pixels to full resolution, ``u = x_off + scale * x``.  With ``first`` (a small
        window, which holds one spot at most) the first spot found is returned.
        ``window_half`` fixes the first measurement window (else it is sized from the
        candidate) and ``size_px`` (the expected spot sigma) its weight band; both come from
        the track, and then the candidates are screened by the measurement alone.
        """
        base, tophat = search
        scale, x_off, y_off = origin
        lo_frac = self.config.lo_frac if size_px is None else _lo_frac(self.config, size_px)
        threshold = self.config.candidate_frac * self.min_contrast
        best: Spot | None = None
        blobs: list[tuple[int, int, np.ndarray]] = []
        measured = 0
        # Bounded: every iteration zeroes at least the peak; 4x leaves room for cheap skips.
        for _ in range(4 * max_count):
            _, peak, _, peak_xy = cv2.minMaxLoc(tophat)
            if peak < threshold or measured >= max_count:
                break
            # When tracking, the measurement itself screens the (few) candidates.
            seed = self._seed(base, tophat, peak, peak_xy, scale, screen=window_half is None)
            if seed is None:
                continue
            cx, cy, extent = seed
            u, v = round(x_off + scale * cx), round(y_off + scale * cy)
            # The fringe of a structure already measured would only measure it again.
            if any(_covers(blob, u, v) for blob in blobs):
                continue
            half = window_half
            if half is None:
                # An unsaturated core (half peak) is ~2.4 sigma wide, a saturated one wider
                # (up to ~5 sigma): a first window of 3-5 sigma.
                saturated = base.item(*peak_xy[::-1]) >= self.config.clipped_level
                half = math.ceil((1.0 if saturated else 1.4) * scale * extent) + self.config.ring_px
                half = _clip_int(half, self._half_min_px, self._half_max_px)
            measured += 1
            spot = self._refine(signal, colour, (u, v, half, lo_frac), blobs)
            if spot is not None and first:
                return spot
            if spot is not None and (best is None or spot.confidence > best.confidence):
                best = spot
        return best

    def _seed(
        self,
        base: np.ndarray,
        tophat: np.ndarray,
        peak: float,
        peak_xy: tuple[int, int],
        scale: float,
        *,
        screen: bool = True,
    ) -> tuple[float, float, int] | None:
        """Zero the structure at a top-hat peak; return its core's centre and size, or None.

        The core is the structure down to half its peak: its centre and size seed the
        measurement window (the first maximum of a saturated plateau is on its edge).  The
        structure is zeroed around its core down to the candidate level, so that its fringe
        does not come back as candidates, but not further: a spot next to a highlight, merged
        with it at that low level, keeps its own candidate.  None when it cannot be a spot:
        too big or, if ``screen``, too faint against a ring around it or too elongated.
        """
        height, width = tophat.shape
        reach = int(self._half_max_px / scale) + 1
        x, y = peak_xy
        x0, x1 = max(x - reach, 0), min(x + reach + 1, width)
        y0, y1 = max(y - reach, 0), min(y + reach + 1, height)
        sub = tophat[y0:y1, x0:x1]
        cfg = self.config
        low = min(cfg.region_frac * cfg.candidate_frac * self.min_contrast, 0.5 * peak)
        core = np.zeros((y1 - y0 + 2, x1 - x0 + 2), np.uint8)
        core_area, _, _, (kx, ky, kw, kh) = cv2.floodFill(
            sub, core, (x - x0, y - y0), 0, 0.5 * peak, 255, _MASK_FLAGS
        )
        region = core[1 + ky : 1 + ky + kh, 1 + kx : 1 + kx + kw]
        extent = max(kw, kh)
        margin = extent + 2
        ex0, ey0 = max(kx - margin, 0), max(ky - margin, 0)
        near = sub[ey0 : ky + kh + margin, ex0 : kx + kw + margin]
        fringe = np.zeros((near.shape[0] + 2, near.shape[1] + 2), np.uint8)
        start = (x - x0 - ex0, y - y0 - ey0)
        cv2.floodFill(near, fringe, start, 0, peak - low, 255, _FILL_FLAGS)
        if extent * scale > self.config.max_extent_halves * self._half_max_px:
            return None
        filled = None
        if not _compact(self.config, region, core_area):
            filled, holes = _filled(region)
            if not _ring_sized(self.config, holes, core_area) or not _compact(
                    self.config, filled, holes + core_area):
                filled = None
        if filled is not None:
            region = filled  # a ring: centred on the disk it bounds
        if filled is not None or _compact(self.config, region, core_area):
            tx, ty = 0.5 * (kw - 1), 0.5 * (kh - 1)
        else:
            # A spot touched by a highlight: the centre of the core's thickest part.
            region, (tx, ty), extent = _thick_part(self.config, region, centroid=False)
        cx, cy = x0 + kx + tx, y0 + ky + ty
        if not screen:
            return cx, cy, extent
        gap = (extent + 1) // 2 + self.config.precheck_gap_px
        contrast = float(base[y, x]) - _ring_median(base, round(cx), round(cy), gap)
        if contrast < self.config.precheck_frac * self.min_contrast:
            return None
        if _region_elongation(cv2.moments(region, True)) > (
            self.config.prescreen_elongation_factor * self.max_elongation
        ):
            return None
        return cx, cy, extent

    # ------------------------------------------------------------------ measurement

    def _refine(
        self,
        signal: np.ndarray,
        colour: np.ndarray | None,
        window: tuple[int, int, int, float],
        blobs: list[tuple[int, int, np.ndarray]],
    ) -> Spot | None:
        """Measure in ``window = (u, v, half, lo_frac)``; again in a window centred on and
        sized to the spot (and with its weight band) if that differs.

        Every blob measured is appended to ``blobs``.
        """
        u, v, half, lo_frac = window
        spot, half = self._measure_growing(signal, colour, window, blobs)
        if spot is None:
            return None
        u2, v2 = round(spot.u), round(spot.v)
        half2 = self._window_half(spot.sigma_major_px, spot.amplitude)
        lo_frac2 = _lo_frac(self.config, spot.size_px)
        centred = max(abs(u2 - u), abs(v2 - v)) <= self.config.recentre_tolerance_px
        same = (
            abs(half2 - half) <= self.config.resize_tolerance_px
            and abs(lo_frac2 - lo_frac) <= self.config.lo_tolerance
        )
        if not (centred and same):
            spot = self._measure_growing(signal, colour, (u2, v2, half2, lo_frac2), blobs)[0]
        # Judged on the final window only: an off-centre first window skews a faint spot.
        if spot is None or spot.asymmetry > self.config.max_skewness:
            return None  # lopsided: the spot merges with a highlight
        return spot

    def _measure_growing(
        self,
        signal: np.ndarray,
        colour: np.ndarray | None,
        window: tuple[int, int, int, float],
        blobs: list[tuple[int, int, np.ndarray]],
    ) -> tuple[Spot | None, int]:
        """Measure; if the blob reaches the window border, retry once in a larger window.

        Returns the spot (or None) and the window half size finally used.
        """
        u, v, half, lo_frac = window
        spot, touched = self._measure(signal, colour, window, blobs)
        if touched and half < self._half_max_px and _compact(self.config, blobs[-1][2]):
            half = min(2 * half, self._half_max_px)
            spot, _ = self._measure(signal, colour, (u, v, half, lo_frac), blobs)
        return spot, half

    def _measure(
        self,
        signal: np.ndarray,
        colour: np.ndarray | None,
        window: tuple[int, int, int, float],
        blobs: list[tuple[int, int, np.ndarray]],
        *,
        smooth: bool = False,
    ) -> tuple[Spot | None, bool]:
        """Measure the spot in ``window = (u, v, half, lo_frac)`` (centre pixel, half size,
        lower weight level / peak); return (spot or None, whether its blob touched the border).

        A blob too spread for a spot may be a speckled one (dark grains break it up): it is
        measured once more with the window smoothed over the grain (``smooth``), which keeps a
        symmetric spot's level sets symmetric; a blob spread for another reason stays spread.

        Written flat, with few array operations: it runs a few times per frame and its cost
        is dominated by per-call overhead on these small windows.
        """
        u, v, half, lo_frac = window
        height, width = signal.shape
        x0, x1 = max(u - half, 0), min(u + half + 1, width)
        y0, y1 = max(v - half, 0), min(v + half + 1, height)
        if x1 - x0 < 2 * self.config.ring_px + 3 or y1 - y0 < 2 * self.config.ring_px + 3:
            return None, False
        window_raw = signal[y0:y1, x0:x1]  # the signal as sensed (clipping, instruments)
        s = window_raw.astype(np.float32, order="C")
        rows, cols = s.shape
        cx, cy = u - x0, v - y0  # the window's centre pixel (the expected spot)
        ccx, ccy = min(cx, cols - 1), min(cy, rows - 1)  # ... as an index into the window
        geometry = _geometry(rows, cols, self.config.ring_px)
        learned = None if self.background is None else self.background.window(
            x0, y0, x1, y1, signal.shape)
        raw = None if learned is None else s.copy()
        background = _subtract_background(self.config, s, geometry)
        if background is None:
            return None, False
        noise, level = background
        if smooth:
            s = cv2.GaussianBlur(s, (0, 0), self.config.speckle_smooth_px)
        headroom = None  # the least a clipped pixel rose above the learned tissue
        if raw is not None:
            against = self._against_learned(raw, learned, geometry, noise, lo_frac)
            if against is not None:
                s, noise, headroom, offset = against
                level = float(learned[ccy, ccx]) + offset
        peak, px, py = _core_peak(self.config, s, cx, cy)
        if peak < self.min_contrast or peak < self.config.min_snr * noise:
            # Perhaps the hole of a ring: its brightest pixel is further out.
            peak, px, py = _inner_peak(self.config, s)
            if peak < self.min_contrast or peak < self.config.min_snr * noise:
                return None, False
        check_colour = colour is not None and self.min_channel_excess > 0.0
        if check_colour:
            block = colour[y0:y1, x0:x1]
            others = self._other_backgrounds(block, geometry)
            if self._white_peak(block, others, (px, py), peak):
                return None, False  # cheap early exit for most white highlights
        lo = max(lo_frac * peak, self.config.lo_noise_sigmas * noise)
        hi = self.config.hi_frac * peak
        if headroom is not None:
            hi = min(hi, headroom)
        if check_colour:
            # Pixels clipped in every channel are a white highlight's core (the beam's own
            # colour is not there): out of the spot, so that one merged with it is lopsided
            # and measured by its symmetric part.  Unless the peak or the expected centre is
            # one (a beam so bright that it clips all channels).
            clip = self.config.clipped_level
            white = cv2.inRange(block, (clip, clip, clip), (255, 255, 255))
            if cv2.countNonZero(white) and not white.item(py, px) and not white.item(ccy, ccx):
                s[white.view(bool)] = -np.inf
        blob, area, box = _low_blob(s, (px, py), peak, lo)
        if not blob.item(ccy, ccx):
            hole = _ring_hole(self.config, blob, ccx, ccy)
            if hole is None:
                if (px, py) != _core_peak(self.config, s, cx, cy)[1:]:
                    return None, False  # the peak found further out is something else
            else:
                inner = hole.view(bool)
                np.maximum(s, hi, out=s, where=inner)
                blob |= hole
                area += cv2.countNonZero(hole)
                box = cv2.boundingRect(blob)
        split = _split_plateau(self.config, window_raw, (px, py), (ccx, ccy))
        kept_frac = 1.0  # of the blob, in the measurement: less is less sure
        visible = None  # the blob without a merged highlight or an instrument's part of it
        if split is not None:
            # A saturated highlight merged with the spot: measured without it.
            disc, highlight = split
            if disc is None:
                return None, False  # nothing round left
            whole = area
            visible = _blob_without(self.config, blob, highlight, keep=disc)
            weighted, blob, area, box = _symmetric_about(self.config, s, visible, disc, lo, hi,
                                                         noise)
            if weighted is None:
                return None, False
            asymmetry = _skewness(weighted[3])
            kept_frac = area / max(whole, 1)
        else:
            weighted = None if _touches(self.config, box, s.shape) else _clipped(
                s, blob, box, lo, hi)
            asymmetry = math.inf if weighted is None else _skewness(weighted[3])
        instrument = split is None and (
            float(window_raw.min()) < self.config.instrument_frac * level)
        if instrument:  # its pixels dim the spot's part on it: out of the fit below
            dark = (window_raw < self.config.instrument_frac * level).view(np.uint8)
            visible = _blob_without(self.config, blob, dark)
        if split is None and asymmetry > self.config.symmetrize_above:
            # Something touches the spot on one side (or runs off the window): keep the
            # point-symmetric part of the blob only.
            plateau = None
            if instrument:
                # Cut by an instrument: centred on the plateau if saturated.
                plateau = (window_raw >= self.config.clipped_level).view(np.uint8)
            blob, area, box = _symmetrized(self.config, s, blob, (px, py), peak, plateau)
            if area == 0:
                return None, False
            touches = _touches(self.config, box, s.shape)
            weighted = None if touches else _clipped(s, blob, box, lo, hi)
            asymmetry = math.inf if weighted is None else _skewness(weighted[3])
        fit = None  # (centre, cov, amplitude) from the visible part, where a part is not
        if visible is not None and weighted is not None and weighted[3]["m00"] > 0.0:
            # The centre and shape from the part left visible: the weights lack the rest,
            # and around an instrument the dimmed pixels would pull a centroid off its edge.
            mw = weighted[3]
            fit = _flank_fit(self.config, s, window_raw, visible, lo, (
                box[0] + mw["m10"] / mw["m00"], box[1] + mw["m01"] / mw["m00"]))
        bx, by, bw, bh = box
        blobs.append((x0 + bx, y0 + by, blob[by : by + bh, bx : bx + bw]))
        if weighted is None:
            return None, True  # not isolated, or the window is too small
        weights, s_blob, inside, m = weighted
        mass = m["m00"]
        if mass <= 0.0:
            return None, False
        if fit is None:
            sigma2 = _band_sigma2(weights, mass, lo, hi)
            shape = _shape((m["mu20"] / mass, m["mu11"] / mass, m["mu02"] / mass), sigma2)
            centre = (bx + m["m10"] / mass, by + m["m01"] / mass)
            amplitude = None
        else:  # the band lacks the pixels left out (highlight, instrument): the fit's shape
            centre, fitted_cov, amplitude = fit
            sigma2 = math.sqrt(max(fitted_cov[0] * fitted_cov[2] - fitted_cov[1] ** 2, 0.0))
            shape = _shape(fitted_cov, sigma2)
        if shape is None:
            return None, False
        cov, elongation = shape
        size = math.sqrt(sigma2)
        if not self.min_size_px <= size <= self.max_size_px or elongation > self.max_elongation:
            return None, False
        limit = _gaussian_spread_ratio(lo / peak, hi / peak) + self.config.spread_margin
        if _spread_ratio(m, lo, hi) > limit:
            if smooth or self.config.speckle_smooth_px <= 0.0:
                return None, False
            blobs.pop()
            return self._measure(signal, colour, window, blobs, smooth=True)
        purity = 1.0
        if check_colour:
            excess = _channel_excess(self.config, block, others, (bx, by, bw, bh), weights, s_blob)
            if excess < self.min_channel_excess:
                return None, False
            purity = min(1.0, excess / (2.0 * self.min_channel_excess))
        if amplitude is None:
            amplitude = _band_amplitude(mass, sigma2, lo, hi)
        spot = Spot(
            u=x0 + centre[0],
            v=y0 + centre[1],
            size_px=size,
            confidence=self._confidence(peak, noise, elongation) * purity * kept_frac,
            peak=peak,
            amplitude=amplitude,
            area_px=float(area),
            cov_px2=cov,
            elongation=elongation,
            asymmetry=asymmetry,
            noise=noise,
            background=level,
            saturation=self._saturation(signal, (x0 + bx, y0 + by), inside, area),
            contrast=peak / max(level, 1.0),
        )
        return spot, False

    def _against_learned(
        self,
        raw: np.ndarray,
        learned: np.ndarray,
        geometry: _Geometry,
        plane_noise: float,
        lo_frac: float,
    ) -> tuple[np.ndarray, float, float | None, float] | None:
        """The window ``raw`` (consumed) less the tissue learned under it
        (:mod:`servo.spot_background`) and a residual plane: ``(signal, noise, headroom,
        residual level at the centre)``, or None to keep the plane.

        Used when it fits the border better than the plane did (``plane_noise``) and about
        as well as it fitted before (``learned_misfit``; else the tissue moved since).  A
        clipped pixel only says "at least its headroom" over the learned tissue, and bright
        tissue leaves less: clipped pixels are set to the largest headroom (a flat top at
        full weight) and ``headroom`` (the least) caps the weights' top level, so that tissue
        under a saturated core does not tilt them; too little headroom: the plane.
        """
        cfg = self.config
        clipped = raw >= cfg.clipped_level
        raw -= learned
        fit = _subtract_background(cfg, raw, geometry, check_black=False)
        known_noise = self.background.noise_estimate
        if fit is None or fit[0] >= plane_noise or (
                known_noise is not None and fit[0] >= cfg.learned_misfit * known_noise):
            return None
        noise = fit[0]
        headroom = None
        if clipped.any():
            top, headroom = float(raw[clipped].max()), float(raw[clipped].min())
            if headroom < 2.0 * max(lo_frac * top, cfg.lo_noise_sigmas * noise):
                return None
            raw[clipped] = top
        self.background.note_noise(noise)
        return raw, noise, headroom, fit[1]

    def _saturation(
        self, signal: np.ndarray, origin: tuple[int, int], inside: np.ndarray, area: int
    ) -> float:
        """Fraction of the blob's pixels at or above the clipping level in the raw signal."""
        x, y = origin
        rows, cols = inside.shape
        raw = signal[y : y + rows, x : x + cols]
        clipped = np.count_nonzero((raw >= self.config.clipped_level) & (inside > 0))
        return float(clipped) / max(area, 1)

    def _confidence(self, peak: float, noise: float, elongation: float) -> float:
        """Product of contrast, SNR and roundness scores, each 1 for an ideal spot."""
        contrast = 1.0 - math.exp(-peak / self.min_contrast)
        snr = 1.0 - math.exp(-peak / (4.0 * self.config.min_snr * max(noise, 0.5)))
        roundness = 1.0
        if self.max_elongation > 1.0:
            roundness = 1.0 - ((elongation - 1.0) / (self.max_elongation - 1.0)) ** 2
        return min(max(contrast * snr * max(roundness, 0.05), 0.0), 1.0)

    def _white_peak(
        self,
        block: np.ndarray,
        others: tuple[tuple[int, float], tuple[int, float]],
        peak_xy: tuple[int, int],
        peak: float,
    ) -> bool:
        """Whether the peak pixel alone is clearly not pure enough for a spot.

        Only judged when measurable: in a very strong spot the other channels may clip too.
        """
        px, py = peak_xy
        rest = -math.inf
        for channel, level in others:
            value = block.item(py, px, channel)
            if value >= self.config.early_clip_level:
                return False
            rest = max(rest, value - level)
        return peak - rest < self.config.peak_excess_frac * self.min_channel_excess * peak

    def _other_backgrounds(
        self, block: np.ndarray, geometry: _Geometry
    ) -> tuple[tuple[int, float], tuple[int, float]]:
        """The two non-spot channels of a colour window and their median over its border
        (a median: an instrument or a highlight over part of the border does not shift it)."""
        chan = 1 if self.channel is None else self.channel
        first, second = (c for c in range(3) if c != chan)
        border = block.reshape(-1, 3)[geometry.ring]
        mid = border.shape[0] // 2
        levels = np.partition(border[:, (first, second)], mid, axis=0)[mid]
        return (first, float(levels[0])), (second, float(levels[1]))



def exposure_advice(
    spot: Spot | None, config: DetectorConfig | None = None
) -> tuple[str, float] | None:
    """Whether the camera exposure (or the aiming beam's power) should change.

    Returns ``("saturated", fraction)`` when more than ``config.advise_max_saturation`` of
    the spot's pixels are clipped (the figure is that fraction), ``("too_dim", contrast)``
    when its contrast (peak above the background, over the background) is below
    ``config.advise_min_contrast``, else None (also for no spot).  A saturated spot is still
    measured without bias, but its size and amplitude are extrapolated and a larger one
    risks merging with highlights; a dim one is noisier.
    """
    if spot is None:
        return None
    config = config or DetectorConfig()
    if spot.saturation > config.advise_max_saturation:
        return "saturated", float(spot.saturation)
    if spot.contrast < config.advise_min_contrast:
        return "too_dim", float(spot.contrast)
    return None

# ---------------------------------------------------------------------- helpers


def _channel_excess(cfg: DetectorConfig,
    block: np.ndarray,
    others: tuple[tuple[int, float], tuple[int, float]],
    box: tuple[int, int, int, int],
    weights: np.ndarray,
    s_blob: np.ndarray,
) -> float:
    """Weighted fraction of the spot signal by which its channel beats the other two.

    ``block`` is the colour window, ``others`` the other channels and their backgrounds,
    ``box`` the blob's box in the window.  The weights are the centroid weights, so the
    saturated core counts as much as the unsaturated flanks, except where another channel
    is clipped: colour is not measurable there (a strong spot's core, a highlight's core).
    """
    (first, level_1), (second, level_2) = others
    x, y, width, height = box
    crop = block[y : y + height, x : x + width]
    raw_1, raw_2 = crop[:, :, first], crop[:, :, second]
    rest = np.maximum(raw_1 - np.float32(level_1), raw_2 - np.float32(level_2))
    usable = weights * (np.maximum(raw_1, raw_2) < cfg.clipped_level)
    total = float(np.vdot(usable, s_blob))
    if total <= 0.0:
        return 0.0
    return 1.0 - float(np.vdot(usable, rest)) / total


_INT_DEPTHS = {np.dtype(np.uint8): 255, np.dtype(np.uint16): 65535}
_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


def _as_frame(image: object, bayer: str | None, white_level: float | None) -> np.ndarray:
    """A validated (H, W) or (H, W, 3) frame: uint8, or float32 scaled to 0..255.

    Raises ValueError naming the problem: not an array, a dtype other than uint8, uint16,
    float32 or float64, a 16-bit or float frame without ``white_level`` (its full scale
    cannot be guessed: 12-bit data in 16 bits, float in 0..1 or 0..255), values above
    ``white_level`` (a wrong full scale), NaN or infinite values, a shape other than
    (H, W), (H, W, 1) or (H, W, 3) (raw Bayer: (H, W) only), an empty or too small frame.
    """
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy.ndarray, got {type(image).__name__}")
    dtype = image.dtype
    if dtype not in _INT_DEPTHS and dtype not in _FLOATS:
        raise ValueError(f"image must have dtype uint8, uint16, float32 or float64, got {dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(
            f"image must be (H, W), (H, W, 1) or (H, W, 3), got shape {image.shape}"
        )
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"image must not be empty, got shape {image.shape}")
    if bayer is not None and image.ndim != 2:
        raise ValueError(f"image must be a 2-D raw frame with bayer={bayer!r}, got shape "
                         f"{image.shape}")
    if dtype == np.uint8:
        if white_level not in (None, 255.0):
            raise ValueError(f"image is uint8 but white_level is {white_level} (must be 255)")
    elif white_level is None:
        hint = "4095 for 12-bit data" if dtype == np.uint16 else "1.0 for a 0..1 frame"
        raise ValueError(
            f"image has dtype {dtype}: pass SpotDetector(white_level=...), its full scale "
            f"(e.g. {hint})"
        )
    if dtype in _FLOATS:
        lowest, highest = cv2.minMaxLoc(image.reshape(image.shape[0], -1))[:2]
        if not (math.isfinite(lowest) and math.isfinite(highest)):
            raise ValueError("image contains NaN or infinite values")
        if np.isnan(image).any():  # minMaxLoc skips NaN
            raise ValueError("image contains NaN or infinite values")
    elif dtype != np.uint8:
        highest = float(image.max())
    if dtype != np.uint8 and highest > 1.0001 * white_level:
        raise ValueError(
            f"image has values up to {highest:g}, above white_level={white_level:g}: "
            "wrong full scale?"
        )
    if bayer is not None:
        if min(image.shape) < 2:
            raise ValueError(f"image is too small for a Bayer mosaic: shape {image.shape}")
        raw = image
        if dtype in _FLOATS:  # OpenCV demosaics 8- and 16-bit data only
            raw = np.rint(np.clip(image, 0.0, None) * (65535.0 / white_level)).astype(np.uint16)
            white_level = 65535.0
        image = cv2.cvtColor(np.ascontiguousarray(raw), _BAYER[bayer])
        dtype = image.dtype
    if dtype != np.uint8:
        scaled = np.asarray(image, np.float32) * np.float32(255.0 / white_level)
        return np.clip(scaled, 0.0, 255.0, out=scaled)
    if not _row_major(image):
        # OpenCV needs row-major pixels; views such as flips or transposes are copied.
        image = np.ascontiguousarray(image)
    return image


def _row_major(image: np.ndarray) -> bool:
    """Whether pixels are stored row by row with packed channels (any row stride >= 0)."""
    item = image.itemsize * (image.shape[2] if image.ndim == 3 else 1)
    if image.ndim == 3 and image.strides[2] != image.itemsize:
        return False
    return image.strides[1] == item and image.strides[0] >= item * image.shape[1]


def _not_int(value: object) -> bool:
    return isinstance(value, bool) or not isinstance(value, int | np.integer)


def _check_real(
    name: str, value: object, *, low: float = -math.inf, high: float = math.inf
) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    if not math.isfinite(value) or not low <= value <= high:
        raise ValueError(f"{name} must be finite and in [{low}, {high}], got {value!r}")


def _check_int(name: str, value: object, *, low: int) -> None:
    if _not_int(value) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def _clip_int(value: float, low: int, high: int) -> int:
    return int(min(max(value, low), high))


def _odd(n: int) -> int:
    return n if n % 2 else n + 1


def _covers(blob: tuple[int, int, np.ndarray], u: int, v: int, margin_px: int = 2) -> bool:
    """Whether a measured blob ``(x0, y0, mask)`` has a pixel within ``margin_px`` of (u, v)."""
    x0, y0, mask = blob
    rows, cols = mask.shape
    x, y = u - x0, v - y0
    if not (-margin_px <= x < cols + margin_px and -margin_px <= y < rows + margin_px):
        return False
    x_lo, y_lo = max(x - margin_px, 0), max(y - margin_px, 0)
    return bool(mask[y_lo : y + margin_px + 1, x_lo : x + margin_px + 1].any())


def _compact(cfg: DetectorConfig, mask: np.ndarray, area: int | None = None) -> bool:
    """Whether a blob mask (over its bounding box) could be a spot, possibly cut by a window.

    A spot's blob is an ellipse (fills ~80 % of its box, axis ratio <= 2 or so, more when the
    window cuts it); a streak is long and thin, or diagonal and sparse in its box.
    """
    rows, cols = mask.shape
    if max(rows, cols) > 2 * min(rows, cols) + 2:
        return False
    count = np.count_nonzero(mask) if area is None else area
    return count >= cfg.compact_fill * rows * cols


def _thick_part(cfg: DetectorConfig,
    mask: np.ndarray, *, centroid: bool = True
) -> tuple[np.ndarray, tuple[float, float], int]:
    """The thickest part of a binary region: its mask, its centre and its extent (px).

    Pixels at least `cfg.thick_frac` as deep inside the region as the deepest one: the disc of
    a spot, without a thin highlight attached to it.  The centre is that part's centroid, or
    (``centroid=False``, cheaper) the deepest pixel.
    """
    padded = cv2.copyMakeBorder(mask, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    depth = cv2.distanceTransform(padded, cv2.DIST_L2, 3)[1:-1, 1:-1]
    _, deepest, _, (dx, dy) = cv2.minMaxLoc(depth)
    thick = (depth >= cfg.thick_frac * deepest).astype(np.uint8)
    centre = (float(dx), float(dy))
    if centroid:
        m = cv2.moments(thick, True)
        centre = (m["m10"] / m["m00"], m["m01"] / m["m00"])
    return thick, centre, max(1, round(2.0 * deepest))


def _decimate(cfg: DetectorConfig, signal: np.ndarray) -> tuple[np.ndarray, float]:
    """2x-decimated contiguous copy of the signal, and the full-res coordinate of pixel 0.

    A contiguous 2D image is box-averaged (cheap in OpenCV, halves the noise); a colour
    channel view is subsampled, which gathers the channel for a quarter of the cost of
    extracting it from the whole frame.
    """
    height, width = signal.shape
    size = (width // cfg.decimation, height // cfg.decimation)
    if signal.flags.c_contiguous and min(size) > 0:
        return cv2.resize(signal, size, interpolation=cv2.INTER_AREA), 0.5
    return np.ascontiguousarray(signal[::cfg.decimation, ::cfg.decimation]), 0.0


def _region_elongation(moments: dict[str, float]) -> float:
    """Axis ratio of a binary region from its moments (1 when too small to tell)."""
    area = moments["m00"]
    if area < 6:
        return 1.0
    mu20, mu02, mu11 = moments["mu20"], moments["mu02"], moments["mu11"]
    # + area / 12: a pixel's own extent, so that thin lines get a finite ratio.
    half_trace = 0.5 * (mu20 + mu02) + area / 12.0
    disc = math.sqrt(0.25 * (mu20 - mu02) ** 2 + mu11 * mu11)
    return math.sqrt((half_trace + disc) / max(half_trace - disc, 1e-9))


def _ring_median(image: np.ndarray, cx: int, cy: int, gap: int) -> float:
    """Median of 8 points (corners, mid-sides) of the square ring ``gap`` away from (cx, cy)."""
    height, width = image.shape
    xa, xb = max(cx - gap, 0), min(cx + gap, width - 1)
    ya, yb = max(cy - gap, 0), min(cy + gap, height - 1)
    item = image.item
    values = sorted(
        (
            item(ya, xa),
            item(ya, cx),
            item(ya, xb),
            item(cy, xa),
            item(cy, xb),
            item(yb, xa),
            item(yb, cx),
            item(yb, xb),
        )
    )
    return 0.5 * (values[3] + values[4])


@lru_cache(maxsize=512)
def _geometry(rows: int, cols: int, r: int) -> _Geometry:
    index = np.arange(rows * cols).reshape(rows, cols)
    strips_tb = np.stack((index[:r, r:-r].ravel(), index[-r:, r:-r].ravel()))
    strips_lr = np.stack((index[r:-r, :r].ravel(), index[r:-r, -r:].ravel()))
    strips = np.concatenate((strips_tb, strips_lr)) if rows == cols else None
    ring_mask = np.ones((rows, cols), np.uint8)
    ring_mask[r:-r, r:-r] = 0
    ring = np.flatnonzero(ring_mask)
    dx = np.arange(cols, dtype=np.float32) - 0.5 * (cols - 1)
    dy = np.arange(rows, dtype=np.float32) - 0.5 * (rows - 1)
    ring_x, ring_y = dx[ring % cols], dy[ring // cols]
    design = np.stack((np.ones_like(ring_x), ring_x, ring_y))
    for table in (dx, dy, strips_tb, strips_lr, ring, design, ring_mask):
        table.flags.writeable = False
    return _Geometry(
        dx=dx,
        dy=dy,
        strips=strips,
        strips_tb=strips_tb,
        strips_lr=strips_lr,
        ring=ring,
        ring_design=design,
        ring_mask=ring_mask,
        half_x=0.5 * (cols - r),
        half_y=0.5 * (rows - r),
    )


def _median_rows(a: np.ndarray) -> list[float]:
    mid = a.shape[1] // 2
    return np.partition(a, mid, axis=1)[:, mid].tolist()


def _subtract_background(
    cfg: DetectorConfig, s: np.ndarray, geometry: _Geometry, *, check_black: bool = True
) -> tuple[float, float] | None:
    """Subtract the border plane from ``s`` in place; return (noise sigma, level at centre).

    None (and ``s`` unchanged) when too much of the border is black: the window overlaps the
    region outside the aperture, where no plane describes the background.

    The plane goes through the medians of the four border strips (at their centres), so a
    vessel or a highlight crossing part of the border does not tilt it.  When a strip is
    mostly covered (a streak along it, a black region) the four medians disagree; then the
    planes through each three of them are tried, and the best is kept if clearly better.
    The noise is the robust spread of the border residual.  ``check_black=False`` skips the
    black-region test (for a residual after a learned background, whose levels are ~0).
    """
    flat = s.ravel()
    if geometry.strips is not None:
        top, bottom, left, right = _median_rows(flat[geometry.strips])
    else:
        top, bottom = _median_rows(flat[geometry.strips_tb])
        left, right = _median_rows(flat[geometry.strips_lr])
    ring = flat[geometry.ring]
    if check_black and float(ring.min()) <= cfg.black_level:
        # A corner grazing the aperture edge is harmless (medians); more is not.
        if np.count_nonzero(ring <= cfg.black_level) > cfg.max_black_frac * ring.size:
            return None
    if check_black and float(ring.min()) < cfg.instrument_frac * max(top, bottom, left, right):
        # An instrument over part of the border (lit, but far darker than tissue).
        lit = ring >= cfg.instrument_frac * max(top, bottom, left, right)
        if ring.size - np.count_nonzero(lit) > cfg.max_black_frac * ring.size:
            return _subtract_lit_plane(cfg, s, geometry, lit)
    inconsistency = 0.5 * abs(top + bottom - left - right)
    if inconsistency > cfg.inconsistent_min:
        level, slope_x, slope_y, spread = _robust_plane(cfg,
            ring, geometry, (top, bottom, left, right), inconsistency
        )
    else:
        level = 0.25 * (top + bottom + left + right)
        slope_x = (right - left) / (2.0 * geometry.half_x)
        slope_y = (bottom - top) / (2.0 * geometry.half_y)
        residual = np.abs(ring - np.dot((level, slope_x, slope_y), geometry.ring_design))
        mid = residual.size // 2
        spread = float(np.partition(residual, mid)[mid])
    s -= np.add.outer(slope_y * geometry.dy + level, slope_x * geometry.dx)
    return _MAD_TO_SIGMA * spread, level


def _subtract_lit_plane(
    cfg: DetectorConfig, s: np.ndarray, geometry: _Geometry, lit: np.ndarray
) -> tuple[float, float] | None:
    """`_subtract_background` for a window whose border is partly covered by an instrument:
    the plane through the lit border only, or None if less than ``cfg.min_lit_frac`` of the
    border is lit.

    A least-squares plane, refitted once without the pixels beyond 3 robust sigmas (a vessel
    or a highlight on the border).  The dark part inside the window ends far below the
    plane, out of the spot's blob; a spot cut by it is lopsided, and measured by its
    point-symmetric part.
    """
    if np.count_nonzero(lit) < cfg.min_lit_frac * lit.size:
        return None
    ring = s.ravel()[geometry.ring][lit]
    design = geometry.ring_design[:, lit].T
    keep = np.ones(ring.size, bool)
    for _ in range(2):
        a, b = design[keep], ring[keep]
        try:
            coef = np.linalg.solve(a.T @ a, a.T @ b)  # least squares (normal equations, 3x3)
        except np.linalg.LinAlgError:
            return None  # the lit border is degenerate (one strip, a line)
        residual = np.abs(ring - design @ coef)
        kept = residual[keep]
        spread = float(np.partition(kept, kept.size // 2)[kept.size // 2])
        keep = residual <= 3.0 * _MAD_TO_SIGMA * max(spread, 0.5)
    level, slope_x, slope_y = (float(c) for c in coef)
    s -= np.add.outer(slope_y * geometry.dy + level, slope_x * geometry.dx)
    return _MAD_TO_SIGMA * spread, level


def _robust_plane(cfg: DetectorConfig,
    ring: np.ndarray,
    geometry: _Geometry,
    medians: tuple[float, float, float, float],
    inconsistency: float,
) -> tuple[float, float, float, float]:
    """Best of the four-strip and three-strip planes: (level, slope_x, slope_y, spread).

    A three-strip plane is taken only if the strips disagree beyond the noise and it fits
    the border clearly better.
    """
    planes = _candidate_planes(*medians, geometry.half_x, geometry.half_y)
    residual = np.abs(ring[None, :] - planes @ geometry.ring_design)
    mid = residual.shape[1] // 2
    spread = np.partition(residual, mid, axis=1)[:, mid]
    pick = 0
    if inconsistency > cfg.inconsistent_sigmas * _MAD_TO_SIGMA * spread[0]:
        best = int(np.argmin(spread[1:])) + 1
        if spread[best] < cfg.three_side_gain * spread[0]:
            pick = best
    level, slope_x, slope_y = planes[pick].tolist()
    return level, slope_x, slope_y, float(spread[pick])


def _candidate_planes(
    top: float, bottom: float, left: float, right: float, half_x: float, half_y: float
) -> np.ndarray:
    """Planes (level at centre, slope_x, slope_y) through all four strip medians, then each 3.

    Strip medians sit at the strip centres: top/bottom at (0, -/+half_y), left/right at
    (-/+half_x, 0) from the window centre.
    """
    slope_x, slope_y = (right - left) / (2 * half_x), (bottom - top) / (2 * half_y)
    mid_x, mid_y = 0.5 * (left + right), 0.5 * (top + bottom)
    return np.array(
        [
            [0.5 * (mid_x + mid_y), slope_x, slope_y],
            [mid_x, slope_x, (bottom - mid_x) / half_y],  # without top
            [mid_x, slope_x, (mid_x - top) / half_y],  # without bottom
            [mid_y, (right - mid_y) / half_x, slope_y],  # without left
            [mid_y, (mid_y - left) / half_x, slope_y],  # without right
        ],
        dtype=np.float32,
    )


def _low_blob(
    s: np.ndarray, peak_xy: tuple[int, int], peak: float, lo: float
) -> tuple[np.ndarray, int, tuple[int, int, int, int]]:
    """The 4-connected region above ``lo`` around the peak: mask, pixel count, box."""
    rows, cols = s.shape
    mask = np.zeros((rows + 2, cols + 2), np.uint8)
    area, _, _, box = cv2.floodFill(s, mask, peak_xy, 0, peak - lo, 1e9, _MASK_FLAGS)
    return mask[1:-1, 1:-1], area, box


def _filled(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """The mask with its enclosed holes filled (uint8 0/1), and the number of hole pixels."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    filled = np.zeros_like(mask)
    cv2.drawContours(filled, contours, -1, 1, cv2.FILLED)
    return filled, cv2.countNonZero(filled) - cv2.countNonZero(mask)


def _ring_hole(cfg: DetectorConfig, blob: np.ndarray, x: int, y: int) -> np.ndarray | None:
    """The hole of a ring-shaped blob (a defocused beam's annulus) if it encloses (x, y).

    A ring is measured as the disk it bounds: point-symmetric like the ring, so its
    centroid is the beam's centre.  Only a hole holding the expected centre counts, and only
    one of at least ``cfg.ring_hole_frac`` of the disk (a dark speckle grain is not a hole).
    """
    filled, holes = _filled(blob)
    if holes == 0 or not filled.item(y, x) or blob.item(y, x):
        return None
    if not _ring_sized(cfg, holes, cv2.countNonZero(blob)):
        return None
    filled -= blob
    return filled


def _ring_sized(cfg: DetectorConfig, holes: int, area: int) -> bool:
    """Whether ``holes`` hole pixels in a region of ``area`` pixels make it a ring (at least
    ``cfg.ring_hole_frac`` of the disk it bounds; a dark speckle grain is no hole)."""
    return holes >= cfg.ring_hole_frac * (holes + area)


def _touches(cfg: DetectorConfig, box: tuple[int, int, int, int], shape: tuple[int, int]) -> bool:
    """Whether a box reaches the border strips of a window of this shape."""
    x, y, width, height = box
    rows, cols = shape
    r = cfg.ring_px
    return x < r or y < r or x + width > cols - r or y + height > rows - r


def _clipped(
    s: np.ndarray, blob: np.ndarray, box: tuple[int, int, int, int], lo: float, hi: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, float]]:
    """Clipped weights over the blob's box: (weights, signal, mask, moments) of the box."""
    x, y, width, height = box
    inside = blob[y : y + height, x : x + width]
    s_blob = s[y : y + height, x : x + width]
    weights = np.clip(s_blob, lo, hi)
    weights -= lo
    weights *= inside
    return weights, s_blob, inside, cv2.moments(weights)


def _symmetrized(cfg: DetectorConfig,
    s: np.ndarray, blob: np.ndarray, peak_xy: tuple[int, int], peak: float,
    plateau: np.ndarray | None = None,
) -> tuple[np.ndarray, int, tuple[int, int, int, int]]:
    """The blob made point-symmetric about the centre of the half-peak region, or of the
    saturated ``plateau`` (uint8 mask of the clipped pixels) holding the peak if given.

    A highlight or a ridge touching the spot on one side, or a vessel cutting into a flank,
    would bias the centroid; its mirror image is background, so it drops out.  The centre is
    rounded to the nearest half pixel, which moves the mask edge, where the weights are
    small: it is only used when the blob is clearly lopsided.  A clipped spot's half-peak
    region (half the clipped level, not of the true peak) is far wider than the beam's own
    core: an instrument edge that leaves the plateau whole may cut it.
    """
    rows, cols = s.shape
    half_mask = np.zeros((rows + 2, cols + 2), np.uint8)
    if plateau is not None and plateau.item(peak_xy[1], peak_xy[0]):
        half_area, _, _, (hx, hy, hw, hh) = cv2.floodFill(
            plateau, half_mask, peak_xy, 0, 0, 0, _MASK_FLAGS)
    else:
        half_area, _, _, (hx, hy, hw, hh) = cv2.floodFill(
            s, half_mask, peak_xy, 0, 0.5 * peak, 1e9, _MASK_FLAGS
        )
    core = half_mask[1 + hy : 1 + hy + hh, 1 + hx : 1 + hx + hw]
    if _compact(cfg, core, half_area):
        m = cv2.moments(core, True)
        tx, ty = m["m10"] / m["m00"], m["m01"] / m["m00"]
    else:  # a highlight attached to the spot: centre on the spot's disc
        _, (tx, ty), _ = _thick_part(cfg, core)
    symmetric = _mirrored(blob, hx + tx, hy + ty)
    return symmetric, cv2.countNonZero(symmetric), cv2.boundingRect(symmetric)


def _split_plateau(cfg: DetectorConfig, raw: np.ndarray, peak_xy: tuple[int, int],
                   centre_xy: tuple[int, int]) -> tuple[np.ndarray | None, np.ndarray] | None:
    """Split a saturated plateau with a protrusion (a saturated highlight merged with a
    saturated spot): ``(disc, highlight)`` masks (uint8, window-sized), ``disc`` None when
    nothing round is left; None for a plateau without one (the common case).

    A clipped spot's plateau is an ellipse (its farthest pixel from its centroid is ~1-1.4
    equivalent radii away, more when ragged with speckle; a ring's plateau counts with its
    hole, and one that does not hold the window centre ``centre_xy`` is not judged: a broken
    ring's); a streak joined to it reaches much further, and moves a plain centroid by up to
    several pixels.  An opening with a disc a little smaller than the plateau's thickest
    part removes the streak (thinner) and leaves the spot's disc (the opening of a disc by a
    smaller one is the disc itself).
    """
    px, py = peak_xy
    if raw.item(py, px) < cfg.clipped_level:
        return None
    rows, cols = raw.shape
    mask = np.zeros((rows + 2, cols + 2), np.uint8)
    plateau = (raw >= cfg.clipped_level).view(np.uint8)
    area, _, _, (_, _, width, height) = cv2.floodFill(plateau, mask, peak_xy, 0, 0, 0,
                                                     _MASK_FLAGS)
    if area < cfg.plateau_min_px or area >= cfg.plateau_fill * width * height:
        return None  # small, or filling its box like an ellipse (pi / 4): the common case
    region, holes = _filled(mask[1:-1, 1:-1])  # a ring's plateau: the disk it bounds
    if not region.item(centre_xy[1], centre_xy[0]):
        return None  # the plateau of a (broken) ring, around the centre, not on it
    area += holes
    ys, xs = np.nonzero(region)
    farthest = float(np.sqrt(((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2).max()))
    if math.sqrt(area / math.pi) >= cfg.plateau_roundness * farthest:
        return None
    padded = cv2.copyMakeBorder(region, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    depth = cv2.distanceTransform(padded, cv2.DIST_L2, 3)[1:-1, 1:-1]
    _, deepest, _, deepest_xy = cv2.minMaxLoc(depth)
    radius = int(cfg.plateau_open_frac * deepest)
    if radius < 1:
        return None, region
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    opened = cv2.morphologyEx(region, cv2.MORPH_OPEN, kernel)
    if not opened.item(deepest_xy[1], deepest_xy[0]):
        return None, region  # (the 3x3 distance is approximate) nothing round to keep
    disc = np.zeros((rows + 2, cols + 2), np.uint8)  # the part holding the deepest pixel
    cv2.floodFill(opened, disc, deepest_xy, 0, 0, 0, _MASK_FLAGS)
    disc = disc[1:-1, 1:-1]
    highlight = region - disc
    count = cv2.countNonZero(disc)
    _, _, w, h = cv2.boundingRect(disc)
    if count < cfg.plateau_min_px or count < cfg.plateau_fill * w * h:
        return None, highlight  # what is left is not an ellipse either
    return disc, highlight


def _blob_without(cfg: DetectorConfig, blob: np.ndarray, mask: np.ndarray,
                  keep: np.ndarray | None = None) -> np.ndarray:
    """The blob without ``mask`` and ``cfg.highlight_margin_px`` around it (a merged
    highlight's unclipped flanks, an instrument's blurred edge), ``keep`` kept whole (the
    spot's disc, when the mask is a highlight split off it by :func:`_split_plateau`)."""
    size = 2 * cfg.highlight_margin_px + 1
    near = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    if keep is not None:
        near = (near > keep).view(np.uint8)
    out = blob.copy()
    out[near.view(bool)] = 0
    return out


def _symmetric_about(
    cfg: DetectorConfig, s: np.ndarray, kept: np.ndarray, disc: np.ndarray,
    lo: float, hi: float, noise: float,
) -> tuple[tuple | None, np.ndarray, int, tuple[int, int, int, int]]:
    """Weights of what is left of a spot merged with a highlight (:func:`_blob_without`),
    made point-symmetric: ``(weighted or None, blob, area, box)``, ``weighted`` as from
    :func:`_clipped`.

    A pixel is kept where its mirror image about the spot's disc's centre is kept too and
    weighs about the same (the unclipped part of a highlight over the spot's flank weighs
    more than its mirror image), then about that centroid, until it moves by less than
    0.01 px or ``cfg.symmetric_passes`` times.  None when nothing is left or the symmetric
    part touches the window border.  The half-pixel grid of the mirror and the flat top
    of a clipped spot leave its centroid up to a few tenths of a pixel off: the centre
    itself comes from :func:`_flank_fit` where it can.
    """
    m = cv2.moments(disc, True)
    cx, cy = m["m10"] / m["m00"], m["m01"] / m["m00"]
    limit = max(cfg.pair_noise_sigmas * noise, cfg.pair_frac * (hi - lo))
    clipped = np.clip(s, lo, hi)
    weighted, sym, area, box = None, kept, 0, (0, 0, 0, 0)
    for _ in range(max(1, cfg.symmetric_passes)):
        sym = _mirrored(kept, cx, cy, clipped, limit)
        area = cv2.countNonZero(sym)
        if area == 0:
            return None, sym, 0, (0, 0, 0, 0)
        box = cv2.boundingRect(sym)
        if _touches(cfg, box, s.shape):
            return None, sym, area, box
        weighted = _clipped(s, sym, box, lo, hi)
        mass = weighted[3]["m00"]
        if mass <= 0.0:
            return None, sym, area, box
        nx = box[0] + weighted[3]["m10"] / mass
        ny = box[1] + weighted[3]["m01"] / mass
        if abs(nx - cx) < 0.01 and abs(ny - cy) < 0.01:
            break
        cx, cy = nx, ny
    return weighted, sym, area, box


def _flank_fit(
    cfg: DetectorConfig, s: np.ndarray, raw: np.ndarray, kept: np.ndarray, lo: float,
    near_xy: tuple[float, float],
) -> tuple[tuple[float, float], tuple[float, float, float], float] | None:
    """A Gaussian fitted to the unclipped part of a spot (the pixels of ``kept`` above ``lo``
    and below the clipping level: the flank of a saturated spot): ``(centre, cov,
    amplitude)`` (window px, px^2 as ``(c_uu, c_uv, c_vv)``, grey levels), or None.

    ``ln s`` is a quadratic in (x, y) for an elliptical Gaussian (Caruana's method): a linear
    least-squares fit, weighted by ``s`` (the log's noise is ``noise / s``), whose maximum
    is the centre and whose Hessian is ``-cov^-1``.  It needs no symmetric data, so the part
    a highlight or an instrument covered simply is not there.  None when the fit is not a peak
    or its centre is more than ``cfg.flank_max_shift_px`` from ``near_xy`` (the symmetric
    part's centroid).
    """
    flank = (kept.view(bool) & (s > lo) & (raw < cfg.clipped_level))
    ys, xs = np.nonzero(flank)
    if xs.size < 12:
        return None
    values = s[ys, xs].astype(np.float64)
    x = xs - near_xy[0]
    y = ys - near_xy[1]
    design = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1) * values[:, None]
    try:
        coef = np.linalg.lstsq(design, np.log(values) * values, rcond=None)[0]
    except np.linalg.LinAlgError:
        return None
    a, b, c, d, e, f = (float(k) for k in coef)
    det = 4.0 * d * f - e * e
    if not (d < 0.0 and f < 0.0 and det > 0.0):
        return None  # not a peak
    # Gradient zero: [2d e; e 2f] (dx, dy) = -(b, c); cov = -hessian^-1.
    dx = (-b * 2.0 * f + c * e) / det
    dy = (-c * 2.0 * d + b * e) / det
    if math.hypot(dx, dy) > cfg.flank_max_shift_px:
        return None
    cov = (-2.0 * f / det, e / det, -2.0 * d / det)
    log_peak = a + b * dx + c * dy + d * dx * dx + e * dx * dy + f * dy * dy
    return (near_xy[0] + dx, near_xy[1] + dy), cov, math.exp(min(log_peak, 50.0))


def _mirrored(blob: np.ndarray, cx: float, cy: float, weights: np.ndarray | None = None,
              limit: float = 0.0) -> np.ndarray:
    """The pixels of ``blob`` whose mirror image about (cx, cy), rounded to the nearest half
    pixel, is in it as well (and, given ``weights``, differs from it by at most ``limit``)."""
    twice_x, twice_y = round(2.0 * cx), round(2.0 * cy)
    bx, by, bw, bh = cv2.boundingRect(blob)
    r0, r1 = max(by, twice_y - (by + bh - 1)), min(by + bh - 1, twice_y - by)
    c0, c1 = max(bx, twice_x - (bx + bw - 1)), min(bx + bw - 1, twice_x - bx)
    symmetric = np.zeros_like(blob)
    if r0 <= r1 and c0 <= c1:
        part = blob[r0 : r1 + 1, c0 : c1 + 1]
        pairs = part & part[::-1, ::-1]
        if weights is not None:
            w = weights[r0 : r1 + 1, c0 : c1 + 1]
            pairs &= (np.abs(w - w[::-1, ::-1]) <= limit).view(np.uint8)
        symmetric[r0 : r1 + 1, c0 : c1 + 1] = pairs
    return symmetric


def _inner_peak(cfg: DetectorConfig, s: np.ndarray) -> tuple[float, int, int]:
    """Maximum of the signal inside the window's border strips: value and location."""
    r = cfg.ring_px
    _, peak, _, (px, py) = cv2.minMaxLoc(s[r:-r, r:-r])
    return float(peak), px + r, py + r


def _core_peak(cfg: DetectorConfig, s: np.ndarray, cx: int, cy: int) -> tuple[float, int, int]:
    """Maximum of the signal within `cfg.core_half_px` of (cx, cy): value and location."""
    rows, cols = s.shape
    x0, y0 = max(cx - cfg.core_half_px, 0), max(cy - cfg.core_half_px, 0)
    core = s[y0 : min(cy + cfg.core_half_px + 1, rows), x0 : min(cx + cfg.core_half_px + 1, cols)]
    if core.size == 0:
        return 0.0, cx, cy
    _, peak, _, (px, py) = cv2.minMaxLoc(core)
    return float(peak), x0 + px, y0 + py


def _lo_frac(cfg: DetectorConfig, sigma_px: float) -> float:
    """Lower weight level (fraction of the peak) for a spot of this equivalent sigma."""
    small, large = cfg.small_sigma_px
    t = min(max((sigma_px - small) / (large - small), 0.0), 1.0)
    return cfg.lo_frac_small + t * (cfg.lo_frac - cfg.lo_frac_small)


def _spread_ratio(moments: dict[str, float], lo: float, hi: float) -> float:
    """How much more spread the weights are than the most compact shape of the same mass.

    ``2 pi (hi - lo) sqrt(det cov) / mass`` is >= 1/2 for any weights bounded by ``hi - lo``,
    with equality for a uniform ellipse.  A Gaussian spot, saturated or not, stays close
    (0.5-0.6); an irregular blob (two highlights touching, a ridge) is more spread.
    """
    mass = moments["m00"]
    det = moments["mu20"] * moments["mu02"] - moments["mu11"] ** 2
    return 2.0 * math.pi * (hi - lo) * math.sqrt(max(det, 0.0)) / (mass * mass)


def _skewness(moments: dict[str, float]) -> float:
    """Rotation-invariant norm of the weights' third central moments, over variance^1.5.

    Zero for any point-symmetric blob (a spot, elliptical and saturated or not); a blob that
    is the union of a spot and part of something else is lopsided.
    """
    mass = moments["m00"]
    if mass <= 0.0:
        return math.inf
    variance = 0.5 * (moments["mu20"] + moments["mu02"]) / mass
    if variance <= 0.0:
        return math.inf
    mu30, mu21, mu12, mu03 = (moments[k] for k in ("mu30", "mu21", "mu12", "mu03"))
    third = math.sqrt(mu30 * mu30 + 3.0 * mu21 * mu21 + 3.0 * mu12 * mu12 + mu03 * mu03) / mass
    return third / variance**1.5


def _gaussian_spread_ratio(lo_frac: float, hi_frac: float) -> float:
    """`_spread_ratio` of an unsaturated Gaussian spot with this band (fractions of its peak).

    Closed form of ``(hi - lo) * I2 / M^2`` with, per unit ``2 pi sigma^2``, the weight
    ``M = int w dA`` and second moment ``I2 = int w r^2 / 2 dA`` of the clipped Gaussian.
    """
    lo, hi = lo_frac, hi_frac
    ln_lo, ln_hi = math.log(lo), math.log(hi)
    mass = (hi - lo) - lo * (ln_hi - ln_lo) - (hi - lo) * ln_hi
    second = (hi - hi * ln_hi - lo + lo * ln_lo) + 0.5 * lo * (ln_hi**2 - ln_lo**2)
    second += 0.5 * (hi - lo) * ln_hi**2
    return (hi - lo) * second / (mass * mass)


def _band_sigma2(weights: np.ndarray, mass: float, lo: float, hi: float) -> float:
    """Equivalent Gaussian sigma^2 from the clipped weights ``clip(S, lo, hi) - lo``.

    A Gaussian of sigma^2 = sqrt(det C) has ``area(t) = 2 pi sigma^2 ln(A / t)`` above level
    t, so the weight of a band ``[a, b]`` is ``2 pi sigma^2 ((b-a) ln A - F(b) + F(a))`` with
    ``F(t) = t ln t - t``.  The difference between the lower and upper half of ``[lo, hi]``
    cancels the unknown amplitude A (saturated spots), leaving sigma^2.
    """
    half_band = 0.5 * (hi - lo)
    # sum(max(w - half_band, 0)) = sum(max(w, half_band)) - half_band * n
    upper = float(np.maximum(weights, half_band).sum()) - half_band * weights.size
    mid = lo + half_band
    band = 2.0 * math.pi * (_f(hi) - 2.0 * _f(mid) + _f(lo))
    return (mass - 2.0 * upper) / band


def _band_amplitude(mass: float, sigma2: float, lo: float, hi: float) -> float:
    """Gaussian amplitude from the weight of the band ``[lo, hi]`` (see `_band_sigma2`)."""
    ln_amplitude = (mass / (2.0 * math.pi * sigma2) + _f(hi) - _f(lo)) / (hi - lo)
    return math.exp(min(ln_amplitude, 30.0))


def _f(t: float) -> float:
    return t * math.log(t) - t


def _shape(
    cov_w: tuple[float, float, float], sigma2: float
) -> tuple[tuple[float, float, float], float] | None:
    """Equivalent Gaussian covariance (weights' moments rescaled to sigma^2) and elongation.

    The clipped weights are a function of the Mahalanobis distance, so their second moments
    are proportional to the spot covariance: same orientation and axis ratio.
    """
    cxx, cxy, cyy = cov_w
    det = cxx * cyy - cxy * cxy
    if sigma2 <= 0.0 or det <= 0.0:
        return None
    half_trace = 0.5 * (cxx + cyy)
    disc = math.sqrt(max(half_trace * half_trace - det, 0.0))
    minor = half_trace - disc
    if minor <= 0.0:
        return None
    scale = sigma2 / math.sqrt(det)
    return (cxx * scale, cxy * scale, cyy * scale), math.sqrt((half_trace + disc) / minor)
