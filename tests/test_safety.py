"""Treatment-laser interlock, fault latching and no-fire zones (headless, geometry-only).

Every loop test builds a fresh geometry-only bench (exact spot pixels, no rendering) and a
stereo :class:`ServoLoop`; the weak calibration is computed once per module. Fault tests
check the Telemetry of the very step in which the fault is injected or detected: laser in
STANDBY (and the simulated treatment laser really off), the fault latched, omega zero,
servoing stopped, goals dropped, and the mirror held (it does not move afterwards).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from matplotlib.path import Path

from servo.goals import PathGoal, PointGoal
from servo.loop import LoopConfig, ServoLoop
from servo.safety import (
    FireConditions,
    LaserInterlock,
    SafetyConfig,
    SafetyError,
)
from servo.sim import DriverConfig, SimulatedBench, SimulatedTreatmentLaser
from servo.zones import NoFireZone, check_polygon

PERIOD_S = LoopConfig().period_s
HEARTBEAT_EVERY_S = 0.05  # simulated seconds between heartbeats (the page sends 100 ms)
ALL_HOLD = FireConditions(armed=True, presence=True, tracked=True, on_target=True,
                          outside_zones=True, no_fault=True, calibrated=True,
                          under_fluence_limit=True, anchored=True)


# -- fixtures and helpers --------------------------------------------------------------------
@pytest.fixture(scope="module")
def cal():
    return SimulatedBench(render=None).calibrate()


def spots_at(q, rig=None, **kw) -> dict[str, np.ndarray]:
    """Exact spot pixels per camera with the mirror at ``q`` (a second geometry bench)."""
    spots = SimulatedBench(rig, render=None, initial_rad=tuple(q), **kw).ideal_spots()
    assert all(s is not None for s in spots.values()), (q, spots)
    return spots


def make_loop(cal, q0=(0.0, 0.0), *, driver_config=None, safety=None, **config):
    bench = SimulatedBench(render=None, initial_rad=tuple(q0), driver_config=driver_config)
    loop = ServoLoop(bench, bench.rig.steering, calibration=cal,
                     config=LoopConfig(**config), safety=safety)
    return bench, loop


class Operator:
    """Steps the loop, sending heartbeats every ``HEARTBEAT_EVERY_S`` of loop time while
    ``present``; checks on every step that the real laser output matches the telemetry."""

    def __init__(self, loop, bench, fire=True):
        self.loop, self.bench, self.fire = loop, bench, fire
        self.present = True
        self.last_hb: float | None = None

    def heartbeat(self):
        self.loop.heartbeat(self.fire)
        self.last_hb = self.loop.clock()

    def step(self, **kw):
        now = self.loop.clock()
        if self.present and (self.last_hb is None
                             or now - self.last_hb >= HEARTBEAT_EVERY_S - 1e-9):
            self.heartbeat()
        tel = self.loop.step(**kw)
        assert self.bench.treatment.emitting == (tel.laser == "emitting"), tel
        if tel.faults:
            assert tel.laser == "standby", tel
        return tel

    def run(self, n):
        return [self.step() for _ in range(n)]

    def run_until(self, done, max_steps):
        out = []
        for _ in range(max_steps):
            out.append(self.step())
            if done(out[-1]):
                return out
        raise AssertionError(f"condition not met in {max_steps} steps; last {out[-1]}")


def converge_emitting(loop, bench, target, op=None):
    """Set ``target``, start, arm and fire until converged and emitting."""
    op = op or Operator(loop, bench)
    loop.set_target(target)
    loop.start()
    loop.arm()
    tel = op.run_until(lambda t: t.state == "converged" and t.laser == "emitting", 1500)
    return op, tel


def assert_fault_step(tel, loop, bench, code, *, state="fault"):
    """The step that latched ``code``: everything safe at once, and it stays so."""
    assert code in tel.faults, tel
    assert tel.state == state and tel.event == "fault", tel
    assert tel.laser == "standby" and not bench.treatment.emitting
    assert tel.omega_rad_s == (0.0, 0.0, 0.0)
    assert not loop.enabled and loop.pending_goals == 0 and loop.goal is None
    st = bench.driver.status()
    assert st.held, st
    np.testing.assert_allclose(st.command_rad, st.angles_rad, atol=1e-5)
    assert_mirror_stays(loop, bench, tel.faults)


def assert_mirror_stays(loop, bench, faults, n=50):
    held = bench.driver.angles_rad
    op = Operator(loop, bench)  # an operator still holding fire changes nothing
    for t in op.run(n):
        assert t.laser == "standby" and t.omega_rad_s == (0.0, 0.0, 0.0), t
        assert set(faults) <= set(t.faults), t
        np.testing.assert_allclose(t.mirror_rad, held, atol=1e-5)
    with pytest.raises(SafetyError):
        loop.arm()
    with pytest.raises(SafetyError):
        loop.start()


# -- the interlock alone ---------------------------------------------------------------------
def _armed_interlock(t0=0.0):
    laser = SimulatedTreatmentLaser()
    il = LaserInterlock(SafetyConfig(), laser)
    assert il.arm(t0) == "ready" and not laser.emitting
    il.heartbeat(t0, True)
    return il, laser


def _update(il, now, **unmet):
    """One period as the loop does it: presence is the fire button held under presence."""
    cond = FireConditions(**{**ALL_HOLD.to_json(), "presence": il.fire_held(now), **unmet})
    return il.update(now, cond)


def test_interlock_emits_only_with_every_condition():
    il, laser = _armed_interlock()
    assert _update(il, 0.01) == "emitting" and laser.emitting
    for name in ("armed", "presence", "tracked", "on_target", "outside_zones", "no_fault",
                 "calibrated", "under_fluence_limit", "anchored"):
        cond = FireConditions(**{**ALL_HOLD.to_json(), name: False})
        assert cond.unmet() == [name] and not cond.all_hold
        assert il.update(0.02, cond) == "ready" and not laser.emitting
        assert _update(il, 0.03) == "emitting" and laser.emitting
    assert FireConditions().unmet() == list(ALL_HOLD.to_json())


def test_interlock_heartbeat_timeout_is_0p3_s():
    il, laser = _armed_interlock()
    assert _update(il, 0.29) == "emitting" and laser.emitting
    assert il.presence(0.30) and not il.presence(0.31)
    assert _update(il, 0.31) == "standby" and not laser.emitting
    # Even with the caller claiming presence, a lapsed heartbeat drops to standby.
    il.arm(0.31)
    assert il.update(0.62, ALL_HOLD) == "standby" and not laser.emitting
    # A late heartbeat does not bring it back: only a new arm does.
    il.heartbeat(0.63, True)
    assert _update(il, 0.64) == "standby" and not laser.emitting
    il.arm(0.65)
    assert _update(il, 0.66) == "ready"  # arming is a heartbeat without fire
    il.heartbeat(0.67, True)
    assert _update(il, 0.68) == "emitting" and laser.emitting
    # Heartbeats keep it up indefinitely.
    for k in range(1, 20):
        il.heartbeat(0.68 + 0.25 * k, True)
        assert _update(il, 0.68 + 0.25 * k + 0.29) == "emitting"


def test_interlock_fire_false_is_ready_not_emitting():
    il, laser = _armed_interlock()
    il.heartbeat(0.1, False)
    assert il.presence(0.2) and not il.fire_held(0.2)
    assert _update(il, 0.2) == "ready" and not laser.emitting
    assert _update(il, 0.41) == "standby"  # a fire=False heartbeat is presence too
    with pytest.raises(ValueError, match="bool"):
        il.heartbeat(0.5, 1)


def test_interlock_disarm_always_works():
    il, laser = _armed_interlock()
    assert il.disarm() == "standby"  # from ready
    assert il.disarm() == "standby"  # from standby
    il.arm(0.0)
    il.heartbeat(0.0, True)
    _update(il, 0.01)
    assert laser.emitting
    assert il.disarm() == "standby" and not laser.emitting  # from emitting, at once
    assert not il.fire_held(0.02)  # the fire button must be pressed again
    assert il.update(0.02, ALL_HOLD) == "standby"
    il.trip("stop", "test", 0.03)
    assert il.disarm() == "standby" and il.faults  # with a fault latched


def test_interlock_trip_latches_once_per_code_and_reset_keeps_standby():
    il, laser = _armed_interlock()
    _update(il, 0.01)
    assert laser.emitting
    f1 = il.trip("spot_lost", "first", 0.02)
    assert il.state == "standby" and not laser.emitting
    assert il.trip("spot_lost", "second", 0.03) is f1
    il.trip("stop", "stop", 0.04)
    assert [(f.code, f.message, f.t_s) for f in il.faults] == [
        ("spot_lost", "first", 0.02), ("stop", "stop", 0.04)]
    with pytest.raises(ValueError, match="unknown fault code"):
        il.trip("oops", "?", 0.05)
    with pytest.raises(SafetyError, match="spot_lost"):
        il.arm(0.05)
    assert il.state == "standby"
    il.heartbeat(0.06, True)
    assert il.update(0.07, ALL_HOLD) == "standby" and not laser.emitting
    assert [f.code for f in il.reset()] == ["spot_lost", "stop"] and not il.faults
    il.heartbeat(0.08, True)
    assert _update(il, 0.09) == "standby" and not laser.emitting  # needs arm
    il.arm(0.10)
    il.heartbeat(0.10, True)
    assert _update(il, 0.11) == "emitting" and laser.emitting


# -- end to end on the loop ------------------------------------------------------------------
def test_emits_only_once_on_target(cal):
    bench, loop = make_loop(cal, (-0.03, 0.02))
    target = spots_at((0.03, -0.02))
    op = Operator(loop, bench)
    loop.set_target(target)
    loop.start()
    assert loop.arm() == "ready"
    tel = op.run(500)
    assert tel[-1].state == "converged" and tel[-1].laser == "emitting"
    err = [t.error_px for t in tel]
    first_on = next(i for i, e in enumerate(err) if e < SafetyConfig().fire_tolerance_px)
    first_emit = next(i for i, t in enumerate(tel) if t.laser == "emitting")
    assert first_on == first_emit > 50  # a long move: many periods in READY first
    assert all(t.laser == "ready" for t in tel[:first_emit])
    assert all(t.laser == "emitting" for t in tel[first_emit:])
    for t in tel[first_emit:]:  # and the true spot is on target when it emits
        assert t.error_px < 2.0 and not t.faults
    truth = bench.ideal_spots()
    assert max(np.linalg.norm(truth[c] - target[c]) for c in target) < 0.2
    assert bench.treatment.switches == 1
    assert math.isclose(bench.treatment.emitted_s, (len(tel) - first_emit) * PERIOD_S)


def test_no_emission_without_arm_or_fire(cal):
    bench, loop = make_loop(cal)
    target = spots_at((0.01, 0.01))
    op = Operator(loop, bench)
    loop.set_target(target)
    loop.start()
    tel = op.run(400)  # fire held, never armed
    assert tel[-1].state == "converged"
    assert all(t.laser == "standby" for t in tel)
    loop.arm()
    op.fire = False
    assert all(t.laser == "ready" for t in op.run(100))
    op.fire = True
    tel = op.run(30)
    assert tel[-1].laser == "emitting"  # at the first fire heartbeat
    assert loop.disarm() == "standby" and not bench.treatment.emitting
    assert all(t.laser == "standby" for t in op.run(100))


def test_heartbeat_timeout_stops_the_laser_and_the_servo(cal):
    bench, loop = make_loop(cal, (-0.06, -0.05))
    op, _ = converge_emitting(loop, bench, spots_at((-0.06, -0.05)))
    # A long move under presence, then the operator goes away mid-move.
    loop.set_target(spots_at((0.06, 0.05)))
    op.run(10)
    op.present = False
    last_hb = op.last_hb
    tel = op.run_until(lambda t: t.laser == "standby", 200)
    lapse = tel[-1]
    assert 0.3 < lapse.t_s - last_hb <= 0.3 + PERIOD_S + 1e-9
    assert tel[-2].t_s - last_hb <= 0.3 + 1e-12
    assert all(t.laser == "ready" and t.state == "servoing" for t in tel[:-1])
    moved = np.abs(np.subtract(tel[-2].mirror_rad, tel[-3].mirror_rad)).max()
    assert moved > 1e-4 and tel[-2].error_px > 10  # still moving when presence lapsed
    assert lapse.event == "heartbeat_lost" and not lapse.faults and not loop.faults
    assert lapse.state == "idle" and not loop.enabled and loop.pending_goals == 0
    assert not bench.treatment.emitting and bench.driver.status().held
    held = bench.driver.angles_rad
    for t in op.run(50):
        assert t.laser == "standby" and t.state == "idle" and t.event is None
        np.testing.assert_allclose(t.mirror_rad, held, atol=1e-5)
    # No fault latched: the operator comes back, starts again and must re-arm.
    op.present = True
    assert all(t.laser == "standby" for t in op.run(30))
    converge_emitting(loop, bench, spots_at((0.0, 0.0)), op)


def _lapse_mid_move(loop, bench, op):
    """Let presence lapse mid-move; returns the records up to and including the lapse."""
    op.run(30)  # at least one heartbeat after any arm() (arming is a heartbeat too)
    op.present = False
    tel = op.run_until(lambda t: t.event == "heartbeat_lost", 400)
    assert tel[-1].t_s - op.last_hb > 0.3 >= tel[-2].t_s - op.last_hb - 1e-12
    return tel


def test_standby_target_is_reached_after_presence_loss(cal):
    """A target set in STANDBY only moves the aiming beam: a late heartbeat (a stalled page)
    does not stop it, and the laser stays in STANDBY throughout."""
    bench, loop = make_loop(cal, (-0.04, -0.03), gain=3.0)  # slow: still moving at the lapse
    op = Operator(loop, bench, fire=False)
    op.run(5)  # presence established, laser never armed
    target = spots_at((0.04, 0.03))
    loop.set_target(target)
    loop.start()
    tel = _lapse_mid_move(loop, bench, op)
    assert tel[-1].error_px > 10 and tel[-1].state == "servoing" and loop.enabled
    tel = op.run_until(lambda t: t.state == "converged", 1500)
    assert all(t.laser == "standby" for t in tel) and not bench.treatment.emitting
    truth = bench.ideal_spots()
    assert max(np.linalg.norm(truth[c] - target[c]) for c in target) < 0.2


@pytest.mark.parametrize("armed_when", ["at_start", "later"])
def test_motion_under_the_armed_laser_stops_on_presence_loss(cal, armed_when):
    """A path set while armed, or a standby target still moving once the laser is armed,
    stops when presence lapses (laser STANDBY, goals dropped, mirror held)."""
    bench, loop = make_loop(cal, (-0.04, -0.03), gain=3.0)
    op = Operator(loop, bench, fire=False)
    op.run(5)
    if armed_when == "at_start":
        loop.arm()
        start, end = spots_at((-0.04, -0.03)), spots_at((0.04, 0.03))
        paths = {c: np.array([start[c], end[c]]) for c in start}
        loop.set_target(start)
        loop.add_goal(PathGoal(paths, 60.0))
        loop.start()
        loop.disarm()  # disarmed again: the path was still commanded under the armed laser
    else:
        loop.set_target(spots_at((0.04, 0.03)))
        loop.start()
        op.run(5)
        loop.arm()
    tel = _lapse_mid_move(loop, bench, op)
    lapse = tel[-1]
    assert lapse.laser == "standby" and lapse.state == "idle" and not loop.enabled
    assert loop.pending_goals == 0 and bench.driver.status().held
    held = bench.driver.angles_rad
    for t in op.run(30):
        np.testing.assert_allclose(t.mirror_rad, held, atol=1e-5)


def test_heartbeat_timeout_while_emitting(cal):
    bench, loop = make_loop(cal)
    op, _ = converge_emitting(loop, bench, spots_at((0.02, 0.0)))
    op.present = False
    last_hb = op.last_hb
    tel = op.run_until(lambda t: t.laser != "emitting", 200)
    assert tel[-1].laser == "standby" and tel[-1].event == "heartbeat_lost"
    assert tel[-1].t_s - last_hb > 0.3 >= tel[-2].t_s - last_hb - 1e-12


def test_one_frame_occlusion_holds_two_frames_latch_spot_lost(cal):
    bench, loop = make_loop(cal, (0.02, 0.02))
    op, _ = converge_emitting(loop, bench, spots_at((-0.01, 0.03)))
    bench.occluded.add("right")
    tel = op.step()
    assert tel.state == "spot_lost" and tel.event == "spot_lost" and not tel.faults
    assert tel.spots["right"] is None and tel.laser == "ready" and not bench.treatment.emitting
    assert tel.omega_rad_s == (0.0, 0.0, 0.0) and bench.driver.status().held
    bench.occluded.clear()
    tel = op.step()
    # Back at once ("spot_found", hidden by "converged" when it re-settles in that step).
    assert tel.event in ("spot_found", "converged") and not tel.faults
    assert tel.state in ("servoing", "converged")
    assert op.run(30)[-1].laser == "emitting"
    # Two consecutive frames: spot_lost latched at the second one.
    bench.occluded.add("left")
    first = op.step()
    assert first.state == "spot_lost" and first.laser == "ready" and not first.faults
    second = op.step()
    assert_fault_step(second, loop, bench, "spot_lost")
    assert second.faults == ("spot_lost",)
    bench.occluded.clear()
    assert loop.reset() and loop.state == "idle"


def test_frozen_camera_is_a_stale_frame_fault(cal):
    bench, loop = make_loop(cal)
    op, _ = converge_emitting(loop, bench, spots_at((0.015, -0.02)))
    bench.frozen.add("right")
    stale_s = SafetyConfig().stale_frame_s
    t_frozen = bench.time_s  # the last fresh right frame was grabbed one period before
    tel = op.run_until(lambda t: bool(t.faults), 40)
    n = len(tel)
    assert round(stale_s / PERIOD_S) - 1 <= n <= round(stale_s / PERIOD_S) + 2
    assert bench.time_s - t_frozen >= stale_s - 1e-9
    assert all(not t.faults for t in tel[:-1])
    assert tel[-1].faults == ("stale_frame",)
    assert_fault_step(tel[-1], loop, bench, "stale_frame")
    with pytest.raises(SafetyError, match="right camera frame is still stale"):
        loop.reset()
    assert loop.faults
    bench.frozen.discard("right")
    op.step()  # a fresh frame
    assert [f.code for f in loop.reset()] == ["stale_frame"]
    assert op.run(20)[-1].laser == "standby"  # re-arm needed
    converge_emitting(loop, bench, spots_at((0.0, 0.0)), op)


@pytest.mark.parametrize("how", ["target_beyond_limit", "small_limit"])
def test_mirror_limit_fault(cal, how):
    if how == "target_beyond_limit":
        # The target is where a bench with a wider mirror range points at 0.15 rad (its
        # +-10 V range clamps that to 0.1 rad, beyond this bench's 0.095 rad).
        wide = DriverConfig(angle_limit_rad=0.2)
        target = spots_at((0.15, 0.0), driver_config=wide)
        bench, loop = make_loop(cal, (0.06, 0.0))
    else:
        target = spots_at((0.05, 0.0))
        bench, loop = make_loop(cal, (0.0, 0.0),
                                driver_config=DriverConfig(angle_limit_rad=0.03))
    limit = bench.driver.config.angle_limit_rad
    op = Operator(loop, bench)
    loop.add_goal(PointGoal(target))
    loop.start()
    loop.arm()
    tel = op.run_until(lambda t: bool(t.faults), 1000)
    assert tel[-1].faults == ("mirror_limit",)
    assert max(abs(c) for t in tel for c in t.command_rad) <= limit + 1e-12
    assert_fault_step(tel[-1], loop, bench, "mirror_limit")


def test_non_finite_spot_is_a_fault(cal, monkeypatch):
    bench, loop = make_loop(cal)
    op, _ = converge_emitting(loop, bench, spots_at((0.01, 0.02)))
    real = bench.ideal_spots

    def nan_right():
        s = real()
        s["right"] = np.array([np.nan, 240.0])
        return s

    monkeypatch.setattr(bench, "ideal_spots", nan_right)
    tel = op.step()
    monkeypatch.undo()
    assert tel.spots["right"] is None
    assert_fault_step(tel, loop, bench, "non_finite")
    assert loop.reset()


def test_non_finite_goal_is_a_fault(cal):
    bench, loop = make_loop(cal)
    op, _ = converge_emitting(loop, bench, spots_at((-0.01, 0.01)))
    goal = PointGoal(spots_at((0.02, 0.02)))
    loop.clear_goals()
    loop.add_goal(goal)
    loop.start()
    op.run(20)
    goal.pixels["left"] = np.array([np.inf, 100.0])
    tel = op.step()
    assert_fault_step(tel, loop, bench, "non_finite")


def test_non_finite_mirror_direction_is_a_fault_and_blocks_reset(cal, monkeypatch):
    bench, loop = make_loop(cal)
    op, _ = converge_emitting(loop, bench, spots_at((0.0, 0.02)))
    monkeypatch.setattr(bench, "m_z", lambda: np.full(3, np.nan))
    tel = op.step()
    assert_fault_step(tel, loop, bench, "non_finite")
    with pytest.raises(SafetyError, match="non-finite"):
        loop.reset()
    monkeypatch.undo()
    assert loop.reset()


def test_loop_overrun_is_a_fault(cal):
    # A budget no step's own computation comes near on a loaded 2-core machine (10 ms did,
    # now and then): the late start alone must trip it.
    bench, loop = make_loop(cal, safety=SafetyConfig(overrun_s=0.5))
    op = Operator(loop, bench)
    loop.set_target(spots_at((0.03, 0.0)))
    loop.start()
    loop.arm()
    tel = op.run(5)
    assert not tel[-1].faults and tel[-1].laser == "ready"
    tel = op.step(late_s=0.6)
    assert tel.faults == ("loop_overrun",)  # started late and too long in all: latched once
    assert_fault_step(tel, loop, bench, "loop_overrun")
    # No deadline configured: lateness means nothing.
    bench2, loop2 = make_loop(cal)
    assert not loop2.step(late_s=10.0).faults


def test_emergency_stop_latches_until_reset_and_rearm(cal):
    bench, loop = make_loop(cal)
    target = spots_at((0.02, -0.01))
    op, _ = converge_emitting(loop, bench, target)
    loop.emergency_stop()
    # At once, between two periods.
    assert not bench.treatment.emitting and loop.laser == "standby"
    assert loop.state == "stopped" and [f.code for f in loop.faults] == ["stop"]
    assert bench.driver.status().held and not loop.enabled and loop.pending_goals == 0
    tel = op.step()
    assert tel.state == "stopped" and tel.faults == ("stop",) and tel.laser == "standby"
    assert tel.omega_rad_s == (0.0, 0.0, 0.0)
    assert_mirror_stays(loop, bench, ("stop",))
    for refused in (lambda: loop.set_target(target), lambda: loop.add_goal(PointGoal(target)),
                    lambda: loop.queue_targets([target])):
        with pytest.raises(SafetyError, match="reset first"):
            refused()
    assert [f.code for f in loop.reset()] == ["stop"]
    assert loop.state == "idle" and not loop.faults
    # Re-arm needed: fire held, servoing again, on target, still STANDBY.
    loop.set_target(target)
    loop.start()
    tel = op.run(100)
    assert tel[-1].state == "converged" and all(t.laser == "standby" for t in tel)
    loop.arm()
    assert op.run(30)[-1].laser == "emitting"


def test_fault_plus_stop_state_is_fault(cal):
    bench, loop = make_loop(cal)
    loop.emergency_stop()
    loop.trip("spot_lost", "test")
    assert loop.state == "fault" and [f.code for f in loop.faults] == ["stop", "spot_lost"]
    loop.reset()
    assert loop.state == "idle"


def test_driver_clamps_and_rate_limits_whatever_the_law_asks(cal):
    bench, loop = make_loop(cal, (-0.04, -0.04))
    loop.configure(gain=200)
    cfg = bench.driver.config
    max_step = cfg.max_rate_rad_s * PERIOD_S + 1e-12
    loop.set_target(spots_at((0.04, 0.04)))
    loop.start()
    prev = bench.driver.command_rad
    steps = []
    for t in loop.run(300):
        cmd = np.asarray(t.command_rad)
        steps.append(np.abs(cmd - prev).max())
        prev = cmd
        assert np.all(np.abs(cmd) <= cfg.angle_limit_rad + 1e-12)
        assert np.all(np.abs(t.mirror_rad) <= cfg.angle_limit_rad + 1e-9)
    assert max(steps) <= max_step
    assert max(steps) > 0.99 * cfg.max_rate_rad_s * PERIOD_S  # the limiter was engaged
    # The driver alone: any request is clamped, the setpoint moves at the rate limit.
    drv = bench.driver
    st = drv.command_angles(np.array([1.0, -1.0]))
    assert st.at_limit
    np.testing.assert_allclose(st.requested_rad, [cfg.angle_limit_rad, -cfg.angle_limit_rad],
                               atol=1e-12)
    prev = drv.command_rad
    for _ in range(200):
        drv.advance(PERIOD_S)
        cmd = drv.command_rad
        assert np.all(np.abs(cmd - prev) <= max_step)
        assert np.all(np.abs(cmd) <= cfg.angle_limit_rad + 1e-12)
        prev = cmd
    np.testing.assert_allclose(drv.command_rad, [cfg.angle_limit_rad, -cfg.angle_limit_rad],
                               atol=1e-12)


def test_recover_moves_back_to_the_last_tracked_angles(cal):
    bench, loop = make_loop(cal)
    with pytest.raises(SafetyError, match="not been seen"):
        loop.recover()
    op, _ = converge_emitting(loop, bench, spots_at((0.02, 0.01)))
    with pytest.raises(SafetyError, match="stop servoing"):
        loop.recover()
    bench.occluded.add("right")
    tel = op.run(2)
    assert tel[-1].faults == ("spot_lost",)
    seen = loop.last_tracked_rad.copy()
    # The mirror is knocked away while the right camera cannot see (bench time only).
    bench.driver.command_angles(seen + [0.03, -0.02])
    bench.settle()
    assert np.abs(bench.driver.angles_rad - seen).max() > 0.01
    loop.reset()
    np.testing.assert_array_equal(loop.recover(), seen)
    assert loop.laser == "standby"
    bench.settle()
    np.testing.assert_allclose(bench.driver.angles_rad, seen, atol=1e-5)
    bench.occluded.clear()
    tel = op.step()
    assert not tel.faults and tel.laser == "standby"
    np.testing.assert_allclose(tel.spots["left"], spots_at(seen)["left"], atol=0.05)


# -- no-fire zones vs an independent computation ---------------------------------------------
def random_polygon(rng, *, convex):
    """Convex: vertices on an ellipse; star-shaped: random radii; both sorted by angle with
    gaps under pi, so the polygon is simple."""
    n = int(rng.integers(3, 13))
    centre = rng.uniform([80.0, 80.0], [560.0, 400.0])
    ang = 2 * np.pi * (np.arange(n) + 0.5 * rng.uniform(size=n)) / n + rng.uniform(0, 6.3)
    if convex:
        a, b = rng.uniform(15.0, 120.0, 2)
        rot = rng.uniform(0, np.pi)
        x, y = a * np.cos(ang), b * np.sin(ang)
        pts = np.column_stack([x * np.cos(rot) - y * np.sin(rot),
                               x * np.sin(rot) + y * np.cos(rot)])
    else:
        r = rng.uniform(8.0, 120.0, n)
        pts = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
    return centre + pts


def mpl_path(poly):
    return Path(np.vstack([poly, poly[:1]]), closed=True)


def distance_to_edges(poly, pts):
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.einsum("mij,ij->mi", pts[:, None, :] - a[None], ab) / np.einsum("ij,ij->i", ab, ab)
    closest = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    return np.linalg.norm(pts[:, None, :] - closest, axis=2).min(axis=1)


@pytest.mark.parametrize("convex", [True, False], ids=["convex", "star"])
def test_zone_contains_agrees_with_matplotlib(convex):
    rng = np.random.default_rng(101 if convex else 202)
    checked = inside = 0
    for _ in range(40):
        poly = random_polygon(rng, convex=convex)
        zone = NoFireZone(1, "left", check_polygon(poly))
        lo, hi = poly.min(axis=0) - 20, poly.max(axis=0) + 20
        pts = rng.uniform(lo, hi, (300, 2))
        # Plus points 1e-3 px either side of random points on the edges.
        k = rng.integers(0, len(poly), 60)
        a, b = poly[k], np.roll(poly, -1, axis=0)[k]
        f = rng.uniform(0.05, 0.95, (60, 1))
        normal = np.column_stack([-(b - a)[:, 1], (b - a)[:, 0]])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        pts = np.vstack([pts, a + f * (b - a) + 1e-3 * normal, a + f * (b - a) - 1e-3 * normal])
        far = distance_to_edges(poly, pts) > 1e-6
        want = mpl_path(poly).contains_points(pts)
        for p, w, ok in zip(pts, want, far, strict=True):
            if ok:
                assert zone.contains(p) == bool(w), (poly.tolist(), p.tolist())
                checked += 1
                inside += bool(w)
        assert all(zone.contains(v) for v in poly)  # the boundary counts as inside
    assert checked > 10000 and 0.15 * checked < inside < 0.85 * checked


@pytest.mark.parametrize("convex", [True, False], ids=["convex", "star"])
def test_zone_first_crossing_agrees_with_matplotlib(convex):
    rng = np.random.default_rng(303 if convex else 404)
    kinds = {"none": 0, "vertex": 0, "segment_only": 0}
    for _ in range(40):
        poly = random_polygon(rng, convex=convex)
        zone = NoFireZone(1, "left", check_polygon(poly))
        boundary = mpl_path(poly)
        lo, hi = poly.min(axis=0) - 60, poly.max(axis=0) + 60
        for _ in range(40):
            line = rng.uniform(lo, hi, (int(rng.integers(1, 7)), 2))
            if np.any(distance_to_edges(poly, line) < 1e-6):
                continue
            inside = boundary.contains_points(line)
            cuts = [boundary.intersects_path(Path(line[i:i + 2]), filled=False)
                    for i in range(len(line) - 1)]
            hits = [i for i in range(len(line)) if inside[i] or (i < len(cuts) and cuts[i])]
            want = hits[0] if hits else None
            assert zone.first_crossing(line) == want, (poly.tolist(), line.tolist())
            if want is None:
                kinds["none"] += 1
            elif inside.any():
                kinds["vertex"] += 1
            else:
                kinds["segment_only"] += 1
    assert min(kinds.values()) >= 20, kinds


@pytest.mark.parametrize("points, match", [
    ([(0, 0), (10, 10), (10, 0), (0, 10)], "area"),  # symmetric bow-tie: signed area 0
    ([(0, 0), (10, 10), (10, 0), (0, 20)], "cross each other"),  # bow-tie
    ([(0, 0), (10, 0), (10, 10), (5, -5), (0, 10)], "cross each other"),
    ([(0, 0), (10, 0)], "3 to"),
    ([(0, 0)] * 300, "3 to"),
    ([(0, 0), (np.nan, 3), (5, 5)], "finite"),
    ([(0, 0), (np.inf, 3), (5, 5)], "finite"),
    ([(0, 0), (5, 5), (10, 10)], "area"),  # collinear
    ([(0, 0), (5, 0), (5, 0.1)], "area"),  # 0.25 px^2
    ([(1, 2, 3), (4, 5, 6), (7, 8, 9)], r"\[u, v\] pairs"),
    ("abc", r"\[u, v\] pairs"),
])
def test_check_polygon_rejects_bad_polygons(points, match):
    with pytest.raises(ValueError, match=match) as exc:
        check_polygon(points, name="zone_points")
    assert "zone_points" in str(exc.value)


def test_zone_boundary_counts_as_inside():
    zone = NoFireZone(1, "left", check_polygon([(10, 10), (50, 10), (50, 30), (10, 30)]))
    for p in [(10, 10), (30, 10), (50, 20), (30, 30), (10, 20), (10.5, 30), (50, 29.25)]:
        assert zone.contains(p), p
    assert not zone.contains((30, 9.999)) and zone.contains((30, 10.001))


def test_check_polygon_accepts_simple_polygons():
    rng = np.random.default_rng(7)
    for convex in (True, False):
        for _ in range(100):
            poly = random_polygon(rng, convex=convex)
            np.testing.assert_array_equal(check_polygon(poly.tolist()), poly)


# -- zones on the loop -----------------------------------------------------------------------
def square(centre, half):
    u, v = centre
    return [(u - half, v - half), (u + half, v - half), (u + half, v + half),
            (u - half, v + half)]


def test_loop_refuses_goals_in_zones(cal):
    bench, loop = make_loop(cal)
    inside = spots_at((0.02, 0.02))
    outside = spots_at((-0.02, -0.02))
    loop.set_target(outside)
    z = loop.add_zone("right", square(inside["right"], 5.0))
    for refused in (lambda: loop.set_target(inside), lambda: loop.add_goal(PointGoal(inside)),
                    lambda: loop.queue_targets([outside, inside])):
        with pytest.raises(SafetyError, match=f"no-fire zone {z.id} \\(right image\\)"):
            refused()
    assert loop.pending_goals == 1
    np.testing.assert_array_equal(loop.goal.pixels["left"], outside["left"])
    # A path whose vertices are all outside but whose segment 1 cuts a zone.
    a, b, c = spots_at((-0.03, 0.0)), spots_at((0.0, 0.0)), spots_at((0.03, 0.0))
    paths = {cam: np.array([a[cam], b[cam], c[cam]]) for cam in ("left", "right")}
    mid = (b["left"] + c["left"]) / 2
    zl = loop.add_zone("left", square(mid, 3.0))
    assert all(not zl.contains(p) for p in paths["left"])
    with pytest.raises(SafetyError, match=f"path point 1 lies in no-fire zone {zl.id}"):
        loop.add_goal(PathGoal(paths, speed_px_s=100.0))
    assert loop.pending_goals == 1
    loop.zones.remove(zl.id)
    loop.add_goal(PathGoal(paths, speed_px_s=100.0))
    assert loop.pending_goals == 2


def test_zones_must_be_on_cameras_of_the_mode(cal):
    bench, loop = make_loop(cal)
    loop.add_zone("right", square((100.0, 100.0), 10.0))
    with pytest.raises(ValueError, match="right"):
        loop.configure(mode="mono")
    assert loop.config.mode == "stereo"
    loop.zones.clear()
    loop.configure(mode="mono")
    with pytest.raises(ValueError, match="not used in mono mode"):
        loop.add_zone("right", square((100.0, 100.0), 10.0))
    with pytest.raises(ValueError, match="points"):
        loop.add_zone("left", [(0, 0), (1, 1)])
    assert len(loop.zones) == 0


def test_zone_around_the_target_after_converging_stops_emission(cal):
    bench, loop = make_loop(cal)
    target = spots_at((0.01, -0.03))
    op, _ = converge_emitting(loop, bench, target)
    z = loop.add_zone("left", square(target["left"], 4.0))
    tel = op.run(60)
    assert all(t.laser == "ready" and t.state == "converged" and not t.faults for t in tel)
    assert not bench.treatment.emitting
    loop.zones.remove(z.id)
    assert op.step().laser == "emitting"


def test_no_emission_while_the_spot_is_in_a_zone(cal):
    """A tiny zone around the starting spot, the target 1.5 px away outside it: the error
    is under the fire tolerance from the start, yet it emits only once the spot has left
    the zone."""
    bench, loop = make_loop(cal, (0.0, 0.0))
    start = bench.ideal_spots()
    target = spots_at((0.0007, 0.0))
    gap = np.linalg.norm(target["left"] - start["left"])
    assert 1.0 < gap < 1.9, gap
    z = loop.add_zone("left", square(start["left"], 0.6))
    assert not z.contains(target["left"])
    op = Operator(loop, bench)
    loop.set_target(target)
    loop.start()
    loop.arm()
    tel = op.run(100)
    in_zone = [z.contains(t.spots["left"]) for t in tel]
    assert in_zone[0] and not in_zone[-1]
    assert all(t.error_px < 2.0 for t in tel)
    for t, inz in zip(tel, in_zone, strict=True):
        assert (t.laser == "emitting") == (not inz), t


def test_presence_runs_from_a_heartbeats_arrival_not_from_when_it_was_applied(cal):
    """A heartbeat that waited in a queue (the web side busy) keeps presence only 0.3 s
    from when it reached the server; a stamp later than now counts as now (the interlock
    can only get stricter); a stamp that is not a finite time is a ValueError naming it."""
    bench, loop = make_loop(cal, (-0.06, -0.05))
    op, _ = converge_emitting(loop, bench, spots_at((-0.06, -0.05)))
    op.present = False
    arrived_s = loop.clock()
    while loop.clock() < arrived_s + 0.15:  # it reached the server, then waited 0.15 s
        tel = op.step()
    assert tel.laser == "emitting"  # the operator's last heartbeat (<= 0.25 s ago) holds
    loop.heartbeat(True, received_s=arrived_s)
    tel = op.run_until(lambda t: t.laser != "emitting", 200)
    lapse = tel[-1]
    assert lapse.event == "heartbeat_lost" and lapse.laser == "standby"
    assert 0.3 < lapse.t_s - arrived_s <= 0.3 + PERIOD_S + 1e-9
    # From the future: as if it arrived now.
    loop.heartbeat(False, received_s=loop.clock() + 10.0)
    now_s = loop.clock()
    assert loop.interlock.presence(now_s + 0.3) and not loop.interlock.presence(now_s + 0.31)
    for bad in (math.nan, math.inf, "soon", True):
        with pytest.raises(ValueError, match="received_s"):
            loop.heartbeat(True, received_s=bad)
