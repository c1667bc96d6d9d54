"""Tests of the sub-pixel laser spot detector (servo.detect).

Frames come from the procedural generator in ``tests/_spots.py`` (tissue texture, vessels,
illumination gradient, vignetting, black aperture, white specular streaks, sensor noise).
Everything is seeded, so the statistics asserted here are reproducible.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from servo.detect import Spot, SpotDetector

from . import _spots as sp

# ---------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def scenes() -> list[sp.Scene]:
    """Textured scenes with three highlights each (spots are placed clear of them)."""
    rng = np.random.default_rng(2024)
    return [sp.make_scene(rng, streaks=3) for _ in range(12)]


def _errors(
    detector: SpotDetector, frames: list[tuple[np.ndarray, sp.SpotSpec]]
) -> tuple[np.ndarray, int]:
    errors, missed = [], 0
    for image, spot in frames:
        found = detector.detect_full(image)
        if found is None:
            missed += 1
            continue
        errors.append(math.hypot(found.u - spot.u, found.v - spot.v))
    return np.array(errors), missed


def _frames(
    scenes: list[sp.Scene], count: int, seed: int, *, mono: bool = False, **spot_kw: object
) -> list[tuple[np.ndarray, sp.SpotSpec]]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        scene = scenes[i % len(scenes)]
        spot = sp.random_spot(rng, scene, **spot_kw)
        out.append((sp.render_local(scene, rng, spot, mono=mono), spot))
    return out


# ---------------------------------------------------------------------- accuracy


def test_accuracy_colour(scenes: list[sp.Scene]) -> None:
    """300 random spots: sigma 1.5-4 px, elliptical (axis ratio <= 1.5), amplitude 80-500
    (most saturate the green channel), on textured, graded, noisy tissue."""
    frames = _frames(scenes, 300, seed=1)
    saturated = sum(int(image.max() == 255) for image, _ in frames)
    assert saturated > 100  # the set mixes saturated and unsaturated spots
    errors, missed = _errors(SpotDetector(), frames)
    assert missed == 0
    assert np.median(errors) < 0.05
    assert np.percentile(errors, 99) < 0.3


def test_accuracy_mono(scenes: list[sp.Scene]) -> None:
    """Same on 2D images from a mono camera (the spot adds to the grey level)."""
    frames = _frames(scenes, 200, seed=2, mono=True)
    assert all(image.ndim == 2 for image, _ in frames)
    errors, missed = _errors(SpotDetector(), frames)
    assert missed == 0
    assert np.median(errors) < 0.05
    assert np.percentile(errors, 99) < 0.3


def test_size_and_shape_estimates(scenes: list[sp.Scene]) -> None:
    """Equivalent sigma, axis ratio and amplitude, saturated (up to ~10x) or not."""
    rng = np.random.default_rng(3)
    detector = SpotDetector()
    for i in range(40):
        scene = scenes[i % len(scenes)]
        spot = sp.random_spot(rng, scene, max_aspect=1.7, amplitude_range=(100.0, 1200.0))
        found = detector.detect_full(sp.render_local(scene, rng, spot))
        assert found is not None
        true_size = math.sqrt(spot.sigma_major_px * spot.sigma_minor_px)
        assert found.size_px == pytest.approx(true_size, rel=0.12)
        aspect = spot.sigma_major_px / spot.sigma_minor_px
        assert found.elongation == pytest.approx(aspect, rel=0.15)
        assert found.sigma_major_px == pytest.approx(spot.sigma_major_px, rel=0.15)
        # The amplitude is extrapolated beyond the clipped peak of a saturated spot.
        assert 0.7 * spot.amplitude < found.amplitude < 1.5 * spot.amplitude
        assert found.peak <= found.amplitude * 1.1
        assert 0.0 < found.confidence <= 1.0
        assert found.peak >= detector.min_contrast


def _mean_offset(
    detector: SpotDetector,
    scene: sp.Scene,
    spot: sp.SpotSpec,
    rng: np.random.Generator,
    repeats: int = 25,
) -> np.ndarray:
    """Mean detection offset (u, v) over noise realisations."""
    offsets = []
    for _ in range(repeats):
        found = detector.detect_full(sp.render_local(scene, rng, spot))
        assert found is not None
        offsets.append((found.u - spot.u, found.v - spot.v))
    return np.mean(offsets, axis=0)


def test_no_size_bias_on_tissue() -> None:
    """Same true position, sigma 1.5 vs 4 px: each unbiased within 0.05 px (mean over noise)
    and the two agree within 0.05 px - the paper's right-image offset must not appear.

    Smooth tissue (large blotches, gradient, vignetting, vessels away from the spot), no fine
    grain: texture under a spot shifts any centroid by ~gradient * sigma^2 / amplitude, a
    property of the scene, not of the estimator (see test_no_systematic_size_bias).
    """
    rng = np.random.default_rng(4)
    detector = SpotDetector()
    for _ in range(6):
        scene = sp.make_scene(rng, streaks=2, grain=0.0, blotch_px=60.0)
        where = sp.random_spot(rng, scene, vessel_clearance_px=20.0)
        for amplitude in (120.0, 600.0):
            means = []
            for sigma in (1.5, 4.0):
                spot = dataclasses.replace(
                    where, sigma_major_px=sigma, sigma_minor_px=sigma, amplitude=amplitude
                )
                means.append(_mean_offset(detector, scene, spot, rng))
                assert np.hypot(*means[-1]) < 0.05
            assert np.hypot(*(means[0] - means[1])) < 0.05


def test_no_size_bias_on_steep_gradient() -> None:
    """Saturated spot on a steep illumination ramp (the case that biases a threshold centroid
    towards the bright side, more for bigger spots)."""
    rng = np.random.default_rng(5)
    height, width = sp.SHAPE
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    ramp = 30.0 + 0.35 * xx + 0.1 * yy  # 0.35 and 0.1 grey levels per px
    scene = sp.make_scene(rng, black=False)
    scene.clean[:] = ramp[:, :, None]
    detector = SpotDetector()
    for amplitude in (300.0, 1500.0):
        means = []
        for sigma in (1.5, 4.0):
            spot = sp.SpotSpec(320.3, 240.7, sigma, sigma, 0.0, amplitude)
            means.append(_mean_offset(detector, scene, spot, rng))
            assert np.hypot(*means[-1]) < 0.05
        assert np.hypot(*(means[0] - means[1])) < 0.05


def test_no_systematic_size_bias(scenes: list[sp.Scene]) -> None:
    """On fully textured tissue the sigma 4 - sigma 1.5 difference varies with the local
    texture but has no systematic part (mean over positions)."""
    rng = np.random.default_rng(6)
    detector = SpotDetector()
    differences = []
    for i in range(16):
        scene = scenes[i % len(scenes)]
        where = sp.random_spot(rng, scene)
        offsets = []
        for sigma in (1.5, 4.0):
            spot = dataclasses.replace(where, sigma_major_px=sigma, sigma_minor_px=sigma)
            offsets.append(_mean_offset(detector, scene, spot, rng, repeats=8))
        differences.append(offsets[1] - offsets[0])
    assert np.hypot(*np.mean(differences, axis=0)) < 0.03


# ---------------------------------------------------------------------- false positives


def test_no_false_spot() -> None:
    """Frames without a spot (texture, gradient, noise, 0-8 highlights, black regions):
    nothing, ever, in colour and in grey."""
    rng = np.random.default_rng(7)
    colour, mono = SpotDetector(), SpotDetector()
    for i in range(16):
        scene = sp.make_scene(rng, streaks=int(rng.integers(0, 9)), black=i % 4 != 3)
        for _ in range(2):
            image = sp.render(scene, rng)
            assert colour.detect_full(image) is None
            assert mono.detect_full(sp.to_gray(image)) is None
            assert mono.detect_full(sp.render(scene, rng, mono=True)) is None
            assert colour.detect(image) is None


def test_trivial_frames_have_no_spot() -> None:
    detector = SpotDetector()
    for level in (0, 128, 255):
        assert detector.detect(np.full((480, 640, 3), level, np.uint8)) is None
        assert detector.detect(np.full((480, 640), level, np.uint8)) is None
    noise = np.random.default_rng(8).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    assert detector.detect(noise) is None
    assert detector.detect(np.zeros((5, 7), np.uint8)) is None  # tiny image


def test_spot_is_found_among_highlights() -> None:
    rng = np.random.default_rng(9)
    detector = SpotDetector()
    for _ in range(10):
        scene = sp.make_scene(rng, streaks=8)
        for _ in range(4):
            spot = sp.random_spot(rng, scene, clearance_px=15.0)
            image = sp.render_local(scene, rng, spot)
            for frame in (image, sp.render_local(scene, rng, spot, mono=True)):
                found = detector.detect_full(frame)
                assert found is not None
                # The spot, not a highlight (>= 15 px away); accuracy is tested above.
                assert math.hypot(found.u - spot.u, found.v - spot.v) < 0.5


def test_spot_merged_with_a_highlight_is_accurate_or_not_reported() -> None:
    """Never a guess: a spot on or next to a highlight is either measured well or rejected."""
    rng = np.random.default_rng(17)
    detector = SpotDetector()
    reported = {}
    for _ in range(12):
        scene = sp.make_scene(rng, streaks=8)
        for near_px in (0.0, 4.0, 8.0, 12.0):
            rows, cols = np.nonzero(
                (scene.clearance_px >= near_px) & (scene.clearance_px < near_px + 4.0)
            )
            inside = (cols > 40) & (cols < 600) & (rows > 40) & (rows < 440)
            pick = int(rng.choice(np.flatnonzero(inside)))
            spot = dataclasses.replace(
                sp.random_spot(rng, scene), u=cols[pick] + 0.3, v=rows[pick] + 0.2
            )
            for mono in (False, True):
                found = detector.detect_full(sp.render_local(scene, rng, spot, mono=mono))
                if found is not None and math.hypot(found.u - spot.u, found.v - spot.v) < 20:
                    reported[near_px] = reported.get(near_px, 0) + 1
                    assert math.hypot(found.u - spot.u, found.v - spot.v) < 0.5
    assert reported.get(12.0, 0) > 12  # most spots clear of the highlights are found


def test_white_spot_is_rejected_in_colour_only() -> None:
    """A white blob is a highlight in a colour image; only shape can tell in grey."""
    rng = np.random.default_rng(10)
    scene = sp.make_scene(rng, black=False)
    spot = sp.SpotSpec(300.4, 200.6, 2.5, 2.5, 0.0, 300.0, crosstalk_r=1.0, crosstalk_b=1.0)
    image = sp.render(scene, rng, (spot,))
    assert SpotDetector().detect_full(image) is None
    assert SpotDetector(min_channel_excess=0.0).detect_full(image) is not None
    assert SpotDetector().detect_full(sp.to_gray(image)) is not None


def test_spot_cut_by_the_border_or_a_black_region_is_not_reported() -> None:
    """Never a guess: a spot whose surroundings are not all visible tissue is not reported."""
    rng = np.random.default_rng(11)
    scene = sp.make_scene(rng, black=False)
    scene.clean[:, 400:] = 0.0  # black beyond column 400
    detector = SpotDetector()
    for u, v in ((1.3, 200.2), (320.0, 478.6), (396.0, 300.0), (401.0, 300.0), (450.0, 100.0)):
        spot = sp.SpotSpec(u, v, 2.5, 2.5, 0.0, 300.0)
        image = sp.render(scene, rng, (spot,))
        assert detector.detect_full(image) is None
        assert detector.detect_roi(image, u, v) is None
    spot = sp.SpotSpec(370.0, 300.0, 2.5, 2.5, 0.0, 300.0)  # clear of the black region
    found = detector.detect_full(sp.render(scene, rng, (spot,)))
    assert found is not None and math.hypot(found.u - spot.u, found.v - spot.v) < 0.3


# ---------------------------------------------------------------------- channel selection


def test_channel_option() -> None:
    rng = np.random.default_rng(12)
    scene = sp.make_scene(rng, black=False)
    spot = sp.SpotSpec(250.2, 180.9, 2.0, 2.0, 0.0, 250.0, crosstalk_r=0.1, crosstalk_b=0.1)
    image = sp.render(scene, rng, (spot,))
    reference = SpotDetector().detect_full(image)
    assert reference is not None
    assert math.hypot(reference.u - spot.u, reference.v - spot.v) < 0.2
    moved = np.ascontiguousarray(image[:, :, [1, 0, 2]])  # the spot is now in channel 0
    assert SpotDetector(channel=0).detect_full(moved) == reference
    assert SpotDetector(channel=2).detect_full(moved) is None
    assert SpotDetector().detect_full(moved) is None


def test_views_and_layouts_are_accepted() -> None:
    rng = np.random.default_rng(13)
    scene = sp.make_scene(rng, black=False)
    spot = sp.SpotSpec(250.2, 180.9, 2.0, 2.0, 0.0, 250.0)
    image = sp.render(scene, rng, (spot,))
    detector = SpotDetector()
    reference = detector.detect_full(image)
    assert reference is not None
    padded = np.pad(image, ((3, 3), (5, 5), (0, 0)))[3:-3, 5:-5]
    for view in (padded, np.asfortranarray(image)):
        found = detector.detect_full(view)
        assert found is not None and found.u == pytest.approx(reference.u, abs=1e-9)
    flipped = detector.detect_full(image[:, ::-1])
    assert flipped is not None
    assert flipped.u == pytest.approx(image.shape[1] - 1 - spot.u, abs=0.1)


# ---------------------------------------------------------------------- tracking


class _CountingDetector(SpotDetector):
    def __init__(self, **kwargs: object) -> None:
        super().__init__(**kwargs)
        self.full_searches = 0

    def detect_full(self, image: np.ndarray) -> Spot | None:
        self.full_searches += 1
        return super().detect_full(image)


def test_tracking_uses_the_roi_and_falls_back() -> None:
    rng = np.random.default_rng(14)
    scene = sp.make_scene(rng, streaks=4)
    detector = _CountingDetector()
    spot = sp.random_spot(rng, scene, margin_px=80, clearance_px=30.0)

    first = detector.detect(sp.render(scene, rng, (spot,)))
    assert first is not None and detector.full_searches == 1
    assert detector.last == first

    # Small motions: tracked in the ROI, no full-frame search.
    for step in range(5):
        moved = dataclasses.replace(spot, u=spot.u + 1.7 * step, v=spot.v - 1.1 * step)
        found = detector.detect(sp.render_local(scene, rng, moved))
        assert found is not None
        assert math.hypot(found.u - moved.u, found.v - moved.v) < 0.3
    assert detector.full_searches == 1

    # A jump far outside the ROI: the full-frame fallback finds it.
    far = sp.random_spot(rng, scene, clearance_px=30.0)
    while math.hypot(far.u - spot.u, far.v - spot.v) < 3 * detector.roi_half_px:
        far = sp.random_spot(rng, scene, clearance_px=30.0)
    found = detector.detect(sp.render(scene, rng, (far,)))
    assert found is not None and math.hypot(found.u - far.u, found.v - far.v) < 0.3
    assert detector.full_searches == 2

    # The spot disappears: None, and the track is dropped.
    assert detector.detect(sp.render(scene, rng)) is None
    assert detector.last is None
    searches = detector.full_searches
    assert detector.detect(sp.render(scene, rng, (far,))) is not None
    assert detector.full_searches == searches + 1  # no track: straight to the full frame

    detector.reset()
    assert detector.last is None


def test_detect_full_and_roi_do_not_touch_the_track() -> None:
    rng = np.random.default_rng(15)
    scene = sp.make_scene(rng)
    spot = sp.random_spot(rng, scene)
    image = sp.render(scene, rng, (spot,))
    detector = SpotDetector()
    assert detector.detect_full(image) is not None
    assert detector.detect_roi(image, spot.u, spot.v) is not None
    assert detector.last is None
    tracked = detector.detect(image)
    assert detector.detect_full(sp.render(scene, rng)) is None
    assert detector.last == tracked


def test_detect_roi_searches_only_its_window() -> None:
    rng = np.random.default_rng(16)
    scene = sp.make_scene(rng, streaks=3)
    spot = sp.random_spot(rng, scene, margin_px=60)
    image = sp.render(scene, rng, (spot,))
    detector = SpotDetector()
    for du, dv in ((0.0, 0.0), (15.0, -12.0), (-25.0, 20.0)):
        found = detector.detect_roi(image, spot.u + du, spot.v + dv, size_px=2.0)
        assert found is not None
        assert math.hypot(found.u - spot.u, found.v - spot.v) < 0.3
    assert detector.detect_roi(image, spot.u + 100.0, spot.v, half_px=30) is None
    # Windows partly or wholly outside the image are clipped, not an error.
    assert detector.detect_roi(image, -10.0, -10.0) is None
    assert detector.detect_roi(image, 2000.0, 5.0) is None


# ---------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "image",
    [
        [[0, 1], [2, 3]],
        np.zeros((480, 640), np.float32),
        np.zeros((480, 640, 3), np.uint16),
        np.zeros(640, np.uint8),
        np.zeros((480, 640, 4), np.uint8),
        np.zeros((2, 480, 640, 3), np.uint8),
        np.zeros((0, 640), np.uint8),
        np.zeros((480, 0, 3), np.uint8),
    ],
)
def test_bad_images_are_rejected(image: object) -> None:
    detector = SpotDetector()
    for method in (detector.detect, detector.detect_full):
        with pytest.raises(ValueError, match="image"):
            method(image)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="image"):
        detector.detect_roi(image, 10.0, 10.0)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("channel", 3),
        ("channel", True),
        ("channel", 1.0),
        ("min_contrast", 0.0),
        ("min_contrast", float("nan")),
        ("min_contrast", "40"),
        ("min_size_px", -1.0),
        ("max_size_px", 0.5),  # below the default min_size_px
        ("max_elongation", 0.9),
        ("min_channel_excess", 1.0),
        ("roi_half_px", 3),
        ("roi_half_px", 10.5),
        ("max_candidates", 0),
    ],
)
def test_bad_options_are_rejected(name: str, value: object) -> None:
    with pytest.raises(ValueError, match=name):
        SpotDetector(**{name: value})  # type: ignore[arg-type]


def test_options_are_keyword_only() -> None:
    with pytest.raises(TypeError):
        SpotDetector(1)  # type: ignore[misc]


def test_bad_roi_arguments_are_rejected() -> None:
    image = np.zeros((48, 64), np.uint8)
    detector = SpotDetector()
    with pytest.raises(ValueError, match="u_px"):
        detector.detect_roi(image, float("nan"), 3.0)
    with pytest.raises(ValueError, match="v_px"):
        detector.detect_roi(image, 3.0, "3")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="half_px"):
        detector.detect_roi(image, 3.0, 3.0, half_px=2)
    with pytest.raises(ValueError, match="size_px"):
        detector.detect_roi(image, 3.0, 3.0, size_px=-1.0)


def test_spot_is_a_frozen_value() -> None:
    spot = Spot(u=1.0, v=2.0, size_px=1.5, confidence=0.9, peak=100.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        spot.u = 3.0  # type: ignore[misc]
    assert spot.sigma_major_px == 0.0  # default covariance
    assert Spot(1.0, 2.0, 2.0, 1.0, 50.0, cov_px2=(4.0, 0.0, 1.0)).sigma_major_px == 2.0


def test_spot_next_to_an_instrument_is_measured() -> None:
    """An instrument (lit, but far darker than tissue) over part of the window border is
    left out of the background plane: a spot next to it, partly hidden by it, is measured.
    A black region (outside the aperture) still is not (test above)."""
    rng = np.random.default_rng(12)
    scene = sp.make_scene(rng, black=False)
    detector = SpotDetector()
    for u in (391.0, 392.5, 394.0):  # the edge 6-9 px away, beyond the saturated core
        spot = sp.SpotSpec(u, 300.0, 2.5, 2.5, 0.0, 300.0)
        image = sp.render(scene, rng, (spot,)).astype(np.float32)
        image[:, 400:] *= 0.15  # the instrument beyond column 400 hides tissue and spot
        image = np.rint(image).astype(np.uint8)
        for mono in (False, True):
            frame = sp.to_gray(image) if mono else image
            found = detector.detect_full(frame)
            assert found is not None, (u, mono)
            assert math.hypot(found.u - spot.u, found.v - spot.v) < 0.3, (u, mono)
            tracked = detector.detect_roi(frame, u + 1.0, 300.5)
            assert tracked is not None and abs(tracked.u - found.u) < 0.05


def test_saturated_spot_merged_with_a_saturated_streak_is_measured() -> None:
    """A clipped streak touching a clipped spot merges with its plateau; the spot is measured
    without it (not lost, not pulled towards it), less confidently than alone."""
    rng = np.random.default_rng(23)
    scene = sp.make_scene(rng, black=False)
    detector = SpotDetector()
    errors = []
    for k, angle in enumerate(np.linspace(0.0, 2.0 * math.pi, 8, endpoint=False)):
        u, v = 300.3 + 7 * k, 240.6 - 3 * k
        clean = sp._clean(scene, True).copy()
        sp.add_spot(clean, sp.SpotSpec(u, v, 3.0, 3.0, 0.0, 500.0))  # plateau radius ~5 px
        streak = np.zeros_like(clean)
        # 24 px long, 2.4 px wide, pointing away from the spot, its end inside the plateau.
        end_u, end_v = u + 15.5 * math.cos(angle), v + 15.5 * math.sin(angle)
        cv2.ellipse(streak, (round(end_u * 16), round(end_v * 16)), (12 * 16, round(1.2 * 16)),
                    math.degrees(angle), 0, 360, 400.0, -1, cv2.LINE_AA, 4)
        streak = cv2.GaussianBlur(streak, (0, 0), 0.6)

        def sensed(img: np.ndarray) -> np.ndarray:
            noise = scene.noise_sigma * rng.standard_normal(img.shape, dtype=np.float32)
            return sp._quantise(img + noise)

        merged = sensed(clean + streak)
        _, labels = cv2.connectedComponents((merged >= 250).astype(np.uint8))
        assert labels[round(v), round(u)] == labels[round(end_v), round(end_u)]  # one plateau
        found = detector.detect_full(merged)
        assert found is not None, math.degrees(angle)
        errors.append(math.hypot(found.u - u, found.v - v))
        assert found.confidence < detector.detect_full(sensed(clean)).confidence
    assert max(errors) < 0.2 and float(np.median(errors)) < 0.1, errors


def test_spot_partly_on_an_instrument_is_not_pulled_off_it() -> None:
    """An instrument over the flank of a spot dims the pixels it covers; the spot's centre
    comes from the part left visible, not from a centroid leaning away from the edge."""
    rng = np.random.default_rng(31)
    scene = sp.make_scene(rng, black=False)
    detector = SpotDetector()
    errors = []
    for k, (amplitude, gap_sigmas) in enumerate(
            [(a, g) for a in (90.0, 400.0) for g in (1.3, 1.6, 2.0)]):
        u, v = 250.4 + 20 * k, 200.7 + 9 * k
        edge = round(u + gap_sigmas * 3.0)  # the instrument from this column on
        clean = sp._clean(scene, True).copy()
        sp.add_spot(clean, sp.SpotSpec(u, v, 3.0, 3.0, 0.0, amplitude))
        clean[:, edge:] *= 0.15
        noise = scene.noise_sigma * rng.standard_normal(clean.shape, dtype=np.float32)
        found = detector.detect_full(sp._quantise(clean + noise))
        assert found is not None, (amplitude, gap_sigmas)
        errors.append(math.hypot(found.u - u, found.v - v))
    assert max(errors) < 0.15, errors
