"""The tissue learned under a moving spot: :mod:`servo.spot_background` and
``SpotDetector(learn_background=True)`` (issue 12: the detector's texture bias was the
speed error left on rendered frames).

Frames come from the tests' own scene generator (``tests/_spots.py``, independent of the
detector and of ``servo.sim.render``): textured tissue with vessels and an illumination
gradient, the spot drawn where the test puts it, fresh sensor noise in every frame. The
truth is where the spot was drawn.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from servo.detect import SpotDetector
from servo.loop import LoopConfig
from servo.spot_background import BackgroundConfig, SpotBackground

from ._spots import SpotSpec, make_scene, render_local, to_gray

STEP_PX = 0.2  # the spot's move per frame (100 px/s at 500 frames/s)


def _scene(seed: int):
    rng = np.random.default_rng(seed)
    return rng, make_scene(rng, black=False, blotch=0.2, blotch_px=12.0, grain=3.0,
                           noise_sigma=2.0)


def _spot(uv, amplitude: float) -> SpotSpec:
    return SpotSpec(u=float(uv[0]), v=float(uv[1]), sigma_major_px=2.5, sigma_minor_px=2.3,
                    angle_rad=0.3, amplitude=amplitude)


def _error_px(spot, uv) -> float:
    return np.nan if spot is None else float(np.hypot(spot.u - uv[0], spot.v - uv[1]))


def _run(scene, rng, detectors: dict, points, *, amplitude: float, mono: bool) -> dict:
    """Track the spot through ``points`` with each detector (same frames); errors (px)."""
    errors = {name: [] for name in detectors}
    for uv in points:
        frame = render_local(scene, rng, _spot(uv, amplitude), mono=mono)
        for name, det in detectors.items():
            errors[name].append(_error_px(det.detect(frame), uv))
    return {name: np.array(e) for name, e in errors.items()}


def _line(seed: int, n: int, start: int = 0) -> np.ndarray:
    rng = np.random.default_rng(1000 + seed)
    p0 = np.array([250.0, 200.0]) + rng.uniform(-20, 20, 2)
    ang = rng.uniform(0, 2 * np.pi)
    d = np.array([np.cos(ang), np.sin(ang)])
    return p0 + STEP_PX * np.arange(start, start + n)[:, None] * d


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2)))


@pytest.mark.parametrize(("mono", "amplitude"), [(False, 600.0), (True, 200.0)],
                         ids=["bgr-saturated", "grey"])
def test_a_moving_spot_is_measured_against_the_tissue_learned_before_it_came(mono, amplitude):
    """60 px of a straight move; the last 30 px (the first 30 px cross the start, which the
    spot never uncovered): the learned background takes the texture out of the error."""
    for seed in range(4):
        rng, scene = _scene(seed)
        dets = {"plane": SpotDetector(), "learned": SpotDetector(learn_background=True)}
        err = _run(scene, rng, dets, _line(seed, 300), amplitude=amplitude, mono=mono)
        plane, learned = err["plane"][150:], err["learned"][150:]
        assert not np.isnan(learned).any(), f"seed {seed}: lost"
        both = ~np.isnan(plane)  # the plane loses a spot on a vessel now and then
        assert both.sum() > 100, (seed, both.sum())
        assert _rms(learned) < 0.045, (seed, _rms(learned), _rms(plane[both]))
        assert _rms(learned[both]) < 0.6 * _rms(plane[both]), (seed, _rms(learned[both]),
                                                                _rms(plane[both]))
        assert learned.max() < 0.25, (seed, learned.max())


def test_a_spot_standing_still_is_measured_as_without_learning():
    """Its own window is never uncovered: the plane, as before, to the last bit."""
    rng, scene = _scene(7)
    dets = {"plane": SpotDetector(), "learned": SpotDetector(learn_background=True)}
    uv = np.array([300.3, 220.6])
    for _ in range(60):
        frame = render_local(scene, rng, _spot(uv, 400.0))
        a, b = dets["plane"].detect(frame), dets["learned"].detect(frame)
        assert (a.u, a.v, a.size_px, a.noise) == (b.u, b.v, b.size_px, b.noise)
    assert dets["learned"].background.known_fraction > 0.0  # it did learn around the spot


@pytest.mark.parametrize("shift_px", [3, 6])
def test_tissue_that_moved_is_measured_with_the_plane_again(shift_px):
    """After the tissue moved by a few px the learned background no longer fits: the spot
    is measured as without it (not with the stale tissue); after a clear misfit the square
    around the spot is learned again."""
    for seed in range(3):
        rng, scene = _scene(seed)
        dets = {"plane": SpotDetector(), "learned": SpotDetector(learn_background=True)}
        path = _line(seed, 260)
        _run(scene, rng, dets, path[:200], amplitude=600.0, mono=False)
        known = dets["learned"].background.known_fraction
        moved = dataclasses.replace(scene, clean=np.roll(scene.clean, (shift_px, shift_px),
                                                         axis=(0, 1)), base=None)
        # (Learned once the spot moved 0.5 px: the third frame.)
        first = _run(moved, rng, dets, path[200:203], amplitude=600.0, mono=False)
        if shift_px >= 6:  # a clear misfit: the square is learned again at once
            assert dets["learned"].background.known_fraction < known
        err = _run(moved, rng, dets, path[203:], amplitude=600.0, mono=False)
        err = {k: np.concatenate([first[k], e]) for k, e in err.items()}
        plane, learned = err["plane"], err["learned"]
        assert not np.isnan(learned).any()
        assert _rms(learned) <= 1.05 * _rms(plane) + 0.002, (seed, _rms(learned), _rms(plane))
        assert learned.max() <= plane.max() + 0.02, (seed, learned.max(), plane.max())


def test_a_brighter_exposure_starts_the_learning_again():
    rng, scene = _scene(3)
    det = SpotDetector(learn_background=True)
    path = _line(3, 240)
    _run(scene, rng, {"learned": det}, path[:200], amplitude=600.0, mono=False)
    known = det.background.known_fraction
    brighter = dataclasses.replace(scene, clean=scene.clean * 1.15, base=None)
    plain = SpotDetector()
    _run(brighter, rng, {"learned": det, "plane": plain}, path[200:203], amplitude=600.0,
         mono=False)
    assert det.background.known_fraction < known  # started again
    err = _run(brighter, rng, {"learned": det, "plane": plain}, path[203:],
               amplitude=600.0, mono=False)
    assert _rms(err["learned"]) <= 1.05 * _rms(err["plane"]) + 0.002


def test_a_spot_the_detector_did_not_report_is_not_learned_as_tissue():
    """A second, untracked spot appears 24 px beside the tracked one, on tissue already
    learned: its light is not taken into the learned tissue."""
    rng, scene = _scene(5)
    det = SpotDetector(learn_background=True)
    path = _line(5, 200)
    _run(scene, rng, {"learned": det}, path[:120], amplitude=300.0, mono=True)
    d = (path[1] - path[0]) / STEP_PX
    other = path[140] + 24.0 * np.array([-d[1], d[0]])
    ou, ov = np.rint(other).astype(int)
    truth = to_gray(scene.clean)[ov - 2:ov + 3, ou - 2:ou + 3]
    before = det.background.window(ou - 2, ov - 2, ou + 3, ov + 3, scene.valid.shape)
    assert before is not None, "the test needs the second spot on learned tissue"
    before = before.copy()
    for uv in path[120:]:
        frame = render_local(scene, rng, _spot(uv, 300.0), mono=True)
        extra = render_local(scene, rng, _spot(other, 300.0), mono=True)
        frame = np.maximum(frame, extra)  # both spots in one frame
        spot = det.detect(frame)
        assert _error_px(spot, uv) < 0.3  # it kept tracking the first spot
    after = det.background.window(ou - 2, ov - 2, ou + 3, ov + 3, scene.valid.shape)
    assert after is not None
    assert np.abs(after - before).max() < 1.0, np.abs(after - before).max()
    assert np.abs(after - truth).max() < 2.0


def test_the_learned_mean_is_the_mean_of_the_frames_that_saw_the_tissue():
    """Exact for the first 1 / rate frames learned; a frame is learned once the spot moved
    ``step_px``; the disk around the spot is not learned; the square is ``update_half_px``
    around it."""
    bg = SpotBackground(BackgroundConfig(update_half_px=20, exclusion_min_px=6.0,
                                         exclusion_sigmas=1.0, step_px=0.5))
    rng = np.random.default_rng(0)
    frames = [rng.normal(100.0, 3.0, (120, 160)).astype(np.float32) for _ in range(6)]
    for k, f in enumerate(frames):
        bg.learn(f, 80.0 + 0.6 * k, 60.0, sigma_px=2.0, noise=3.0)  # 80 .. 83 px
    assert bg.window(70, 50, 91, 71, (120, 160)) is None  # the disk: never learned
    ring = bg.window(90, 50, 100, 70, (120, 160))  # 7-20 px right of the spot: every frame
    assert ring is not None
    expect = np.mean([f[50:70, 90:100] for f in frames], axis=0)
    np.testing.assert_allclose(ring, expect, atol=1e-4)
    assert bg.window(104, 50, 108, 55, (120, 160)) is None  # beyond the square
    assert bg.window(90, 50, 100, 70, (121, 160)) is None  # another frame size
    still = frames[0] + 50.0
    bg.learn(still, 83.1, 60.0, sigma_px=2.0, noise=3.0)  # moved 0.1 px: not learned
    np.testing.assert_allclose(bg.window(90, 50, 100, 70, (120, 160)), expect, atol=1e-4)


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"rate": 0.0}, "rate"), ({"rate": 1.5}, "rate"), ({"min_count": 0}, "min_count"),
    ({"update_half_px": 3}, "update_half_px"), ({"exclusion_sigmas": -1.0}, "exclusion_sigmas"),
    ({"step_px": 0.0}, "step_px"), ({"every_frames": 0}, "every_frames"),
    ({"exclusion_min_px": 40.0}, "exclusion_min_px"), ({"changed_sigmas": float("nan")},
                                                       "changed_sigmas"),
])
def test_bad_background_settings_are_refused_by_name(kwargs, name):
    with pytest.raises(ValueError, match=name):
        BackgroundConfig(**kwargs)


def test_the_switches_refuse_what_is_not_a_bool():
    with pytest.raises(ValueError, match="learn_background"):
        SpotDetector(learn_background="yes")
    with pytest.raises(ValueError, match="learn_background"):
        LoopConfig(learn_background=1)


def test_the_loop_learns_only_without_tissue_tracking():
    from servo.loop import ServoLoop
    from servo.sim import SimulatedBench
    from servo.sim.render import RenderConfig
    from servo.tissue_tracking import TissueTracker

    bench = SimulatedBench(render=RenderConfig())
    cal = bench.calibrate()
    still = ServoLoop(bench, bench.rig.steering, calibration=cal)
    assert all(d.background is not None for d in still._detectors.values())
    off = ServoLoop(bench, bench.rig.steering, calibration=cal,
                    config=LoopConfig(learn_background=False))
    assert all(d.background is None for d in off._detectors.values())
    moving = ServoLoop(bench, bench.rig.steering, calibration=cal,
                       tracking=TissueTracker(("left", "right")))
    assert all(d.background is None for d in moving._detectors.values())


def test_a_cornered_path_on_rendered_tissue_is_followed_at_its_speed():
    """The loop (mono, rendered bench: textured tissue, noise, the detector) on a zig-zag of
    the test's own: with the learned tissue the speed over every cruise interval (slope of
    the true spot's progress) is within 1 % (0.7 % measured) and the cross-track mean is
    about half of the plane's (0.030 against 0.056 px)."""
    from servo.sim import SimulatedBench
    from servo.sim.render import RenderConfig
    from tools.path_benchmark import run_path, truth_for_path

    bench = SimulatedBench(render=RenderConfig())
    cal = bench.calibrate()
    c = bench.ideal_spots()["left"] + np.array([-25.0, 10.0])
    zig = c + np.array([[0, 0], [30, -20], [60, 0], [90, -20], [120, 0]], float) * 0.8
    truth = truth_for_path(bench, zig)
    assert truth is not None
    runs = {learn: run_path(bench, cal, "mono", zig, truth, speed_px_s=100.0,
                            learn_background=learn) for learn in (True, False)}
    learned, plane = runs[True], runs[False]
    assert learned["speed_error_fit_max"] < 0.01, (learned, plane)
    assert learned["cross_track_mean_px"] < 0.04, learned
    assert learned["cross_track_mean_px"] < 0.7 * plane["cross_track_mean_px"], (learned, plane)
    assert learned["cross_track_max_px"] < 0.25, learned


def test_the_console_learns_where_the_tissue_stays_still():
    """auto: on on the still simulated bench, off on moving simulated tissue (where it
    would slide under the spot: measured, detection p99 0.48 against 0.46 px, max 1.4
    against 0.77 px, with breathing and pulsation and no tissue tracking); "on" / "off" as
    told."""
    from app.runtime import Console, ConsoleOptions
    from servo.assemble import sim_bench

    consoles = {
        "still auto": Console(ConsoleOptions(images=False)),
        "still off": Console(ConsoleOptions(images=False, learn_background="off")),
        "moving auto": Console(ConsoleOptions(images=False, tissue_tracking="off"),
                               bench=sim_bench(tissue_motion="breathing")),
        "moving on": Console(ConsoleOptions(images=False, tissue_tracking="off",
                                            learn_background="on"),
                             bench=sim_bench(tissue_motion="breathing")),
    }
    try:
        learns = {k: c.state()["learn_background"] for k, c in consoles.items()}
        assert learns == {"still auto": True, "still off": False, "moving auto": False,
                          "moving on": True}, learns
        with pytest.raises(ValueError, match="learn_background"):
            Console(ConsoleOptions(images=False, learn_background="yes"))
    finally:
        for c in consoles.values():
            c.stop()


def test_asking_a_rendered_bench_for_its_ground_truth_leaves_its_frames_alone():
    """Found with this module's experiments: ``ideal_spots()`` between two steps of a
    rendered bench with a camera rate put the exact spot where the last frame was kept, and
    the next step's camera read failed (``internal_error``)."""
    from servo.loop import ServoLoop
    from servo.sim import SimulatedBench

    bench = SimulatedBench(camera_fps=100.0)
    loop = ServoLoop(bench, calibration=bench.calibrate())
    loop.start()
    for _ in range(12):
        assert bench.ideal_spots()["left"] is not None
        tel = loop.step()
        assert tel.faults == (), tel.faults
        assert tel.spots["left"] is not None
