"""Metric stereo (servo.stereo) against the ray-traced simulated bench: the triangulated
spot is the virtual spot D X (eq. 15) in the left camera frame, in mm."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from servo.calibration import Calibration
from servo.geometry import transform_points
from servo.sim import SimulatedBench
from servo.stereo import MetricStereo, TissuePlane, metric_stereo_from_scan


@pytest.fixture(scope="module")
def cal():
    return SimulatedBench(render=None).calibrate()


def _truth(q):
    """(left-frame virtual spot (3,) mm, pixels per camera) with the mirror at ``q``."""
    bench = SimulatedBench(render=None, initial_rad=tuple(q))
    trace, views = bench.truth()
    assert all(v.visible for v in views.values())
    l_X = transform_points(bench.rig.cameras["left"].c_T_w, trace.virtual_spot_mm)
    return l_X, {c: v.uv_px for c, v in views.items()}


def _scan(noise_px=0.0, seed=0):
    """A calibration-like scan: 4x4 directions at target offsets -4, 0, 4 mm."""
    rng = np.random.default_rng(seed)
    pl, pr, off = [], [], []
    for offset in (-4.0, 0.0, 4.0):
        bench = SimulatedBench(render=None)
        bench.move_tissue_mm(offset)
        for a in np.linspace(-0.05, 0.05, 4):
            for b in np.linspace(-0.05, 0.05, 4):
                bench.driver.command_angles(np.array([a, b]))
                bench.settle()
                s = bench.ideal_spots()
                if s["left"] is None or s["right"] is None:
                    continue
                pl.append(s["left"] + rng.normal(0, noise_px, 2))
                pr.append(s["right"] + rng.normal(0, noise_px, 2))
                off.append(offset)
    return np.array(pl), np.array(pr), np.array(off)


def test_calibration_gives_the_true_baseline_and_points(cal):
    st = cal.stereo
    assert st is not None
    rig = SimulatedBench(render=None).rig
    true_baseline = np.linalg.norm(rig.cameras["left"].centre_mm - rig.cameras["right"].centre_mm)
    assert st.baseline_mm == pytest.approx(true_baseline, rel=1e-6)
    rng = np.random.default_rng(3)
    for q in rng.uniform(-0.04, 0.04, (10, 2)):
        l_X, uv = _truth(q)
        np.testing.assert_allclose(st.triangulate_mm(uv["left"], uv["right"]), l_X, atol=1e-6)
        # mono: the left ray met with the tissue plane (the simulated tissue is that plane)
        np.testing.assert_allclose(st.on_tissue_mm(uv["left"]), l_X, atol=1e-6)


def test_noisy_scan_keeps_lengths_within_two_percent():
    """Detection noise of 0.05 px on the scan (the rendered bench's detector is better):
    lengths on the tissue within 2 % (0.02 px: 0.8 %, 0.1 px: 4 % over five seeds)."""
    pl, pr, off = _scan(noise_px=0.05, seed=7)
    K = SimulatedBench(render=None).intrinsics("left")
    st = metric_stereo_from_scan(K, K, pl, pr, off)
    rng = np.random.default_rng(4)
    truth, est = [], []
    for q in rng.uniform(-0.045, 0.045, (12, 2)):
        l_X, uv = _truth(q)
        truth.append(l_X)
        est.append(st.triangulate_mm(uv["left"], uv["right"]))
    T, E = np.array(truth), np.array(est)
    dT = np.linalg.norm(T[:, None] - T[None], axis=-1)
    dE = np.linalg.norm(E[:, None] - E[None], axis=-1)
    far = dT > 2.0
    assert np.max(np.abs(dE - dT)[far] / dT[far]) < 0.02


def test_tissue_plane_and_homographies_against_opencv_projection(cal):
    st = cal.stereo
    t = st.tissue
    assert abs(np.linalg.norm(t.e1) - 1) < 1e-12 and abs(t.e1 @ t.e2) < 1e-12
    assert abs(t.normal @ t.origin_mm) > 0.5 * np.linalg.norm(t.origin_mm)  # not edge-on
    l_X, uv = _truth((0.01, -0.02))
    p2 = t.to_2d(l_X)
    np.testing.assert_allclose(t.from_2d(p2), l_X, atol=1e-6)  # l_X lies on the plane
    for cam in ("left", "right"):
        K = st.K_left if cam == "left" else st.K_right
        Rt = np.linalg.solve(K, st.projection(cam))  # [R | t] of the camera
        rvec, _ = cv2.Rodrigues(Rt[:, :3])
        ref, _ = cv2.projectPoints(l_X.reshape(1, 3), rvec, Rt[:, 3], K, None)
        h = st.tissue2image(cam) @ np.r_[p2, 1.0]
        np.testing.assert_allclose(h[:2] / h[2], ref.reshape(2), atol=1e-6)
        np.testing.assert_allclose(h[:2] / h[2], uv[cam], atol=1e-6)


def test_json_round_trip_and_files_without_stereo(cal, tmp_path):
    path = tmp_path / "cal.json"
    cal.save(path)
    back = Calibration.load(path)
    assert isinstance(back.stereo, MetricStereo)
    np.testing.assert_allclose(back.stereo.r_t_l_mm, cal.stereo.r_t_l_mm)
    data = cal.to_json()
    del data["stereo"]
    assert Calibration.from_json(data).stereo is None
    data["stereo"] = {"K_left": [[1]]}
    with pytest.raises(ValueError, match="metric stereo"):
        Calibration.from_json(data)


def test_bad_scans_are_refused():
    pl, pr, off = _scan()
    K = np.diag([1100.0, 1100.0, 1.0])
    with pytest.raises(ValueError, match="offsets_mm"):
        metric_stereo_from_scan(K, K, pl, pr, np.zeros(len(pl)))
    with pytest.raises(ValueError, match="same length"):
        metric_stereo_from_scan(K, K, pl, pr[:-1], off)
    with pytest.raises(ValueError, match="at least 8"):
        metric_stereo_from_scan(K, K, pl[::10], pr[::10], off[::10])
    with pytest.raises(ValueError, match="at least 3"):
        TissuePlane.fit(np.zeros((2, 3)))


def test_image_scale_against_ray_tracing(cal):
    """px_per_mm at a pixel = the square root of the image area of 1 mm^2 of tissue there,
    measured by ray tracing the beam to nearby tissue points."""
    st = cal.stereo
    l_X, uv = _truth((0.0, 0.0))
    rig = SimulatedBench(render=None).rig
    t = st.tissue
    w_T_l = np.linalg.inv(rig.cameras["left"].c_T_w)
    for cam in ("left", "right"):
        c_T_w = rig.cameras[cam].c_T_w
        K = rig.cameras[cam].K

        def pix(p2, c_T_w=c_T_w, K=K):
            w_X = transform_points(w_T_l, t.from_2d(np.asarray(p2, float)))
            c_X = transform_points(c_T_w, w_X)
            return (K @ c_X)[:2] / c_X[2]

        p0 = t.to_2d(l_X)
        d = 0.05
        ju = (pix(p0 + [d, 0]) - pix(p0 - [d, 0])) / (2 * d)
        jv = (pix(p0 + [0, d]) - pix(p0 - [0, d])) / (2 * d)
        truth = np.sqrt(abs(np.linalg.det(np.column_stack([ju, jv]))))
        assert st.px_per_mm(cam, uv[cam]) == pytest.approx(truth, rel=1e-4)
        np.testing.assert_allclose(st.image2tissue_mm(cam, uv[cam]), p0, atol=1e-6)


def test_path_in_mm_per_s_runs_at_that_speed_on_the_tissue(cal):
    """A stereo path given at 10 mm/s: its desired spot moves 10 mm/s on the tissue (the
    desired pixels triangulated) in the cruise, whatever the image scale of each part."""
    from servo.goals import PathGoal
    from servo.planning import PlanningOptions, TargetPlanner
    from servo.timing import MirrorLimits

    bench = SimulatedBench(render=None)
    size = {c: (cam.width_px, cam.height_px) for c, cam in bench.rig.cameras.items()}
    planner = TargetPlanner(cal, image_size_px=size, kinematics=bench.rig.steering,
                            angle_limit_rad=0.1, zone_violation=lambda p: None,
                            options=PlanningOptions(),
                            path_limits=MirrorLimits(max_speed_px_s=2000.0,
                                                     accel_px_s2=2e4, period_s=0.002))
    q = [(-0.03, -0.02), (0.03, 0.0), (0.0, 0.03)]  # a bent path across the field
    paths = {c: np.array([_truth(qq)[1][c] for qq in q]) for c in ("left", "right")}
    goal = planner.path_goals("left", paths, 100.0, mode="stereo", speed_mm_s=10.0)[-1]
    inner = goal.inner
    assert isinstance(inner, PathGoal)
    ts = np.linspace(0.2 * inner.duration_s, 0.8 * inner.duration_s, 200)
    pts = []
    for t in ts:
        dsr = inner.desired(float(t), {})
        pts.append(cal.stereo.triangulate_mm(dsr["left"], dsr["right"]))
    pts = np.array(pts)
    v = np.linalg.norm(np.diff(pts, axis=0), axis=1) / np.diff(ts)
    slow = v < 9.0  # the corner's slow-down
    assert np.median(v[~slow]) == pytest.approx(10.0, rel=0.01)
    assert np.max(v) < 10.0 * 1.02
