"""The simulated bench (a :class:`servo.devices.Bench`) as the calibration tests use it: the
tissue's offset tracked (``SimulatedBench.move_tissue_mm`` moves it relative to where it is)
and its renderers cached per depth; faulty drivers and a guarded treatment laser for the
refusal tests."""

from __future__ import annotations

import numpy as np

from servo.sim import SimulatedBench


class TrackedBench(SimulatedBench):
    """:class:`SimulatedBench` at 25 fps that knows where its tissue is (mm from nominal)."""

    def __init__(self, **kw) -> None:
        kw.setdefault("camera_fps", 25.0)
        super().__init__(**kw)
        self.tissue_offset_mm = 0.0
        self.moves_mm: list[float] = []
        self._at: dict[float, tuple] = {0.0: (self.rig, self.renderers)}
        self.treatment = GuardedLaser()

    def _shift(self, offset_mm: float) -> None:
        target = round(self.tissue_offset_mm + float(offset_mm), 9)
        if target in self._at:
            self.rig, self.renderers = self._at[target]
        else:
            SimulatedBench.move_tissue_mm(self, offset_mm)
            self._at[target] = (self.rig, self.renderers)
        self.tissue_offset_mm = target

    def move_tissue_mm(self, offset_mm: float) -> None:
        self.moves_mm.append(float(offset_mm))
        self._shift(offset_mm)

    def put_tissue_at(self, offset_mm: float) -> None:
        """The tissue at ``offset_mm`` from its nominal place (absolute)."""
        self._shift(offset_mm - self.tissue_offset_mm)


class Driver:
    """Forwards every member to the bench's driver (subclasses break one thing)."""

    def __init__(self, inner) -> None:
        self.inner = inner

    def __getattr__(self, name):
        return getattr(self.inner, name)

    angles_rad = property(lambda self: self.inner.angles_rad)
    command_rad = property(lambda self: self.inner.command_rad)


class IgnoringDriver(Driver):
    """A driver whose output is not connected: it accepts commands, nothing moves."""

    def command_angles(self, angles_rad):
        return self.inner.status()


class DeadAxisDriver(Driver):
    """The given axis (0 tip, 1 tilt) is not wired: it stays where it is."""

    def __init__(self, inner, axis: int) -> None:
        super().__init__(inner)
        self.axis = axis

    def command_angles(self, angles_rad):
        q = np.array(angles_rad, float)
        q[self.axis] = self.inner.angles_rad[self.axis]
        return self.inner.command_angles(q)


class GuardedLaser:
    """Treatment laser that fails the test if anyone switches it on."""

    def __init__(self) -> None:
        self.on_requests = 0
        self._on = False

    def set_emission(self, on: bool) -> None:
        if on:
            self.on_requests += 1
            raise AssertionError("the treatment laser was switched on")

    @property
    def emitting(self) -> bool:
        return self._on

    def advance(self, dt_s: float) -> None:
        pass

    def close(self) -> None:
        pass


class SimClock:
    """``clock``/``sleep`` on simulated time: ``bench.advance`` moves time, ``sleep`` does
    nothing."""

    def __init__(self, bench: SimulatedBench) -> None:
        self.bench = bench

    def clock(self) -> float:
        return self.bench.time_s

    def sleep(self, dt_s: float) -> None:
        pass
