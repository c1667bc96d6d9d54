"""Visual servoing of a laser beam through a mirror (Odira et al., Robotica 2022).

A pure NumPy/OpenCV library: bench model and ray tracing (:mod:`servo.rig`), renderer,
spot detector, control laws, mirror driver, weak calibration, the servo loop, the
treatment-laser interlock and no-fire zones (:mod:`servo.safety`, :mod:`servo.zones`) and
session recording (:mod:`servo.recording`). The names below are the public facade; the
modules hold the rest.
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
from .loop import LoopConfig, ServoLoop, Telemetry
from .mirror import DriverConfig, MirrorDriver, SimulatedMirrorDriver, TipTiltGeometry
from .recording import SessionRecorder
from .rig import Rig, table2_rig
from .safety import FireConditions, LaserInterlock, SafetyConfig, SafetyError
from .sim import SimulatedBench
from .zones import NoFireZone, ZoneSet

__all__ = [
    "AdaptiveMonoGeodesicLaw",
    "Calibration",
    "DriverConfig",
    "FireConditions",
    "LaserInterlock",
    "LoopConfig",
    "MirrorDriver",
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
    "ZoneSet",
    "table2_rig",
]
