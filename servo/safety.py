"""Treatment-laser interlock and fault latching (laser safety on the servo side).

Servoing uses the low-power *aiming* beam. The *treatment* laser goes through three states
(IEC 60825-1 / IEC 60601-2-22 vocabulary):

``standby``  -> ``ready`` (explicit :meth:`LaserInterlock.arm`) -> ``emitting``

It emits only while every condition of :class:`FireConditions` holds: armed, operator
presence (a heartbeat with ``fire=True`` less than ``heartbeat_timeout_s`` old), the spot
tracked in every camera of the mode, the tracking error under ``fire_tolerance_px``, the
spot and its target outside every no-fire zone, and no latched fault. When a condition
lapses it falls back to ``ready``; ``heartbeat_timeout_s`` without any heartbeat, or any
fault, drops it to ``standby``, and only a new :meth:`arm` (after :meth:`reset` when a
fault latched) brings it back.

The servo loop (:class:`servo.loop.ServoLoop`) evaluates the conditions every period and
drives the laser output through :class:`TreatmentLaser`; the web page only asks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Literal

from .devices import TreatmentLaser

__all__ = [
    "FAULT_CODES",
    "Fault",
    "FireConditions",
    "LaserInterlock",
    "LaserState",
    "SafetyConfig",
    "SafetyError",
    "TreatmentLaser",
]

LaserState = Literal["standby", "ready", "emitting"]
FaultCode = Literal["spot_lost", "loop_overrun", "stale_frame", "mirror_limit", "non_finite",
                    "internal_error", "stop"]
FAULT_CODES: tuple[str, ...] = ("spot_lost", "loop_overrun", "stale_frame", "mirror_limit",
                                "non_finite", "internal_error", "stop")


class SafetyError(Exception):
    """A request the interlock refuses (arming with a fault latched, a target while the stop
    is latched, ...); the message says why."""


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the interlock and of fault detection.

    Parameters
    ----------
    heartbeat_timeout_s : operator presence expires this long after the last heartbeat
        (the page sends one every 100 ms).
    fire_tolerance_px : the tracking error (distance to the target, or to the path for a
        path) must be under this in every camera for the laser to emit.
    lost_frames : consecutive frames without the spot (in any camera of the mode) that make
        a ``spot_lost`` fault; one missing frame only holds the mirror.
    stale_frame_s : a camera frame older than this is a ``stale_frame`` fault.
    overrun_s : a loop step that starts late or computes for longer than this (in total) is a
        ``loop_overrun`` fault while the laser is armed (in standby the step only holds the
        mirror). ``None``: no real-time deadline (offline simulation, where wall time means
        nothing); the console sets it.
    """

    heartbeat_timeout_s: float = 0.3
    fire_tolerance_px: float = 2.0
    lost_frames: int = 2
    stale_frame_s: float = 0.05
    overrun_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("heartbeat_timeout_s", "fire_tolerance_px", "stale_frame_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        if not (isinstance(self.lost_frames, int) and self.lost_frames >= 1):
            raise ValueError(f"lost_frames must be an integer >= 1, got {self.lost_frames!r}")
        if self.overrun_s is not None and not (math.isfinite(self.overrun_s)
                                               and self.overrun_s > 0):
            raise ValueError(f"overrun_s must be positive and finite or None, got "
                             f"{self.overrun_s!r}")


@dataclass(frozen=True)
class Fault:
    """A latched fault: its code (one of :data:`FAULT_CODES`), what happened, when (loop
    time, s)."""

    code: str
    message: str
    t_s: float

    def to_json(self) -> dict:
        return {"code": self.code, "message": self.message, "t": self.t_s}


@dataclass(frozen=True)
class FireConditions:
    """The conditions for emission, evaluated by the loop each period."""

    armed: bool = False
    presence: bool = False
    tracked: bool = False
    on_target: bool = False
    outside_zones: bool = False
    no_fault: bool = False
    calibrated: bool = False  # the calibration's runtime health (servo.calhealth) is ok
    # One more period here keeps every tissue cell under the fluence limit (servo.dose);
    # true when no limit is set.
    under_fluence_limit: bool = False
    # What the goal and the zones are anchored to is tracked on the tissue
    # (servo.tissue_tracking); true when nothing is anchored (tissue tracking off).
    anchored: bool = False

    @property
    def all_hold(self) -> bool:
        return all(getattr(self, f.name) for f in fields(self))

    def unmet(self) -> list[str]:
        return [f.name for f in fields(self) if not getattr(self, f.name)]

    def to_json(self) -> dict:
        return {f.name: bool(getattr(self, f.name)) for f in fields(self)}


@dataclass
class LaserInterlock:
    """The treatment laser's state machine and the latch of faults and stops.

    All times are the loop's clock (s). The interlock never switches the laser on by
    itself: :meth:`update` is called by the loop once per period with the conditions, and
    it sets the output on the :class:`TreatmentLaser` in the same call.
    """

    config: SafetyConfig = field(default_factory=SafetyConfig)
    laser: TreatmentLaser | None = None
    state: LaserState = "standby"
    faults: list[Fault] = field(default_factory=list)
    conditions: FireConditions = field(default_factory=FireConditions)
    _heartbeat_s: float | None = None
    _fire: bool = False

    def __post_init__(self) -> None:
        self._output(False)

    # -- requests -------------------------------------------------------------------------
    def arm(self, now_s: float) -> LaserState:
        """STANDBY -> READY. Refused while a fault or stop is latched. Arming counts as a
        heartbeat without fire: presence must then be kept up by heartbeats."""
        if self.faults:
            raise SafetyError("cannot arm: " + self.describe_faults() + "; reset first")
        if self.state == "standby":
            self.state = "ready"
        self._heartbeat_s, self._fire = now_s, False
        return self.state

    def disarm(self) -> LaserState:
        """Back to STANDBY (always allowed)."""
        self._to_standby()
        return self.state

    def heartbeat(self, now_s: float, fire: bool) -> None:
        """Operator presence; ``fire`` is the hold-to-fire button."""
        if not isinstance(fire, bool):
            raise ValueError(f"fire must be a bool, got {fire!r}")
        self._heartbeat_s, self._fire = now_s, fire

    def release_presence(self) -> None:
        """The operator's client is gone: presence ends now, not at the timeout."""
        self._heartbeat_s, self._fire = None, False

    def trip(self, code: str, message: str, now_s: float) -> Fault:
        """Latch a fault: STANDBY at once. The same code latches once (first cause kept)."""
        if code not in FAULT_CODES:
            raise ValueError(f"unknown fault code {code!r}; one of {FAULT_CODES}")
        self._to_standby()
        for f in self.faults:
            if f.code == code:
                return f
        fault = Fault(code, message, now_s)
        self.faults.append(fault)
        return fault

    def reset(self) -> list[Fault]:
        """Clear the latched faults and stop (the caller checks that their causes are
        gone). The laser stays in STANDBY: re-arming is a separate, explicit action."""
        cleared, self.faults = self.faults, []
        return cleared

    # -- evaluation -----------------------------------------------------------------------
    def presence(self, now_s: float) -> bool:
        """A heartbeat came less than ``heartbeat_timeout_s`` ago."""
        return (self._heartbeat_s is not None
                and now_s - self._heartbeat_s <= self.config.heartbeat_timeout_s)

    def fire_held(self, now_s: float) -> bool:
        return self._fire and self.presence(now_s)

    def update(self, now_s: float, conditions: FireConditions) -> LaserState:
        """One period: drop to STANDBY when presence has lapsed (or a fault is latched),
        EMITTING when every condition holds, READY otherwise. Sets the laser output."""
        self.conditions = conditions
        if self.faults or (self.state != "standby" and not self.presence(now_s)):
            self._to_standby()
        elif self.state != "standby":
            self.state = "emitting" if conditions.all_hold else "ready"
        self._output(self.state == "emitting")
        return self.state

    def describe_faults(self) -> str:
        return "faults latched: " + ", ".join(f"{f.code} ({f.message})" for f in self.faults)

    def _to_standby(self) -> None:
        self.state = "standby"
        self._fire = False
        self._output(False)

    def _output(self, on: bool) -> None:
        if self.laser is not None:
            self.laser.set_emission(on)
