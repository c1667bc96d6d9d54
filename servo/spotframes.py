"""Independent test frames for the laser-spot detector: tissue, sensor and spot models.

Nothing here comes from :mod:`servo.sim.render` or ``tests/_spots.py``: the point is to measure
the detector on frames it was not tuned on.  Everything is deterministic from a seed.

Pixel convention (OpenCV's): (0, 0) is the *centre* of the top-left pixel, ``u`` the column and
``v`` the row; pixel ``(i, j)`` covers ``[i - 0.5, i + 0.5] x [j - 0.5, j + 0.5]``.

Background model
    Radiance in units of the sensor's full scale, per channel (B, G, R).  Tissue albedo is a
    fractal (fBm) field: five octaves of value noise (random grids resized with bicubic
    interpolation, octave ``k`` at 96 / 2^k px, amplitude halving) modulating a pink tissue
    colour, with a faint fine grain.  Vessels are random quadratic Bezier curves 1-4 px wide
    with a Gaussian cross-section that multiply the radiance by ``1 - depth * profile``
    (dark red: green and blue absorb more than red).  Illumination is a linear gradient
    (up to +-35 % across the frame) times a cos^4-like vignetting falloff about a random
    centre.  Specular highlights (streaks: thin ellipses; blobs: unions of 2-3 small
    ellipses) are white (equal in all channels) and sharp; grey frames get streaks only,
    since a round white blob is a spot to a monochrome camera (only its colour tells them
    apart).  An instrument is a straight dark
    edge (10-20 % of the tissue radiance) with a 1-px blurred boundary.
Spot model
    The beam's irradiance profile, integrated over each pixel's area by 4x4 super-sampling:
    an elliptical Gaussian (sigma 1-8 px); a defocused disk (uniform, radius 3-10 px,
    Gaussian-blurred edge); a ring (Gaussian annulus); speckle (the profile times a
    fully developed speckle intensity field of 1.5-3 px grain, partially averaged: contrast
    0.2-0.4); motion blur (the profile averaged over 25 positions along a 2-10 px segment,
    the ground truth being the segment's midpoint, i.e. the centre of the exposure).  The
    peak is set as a fraction of the sensor's full scale (30 % - 400 %; above 100 % the
    sensor clips to a flat top).  The spot is reflected by the tissue, so vessels and the
    instrument attenuate it like the background.  Its colour depends on the beam: green
    532 nm ``(0.12, 1, 0.10)``, red 650 nm ``(0.03, 0.08, 1)``, blue 450 nm
    ``(1, 0.18, 0.04)`` (B, G, R responses).
Sensor model
    Electrons = radiance x full well (6 000 - 20 000 e-) x exposure gain; shot noise (the
    Gaussian limit of Poisson noise, exact in variance: thousands of electrons per pixel)
    plus Gaussian read noise (4 - 12 e-); back to digital numbers, clipped at full scale and
    quantised: uint8 (255), uint16 holding 12-bit data (4095), float32 in 0..1 (not
    quantised), BGR, grey (a monochrome sensor: the sum of the channels weighted like
    luminance) or a raw Bayer mosaic (OpenCV's pattern names: ``"BG"`` is decoded by
    ``cv2.COLOR_BayerBG2BGR``, whose top-left 2x2 block is R G / G B).
Ground truth
    The beam centre (the centre of the exposure for motion blur).  Occlusion by an
    instrument is limited so that the centre stays well defined: the edge covers at most
    25 % of the spot's footprint (the disc where the profile exceeds ~1 % of its peak:
    radius 3 sigma for a Gaussian, radius + 2 edge widths for a disk), which leaves the
    spot's half-maximum core whole; the truth is still the beam centre, not the centre of
    the visible part.  ``Frame.crlb_px`` is the Cramer-Rao bound of the position (px,
    sqrt of the trace of the inverse Fisher information of (u, v) from the noise-free
    frame and the sensor's noise variance; saturated pixels carry no information): no
    unbiased estimator has a smaller RMS error.  ``Frame.hidden``: the clipped, noise-free
    frame shows the beam at a signal-to-noise ratio below 5 even to an ideal matched filter
    (on tissue that a high exposure clips, ``exposure_change``): it is not in the image,
    and the right answer is no spot.

Use :func:`make_frame` for one frame of a condition, :func:`make_sequence` for frames of
one scene with the spot moving along a known path (tracking), :data:`CONDITIONS` for the
list.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["CONDITIONS", "HIDDEN_BELOW_SNR", "Frame", "make_frame", "make_sequence"]

SHAPE = (480, 640)
# A beam seen at a lower signal-to-noise ratio than this is not in the image (Frame.hidden).
HIDDEN_BELOW_SNR = 5.0

_TISSUE_BGR = np.array([0.42, 0.40, 0.70], np.float32)  # pink, relative to full scale
_VESSEL_ABSORB = np.array([0.9, 1.0, 0.35], np.float32)
_BEAMS = {
    "green": (np.array([0.12, 1.0, 0.10], np.float32), 1),
    "red": (np.array([0.03, 0.08, 1.0], np.float32), 2),
    "blue": (np.array([1.0, 0.18, 0.04], np.float32), 0),
}
_LUMA = np.array([0.114, 0.587, 0.299], np.float32)  # B, G, R
_BAYER_LAYOUTS = {"BG": "RGGB", "GB": "GRBG", "RG": "BGGR", "GR": "GBRG"}
_SS = 4  # super-sampling per pixel axis


@dataclass(frozen=True)
class Condition:
    """How the frames of one benchmark condition are drawn (see :data:`CONDITIONS`)."""

    spot: str = "gauss"  # gauss | disk | ring | none
    sigma_px: tuple[float, float] = (1.0, 8.0)
    peak: tuple[float, float] = (0.3, 0.9)  # fraction of full scale (may exceed 1)
    peak_over_background: float | None = None  # low contrast: peak = this x background
    aspect: tuple[float, float] = (1.0, 1.3)
    speckle: bool = False
    blur_px: tuple[float, float] | None = None
    beam: str = "green"
    output: str = "grey"  # grey | bgr | bayer | uint16 | float
    highlights: int = 0  # specular streaks / blobs near the spot
    vessel_across: bool = False
    occlusion: bool = False
    gradient: float = 0.35
    vignetting: tuple[float, float] = (0.2, 0.5)
    exposure: tuple[float, float] = (1.0, 1.0)  # gain drawn per frame
    description: str = ""


CONDITIONS: dict[str, Condition] = {
    "gauss_sigma1-2": Condition(sigma_px=(1.0, 2.0), description="Gaussian, sigma 1-2 px"),
    "gauss_sigma2-4": Condition(sigma_px=(2.0, 4.0), description="Gaussian, sigma 2-4 px"),
    "gauss_sigma4-8": Condition(sigma_px=(4.0, 8.0), description="Gaussian, sigma 4-8 px"),
    "saturated": Condition(
        peak=(1.0, 4.0), description="Gaussian sigma 1-8 px, peak 100-400 % (clipped)"
    ),
    "disk": Condition(spot="disk", peak=(0.4, 2.0), description="defocused disk, r 3-10 px"),
    "ring": Condition(spot="ring", peak=(0.4, 1.5), description="ring, r 4-10 px"),
    "speckle": Condition(
        sigma_px=(2.0, 8.0), peak=(0.4, 2.0), speckle=True, description="speckled spot"
    ),
    "motion_blur": Condition(
        sigma_px=(1.0, 5.0), peak=(0.4, 2.0), blur_px=(2.0, 10.0),
        description="moving 2-10 px during the exposure",
    ),
    "bgr_green": Condition(output="bgr", peak=(0.3, 3.0), description="BGR, green beam"),
    "bgr_red": Condition(
        output="bgr", beam="red", peak=(0.3, 3.0), description="BGR, red beam on pink tissue"
    ),
    "bgr_blue": Condition(
        output="bgr", beam="blue", peak=(0.3, 3.0), description="BGR, blue beam on pink tissue"
    ),
    "bayer": Condition(output="bayer", peak=(0.3, 3.0), description="raw Bayer, green beam"),
    "uint16": Condition(output="uint16", peak=(0.3, 3.0), description="16-bit (12-bit data)"),
    "float": Condition(output="float", peak=(0.3, 3.0), description="float32 in 0..1"),
    "exposure_change": Condition(
        peak=(0.3, 2.0), exposure=(0.4, 2.5), description="exposure / gain 0.4-2.5x per frame"
    ),
    "specular_near": Condition(
        output="bgr", peak=(0.3, 3.0), highlights=4,
        description="BGR, specular streaks and blobs 4-25 px from the spot",
    ),
    "specular_near_grey": Condition(
        peak=(0.3, 3.0), highlights=3, description="grey, specular streaks 4-25 px from the spot"
    ),
    "vessel_across": Condition(
        peak=(0.3, 3.0), vessel_across=True, description="a vessel across the spot"
    ),
    "occlusion": Condition(
        peak=(0.3, 3.0), occlusion=True, description="instrument edge over <= 25 % of it"
    ),
    "gradient_vignetting": Condition(
        peak=(0.3, 3.0), gradient=0.7, vignetting=(0.5, 0.8),
        description="steep illumination gradient, strong vignetting",
    ),
    "low_contrast": Condition(
        sigma_px=(1.5, 6.0), peak_over_background=0.1, description="peak 10 % of background"
    ),
    "no_spot": Condition(spot="none", highlights=4, description="no spot, grey, streaks"),
    "no_spot_bgr": Condition(
        spot="none", output="bgr", highlights=6, description="no spot, BGR, highlights"
    ),
}


@dataclass
class Frame:
    """One generated frame and its ground truth."""

    image: np.ndarray
    truth: tuple[float, float] | None  # beam centre (u, v) px; None: no spot
    condition: str
    white_level: float  # full scale of ``image`` (255, 4095 or 1.0)
    channel: int | None  # channel of the beam in a BGR / demosaiced frame, None for grey
    bayer: str | None  # OpenCV Bayer pattern name of a raw frame
    crlb_px: float = math.nan  # Cramer-Rao bound of the position (px); nan without a spot
    params: dict[str, float | str] = field(default_factory=dict)

    @property
    def hidden(self) -> bool:
        """The beam is in the scene but not in the image: even an ideal matched filter would
        see it at a signal-to-noise ratio below :data:`HIDDEN_BELOW_SNR`
        (``params["visible_snr"]``), e.g. on tissue that a high exposure clips.  No
        detector can see it: not reporting it is right, and a spot reported on it is a
        guess."""
        return self.truth is not None and float(self.params.get("visible_snr", math.inf)) < (
            HIDDEN_BELOW_SNR)


# ---------------------------------------------------------------------- background


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: float) -> np.ndarray:
    h, w = shape
    gh, gw = int(h / cell_px) + 4, int(w / cell_px) + 4
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(grid, (int(gw * cell_px), int(gh * cell_px)), interpolation=cv2.INTER_CUBIC)
    oy, ox = int(rng.integers(0, int(cell_px) + 1)), int(rng.integers(0, int(cell_px) + 1))
    return big[oy : oy + h, ox : ox + w]


def _tissue(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Albedo (H, W) around 1: fBm of value noise plus a faint grain."""
    field_ = np.zeros(shape, np.float32)
    for k in range(5):
        field_ += 0.5**k * _value_noise(rng, shape, 96.0 / 2**k)
    field_ /= max(float(field_.std()), 1e-6)
    grain = rng.standard_normal(shape).astype(np.float32)
    grain = cv2.GaussianBlur(grain, (0, 0), 0.8)
    return 1.0 + rng.uniform(0.08, 0.16) * field_ + 0.01 * grain


def _bezier(rng: np.random.Generator, shape: tuple[int, int], through=None) -> np.ndarray:
    h, w = shape
    if through is None:
        p0 = np.array([rng.uniform(-50, w + 50), rng.uniform(-50, h + 50)])
        p2 = np.array([rng.uniform(-50, w + 50), rng.uniform(-50, h + 50)])
        p1 = 0.5 * (p0 + p2) + rng.normal(0, 80, 2)
    else:
        angle = rng.uniform(0, math.pi)
        d = np.array([math.cos(angle), math.sin(angle)])
        p1 = np.asarray(through, float)
        p0, p2 = p1 - 200 * d + rng.normal(0, 5, 2), p1 + 200 * d + rng.normal(0, 5, 2)
        # the curve passes through 0.25 p0 + 0.5 p1 + 0.25 p2 at t = 0.5: move p1 to fix it
        p1 = 2 * p1 - 0.5 * (p0 + p2)
    t = np.linspace(0, 1, 200)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2


def _line_profile(shape: tuple[int, int], points: np.ndarray, width_px: float) -> np.ndarray:
    """Gaussian cross-section (peak 1) around a polyline, via a distance transform."""
    mask = np.full(shape, 255, np.uint8)
    poly = np.round(points * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(mask, [poly], False, 0, 1, cv2.LINE_8, 4)
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.exp(-0.5 * np.minimum(dist / (0.5 * width_px), 30.0) ** 2).astype(np.float32)


def _illumination(rng: np.random.Generator, shape, gradient: float, vignetting) -> np.ndarray:
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    angle = rng.uniform(0, 2 * math.pi)
    ramp = ((xx - w / 2) * math.cos(angle) + (yy - h / 2) * math.sin(angle)) / (0.5 * w)
    gain = 1.0 + rng.uniform(0.3, 1.0) * gradient * 0.5 * ramp
    cx, cy = w / 2 + rng.uniform(-100, 100), h / 2 + rng.uniform(-80, 80)
    r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (0.5 * math.hypot(w, h)) ** 2
    k = rng.uniform(*vignetting)
    return gain / (1.0 + k * r2) ** 2


def _highlights(rng, shape, near, count: int, avoid_px: float, blobs: bool) -> np.ndarray:
    """White specular streaks and (if ``blobs``) blobs (radiance, may exceed full scale),
    around ``near`` (a point) if given; every other one is a blob."""
    layer = np.zeros(shape, np.float32)
    h, w = shape
    for i in range(count):
        for _ in range(50):
            if near is not None:
                angle, dist = rng.uniform(0, 2 * math.pi), avoid_px + rng.uniform(4.0, 25.0)
                cx, cy = near[0] + dist * math.cos(angle), near[1] + dist * math.sin(angle)
            else:
                cx, cy = rng.uniform(20, w - 20), rng.uniform(20, h - 20)
            if 10 < cx < w - 10 and 10 < cy < h - 10:
                break
        level = float(rng.uniform(0.6, 2.5))
        streak = i % 2 == 0 or not blobs
        parts = 1 if streak else int(rng.integers(2, 4))
        for _ in range(parts):
            if streak:
                axes = (rng.uniform(5, 20), rng.uniform(0.7, 1.8))
            else:  # blob: a few small overlapping ellipses
                axes = (rng.uniform(1.5, 4.0), rng.uniform(1.0, 2.5))
            ox, oy = (0.0, 0.0) if parts == 1 else rng.normal(0, 2.0, 2)
            centre = (round((cx + ox) * 16), round((cy + oy) * 16))
            axes16 = (round(axes[0] * 16), round(axes[1] * 16))
            cv2.ellipse(layer, centre, axes16, rng.uniform(0, 180), 0, 360, level, -1,
                        cv2.LINE_AA, 4)
    return cv2.GaussianBlur(layer, (0, 0), 0.6)


# ---------------------------------------------------------------------- spot


@dataclass(frozen=True)
class _Beam:
    kind: str
    u: float
    v: float
    sigma_major: float
    sigma_minor: float
    angle: float
    radius: float  # disk / ring
    edge: float  # disk edge blur, ring width
    blur: tuple[float, float]  # motion vector over the exposure (px)

    @property
    def reach_px(self) -> float:
        """Radius of the footprint (profile above ~1 % of its peak)."""
        if self.kind == "gauss":
            return 3.0 * self.sigma_major
        return self.radius + 2.0 * self.edge

    @property
    def extent_px(self) -> float:
        return 1.5 * self.reach_px + 0.5 * math.hypot(*self.blur) + 3.0


def _profile(beam: _Beam, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Irradiance (peak ~1) at points offset (x, y) from the beam centre."""
    if beam.kind == "gauss":
        c, s = math.cos(beam.angle), math.sin(beam.angle)
        a = (c * x + s * y) / beam.sigma_major
        b = (-s * x + c * y) / beam.sigma_minor
        return np.exp(-0.5 * (a * a + b * b))
    r = np.sqrt(x * x + y * y)
    if beam.kind == "disk":
        return 0.5 * _erfc((r - beam.radius) / (math.sqrt(2.0) * beam.edge))
    return np.exp(-0.5 * ((r - beam.radius) / beam.edge) ** 2)  # ring


def _erfc(z: np.ndarray) -> np.ndarray:
    # Abramowitz-Stegun 7.1.26 (|error| < 1.5e-7), vectorised.
    sign = np.sign(z)
    a = np.abs(z)
    t = 1.0 / (1.0 + 0.3275911 * a)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027
                                                                            + t * 1.061405429))))
    erf = 1.0 - poly * np.exp(-a * a)
    return 1.0 - sign * erf


def _render_beam(beam: _Beam, shape: tuple[int, int], du: float = 0.0, dv: float = 0.0):
    """Pixel-integrated profile in a local window: (values, row slice, col slice)."""
    h, w = shape
    half = math.ceil(beam.extent_px)
    u, v = beam.u + du, beam.v + dv
    x0, x1 = max(int(u) - half, 0), min(int(u) + half + 1, w)
    y0, y1 = max(int(v) - half, 0), min(int(v) + half + 1, h)
    offs = (np.arange(_SS) + 0.5) / _SS - 0.5
    xs = (np.arange(x0, x1)[:, None] + offs[None, :]).ravel() - u
    ys = (np.arange(y0, y1)[:, None] + offs[None, :]).ravel() - v
    steps = 25 if beam.blur != (0.0, 0.0) else 1
    acc = np.zeros((ys.size, xs.size), np.float64)
    for t in np.linspace(-0.5, 0.5, steps) if steps > 1 else (0.0,):
        bx, by = t * beam.blur[0], t * beam.blur[1]
        acc += _profile(beam, xs[None, :] - bx, ys[:, None] - by)
    acc /= steps
    pix = acc.reshape(y1 - y0, _SS, x1 - x0, _SS).mean(axis=(1, 3))
    return pix.astype(np.float32), slice(y0, y1), slice(x0, x1)


def _speckle(rng: np.random.Generator, shape: tuple[int, int], grain_px: float) -> np.ndarray:
    """Fully developed speckle intensity (mean 1) of about ``grain_px`` grain."""
    re = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), grain_px / 2)
    im = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), grain_px / 2)
    intensity = re * re + im * im
    return intensity / max(float(intensity.mean()), 1e-9)


# ---------------------------------------------------------------------- frames


def _draw_beam(rng: np.random.Generator, cond: Condition, u: float, v: float) -> _Beam:
    sigma = rng.uniform(*cond.sigma_px)
    aspect = rng.uniform(*cond.aspect)
    blur = (0.0, 0.0)
    if cond.blur_px is not None:
        length, angle = rng.uniform(*cond.blur_px), rng.uniform(0, 2 * math.pi)
        blur = (length * math.cos(angle), length * math.sin(angle))
    if cond.spot == "disk":
        return _Beam("disk", u, v, 0, 0, 0, rng.uniform(3, 10), rng.uniform(0.5, 1.5), blur)
    if cond.spot == "ring":
        radius = rng.uniform(4, 10)
        return _Beam("ring", u, v, 0, 0, 0, radius, rng.uniform(0.8, 0.25 * radius), blur)
    return _Beam("gauss", u, v, sigma * math.sqrt(aspect), sigma / math.sqrt(aspect),
                 rng.uniform(0, math.pi), 0.0, 0.0, blur)


@dataclass
class _Scene:
    radiance: np.ndarray  # (H, W, 3) float32, full scale = 1, without spot and occluder
    attenuation: np.ndarray  # (H, W) vessels across the spot and instrument (1 = none)
    full_well: float
    read_e: float
    bayer: str | None
    base: np.ndarray | None = None  # radiance x attenuation (grey for a mono sensor), cached
    noise_bank: list[np.ndarray] | None = None


def _scene(rng: np.random.Generator, cond: Condition, shape, beam: _Beam | None,
           texture: bool = True) -> _Scene:
    albedo = _tissue(rng, shape)  # drawn even when not used: the same frames otherwise
    if not texture:
        albedo = np.ones_like(albedo)
    tint = _TISSUE_BGR * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    illum = _illumination(rng, shape, cond.gradient, cond.vignetting)
    level = rng.uniform(0.7, 1.15)
    radiance = (level * albedo * illum)[:, :, None] * tint[None, None, :]
    vessels = np.zeros(shape, np.float32)
    for _ in range(int(rng.integers(3, 8))):
        vessels = np.maximum(vessels, rng.uniform(0.15, 0.35)
                             * _line_profile(shape, _bezier(rng, shape), rng.uniform(1, 4)))
    radiance *= 1.0 - vessels[:, :, None] * _VESSEL_ABSORB[None, None, :]
    attenuation = np.ones(shape, np.float32)
    if beam is not None and cond.vessel_across:
        scale = beam.sigma_minor if beam.kind == "gauss" else 0.3 * beam.radius
        through = (beam.u + rng.uniform(-0.5, 0.5) * scale, beam.v + rng.uniform(-0.5, 0.5) * scale)
        crossing = rng.uniform(0.1, 0.25) * _line_profile(
            shape, _bezier(rng, shape, through), rng.uniform(1.0, 3.0))
        attenuation *= 1.0 - crossing
    if beam is not None and cond.occlusion:
        # An edge at distance d from the centre covers the circular segment of the footprint
        # of radius R beyond d; at most 25 % of the disc: d >= 0.404 R.
        reach = beam.reach_px
        d = reach * rng.uniform(0.41, 0.8)
        angle = rng.uniform(0, 2 * math.pi)
        h, w = shape
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        along = (xx - beam.u) * math.cos(angle) + (yy - beam.v) * math.sin(angle) - d
        inside = 1.0 / (1.0 + np.exp(np.clip(-along / 0.5, -50.0, 50.0)))  # 1 on the instrument
        attenuation *= 1.0 - (1.0 - rng.uniform(0.1, 0.2)) * inside
    if cond.highlights:
        near = None if beam is None else (beam.u, beam.v)
        avoid = 0.0 if beam is None else beam.reach_px
        blobs = cond.output in ("bgr", "bayer")
        radiance += _highlights(rng, shape, near, cond.highlights, avoid, blobs)[:, :, None]
    bayer = str(rng.choice(list(_BAYER_LAYOUTS))) if cond.output == "bayer" else None
    return _Scene(radiance, attenuation, float(rng.uniform(6000, 20000)),
                  float(rng.uniform(4, 12)), bayer)


def _white(output: str) -> float:
    return {"uint16": 4095.0, "float": 1.0}.get(output, 255.0)


def _expose(scene: _Scene, cond: Condition, rng, beam: _Beam | None, peak: float,
            gain: float, speckle_grain: float | None) -> np.ndarray:
    """Noise-free expected radiance with the spot: (H, W, 3), or (H, W) for a mono sensor
    (which integrates all colours)."""
    if scene.base is None:
        base = scene.radiance * scene.attenuation[:, :, None]
        scene.base = base @ _LUMA if _grey_weights(cond) is not None else base
    img = scene.base * np.float32(gain)
    if beam is not None:
        colour = _BEAMS[cond.beam][0]
        if img.ndim == 2:
            colour = np.array([colour @ _LUMA], np.float32)
        values, rows, cols = _render_beam(beam, img.shape[:2])
        values = values / max(float(values.max()), 1e-9)
        if speckle_grain is not None:
            contrast = rng.uniform(0.2, 0.4)
            sp = _speckle(rng, values.shape, speckle_grain)
            values = values * ((1.0 - contrast) + contrast * sp)
        values = values * (peak * gain) * scene.attenuation[rows, cols]
        add = values[:, :, None] * colour[None, None, :]
        img[rows, cols] += add[:, :, 0] if img.ndim == 2 else add
    return img


def _sense(expected: np.ndarray, scene: _Scene, rng, window) -> np.ndarray:
    """Shot + read noise, clip to full scale; returns the frame in full-scale units.

    Shot noise is Poisson with thousands of electrons per pixel: its Gaussian limit (same
    variance) is used, plus Gaussian read noise.  For speed the unit normal field is one of
    the scene's two white-noise fields shifted by a random offset (still white noise), with
    fresh draws in ``window`` (the spot's neighbourhood): frames of a sequence never share
    noise near the spot.
    """
    electrons = np.maximum(expected, 0.0) * np.float32(scene.full_well)
    if scene.noise_bank is None:
        scene.noise_bank = [rng.standard_normal(electrons.shape, dtype=np.float32)
                            for _ in range(2)]
    bank = scene.noise_bank[int(rng.integers(0, 2))]
    h, w = electrons.shape[:2]
    unit = np.roll(bank, (int(rng.integers(0, h)), int(rng.integers(0, w))), axis=(0, 1))
    if window is not None:
        rows, cols = window
        unit[rows, cols] = rng.standard_normal(unit[rows, cols].shape, dtype=np.float32)
    unit *= np.sqrt(electrons + np.float32(scene.read_e**2))
    unit += electrons
    unit *= np.float32(1.0 / scene.full_well)
    return np.clip(unit, 0.0, 1.0, out=unit)


def _format(frame01: np.ndarray, cond: Condition, scene: _Scene) -> np.ndarray:
    out = cond.output
    if out in ("grey", "uint16", "float"):
        if out == "float":
            return np.ascontiguousarray(frame01, dtype=np.float32)
        dtype = np.uint16 if out == "uint16" else np.uint8
        return np.rint(frame01 * np.float32(_white(out))).astype(dtype)
    bgr = np.rint(frame01 * 255.0).astype(np.uint8)
    if out == "bgr":
        return bgr
    layout = _BAYER_LAYOUTS[scene.bayer]  # top-left 2x2: layout[0] layout[1] / [2] [3]
    index = {"B": 0, "G": 1, "R": 2}
    raw = np.empty(bgr.shape[:2], np.uint8)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        raw[dy::2, dx::2] = bgr[dy::2, dx::2, index[layout[k]]]
    return raw


def _visible_snr(expected: np.ndarray, scene: _Scene, gain: float, window,
                 chan: int | None) -> float:
    """Signal-to-noise ratio of the spot as the sensor shows it: ``sqrt(sum (d / sigma)^2)``
    over its window, ``d`` the rise of the noise-free, clipped signal channel due to the
    spot and ``sigma`` the pixel's noise (what an ideal matched filter, knowing the spot's
    shape and place, would reach).  About 0 when the tissue around the spot is clipped as
    well."""
    rows, cols = window
    with_spot = expected[rows, cols]
    without = scene.base[rows, cols] * np.float32(gain)
    if with_spot.ndim == 3:
        with_spot, without = with_spot[:, :, chan], without[:, :, chan]
    without = np.clip(without, 0.0, 1.0)
    rise = np.clip(with_spot, 0.0, 1.0) - without
    variance = (without * scene.full_well + scene.read_e**2) / scene.full_well**2
    return float(np.sqrt(np.sum(rise * rise / variance)))


def _grey_weights(cond: Condition) -> np.ndarray | None:
    if cond.output in ("grey", "uint16", "float"):
        return _LUMA
    return None


def _crlb(scene: _Scene, cond: Condition, beam: _Beam, peak: float, gain: float,
          speckle: np.ndarray | None) -> float:
    """Cramer-Rao bound (px) of (u, v) in the signal channel, from the noise-free frame."""
    shape = scene.attenuation.shape
    colour = _BEAMS[cond.beam][0]
    weights = _grey_weights(cond)
    chan = _BEAMS[cond.beam][1]
    levels = []
    for du, dv in ((0.0, 0.0), (0.05, 0.0), (-0.05, 0.0), (0.0, 0.05), (0.0, -0.05)):
        vals, rows, cols = _render_beam(beam, shape, du, dv)
        vals = vals * peak
        if speckle is not None:
            vals = vals * speckle
        back = scene.radiance[rows, cols]
        img = back + vals[:, :, None] * colour[None, None, :]
        img = img * scene.attenuation[rows, cols][:, :, None] * gain
        levels.append(img @ weights if weights is not None else img[:, :, chan])
    base = levels[0]
    varr = (np.clip(base, 0, None) * scene.full_well + scene.read_e**2) / scene.full_well**2
    varr += (1.0 / 255.0) ** 2 / 12.0 if cond.output in ("grey", "bgr", "bayer") else 0.0
    unsat = (base < 1.0).astype(np.float64)
    gu = (np.minimum(levels[1], 1) - np.minimum(levels[2], 1)) / 0.1 * unsat
    gv = (np.minimum(levels[3], 1) - np.minimum(levels[4], 1)) / 0.1 * unsat
    fisher = np.array([[np.sum(gu * gu / varr), np.sum(gu * gv / varr)],
                       [np.sum(gu * gv / varr), np.sum(gv * gv / varr)]])
    if cond.output == "bayer":
        fisher *= 0.5 if cond.beam == "green" else 0.25
    try:
        return float(math.sqrt(np.trace(np.linalg.inv(fisher))))
    except np.linalg.LinAlgError:
        return math.inf


def make_sequence(
    condition: str, seed: int, count: int, *, shape: tuple[int, int] = SHAPE,
    speed_px: tuple[float, float] = (0.3, 3.0), crlb: bool = False,
    texture: bool = True, sensor_noise: bool = True,
) -> list[Frame]:
    """``count`` frames of one scene, the spot moving along a straight path.

    Each frame has fresh sensor noise, a fresh beam shape and peak (drawn from the condition)
    and, for ``exposure_change``, a fresh exposure gain; the background, its highlights and
    vessels are the scene's (highlights, a vessel across the spot and the occluding edge are
    placed for the first position).  ``crlb`` computes :attr:`Frame.crlb_px` (slower).

    Ablations, for telling error sources apart (the same scenes, beams and draws):
    ``texture=False`` makes the tissue albedo uniform (vessels, illumination and highlights
    stay); ``sensor_noise=False`` gives the noise-free expected frame (still clipped and
    quantised).
    """
    if condition not in CONDITIONS:
        raise ValueError(f"unknown condition {condition!r}; known: {sorted(CONDITIONS)}")
    cond = CONDITIONS[condition]
    rng = np.random.default_rng([seed, sum(map(ord, condition))])
    h, w = shape
    margin = 60.0  # the largest spots' measurement windows stay inside the frame
    u0 = rng.uniform(margin + 20, w - 1 - margin - 20)
    v0 = rng.uniform(margin + 20, h - 1 - margin - 20)
    step = rng.uniform(*speed_px)
    heading = rng.uniform(0, 2 * math.pi)
    du, dv = step * math.cos(heading), step * math.sin(heading)
    first = None if cond.spot == "none" else _draw_beam(rng, cond, u0, v0)
    scene = _scene(rng, cond, shape, first, texture)
    chan = _BEAMS[cond.beam][1] if cond.output in ("bgr", "bayer") else None
    frames = []
    for i in range(count):
        beam, truth = None, None
        if first is not None:
            u = min(max(u0 + i * du, margin), w - 1 - margin)
            v = min(max(v0 + i * dv, margin), h - 1 - margin)
            if cond.occlusion or cond.vessel_across:
                u, v = u0 + 0.1 * i * du, v0 + 0.1 * i * dv  # stay on the placed structure
            beam = _draw_beam(rng, cond, u, v) if i else first
            if cond.occlusion:  # keep the footprint the occlusion was placed for
                beam = first.__class__(**{**first.__dict__, "u": u, "v": v})
            truth = (float(u), float(v))
        if cond.peak_over_background is not None and beam is not None:
            iu, iv = round(beam.u), round(beam.v)
            background = float(scene.radiance[iv, iu] @ _LUMA)
            peak = cond.peak_over_background * background
        else:
            peak = float(rng.uniform(*cond.peak))
        gain = float(rng.uniform(*cond.exposure))
        grain = float(rng.uniform(1.5, 3.0)) if cond.speckle else None
        state = rng.bit_generator.state
        expected = _expose(scene, cond, rng, beam, peak, gain, grain)
        window = None
        if beam is not None:
            reach = math.ceil(beam.extent_px) + 24
            window = (slice(max(round(beam.v) - reach, 0), round(beam.v) + reach + 1),
                      slice(max(round(beam.u) - reach, 0), round(beam.u) + reach + 1))
        frame01 = _sense(expected, scene, rng, window)
        if not sensor_noise:
            frame01 = np.clip(expected, 0.0, 1.0).astype(np.float32)
        image = _format(frame01, cond, scene)
        bound = math.nan
        if crlb and beam is not None:
            speckle_field = None
            if grain is not None:  # the same speckle as drawn for the frame
                replay = np.random.default_rng()
                replay.bit_generator.state = state
                values, _, _ = _render_beam(beam, shape)
                contrast = replay.uniform(0.2, 0.4)
                speckle_field = (1 - contrast) + contrast * _speckle(replay, values.shape, grain)
                speckle_field = speckle_field / max(float(values.max()), 1e-9)
            else:
                values, _, _ = _render_beam(beam, shape)
                speckle_field = np.full(values.shape, 1.0 / max(float(values.max()), 1e-9),
                                        np.float32)
            bound = _crlb(scene, cond, beam, peak, gain, speckle_field)
        params: dict[str, float | str] = {"peak": peak, "gain": gain}
        if beam is not None:
            params.update(kind=beam.kind, sigma_px=beam.sigma_major, radius_px=beam.radius,
                          blur_px=math.hypot(*beam.blur),
                          visible_snr=_visible_snr(expected, scene, gain, window, chan))
        frames.append(Frame(image, truth, condition, _white(cond.output), chan, scene.bayer,
                            bound, params))
    return frames


def make_frame(condition: str, seed: int, *, shape: tuple[int, int] = SHAPE,
               crlb: bool = False, texture: bool = True, sensor_noise: bool = True) -> Frame:
    """One frame of ``condition`` (a key of :data:`CONDITIONS`), deterministic from ``seed``
    (ablations: see :func:`make_sequence`)."""
    return make_sequence(condition, seed, 1, shape=shape, crlb=crlb, texture=texture,
                         sensor_noise=sensor_noise)[0]
