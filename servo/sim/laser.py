"""The simulated treatment laser: a gate that records what the interlock did with it."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SimulatedTreatmentLaser"]


@dataclass
class SimulatedTreatmentLaser:
    """Records the gate: whether it emits, how many times it was switched, time emitted (s,
    bench time). A :class:`servo.devices.TreatmentLaser`."""

    _on: bool = False
    switches: int = 0
    emitted_s: float = 0.0
    closed: bool = False

    def set_emission(self, on: bool) -> None:
        on = bool(on) and not self.closed
        if on != self._on:
            self.switches += 1
        self._on = on

    @property
    def emitting(self) -> bool:
        return self._on

    def advance(self, dt_s: float) -> None:
        if self._on:
            self.emitted_s += dt_s

    def close(self) -> None:
        self.set_emission(False)
        self.closed = True
