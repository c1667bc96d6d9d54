"""Visual servoing of a laser beam through a mirror (Odira et al., Robotica 2022).

A pure NumPy/OpenCV library: device protocols (:mod:`servo.devices`), the simulated bench
(:mod:`servo.sim`: ray tracing, renderer), bench files (:mod:`servo.benchfile`), spot
detector, control laws, mirror driver, weak calibration, the servo loop, the treatment-laser
interlock and no-fire zones (:mod:`servo.safety`, :mod:`servo.zones`) and session recording
(:mod:`servo.recording`). The names below are the public facade; the modules hold the rest.
"""

from .calibration import Calibration
from .control import (
    AdaptiveMonoGeodesicLaw,
    MonoGeodesicLaw,
    MonoLinearLaw,
    StereoEpipolarLaw,
    StereoLinearLaw,
)
from .detect import Spot, SpotDetector
from .devices import Bench, CameraSet, Frame, MirrorDriver, MirrorOutput, TreatmentLaser
from .loop import LoopConfig, ServoLoop, Telemetry
from .mirror import LimitedMirror, TipTiltGeometry
from .recording import SessionRecorder
from .safety import FireConditions, LaserInterlock, SafetyConfig, SafetyError
from .sim import DriverConfig, SimulatedBench, SimulatedMirrorDriver
from .sim.rig import Rig, table2_rig
from .zones import NoFireZone, ZoneSet

__all__ = [
    "AdaptiveMonoGeodesicLaw",
    "Bench",
    "CameraSet",
    "Calibration",
    "DriverConfig",
    "FireConditions",
    "Frame",
    "LaserInterlock",
    "LimitedMirror",
    "LoopConfig",
    "MirrorDriver",
    "MirrorOutput",
    "MonoGeodesicLaw",
    "MonoLinearLaw",
    "NoFireZone",
    "Rig",
    "SafetyConfig",
    "SafetyError",
    "ServoLoop",
    "SessionRecorder",
    "SimulatedBench",
    "SimulatedMirrorDriver",
    "Spot",
    "SpotDetector",
    "StereoEpipolarLaw",
    "StereoLinearLaw",
    "Telemetry",
    "TipTiltGeometry",
    "TreatmentLaser",
    "ZoneSet",
    "table2_rig",
]
