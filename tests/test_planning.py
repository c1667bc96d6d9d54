"""servo.planning without a console, threads or HTTP: rendered frames of the simulated
bench, its weak calibration, and the planner's checks and refusals."""

from __future__ import annotations

import numpy as np
import pytest

from servo.planning import PlanningError, PlanningOptions, TargetPlanner
from servo.sim import SimulatedBench
from servo.zones import ZoneSet

CLICK = (300.0, 220.0)  # shows tissue in both images of the Table II bench


@pytest.fixture(scope="module")
def bench():
    return SimulatedBench()


@pytest.fixture(scope="module")
def calibration(bench):
    return bench.calibrate()


@pytest.fixture(scope="module")
def frames(bench, calibration):
    return {c: f.image for c, f in bench.cameras.grab().items()}


def _zone_checker(zones: ZoneSet):
    def check(pixels):
        pts = {c: np.asarray(p, float).reshape(-1, 2) for c, p in pixels.items()}
        hit = zones.crossing(pts)
        return None if hit is None else (*hit, "")
    return check


def _planner(bench, calibration, *, zones: ZoneSet | None = None, angle_limit_rad=None,
             **options) -> TargetPlanner:
    size = {c: (cam.width_px, cam.height_px) for c, cam in bench.rig.cameras.items()}
    limit = bench.driver.config.angle_limit_rad if angle_limit_rad is None else angle_limit_rad
    return TargetPlanner(calibration, image_size_px=size, kinematics=bench.rig.steering,
                         angle_limit_rad=limit, zone_violation=_zone_checker(zones or ZoneSet()),
                         options=PlanningOptions(**options))


def _refused(fn, kind: str, *words: str) -> PlanningError:
    with pytest.raises(PlanningError) as exc:
        fn()
    assert exc.value.kind == kind, exc.value.reason
    for w in words:
        assert w in exc.value.reason, exc.value.reason
    return exc.value


def _epipolar_distance_px(F: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Distance (px) of each right point to the epipolar line of its left point
    (``p_right^T F p_left = 0``)."""
    pl = np.column_stack([left, np.ones(len(left))])
    pr = np.column_stack([right, np.ones(len(right))])
    lines = pl @ F.T
    return np.abs(np.sum(lines * pr, axis=1)) / np.hypot(lines[:, 0], lines[:, 1])


def test_a_click_is_matched_on_its_epipolar_line(bench, calibration, frames):
    p = _planner(bench, calibration)
    pixels, goal = p.plan_target("left", *CLICK, frames, mode="stereo")
    assert set(pixels) == {"left", "right"}
    np.testing.assert_allclose(pixels["left"], CLICK)
    d = _epipolar_distance_px(calibration.F_left_right, pixels["left"][None],
                              pixels["right"][None])
    assert d[0] < 1.0, d
    assert goal.lead == "left" and goal.follower == "right"
    mono, _ = p.plan_target("left", *CLICK, frames, mode="mono")
    assert set(mono) == {"left"}


def test_outside_the_image_is_invalid(bench, calibration, frames):
    p = _planner(bench, calibration)
    _refused(lambda: p.plan_target("left", 3000.0, 220.0, frames, mode="stereo"), "invalid",
             "outside")
    _refused(lambda: p.plan_targets("left", [[300, 220], [-5, 10]], frames, mode="stereo"),
             "invalid", "point 1", "outside")
    _refused(lambda: p.validate_points("left", [[1.0, np.nan]]), "invalid", "finite")


def test_a_camera_not_in_the_mode_is_refused(bench, calibration, frames):
    p = _planner(bench, calibration)
    _refused(lambda: p.plan_target("right", *CLICK, frames, mode="mono"), "refused",
             "not used in mono")


def test_not_visible_no_match_zone_and_unreachable_are_refused(bench, calibration, frames):
    p = _planner(bench, calibration)
    _refused(lambda: p.plan_target("left", 0.0, 0.0, frames, mode="stereo"), "refused",
             "not visible")
    noise = np.random.default_rng(0).integers(0, 255, frames["right"].shape, dtype=np.uint8)
    _refused(lambda: p.plan_target("left", *CLICK, {**frames, "right": noise}, mode="stereo"),
             "refused", "no stereo match")
    zones = ZoneSet()
    u, v = CLICK
    zones.add("left", [[u - 20, v - 20], [u + 20, v - 20], [u + 20, v + 20], [u - 20, v + 20]])
    in_zone = _planner(bench, calibration, zones=zones)
    _refused(lambda: in_zone.plan_target("left", u, v, frames, mode="stereo"), "refused",
             "no-fire zone")
    _refused(lambda: in_zone.plan_path("left", [[u - 60, v], [u + 60, v]], 50.0, frames,
                                       mode="mono"), "refused", "no-fire zone")
    tight = _planner(bench, calibration, angle_limit_rad=1e-4)
    _refused(lambda: tight.plan_target("left", u, v, frames, mode="stereo"), "refused",
             "not reachable")


def test_path_limits(bench, calibration, frames):
    p = _planner(bench, calibration, max_path_length_px=100.0)
    _refused(lambda: p.plan_path("left", [[250, 220], [350, 220], [350, 240]], 50.0, frames,
                                 mode="mono"), "invalid", "too long")
    _refused(lambda: p.plan_path("left", [[300, 220], [300, 220]], 50.0, frames, mode="mono"),
             "invalid", "zero length")
    _refused(lambda: p.plan_path("left", [[300, 220]], 50.0, frames, mode="mono"), "invalid",
             "at least 2 points")
    _refused(lambda: p.plan_path("left", [[290, 220], [310, 220]], 1e6, frames, mode="mono"),
             "invalid", "speed")
    _refused(lambda: p.speed_px_s(), "invalid", "exactly one")
    assert p.speed_px_s(speed_mm_s=2.0) == pytest.approx(2.0 * p.options.nominal_px_per_mm)
    assert p.speed_px_s(speed_px_s=40.0) == 40.0


def test_stereo_path_is_matched_and_epipolar_consistent(bench, calibration, frames):
    p = _planner(bench, calibration)
    drawn = [[270.0, 210.0], [330.0, 215.0], [340.0, 240.0]]
    paths, speed = p.plan_path("left", drawn, 60.0, frames, mode="stereo")
    assert speed == 60.0 and set(paths) == {"left", "right"}
    left, right = paths["left"], paths["right"]
    assert left.shape == right.shape and len(left) > 40  # resampled every 2 px
    np.testing.assert_allclose(left[0], drawn[0])
    steps = np.linalg.norm(np.diff(left, axis=0), axis=1)
    assert np.all(steps <= p.options.path_step_px + 1e-9)
    d = _epipolar_distance_px(calibration.F_left_right, left, right)
    assert np.max(d) < 1.0, np.max(d)
    goals = p.path_goals("left", paths, speed, mode="stereo")
    assert len(goals) == 2  # to the start, then along the path
    with pytest.raises(PlanningError) as err:  # faster than the mirror can follow
        p.path_goals("left", paths, 1e5, mode="stereo")
    assert err.value.kind == "invalid" and "speed_px_s" in err.value.reason
    np.testing.assert_allclose(goals[0].inner.pixels["right"], right[0])


@pytest.mark.parametrize("mode", ["stereo", "mono"])
@pytest.mark.parametrize("drawn", [
    [[260.0, 220.0], [380.0, 230.0], [390.0, 300.0], [280.0, 310.0]],  # a cornered path
    [[250.0 + 120.0 * t, 260.0 + 40.0 * np.sin(6.0 * t)] for t in np.linspace(0, 1, 25)],
], ids=["cornered", "wave"])
def test_a_paths_tissue_length_matches_ray_tracing(bench, calibration, frames, mode, drawn):
    """length_mm and mm/s speeds come from :meth:`TargetPlanner.tissue_mm`: checked against
    the beam hits on the tissue ray-traced for every vertex (tools.path_benchmark)."""
    from tools.path_benchmark import truth_for_path

    p = _planner(bench, calibration)
    paths, _ = p.plan_path("left", drawn, 100.0, frames, mode=mode)
    mm = p.tissue_mm(paths, lead="left")
    truth = truth_for_path(bench, paths["left"])
    assert truth is not None
    _, X_true, _ = truth

    def length(X):
        return float(np.sum(np.linalg.norm(np.diff(X, axis=0), axis=1)))

    rel = length(mm) / length(X_true) - 1.0
    assert abs(rel) < 0.01, f"length {length(mm):.3f} mm vs {length(X_true):.3f} mm true"
