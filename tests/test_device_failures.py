"""Devices that fail become the existing faults, never a crash: a mirror driver that raises
on its write, its read-back or its hold is an ``internal_error`` (laser standby, servo
stopped, a message naming the mirror), a camera that raises is an ``internal_error``, a
camera that stops delivering a ``stale_frame``; the loop keeps stepping."""

from __future__ import annotations

import numpy as np
import pytest

from servo.loop import LoopConfig, ServoLoop
from servo.sim import SimulatedBench


@pytest.fixture(scope="module")
def cal():
    return SimulatedBench(render=None).calibrate()


def _emitting_loop(cal):
    bench = SimulatedBench(render=None, initial_rad=(0.01, 0.0))
    loop = ServoLoop(bench, calibration=cal, config=LoopConfig(mode="stereo"))
    target = SimulatedBench(render=None, initial_rad=(0.0, 0.0)).ideal_spots()
    loop.set_target(target)
    loop.start()
    loop.arm()
    for _ in range(400):
        loop.heartbeat(True)
        loop.step()
    assert loop.laser == "emitting", loop.interlock.conditions
    return bench, loop


def _raise(*_a, **_k):
    raise OSError("DAQ write timed out")


@pytest.mark.parametrize("where", ["write", "read", "write_and_hold"])
def test_a_failing_mirror_driver_is_an_internal_error(cal, where):
    bench, loop = _emitting_loop(cal)
    out = bench.driver.output
    if where in ("write", "write_and_hold"):
        out.write_angles = _raise
    if where == "read":
        out.read_angles = _raise
    loop.heartbeat(True)
    tel = loop.step()  # must not raise
    faults = {f.code: f.message for f in loop.faults}
    assert "internal_error" in faults, faults
    assert "DAQ write timed out" in faults["internal_error"]
    # (the simulated cameras render from the mirror's read-back: there the camera fails first)
    assert ("mirror" in faults["internal_error"]) or where == "read", faults
    assert loop.laser == "standby" and not bench.treatment.emitting
    assert tel.laser == "standby" or loop.laser == "standby"
    assert not loop.enabled
    for _ in range(5):  # the loop goes on stepping, the fault stays latched
        loop.step()
    assert not bench.treatment.emitting


def test_a_failing_camera_is_an_internal_error():
    bench = SimulatedBench()
    cal = SimulatedBench(render=None).calibrate()
    loop = ServoLoop(bench, calibration=cal, config=LoopConfig(mode="stereo"))
    loop.step()
    bench.cameras.grab = _raise
    loop.step()
    assert [f.code for f in loop.faults] == ["internal_error"]
    assert "camera read failed: DAQ write timed out" in loop.faults[0].message


def test_a_camera_that_stops_delivering_is_a_stale_frame(cal):
    bench = SimulatedBench(camera_fps=100.0)
    loop = ServoLoop(bench, calibration=cal, config=LoopConfig(mode="stereo"))
    for _ in range(10):
        loop.step()
    assert not loop.faults
    bench.frozen.add("right")
    for _ in range(40):
        loop.step()
    codes = [f.code for f in loop.faults]
    assert codes == ["stale_frame"], codes
    assert "right camera frame" in loop.faults[0].message
    np.testing.assert_allclose(bench.driver.command_rad, bench.driver.requested_rad)
