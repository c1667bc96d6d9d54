"""The simulated tip/tilt chain: DAC, analog amplifier, piezo platform.

:class:`SimulatedTipTilt` is a :class:`servo.devices.MirrorOutput` reproducing the paper's
electrical chain (Section 5.1): angle <-> voltage, voltage range, slew rate, DAC
quantisation, first-order mechanics. :class:`SimulatedMirrorDriver` puts the shared clamps
and rate limit (:class:`servo.mirror.LimitedMirror`) in front of it, as for any backend.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import check_vector
from ..mirror import LimitedMirror

__all__ = ["DriverConfig", "SimulatedMirrorDriver", "SimulatedTipTilt"]


@dataclass(frozen=True)
class DriverConfig:
    """Electrical and mechanical parameters of the tip/tilt chain (both axes alike).

    Angles are mechanical mirror angles; the beam turns by about twice as much.
    ``angle = gain_rad_per_v * (voltage - offset_v)`` per axis.

    Limits the driver enforces whatever it is asked: commands are clamped to
    ``voltage_range_v`` and ``angle_limit_rad``; the setpoint then moves toward the request at
    most ``max_rate_rad_s`` (per axis, per step: ``max_rate_rad_s * dt_s``), a safety rate
    limit well under the amplifier's physical ``slew_rad_s``. A 200 px move at gain 10 needs
    0.77 rad/s; the whole range at gain 10, 1.9 rad/s.
    """

    gain_rad_per_v: float = 0.01
    offset_v: tuple[float, float] = (0.0, 0.0)
    voltage_range_v: tuple[float, float] = (-10.0, 10.0)
    angle_limit_rad: float = 0.095
    slew_rad_s: float = 20.0
    max_rate_rad_s: float = 2.5
    dac_bits: int = 16
    bandwidth_hz: float = 250.0

    def __post_init__(self) -> None:
        lo, hi = self.voltage_range_v
        checks = {
            "gain_rad_per_v": self.gain_rad_per_v > 0,
            "voltage_range_v": lo < hi,
            "angle_limit_rad": self.angle_limit_rad > 0,
            "slew_rad_s": self.slew_rad_s > 0,
            "max_rate_rad_s": self.max_rate_rad_s > 0,
            "dac_bits": 1 <= self.dac_bits <= 32,
            "bandwidth_hz": self.bandwidth_hz > 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"{name} is out of range: {getattr(self, name)!r}")
        if not all(np.isfinite(self.offset_v)) or len(self.offset_v) != 2:
            raise ValueError("offset_v must be two finite voltages")

    @property
    def lsb_v(self) -> float:
        """One DAC step in volts."""
        lo, hi = self.voltage_range_v
        return (hi - lo) / (2**self.dac_bits - 1)

    def angles2volts(self, angles_rad: np.ndarray) -> np.ndarray:
        return np.asarray(angles_rad, float) / self.gain_rad_per_v + np.asarray(self.offset_v)

    def volts2angles(self, volts_v: np.ndarray) -> np.ndarray:
        return self.gain_rad_per_v * (np.asarray(volts_v, float) - np.asarray(self.offset_v))


class SimulatedTipTilt:
    """The output chain of :class:`DriverConfig`: :meth:`write_angles` sets the DAC (the
    voltage quantised to its step, :attr:`output_v`); per :meth:`advance`, the amplifier's
    output (:attr:`amplifier_v`) moves toward it at most at the slew rate, and the mirror
    follows through a first-order lag of bandwidth ``bandwidth_hz``."""

    def __init__(self, config: DriverConfig | None = None,
                 initial_rad: tuple[float, float] = (0.0, 0.0)) -> None:
        self.config = config or DriverConfig()
        q0 = check_vector(initial_rad, "initial_rad", size=2)
        lo, hi = self.range_rad
        self._dac_v = self._quantise(self.config.angles2volts(np.clip(q0, lo, hi)))
        self._amp_v = self._dac_v.copy()
        self._angles = self.config.volts2angles(self._amp_v)
        self.slewed = False
        self._closed = False

    @property
    def range_rad(self) -> tuple[np.ndarray, np.ndarray]:
        lo_v, hi_v = self.config.voltage_range_v
        return (self.config.volts2angles(np.full(2, lo_v)),
                self.config.volts2angles(np.full(2, hi_v)))

    def _quantise(self, v: np.ndarray) -> np.ndarray:
        lo = self.config.voltage_range_v[0]
        lsb = self.config.lsb_v
        return lo + np.round((v - lo) / lsb) * lsb

    def write_angles(self, angles_rad: np.ndarray) -> None:
        if self._closed:
            raise RuntimeError("the simulated mirror output is closed")
        q = check_vector(angles_rad, "angles_rad", size=2)
        lo, hi = self.range_rad
        if np.any(q < lo - 1e-12) or np.any(q > hi + 1e-12):
            raise ValueError(f"angles_rad {q.tolist()} outside the output range "
                             f"{lo.tolist()}..{hi.tolist()}")
        self._dac_v = self._quantise(self.config.angles2volts(q))

    def read_angles(self) -> np.ndarray:
        return self._angles.copy()

    @property
    def output_v(self) -> np.ndarray:
        """The DAC's output (2,) in volts."""
        return self._dac_v.copy()

    @property
    def amplifier_v(self) -> np.ndarray:
        """The amplifier's output (2,) in volts (slew-limited)."""
        return self._amp_v.copy()

    def advance(self, dt_s: float) -> None:
        cfg = self.config
        max_step_v = cfg.slew_rad_s / cfg.gain_rad_per_v * dt_s
        want = self._dac_v - self._amp_v
        step = np.clip(want, -max_step_v, max_step_v)
        self.slewed = bool(np.any(np.abs(step) < np.abs(want) - 1e-12))
        self._amp_v = self._amp_v + step
        target = cfg.volts2angles(self._amp_v)
        alpha = 1.0 - math.exp(-2.0 * math.pi * cfg.bandwidth_hz * dt_s)
        self._angles = self._angles + alpha * (target - self._angles)

    def close(self) -> None:
        """Stop accepting writes; the simulated amplifier keeps its output."""
        self._closed = True


class SimulatedMirrorDriver(LimitedMirror):
    """The simulated tip/tilt chain behind the shared clamps and rate limit.

    Parameters
    ----------
    config : the chain and its limits (``angle_limit_rad``, ``max_rate_rad_s``).
    initial_rad : starting angles (tip, tilt).
    """

    def __init__(self, config: DriverConfig | None = None,
                 initial_rad: tuple[float, float] = (0.0, 0.0)) -> None:
        self.config = config or DriverConfig()
        super().__init__(SimulatedTipTilt(self.config, initial_rad),
                         angle_limit_rad=self.config.angle_limit_rad,
                         max_rate_rad_s=self.config.max_rate_rad_s)

    def _output_slew_limited(self) -> bool:
        return self.output.slewed
