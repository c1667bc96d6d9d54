"""The simulated bench: the paper's Table II geometry, ray tracing, image formation and the
simulated devices, behind the same protocols (:mod:`servo.devices`) as hardware.

- :mod:`servo.sim.rig`: cameras, laser, auxiliary mirror, tissue; ray tracing.
- :mod:`servo.sim.surfaces`, :mod:`servo.sim.texture`: tissue shape and look.
- :mod:`servo.sim.render`: synthetic camera images.
- :mod:`servo.sim.mirror`: the DAC/amplifier/piezo chain (:class:`SimulatedMirrorDriver`).
- :mod:`servo.sim.laser`: :class:`SimulatedTreatmentLaser`.
- :mod:`servo.sim.bench`: :class:`SimulatedBench`, all of it together (and the ground truth).
"""

from .bench import SimulatedBench, SimulatedCameras
from .laser import SimulatedTreatmentLaser
from .mirror import DriverConfig, SimulatedMirrorDriver, SimulatedTipTilt

__all__ = [
    "DriverConfig",
    "SimulatedBench",
    "SimulatedCameras",
    "SimulatedMirrorDriver",
    "SimulatedTipTilt",
    "SimulatedTreatmentLaser",
]
