"""Weak calibration: F from detected spots, checked on held-out points and against the
ground-truth epipolar geometry."""

from __future__ import annotations

import numpy as np
import pytest

from servo.calibration import (
    Calibration,
    calibrate,
    epipolar_residuals_px,
    estimate_fundamental,
    fundamental_from_pose,
)
from servo.sim import SimulatedBench
from servo.sim.render import RenderConfig


@pytest.fixture(scope="module")
def rendered_bench():
    return SimulatedBench(render=RenderConfig(specular=True))


@pytest.fixture(scope="module")
def calibration(rendered_bench):
    return rendered_bench.calibrate()


def _held_out(bench, rng, n=60):
    """Random directions (not on the calibration grid) on the real tissue, detected in
    rendered images."""
    from servo.detect import SpotDetector

    zs, uvs = [], {c: [] for c in bench.camera_names}
    while len(zs) < n:
        q = rng.uniform(-0.06, 0.06, 2)
        bench.driver.command_angles(q)
        bench.settle()
        frames = {c: f.image for c, f in bench.cameras.grab().items()}
        spots = {c: SpotDetector().detect(frames[c]) for c in frames}
        if any(s is None for s in spots.values()):
            continue
        zs.append(bench.m_z())
        for c, s in spots.items():
            uvs[c].append((s.u, s.v))
    return np.array(zs), {c: np.array(v) for c, v in uvs.items()}


def test_held_out_epipolar_residuals_under_0p2_px(rendered_bench, calibration, rng):
    zs, uvs = _held_out(rendered_bench, rng)
    for c, cc in calibration.cameras.items():
        res = epipolar_residuals_px(cc.F, cc.K, zs, uvs[c])
        print(c, "held-out residual rms", np.sqrt(np.mean(res**2)), "max", res.max())
        assert np.sqrt(np.mean(res**2)) < 0.2
        assert np.percentile(res, 95) < 0.4


def test_estimate_matches_the_true_epipolar_geometry(rendered_bench, calibration, rng):
    """Independent check: epipolar lines of the estimate vs of F = [t]x R from the true
    poses, over the image."""
    rig = rendered_bench.rig
    for c, cc in calibration.cameras.items():
        F_true = fundamental_from_pose(rig.c_T_m(c))
        zs = np.array([rig.steering.beam_direction(rng.uniform(-0.06, 0.06, 2))
                       for _ in range(50)])
        # Points exactly on the true epipolar lines: project the true spots.
        uv = []
        for z in zs:
            _, v = rig.spot_views(z)
            uv.append(v[c].uv_px)
        uv = np.array(uv)
        assert np.max(epipolar_residuals_px(F_true, cc.K, zs, uv)) < 1e-6
        assert np.sqrt(np.mean(epipolar_residuals_px(cc.F, cc.K, zs, uv) ** 2)) < 0.15


def test_rotation_estimate_is_close_to_the_truth(rendered_bench, calibration):
    for c, cc in calibration.cameras.items():
        R_err = cc.c_R_m @ rendered_bench.rig.c_R_m(c).T
        angle = np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)))
        assert angle < 0.5


def test_left_right_fundamental_matches_ground_truth(rendered_bench, calibration, rng):
    rig = rendered_bench.rig
    d = []
    for _ in range(40):
        _, v = rig.spot_views(rig.steering.beam_direction(rng.uniform(-0.06, 0.06, 2)))
        pl = np.r_[v["left"].uv_px, 1.0]
        pr = np.r_[v["right"].uv_px, 1.0]
        line = calibration.F_left_right @ pl
        d.append(abs(pr @ line) / np.hypot(line[0], line[1]))
    assert np.sqrt(np.mean(np.square(d))) < 0.2


def test_save_and_load_round_trip(calibration, tmp_path):
    p = tmp_path / "cal.json"
    calibration.save(p)
    back = Calibration.load(p)
    for c in calibration.cameras:
        np.testing.assert_allclose(back.F(c), calibration.F(c))
        assert back.cameras[c].residual_rms_px == calibration.cameras[c].residual_rms_px
    np.testing.assert_allclose(back.F_left_right, calibration.F_left_right)


def test_load_rejects_foreign_json(tmp_path):
    p = tmp_path / "x.json"
    p.write_text('{"hello": 1}')
    with pytest.raises(ValueError, match="format"):
        Calibration.load(p)


def test_a_single_depth_is_refused():
    """A planar target is a critical surface for F: at least two depths are required."""
    with pytest.raises(ValueError, match="two distinct depths"):
        calibrate(lambda q, o: (None, {}), {"left": np.eye(3)}, target_offsets_mm=(0.0,))


def test_too_few_directions_are_refused():
    with pytest.raises(ValueError, match="K >= 12"):
        calibrate(lambda q, o: (None, {}), {"left": np.eye(3)}, angles_rad=np.zeros((5, 2)))


def test_estimator_rejects_bad_shapes():
    with pytest.raises(ValueError, match="m_z"):
        estimate_fundamental(np.zeros((10, 2)), np.zeros((10, 2)), np.eye(3))
    with pytest.raises(ValueError, match="at least 8"):
        estimate_fundamental(np.ones((5, 3)), np.zeros((5, 2)), np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        estimate_fundamental(np.full((9, 3), np.nan), np.zeros((9, 2)), np.eye(3))


def test_outliers_are_rejected_by_ransac(rendered_bench, rng):
    """Two wrong detections among the correspondences do not spoil F."""
    rig = rendered_bench.rig
    K = rig.cameras["left"].K
    zs, uv = [], []
    for off in (-4.0, 0.0, 4.0):
        import copy

        r2 = copy.copy(rig)
        r2.tissue = rig.tissue.shifted(off)
        for _ in range(16):
            z = rig.steering.beam_direction(rng.uniform(-0.06, 0.06, 2))
            _, v = r2.spot_views(z)
            if v["left"].visible:
                zs.append(z)
                uv.append(v["left"].uv_px + rng.normal(0, 0.05, 2))
    uv = np.array(uv)
    uv[3] += [25.0, -10.0]
    uv[17] += [-30.0, 12.0]
    F, inliers = estimate_fundamental(np.array(zs), uv, K)
    assert not inliers[3] and not inliers[17]
    assert inliers.sum() >= len(uv) - 4
