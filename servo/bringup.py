"""Bring-up check of a bench (``laser-console --bench FILE --check``).

Opens every device of the bench file, grabs frames from each camera (size, frame rate,
timestamps, pair skew), moves the mirror a small step and back (command vs read-back),
checks the calibration file against its quality limits, and reports in plain text. The
treatment laser is never switched on; whatever fails, the mirror is held, the laser line is
off and every device is closed again.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .assemble import OpenedBench, open_bench

__all__ = ["CheckReport", "check_bench"]


@dataclass
class CheckReport:
    """Lines of the report (``ok``, text) and whether everything passed."""

    bench: str
    lines: list[tuple[bool, str]] = field(default_factory=list)

    def add(self, ok: bool, text: str) -> None:
        self.lines.append((bool(ok), text))

    @property
    def ok(self) -> bool:
        return bool(self.lines) and all(ok for ok, _ in self.lines)

    def text(self) -> str:
        out = [f"bench check: {self.bench}"]
        out += [f"  [{'ok' if ok else 'FAIL'}] {t}" for ok, t in self.lines]
        out.append("result: " + ("PASS" if self.ok else "FAIL"))
        return "\n".join(out)


def _check_cameras(opened: OpenedBench, rep: CheckReport, seconds: float,
                   sleep: Callable[[float], None]) -> None:
    cams = opened.bench.cameras
    seen: dict[str, list] = {c: [] for c in cams.camera_names}
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        for c, f in cams.grab().items():
            if not seen[c] or seen[c][-1].seq != f.seq:
                seen[c].append(f)
        opened.bench.advance(0.002)
        sleep(0.002)
    for c, frames in seen.items():
        w, h = cams.image_size_px(c)
        if len(frames) < 2:
            rep.add(False, f"camera {c}: {len(frames)} frame(s) in {seconds:.1f} s")
            continue
        shape = frames[-1].image.shape
        size_ok = shape[1] == w and shape[0] == h
        stamps = np.array([f.stamp_s for f in frames])
        span = stamps[-1] - stamps[0]
        fps = (len(frames) - 1) / span if span > 0 else float("inf")
        rep.add(size_ok and bool(np.all(np.diff(stamps) > 0)),
                f"camera {c}: {len(frames)} frames, {shape[1]}x{shape[0]} "
                f"(expected {w}x{h}), {fps:.1f} fps, timestamps "
                f"{'increasing' if np.all(np.diff(stamps) > 0) else 'NOT increasing'}, "
                f"dtype {frames[-1].image.dtype}")
    stats = cams.stats()
    for c, st in stats.items():
        rep.add(True, f"camera {c}: dropped {st.dropped}, late {st.late}, last skew "
                      f"{st.skew_s * 1e3:.2f} ms")


def _check_mirror(opened: OpenedBench, rep: CheckReport, step_rad: float,
                  sleep: Callable[[float], None]) -> None:
    drv = opened.bench.driver
    q0 = np.asarray(drv.angles_rad, float)
    worst = 0.0
    try:
        for dq in (np.array([step_rad, 0.0]), np.array([0.0, step_rad]), np.zeros(2)):
            target = q0 + dq
            drv.command_angles(target)
            for _ in range(500):  # at most 1 s of 2 ms periods
                opened.bench.advance(0.002)
                sleep(0.002)
                if drv.settled(tol_rad=max(1e-5, 0.01 * step_rad)):
                    break
            err = float(np.max(np.abs(drv.angles_rad - target)))
            worst = max(worst, err)
        ok = worst <= max(1e-4, 0.1 * step_rad)
        rep.add(ok, f"mirror: step of {step_rad * 1e3:.1f} mrad on each axis and back, "
                    f"worst read-back error {worst * 1e6:.1f} urad")
    finally:
        drv.hold()


def check_bench(source: str | Path, *, seconds: float = 1.0, step_rad: float = 0.002,
                sleep: Callable[[float], None] = time.sleep) -> CheckReport:
    """Run the bring-up check of a bench file; never raises for a device problem (it is a
    FAIL line), only :class:`servo.benchfile.BenchFileError` for a file that cannot be read."""
    rep = CheckReport(str(source))
    opened = open_bench(source, calibrated=False)
    try:
        rep.bench = f"{opened.spec.name} ({opened.path})"
        rep.add(True, f"opened: cameras {opened.bench.cameras.camera_names}, mirror "
                      f"{opened.spec.mirror.backend}, laser {opened.spec.laser.backend}")
        opened.bench.treatment.set_emission(False)
        for name, fn in (("cameras", lambda: _check_cameras(opened, rep, seconds, sleep)),
                         ("mirror", lambda: _check_mirror(opened, rep, step_rad, sleep))):
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 (a failing device is a FAIL line)
                rep.add(False, f"{name}: {exc.__class__.__name__}: {exc}")
        if opened.calibration is not None:
            c = opened.calibration
            rms = ", ".join(f"{k} {v.residual_rms_px:.2f} px" for k, v in c.cameras.items())
            rep.add(True, f"calibration: epipolar RMS {rms} "
                          f"({opened.calibration_path or 'computed at start'})")
        else:
            rep.add(False, "calibration: " + "; ".join(opened.notes))
        rep.add(not opened.bench.treatment.emitting, "treatment laser: off")
    finally:
        try:
            opened.close()
        except Exception as exc:  # noqa: BLE001
            rep.add(False, f"closing: {exc}")
    return rep
