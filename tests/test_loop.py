"""Closed loop on rendered images: convergence with noise, spot loss, goal queue,
telemetry."""

from __future__ import annotations

import numpy as np
import pytest

from servo.goals import LeadGoal, PathGoal, PointGoal
from servo.loop import LoopConfig, ServoLoop
from servo.sim import SimulatedBench
from servo.sim.render import RenderConfig

from ._runs import random_move


@pytest.fixture(scope="module")
def bench_and_cal():
    # No specular streaks here: a spot driven onto a highlight is (rightly) reported lost,
    # which tests/test_detect.py covers; these tests are about the loop.
    bench = SimulatedBench(render=RenderConfig(specular=False))
    return bench, bench.calibrate()


def _truth_error(bench, target):
    ideal = bench.ideal_spots()
    return {c: float(np.linalg.norm(ideal[c] - target[c])) for c in target}


def _servo_from_random_starts(bench, loop, *, seed: int, starts: int = 3) -> None:
    """The loop (stereo) converges from ``starts`` random mirror angles to a random target,
    the true spot ending < 0.2 px from it in both images."""
    rng = np.random.default_rng(seed)
    for _ in range(starts):
        q0, target = random_move(bench.rig, rng, min_px=60.0, limit_rad=0.06)
        bench.driver.command_angles(q0)
        bench.settle(0.1)
        loop.set_target(target)
        loop.start()
        tel = loop.run(1200)
        assert tel[-1].state == "converged", tel[-1]
        assert max(_truth_error(bench, target).values()) < 0.2


@pytest.mark.parametrize("mode", ["mono", "stereo"])
@pytest.mark.parametrize("law", ["geodesic", "linear"])
def test_rendered_loop_converges_under_0p2_px(bench_and_cal, mode, law):
    """Images + noise + detector + estimated F: the true spot ends < 0.2 px from the
    target in every camera of the mode, from several random starts."""
    bench, cal = bench_and_cal
    rng = np.random.default_rng([len(mode), len(law)])  # reproducible per case
    for _ in range(3):
        q0, target = random_move(bench.rig, rng, min_px=60.0, limit_rad=0.06)
        bench.driver.command_angles(q0)
        bench.settle(0.1)
        loop = ServoLoop(bench, bench.rig.steering, calibration=cal,
                         config=LoopConfig(mode=mode, law=law))
        want = {c: target[c] for c in loop.config.cameras}
        loop.set_target(want)
        loop.start()
        tel = loop.run(900)
        assert tel[-1].state == "converged", tel[-1]
        err = _truth_error(bench, want)
        assert max(err.values()) < 0.2, err


def test_spot_lost_one_frame_holds_two_frames_latch_a_fault(bench_and_cal):
    bench, cal = bench_and_cal
    bench.driver.command_angles(np.array([0.04, -0.03]))
    bench.settle(0.1)
    target = SimulatedBench(bench.rig, render=None, initial_rad=(-0.03, 0.03)).ideal_spots()
    loop = ServoLoop(bench, bench.rig.steering, calibration=cal)
    loop.set_target(target)
    loop.start()
    loop.run(50)
    # One frame without the spot: the mirror is held for that frame, then servoing resumes.
    bench.occluded.add("right")
    tel = loop.step()
    assert tel.state == "spot_lost" and tel.event == "spot_lost"
    assert np.allclose(tel.omega_rad_s, 0.0)
    bench.occluded.clear()
    tel = loop.step()
    assert tel.event == "spot_found" and tel.state == "servoing"
    # Two frames: a latched fault; the mirror stays where it was, even once the spot is back.
    bench.occluded.add("right")
    tel = loop.run(2)
    assert tel[1].state == "fault" and tel[1].event == "fault" and "spot_lost" in tel[1].faults
    held = bench.driver.angles_rad
    bench.occluded.clear()
    tel = loop.run(100)
    assert all(t.state == "fault" and np.allclose(t.omega_rad_s, 0.0) for t in tel)
    np.testing.assert_allclose(bench.driver.angles_rad, held, atol=1e-5)  # did not move
    assert loop.pending_goals == 0
    loop.reset()
    loop.set_target(target)
    loop.start()
    tel = loop.run(700)
    assert tel[-1].state == "converged"


def test_goals_are_visited_in_order(bench_and_cal):
    bench, cal = bench_and_cal
    bench.driver.command_angles(np.zeros(2))
    bench.settle(0.1)
    pts = [SimulatedBench(bench.rig, render=None, initial_rad=q).ideal_spots()
           for q in ((0.03, 0.02), (-0.02, 0.04), (0.0, -0.03))]
    loop = ServoLoop(bench, bench.rig.steering, calibration=cal)
    loop.queue_targets(pts)
    assert loop.pending_goals == 3
    loop.start()
    tel = loop.run(2500)
    events = [t.event for t in tel if t.event in ("goal_reached", "converged")]
    assert events[:3] == ["goal_reached", "goal_reached", "converged"]
    seen = []
    for t in tel:
        tl = t.targets["left"]
        if not seen or seen[-1] != tl:
            seen.append(tl)
    assert seen == [tuple(p["left"]) for p in pts]


def test_lead_goal_converges_in_both_images_with_a_poor_match(bench_and_cal):
    """Stereo target set in the left image with a follower pixel 1.5 px off along the
    epipolar line (a bad stereo match): both images still converge (< 0.2 px)."""
    bench, cal = bench_and_cal
    bench.driver.command_angles(np.array([0.03, 0.03]))
    bench.settle(0.1)
    truth = SimulatedBench(bench.rig, render=None, initial_rad=(-0.02, -0.03)).ideal_spots()
    line = cal.F_left_right @ np.r_[truth["left"], 1.0]
    along = np.array([-line[1], line[0]]) / np.hypot(line[0], line[1])
    hint = {"left": truth["left"], "right": truth["right"] + 1.5 * along}
    loop = ServoLoop(bench, bench.rig.steering, calibration=cal)
    loop.add_goal(LeadGoal(PointGoal(hint), "left", "right", cal.F_left_right))
    loop.start()
    tel = loop.run(1000)
    assert tel[-1].state == "converged"
    err = _truth_error(bench, truth)
    assert max(err.values()) < 0.2, err


def test_path_goal_reaches_its_end(bench_and_cal):
    bench, cal = bench_and_cal
    bench.driver.command_angles(np.zeros(2))
    bench.settle(0.1)
    start = bench.ideal_spots()["left"]
    path = np.array([start, start + [80.0, 0.0], start + [80.0, 60.0]])
    loop = ServoLoop(bench, bench.rig.steering, calibration=cal,
                     config=LoopConfig(mode="mono"))
    goal = PathGoal({"left": path}, speed_px_s=120.0)
    loop.add_goal(goal)
    loop.start()
    tel = loop.run(int((goal.duration_s + 1.0) / 0.002))
    assert tel[-1].state == "converged"
    assert np.linalg.norm(np.array(tel[-1].spots["left"]) - path[-1]) < 0.2


def test_telemetry_record_is_complete(bench_and_cal):
    bench, cal = bench_and_cal
    loop = ServoLoop(bench, bench.rig.steering, calibration=cal)
    loop.set_target(bench.ideal_spots())
    loop.start()
    rec = loop.step().to_json()
    for k in ("t", "servo", "spots", "targets", "errors", "error_px", "omega", "mirror_rad",
              "command_rad", "volts"):
        assert k in rec
    assert set(rec["spots"]) == {"left", "right"}


def test_bad_targets_and_settings_are_refused(bench_and_cal):
    bench, cal = bench_and_cal
    loop = ServoLoop(bench, bench.rig.steering, calibration=cal)
    with pytest.raises(ValueError, match="right"):
        loop.set_target({"left": (100.0, 100.0)})
    with pytest.raises(ValueError, match="finite"):
        loop.set_target({"left": (np.nan, 1.0), "right": (1.0, 1.0)})
    with pytest.raises(ValueError, match="gain"):
        loop.configure(gain=-2.0)
    assert loop.config.gain == 10.0
    with pytest.raises(ValueError, match="unknown"):
        loop.configure(speed=1)
    with pytest.raises(ValueError, match="calibration"):
        ServoLoop(bench, bench.rig.steering, calibration=None)


def test_late_step_holds_in_standby_and_latches_when_armed():
    from servo.safety import SafetyConfig

    bench = SimulatedBench(render=None, initial_rad=(0.03, -0.02))
    target = SimulatedBench(bench.rig, render=None, initial_rad=(-0.02, 0.03)).ideal_spots()
    loop = ServoLoop(bench, bench.rig.steering, calibration=bench.calibrate(),
                     safety=SafetyConfig(overrun_s=0.5))  # wall time alone: never
    loop.set_target(target)
    loop.start()
    loop.run(20)
    # Standby: the late step holds the mirror (no command) and servoing goes on.
    tel = loop.step(late_s=1.0)
    assert tel.event == "overrun" and not tel.faults and np.allclose(tel.omega_rad_s, 0)
    assert bench.driver.status().held and loop.overruns == 1
    tel = loop.step()
    assert tel.state == "servoing" and not np.allclose(tel.omega_rad_s, 0)
    # Armed: the same lateness is a latched fault, laser standby in that step.
    loop.arm()
    tel = loop.step(late_s=1.0)
    assert "loop_overrun" in tel.faults and tel.laser == "standby" and tel.state == "fault"


def test_camera_slower_than_the_loop(bench_and_cal):
    """``SimulatedBench(camera_fps=100)``: between two exposures ``grab`` returns the same
    frames (ages under one frame interval, so never stale), the loop detects each frame
    once, and servoing still ends < 0.2 px from the target (stereo, from random starts)."""
    _, cal = bench_and_cal
    bench = SimulatedBench(render=RenderConfig(specular=False), camera_fps=100.0)
    loop = ServoLoop(bench, bench.rig.steering, calibration=cal, config=LoopConfig())
    calls = []
    default = loop._detect
    loop._detect = lambda c, img: (calls.append(c), default(c, img))[1]
    frames = []
    for _ in range(25):  # 50 ms of bench time at 2 ms per step
        loop.step()
        frames.append(loop.last_frames["left"])
        assert max(bench.cameras.frame_ages_s().values()) < 0.01 + 1e-9
    new = [i for i in range(1, 25) if frames[i] is not frames[i - 1]]
    assert new == [5, 10, 15, 20], new  # a new exposure every 5 steps (10 ms)
    assert calls.count("left") == calls.count("right") == 5  # one detection per exposure
    _servo_from_random_starts(bench, loop, seed=11)
    # One exposure without the spot (5 loop steps) is one lost frame: held, not a fault;
    # two exposures latch spot_lost.
    loop.arm()
    loop.heartbeat(False)
    while bench.time_s + 1e-9 < bench._next_exposure_s:
        loop.step()
    bench.occluded.add("right")
    held = [loop.step() for _ in range(5)]
    assert all(t.state == "spot_lost" and not t.faults for t in held), held[-1]
    tel = [loop.step() for _ in range(5)]
    assert "spot_lost" in tel[-1].faults, tel[-1]
    with pytest.raises(ValueError, match="camera_fps"):
        SimulatedBench(render=None, camera_fps=0.0)


def test_pipelined_readout_delivers_each_exposure_after_its_readout(bench_and_cal):
    """``readout="pipelined"`` (the console's benches): an exposure is rendered in a worker
    from the mirror's angles at the exposure and handed over by the first grab 4 ms
    (``readout_s``) later, stamped with the exposure time. Against the same bench rendering
    in the grab (``"sync"``) driven by the same mirror moves: every frame is the same image
    with the same stamp, two 2 ms grabs later; and the loop still servos to < 0.2 px."""
    benches = {r: SimulatedBench(render=RenderConfig(specular=False), camera_fps=100.0,
                                 readout=r) for r in ("sync", "pipelined")}
    seen: dict[str, dict[int, tuple[int, float, np.ndarray]]] = {r: {} for r in benches}
    for k in range(40):
        q = (0.002 * np.sin(0.2 * k), 0.0015 * k / 40)  # the mirror moves all the time
        for r, b in benches.items():
            b.driver.command_angles(q)
            f = b.cameras.grab()["left"]
            seen[r].setdefault(f.seq, (k, f.stamp_s, f.image))
            b.advance(0.002)
    sync, pipe = seen["sync"], seen["pipelined"]
    assert len(pipe) >= 8 and set(pipe) <= set(sync)
    for seq, (k, stamp, image) in pipe.items():
        k_sync, stamp_sync, image_sync = sync[seq]
        assert stamp == stamp_sync and np.array_equal(image, image_sync), seq
        # The first exposure (no frame to give yet) is rendered in the grab.
        assert k == k_sync + (0 if seq == min(pipe) else 2), (seq, k, k_sync)
    with pytest.raises(ValueError, match="readout"):
        SimulatedBench(render=None, readout="async")
    with pytest.raises(ValueError, match="readout_s"):
        SimulatedBench(render=None, camera_fps=100.0, readout="pipelined", readout_s=0.01)
    _, cal = bench_and_cal
    bench = benches["pipelined"]
    loop = ServoLoop(bench, bench.rig.steering, calibration=cal, config=LoopConfig())
    _servo_from_random_starts(bench, loop, seed=12)
    bench.close()


def test_spot_exposure_advice_per_camera(bench_and_cal):
    """The loop reports each camera's last spot's saturation, contrast and advice, by that
    camera's detector thresholds; no spot, no advice."""
    from servo.detect import Spot

    bench, cal = bench_and_cal
    loop = ServoLoop(bench, calibration=cal, config=LoopConfig(mode="stereo"))
    loop.step()
    exposure = loop.spot_exposure()
    for cam in ("left", "right"):
        assert exposure[cam]["advice"] == "saturated"  # the simulated spot clips
        assert exposure[cam]["saturation"] > 0.25
    dim = Spot(u=1.0, v=1.0, size_px=2.0, confidence=0.5, peak=20.0, background=150.0,
               contrast=20.0 / 150.0)
    loop.last_spots = {"left": dim, "right": None}
    assert loop.spot_exposure() == {
        "left": {"saturation": 0.0, "contrast": 0.133, "advice": "too_dim"}, "right": None}
