"""Moving tissue (issue 13): the simulated motion, its rendering, and the tissue tracking
that keeps targets, paths and zones on the tissue, against the bench's ground truth.

The ground truth is computed independently of the tracking: a tissue point is named by its
material coordinates (:mod:`servo.sim.motion`), placed in the world by the motion model, and
projected into a camera through the mirror's reflection (``w_D``), not by ray tracing.
"""

from __future__ import annotations

import numpy as np
import pytest

from servo.geometry import transform_points
from servo.goals import PathGoal
from servo.loop import LoopConfig, ServoLoop
from servo.sim import SimulatedBench
from servo.sim.motion import MovingSurface, TissueMotion, tissue_motion
from servo.sim.render import _mirror_rays, _texture_maps
from servo.tissue_tracking import TissueTracker, TrackingConfig

from ._spots import ring_mask

PERIOD_S = 0.002


def _project(bench: SimulatedBench, camera: str, X_mm: np.ndarray) -> np.ndarray:
    """Pixel (2,) of a world point seen through the auxiliary mirror (its mirror image)."""
    return bench.rig.cameras[camera].project(
        transform_points(bench.rig.aux.w_D, np.atleast_2d(X_mm)))[0]


def _moving_bench(preset: str = "all", **kw) -> SimulatedBench:
    return SimulatedBench(tissue_motion=tissue_motion(preset), camera_fps=100.0, **kw)


# -- the motion model -------------------------------------------------------------------------
def test_presets_have_the_asked_amplitudes_and_frequencies():
    t = np.arange(0.0, 20.0, 0.005)
    breath = tissue_motion("breathing", breathing_mm=2.0)
    d = np.array([breath.offset_stn_mm(x) for x in t])
    assert np.linalg.norm(d, axis=1).max() == pytest.approx(2.0, abs=1e-3)
    spectrum = np.abs(np.fft.rfft(d[:, 0]))
    f = np.fft.rfftfreq(len(t), 0.005)
    assert f[np.argmax(spectrum[1:]) + 1] == pytest.approx(0.25, abs=0.05)
    pulse = tissue_motion("pulse", pulse_mm=0.2)
    p = np.array([pulse.offset_stn_mm(x) for x in t])
    assert np.linalg.norm(p, axis=1).max() == pytest.approx(0.2, abs=1e-3)
    assert tissue_motion("none") is None
    both = tissue_motion("all")
    assert both.breathing_mm == 2.0 and both.pulse_mm == 0.2 and both.bend_mm > 0
    drift = TissueMotion(drift_mm_s=0.05)  # slow, back and forth over 40 s
    assert np.allclose(drift.offset_stn_mm(0.0), 0.0)
    assert np.linalg.norm(drift.offset_stn_mm(5.0)) == pytest.approx(0.25, abs=1e-9)
    assert np.linalg.norm(drift.offset_stn_mm(10.0)) == pytest.approx(0.5, abs=1e-9)
    assert np.linalg.norm(drift.offset_stn_mm(20.0)) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("kwargs, word", [
    ({"breathing_mm": -1.0}, "breathing_mm"), ({"pulse_hz": 0.0}, "pulse_hz"),
    ({"breathing_dir": (0, 0, 0)}, "breathing_dir"), ({"bend_mm": float("nan")}, "bend_mm"),
])
def test_bad_motion_parameters_are_refused_by_name(kwargs, word):
    with pytest.raises(ValueError, match=word):
        TissueMotion(**kwargs)
    with pytest.raises(ValueError, match="tissue motion"):
        tissue_motion("sneeze")


def test_a_tissue_point_keeps_its_place_on_the_moving_fold():
    """Material points seen at pixels, moved by the model, projected back by the mirror's
    reflection, are found again by ray tracing at every instant (1e-6 mm)."""
    bench = _moving_bench()
    rng = np.random.default_rng(4)
    pts = [bench.tissue_point("left", uv) for uv in rng.uniform([200, 150], [440, 330],
                                                               (12, 2))]
    assert all(p is not None for p in pts)
    rest_X = [bench.tissue_point_mm(p) for p in pts]
    for t in (0.9, 2.9, 3.6):  # near the breathing peaks (0.25 Hz)
        bench.rig.tissue.time_s = t
        moved = 0.0
        for st, X0 in zip(pts, rest_X, strict=True):
            X = bench.tissue_point_mm(st)
            moved = max(moved, float(np.linalg.norm(X - X0)))
            for cam in ("left", "right"):
                back = bench.tissue_point(cam, _project(bench, cam, X))
                assert np.allclose(back, st, atol=1e-6), (t, cam, back, st)
        assert moved > 0.3  # it did move


def test_the_beam_hits_the_moving_surface():
    bench = _moving_bench()
    for t in (0.0, 1.1, 2.6):
        bench.rig.tissue.time_s = t
        X = bench.spot_mm()
        st = bench.rig.tissue.texture_coords(X)[0]
        assert np.allclose(bench.tissue_point_mm(st), X, atol=1e-4)


def test_rendered_texture_map_matches_a_full_ray_trace():
    """The per-frame map (traced every 16 px, interpolated) against every pixel traced."""
    bench = _moving_bench()
    r = bench.renderers["left"]
    cam = bench.rig.cameras["left"]
    u, v = np.meshgrid(np.arange(cam.width_px, dtype=float), np.arange(cam.height_px,
                                                                        dtype=float))
    for t in (0.4, 2.1):
        bench.rig.tissue.time_s = t
        mx, my = r.texture_map()
        _, P, d2, _, inside = _mirror_rays(bench.rig, cam, u, v)
        t2 = bench.rig.tissue.intersect(P, d2)
        ok = inside & np.isfinite(t2)
        ex, ey = _texture_maps(bench.rig.tissue, r._texture, P + np.nan_to_num(t2)[:, None] * d2)
        err = np.hypot(mx.ravel()[ok] - ex[ok], my.ravel()[ok] - ey[ok])
        assert ok.sum() > 150_000 and err.max() < 0.1  # texture px (25 px/mm): 0.004 mm


def test_moving_surface_wraps_a_cap_as_well():
    bench = SimulatedBench(surface="sphere", tissue_motion=tissue_motion("breathing"),
                           camera_fps=100.0)
    assert isinstance(bench.rig.tissue, MovingSurface)
    st = bench.tissue_point("left", (320.0, 240.0))
    bench.rig.tissue.time_s = 1.0
    X = bench.tissue_point_mm(st)
    # The bending's ray intersection is first order along the fold's axis: on a cap whose
    # normal turns away from it, 1e-4 mm off (MovingSurface's docstring).
    assert np.allclose(bench.tissue_point("left", _project(bench, "left", X)), st, atol=5e-4)


# -- tracking ---------------------------------------------------------------------------------
def test_an_anchor_follows_its_tissue_point_in_both_images():
    bench = _moving_bench()
    bench.laser_on = False
    F = bench.calibrate().F_left_right
    tracker = TissueTracker(("left", "right"), F_left_right=F)
    anchors = []

    def feed():
        fr = bench.cameras.grab()
        tracker.update({c: f.image for c, f in fr.items()}, {c: f.stamp_s for c, f in fr.items()},
                       {}, anchors=anchors)

    feed()
    st = bench.tissue_point("left", (330.0, 250.0))
    X = bench.tissue_point_mm(st)
    drawn = {c: _project(bench, c, X) for c in ("left", "right")}
    anchor = tracker.anchor(drawn)
    anchors.append(anchor)
    worst, moved = 0.0, 0.0
    for _ in range(400):  # 4 s at 100 frames/s
        for _ in range(5):
            bench.advance(PERIOD_S)
        feed()
        X = bench.tissue_point_mm(st)
        for c in ("left", "right"):
            truth = _project(bench, c, X)
            worst = max(worst, float(np.hypot(*(anchor.map(c, drawn[c]) - truth))))
            moved = max(moved, float(np.hypot(*(truth - drawn[c]))))
        assert anchor.ok, anchor.reason  # the stereo check raises no false alarm
    assert moved > 30 and worst < 0.3, (moved, worst)
    # A right anchor pushed 3 px across the epipolar lines (about vertical here) no longer
    # names the same tissue point as the left one: the stereo check says so.
    part = anchor._parts["right"]
    A, A_dot, t = part.fit
    part.fit = (A + np.array([[0, 0, 0.0], [0, 0, 3.0]]), A_dot, t)
    assert tracker._epipolar_drift(anchor) > 2.5
    feed()
    assert anchor.ok  # refit from the features: back on the tissue
    part.tracker.pts[:, 1] += 3.0  # every right feature 3 px off: a consistent, wrong map
    part.tracker.update = lambda *a, **k: None  # (frozen there)
    part.tracker.recover = lambda *a, **k: None
    feed()
    assert not anchor.ok and "left and right images disagree" in anchor.reason


def test_an_anchor_needs_texture_around_it():
    bench = _moving_bench()
    bench.laser_on = False
    yy, xx = np.mgrid[0:480, 0:640]
    bench.covers["left"] = np.hypot(xx - 320, yy - 240) < 150  # an instrument's flat shaft
    tracker = TissueTracker(("left",))
    fr = bench.cameras.grab()
    tracker.update({"left": fr["left"].image}, {"left": 0.0}, {})
    from servo.tissue_tracking import AnchorError

    with pytest.raises(AnchorError, match="too little tissue texture"):
        tracker.anchor({"left": np.array([320.0, 240.0])})
    assert tracker.anchor({"left": np.array([320.0, 240.0 + 190.0])}).ok  # the tissue beside


def test_the_local_map_is_the_fit_of_the_inliers_and_leaves_the_outliers_out():
    """The anchor's affine map (RANSAC's inliers, then their least-squares fit) against
    the map the features were moved by, and against OpenCV's own Levenberg-Marquardt
    refinement of the same data."""
    import cv2

    from servo.tissue_tracking import ImageTracker

    bench = _moving_bench()
    bench.laser_on = False
    grey = cv2.cvtColor(bench.cameras.grab()["left"].image, cv2.COLOR_BGR2GRAY)
    tr = ImageTracker(grey, np.array([[320.0, 240.0]]), 0.0)
    n = len(tr.ref_pts)
    assert n >= 20
    rng = np.random.default_rng(7)
    A_true = np.array([[1.012, 0.031, 4.2], [-0.027, 0.991, -3.1]])
    now = tr.ref_pts @ A_true[:, :2].T + A_true[:, 2] + rng.normal(0, 0.05, (n, 2))
    outliers = rng.choice(n, 5, replace=False)
    now[outliers] += rng.uniform(4, 9, (5, 2)) * rng.choice([-1, 1], (5, 2))
    tr.pts = now.astype(np.float32)
    tr.good[:] = True
    A, k, rms = tr.local_map()
    assert k == n - 5  # exactly the moved-away features left out
    inl = np.setdiff1d(np.arange(n), outliers)
    ref = tr.ref_pts[inl].astype(float)
    # within the sensor noise of the map that moved them, over the anchor's features
    err = np.abs(ref @ (A - A_true)[:, :2].T + (A - A_true)[:, 2]).max()
    assert err < 0.05, err
    assert 0.03 < rms < 0.1  # the noise's RMS (0.05 * sqrt(2) per point, less the fit's 6)
    A_lm, _ = cv2.estimateAffine2D(tr.ref_pts[inl], tr.pts[inl], method=cv2.LMEDS,
                                   refineIters=10)
    assert np.abs(ref @ (A - A_lm)[:, :2].T + (A - A_lm)[:, 2]).max() < 1e-3


def test_tracking_config_refuses_bad_values():
    with pytest.raises(ValueError, match="radius_px"):
        TrackingConfig(radius_px=-1.0)
    with pytest.raises(ValueError, match="min_inliers"):
        TrackingConfig(min_inliers=2)


# -- the loop on moving tissue ----------------------------------------------------------------
def _loop(bench, mode, *, tracking=True, threaded=False):
    cal = bench.calibrate()
    cams = LoopConfig(mode=mode).cameras
    loop = ServoLoop(bench, calibration=cal, config=LoopConfig(mode=mode),
                     tracking=TissueTracker(cams, threaded=threaded) if tracking else None)
    loop.start()
    loop.run(10)
    return loop


def _frame_time(loop) -> float:
    return loop.last_grab["left"].stamp_s


def _click(bench, loop, uv=(300.0, 260.0)):
    """A click on the left image as last shown: the target pixels of the tissue point there
    (material coordinates returned)."""
    t = _frame_time(loop)
    st = bench.tissue_point("left", uv, time_s=t)
    X = bench.rig.tissue.material2world_mm(st, t)[0]
    loop.set_target({c: _project(bench, c, X) for c in loop.config.cameras})
    return st


def _hold_errors_mm(bench, loop, st, seconds, *, skip_s=2.0):
    out = []
    for k in range(int(seconds / PERIOD_S)):
        loop.step()
        if k * PERIOD_S >= skip_s:
            out.append(float(np.linalg.norm(bench.spot_mm() - bench.tissue_point_mm(st))))
    return np.array(out)


@pytest.mark.parametrize("mode, threaded", [("stereo", False), ("mono", False),
                                            ("stereo", True)])
def test_a_clicked_target_stays_on_the_breathing_tissue(mode, threaded):
    """Issue 13's goal: the beam on the clicked tissue point within 0.05 mm RMS, 0.15 mm
    max (breathing 2 mm + pulsation 0.2 mm, cameras at 100 frames/s). Threaded: the
    tracking in its own thread (the console's), a frame or more behind the loop."""
    bench = _moving_bench()
    loop = _loop(bench, mode, threaded=threaded)
    st = _click(bench, loop)
    e = _hold_errors_mm(bench, loop, st, 7.0)
    rms = float(np.sqrt((e**2).mean()))
    assert rms < 0.05 and e.max() < 0.15, (rms, e.max())
    assert loop.interlock.conditions.anchored and loop.anchor_problem is None
    loop.tracking.close()


def test_without_tracking_the_beam_stays_on_the_pixel_and_the_tissue_moves_away():
    bench = _moving_bench()
    loop = _loop(bench, "stereo", tracking=False)
    st = _click(bench, loop)
    e = _hold_errors_mm(bench, loop, st, 5.0)
    assert e.max() > 1.0  # the motion amplitude, not a tracking error


def _armed_emitting(loop, bench, seconds):
    """Arm, hold fire (heartbeats every 50 ms of loop time) for ``seconds``; laser states."""
    states = []
    for k in range(int(seconds / PERIOD_S)):
        if k % 25 == 0:
            loop.heartbeat(True)
        states.append(loop.step().laser)
    return states


def test_covered_texture_stops_emission_until_the_target_is_placed_again():
    bench = _moving_bench()
    loop = _loop(bench, "stereo")
    st = _click(bench, loop)
    loop.run(int(1.5 / PERIOD_S))
    loop.arm()
    assert _armed_emitting(loop, bench, 0.5)[-1] == "emitting"
    # An instrument covers the tissue around the target (not the spot and its detection
    # window: a spot with steel right next to it is issue 10's, the detector's).
    for c in ("left", "right"):
        spot = loop.last_spots[c]
        bench.covers[c] = ring_mask(spot.u, spot.v, 25, 120)
    states = _armed_emitting(loop, bench, 0.3)
    assert states[-1] == "ready", states[-5:]
    assert loop.interlock.conditions.unmet() == ["anchored"], loop.interlock.conditions
    assert "tissue tracking lost" in loop.anchor_problem
    assert not loop.faults  # not a fault: the aiming beam is still there
    # Uncovered: found again, emission resumes; placed again: a fresh anchor.
    bench.covers.clear()
    assert _armed_emitting(loop, bench, 0.3)[-1] == "emitting"
    st = _click(bench, loop)
    states = _armed_emitting(loop, bench, 1.5)
    assert states[-1] == "emitting" and loop.anchor_problem is None
    e = float(np.linalg.norm(bench.spot_mm() - bench.tissue_point_mm(st)))
    assert e < 0.15


def test_a_zone_moves_with_the_tissue_and_no_emission_enters_it():
    bench = _moving_bench()
    loop = _loop(bench, "stereo")
    drawn = np.array([[330.0, 240.0], [380.0, 240.0], [380.0, 290.0], [330.0, 290.0]])
    zone_st = np.array([bench.tissue_point("left", p, time_s=_frame_time(loop))
                        for p in drawn])
    zone = loop.add_zone("left", drawn)
    st = _click(bench, loop, (300.0, 265.0))  # 30 px left of the zone
    loop.arm()
    worst_px, emitted = 0.0, 0
    import cv2

    poly_st = zone_st.astype(np.float32).reshape(-1, 1, 2)
    for k in range(int(6.0 / PERIOD_S)):
        if k % 25 == 0:
            loop.heartbeat(True)
        tel = loop.step()
        now = next(z for z in loop.zones if z.id == zone.id).polygon_px
        # Where the zone was when the last frame was exposed (what the zone test of the
        # spot seen in that frame is about).
        t_frame = loop.last_grab["left"].stamp_s
        truth = np.array([_project(bench, "left", X) for X in
                          bench.rig.tissue.material2world_mm(zone_st, t_frame)])
        worst_px = max(worst_px, float(np.abs(now - truth).max()))
        if tel.laser == "emitting":
            emitted += 1
            spot_st = bench.rig.tissue.texture_coords(bench.spot_mm())[0]
            assert cv2.pointPolygonTest(poly_st, tuple(map(float, spot_st)), False) < 0
    assert emitted > 1000 and worst_px < 0.5, (emitted, worst_px)
    # A target clicked inside the zone where it is now is refused.
    inside = next(z for z in loop.zones if z.id == zone.id).polygon_px.mean(axis=0)
    from servo.safety import SafetyError

    with pytest.raises(SafetyError, match="no-fire zone"):
        loop.set_target({"left": inside, "right": inside - [2.5, 0.0]})
    assert np.linalg.norm(bench.spot_mm() - bench.tissue_point_mm(st)) < 0.15


def test_a_path_drawn_on_moving_tissue_is_followed_on_the_tissue():
    """Cross-track error relative to the tissue (issue 13's goal: < 0.1 mm mean)."""
    bench = _moving_bench()
    loop = _loop(bench, "mono")
    _click(bench, loop, (260.0, 250.0))
    loop.run(int(1.0 / PERIOD_S))  # there, on the tissue: the path starts from the spot
    start = np.asarray(loop.last_spots["left"].u), np.asarray(loop.last_spots["left"].v)
    drawn = np.column_stack([np.linspace(0, 100, 41), 12 * np.sin(np.linspace(0, 3, 41))])
    drawn += np.array(start, float).ravel()
    path_st = np.array([bench.tissue_point("left", p, time_s=_frame_time(loop))
                        for p in drawn])
    loop.clear_goals()
    loop.add_goal(PathGoal({"left": drawn}, speed_px_s=100.0))
    goal = loop.goal
    from servo.goals import distance_to_polyline_px

    cross = []
    while not goal.finished(loop.t_s - loop._goal_t0):
        assert loop.step().state == "servoing"
        spot_st = bench.rig.tissue.texture_coords(bench.spot_mm())[0]
        cross.append(distance_to_polyline_px(path_st, spot_st))
    cross = np.array(cross[50:])  # from 0.1 s on: the start's transient
    assert len(cross) > 400 and cross.mean() < 0.1, (len(cross), cross.mean(), cross.max())


def test_a_point_drawn_on_an_older_frame_is_anchored_where_it_was_then():
    """A page shows a frame 50-100 ms old when the surgeon clicks: the click names the
    tissue point of that frame, which has moved since (here 0.2 s: several pixels)."""
    bench = _moving_bench()
    bench.laser_on = False
    tracker = TissueTracker(("left",))
    anchors = []
    stamps = []

    def feed():
        fr = bench.cameras.grab()
        tracker.update({"left": fr["left"].image}, {"left": fr["left"].stamp_s}, {},
                       anchors=anchors)
        stamps.append(fr["left"].stamp_s)

    for _ in range(90):  # 0.9 s: breathing at its fastest around t = 0 and 2 s
        for _ in range(5):
            bench.advance(PERIOD_S)
        feed()
    shown = stamps[-21]  # 0.2 s before the last frame
    st = bench.tissue_point("left", (320.0, 250.0), time_s=shown)
    drawn = _project(bench, "left", bench.rig.tissue.material2world_mm(st, shown)[0])
    now = _project(bench, "left", bench.tissue_point_mm(st))
    assert np.hypot(*(now - drawn)) > 3.0  # it moved meanwhile
    anchor = tracker.anchor({"left": drawn}, at_s=shown)
    anchors.append(anchor)
    for _ in range(50):
        for _ in range(5):
            bench.advance(PERIOD_S)
        feed()
        truth = _project(bench, "left", bench.tissue_point_mm(st))
        assert anchor.ok and np.hypot(*(anchor.map("left", drawn) - truth)) < 0.3


def test_an_anchor_whose_tracking_falls_behind_is_not_ok_and_does_not_run_on():
    """A tracking thread starved of CPU leaves the fit behind the frames: extrapolated for
    up to 50 ms, then held, and the anchor is not ok (the laser cannot emit) until a fit
    catches up."""
    bench = _moving_bench()
    bench.laser_on = False
    tracker = TissueTracker(("left",))

    def feed(anchors):
        for _ in range(5):
            bench.advance(PERIOD_S)
        fr = bench.cameras.grab()
        tracker.update({"left": fr["left"].image}, {"left": fr["left"].stamp_s}, {},
                       anchors=anchors)

    feed([])
    anchor = tracker.anchor({"left": np.array([320.0, 250.0])})
    for _ in range(20):
        feed([anchor])
    assert anchor.ok
    held = []
    for _ in range(10):  # 100 ms without a fit
        feed([])
        held.append(anchor.map("left", np.array([320.0, 250.0])))
    assert not anchor.ok and "behind the camera" in anchor.reason
    assert np.allclose(held[-1], held[5])  # beyond 50 ms it stands still
    feed([anchor])
    assert anchor.ok and anchor.reason == ""


# -- the dose on moving tissue ----------------------------------------------------------------
P_W, D_MM = 2.0, 0.5  # treatment power, top-hat spot diameter
AREA_CM2 = np.pi * (D_MM / 2) ** 2 / 100.0


def _dosed_loop(mode="stereo", limit=None):
    from servo.dose import DoseTracker, SpotModel

    bench = _moving_bench()
    loop = _loop(bench, mode)
    loop.dose = DoseTracker(loop.calibration.stereo, SpotModel(P_W, D_MM))
    st = _click(bench, loop)
    loop.run(int(1.5 / PERIOD_S))
    loop.arm()
    assert _armed_emitting(loop, bench, 0.3)[-1] == "emitting"
    loop.dose.clear()  # fixed to the tissue again at the next new frame
    loop.dose.set_limit(limit)
    return bench, loop, st


def _map_mm(bench, loop, st, t_s) -> np.ndarray:
    """Where tissue point ``st`` was at ``t_s`` in the dose map's coordinates: its pixels
    then, from the motion model, placed by the calibration as the loop places a spot
    (triangulated in stereo, met with the calibration's plane in mono)."""
    X = bench.rig.tissue.material2world_mm(np.atleast_2d(st), t_s)[0]
    m = loop.calibration.stereo
    left = _project(bench, "left", X)
    Y = m.triangulate_mm(left, _project(bench, "right", X)) \
        if loop.config.mode == "stereo" else m.on_tissue_mm(left)
    return m.tissue.to_2d(Y)


@pytest.mark.parametrize("mode", ["stereo", "mono"])
def test_the_dose_of_a_target_held_on_moving_tissue_stays_on_its_tissue_point(mode):
    """A spot held on a breathing tissue point for 1 s deposits P t / area *there*; on the
    calibration's fixed plane the same emission would be smeared over the motion."""
    from servo.dose import FluenceMap, SpotModel

    bench, loop, st = _dosed_loop(mode)
    fixed_plane = FluenceMap(SpotModel(P_W, D_MM))  # the still-tissue placement, to compare
    prev = None
    t_anchor = None
    for k in range(int(1.2 / PERIOD_S)):
        if k % 25 == 0:
            loop.heartbeat(True)
        tel = loop.step()
        assert tel.laser == "emitting"
        if t_anchor is None and loop.dose.anchor is not None:
            t_anchor = _frame_time(loop)  # the frame the map was fixed on
        s = loop.last_spots
        here = loop.dose.stereo.tissue.to_2d(
            loop.dose.stereo.triangulate_mm([s["left"].u, s["left"].v],
                                            [s["right"].u, s["right"].v])
            if mode == "stereo" else loop.dose.stereo.on_tissue_mm([s["left"].u, s["left"].v]))
        fixed_plane.deposit(here, PERIOD_S, from_mm=prev)
        prev = here
    assert t_anchor is not None and loop.dose.anchor.ok
    d = loop.dose
    # Placed from the first new frame on (at most 10 ms unplaced, counted as energy only).
    assert d.emitting_s == pytest.approx(1.2, abs=1e-6)
    assert d.map.energy_j == pytest.approx(P_W * 1.2, rel=1e-6)
    assert d.map.peak_j_cm2() == pytest.approx(P_W * 1.19 / AREA_CM2, rel=0.015)
    # The dose sits where the tissue point was when the map was fixed (0.03 mm: 0.6 px).
    where = _map_mm(bench, loop, st, t_anchor)
    assert np.linalg.norm(d.last_mm - where) < 0.03, (d.last_mm, where)
    assert d.map.at(where) > 0.9 * d.map.peak_j_cm2()
    assert fixed_plane.peak_j_cm2() < 0.5 * d.map.peak_j_cm2()  # what it would have been


def test_the_fluence_limit_holds_for_a_tissue_point_that_moves():
    """The limit stops emission when the breathing tissue point under the spot has had it,
    as on still tissue (``tests/test_dose.py``: 4 periods early, the interlock looks that far
    ahead), and it stays stopped there."""
    limit = 100.0  # J/cm^2 at one tissue point: reached after 0.098 s
    bench, loop, st = _dosed_loop(limit=limit)
    states = _armed_emitting(loop, bench, 0.4)
    first = states.index("ready")
    assert all(x == "ready" for x in states[first:])
    rate = P_W / AREA_CM2  # J/cm^2 per s under the spot
    assert first * PERIOD_S == pytest.approx(limit / rate - 4 * PERIOD_S, abs=0.003)
    assert loop.dose.summary()["limit_reached"]
    assert loop.interlock.conditions.unmet() == ["under_fluence_limit"]
    assert limit - 6 * PERIOD_S * rate < loop.dose.map.peak_j_cm2() <= limit * (1 + 1e-9)


def test_a_dose_map_whose_tissue_is_lost_stops_emission_under_a_limit():
    bench, loop, st = _dosed_loop(limit=1e6)
    assert _armed_emitting(loop, bench, 0.2)[-1] == "emitting"
    for c in ("left", "right"):  # an instrument over the tissue around the spot
        s = loop.last_spots[c]
        bench.covers[c] = ring_mask(s.u, s.v, 25, 200)
    states = _armed_emitting(loop, bench, 0.3)
    assert states[-1] == "ready"
    d = loop.dose.summary()
    assert d["unplaced"] and not d["limit_reached"], d
    assert "dose map: tissue tracking lost" in d["fixed_to_tissue"]["reason"], d
    assert "under_fluence_limit" in loop.interlock.conditions.unmet()
    bench.covers.clear()  # found again: placed, and emission resumes
    assert _armed_emitting(loop, bench, 0.3)[-1] == "emitting"
    assert loop.dose.summary()["fixed_to_tissue"]["ok"]


@pytest.mark.parametrize("mode", ["stereo", "mono"])
def test_the_dose_overlay_follows_the_tissue(mode):
    """The heat map drawn over the image moves with the tissue point that had the dose.
    Mono draws it where the spot was (within 0.3 px); stereo places the dose by
    triangulation and draws it through the calibration's plane, which the breathing fold
    is off by a fraction of a mm: a parallax of its own (2.5 px here), that the motion does
    not change."""
    from servo.dose import fluence_overlay_rgba

    bench, loop, st = _dosed_loop(mode)
    _armed_emitting(loop, bench, 0.2)
    loop.disarm()
    loop.clear_goals()  # the spot is left where it was, the tissue moves on

    def offset_px():
        rgba = fluence_overlay_rgba(loop.dose, "left", (640, 480))
        ys, xs = np.nonzero(rgba[..., 3] > 0)
        w = rgba[ys, xs, 3].astype(float)
        centre = np.array([(xs * w).sum(), (ys * w).sum()]) / w.sum()
        X = bench.rig.tissue.material2world_mm(np.atleast_2d(st), _frame_time(loop))[0]
        return centre - _project(bench, "left", X), _project(bench, "left", X)

    before, was = offset_px()
    loop.run(int(1.0 / PERIOD_S))
    after, now = offset_px()
    assert np.linalg.norm(now - was) > 3.0  # px: the tissue point has gone elsewhere
    assert np.linalg.norm(after - before) < 0.5, (before, after)
    assert np.linalg.norm(after) < (3.0 if mode == "stereo" else 0.3), after
