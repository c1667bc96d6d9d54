"""Camera backend benchmark: ``python -m tools.device_benchmark [--seconds S]
[--backend file|folder|pylon-emu]`` prints JSON only.

Per backend, two cameras paired by :class:`servo.hardware.pairing.PairedCameras`, read by the
real servo loop (:class:`servo.loop.ServoLoop`, detection of both images, the simulated
mirror output behind :class:`servo.mirror.LimitedMirror`) stepping every 2 ms in real time:
grab latency (the frame's stamp to the step that first sees it, ms: p50/p99/max),
inter-frame jitter (std of the lead's stamp intervals, ms), pair skew (|right - left| stamps,
ms: p50/max), delivered pairs per second, and the loop's own rate (steps/s, step interval
p99/max in ms). Frames are synthetic (a
Gaussian spot on texture, 640x480). pylon emulation runs in a child process, because
``PYLON_CAMEMU`` must be set before pypylon is imported.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

BACKENDS = ("file", "folder", "pylon-emu")
W_PX, H_PX = 640, 480


def _frames(folder: Path, n: int = 8) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.uniform(40, 120, (H_PX, W_PX)), (0, 0), 3.0)
    y, x = np.mgrid[0:H_PX, 0:W_PX]
    for i in range(n):
        spot = 200 * np.exp(-((x - 100 - 50 * i) ** 2 + (y - 240) ** 2) / (2 * 4.0 ** 2))
        cv2.imwrite(str(folder / f"f{i:03d}.png"), np.clip(texture + spot, 0, 255)
                    .astype(np.uint8))
    return folder


def _video(folder: Path, path: Path, fps: float) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W_PX, H_PX))
    for p in sorted(folder.iterdir()):
        writer.write(cv2.cvtColor(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if values else None


def _loop_over(cams):
    """A servo loop over ``cams`` with the simulated mirror output (no motion asked)."""
    from servo.assemble import AssembledBench
    from servo.loop import LoopConfig, ServoLoop
    from servo.mirror import LimitedMirror
    from servo.sim import SimulatedTipTilt, SimulatedTreatmentLaser
    from servo.sim.rig import table2_rig

    driver = LimitedMirror(SimulatedTipTilt(), angle_limit_rad=0.095, max_rate_rad_s=2.5)
    bench = AssembledBench(name="device benchmark", cameras=cams, driver=driver,
                           treatment=SimulatedTreatmentLaser(),
                           kinematics=table2_rig().steering)
    return ServoLoop(bench, config=LoopConfig(mode="mono"), clock=time.monotonic)


def measure(cams, seconds: float, period_s: float = 0.002) -> dict:
    """Step a real-time servo loop over ``cams`` every ``period_s`` for ``seconds``; the
    figures in ms."""
    loop = _loop_over(cams)
    latency_ms, skew_ms, stamps, step_t = [], [], [], []
    last = None
    t_next = t0 = time.monotonic()
    while t_next - t0 < seconds:
        loop.step()
        now_s = time.monotonic()
        step_t.append(now_s)
        pair = loop.last_grab
        lead = pair[cams.camera_names[0]]
        if lead is not last:
            last = lead
            stamps.append(lead.stamp_s)
            latency_ms.append((now_s - lead.stamp_s) * 1e3)
            if len(pair) == 2:
                a, b = pair.values()
                skew_ms.append(abs(b.stamp_s - a.stamp_s) * 1e3)
        t_next += period_s
        time.sleep(max(0.0, t_next - time.monotonic()))
    intervals_ms = np.diff(stamps) * 1e3
    steps_ms = list(np.diff(step_t) * 1e3)
    stats = {n: s.to_json() for n, s in cams.stats().items()}
    return {
        "pairs": len(stamps),
        "fps": round(len(stamps) / seconds, 2),
        "grab_latency_ms": {"p50": _pct(latency_ms, 50), "p99": _pct(latency_ms, 99),
                            "max": _pct(latency_ms, 100)},
        "jitter_ms": round(float(np.std(intervals_ms)), 3) if len(intervals_ms) > 1 else None,
        "pair_skew_ms": {"p50": _pct(skew_ms, 50), "max": _pct(skew_ms, 100)},
        "loop": {"steps_per_s": round(len(step_t) / seconds, 1),
                 "step_interval_ms": {"p50": _pct(steps_ms, 50), "p99": _pct(steps_ms, 99),
                                      "max": _pct(steps_ms, 100)},
                 "faults": [f.code for f in loop.faults]},
        "stats": stats,
    }


def run_backend(backend: str, seconds: float, work: Path) -> dict:
    from servo.hardware.pairing import PairedCameras

    folder = _frames(work / "frames")
    if backend == "pylon-emu":
        from servo.hardware.pylon import PylonCamera

        cams = {"left": PylonCamera(emulate=True, index=0, image_source=folder),
                "right": PylonCamera(emulate=True, index=1, image_source=folder)}
        nominal = float(cams["left"].settings.get("AcquisitionFrameRateAbs", 100.0)) \
            if "AcquisitionFrameRateAbs" in cams["left"].settings else 100.0
        max_skew_s = 0.5 / nominal  # free running: up to half a period apart
    else:
        from servo.hardware.opencv import FileCamera

        fps = 60.0
        source = folder if backend == "folder" else _video(folder, work / "v.avi", fps)
        cams = {n: FileCamera(source, fps=fps) for n in ("left", "right")}
        nominal, max_skew_s = fps, 0.5 / fps
    paired = PairedCameras(cams, max_skew_s=max_skew_s)
    try:
        out = measure(paired, seconds)
    finally:
        paired.close()
    out.update(backend=backend, nominal_fps=nominal, image_px=[W_PX, H_PX],
               max_skew_ms=round(max_skew_s * 1e3, 3))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.device_benchmark")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--backend", choices=BACKENDS, action="append")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error("--seconds must be > 0")
    results = []
    for backend in args.backend or list(BACKENDS):
        if backend == "pylon-emu" and not args.child:
            env = {k: v for k, v in os.environ.items() if k != "PYLON_CAMEMU"}
            proc = subprocess.run([sys.executable, "-m", "tools.device_benchmark", "--child",
                                   "--backend", backend, "--seconds", str(args.seconds)],
                                  capture_output=True, text=True, env=env,
                                  cwd=Path(__file__).resolve().parents[1])
            try:
                results.extend(json.loads(proc.stdout)["backends"])
            except (json.JSONDecodeError, KeyError):
                results.append({"backend": backend, "error": proc.stderr.strip()[-500:]})
            continue
        with tempfile.TemporaryDirectory() as tmp:
            try:
                results.append(run_backend(backend, args.seconds, Path(tmp)))
            except Exception as exc:  # report and go on with the other backends
                results.append({"backend": backend, "error": f"{type(exc).__name__}: {exc}"})
    print(json.dumps({"seconds": args.seconds, "backends": results}, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
