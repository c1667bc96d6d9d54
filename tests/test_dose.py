"""Fluence on the tissue against analytic cases, and the fluence limit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from servo.dose import FluenceMap, SpotModel, TissueFrame

P, D = 2.0, 0.5  # W, mm
AREA_CM2 = math.pi * (D / 2) ** 2 / 100.0


def test_spot_held_still_gives_power_time_over_area():
    fm = FluenceMap(SpotModel(P, D), cell_mm=0.02)
    for _ in range(500):  # 1 s in 2 ms periods
        fm.deposit((0.0, 0.0), 0.002)
    assert fm.at((0.0, 0.0)) == pytest.approx(P * 1.0 / AREA_CM2, rel=1e-9)
    assert fm.at((0.1, -0.15)) == pytest.approx(P / AREA_CM2, rel=1e-9)  # inside
    assert fm.at((0.3, 0.0)) == 0.0  # outside the diameter
    total = fm.fluence_j_cm2.sum() * (0.02**2 / 100.0)
    assert total == pytest.approx(P * 1.0, rel=0.03)  # the disc of cells ~ the spot


def test_gaussian_spot_peak_and_energy():
    fm = FluenceMap(SpotModel(P, D, "gaussian"), cell_mm=0.01)
    fm.deposit((0.005, 0.005), 0.5)
    assert fm.peak_j_cm2() == pytest.approx(2 * P * 0.5 / AREA_CM2, rel=1e-3)
    total = fm.fluence_j_cm2.sum() * (0.01**2 / 100.0)
    assert total == pytest.approx(P * 0.5, rel=2e-3)


def test_line_scanned_at_speed_v_gives_power_over_v_d():
    v, dt = 10.0, 0.002  # mm/s, s
    fm = FluenceMap(SpotModel(P, D), cell_mm=0.01)
    x = -4.0
    prev = None
    while x <= 4.0:
        fm.deposit((x, 0.0), dt, from_mm=prev)
        prev = (x, 0.0)
        x += v * dt
    xs, ys = fm.centres_mm()
    col = np.argmin(np.abs(xs - 0.0))
    profile = fm.fluence_j_cm2[:, col]  # across the line, J/cm^2
    across = np.abs(ys) <= D / 2
    mean = profile[across].mean()
    assert mean == pytest.approx(P / (v * D) * 100.0, rel=0.02)  # J/mm^2 -> J/cm^2
    assert profile.max() == pytest.approx(4 * P / (math.pi * v * D) * 100.0, rel=0.02)
    per_length = profile.sum() * 0.01 / 100.0  # J/mm
    assert per_length == pytest.approx(P / v, rel=0.01)


def test_the_limit_stops_emission_at_the_limit():
    limit = 50.0
    fm = FluenceMap(SpotModel(P, D), cell_mm=0.02, max_fluence_j_cm2=limit)
    periods = 0
    while not fm.would_exceed((0.0, 0.0), 0.002):
        fm.deposit((0.0, 0.0), 0.002)
        periods += 1
        assert periods < 10_000
    step = P * 0.002 / AREA_CM2
    assert limit - step < fm.peak_j_cm2() <= limit
    assert periods == math.floor(limit / step)
    # elsewhere emission is still allowed, and without a limit never refused
    assert not fm.would_exceed((2.0, 2.0), 0.002)
    assert not FluenceMap(SpotModel(P, D)).would_exceed((0.0, 0.0), 100.0)


def test_tissue_frame_and_validation():
    tf = TissueFrame((1.0, 2.0, 3.0), (1.0, 0, 0), (0, 1.0, 0))
    assert tf.to_2d(np.array([2.0, 4.0, 9.0])) == pytest.approx([1.0, 2.0])
    with pytest.raises(ValueError, match="power_w"):
        SpotModel(-1.0, 0.5)
    with pytest.raises(ValueError, match="diameter_mm"):
        SpotModel(1.0, 0.0)
    with pytest.raises(ValueError, match="profile"):
        SpotModel(1.0, 0.5, "donut")
    with pytest.raises(ValueError, match="max_fluence"):
        FluenceMap(SpotModel(1.0, 0.5), max_fluence_j_cm2=-3.0)
    fm = FluenceMap(SpotModel(1.0, 0.5), size_mm=(2.0, 2.0), origin_mm=(-1.0, -1.0))
    fm.deposit((0.0, 0.0), 0.01)
    js = fm.to_json(stride=4)
    assert js["shape"] == [10, 10] and js["energy_j"] == pytest.approx(0.01)


# -- in the servo loop ------------------------------------------------------------------------
from servo.dose import DoseTracker  # noqa: E402
from servo.geometry import transform_points  # noqa: E402
from servo.sim import SimulatedBench  # noqa: E402

from .test_safety import converge_emitting, make_loop, spots_at  # noqa: E402


@pytest.fixture(scope="module")
def cal():
    return SimulatedBench(render=None).calibrate()


def _tracked_loop(cal, mode="stereo", limit=None, q0=(0.0, 0.0)):
    bench, loop = make_loop(cal, q0, mode=mode)
    loop.dose = DoseTracker(cal.stereo, SpotModel(P, D), max_fluence_j_cm2=limit)
    return bench, loop


def _true_tissue_mm(bench, stereo) -> np.ndarray:
    """The beam's true hit (ray-traced) in the dose map's tissue coordinates."""
    trace, _ = bench.truth()
    l_X = transform_points(bench.rig.cameras["left"].c_T_w, trace.virtual_spot_mm)
    return stereo.tissue.to_2d(l_X)


@pytest.mark.parametrize("mode", ["stereo", "mono"])
def test_loop_spot_held_still_deposits_power_time_over_area(cal, mode):
    bench, loop = _tracked_loop(cal, mode)
    op, _ = converge_emitting(loop, bench, {c: p for c, p in spots_at((0.01, -0.01)).items()
                                           if c in loop.config.cameras})
    loop.dose.clear()
    n = 500  # 1 s of emission in 2 ms periods
    for t in op.run(n):
        assert t.laser == "emitting", t
    s = loop.dose.summary()
    assert s["emitting_s"] == pytest.approx(1.0)
    assert s["energy_j"] == pytest.approx(P * 1.0)
    # Where the beam really is: P t / area (converged: it moved far less than a cell).
    where = _true_tissue_mm(bench, cal.stereo)
    np.testing.assert_allclose(loop.dose.last_mm, where, atol=0.005)
    assert loop.dose.map.at(where) == pytest.approx(P * 1.0 / AREA_CM2, rel=1e-3)
    cell_cm2 = loop.dose.map.cell_mm ** 2 / 100.0
    assert loop.dose.map.fluence_j_cm2.sum() * cell_cm2 == pytest.approx(P, rel=0.03)


def test_fluence_limit_stops_emission_there_and_not_elsewhere(cal):
    limit = 100.0  # J/cm^2: reached after limit * area / P = 0.098 s at one place
    bench, loop = _tracked_loop(cal, limit=limit)
    op, _ = converge_emitting(loop, bench, spots_at((0.0, 0.0)))
    loop.dose.clear()
    tels = op.run(200)
    stopped = [t for t in tels if t.laser != "emitting"]
    assert stopped, "the limit did not stop emission"
    first = tels.index(stopped[0])
    assert all(t.laser == "ready" for t in tels[first:]), "stays stopped at that place"
    # It looks 4 periods ahead (a late step keeps the laser on longer): it stops that early.
    rate = P / AREA_CM2  # J/cm^2 per s under the spot
    assert first * 0.002 == pytest.approx(limit / rate - 4 * 0.002, abs=0.003)
    assert loop.dose.map.peak_j_cm2() <= limit * (1 + 1e-9)
    assert loop.interlock.conditions.unmet() == ["under_fluence_limit"]
    assert loop.dose.summary()["limit_reached"] is True
    # 0.64 mm away (the spot is 0.5 mm wide), fresh tissue: it emits again, up to the limit.
    loop.set_target(spots_at((0.006, 0.0)))
    tels = op.run(1000)
    assert any(t.laser == "emitting" for t in tels)
    assert tels[-1].state == "converged" and tels[-1].laser == "ready"
    assert loop.dose.map.peak_j_cm2() <= limit * (1 + 1e-9)
    assert limit - 5 * 0.002 * rate < loop.dose.map.at(loop.dose.last_mm) <= limit


def test_limit_without_a_position_refuses_emission(cal):
    bench, loop = _tracked_loop(cal, limit=1e6)
    loop.dose.step(None, 0.0, emitted=False)
    assert loop.dose.blocks(0.002) is True
    loop.dose.set_limit(None)
    assert loop.dose.blocks(0.002) is False
    with pytest.raises(ValueError, match="max_fluence_j_cm2"):
        loop.dose.set_limit(-1.0)


def test_the_interval_a_stop_cut_short_is_counted(cal):
    """A stop between two steps: the laser emitted for (part of) that interval; it is
    counted whole (the safe side), and nothing after."""
    bench, loop = _tracked_loop(cal)
    op, _ = converge_emitting(loop, bench, spots_at((0.0, 0.01)))
    loop.dose.clear()
    n = 50
    op.run(n)
    loop.emergency_stop()
    tels = op.run(5)
    assert all(t.laser == "standby" for t in tels)
    assert loop.dose.emitting_s == pytest.approx((n + 1) * 0.002)
    assert loop.dose.map.energy_j == pytest.approx(P * (n + 1) * 0.002)
