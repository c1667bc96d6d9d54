"""Path-following benchmark on the simulated bench; prints one strict JSON object.

    python -m tools.path_benchmark [--quick] [--no-render] [--no-learn] [--seed N]

Random paths the tests do not know (seeded): *smooth* (random Fourier curves) and
*cornered* (random polylines and stars), drawn in the left image, followed in mono and
stereo mode at 100 px/s (along the left image path) and at 10 mm/s on the tissue, on the
rendered Table II bench with image noise and the spot detector (as ``servo.simulate``),
after a weak calibration. The stereo follower path is the right image of the left path's
vertices (ground truth: the mirror angles putting the spot on each vertex), and the tissue
positions of the vertices (for the mm/s rows) come from the bench's ground truth too.

Each run first servos to the path's start (a point goal), then follows the path
(:class:`servo.goals.PathGoal`, feed-forward tracking law). Measured on the *true* spot
(the bench's ground truth at each period, not the detected spot):

- cross-track error: distance of the true spot pixel to the left path (px), and of the true
  tissue point to the tissue polyline (mm), over the whole time the path runs;
- speed error, ``speed_error_fit_max_pct``: over each interval where the path's profile
  cruises (outside the deliberate slow-downs at the ends and corners,
  :meth:`servo.timing.SpeedProfile.nominal_intervals`) lasting at least 0.1 s, the
  least-squares slope of the true spot's progress along the path over time, against the
  nominal speed (px/s, or mm/s on the tissue); the worst interval is reported;
- the two-point figure of the same intervals, ``speed_error_max_pct`` (worst) and
  ``speed_error_mean_pct`` (time-weighted mean): the progress between the interval's first
  and last instant over the time; on a 0.1 s interval, 0.1 px of position at either end
  is 1 %.

``--no-learn`` runs the spot detectors without the learned tissue background
(:mod:`servo.spot_background`), as they were before it.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence

import numpy as np

from servo.analysis import cross_track_and_progress_px
from servo.goals import PathGoal, PointGoal, resample_polyline
from servo.loop import LoopConfig, ServoLoop
from servo.sim import SimulatedBench
from servo.sim.render import RenderConfig
from servo.timing import MirrorLimits, image_gain_px_per_rad

__all__ = ["cornered_path", "main", "pixel_to_angles", "run_path", "smooth_path",
           "truth_for_path"]

STEP_PX = 2.0  # vertex spacing of the resampled paths


def pixel_to_angles(bench: SimulatedBench, camera: str, uv: np.ndarray,
                    q0: np.ndarray | None = None) -> np.ndarray | None:
    """Ground truth: mirror angles putting the spot at pixel ``uv`` of ``camera`` (Newton with
    a numerical Jacobian on the bench's ray tracing), or None."""
    rig = bench.rig
    q = np.zeros(2) if q0 is None else np.asarray(q0, float).copy()

    def pix(qq):
        v = rig.spot_views(rig.steering.beam_direction(qq))[1][camera]
        return v.uv_px if v.visible else None

    for _ in range(30):
        p = pix(q)
        if p is None:
            return None
        r = np.asarray(uv, float) - p
        if np.hypot(*r) < 1e-7:
            return q
        h = 1e-6
        J = np.column_stack([(pix(q + [h, 0]) - p) / h, (pix(q + [0, h]) - p) / h])
        q = q + np.linalg.solve(J, r)
    return None


def truth_for_path(bench: SimulatedBench, left_px: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Right-image pixels (N, 2), tissue points (N, 3, mm) and mirror angles (N, 2) of each
    left vertex; None when a vertex cannot be reached or seen by both cameras."""
    rig = bench.rig
    q = None
    right, mm, qs = [], [], []
    for p in left_px:
        q = pixel_to_angles(bench, "left", p, q)
        if q is None or np.any(np.abs(q) > 0.8 * bench.driver.config.angle_limit_rad):
            return None
        tr, views = rig.spot_views(rig.steering.beam_direction(q))
        if not views["right"].visible:
            return None
        right.append(views["right"].uv_px)
        mm.append(tr.spot_mm)
        qs.append(q)
    return np.array(right), np.array(mm), np.array(qs)


def smooth_path(rng: np.random.Generator, centre: np.ndarray, half_px: float) -> np.ndarray:
    """A random open Fourier curve (3 harmonics per axis) in a box of ``half_px`` about
    ``centre``, resampled every :data:`STEP_PX`."""
    tau = np.linspace(0.0, 1.0, 400)
    xy = np.zeros((len(tau), 2))
    for k in range(1, 4):
        amp = rng.normal(0.0, 1.0, 2) / k
        phase = rng.uniform(0, 2 * np.pi, 2)
        xy += amp * np.sin(np.pi * k * tau[:, None] + phase)
    xy -= xy.mean(axis=0)
    xy *= half_px / np.abs(xy).max()
    return resample_polyline(centre + xy, STEP_PX)


def cornered_path(rng: np.random.Generator, centre: np.ndarray, half_px: float,
                  kind: str) -> np.ndarray:
    """A random polyline (5-8 vertices) or a star (5-7 points, closed), with its corners kept
    as vertices and its segments resampled every :data:`STEP_PX`."""
    if kind == "star":
        n = int(rng.integers(5, 8))
        r_in = rng.uniform(0.35, 0.55) * half_px
        a0 = rng.uniform(0, 2 * np.pi)
        ang = a0 + np.arange(2 * n + 1) * np.pi / n
        r = np.where(np.arange(2 * n + 1) % 2 == 0, half_px, r_in)
        corners = centre + np.column_stack([r * np.cos(ang), r * np.sin(ang)])
    else:
        n = int(rng.integers(5, 9))
        corners = centre + rng.uniform(-half_px, half_px, (n, 2))
    pieces = [resample_polyline(corners[i:i + 2], STEP_PX)[:-1]
              for i in range(len(corners) - 1)]
    return np.vstack(pieces + [corners[-1:]])


class _LeftCamera:
    """The left camera of a camera set, alone (mono runs render and detect one image)."""

    def __init__(self, cameras) -> None:
        self._c = cameras
        self.camera_names = ["left"]

    def __getattr__(self, name):
        return getattr(self._c, name)

    def grab(self):
        frames = self._c.grab()
        return {"left": frames["left"]} if frames else {}


class _MonoView:
    """The bench seen with the left camera only."""

    def __init__(self, bench: SimulatedBench) -> None:
        self._b = bench
        self.cameras = _LeftCamera(bench.cameras)

    def __getattr__(self, name):
        return getattr(self._b, name)

    def ideal_spots(self):
        return {"left": self._b.ideal_spots()["left"]}


def run_path(bench: SimulatedBench, cal, mode: str, left_px: np.ndarray,
             truth: tuple[np.ndarray, np.ndarray, np.ndarray], *,
             speed_px_s: float | None = None, speed_mm_s: float | None = None,
             law: str = "geodesic", gain: float = 10.0, learn_background: bool = True) -> dict:
    """Follow one path; the statistics of :mod:`the module docstring <tools.path_benchmark>`."""
    right_px, mm, qs = truth
    bench.driver.command_angles(qs[0])
    bench.settle(0.05)
    loop_bench = _MonoView(bench) if mode == "mono" else bench
    cfg = LoopConfig(mode=mode, law=law, gain=gain, learn_background=learn_background)
    loop = ServoLoop(loop_bench, bench.rig.steering, calibration=cal, config=cfg)
    paths = {"left": left_px} if mode == "mono" else {"left": left_px, "right": right_px}
    K = bench.intrinsics("left")
    limits = MirrorLimits.from_driver(bench.driver, image_gain_px_per_rad(
        K, cal.cameras["left"].c_R_m, bench.rig.steering), period_s=cfg.period_s)
    if speed_mm_s is not None:
        goal = PathGoal.on_tissue(paths, mm, speed_mm_s, limits=limits)
    else:
        goal = PathGoal(paths, speed_px_s, limits=limits)
    loop.add_goal(PointGoal({c: p[0] for c, p in paths.items()}))
    loop.add_goal(goal)
    loop.start()
    t_start = None
    rows = []  # (t since the path started, mirror angles, desired arc length)
    for _ in range(int((goal.duration_s + 3.0) / cfg.period_s)):
        q = bench.driver.angles_rad  # the frames of this step are taken there
        tel = loop.step()
        if tel.faults:
            raise RuntimeError(f"fault while following: {tel.faults}")
        if t_start is None and loop.goal is goal:
            t_start = loop.t_s  # the path goal started at the end of this step
            continue
        if t_start is not None:
            t = tel.t_s - t_start
            rows.append((t, q, goal.arc_length_at(t)))
            if t > goal.duration_s:
                break
    if t_start is None:
        raise RuntimeError("the spot never reached the path's start")
    t = np.array([r[0] for r in rows])
    px, X = _true_spots(bench, np.array([r[1] for r in rows]))
    s_des = np.array([r[2] for r in rows])
    s_lead = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(left_px, axis=0),
                                                              axis=1))])
    d_px, s_px = _local_projection(px, left_px, s_lead, s_des)
    d_mm, s_mm = _local_projection(X, mm, s_lead, s_des)
    s_prog, nominal = (s_mm, speed_mm_s) if speed_mm_s is not None else (s_px, speed_px_s)
    errs, fit_errs, spans = [], [], []
    for a, b in goal.profile.nominal_intervals():
        if b - a < 0.1:
            continue
        i, j = np.searchsorted(t, [a, b])
        j = min(j, len(t) - 1)
        if j - i < 10:
            continue
        speed = (s_prog[j] - s_prog[i]) / (t[j] - t[i])
        errs.append(abs(speed - nominal) / nominal)
        # The same interval's speed as the least-squares slope of progress over time: it
        # tells a sustained speed error from the jitter of the two end points.
        fit = float(np.polyfit(t[i:j + 1], s_prog[i:j + 1], 1)[0])
        fit_errs.append(abs(fit - nominal) / nominal)
        spans.append(t[j] - t[i])
    return {
        "length_px": goal.length_px,
        "duration_s": goal.duration_s,
        "cross_track_mean_px": float(d_px.mean()),
        "cross_track_max_px": float(d_px.max()),
        "cross_track_mean_mm": float(d_mm.mean()),
        "cross_track_max_mm": float(d_mm.max()),
        "speed_error_max": float(max(errs)) if errs else None,
        "speed_error_mean": float(np.average(errs, weights=spans)) if errs else None,
        "speed_error_fit_max": float(max(fit_errs)) if fit_errs else None,
        "cruise_fraction": float(sum(spans) / goal.duration_s),
    }


def _true_spots(bench: SimulatedBench, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth: left-image pixels (N, 2) and tissue points (N, 3) of the spot at each
    mirror position (ray tracing, projection of the virtual spot)."""
    rig = bench.rig
    cam = rig.cameras["left"]
    px, X = [], []
    for q in angles:
        tr = rig.trace_beam(rig.steering.beam_direction(q))
        c_X = cam.c_T_w[:3, :3] @ tr.virtual_spot_mm + cam.c_T_w[:3, 3]
        p = cam.K @ c_X
        px.append(p[:2] / p[2])
        X.append(tr.spot_mm)
    return np.array(px), np.array(X)


def _local_projection(points: np.ndarray, path: np.ndarray, s_lead_px: np.ndarray,
                      s_desired_px: np.ndarray, window_px: float = 20.0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Cross-track distance and progress (in the path's own units) of each point, projected
    on the part of the path within ``window_px`` (lead px) of the desired point: a closed or
    self-approaching path would otherwise send the projection to the wrong pass."""
    s_own = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    d = np.empty(len(points))
    s = np.empty(len(points))
    for k, (p, sd) in enumerate(zip(points, s_desired_px, strict=True)):
        lo = max(int(np.searchsorted(s_lead_px, sd - window_px)) - 1, 0)
        hi = min(int(np.searchsorted(s_lead_px, sd + window_px)) + 1, len(path) - 1)
        dd, ss = cross_track_and_progress_px(p[None], path[lo:hi + 1])
        d[k], s[k] = dd[0], ss[0] + s_own[lo]
    return d, s


def _make_paths(bench: SimulatedBench, rng: np.random.Generator, kind: str, n: int,
                half_px: float) -> list[tuple[np.ndarray, tuple]]:
    centre = bench.ideal_spots()["left"]
    out = []
    while len(out) < n:
        c = centre + rng.uniform(-30, 30, 2)
        if kind == "smooth":
            p = smooth_path(rng, c, half_px)
        else:
            p = cornered_path(rng, c, half_px, "star" if len(out) % 2 == 0 else "polyline")
        truth = truth_for_path(bench, p)
        if truth is not None:
            out.append((p, truth))
    return out


def _summary(runs: list[dict]) -> dict:
    def agg(key, f):
        vals = [r[key] for r in runs if r[key] is not None]
        return float(f(vals)) if vals else None

    return {
        "paths": len(runs),
        "length_px_mean": agg("length_px", np.mean),
        "cross_track_mean_px": agg("cross_track_mean_px", np.mean),
        "cross_track_max_px": agg("cross_track_max_px", np.max),
        "cross_track_mean_mm": agg("cross_track_mean_mm", np.mean),
        "cross_track_max_mm": agg("cross_track_max_mm", np.max),
        "speed_error_max_pct": None if agg("speed_error_max", np.max) is None
        else 100 * agg("speed_error_max", np.max),
        "speed_error_mean_pct": None if agg("speed_error_mean", np.mean) is None
        else 100 * agg("speed_error_mean", np.mean),
        "speed_error_fit_max_pct": None if agg("speed_error_fit_max", np.max) is None
        else 100 * agg("speed_error_fit_max", np.max),
        "runs": [{k: r[k] for k in ("length_px", "cross_track_mean_px", "cross_track_max_px",
                                    "speed_error_max", "speed_error_fit_max")} for r in runs],
    }


def run_benchmark(*, quick: bool = False, render: bool = True, seed: int = 2024,
                  modes: Sequence[str] = ("mono", "stereo"), learn_background: bool = True
                  ) -> dict:
    t0 = time.perf_counter()
    rc = RenderConfig() if render else None
    bench = SimulatedBench(render=rc)
    cal = bench.calibrate()
    rng = np.random.default_rng(seed)
    n = 1 if quick else 3
    half = 40.0
    paths = {k: _make_paths(bench, rng, k, n, half) for k in ("smooth", "cornered")}
    rows = []
    for kind, items in paths.items():
        for mode in modes:
            for speed in ({"speed_px_s": 100.0}, {"speed_mm_s": 10.0}):
                runs = [run_path(bench, cal, mode, p, tr, learn_background=learn_background,
                                 **speed) for p, tr in items]
                unit = "px/s" if "speed_px_s" in speed else "mm/s"
                rows.append({"class": kind, "mode": mode,
                             "speed": f"{next(iter(speed.values())):g} {unit}",
                             **_summary(runs)})
    return {
        "benchmark": "path_following",
        "rendered": render,
        "learn_background": learn_background,
        "noise_sigma": rc.noise_sigma if rc else None,
        "seed": seed,
        "gain_per_s": 10.0,
        "period_s": 0.002,
        "rows": rows,
        "goal": {"smooth": {"cross_track_mean_px": 0.1, "cross_track_max_px": 0.5},
                 "cornered": {"cross_track_mean_px": 0.2, "cross_track_max_px": 1.0},
                 "speed_error_pct": 1.0},
        "seon_2015": {"mean_px": 0.22, "std_px": 0.55, "rate_hz": 587},
        "wall_s": time.perf_counter() - t0,
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.path_benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one path per class")
    ap.add_argument("--no-render", action="store_true",
                    help="exact spot pixels instead of rendered images and the detector")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--no-learn", action="store_true",
                    help="the spot detectors without the learned tissue background "
                         "(LoopConfig.learn_background=False), for comparison")
    args = ap.parse_args(argv)
    out = run_benchmark(quick=args.quick, render=not args.no_render, seed=args.seed,
                        learn_background=not args.no_learn)
    print(json.dumps(out, allow_nan=False))
    return 0 if all(math.isfinite(r["cross_track_max_px"]) for r in out["rows"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
