"""Benchmarks of the servo engine; prints one JSON object.

    python -m tools.engine_benchmark [--quick]

Measures on this machine: control-law time per call (mono, stereo), spot detection time
per 640x480 frame (full frame and ROI), render time per frame, the whole simulated stereo
loop rate (render + detect + control + actuate), the hardware-relevant budget (detect +
control + actuate for a stereo pair, without rendering), and detection accuracy against
ground truth on rendered frames with noise.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable, Sequence

import numpy as np

from servo.control import MonoGeodesicLaw, StereoEpipolarLaw
from servo.detect import SpotDetector
from servo.dose import DoseTracker, SpotModel, fluence_overlay_rgba
from servo.geometry import pixels2bearings, transform_points
from servo.loop import LoopConfig, ServoLoop
from servo.sim import SimulatedBench
from servo.sim.render import RenderConfig

__all__ = ["main", "run_benchmarks"]


def _time_per_call_s(fn: Callable[[], object], *, n: int, repeats: int = 5) -> float:
    """Best-of-``repeats`` mean time of ``fn`` over ``n`` calls (best-of filters out the
    other core's noise on a shared 2-core machine)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def _us(s: float) -> float:
    return round(s * 1e6, 2)


def _random_visible_views(bench: SimulatedBench, rng: np.random.Generator, n: int):
    out = []
    while len(out) < n:
        q = rng.uniform(-0.07, 0.07, 2)
        _, views = bench.rig.spot_views(bench.rig.steering.beam_direction(q))
        if all(v.visible for v in views.values()):
            out.append(views)
    return out


def bench_control(bench: SimulatedBench, cal, n: int) -> dict:
    K = bench.intrinsics("left")
    _, v = bench.rig.spot_views(bench.rig.steering.beam_direction(np.array([0.02, -0.01])))
    xl = pixels2bearings(K, v["left"].uv_px)
    xr = pixels2bearings(K, v["right"].uv_px)
    xls, xrs = xl + [0.01, 0.0, 0.0], xr + [0.01, 0.0, 0.0]
    z = bench.m_z()
    mono = MonoGeodesicLaw(10.0, cal.cameras["left"].c_R_m)
    stereo = StereoEpipolarLaw(cal.F("left"), cal.F("right"), 10.0)
    kin = bench.rig.steering
    q = np.array([0.02, -0.01])
    w = stereo.omega(xl, xr, xls, xrs, z)
    return {
        "mono_geodesic_us": _us(_time_per_call_s(lambda: mono.omega(xl, xls, z), n=n)),
        "stereo_epipolar_us": _us(_time_per_call_s(
            lambda: stereo.omega(xl, xr, xls, xrs, z), n=n)),
        "omega_to_axis_rates_us": _us(_time_per_call_s(lambda: kin.rates_from_omega(w, q),
                                                       n=n)),
    }


def bench_detection(bench: SimulatedBench, rng: np.random.Generator, n_frames: int) -> dict:
    views = _random_visible_views(bench, rng, n_frames)
    r = bench.renderers["left"]
    frames = [r.render(v["left"]) for v in views]
    truth = np.array([v["left"].uv_px for v in views])
    det = SpotDetector()
    errs = []  # of the spots found; a missed spot is counted, not given an infinite error
    missed = 0
    for img, uv in zip(frames, truth, strict=True):
        s = det.detect_full(img)
        if s is None:
            missed += 1
        else:
            errs.append(float(np.hypot(s.u - uv[0], s.v - uv[1])))
    errs_a = np.array(errs)

    def stat(fn: Callable[[np.ndarray], float]) -> float | None:
        return round(float(fn(errs_a)), 4) if len(errs_a) else None

    false = sum(SpotDetector().detect(r.render(None)) is not None for _ in range(50))
    i = iter(range(10**9))
    full = _time_per_call_s(lambda: det.detect_full(frames[next(i) % len(frames)]),
                            n=len(frames))
    u0, v0 = truth[0]
    roi = _time_per_call_s(lambda: det.detect_roi(frames[0], u0, v0), n=500)
    tracker = SpotDetector()
    tracker.detect(frames[0])  # start a track: the loop's path (ROI around the last spot)
    tracking = _time_per_call_s(lambda: tracker.detect(frames[0]), n=500)
    gray = [img[:, :, 1].copy() for img in frames]
    j = iter(range(10**9))
    full_gray = _time_per_call_s(lambda: det.detect_full(gray[next(j) % len(gray)]),
                                 n=len(gray))
    return {
        "full_frame_bgr_ms": round(full * 1e3, 4),
        "full_frame_gray_ms": round(full_gray * 1e3, 4),
        "roi_ms": round(roi * 1e3, 4),
        "tracking_roi_ms": round(tracking * 1e3, 4),
        "accuracy_frames": int(len(frames)),
        # Over the spots found (None when none was): a missed spot is in missed_spots.
        "accuracy_median_px": stat(np.median),
        "accuracy_p99_px": stat(lambda e: np.percentile(e, 99)),
        "accuracy_max_px": stat(np.max),
        "missed_spots": int(missed),
        "false_spots_on_50_empty_frames": int(false),
    }


def bench_render(bench: SimulatedBench, rng: np.random.Generator) -> dict:
    views = _random_visible_views(bench, rng, 1)[0]
    r = bench.renderers["left"]
    return {"render_frame_ms": round(_time_per_call_s(lambda: r.render(views["left"]),
                                                      n=300) * 1e3, 4)}


def bench_loop(bench: SimulatedBench, cal, n_steps: int) -> dict:
    """Rate of the whole simulated stereo loop, and the per-pair hardware budget (detect +
    control + actuate, i.e. everything but rendering and the simulator's ray tracing)."""
    loop = ServoLoop(bench, bench.rig.steering, calibration=cal,
                     config=LoopConfig(mode="stereo"))
    far = SimulatedBench(bench.rig, render=None, initial_rad=(-0.05, 0.05)).ideal_spots()
    near = SimulatedBench(bench.rig, render=None, initial_rad=(0.05, -0.05)).ideal_spots()
    loop.start()
    control_s = []
    t0 = time.perf_counter()
    for k in range(n_steps):
        if k % 400 == 0:  # keep the spot moving so tracking is exercised
            loop.set_target(far if (k // 400) % 2 == 0 else near)
        control_s.append(loop.step().control_s)
    wall = time.perf_counter() - t0
    # A hardware loop neither renders nor ray traces: time detection on its own.
    frames = {c: f.image for c, f in bench.cameras.grab().items()}
    dets = {c: SpotDetector() for c in frames}
    for c, img in frames.items():
        dets[c].detect(img)
    det_pair = _time_per_call_s(lambda: [dets[c].detect(img) for c, img in frames.items()],
                                n=300)
    control = float(np.median(control_s))
    return {
        "stereo_loop_iterations_per_s": round(n_steps / wall, 1),
        "stereo_loop_period_ms": round(wall / n_steps * 1e3, 4),
        "detect_pair_roi_ms": round(det_pair * 1e3, 4),
        "control_and_actuate_ms": round(control * 1e3, 4),
        "hardware_budget_detect_control_actuate_ms": round((det_pair + control) * 1e3, 4),
    }


def bench_dose(bench: SimulatedBench, cal, n: int) -> dict:
    """The dose on the tissue: per-step costs of :class:`servo.dose.DoseTracker` in the loop,
    the heat-map overlay, and the metric stereo's lengths against the ray-traced truth."""
    st = cal.stereo
    if st is None:
        return {"available": False}
    tracker = DoseTracker(st, SpotModel(2.0, 0.5), max_fluence_j_cm2=1e6)
    uv = {c: v.uv_px for c, v in bench.truth()[1].items()}
    clock = iter(np.arange(10 ** 7) * 0.002)
    p = tracker.position_mm(uv, stereo=True)
    position = _time_per_call_s(lambda: tracker.position_mm(uv, stereo=True), n=n)
    emitting = _time_per_call_s(lambda: tracker.step(p, next(clock), emitted=True), n=n)
    limit = _time_per_call_s(lambda: tracker.blocks(0.008), n=n)
    overlay = _time_per_call_s(lambda: fluence_overlay_rgba(tracker, "left", (640, 480)),
                               n=10, repeats=3)
    # Lengths: pairs of beam hits across the field, triangulated vs ray-traced.
    rng = np.random.default_rng(7)
    w_T_l = np.linalg.inv(bench.rig.cameras["left"].c_T_w)
    est, true = [], []
    for q in rng.uniform(-0.045, 0.045, (16, 2)):
        trace, views = bench.rig.spot_views(bench.rig.steering.beam_direction(q))
        if trace.outcome != "hit" or not all(v.visible for v in views.values()):
            continue
        est.append(transform_points(w_T_l, st.triangulate_mm(views["left"].uv_px,
                                                             views["right"].uv_px)))
        true.append(trace.virtual_spot_mm)
    E, T = np.array(est), np.array(true)
    dE = np.linalg.norm(E[:, None] - E[None], axis=-1)
    dT = np.linalg.norm(T[:, None] - T[None], axis=-1)
    far = dT > 1.0
    true_baseline = float(np.linalg.norm(bench.rig.cameras["left"].centre_mm
                                         - bench.rig.cameras["right"].centre_mm))
    return {
        "position_stereo_ms": round(position * 1e3, 4),
        "deposit_emitting_step_ms": round(emitting * 1e3, 4),
        "fluence_limit_check_ms": round(limit * 1e3, 4),
        "overlay_rgba_ms": round(overlay * 1e3, 2),
        "baseline_error_pct": round(100 * (st.baseline_mm / true_baseline - 1), 3),
        "length_error_max_pct": round(float(np.max(np.abs(dE - dT)[far] / dT[far])) * 100, 3),
        "length_pairs": int(far.sum() // 2),
    }


def run_benchmarks(*, quick: bool = False) -> dict:
    rng = np.random.default_rng(2022)
    bench = SimulatedBench(render=RenderConfig(specular=True))
    plain = SimulatedBench(bench.rig, render=RenderConfig(specular=False))
    cal = bench.calibrate()
    out = {
        "machine": {"python": platform.python_version(), "processor": platform.machine(),
                    "cpus": os.cpu_count()},
        "control": bench_control(bench, cal, 2000 if quick else 20000),
        "detection": bench_detection(plain, rng, 100 if quick else 1000),
        "detection_with_highlights": bench_detection(bench, rng, 100 if quick else 1000),
        "render": bench_render(bench, rng),
        "loop": bench_loop(bench, cal, 600 if quick else 4000),
        "dose": bench_dose(bench, cal, 500 if quick else 5000),
        "calibration_rms_px": {c: round(cc.residual_rms_px, 4) for c, cc in
                               cal.cameras.items()},
    }
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.engine_benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (CI smoke run)")
    args = ap.parse_args(argv)
    print(json.dumps(run_benchmarks(quick=args.quick), indent=2, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
