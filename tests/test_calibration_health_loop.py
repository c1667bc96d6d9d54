"""The running calibration check wired into the loop and the console: a camera bumped a few
pixels (its spots no longer on the epipolar lines of the calibration) blocks arming and
emission until the residual is back under its limit."""

from __future__ import annotations

import numpy as np
import pytest

from servo.calhealth import CalibrationHealth
from servo.loop import LoopConfig, ServoLoop
from servo.safety import SafetyError
from servo.sim import SimulatedBench


class BumpedBench(SimulatedBench):
    """Geometry-only bench whose right camera can be 'bumped': its spots shifted (px)."""

    bump_px = np.zeros(2)

    def ideal_spots(self):
        spots = super().ideal_spots()
        if spots.get("right") is not None:
            spots["right"] = spots["right"] + self.bump_px
        return spots


@pytest.fixture(scope="module")
def cal():
    return SimulatedBench(render=None).calibrate()


def _steps(loop, n):
    for _ in range(n):
        loop.heartbeat(True)
        tel = loop.step()
    return tel


def test_a_bumped_camera_blocks_arming_and_emission_until_it_is_back(cal):
    bench = BumpedBench(render=None, initial_rad=(0.01, -0.01))
    health = CalibrationHealth(cal, limit_px=2.0)
    loop = ServoLoop(bench, calibration=cal, config=LoopConfig(mode="stereo"), health=health)
    _steps(loop, 20)
    assert health.ok and health.residual_px < 0.2
    loop.arm()
    assert loop.interlock.conditions.calibrated
    bench.bump_px = np.array([0.0, 6.0])  # across the epipolar lines
    _steps(loop, 40)
    assert not health.ok and health.residual_px > 2.0
    assert not loop.interlock.conditions.calibrated
    assert loop.laser != "emitting"
    loop.disarm()
    with pytest.raises(SafetyError, match="calibration drifted.*recalibrate"):
        loop.arm()
    bench.bump_px = np.zeros(2)
    _steps(loop, 40)
    assert health.ok
    loop.arm()
    _steps(loop, 2)
    assert loop.interlock.conditions.calibrated


def test_pairs_while_the_mirror_moves_are_not_counted(cal):
    bench = SimulatedBench(render=None)
    health = CalibrationHealth(cal)
    loop = ServoLoop(bench, calibration=cal, config=LoopConfig(mode="stereo"), health=health)
    far = SimulatedBench(render=None, initial_rad=(0.06, -0.05)).ideal_spots()
    loop.set_target(far)
    loop.start()
    q_prev, moving_counts, still = bench.driver.angles_rad, [], 0
    for _ in range(600):
        n0 = health.n_pairs
        loop.step()
        q = bench.driver.angles_rad
        speed = np.max(np.abs(q - q_prev)) / loop.config.period_s
        q_prev = q
        if speed > 0.05:
            moving_counts.append(health.n_pairs - n0)
        elif health.n_pairs > n0:
            still += 1
    assert len(moving_counts) > 20 and sum(moving_counts) == 0, "no pair counted mid-move"
    assert still > 20 and health.ok


def test_console_reports_the_check_and_refuses_to_arm_when_drifted():
    from app.runtime import CommandError, Console

    con = Console()
    con.start()
    try:
        st = con.state()
        assert st["calibration_health"]["ok"] is True
        # A drift as the monitor would see it (a camera bumped by 5 px for 30 pairs).
        z = con.bench.m_z()

        def bump():
            spots = {c: np.array([s["u"], s["v"]]) for c, s in con.state()["spots"].items()
                     if s is not None}
            for _ in range(30):
                con.health.update_spots(z, {**spots, "right": spots["right"] + [0.0, 5.0]})
        con.submit(bump)
        with pytest.raises(CommandError) as err:
            con.arm()
        assert err.value.status == 409 and "calibration drifted" in err.value.message
        st = con.state()
        assert st["calibration_health"]["ok"] is False
        assert "servo.calibrate --bench" in st["calibration_health"]["hint"]
        assert any("calibration drifted" in w for w in st["warnings"])
    finally:
        con.stop()
