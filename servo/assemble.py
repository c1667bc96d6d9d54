"""Open the bench a bench file describes: devices, limits, kinematics, calibration.

:func:`open_bench` reads a bench file (:mod:`servo.benchfile`; ``"sim"`` is
``benches/sim.toml``) and returns an :class:`OpenedBench`: the :class:`servo.devices.Bench`,
its weak calibration (loaded from the calibration file and checked against the file's
quality limits, or computed on the simulated bench), and on the simulated bench the rig
(3D view, ground truth). Vendor libraries are imported only when a backend that needs them
is opened (:mod:`servo.hardware`). Devices opened before a failure are closed again.
"""

from __future__ import annotations

import atexit
import json
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import ValidationError

from .bench_calibration import CalibrationLimits, CalibrationRejected, load_calibration
from .benchfile import SIM_BENCH, BenchFileError, BenchSpec, SimSpec, load_bench_spec
from .calibration import Calibration
from .devices import Bench, CameraSet, MirrorDriver, TreatmentLaser
from .mirror import LimitedMirror, TipTiltGeometry

__all__ = ["AssembledBench", "OpenedBench", "calibration_limits", "open_bench", "sim_bench"]


class AssembledBench:
    """A :class:`servo.devices.Bench` put together from devices: cameras, the limited
    mirror driver, the treatment laser, and the mirror's kinematics."""

    def __init__(self, *, name: str, cameras: CameraSet, driver: MirrorDriver,
                 treatment: TreatmentLaser, kinematics: TipTiltGeometry) -> None:
        self.name = name
        self.cameras = cameras
        self.driver = driver
        self.treatment = treatment
        self.kinematics = kinematics
        self._closed = False

    def m_z(self) -> np.ndarray:
        return self.kinematics.beam_direction(self.driver.angles_rad)

    def advance(self, dt_s: float) -> None:
        self.driver.advance(dt_s)
        self.treatment.advance(dt_s)

    def close(self) -> None:
        """Laser off first, then the mirror held and released, then the cameras; whatever
        raises, the rest still runs."""
        if self._closed:
            return
        self._closed = True
        errors = []
        for fn in (self.treatment.close, self.driver.close, self.cameras.close):
            try:
                fn()
            except Exception as exc:  # noqa: BLE001
                errors.append(exc)
        if errors:
            raise RuntimeError(f"closing the bench: {errors[0]}") from errors[0]


@dataclass
class OpenedBench:
    """A bench ready for the console: the devices, the calibration, what the file said.

    ``calibration`` is ``None`` only when opened with ``calibrated=False`` (bring-up with
    ``--check``, ``python -m servo.calibrate``). ``rig`` is the simulated geometry (3D view,
    ground truth), ``None`` on hardware.
    """

    bench: Bench
    spec: BenchSpec
    path: Path
    calibration: Calibration | None = None
    calibration_path: Path | None = None
    rig: Any = None
    sim: Any = None  # the servo.sim.SimulatedBench behind a simulated bench
    notes: list[str] = field(default_factory=list)

    @property
    def simulated(self) -> bool:
        return self.rig is not None

    def close(self) -> None:
        self.bench.close()


def _resolve(base: Path, name: str | None) -> Path | None:
    if name is None:
        return None
    p = Path(name).expanduser()
    return p if p.is_absolute() else (base.parent / p)


def sim_bench(*, specular: bool = False, camera_fps: float | None = 100.0,
              surface: Literal["plane", "sphere"] = "plane",
              tissue_motion: Literal["none", "breathing", "pulse", "all"] = "none",
              breathing_mm: float = 2.0, pulse_mm: float = 0.2,
              readout: Literal["pipelined", "sync"] = "pipelined") -> OpenedBench:
    """The simulated Table II bench, calibrated (``--bench sim``, with these scene options;
    ``tissue_motion``: :func:`servo.sim.motion.tissue_motion`; ``readout``:
    :class:`servo.sim.SimulatedBench`). ValueError names a bad option."""
    spec = load_bench_spec(SIM_BENCH)
    try:
        sim = SimSpec(surface=surface, specular=specular, camera_fps=camera_fps,
                      tissue_motion=tissue_motion, breathing_mm=breathing_mm,
                      pulse_mm=pulse_mm, readout=readout)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise ValueError(f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}") from None
    spec = spec.model_copy(update={"sim": sim})
    return _open(spec, SIM_BENCH, calibrated=True)


def open_bench(source: str | Path = "sim", *, calibrated: bool = True) -> OpenedBench:
    """Open the bench of a bench file (``"sim"``: ``benches/sim.toml``).

    With ``calibrated`` (the console), the weak calibration must load and meet the file's
    quality limits, else :class:`BenchFileError` says why (the console refuses to start:
    run ``python -m servo.calibrate --bench FILE``).
    """
    path = SIM_BENCH if str(source) == "sim" else Path(source)
    return _open(load_bench_spec(path), path, calibrated=calibrated)


def _open(spec: BenchSpec, path: Path, *, calibrated: bool) -> OpenedBench:
    if spec.mirror.backend == "sim":
        opened = _open_simulated(spec, path)
    else:
        opened = _open_hardware(spec, path)
    try:
        _calibrate(opened, calibrated=calibrated)
    except BaseException:
        opened.close()
        raise
    return opened


def _calibrate(opened: OpenedBench, *, calibrated: bool) -> None:
    spec = opened.spec
    if spec.calibration.source == "simulated":
        opened.calibration = opened.sim.calibrate()
        opened.notes.append("calibration computed on the simulated bench at start")
        return
    cal_path = _resolve(opened.path, spec.calibration.file)
    opened.calibration_path = cal_path
    cams = opened.bench.cameras
    try:
        cal = load_calibration(cal_path, calibration_limits(spec),
                               cameras={c: cams.intrinsics(c) for c in cams.camera_names})
    except CalibrationRejected as exc:
        why = str(exc).replace("--bench FILE", f"--bench {opened.path}")
        if calibrated:
            raise BenchFileError(f"{opened.path}: {why}") from None
        opened.notes.append(why)
        return
    opened.calibration = cal


def calibration_limits(spec: BenchSpec) -> CalibrationLimits:
    """The bench file's ``[calibration]`` quality limits."""
    c = spec.calibration
    return CalibrationLimits(max_epipolar_rms_px=c.max_epipolar_rms_px,
                             max_epipolar_px=c.max_epipolar_px, min_points=c.min_points,
                             max_lr_rms_px=c.max_lr_rms_px)


# -- the simulated bench (sim mirror; sim cameras or emulated cameras fed by it) --------------
def _sim_rig(spec: BenchSpec):
    from .sim.rig import table2_rig

    if spec.mirror.geometry.model_dump(exclude_none=True):
        raise BenchFileError("mirror.geometry: the simulated bench has the Table II geometry; "
                             "leave it out")
    return table2_rig(surface=spec.sim.surface)


def _open_simulated(spec: BenchSpec, path: Path) -> OpenedBench:
    from .sim import DriverConfig, SimulatedBench
    from .sim.render import RenderConfig

    m = spec.mirror
    cfg = DriverConfig(gain_rad_per_v=m.gain_rad_per_v, voltage_range_v=m.voltage_range_v,
                       angle_limit_rad=m.angle_limit_rad, slew_rad_s=m.slew_rad_s,
                       max_rate_rad_s=m.max_rate_rad_s, bandwidth_hz=m.bandwidth_hz)
    from .sim.motion import tissue_motion

    motion = tissue_motion(spec.sim.tissue_motion, breathing_mm=spec.sim.breathing_mm,
                           pulse_mm=spec.sim.pulse_mm)
    sim = SimulatedBench(_sim_rig(spec), render=RenderConfig(specular=spec.sim.specular),
                         driver_config=cfg, camera_fps=spec.sim.camera_fps,
                         tissue_motion=motion, readout=spec.sim.readout)
    sim.name = spec.name
    if spec.cameras.left.backend == "sim":
        if spec.cameras.right is None:
            raise BenchFileError("cameras.right: the simulated bench has two cameras")
        opened = OpenedBench(sim, spec, path, rig=sim.rig)
    else:
        cameras = _open_cameras(spec, path, sim=sim)
        bench = AssembledBench(name=spec.name, cameras=cameras, driver=sim.driver,
                               treatment=sim.treatment, kinematics=sim.kinematics)
        opened = OpenedBench(bench, spec, path, rig=sim.rig)
        opened.notes.append("cameras replay frames rendered by the simulated bench; the "
                            "spot does not follow the mirror")
    opened.sim = sim
    return opened


def render_sim_frames(sim, out_dir: Path, *, n: int = 24, radius_rad: float = 0.02) -> dict:
    """Frames of the simulated bench with the mirror moving on a small circle, written as
    PNG per camera (``out_dir/left``, ``out_dir/right``): the emulated cameras' images."""
    dirs = {}
    for c in sim.camera_names:
        dirs[c] = out_dir / c
        dirs[c].mkdir(parents=True, exist_ok=True)
    for k in range(n):
        a = 2 * np.pi * k / n
        sim.driver.command_angles(radius_rad * np.array([np.cos(a), np.sin(a)]))
        sim.settle(0.01)
        for c, frame in sim._grab().items():
            cv2.imwrite(str(dirs[c] / f"{k:04d}.png"), frame.image)
    sim.driver.command_angles(np.zeros(2))
    sim.settle(0.01)
    return dirs


# -- hardware ------------------------------------------------------------------------------------
def _intrinsics(path: Path, cam_spec) -> np.ndarray | None:
    f = _resolve(path, getattr(cam_spec, "intrinsics", None))
    if f is None:
        return None
    try:
        K = np.asarray(json.loads(f.read_text())["K"], float)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BenchFileError(f"intrinsics: cannot read K from {f} ({exc})") from None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise BenchFileError(f"intrinsics: K in {f} is not a finite 3x3 matrix")
    return K


def _camera(name: str, cam_spec, path: Path, frames_dir: Path | None):
    """One :class:`servo.devices.Camera` from its spec (vendor library loaded here)."""
    b = cam_spec.backend
    if b == "file":
        from .hardware.opencv import FileCamera

        src = _resolve(path, cam_spec.path)
        return FileCamera(src, fps=cam_spec.fps, loop=cam_spec.loop)
    if b == "opencv":
        from .hardware.opencv import OpenCVCamera

        return OpenCVCamera(cam_spec.device, width_px=cam_spec.width_px,
                            height_px=cam_spec.height_px, fps=cam_spec.fps,
                            exposure_us=cam_spec.exposure_us)
    common = dict(exposure_us=cam_spec.exposure_us, gain_db=cam_spec.gain_db,
                  width_px=cam_spec.width_px, height_px=cam_spec.height_px,
                  offset_x_px=cam_spec.offset_x_px, offset_y_px=cam_spec.offset_y_px,
                  fps=cam_spec.fps, trigger=cam_spec.trigger,
                  trigger_source=cam_spec.trigger_source)
    if b == "pylon":
        from .hardware.pylon import PylonCamera

        src = cam_spec.image_source
        if src == "sim":
            src = frames_dir / name
        elif src is not None:
            src = _resolve(path, src)
        return PylonCamera(serial=cam_spec.serial, index=cam_spec.index,
                           emulate=cam_spec.emulate, image_source=src, **common)
    if b == "aravis":
        from .hardware.aravis import AravisCamera

        return AravisCamera(device_id=cam_spec.device_id, fake=cam_spec.fake, **common)
    raise BenchFileError(f"cameras.{name}.backend: {b!r} cannot be opened here")


def _open_cameras(spec: BenchSpec, path: Path, *, sim=None) -> CameraSet:
    from .hardware.pairing import PairedCameras

    specs = {"left": spec.cameras.left}
    if spec.cameras.right is not None:
        specs["right"] = spec.cameras.right
    frames_dir = None
    if any(getattr(c, "image_source", None) == "sim" for c in specs.values()):
        frames_dir = Path(tempfile.mkdtemp(prefix="laser-console-frames-"))
        # The emulated cameras read these files while grabbing: removed at exit.
        atexit.register(shutil.rmtree, frames_dir, ignore_errors=True)
        render_sim_frames(sim, frames_dir)
    cameras = {}
    try:
        for name, c in specs.items():
            try:
                cameras[name] = _camera(name, c, path, frames_dir)
            except (RuntimeError, ValueError, OSError) as exc:
                raise BenchFileError(f"cameras.{name}: {exc}") from None
        K = {name: k for name, c in specs.items()
             if (k := _intrinsics(path, c)) is not None}
        if sim is not None:  # emulated cameras replaying the simulated bench's images
            K = {name: sim.intrinsics(name) for name in specs}
        return PairedCameras(cameras, intrinsics=K, max_skew_s=spec.cameras.max_skew_ms * 1e-3)
    except BaseException:
        for cam in cameras.values():
            try:
                cam.close()
            except Exception:  # noqa: BLE001
                pass
        raise


def _kinematics(spec: BenchSpec) -> TipTiltGeometry:
    """The steering mirror's geometry from the bench file (default: Table II's)."""
    from .sim.rig import table2_rig

    ref = table2_rig().steering
    g = spec.mirror.geometry
    return TipTiltGeometry(np.asarray(g.pivot_mm if g.pivot_mm else ref.pivot_mm, float),
                           np.asarray(g.incoming if g.incoming else ref.w_incoming, float),
                           np.asarray(g.rest_beam if g.rest_beam else ref.w_R_m[:, 2], float))


def _mirror_output(spec: BenchSpec):
    m = spec.mirror
    if m.backend == "nidaq":
        from .hardware.nidaq import NidaqMirror

        return NidaqMirror(m.channels, volts_per_rad=m.volts_per_rad, offset_v=m.offset_v,
                           sign=m.sign, limits_v=m.limits_v, timing=m.timing,
                           sample_rate_hz=m.sample_rate_hz, sensor_channels=m.sensor_channels,
                           sensor_volts_per_rad=m.sensor_volts_per_rad or 1.0,
                           sensor_offset_v=m.sensor_offset_v, initial_rad=m.initial_rad)
    if m.backend == "pi":
        from .hardware.pi import PiMirror

        return PiMirror(host=m.host, port=m.port, usb_serial=m.usb_serial, axes=m.axes,
                        units_per_rad=m.units_per_rad, offset_units=m.offset_units,
                        sign=m.sign)
    raise BenchFileError(f"mirror.backend: {m.backend!r} cannot be opened here")


def _laser(spec: BenchSpec):
    if spec.laser.backend == "nidaq":
        from .hardware.nidaq import NidaqLaserLine

        return NidaqLaserLine(spec.laser.line, active_high=spec.laser.active_high)
    from .sim.laser import SimulatedTreatmentLaser

    return SimulatedTreatmentLaser()


def _open_hardware(spec: BenchSpec, path: Path) -> OpenedBench:
    """Laser line first (off), then the mirror, then the cameras; what was opened is closed
    again when a later device fails."""
    opened: list = []
    try:
        try:
            laser = _laser(spec)
        except (RuntimeError, ValueError, OSError) as exc:
            raise BenchFileError(f"laser: {exc}") from None
        opened.append(laser)
        try:
            output = _mirror_output(spec)
        except (RuntimeError, ValueError, OSError) as exc:
            raise BenchFileError(f"mirror: {exc}") from None
        opened.append(output)
        driver = LimitedMirror(output, angle_limit_rad=spec.mirror.angle_limit_rad,
                               max_rate_rad_s=spec.mirror.max_rate_rad_s)
        cameras = _open_cameras(spec, path)
    except BaseException:
        for dev in reversed(opened):
            try:
                dev.close()
            except Exception:  # noqa: BLE001
                pass
        raise
    bench = AssembledBench(name=spec.name, cameras=cameras, driver=driver, treatment=laser,
                           kinematics=_kinematics(spec))
    return OpenedBench(bench, spec, path)
