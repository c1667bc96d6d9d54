"""The detector on frames from the independent generator (servo.spotframes), input formats,
and exposure advice.

Frames are 320x240 and few per condition (the benchmark, ``python -m tools.detector_benchmark``,
uses 300 full-size frames per condition); everything is seeded, so results are reproducible.
Conditions where the detector does not reach the goal yet (median < 0.05 px, p99 < 0.3 px,
nothing lost) are strict expected failures: the gap is recorded, and a fix makes them pass
loudly.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from servo import spotframes as sf
from servo.detect import DetectorConfig, Spot, SpotDetector, exposure_advice

_SHAPE = (240, 320)
_FRAMES = 8
# Not at the goal yet on these frames (see the README table for the full benchmark).
_BELOW_GOAL = {
    "gauss_sigma2-4", "gauss_sigma4-8", "speckle", "motion_blur", "bgr_green",
    "bgr_red", "bayer", "uint16", "exposure_change", "specular_near",
    "specular_near_grey", "vessel_across", "gradient_vignetting", "low_contrast",
}
# Lost spots accepted by the basic test (low contrast: below the detection threshold, see
# the README).
_MAY_LOSE = {"speckle": 1, "bgr_red": 4, "specular_near": 2,
             "low_contrast": 8}


def _detector(frame: sf.Frame) -> SpotDetector:
    white = None if frame.image.dtype == np.uint8 else frame.white_level
    # Spots up to sigma 8 px (the default max_size_px, 6, keeps the full frame cheaper).
    return SpotDetector(channel=frame.channel, bayer=frame.bayer, white_level=white,
                        max_size_px=10.0)


_RESULTS: dict[str, tuple[np.ndarray, int, int]] = {}


def _run(condition: str) -> tuple[np.ndarray, int, int]:
    """(errors px, lost, false spots) of detect_full on the condition's test frames."""
    if condition not in _RESULTS:
        errors, lost, false = [], 0, 0
        for frame in sf.make_sequence(condition, 0, _FRAMES, shape=_SHAPE):
            spot = _detector(frame).detect_full(frame.image)
            if frame.truth is None or frame.hidden:  # not in the image: nothing to report
                false += spot is not None
            elif spot is None:
                lost += 1
            else:
                errors.append(math.hypot(spot.u - frame.truth[0], spot.v - frame.truth[1]))
        _RESULTS[condition] = (np.array(errors), lost, false)
    return _RESULTS[condition]


@pytest.mark.parametrize("condition", list(sf.CONDITIONS))
def test_never_a_wrong_spot(condition: str) -> None:
    """No false spot without a spot; with one, whatever is reported is the spot (< 3 px: a
    highlight is >= 4 px beyond the spot's footprint) and few are lost."""
    errors, lost, false = _run(condition)
    assert false == 0
    assert lost <= _MAY_LOSE.get(condition, 0)
    assert errors.size == 0 or errors.max() < 3.0


@pytest.mark.parametrize(
    "condition",
    [
        pytest.param(c, marks=pytest.mark.xfail(strict=True, reason="below the goal yet"))
        if c in _BELOW_GOAL else c
        for c in sf.CONDITIONS
        if sf.CONDITIONS[c].spot != "none"
    ],
)
def test_goal(condition: str) -> None:
    errors, lost, _ = _run(condition)
    assert lost == 0
    assert np.median(errors) < 0.05
    assert errors.max() < 0.3


# ---------------------------------------------------------------------- the generator


def test_generator_is_deterministic_and_formats() -> None:
    a = sf.make_frame("bayer", 5, shape=_SHAPE)
    b = sf.make_frame("bayer", 5, shape=_SHAPE)
    assert np.array_equal(a.image, b.image) and a.truth == b.truth
    assert not np.array_equal(a.image, sf.make_frame("bayer", 6, shape=_SHAPE).image)
    expected = {"grey": (np.uint8, 2), "bgr": (np.uint8, 3), "bayer": (np.uint8, 2),
                "uint16": (np.uint16, 2), "float": (np.float32, 2)}
    for name, cond in sf.CONDITIONS.items():
        if name not in ("gauss_sigma1-2", "bgr_red", "bayer", "uint16", "float"):
            continue
        frame = sf.make_frame(name, 1, shape=_SHAPE)
        dtype, ndim = expected[cond.output]
        assert frame.image.dtype == dtype and frame.image.ndim == ndim
        assert frame.image.max() <= frame.white_level
    with pytest.raises(ValueError, match="unknown condition"):
        sf.make_frame("nope", 0)


def test_generator_truth_is_the_pixel_centre_convention() -> None:
    """The pixel-integrated profile's centroid is the truth, (0, 0) = centre of pixel 0."""
    for kind, extra in (("gauss", {}), ("disk", {"radius": 4.0, "edge": 1.0}),
                        ("ring", {"radius": 6.0, "edge": 1.0})):
        beam = sf._Beam(kind, 30.3, 20.7, 2.0, 1.5, 0.4, extra.get("radius", 0.0),
                        extra.get("edge", 0.0), (6.0, 2.0))
        values, rows, cols = sf._render_beam(beam, (60, 80))
        m = cv2.moments(values)
        assert cols.start + m["m10"] / m["m00"] == pytest.approx(30.3, abs=2e-3)
        assert rows.start + m["m01"] / m["m00"] == pytest.approx(20.7, abs=2e-3)


def test_generator_bayer_is_opencv_naming() -> None:
    frame = sf.make_frame("bayer", 2, shape=_SHAPE)
    bgr = cv2.cvtColor(frame.image, getattr(cv2, f"COLOR_Bayer{frame.bayer}2BGR"))
    u, v = (round(c) for c in frame.truth)
    b, g, r = (float(x) for x in bgr[v, u])
    assert g > b and g > r  # the green beam is green once decoded with OpenCV's name


def test_ablations_keep_the_scene_and_remove_one_error_source() -> None:
    real = sf.make_frame("gauss_sigma2-4", 7, shape=_SHAPE)
    flat = sf.make_frame("gauss_sigma2-4", 7, shape=_SHAPE, texture=False)
    clean = sf.make_frame("gauss_sigma2-4", 7, shape=_SHAPE, sensor_noise=False)
    assert real.truth == flat.truth == clean.truth and real.params == clean.params

    def fine_detail(image: np.ndarray) -> float:  # texture and noise, not illumination
        corner = image[:60, :80].astype(np.float32)
        return float(np.std(corner - cv2.GaussianBlur(corner, (0, 0), 6.0)))

    both = sf.make_frame("gauss_sigma2-4", 7, shape=_SHAPE, texture=False, sensor_noise=False)
    # What is left in ``both`` is vessels and quantisation.
    assert fine_detail(flat.image) < 0.9 * fine_detail(real.image)
    assert fine_detail(clean.image) < 0.8 * fine_detail(real.image)
    assert fine_detail(both.image) < 0.8 * min(fine_detail(flat.image), fine_detail(clean.image))


def test_hidden_spot_is_one_the_image_does_not_show() -> None:
    """``Frame.hidden`` marks a beam on tissue that the exposure clips: the frame shows it
    at a signal-to-noise ratio below 5 even to an ideal matched filter; a faint spot
    (10 % above the tissue) is not hidden, a clear one far from it."""
    frames = [f for seed in (8, 9) for f in sf.make_sequence("exposure_change", seed, 10,
                                                             shape=_SHAPE)]
    hidden = [f for f in frames if f.hidden]
    assert hidden and len(hidden) < len(frames)
    for frame in hidden:
        assert frame.params["gain"] > 1.5 and frame.params["visible_snr"] < sf.HIDDEN_BELOW_SNR
        u, v = (round(c) for c in frame.truth)
        ring = frame.image[v - 12 : v + 13, u - 12 : u + 13]
        assert np.median(ring) >= 250  # the tissue around it is clipped
    faint = sf.make_sequence("low_contrast", 0, 10, shape=_SHAPE)
    assert not any(f.hidden for f in faint)
    assert min(f.params["visible_snr"] for f in faint) > 2 * sf.HIDDEN_BELOW_SNR
    assert not any(f.hidden for f in sf.make_sequence("gauss_sigma2-4", 0, 10, shape=_SHAPE))
    assert not sf.make_frame("no_spot", 0, shape=_SHAPE).hidden


def test_crlb_is_reported() -> None:
    frame = sf.make_frame("gauss_sigma2-4", 3, shape=_SHAPE, crlb=True)
    assert 0.0 < frame.crlb_px < 0.2
    assert math.isnan(sf.make_frame("no_spot", 3, shape=_SHAPE, crlb=True).crlb_px)


# ---------------------------------------------------------------------- depths and layouts


def _spot_frame(seed: int = 0) -> tuple[np.ndarray, tuple[float, float]]:
    frame = sf.make_frame("saturated", seed, shape=_SHAPE)
    assert frame.truth is not None
    return frame.image, frame.truth


def test_16_bit_and_float_need_their_full_scale() -> None:
    image, _ = _spot_frame()
    reference = SpotDetector().detect_full(image)
    assert reference is not None
    as16 = image.astype(np.uint16) * 16  # 12-bit data
    as_float = image.astype(np.float32) / 255.0
    for frame, white in ((as16, 4095.0), (as_float, 1.0), (as_float.astype(np.float64), 1.0)):
        with pytest.raises(ValueError, match="white_level"):
            SpotDetector().detect(frame)
        found = SpotDetector(white_level=white).detect(frame)
        assert found is not None
        assert math.hypot(found.u - reference.u, found.v - reference.v) < 0.05
        assert found.saturation == pytest.approx(reference.saturation, abs=0.05)
    with pytest.raises(ValueError, match="above white_level"):
        SpotDetector(white_level=255.0).detect(as16)
    with pytest.raises(ValueError, match="must be 255"):
        SpotDetector(white_level=4095.0).detect(image)


def test_non_finite_floats_are_refused() -> None:
    image, (u, v) = _spot_frame()
    frame = image.astype(np.float32) / 255.0
    detector = SpotDetector(white_level=1.0)
    for bad in (math.nan, math.inf, -math.inf):
        corrupt = frame.copy()
        corrupt[round(v), round(u)] = bad
        with pytest.raises(ValueError, match="NaN"):
            detector.detect(corrupt)
        with pytest.raises(ValueError, match="NaN"):
            detector.detect_roi(corrupt, u, v)


@pytest.mark.parametrize(
    ("shape", "bayer"),
    [((240, 320, 2), None), ((240 * 320,), None), ((240, 320, 3), "BG"), ((240, 320, 4), None)],
)
def test_wrong_layouts_are_refused(shape: tuple[int, ...], bayer: str | None) -> None:
    with pytest.raises(ValueError, match="shape"):
        SpotDetector(bayer=bayer).detect(np.zeros(shape, np.uint8))


def test_single_channel_3d_frame_is_grey() -> None:
    image, _ = _spot_frame()
    reference = SpotDetector().detect_full(image)
    assert SpotDetector().detect_full(image[:, :, None]) == reference


def test_bayer_needs_its_pattern() -> None:
    frame = sf.make_frame("bayer", 4, shape=_SHAPE)
    assert frame.truth is not None
    found = SpotDetector(bayer=frame.bayer, max_size_px=10.0).detect(frame.image)
    assert found is not None
    assert math.hypot(found.u - frame.truth[0], found.v - frame.truth[1]) < 0.3
    raw16 = frame.image.astype(np.uint16) * 257
    found16 = SpotDetector(bayer=frame.bayer, white_level=65535.0, max_size_px=10.0).detect(raw16)
    assert found16 is not None and abs(found16.u - found.u) < 0.05
    with pytest.raises(ValueError, match="bayer"):
        SpotDetector(bayer="RGGB")


# ---------------------------------------------------------------------- configuration


def test_config_is_one_frozen_value() -> None:
    config = DetectorConfig(min_contrast=20.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.min_contrast = 30.0  # type: ignore[misc]
    assert SpotDetector(config=config).min_contrast == 20.0
    assert SpotDetector(config=config, min_contrast=25.0).min_contrast == 25.0
    with pytest.raises(ValueError, match="min_contrast"):
        DetectorConfig(min_contrast=0.0)
    with pytest.raises(ValueError, match="config"):
        SpotDetector(config={"min_contrast": 20.0})  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        SpotDetector(nonsense=1.0)


# ---------------------------------------------------------------------- exposure advice


def test_exposure_advice() -> None:
    image, _ = _spot_frame(1)  # peak 100-400 % of full scale
    saturated = SpotDetector(max_size_px=10.0).detect_full(image)
    assert saturated is not None and saturated.saturation > 0.25
    advice = exposure_advice(saturated)
    assert advice is not None and advice[0] == "saturated"
    assert advice[1] == pytest.approx(saturated.saturation)
    # Thresholds come from the configuration.
    assert exposure_advice(saturated, DetectorConfig(advise_max_saturation=1.0)) is None
    assert exposure_advice(saturated, DetectorConfig(advise_max_saturation=1.0,
                                                     advise_min_contrast=0.0)) is None

    frame = sf.make_frame("gauss_sigma1-2", 0, shape=_SHAPE)
    fine = SpotDetector().detect_full(frame.image)
    assert fine is not None and fine.saturation < 0.25
    assert fine.contrast == pytest.approx(fine.peak / fine.background, rel=1e-6)

    dim = Spot(u=1.0, v=1.0, size_px=2.0, confidence=0.5, peak=20.0, background=150.0,
               contrast=20.0 / 150.0)
    assert exposure_advice(dim) == ("too_dim", pytest.approx(20.0 / 150.0))
    assert exposure_advice(dim, DetectorConfig(advise_min_contrast=0.1)) is None
    assert exposure_advice(None) is None
    if fine.contrast > 0.25:
        assert exposure_advice(fine) is None
