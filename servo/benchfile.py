"""Bench files: a TOML description of a bench, validated, and the bench it opens.

A bench file names, per camera, its backend and device settings; for the mirror its backend,
channels, scale and limits; the treatment laser's enable line; the calibration file. It is
read with :mod:`tomllib` and validated with pydantic: unknown sections or keys are refused,
and every error names the field (``cameras.left.fps: must be > 0``). ``benches/sim.toml``
is the simulated Table II bench (the same as ``--bench sim``).

:func:`servo.assemble.open_bench` turns a file (or ``"sim"``) into the bench it describes.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

__all__ = ["SIM_BENCH", "BenchFileError", "BenchSpec", "load_bench_spec"]

SIM_BENCH = Path(__file__).resolve().parents[1] / "benches" / "sim.toml"


class BenchFileError(ValueError):
    """A bench file that cannot be used; the message names the file and the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Vec3 = tuple[float, float, float]


# -- cameras -----------------------------------------------------------------------------------
class SimCameraSpec(_Strict):
    """A camera of the simulated bench (rendered by :mod:`servo.sim.render`)."""

    backend: Literal["sim"]


class _CameraBase(_Strict):
    intrinsics: str | None = Field(None, description="JSON from python -m servo.intrinsics "
                                                     "(relative to the bench file); default a "
                                                     "nominal K (focal = image width)")


class FileCameraSpec(_CameraBase):
    """A video file or an image folder played at its own frame rate
    (:class:`servo.hardware.opencv.FileCamera`)."""

    backend: Literal["file"]
    path: str = Field(min_length=1, description="video file or image folder, relative to "
                                                "the bench file")
    fps: PositiveFloat | None = None
    loop: bool = True


class OpenCVCameraSpec(_CameraBase):
    """A V4L2/UVC camera through ``cv2.VideoCapture``
    (:class:`servo.hardware.opencv.OpenCVCamera`)."""

    backend: Literal["opencv"]
    device: int | str = Field(description="device index or path (/dev/video0)")
    width_px: int | None = Field(None, gt=0)
    height_px: int | None = Field(None, gt=0)
    fps: PositiveFloat | None = None
    exposure_us: PositiveFloat | None = None


class _GenICamBase(_CameraBase):
    exposure_us: PositiveFloat | None = None
    gain_db: float | None = Field(None, ge=0, allow_inf_nan=False)
    width_px: int | None = Field(None, gt=0)
    height_px: int | None = Field(None, gt=0)
    offset_x_px: int = Field(0, ge=0)
    offset_y_px: int = Field(0, ge=0)
    fps: PositiveFloat | None = None
    trigger: Literal["free", "software", "hardware"] = "free"
    trigger_source: str = "Line1"


class PylonCameraSpec(_GenICamBase):
    """A Basler camera through pypylon (:class:`servo.hardware.pylon.PylonCamera`)."""

    backend: Literal["pylon"]
    serial: str | None = Field(None, description="serial number; default the n-th device")
    index: int | None = Field(None, ge=0, description="n-th device when no serial is given")
    emulate: bool = Field(False, description="pylon's camera emulation (PYLON_CAMEMU)")
    image_source: str | None = Field(None, description="emulation: file or folder served "
                                                       "as frames; 'sim': frames rendered by "
                                                       "the simulated bench")

    @model_validator(mode="after")
    def _one_device(self) -> PylonCameraSpec:
        if self.serial is not None and self.index is not None:
            raise ValueError("serial and index: give one or neither")
        if self.image_source is not None and not self.emulate:
            raise ValueError("image_source: only for emulated cameras (emulate = true)")
        return self


class AravisCameraSpec(_GenICamBase):
    """A GenICam (GigE Vision / USB3 Vision) camera through Aravis
    (:class:`servo.hardware.aravis.AravisCamera`)."""

    backend: Literal["aravis"]
    device_id: str | None = Field(None, description="Aravis device id; default the first")
    fake: bool = Field(False, description="Aravis' fake camera (tests)")


CameraSpec = Annotated[SimCameraSpec | FileCameraSpec | OpenCVCameraSpec | PylonCameraSpec
                       | AravisCameraSpec, Field(discriminator="backend")]


class CamerasSpec(_Strict):
    left: CameraSpec
    right: CameraSpec | None = None
    max_skew_ms: PositiveFloat = Field(5.0, description="pairing: largest timestamp "
                                                        "difference of a stereo pair")
    stale_frame_ms: PositiveFloat = Field(50.0, description="a frame older than this is a "
                                                            "stale_frame fault (a few frame "
                                                            "periods of the cameras)")


# -- mirror ------------------------------------------------------------------------------------
class MirrorGeometrySpec(_Strict):
    """The steering mirror's geometry (world frame, mm): default the Table II bench's."""

    pivot_mm: Vec3 | None = None
    incoming: Vec3 | None = None
    rest_beam: Vec3 | None = None


class _MirrorBase(_Strict):
    angle_limit_rad: PositiveFloat = 0.095
    max_rate_rad_s: PositiveFloat = 2.5
    geometry: MirrorGeometrySpec = MirrorGeometrySpec()


class SimMirrorSpec(_MirrorBase):
    backend: Literal["sim"]
    gain_rad_per_v: PositiveFloat = 0.01
    voltage_range_v: tuple[float, float] = (-10.0, 10.0)
    slew_rad_s: PositiveFloat = 20.0
    bandwidth_hz: PositiveFloat = 250.0


class NidaqMirrorSpec(_MirrorBase):
    """Two NI analog outputs into the piezo amplifier (:class:`servo.hardware.nidaq.
    NidaqMirror`): ``volts = offset_v + sign * volts_per_rad * angle`` per axis."""

    backend: Literal["nidaq"]
    channels: tuple[str, str] = Field(description="AO channels (tip, tilt), e.g. Dev1/ao0")
    volts_per_rad: tuple[PositiveFloat, PositiveFloat]
    offset_v: tuple[float, float] = (0.0, 0.0)
    sign: tuple[Literal[-1, 1], Literal[-1, 1]] = (1, 1)
    limits_v: tuple[float, float] = Field(description="amplifier input range, e.g. [-2, 12] "
                                                      "V for an E-617")
    timing: Literal["on_demand", "hw_single_point"] = "on_demand"
    sample_rate_hz: PositiveFloat = 1000.0
    sensor_channels: tuple[str, str] | None = None
    sensor_volts_per_rad: tuple[float, float] | None = None
    sensor_offset_v: tuple[float, float] = (0.0, 0.0)
    initial_rad: tuple[float, float] = Field((0.0, 0.0), description="written at open (the "
                                                                      "output is unknown "
                                                                      "before)")

    @model_validator(mode="after")
    def _limits(self) -> NidaqMirrorSpec:
        lo, hi = self.limits_v
        if not lo < hi:
            raise ValueError(f"limits_v: low {lo} must be below high {hi}")
        if (self.sensor_channels is None) != (self.sensor_volts_per_rad is None):
            raise ValueError("sensor_channels and sensor_volts_per_rad go together")
        return self


class PiMirrorSpec(_MirrorBase):
    """A PI GCS controller (E-727 + S-330) through pipython (:class:`servo.hardware.pi.
    PiMirror`): ``position = offset_units + sign * units_per_rad * angle``."""

    backend: Literal["pi"]
    host: str | None = None
    port: int = Field(50000, gt=0, lt=65536)
    usb_serial: str | None = None
    axes: tuple[str, str] = ("A", "B")
    units_per_rad: tuple[PositiveFloat, PositiveFloat] = Field(
        description="controller units per rad (mrad axes: 1000)")
    offset_units: tuple[float, float] = (0.0, 0.0)
    sign: tuple[Literal[-1, 1], Literal[-1, 1]] = (1, 1)

    @model_validator(mode="after")
    def _link(self) -> PiMirrorSpec:
        if (self.host is None) == (self.usb_serial is None):
            raise ValueError("give exactly one of host (TCP) or usb_serial (USB)")
        return self


MirrorSpec = Annotated[SimMirrorSpec | NidaqMirrorSpec | PiMirrorSpec,
                       Field(discriminator="backend")]


# -- laser, calibration, simulation ------------------------------------------------------------
class SimLaserSpec(_Strict):
    backend: Literal["sim"]


class NidaqLaserSpec(_Strict):
    """The treatment laser's enable input on an NI digital line (:class:`servo.hardware.
    nidaq.NidaqLaserLine`); the aiming beam is not switched."""

    backend: Literal["nidaq"]
    line: str = Field(min_length=1, description="digital line, e.g. Dev1/port0/line0")
    active_high: bool = True


LaserSpec = Annotated[SimLaserSpec | NidaqLaserSpec, Field(discriminator="backend")]


class CalibrationSpec(_Strict):
    """``file``: JSON written by ``python -m servo.calibrate`` (relative to the bench file);
    ``source = "simulated"``: computed at start on the simulated bench (sim mirror only)."""

    file: str | None = None
    source: Literal["file", "simulated"] = "file"
    # Defaults: servo.bench_calibration.CalibrationLimits (justified there).
    max_epipolar_rms_px: PositiveFloat = 0.5
    max_epipolar_px: PositiveFloat = 2.0
    min_points: int = Field(24, ge=8)
    max_lr_rms_px: PositiveFloat = 1.0
    health_limit_px: PositiveFloat = Field(2.0, description="while running: the spot pairs' "
                                                            "median epipolar residual above "
                                                            "which the calibration is "
                                                            "reported drifted (no arming)")

    @model_validator(mode="after")
    def _where(self) -> CalibrationSpec:
        if self.source == "file" and not self.file:
            raise ValueError("file: needed when source is 'file'")
        return self


class SimSpec(_Strict):
    """The simulated scene (sim cameras or emulated frames rendered by it)."""

    surface: Literal["plane", "sphere"] = "plane"
    specular: bool = False
    camera_fps: PositiveFloat | None = Field(100.0, description="exposures per second of "
                                                                "the simulated cameras")
    readout: Literal["pipelined", "sync"] = Field(
        "pipelined", description="pipelined: each exposure is rendered in a worker thread "
                                 "and delivered 4 ms later (a camera's readout), so the "
                                 "loop thread only detects; sync: rendered in the loop's "
                                 "grab (servo.sim.SimulatedBench)")
    tissue_motion: Literal["none", "breathing", "pulse", "all"] = Field(
        "none", description="physiological motion of the simulated tissue "
                            "(servo.sim.motion)")
    breathing_mm: float = Field(2.0, ge=0, le=10, allow_inf_nan=False,
                                description="breathing amplitude (peak, mm)")
    pulse_mm: float = Field(0.2, ge=0, le=10, allow_inf_nan=False,
                            description="pulsation amplitude (peak, mm)")


class BenchSpec(_Strict):
    """A bench file's content."""

    name: str = Field(min_length=1)
    cameras: CamerasSpec
    mirror: MirrorSpec
    laser: LaserSpec
    calibration: CalibrationSpec
    sim: SimSpec = SimSpec()

    @model_validator(mode="after")
    def _consistent(self) -> BenchSpec:
        cams = [c for c in (self.cameras.left, self.cameras.right) if c is not None]
        if any(c.backend == "sim" for c in cams) and self.mirror.backend != "sim":
            raise ValueError("cameras: 'sim' cameras render the simulated mirror's beam; "
                             "they need mirror.backend = 'sim'")
        if any(c.backend == "sim" for c in cams) and not all(c.backend == "sim"
                                                             for c in cams):
            raise ValueError("cameras: 'sim' cameras cannot be mixed with other backends")
        if self.calibration.source == "simulated" and self.mirror.backend != "sim":
            raise ValueError("calibration.source: 'simulated' needs mirror.backend = 'sim'")
        for c in cams:
            if getattr(c, "image_source", None) == "sim" and self.mirror.backend != "sim":
                raise ValueError("image_source: 'sim' needs mirror.backend = 'sim'")
        return self


def _format_errors(path: str, exc: ValidationError) -> str:
    lines = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e["loc"] if not str(p).startswith("function-"))
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key (not part of the bench file format)"
        elif e["type"] == "union_tag_invalid":
            msg = f"unknown backend {e['input'].get('backend')!r} " \
                  f"(expected {e['ctx']['expected_tags']})" if isinstance(e["input"], dict) \
                else msg
        elif e["type"] == "union_tag_not_found":
            msg = "missing 'backend'"
        lines.append(f"{loc or '(top level)'}: {msg}")
    return f"{path}: " + "; ".join(lines)


def load_bench_spec(path: str | Path) -> BenchSpec:
    """Read and validate a bench file; :class:`BenchFileError` names the field on error."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise BenchFileError(f"{p}: no such bench file") from None
    except tomllib.TOMLDecodeError as exc:
        raise BenchFileError(f"{p}: not valid TOML ({exc})") from None
    try:
        return BenchSpec.model_validate(data)
    except ValidationError as exc:
        raise BenchFileError(_format_errors(str(p), exc)) from None
