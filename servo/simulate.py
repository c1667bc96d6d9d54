"""Section 4 scenario (Table II) from the command line, with figures like Figs. 8 and 9.

    python -m servo.simulate --mode stereo --law geodesic --out out/sim [--json]
    python -m servo.simulate --tissue-motion all --duration 10 --out out/moving

Runs the rendered bench (images, detector, weak calibration, mirror driver) from a start
spot to a desired spot, writes ``image_<camera>.png`` (trajectory), ``error.png`` (error
vs time per camera, x and y), ``velocity.png`` (mirror velocity vs time) and
``summary.json``; prints the summary (``--json``: only the JSON).

With ``--tissue-motion`` the tissue breathes and pulses (:mod:`servo.sim.motion`); the
target is anchored to the tissue point it was set on (:mod:`servo.tissue_tracking`, unless
``--tissue-tracking off``), and the summary's ``tissue`` says how far the beam was from
that tissue point (mm, ground truth) over the second half of the run.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .analysis import summarise_run
from .loop import LoopConfig, ServoLoop, Telemetry
from .plots import image_plot, time_plot
from .sim import SimulatedBench
from .sim.motion import MOTION_PRESETS, amplitude_problem, tissue_motion
from .sim.render import RenderConfig
from .tissue_tracking import TissueTracker

__all__ = ["main", "run_scenario"]

# Start and desired mirror angles (rad) of the default scenario: a ~200 px diagonal move.
START_RAD = (0.035, -0.045)
GOAL_RAD = (-0.030, 0.040)


def run_scenario(
    *,
    mode: str = "stereo",
    law: str = "geodesic",
    gain: float = 10.0,
    duration_s: float = 1.5,
    start_rad: Sequence[float] = START_RAD,
    goal_rad: Sequence[float] = GOAL_RAD,
    render: bool = True,
    surface: str = "plane",
    motion: str = "none",
    breathing_mm: float = 2.0,
    pulse_mm: float = 0.2,
    tracking: bool | None = None,
) -> tuple[list[Telemetry], dict, SimulatedBench]:
    """Calibrate, then servo from ``start_rad`` to the spot seen at ``goal_rad``; with tissue
    ``motion`` (a :func:`servo.sim.motion.tissue_motion` preset), to the tissue point seen
    there, tracked on the tissue (``tracking``, default on with motion)."""
    rc = RenderConfig() if render else None
    moving = tissue_motion(motion, breathing_mm=breathing_mm, pulse_mm=pulse_mm)
    tracking = moving is not None if tracking is None else tracking
    if tracking and not render:
        raise ValueError("tissue tracking needs rendered images (leave out --no-render)")
    bench = SimulatedBench(render=rc, initial_rad=start_rad, surface=surface,
                           tissue_motion=moving)
    cal = bench.calibrate()
    # The desired spot: where the laser would be at goal_rad (as a surgeon's click would be).
    probe = SimulatedBench(bench.rig, render=None, initial_rad=goal_rad)
    target = probe.ideal_spots()
    cfg = LoopConfig(mode=mode, law=law, gain=gain)
    loop = ServoLoop(bench, bench.rig.steering, calibration=cal, config=cfg,
                     tracking=TissueTracker(cfg.cameras) if tracking else None)
    if any(target[c] is None for c in cfg.cameras):
        raise ValueError("goal_rad puts the spot where a camera cannot see it")
    loop.start()
    if tracking:
        loop.step()  # the first frames: the tracker's reference
    clicked = bench.tissue_point("left", target["left"])
    loop.set_target({c: target[c] for c in cfg.cameras})
    tel, off_mm = [], []
    for _ in range(int(round(duration_s / cfg.period_s))):
        tel.append(loop.step())
        spot = bench.spot_mm()
        if clicked is not None and spot is not None:
            off_mm.append(float(np.linalg.norm(spot - bench.tissue_point_mm(clicked))))
    summary = summarise_run(tel, gain)
    if moving is not None:
        late = np.array(off_mm[len(off_mm) // 2:])
        summary["tissue"] = {
            "motion": motion, "breathing_mm": breathing_mm, "pulse_mm": pulse_mm,
            "tracking": tracking,
            "target_error_rms_mm": float(np.sqrt((late**2).mean())) if len(late) else None,
            "target_error_max_mm": float(late.max()) if len(late) else None}
    summary.update({"law": law, "period_s": cfg.period_s, "rendered": render,
                    "calibration_rms_px": {c: cc.residual_rms_px
                                           for c, cc in cal.cameras.items()}})
    return tel, summary, bench


def write_figures(tel: Sequence[Telemetry], bench: SimulatedBench, out: Path) -> list[Path]:
    """PNG figures like the paper's Figs. 8-9."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    t = np.array([r.t_s for r in tel])
    cams = list(tel[0].spots)
    frames = {c: f.image for c, f in bench.cameras.grab().items()}
    for c in cams:
        traj = np.array([r.spots[c] if r.spots[c] else (np.nan, np.nan) for r in tel])
        goals = np.array([tel[0].targets[c]], float)
        written.append(image_plot(out / f"image_{c}.png", traj, goals, title=f"{c} image",
                                  frame=frames.get(c)))
    errors = []
    for c in cams:
        e = np.array([r.errors_px[c] if r.errors_px[c] else (np.nan, np.nan) for r in tel])
        errors += [(e[:, 0], "-", f"{c} x"), (e[:, 1], "--", f"{c} y")]
    written.append(time_plot(out / "error.png", t, errors, ylabel="error (px)",
                             title="Error versus time"))
    w = np.array([r.omega_rad_s for r in tel])
    omegas = [(w[:, k], "-", f"omega_{name}") for k, name in enumerate("xyz")]
    written.append(time_plot(out / "velocity.png", t, omegas,
                             ylabel="beam angular velocity (rad/s)", title="Mirror velocity"))
    return written


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m servo.simulate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mode", choices=["mono", "stereo"], default="stereo")
    ap.add_argument("--law", choices=["geodesic", "linear"], default="geodesic")
    ap.add_argument("--gain", type=float, default=10.0, help="lambda in 1/s (default 10)")
    ap.add_argument("--duration", type=float, default=1.5, help="simulated seconds")
    ap.add_argument("--surface", choices=["plane", "sphere"], default="plane")
    ap.add_argument("--no-render", action="store_true",
                    help="geometry only: exact spot pixels instead of images + detector")
    ap.add_argument("--tissue-motion", choices=list(MOTION_PRESETS), default="none",
                    help="physiological motion of the tissue (servo.sim.motion)")
    ap.add_argument("--breathing-mm", type=float, default=2.0,
                    help="breathing amplitude, peak (mm, default 2)")
    ap.add_argument("--pulse-mm", type=float, default=0.2,
                    help="pulsation amplitude, peak (mm, default 0.2)")
    ap.add_argument("--tissue-tracking", choices=["on", "off"], default=None,
                    help="anchor the target to the tissue (default: on with motion)")
    ap.add_argument("--out", type=Path, required=True, help="folder for figures + summary")
    ap.add_argument("--json", action="store_true", help="print only the JSON summary")
    args = ap.parse_args(argv)
    if not (args.gain > 0 and np.isfinite(args.gain)):
        ap.error("--gain must be positive")
    if not (args.duration > 0 and np.isfinite(args.duration)):
        ap.error("--duration must be positive")
    if problem := amplitude_problem(breathing_mm=args.breathing_mm, pulse_mm=args.pulse_mm):
        ap.error(problem)
    tracking = None if args.tissue_tracking is None else args.tissue_tracking == "on"
    try:
        tel, summary, bench = run_scenario(
            mode=args.mode, law=args.law, gain=args.gain, duration_s=args.duration,
            render=not args.no_render, surface=args.surface, motion=args.tissue_motion,
            breathing_mm=args.breathing_mm, pulse_mm=args.pulse_mm, tracking=tracking)
    except ValueError as exc:
        ap.error(str(exc))
    figs = write_figures(tel, bench, args.out)
    summary["figures"] = [str(p) for p in figs]
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        print(json.dumps(summary, indent=2, allow_nan=False))
        print(f"figures written to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
