"""``python -m servo.calibrate --bench FILE [--out DIR] [--depths N] [--step-mm MM] [--yes]``.

Calibrates the bench of a bench file (:func:`servo.assemble.open_bench`, opened without its
calibration) with :func:`servo.bench_calibration.calibrate_bench`: a small automatic scan of
the aiming spot (the treatment laser stays in standby), repeated with the calibration target
at ``N`` depths ``step_mm`` apart. On a real bench the operator is asked to move the step
target and press Enter before each pass; on the simulated bench (``bench.move_tissue_mm``,
which moves the tissue relative to where it is) the tissue is moved automatically and put
back at the end. The quality limits are the bench file's ``[calibration]`` ones.

Prints a plain report (epipolar RMS/max per camera, points used/rejected/lost, the mirror's
gains, handedness and cross-coupling) and writes the calibration JSON: the bench file's
``[calibration] file`` (relative to the bench file), else ``<bench stem>.calibration.json``
next to it; in ``--out DIR`` with the same name when given.

Exit status: 0 calibrated and within :class:`servo.bench_calibration.CalibrationLimits`;
1 refused scan, device failure, abort, or quality limits not met (the result is then written
to ``<name>.rejected.json`` for inspection and the previous calibration is left in place);
2 bad arguments or bench file.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from .bench_calibration import (
    BenchCalibrationResult,
    CalibrationLimits,
    calibrate_bench,
    depth_offsets_mm,
    save_calibration,
)
from .devices import Bench

__all__ = ["format_report", "main", "rejected_path", "run"]


class _Aborted(Exception):
    """The operator answered q at a prompt."""


def rejected_path(path: Path) -> Path:
    """Where a result outside the limits is written: ``cal.json`` -> ``cal.rejected.json``."""
    return path.with_name(f"{path.stem}.rejected{path.suffix or '.json'}")


def format_report(result: BenchCalibrationResult, limits: CalibrationLimits) -> str:
    """The plain-text report of a calibration (one figure per line)."""
    lines = ["Weak calibration (m_z^T F_c x_c = 0):"]
    for c, q in result.quality.items():
        lines.append(f"  {c:>6}: epipolar RMS {q.epipolar_rms_px:.3f} px, max "
                     f"{q.epipolar_max_px:.3f} px; points used {q.n_used}, rejected "
                     f"{q.n_rejected}, lost {q.n_lost}")
    if result.left_right_rms_px is not None:
        lines.append(f"  left-right F: epipolar RMS {result.left_right_rms_px:.3f} px")
    lines.append("Mirror (image Jacobian per camera, px/rad of mechanical angle):")
    for c, m in result.mirror.items():
        g, d = m.gain_px_per_rad, m.direction_deg
        lines.append(f"  {c:>6}: tip {g[0]:.0f} px/rad at {d[0]:.1f} deg, tilt {g[1]:.0f} "
                     f"px/rad at {d[1]:.1f} deg; handedness {m.handedness:+d}; axes "
                     f"{m.axes_angle_deg:.1f} deg apart (coupling {m.coupling_deg:.1f} deg)")
    lines.append(f"  tracking: largest |measured - commanded| angle "
                 f"{result.max_tracking_error_rad:.2e} rad")
    bad = result.violations(limits)
    lines.append(f"Limits (RMS <= {limits.max_epipolar_rms_px:g} px, max <= "
                 f"{limits.max_epipolar_px:g} px, points >= {limits.min_points}): "
                 + ("met" if not bad else "NOT met: " + "; ".join(bad)))
    return "\n".join(lines)


def run(
    bench: Bench,
    out_path: str | Path,
    *,
    depths: int = 3,
    step_mm: float = 4.0,
    yes: bool = False,
    limits: CalibrationLimits | None = None,
    angles_rad: np.ndarray | None = None,
    input_fn: Callable[[str], str] = input,
    out: TextIO | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    **calibrate_kw: Any,
) -> int:
    """Calibrate an opened ``bench`` and write the result to ``out_path``; the exit status
    (see the module doc). The bench is not closed.

    Parameters
    ----------
    bench : an opened :class:`servo.devices.Bench`; a simulated one has ``move_tissue_mm(
        offset_mm)`` (the tissue moved by ``offset_mm`` along its normal from where it is).
    out_path : calibration JSON to write.
    depths, step_mm : number of target depths (>= 2) and their spacing (mm).
    yes : do not ask for confirmation before moving the mirror or replacing a file (the
        depth prompts of a real bench remain: someone has to move the target).
    limits : quality limits (default :class:`CalibrationLimits`).
    angles_rad, calibrate_kw : passed to :func:`calibrate_bench`.
    input_fn, out : the operator's terminal (prompts and report).
    clock, sleep : time source and sleep (s).
    """
    out = out or sys.stdout
    limits = limits or CalibrationLimits()
    out_path = Path(out_path)
    offsets = depth_offsets_mm(depths, step_mm)
    move = getattr(bench, "move_tissue_mm", None)

    def say(text: str) -> None:
        print(text, file=out, flush=True)

    def ask(prompt: str) -> str:
        answer = input_fn(prompt).strip().lower()
        if answer in ("q", "quit", "n", "no"):
            raise _Aborted
        return answer

    say(f"Calibrating {bench.name}: cameras {', '.join(bench.cameras.camera_names)}; "
        f"{depths} target depths {', '.join(f'{o:+.1f}' for o in offsets)} mm. The treatment "
        f"laser stays in standby; the aiming beam must be on.")
    try:
        if not yes:
            if out_path.exists():
                ask(f"{out_path} exists and will be replaced. Continue? [Enter / q] ")
            ask("The mirror will scan the spot over the calibration grid. Start? [Enter / q] ")

        at_mm = [0.0]  # where the simulated tissue is, from where it was

        def change_depth(k: int, offset_mm: float) -> None:
            if move is not None:
                move(offset_mm - at_mm[0])
                at_mm[0] = offset_mm
                say(f"depth {k + 1}/{depths}: simulated tissue moved to {offset_mm:+.1f} mm")
            else:
                ask(f"depth {k + 1}/{depths}: put the step target at {offset_mm:+.1f} mm (along "
                    f"its normal from its first position) and press Enter (q to abort) ")

        try:
            result = calibrate_bench(bench, angles_rad=angles_rad, depths_mm=offsets,
                                     change_depth=change_depth, clock=clock, sleep=sleep,
                                     **calibrate_kw)
        finally:
            if move is not None and at_mm[0] != 0.0:
                move(-at_mm[0])
    except (_Aborted, KeyboardInterrupt, EOFError):
        say("calibration aborted: nothing written (the mirror is back and held)")
        return 1
    except (ValueError, RuntimeError) as e:
        say(f"calibration refused: {e}")
        return 1
    say(format_report(result, limits))
    if result.violations(limits):
        p = save_calibration(rejected_path(out_path), result)
        say(f"quality limits not met: written to {p} for inspection; {out_path} left as it "
            f"was")
        return 1
    save_calibration(out_path, result)
    say(f"calibration written to {out_path}")
    return 0


def _positive_int(text: str) -> int:
    n = int(text)
    if n < 2:
        raise argparse.ArgumentTypeError(f"need at least 2 depths (a planar target is "
                                         f"critical for F), got {n}")
    return n


def _positive_float(text: str) -> float:
    x = float(text)
    if not (x > 0 and x < float("inf")):
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return x


def main(argv: Sequence[str] | None = None) -> int:
    """The command line (see the module doc); returns the exit status."""
    ap = argparse.ArgumentParser(
        prog="python -m servo.calibrate",
        description="Calibrate a bench: mirror identification and weak calibration.")
    ap.add_argument("--bench", required=True, type=Path, help="bench file (TOML)")
    ap.add_argument("--out", type=Path, help="folder for the calibration JSON (default: the "
                    "bench's calibration_path, next to the bench file)")
    ap.add_argument("--depths", type=_positive_int, default=3,
                    help="number of target depths (>= 2, default 3)")
    ap.add_argument("--step-mm", type=_positive_float, default=4.0,
                    help="spacing of the target depths in mm (default 4)")
    ap.add_argument("--yes", action="store_true",
                    help="no confirmation before moving the mirror or replacing the file")
    args = ap.parse_args(argv)
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        ap.error(f"--out {args.out} is not a directory")
    from .assemble import calibration_limits, open_bench

    try:
        opened = open_bench(args.bench, calibrated=False)
    except (OSError, ValueError) as e:
        print(f"bench file {args.bench}: {e}", file=sys.stderr)
        return 2
    try:
        cal_path = opened.calibration_path
        if cal_path is None:  # calibration.source = "simulated": no file named
            cal_path = opened.path.with_name(f"{opened.path.stem}.calibration.json")
        cal_path = Path(cal_path)
        out_path = args.out / cal_path.name if args.out is not None else cal_path
        limits = calibration_limits(opened.spec)
        for note in opened.notes:
            print(f"note: {note}")
        return run(opened.bench, out_path, depths=args.depths, step_mm=args.step_mm,
                   yes=args.yes, limits=limits)
    finally:
        opened.close()


if __name__ == "__main__":
    sys.exit(main())
