"""Stateful fuzzing of the treatment-laser interlock on a geometry-only stereo loop.

A Hypothesis rule-based state machine arms, disarms, sends heartbeats, sets targets, draws
and clears no-fire zones, occludes and freezes cameras, injects non-finite spots, stops and
resets, and steps the loop. After EVERY loop step the Telemetry is checked against the
test's own model (arming, heartbeats by the loop clock, cameras blocked, zones) and the
bench's ground truth (:meth:`SimulatedBench.truth`): the laser emits only when all the fire
conditions hold, the real laser output is what the telemetry says, and a latched fault
always means STANDBY.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)
from matplotlib.path import Path

from servo.loop import ServoLoop
from servo.safety import SafetyConfig, SafetyError
from servo.sim import SimulatedBench

CAMS = ("left", "right")
SAFETY = SafetyConfig()
TIMEOUT_S = SAFETY.heartbeat_timeout_s
TOL_PX = SAFETY.fire_tolerance_px
STALE_S = SAFETY.stale_frame_s
LIMIT_RAD = 0.06
HEARTBEAT_EVERY = 25  # steps (50 ms)

_CAL: list = []
STATS = {"steps": 0, "emitting": 0, "examples": 0, "faults": 0, "zone_blocked": 0}


def calibration():
    if not _CAL:
        _CAL.append(SimulatedBench(render=None).calibrate())
    return _CAL[0]


def spots_at(q) -> dict[str, np.ndarray] | None:
    spots = SimulatedBench(render=None, initial_rad=tuple(q)).ideal_spots()
    return None if any(s is None for s in spots.values()) else spots


def _edge_distance(poly: np.ndarray, p: np.ndarray) -> float:
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(((p - a) * ab).sum(axis=1) / (ab * ab).sum(axis=1), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


def in_polygon(poly: np.ndarray, p, *, margin: float = 0.0) -> bool:
    """Inside by matplotlib, or within ``margin`` px of the boundary."""
    p = np.asarray(p, float)
    inside = Path(np.vstack([poly, poly[:1]]), closed=True).contains_points(p[None])[0]
    return bool(inside) or (margin > 0 and _edge_distance(poly, p) <= margin)


angle = st.floats(-LIMIT_RAD, LIMIT_RAD, allow_nan=False)
small = st.floats(-0.01, 0.01, allow_nan=False)
camera = st.sampled_from(CAMS)


class LaserSafetyMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.bench = SimulatedBench(render=None)
        self.loop = ServoLoop(self.bench, self.bench.rig.steering, calibration=calibration())
        # The test's own model.
        self.armed = False
        self.latched = False
        self.hb_t: float | None = None
        self.hb_fire = False
        self.occluded: set[str] = set()
        self.frozen: set[str] = set()
        self.last_fresh: dict[str, float | None] = dict.fromkeys(CAMS)
        self.last_ages: dict[str, float] = dict.fromkeys(CAMS, 0.0)
        self.zones: list[tuple[str, np.ndarray]] = []
        self.target: dict[str, np.ndarray] | None = None
        self.nan_cam: str | None = None
        STATS["examples"] += 1

    # -- stepping with the checks ---------------------------------------------------------
    def _step(self) -> None:
        loop, bench = self.loop, self.bench
        now = loop.clock()
        if self.armed and (self.hb_t is None or now - self.hb_t > TIMEOUT_S):
            self.armed, self.hb_fire = False, False  # presence lapsed: standby this step
        bt = bench.time_s
        ages = {}
        for c in CAMS:
            if c in self.frozen and self.last_fresh[c] is not None:
                ages[c] = bt - self.last_fresh[c]
            else:
                ages[c] = 0.0
                self.last_fresh[c] = bt
        q_before = bench.driver.angles_rad  # ground truth as sensed, computed if needed
        tel = loop.step()
        self.last_ages = ages
        STATS["steps"] += 1
        STATS["emitting"] += tel.laser == "emitting"

        # Always.
        assert bench.treatment.emitting == (tel.laser == "emitting"), tel
        if tel.faults:
            STATS["faults"] += 1
            assert tel.laser == "standby", tel
            assert tel.omega_rad_s == (0.0, 0.0, 0.0) and not loop.enabled, tel
            self.armed, self.latched, self.hb_fire = False, True, False
        assert (tel.laser != "standby") == self.armed, (tel, self.armed)
        if self.nan_cam is not None:
            assert "non_finite" in tel.faults, tel
        if any(a > STALE_S for a in ages.values()):
            assert "stale_frame" in tel.faults, (tel, ages)

        # The laser emits: check every condition independently.
        if tel.laser == "emitting":
            rig = bench.rig
            before = rig.spot_views(rig.steering.beam_direction(q_before))[1]
            after = bench.truth()[1]
            assert self.armed
            assert self.hb_fire and self.hb_t is not None and now - self.hb_t <= TIMEOUT_S
            assert not tel.faults and not self.latched and self.nan_cam is None
            assert self.target is not None
            for c in CAMS:
                assert before[c].visible and after[c].visible, c
                if c in self.frozen:  # the frozen frame is not stale yet
                    assert ages[c] <= STALE_S, (c, ages)
                else:
                    assert c not in self.occluded, c
                assert tel.spots[c] is not None and tel.targets[c] is not None
                tgt = np.asarray(tel.targets[c])
                np.testing.assert_array_equal(tgt, self.target[c])
                for view in (before[c], after[c]):
                    err = float(np.linalg.norm(view.uv_px - tgt))
                    assert err < TOL_PX + 0.5, (c, err)
                for zc, poly in self.zones:
                    if zc == c:
                        for p in (before[c].uv_px, tel.spots[c], tgt):
                            assert not in_polygon(poly, p), (c, poly.tolist(), p)
        elif (self.armed and self.hb_fire and self.target is not None
              and tel.error_px is not None and tel.error_px < TOL_PX and self.zones):
            STATS["zone_blocked"] += 1

    def _run(self, k: int) -> None:
        """k periods; with a fault latched only a few (nothing can happen until a reset
        but checking that the laser stays in standby, which three periods show)."""
        latched_steps = 0
        for _ in range(k):
            self._step()
            latched_steps += self.latched
            if latched_steps >= 3:
                break

    # -- rules ----------------------------------------------------------------------------
    @initialize(q=st.tuples(angle, angle), n=st.integers(0, 8))
    def start_somewhere(self, q, n):
        """Armed, servoing to a target, the operator holding fire for n x 50 ms (so that
        most examples disrupt an emitting laser)."""
        target = spots_at(np.asarray(q) / 2)
        if target is not None:
            self.loop.set_target(target)
            self.loop.start()
            self.target = target
        self.arm()
        self.hold_fire(n)

    @rule()
    def arm(self):
        try:
            state = self.loop.arm()
        except SafetyError:
            assert self.latched and self.loop.faults
            return
        assert not self.latched and state in ("ready", "emitting")
        self.armed = True
        self.hb_t, self.hb_fire = self.loop.clock(), False  # arming is a heartbeat

    @rule()
    def disarm(self):
        assert self.loop.disarm() == "standby"
        assert not self.bench.treatment.emitting
        self.armed, self.hb_fire = False, False

    @rule(fire=st.booleans())
    def heartbeat(self, fire):
        self.loop.heartbeat(fire)
        self.hb_t, self.hb_fire = self.loop.clock(), fire

    @rule(k=st.integers(1, 40))
    def run(self, k):
        self._run(k)

    @rule(n=st.integers(1, 10), fire=st.sampled_from([True, True, False]))
    def hold_fire(self, n, fire=True):
        """The operator is there for n x 50 ms, holding the fire button or not."""
        for _ in range(n):
            self.heartbeat(fire)
            self._run(HEARTBEAT_EVERY)

    @precondition(lambda self: self.armed)
    @rule(k=st.integers(120, 220))
    def walk_away(self, k):
        """The operator leaves: no heartbeat for k periods (the timeout is 150)."""
        self._run(k)

    @rule(near=st.booleans(), q=st.tuples(angle, angle), dq=st.tuples(small, small))
    def set_target(self, near, q, dq):
        if near:
            q = np.clip(self.bench.driver.command_rad + np.asarray(dq), -LIMIT_RAD, LIMIT_RAD)
        target = spots_at(q)
        if target is None:
            return
        try:
            self.loop.set_target(target)
            self.loop.start()
        except SafetyError:
            in_zone = any(in_polygon(poly, target[c], margin=1e-3) for c, poly in self.zones)
            assert self.latched or in_zone, (self.loop.faults, self.zones)
            return
        assert not self.latched
        assert not any(in_polygon(poly, target[c]) for c, poly in self.zones)
        self.target = target

    @rule(cam=camera, where=st.sampled_from(["spot", "target", "anywhere"]),
          offset=st.tuples(st.floats(-4, 4), st.floats(-4, 4)),
          radii=st.lists(st.floats(2.0, 30.0), min_size=3, max_size=8),
          simple=st.booleans(), spin=st.floats(0, 6.3))
    def add_zone(self, cam, where, offset, radii, simple, spin):
        if where == "spot" and self.bench.truth()[1][cam].visible:
            centre = self.bench.truth()[1][cam].uv_px
        elif where == "target" and self.target is not None:
            centre = self.target[cam]
        else:
            centre = np.array([320.0, 240.0])
        centre = centre + np.asarray(offset)
        n = len(radii)
        k = np.arange(n) if simple else np.argsort(np.asarray(radii) * 7.3 % 1.0)
        ang = spin + 2 * np.pi * k / n
        poly = centre + np.column_stack([radii * np.cos(ang), radii * np.sin(ang)])
        try:
            zone = self.loop.add_zone(cam, poly.tolist())
        except ValueError:  # self-intersecting (shuffled vertices) or too small
            return
        self.zones.append((cam, zone.polygon_px.copy()))

    @precondition(lambda self: self.armed)
    @rule(cam=camera, on_spot=st.booleans(), half=st.floats(0.6, 6.0), k=st.integers(5, 40))
    def zone_here(self, cam, on_spot, half, k):
        """The surgeon draws a small square on the spot (or the target) while treating."""
        view = self.bench.truth()[1][cam]
        if on_spot and view.visible:
            u, v = view.uv_px
        elif self.target is not None:
            u, v = self.target[cam]
        else:
            return
        square = [(u - half, v - half), (u + half, v - half), (u + half, v + half),
                  (u - half, v + half)]
        zone = self.loop.add_zone(cam, square)
        self.zones.append((cam, zone.polygon_px.copy()))
        self._run(k)

    @rule()
    def clear_zones(self):
        self.loop.zones.clear()
        self.zones = []

    @rule(cam=camera)
    def occlude(self, cam):
        self.bench.occluded.add(cam)
        self.occluded.add(cam)

    @rule(cam=camera)
    def unocclude(self, cam):
        self.bench.occluded.discard(cam)
        self.occluded.discard(cam)

    @rule(cam=camera)
    def freeze(self, cam):
        self.bench.frozen.add(cam)
        self.frozen.add(cam)

    @rule(cam=camera)
    def unfreeze(self, cam):
        self.bench.frozen.discard(cam)
        self.frozen.discard(cam)

    @rule(cam=camera, frozen=st.booleans(), k=st.integers(1, 30))
    def glitch(self, cam, frozen, k):
        """A camera blocked (or frozen) for k frames, the operator holding fire."""
        self.heartbeat(True)
        (self.freeze if frozen else self.occlude)(cam)
        self._run(k)
        (self.unfreeze if frozen else self.unocclude)(cam)
        self._run(3)

    @rule(near=st.booleans(), q=st.tuples(angle, angle), dq=st.tuples(small, small),
          n=st.integers(1, 10), fix=st.booleans())
    def restart(self, near, q, dq, n, fix):
        """The operator resets, arms, sets a target and holds fire for n x 50 ms (``fix``:
        the blocked and frozen cameras were fixed first, and one frame went by)."""
        if fix:
            for c in CAMS:
                self.unocclude(c)
                self.unfreeze(c)
            self._step()
        self.reset()
        self.arm()
        self.set_target(near, q, dq)
        self.hold_fire(n)

    @rule()
    def emergency_stop(self):
        self.loop.emergency_stop()
        assert not self.bench.treatment.emitting and self.loop.laser == "standby"
        assert "stop" in [f.code for f in self.loop.faults]
        assert self.loop.state in ("stopped", "fault") and not self.loop.enabled
        assert self.loop.pending_goals == 0
        self.armed, self.latched, self.hb_fire = False, True, False

    @rule()
    def reset(self):
        try:
            self.loop.reset()
        except SafetyError:
            assert any(a > STALE_S for a in self.last_ages.values()), self.last_ages
            return
        assert not self.loop.faults
        self.latched = False
        assert (self.loop.laser != "standby") == self.armed

    @rule(cam=camera)
    def inject_nan(self, cam):
        real = self.bench.ideal_spots

        def nan_spots():
            s = real()
            s[cam] = np.array([np.nan, 1.0])
            return s

        self.bench.ideal_spots = nan_spots
        self.nan_cam = cam
        try:
            self._step()
        finally:
            del self.bench.ideal_spots
            self.nan_cam = None

    @invariant()
    def output_matches_state(self):
        assert self.bench.treatment.emitting == (self.loop.laser == "emitting")
        if self.loop.faults:
            assert self.loop.laser == "standby"


def _zone_drawn_on_the_spot_while_emitting() -> None:
    """A fixed sequence of the machine's own rules, with the same checks after every step:
    emitting on a target, the surgeon draws a zone on the spot and goes on holding fire."""
    machine = LaserSafetyMachine()
    machine.start_somewhere(q=(0.01, -0.01), n=6)
    assert machine.loop.laser == "emitting", machine.loop.interlock.conditions
    machine.zone_here(cam="left", on_spot=True, half=3.0, k=10)
    machine.hold_fire(n=3)
    machine.output_matches_state()
    assert machine.loop.laser == "ready", machine.loop.interlock.conditions


@pytest.mark.timeout(240)
def test_laser_emits_only_when_every_condition_holds():
    for k in STATS:
        STATS[k] = 0
    run_state_machine_as_test(
        LaserSafetyMachine,
        settings=settings(max_examples=40, stateful_step_count=35, deadline=None,
                          derandomize=True, database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow]),
    )
    print(STATS)
    # Not vacuous: the laser did emit and faults did latch in the generated runs.
    assert STATS["emitting"] > 500, str(STATS)
    assert STATS["faults"] > 100, str(STATS)
    # Zones blocking an emission: in a fixed run as well. Derandomised Hypothesis still
    # draws some values from the constants of the modules loaded so far, so the generated
    # runs change with what the test session imported before this test (between 0 and
    # 1460 zone-blocked steps were seen for the same code).
    generated = STATS["zone_blocked"]
    _zone_drawn_on_the_spot_while_emitting()
    assert STATS["zone_blocked"] > generated, str(STATS)
