"""CalibrationHealth: the epipolar residual monitor, on exact spot projections of the Table II
rig (the calibration built from the true poses, so the residual is the injected error)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from servo.calhealth import CalibrationHealth
from servo.calibration import Calibration, CameraCalibration, fundamental_from_pose


@pytest.fixture(scope="module")
def true_calibration(rig):
    cams = {c: CameraCalibration(F=fundamental_from_pose(rig.c_T_m(c)), K=rig.cameras[c].K,
                                 c_R_m=rig.c_R_m(c), residual_rms_px=0.0, residual_max_px=0.0,
                                 n_points=48, n_inliers=48) for c in rig.cameras}
    return Calibration(cams)


@pytest.fixture(scope="module")
def pairs(rig):
    """(m_z, uv_left, uv_right) exact, over the workspace."""
    rng = np.random.default_rng(7)
    out = []
    while len(out) < 400:
        z = rig.steering.beam_direction(rng.uniform(-0.06, 0.06, 2))
        _, v = rig.spot_views(z)
        if v["left"].visible and v["right"].visible:
            out.append((z, v["left"].uv_px, v["right"].uv_px))
    return out


def _across_line_px(rig, cal, camera, pairs, shift_px):
    """Image shift (2,) of ``shift_px`` across the epipolar line through the image centre (a
    shift along the line leaves every residual at zero)."""
    z, uvl, uvr = pairs[0]
    F, K = cal.F(camera), cal.cameras[camera].K
    line = z @ F @ np.linalg.inv(K)
    return shift_px * line[:2] / np.linalg.norm(line[:2])


def test_noise_of_0p1_px_stays_ok(true_calibration, pairs):
    rng = np.random.default_rng(1)
    h = CalibrationHealth(true_calibration)
    for z, ul, ur in pairs:
        h.update(z, ul + rng.normal(0, 0.1, 2), ur + rng.normal(0, 0.1, 2))
        assert h.ok
    assert h.residual_px < 0.15
    assert h.message.startswith("calibration ok")


def test_a_bumped_camera_is_reported_then_cleared_with_hysteresis(rig, true_calibration, pairs):
    rng = np.random.default_rng(2)
    h = CalibrationHealth(true_calibration, limit_px=2.0, window=25)
    bump = _across_line_px(rig, true_calibration, "right", pairs, 4.0)
    it = iter(pairs)

    def step(shift=None):
        shift = np.zeros(2) if shift is None else shift
        z, ul, ur = next(it)
        h.update(z, ul + rng.normal(0, 0.1, 2), ur + shift + rng.normal(0, 0.1, 2))

    for _ in range(50):
        step()
    assert h.ok
    flipped = None
    for k in range(50):  # the right camera is bumped by 4 px across its epipolar lines
        step(bump)
        if flipped is None and not h.ok:
            flipped = k + 1
    assert flipped is not None and flipped <= 13  # a median over 25: at most 13 pairs
    assert h.residual_px > 3.0
    assert h.worst_camera == "right"
    assert h.message.startswith("calibration drifted: epipolar residual ")
    assert "> 2.0 px" in h.message and "recalibrate" in h.message and "'right'" in h.message
    for _ in range(5):  # back in place: a few good pairs are not enough (median, hysteresis)
        step()
    assert not h.ok
    for _ in range(25):
        step()
    assert h.ok and h.residual_px < 0.2


def test_hysteresis_between_clear_and_limit(rig, true_calibration, pairs):
    """A residual of 1.7 px (between clear 1.5 and limit 2.0) keeps the state it finds."""
    h = CalibrationHealth(true_calibration, limit_px=2.0, clear_px=1.5, window=9, min_pairs=3)
    mid = _across_line_px(rig, true_calibration, "left", pairs, 1.7)
    big = _across_line_px(rig, true_calibration, "left", pairs, 5.0)
    for z, ul, ur in pairs[:30]:
        h.update(z, ul + mid, ur)
    assert h.ok and 1.5 < h.residual_px < 2.0
    for z, ul, ur in pairs[30:60]:
        h.update(z, ul + big, ur)
    assert not h.ok
    for z, ul, ur in pairs[60:120]:
        h.update(z, ul + mid, ur)
    assert not h.ok and 1.5 < h.residual_px < 2.0
    h.reset()
    assert h.ok and h.residual_px is None and h.n_pairs == 0


def test_incomplete_pairs_are_skipped_and_few_pairs_give_no_verdict(rig, true_calibration,
                                                                    pairs):
    h = CalibrationHealth(true_calibration, min_pairs=5)
    assert h.ok and h.residual_px is None and "no spot pairs" in h.message
    big = _across_line_px(rig, true_calibration, "left", pairs, 6.0)
    for z, ul, _ in pairs[:10]:
        h.update(z, ul + big, None)
    assert h.n_pairs == 0 and h.ok
    for z, ul, ur in pairs[:4]:
        h.update(z, ul + big, ur)
    assert h.ok and h.residual_px > 5.0  # 4 pairs < min_pairs: no verdict yet
    h.update(*pairs[4][:1], pairs[4][1] + big, pairs[4][2])
    assert not h.ok


def test_to_json(true_calibration, pairs):
    h = CalibrationHealth(true_calibration)
    for z, ul, ur in pairs[:10]:
        h.update(z, ul, ur)
    d = json.loads(json.dumps(h.to_json()))
    assert d["ok"] is True and d["n_pairs"] == 10 and d["limit_px"] == 2.0
    assert set(d["per_camera_px"]) == {"left", "right"} and d["residual_px"] < 1e-3
    assert d["message"] == h.message


def test_a_mono_calibration_needs_only_its_camera(true_calibration, pairs):
    mono = Calibration({"left": true_calibration.cameras["left"]})
    h = CalibrationHealth(mono)
    for z, ul, _ in pairs[:10]:
        h.update(z, ul)
    assert h.n_pairs == 10 and h.cameras == ["left"]


@pytest.mark.parametrize(("kw", "match"), [
    ({"limit_px": 0.0}, "limit_px"), ({"clear_px": 3.0}, "clear_px"),
    ({"window": 0}, "window"), ({"min_pairs": 30}, "min_pairs"),
])
def test_bad_options_are_named(true_calibration, kw, match):
    with pytest.raises(ValueError, match=match):
        CalibrationHealth(true_calibration, **kw)


def test_bad_updates_are_named(true_calibration, pairs):
    h = CalibrationHealth(true_calibration)
    z, ul, ur = pairs[0]
    with pytest.raises(ValueError, match="m_z"):
        h.update(np.zeros(3), ul, ur)
    with pytest.raises(ValueError, match="uv_right"):
        h.update(z, ul, np.array([np.nan, 1.0]))
    with pytest.raises(ValueError, match="uv_left"):
        h.update(z, np.zeros(3), ur)
    with pytest.raises(ValueError, match="calibration"):
        CalibrationHealth(None)
