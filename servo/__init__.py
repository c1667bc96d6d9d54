"""Visual servoing of a laser beam through a mirror (Odira et al., Robotica 2022).

A pure NumPy/OpenCV library: bench model and ray tracing (:mod:`servo.rig`), renderer,
spot detector, control laws, mirror driver, weak calibration and the servo loop. The names
below are the public facade; the modules hold the rest.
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
from .rig import Rig, table2_rig
from .sim import SimulatedBench

__all__ = [
    "AdaptiveMonoGeodesicLaw",
    "Calibration",
    "DriverConfig",
    "LoopConfig",
    "MirrorDriver",
    "MonoGeodesicLaw",
    "MonoLinearLaw",
    "Rig",
    "ServoLoop",
    "SimulatedBench",
    "SimulatedMirrorDriver",
    "Spot",
    "SpotDetector",
    "StereoEpipolarLaw",
    "StereoLinearLaw",
    "Telemetry",
    "TipTiltGeometry",
    "table2_rig",
]
