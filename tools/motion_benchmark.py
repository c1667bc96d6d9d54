"""Benchmark of servoing on moving tissue (issue 13): JSON on stdout.

    python -m tools.motion_benchmark [--seconds 10] [--motion all] [--quick]

On the simulated bench with breathing (2 mm, 0.25 Hz) and pulsation (0.2 mm, 1.2 Hz) and
the fold's bending, cameras at 100 frames/s, the 2 ms loop in simulated time (what is
measured is the method, not this machine's scheduling):

- ``target``: a clicked target held, mono and stereo: the distance from the beam's hit
  point to the clicked tissue point (ground truth, mm), RMS and max after 2 s; and the same
  without tissue tracking (the beam stays on the pixel: the motion's own amplitude);
- ``path``: a wavy path drawn on the moving tissue, 100 px/s: the cross-track distance of
  the beam from the path *on the tissue* (material coordinates, mm), mean and max;
- ``zones``: a no-fire zone beside an emitting target: periods emitted, how many of them
  with the beam inside the zone on the tissue (must be 0), and how far the zone's polygon
  was from its tissue (px);
- ``tracking_ms``: the tissue tracking's time per new frame set (a pair in stereo) of the
  held target (wall clock, this machine): the frame sets of the held target replayed
  through a new tracker with the same anchor, as a camera delivers them (``alone``), and
  as measured in the loop (``in_loop``), while the simulated cameras render the next
  exposure on the other core (``render_ms``: about 2 ms per frame and camera, work a real
  camera does not ask of the machine).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence

import cv2
import numpy as np

from servo.geometry import transform_points
from servo.goals import PathGoal, distance_to_polyline_px
from servo.loop import LoopConfig, ServoLoop
from servo.sim import SimulatedBench
from servo.sim.motion import MOTION_PRESETS, amplitude_problem, tissue_motion
from servo.tissue_tracking import TissueTracker

PERIOD_S = 0.002


class _Run:
    """A calibrated moving bench and a loop on it (tracking on or off)."""

    def __init__(self, motion, mode: str, *, tracking: bool) -> None:
        self.bench = SimulatedBench(tissue_motion=motion, camera_fps=100.0)
        cal = self.bench.calibrate()
        cfg = LoopConfig(mode=mode)
        self.loop = ServoLoop(self.bench, calibration=cal, config=cfg,
                              tracking=TissueTracker(cfg.cameras) if tracking else None)
        self.loop.start()
        self.tracking_s: list[float] = []
        # Frame sets tracked (images, exposure times, spots per camera), kept to replay from
        # when keep_frames is set, up to that many.
        self.frames: list[tuple[dict, dict, dict]] = []
        self.keep_frames = 0
        self.drawn_px: dict[str, np.ndarray] | None = None  # the held target, as drawn
        self.run(10)

    def step(self):
        tel = self.loop.step()
        if self.loop.tracking is not None and self.loop._new_frame:
            self.tracking_s.append(self.loop.tracking.last_update_s)
        if self.loop._new_frame and len(self.frames) < self.keep_frames:
            grab, spots = self.loop.last_grab, self.loop.last_spots
            self.frames.append(({c: g.image for c, g in grab.items()},
                                {c: g.stamp_s for c, g in grab.items()},
                                {c: None if spots.get(c) is None
                                 else np.array([spots[c].u, spots[c].v]) for c in grab}))
        return tel

    def run(self, n: int) -> None:
        for _ in range(n):
            self.step()

    def frame_time(self) -> float:
        return self.loop.last_grab["left"].stamp_s

    def project(self, camera: str, X_mm: np.ndarray) -> np.ndarray:
        b = self.bench
        return b.rig.cameras[camera].project(transform_points(b.rig.aux.w_D,
                                                              np.atleast_2d(X_mm)))

    def drawn(self, left_px: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Pixels drawn on the last left frame (N, 2), matched in every camera of the mode
        through the ground truth, and their tissue (material) points (N, 2)."""
        t = self.frame_time()
        st = np.array([self.bench.tissue_point("left", p, time_s=t) for p in left_px])
        X = self.bench.rig.tissue.material2world_mm(st, t)
        return {c: self.project(c, X) for c in self.loop.config.cameras}, st

    def spot_st(self) -> np.ndarray:
        return self.bench.rig.tissue.texture_coords(self.bench.spot_mm())[0]


def _hold(motion, mode: str, seconds: float, *, tracking: bool) -> tuple[dict, _Run]:
    r = _Run(motion, mode, tracking=tracking)
    px, st = r.drawn(np.array([[300.0, 260.0]]))
    r.drawn_px = px
    r.keep_frames = 300 if tracking else 0
    r.loop.set_target({c: p[0] for c, p in px.items()})
    err = []
    for k in range(int(seconds / PERIOD_S)):
        r.step()
        if k * PERIOD_S >= 2.0:
            err.append(float(np.linalg.norm(r.bench.spot_mm()
                                            - r.bench.tissue_point_mm(st[0]))))
    e = np.array(err)
    return {"rms_mm": round(float(np.sqrt((e**2).mean())), 4),
            "max_mm": round(float(e.max()), 4), "periods": len(e)}, r


def _path(motion, mode: str) -> dict:
    r = _Run(motion, mode, tracking=True)
    px, _ = r.drawn(np.array([[260.0, 250.0]]))
    r.loop.set_target({c: p[0] for c, p in px.items()})
    r.run(int(1.0 / PERIOD_S))
    s = r.loop.last_spots["left"]
    wave = np.column_stack([np.linspace(0, 120, 49), 15 * np.sin(np.linspace(0, 4, 49))])
    paths, st = r.drawn(wave + [s.u, s.v])
    r.loop.clear_goals()
    r.loop.add_goal(PathGoal(paths, speed_px_s=100.0))
    goal = r.loop.goal
    cross = []
    while not goal.finished(r.loop.t_s - r.loop._goal_t0):
        r.step()
        cross.append(distance_to_polyline_px(st, r.spot_st()))
    c = np.array(cross[50:])  # from 0.1 s on
    return {"mean_mm": round(float(c.mean()), 4), "max_mm": round(float(c.max()), 4),
            "length_px": round(float(np.linalg.norm(np.diff(paths["left"], axis=0),
                                                    axis=1).sum()), 1),
            "periods": len(c)}


def _zones(motion, seconds: float) -> dict:
    r = _Run(motion, "stereo", tracking=True)
    polygon = np.array([[330.0, 240.0], [380.0, 240.0], [380.0, 290.0], [330.0, 290.0]])
    _, zone_st = r.drawn(polygon)
    zone = r.loop.add_zone("left", polygon)
    px, _ = r.drawn(np.array([[300.0, 265.0]]))
    r.loop.set_target({c: p[0] for c, p in px.items()})
    r.loop.arm()
    poly_st = zone_st.astype(np.float32).reshape(-1, 1, 2)
    emitted = inside = 0
    worst = 0.0
    for k in range(int(seconds / PERIOD_S)):
        if k % 25 == 0:
            r.loop.heartbeat(True)
        tel = r.step()
        now = next(z for z in r.loop.zones if z.id == zone.id).polygon_px
        truth = r.project("left", r.bench.rig.tissue.material2world_mm(zone_st,
                                                                        r.frame_time()))
        worst = max(worst, float(np.abs(now - truth).max()))
        if tel.laser == "emitting":
            emitted += 1
            inside += cv2.pointPolygonTest(poly_st, tuple(map(float, r.spot_st())), False) >= 0
    return {"emitting_periods": emitted, "emissions_inside_zone": int(inside),
            "zone_error_max_px": round(worst, 3)}


def _replay_s(run: _Run, drawn: dict[str, np.ndarray]) -> list[float]:
    """The tracking time (s) of each frame set of ``run`` replayed through a new tracker,
    anchored at ``drawn`` on the first (the frames are all in memory: what is timed is the
    tracking, as it would run on frames from cameras)."""
    first, *rest = run.frames
    tracker = TissueTracker(run.loop.tracking.cameras)
    tracker.update(*first)
    anchor = tracker.anchor(drawn)
    out = []
    for frames in rest:
        t0 = time.perf_counter()
        tracker.update(*frames, anchors=[anchor])
        out.append(time.perf_counter() - t0)
    if not anchor.ok:
        raise RuntimeError(f"the replayed anchor was lost: {anchor.reason}")
    return out


def _stats_ms(values_s: Sequence[float]) -> dict:
    v = np.asarray(values_s) * 1e3
    return {"p50": round(float(np.median(v)), 3), "p99": round(float(np.percentile(v, 99)), 3),
            "max": round(float(v.max()), 3), "n": len(v)}


def _render_ms(motion, n: int = 60) -> dict:
    b = SimulatedBench(tissue_motion=motion, camera_fps=None)
    out = []
    for _ in range(n):
        b.advance(0.01)
        t0 = time.perf_counter()
        b.renderers["left"].render(None)
        out.append(time.perf_counter() - t0)
    return _stats_ms(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.motion_benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0,
                    help="simulated seconds a target is held (default 10)")
    ap.add_argument("--motion", choices=[m for m in MOTION_PRESETS if m != "none"],
                    default="all")
    ap.add_argument("--breathing-mm", type=float, default=2.0)
    ap.add_argument("--pulse-mm", type=float, default=0.2)
    ap.add_argument("--quick", action="store_true", help="stereo only, 4 s (a smoke test)")
    args = ap.parse_args(argv)
    if not (np.isfinite(args.seconds) and 3.0 <= args.seconds <= 600):
        ap.error("--seconds must be in [3, 600]")
    if problem := amplitude_problem(breathing_mm=args.breathing_mm, pulse_mm=args.pulse_mm):
        ap.error(problem)
    motion = tissue_motion(args.motion, breathing_mm=args.breathing_mm, pulse_mm=args.pulse_mm)
    seconds = 4.0 if args.quick else args.seconds
    modes = ("stereo",) if args.quick else ("stereo", "mono")
    out: dict = {"motion": {"preset": args.motion, "breathing_mm": motion.breathing_mm,
                            "breathing_hz": motion.breathing_hz, "pulse_mm": motion.pulse_mm,
                            "pulse_hz": motion.pulse_hz, "bend_mm": motion.bend_mm,
                            "drift_mm_s": motion.drift_mm_s},
                 "camera_fps": 100.0, "period_s": PERIOD_S, "seconds": seconds,
                 "target": {}, "path": {}}
    out["tracking_ms"] = {}
    for mode in modes:
        tracked, run = _hold(motion, mode, seconds, tracking=True)
        out["tracking_ms"][mode] = {  # per frame set (a pair in stereo)
            "alone": _stats_ms(_replay_s(run, run.drawn_px)),
            "in_loop": _stats_ms(run.tracking_s)}
        out["target"][mode] = {"tracked": tracked}
        if mode == "stereo":
            out["target"][mode]["untracked"] = _hold(motion, mode, seconds, tracking=False)[0]
        out["path"][mode] = _path(motion, mode)
    out["zones"] = _zones(motion, seconds)
    out["render_ms"] = _render_ms(motion)
    print(json.dumps(out, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
