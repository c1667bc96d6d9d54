"""Control laws: convergence from random starts, decay rate, straightness, independence from
the auxiliary mirror, and input validation."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from servo.calibration import Calibration, CameraCalibration, fundamental_from_pose
from servo.control import (
    AdaptiveMonoGeodesicLaw,
    MonoGeodesicLaw,
    MonoLinearLaw,
    StereoEpipolarLaw,
    StereoLinearLaw,
)
from servo.geometry import pixels2bearings, rotation_about_axis
from servo.sim import SimulatedBench
from servo.sim.rig import AuxMirror, table2_rig

from ._runs import closed_loop, random_move

RIG = table2_rig()
LAWS = [("mono", "geodesic"), ("mono", "linear"), ("stereo", "geodesic"), ("stereo", "linear")]
# Mono geodesic runs with both image models: the paper's rotation-only one and the adaptive.
CASES = [(*ml, "adaptive") for ml in LAWS] + [("mono", "geodesic", "rotation")]


def _true_calibration(rig):
    cams = {}
    for c in rig.cameras:
        cams[c] = CameraCalibration(fundamental_from_pose(rig.c_T_m(c)), rig.cameras[c].K,
                                    rig.c_R_m(c), 0.0, 0.0, 0, 0)
    return Calibration(cams)


TRUE_CAL = _true_calibration(RIG)


@pytest.mark.parametrize(("mode", "law", "jac"), CASES)
@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1))
def test_laws_converge_from_random_starts(mode, law, jac, seed):
    """Property: from any visible start to any visible target, the error ends < 0.05 px
    and decays exponentially at the gain (within 10 %)."""
    rng = np.random.default_rng(seed)
    q0, target = random_move(RIG, rng, min_px=40.0)
    tel, summary, _ = closed_loop(RIG, TRUE_CAL, q0, target, mode=mode, law=law,
                                  mono_jacobian=jac)
    assert summary["converged"]
    assert summary["final_error_px"] < 0.05
    assert summary["decay_rate_over_gain"] == pytest.approx(1.0, abs=0.10)


@pytest.mark.parametrize("law", ["geodesic", "linear"])
def test_stereo_image_trajectories_are_straight(law):
    """The paper's claim for the geodesic law: straight image paths (< 0.5 px) over
    150-260 px moves, in both images."""
    rng = np.random.default_rng(7)
    devs = []
    for _ in range(10):
        q0, target = random_move(RIG, rng, min_px=150.0, max_px=260.0)
        _, s, _ = closed_loop(RIG, TRUE_CAL, q0, target, mode="stereo", law=law, seconds=1.0)
        devs.append(max(s["max_line_deviation_px"].values()))
    assert max(devs) < 0.5, devs


def test_adaptive_mono_geodesic_trajectories_are_straight():
    """Mono: with the image Jacobian estimated on line the paths are straight (< 0.5 px)
    over 150-260 px moves; the paper's rotation-only model is measurably bent by the
    camera-pivot parallax (README: up to ~2.6 px)."""
    rng = np.random.default_rng(9)
    adaptive, rotation = [], []
    for _ in range(10):
        q0, target = random_move(RIG, rng, min_px=150.0, max_px=260.0)
        for jac, out in (("adaptive", adaptive), ("rotation", rotation)):
            _, s, _ = closed_loop(RIG, TRUE_CAL, q0, target, mode="mono", law="geodesic",
                                  seconds=1.0, mono_jacobian=jac)
            out.append(s["max_line_deviation_px"]["left"])
    assert max(adaptive) < 0.5, adaptive
    assert max(rotation) > 2 * max(adaptive)


def test_mono_geodesic_trajectory_is_straight_in_the_table2_scenario():
    from servo.simulate import GOAL_RAD, START_RAD

    target = SimulatedBench(RIG, render=None, initial_rad=GOAL_RAD).ideal_spots()
    _, s, _ = closed_loop(RIG, TRUE_CAL, np.array(START_RAD), target, mode="mono",
                          law="geodesic", mono_jacobian="rotation")
    assert s["move_px"]["left"] > 180
    assert s["max_line_deviation_px"]["left"] < 0.5


def test_geodesic_and_linear_trajectories_differ_measurably():
    """Same start and target: the two laws take different image paths (the difference is
    measured, and reported in the README)."""
    rng = np.random.default_rng(3)
    q0, target = random_move(RIG, rng, min_px=150.0, max_px=260.0)
    tel_g, _, _ = closed_loop(RIG, TRUE_CAL, q0, target, mode="mono", law="geodesic")
    tel_l, _, _ = closed_loop(RIG, TRUE_CAL, q0, target, mode="mono", law="linear")
    pg = np.array([t.spots["left"] for t in tel_g[:300]])
    pl = np.array([t.spots["left"] for t in tel_l[:300]])
    assert np.max(np.linalg.norm(pg - pl, axis=1)) > 0.05


def test_the_controller_ignores_the_aux_mirror_pose():
    """Move the auxiliary mirror after calibrating: the laws (built from F and m_z only)
    converge the same way with the old calibration (the paper's claim)."""
    rng = np.random.default_rng(11)
    moved = copy.copy(RIG)
    n = rotation_about_axis(np.array([0.2, 1.0, 0.1]), np.radians(2.0)) @ RIG.aux.normal
    moved.aux = AuxMirror(RIG.aux.centre_mm + [0.3, 0.2, 0.8], n, RIG.aux.axis_s)
    for mode, law in LAWS:
        q0, target = random_move(moved, rng, min_px=80.0)
        _, s, _ = closed_loop(moved, TRUE_CAL, q0, target, mode=mode, law=law)
        assert s["converged"] and s["final_error_px"] < 0.05
        assert s["decay_rate_over_gain"] == pytest.approx(1.0, abs=0.10)


def test_law_inputs_do_not_involve_the_aux_mirror():
    """Same bearings and beam direction -> same omega, whatever the mirror: the laws take no
    mirror argument, and the F they use depends only on camera and steering-mirror poses."""
    moved = copy.copy(RIG)
    moved.aux = AuxMirror(RIG.aux.centre_mm + [0, 0, 3.0], RIG.aux.normal, RIG.aux.axis_s)
    for c in RIG.cameras:
        np.testing.assert_allclose(fundamental_from_pose(moved.c_T_m(c)),
                                   fundamental_from_pose(RIG.c_T_m(c)))


def test_printed_eq30_does_not_converge():
    """Erratum check: omega = -lambda e_geo x z (eq. 30 as printed) leaves the error where it
    was; our law reduces it."""
    K = RIG.cameras["left"].K
    bench = SimulatedBench(RIG, render=None, initial_rad=(0.03, -0.03))
    target = SimulatedBench(RIG, render=None, initial_rad=(-0.02, 0.02)).ideal_spots()
    xs = pixels2bearings(K, target["left"])
    e0 = np.linalg.norm(bench.ideal_spots()["left"] - target["left"])
    for _ in range(500):
        x = pixels2bearings(K, bench.ideal_spots()["left"])
        z = bench.m_z()
        w = -10.0 * np.cross(np.cross(x, xs), z)
        q = bench.driver.command_rad
        bench.driver.command_angles(q + RIG.steering.rates_from_omega(w, q) * 0.002)
        bench.advance(0.002)
    e1 = np.linalg.norm(bench.ideal_spots()["left"] - target["left"])
    assert e1 > 0.5 * e0


def test_mono_law_omega_is_orthogonal_to_the_beam_and_along_the_geodesic_axis():
    law = MonoGeodesicLaw(5.0)
    x = np.array([0.1, 0.0, 1.0])
    xs = np.array([0.0, 0.1, 1.0])
    z = np.array([0.0, 0.0, 1.0])
    w = law.omega(x, xs, z)
    assert abs(w @ z) < 1e-12
    e = np.cross(x / np.linalg.norm(x), xs / np.linalg.norm(xs))
    np.testing.assert_allclose(w, 5.0 * (e - (e @ z) * z))


def test_stereo_law_satisfies_its_epipolar_equations():
    """omega solves omega.(z x F x) = -z^T F x_dot for both cameras, and omega.z = 0."""
    rng = np.random.default_rng(5)
    FL, FR = TRUE_CAL.F("left"), TRUE_CAL.F("right")
    law = StereoEpipolarLaw(FL, FR, 3.0)
    for _ in range(20):
        q = rng.uniform(-0.05, 0.05, 2)
        z = RIG.steering.beam_direction(q)
        _, v = RIG.spot_views(z)
        xl = pixels2bearings(RIG.cameras["left"].K, v["left"].uv_px)
        xr = pixels2bearings(RIG.cameras["right"].K, v["right"].uv_px)
        xls = xl + rng.normal(0, 0.01, 3)
        xrs = xr + rng.normal(0, 0.01, 3)
        w = law.omega(xl, xr, xls, xrs, z)
        assert abs(w @ z) < 1e-12
        for F, x, xs in ((FL, xl, xls), (FR, xr, xrs)):
            xs = xs / np.linalg.norm(xs)
            xdot = -3.0 * (x - (x @ xs) * xs)
            assert w @ np.cross(z, F @ x) == pytest.approx(-(z @ F @ xdot), abs=1e-12)


def test_stereo_law_reports_degenerate_geometry():
    F = np.array([[0, -1.0, 0], [1.0, 0, 0], [0, 0, 0]])
    law = StereoEpipolarLaw(F, F, 1.0)
    x = np.array([0.1, 0.0, 1.0])
    with pytest.raises(ValueError, match="degenerate"):
        law.omega(x, x, x, x, np.array([0.0, 0.0, 1.0]))


GOOD = np.array([0.0, 0.0, 1.0])


@pytest.mark.parametrize("cls", [MonoGeodesicLaw, MonoLinearLaw, AdaptiveMonoGeodesicLaw])
@pytest.mark.parametrize(
    ("arg", "value"),
    [("x", [0, 0]), ("x", [0, 0, 0]), ("x", [np.nan, 0, 1]), ("x_star", [np.inf, 0, 1]),
     ("x_star", [[1, 2, 3]]), ("m_z", [0, 0, 0]), ("m_z", "abc")],
)
def test_mono_laws_name_the_bad_argument(cls, arg, value):
    law = cls(1.0)
    kwargs = {"x": GOOD, "x_star": GOOD, "m_z": GOOD, arg: value}
    with pytest.raises(ValueError, match=arg):
        law.omega(**kwargs)


@pytest.mark.parametrize("cls", [StereoEpipolarLaw, StereoLinearLaw])
@pytest.mark.parametrize("arg", ["x_left", "x_right", "x_left_star", "x_right_star", "m_z"])
@pytest.mark.parametrize("value", [[0, 0, 0], [1, np.nan, 1], [1, 2]])
def test_stereo_laws_name_the_bad_argument(cls, arg, value):
    law = cls(TRUE_CAL.F("left"), TRUE_CAL.F("right"), 1.0)
    kwargs = dict.fromkeys(["x_left", "x_right", "x_left_star", "x_right_star", "m_z"], GOOD)
    kwargs[arg] = value
    with pytest.raises(ValueError, match=arg):
        law.omega(**kwargs)


@pytest.mark.parametrize("gain", [0.0, -1.0, np.nan, np.inf, "fast"])
def test_bad_gain_is_rejected(gain):
    with pytest.raises(ValueError, match="gain"):
        MonoGeodesicLaw(gain)
    with pytest.raises(ValueError, match="gain"):
        StereoEpipolarLaw(np.eye(3), np.eye(3), gain)


def test_bad_matrices_are_rejected():
    with pytest.raises(ValueError, match="F_left"):
        StereoEpipolarLaw(np.eye(2), np.eye(3), 1.0)
    with pytest.raises(ValueError, match="F_right"):
        StereoEpipolarLaw(np.eye(3), np.full((3, 3), np.nan), 1.0)
    with pytest.raises(ValueError, match="c_R_m"):
        MonoGeodesicLaw(1.0, c_R_m=2 * np.eye(3))
