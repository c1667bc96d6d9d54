"""The servo loop: sense -> detect -> control -> actuate at a fixed period (paper Fig. 5).

One :meth:`ServoLoop.step` is one loop period: grab a frame per camera, detect the spot,
check for faults, compute the beam angular velocity with the chosen law, turn it into mirror
axis rates and command the driver, gate the treatment laser, then let the period elapse.
Each step returns a :class:`Telemetry` record.

Safety (:mod:`servo.safety`) is enforced here, not by any user interface:

- spot missing in a camera of the mode for one frame: the mirror is *held*, never moved
  blindly; for ``lost_frames`` (2) frames: ``spot_lost`` fault;
- a fault (spot lost, stale camera frame, loop overrun while armed, mirror at its limit, a
  non-finite value, an internal error) or a stop: in the same step, the treatment laser goes
  to STANDBY, servoing stops, the goals are dropped and the mirror is held; it stays latched
  until :meth:`ServoLoop.reset`, and the laser needs a new :meth:`ServoLoop.arm`;
- a loop overrun with the laser already in STANDBY: that step holds the mirror (event
  ``"overrun"``), and servoing goes on;
- operator presence (heartbeats) lapsing: laser STANDBY; motion commanded while the laser
  was armed (READY/EMITTING), or still running with the laser armed, stops with it; a goal
  set in STANDBY (aiming beam only, nothing can emit) is still reached;
- the laser emits only while every :class:`servo.safety.FireConditions` holds.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from .calhealth import CalibrationHealth
from .calibration import Calibration
from .control import (
    AdaptiveMonoGeodesicLaw,
    MonoGeodesicLaw,
    MonoLinearLaw,
    StereoEpipolarLaw,
    StereoLinearLaw,
)
from .detect import Spot, SpotDetector, exposure_advice
from .devices import Bench, Frame, GroundTruth
from .dose import DoseTracker
from .geometry import pixels2bearings
from .goals import (
    Goal,
    LeadGoal,
    PathGoal,
    PointGoal,
    desired_velocity,
    goal_pixels,
    tracking_error_px,
    unwrap_goal,
)
from .mirror import TipTiltGeometry
from .safety import FireConditions, LaserInterlock, LaserState, SafetyConfig, SafetyError
from .tissue_tracking import Anchor, AnchoredGoal, AnchorError, TissueTracker
from .zones import NoFireZone, ZoneSet, check_polygon

__all__ = ["Bench", "LoopConfig", "ServoLoop", "ServoState", "Telemetry"]

Mode = Literal["mono", "stereo"]
LawName = Literal["geodesic", "linear"]
ServoState = Literal["idle", "servoing", "converged", "spot_lost", "fault", "stopped"]
MODE_CAMERAS: dict[str, tuple[str, ...]] = {"mono": ("left",), "stereo": ("left", "right")}


# The calibration check counts spot pairs only while the mirror turns slower than this: at
# 0.02 rad/s (about 44 px/s in the image) a camera 10 ms late sees the spot 0.4 px away.
HEALTH_STILL_RAD_S = 0.02

# The dose map's anchor on moving tissue takes the texture within this of the spot where the
# laser was armed (about 4.5 mm at 20 px/mm): a treatment area, not only the first spot.
DOSE_ANCHOR_RADIUS_PX = 90.0


def _anchor_of(goal) -> Anchor | None:
    """The anchor of a goal anchored to the tissue (itself, or inside a LeadGoal)."""
    anchored = unwrap_goal(goal)[1]
    return None if anchored is None else anchored.anchor


def _finite(*values) -> bool:
    return all(np.all(np.isfinite(np.asarray(v, float))) for v in values if v is not None)


@dataclass(frozen=True)
class LoopConfig:
    """Loop settings. ``tolerance_px``: a goal is reached when every camera's error stays
    under it for ``settle_iterations`` consecutive periods. ``mono_jacobian``: the mono
    geodesic law's image model, ``"adaptive"`` (:class:`AdaptiveMonoGeodesicLaw`, straight
    image paths despite the camera-pivot parallax) or ``"rotation"`` (the paper's
    :class:`MonoGeodesicLaw`). ``learn_background``: the spot detectors learn the tissue
    under the spot from the frames in which it was elsewhere (:mod:`servo.spot_background`),
    so texture under a moving spot does not bias it; not with tissue ``tracking`` (moving
    tissue is not where it was learned)."""

    mode: Mode = "stereo"
    law: LawName = "geodesic"
    gain: float = 10.0
    tolerance_px: float = 0.2
    settle_iterations: int = 10
    period_s: float = 0.002
    mono_jacobian: Literal["adaptive", "rotation"] = "adaptive"
    learn_background: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.learn_background, bool):
            raise ValueError(f"learn_background must be a bool, got {self.learn_background!r}")
        if self.mono_jacobian not in ("adaptive", "rotation"):
            raise ValueError(f"mono_jacobian must be 'adaptive' or 'rotation', got "
                             f"{self.mono_jacobian!r}")
        if self.mode not in MODE_CAMERAS:
            raise ValueError(f"mode must be 'mono' or 'stereo', got {self.mode!r}")
        if self.law not in ("geodesic", "linear"):
            raise ValueError(f"law must be 'geodesic' or 'linear', got {self.law!r}")
        for name in ("gain", "tolerance_px", "period_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        if not (isinstance(self.settle_iterations, int) and self.settle_iterations >= 1):
            raise ValueError("settle_iterations must be an integer >= 1")

    @property
    def cameras(self) -> tuple[str, ...]:
        return MODE_CAMERAS[self.mode]


@dataclass(frozen=True)
class Telemetry:
    """One loop iteration. Pixels are (u, v); angles in rad; omega in rad/s (mirror frame)."""

    t_s: float
    iteration: int
    state: ServoState
    mode: Mode
    spots: dict[str, tuple[float, float] | None]
    targets: dict[str, tuple[float, float] | None]
    errors_px: dict[str, tuple[float, float] | None]
    error_px: float | None
    omega_rad_s: tuple[float, float, float]
    mirror_rad: tuple[float, float]
    command_rad: tuple[float, float]
    output_v: tuple[float, float]
    detect_s: float
    control_s: float
    event: str | None = None
    laser: str = "standby"  # treatment laser: "standby" | "ready" | "emitting"
    faults: tuple[str, ...] = ()  # latched fault codes (see servo.safety)
    clock_s: float = 0.0  # the loop clock (heartbeats, faults) at this step

    def to_json(self) -> dict:
        return {
            "t": self.t_s, "iteration": self.iteration, "servo": self.state,
            "mode": self.mode,
            "spots": {c: None if p is None else {"u": p[0], "v": p[1]}
                      for c, p in self.spots.items()},
            "targets": {c: None if p is None else {"u": p[0], "v": p[1]}
                        for c, p in self.targets.items()},
            "errors": {c: None if e is None else {"x": e[0], "y": e[1]}
                       for c, e in self.errors_px.items()},
            "error_px": self.error_px, "omega": list(self.omega_rad_s),
            "mirror_rad": list(self.mirror_rad), "command_rad": list(self.command_rad),
            "volts": list(self.output_v), "event": self.event,
            "laser": self.laser, "faults": list(self.faults), "clock": self.clock_s,
            "detect_s": self.detect_s, "control_s": self.control_s,
        }


@dataclass
class _Counters:
    iteration: int = 0
    under_tol: int = 0
    events: deque = field(default_factory=lambda: deque(maxlen=64))


class ServoLoop:
    """Mono or stereo laser servoing on a bench.

    Parameters
    ----------
    bench : the bench (:class:`servo.devices.Bench`: cameras, mirror driver, treatment
        laser).
    kinematics : the tip/tilt mirror model mapping beam angular velocity to axis rates;
        default the bench's own (``bench.kinematics``).
    calibration : weak calibration (F per camera); required for stereo. The mono law uses its
        ``c_R_m`` estimate when given, identity otherwise.
    config : :class:`LoopConfig`.
    detect : ``f(camera, image) -> Spot | None``; default one :class:`SpotDetector` per camera.
        Simulated benches without images (geometry-only) are read through their ground
        truth (:class:`servo.devices.GroundTruth`) instead.
    safety : thresholds of the laser interlock and of fault detection.
    clock : ``() -> s``, the time base of heartbeats and faults: the loop's own simulated
        time by default; the real-time console passes ``time.monotonic``.
    health : runtime check of the calibration (:class:`servo.calhealth.CalibrationHealth`),
        fed with every new frame's spot pair while the mirror is not rate-limited; while it
        reports a drift the laser cannot be armed and does not emit. ``None``: not checked.
    dose : the fluence on the tissue (:class:`servo.dose.DoseTracker`), fed every period with
        the spot's tissue position; with a fluence limit the laser does not emit where one
        more period would pass it. ``None``: not counted.
    tracking : tissue tracking (:class:`servo.tissue_tracking.TissueTracker`) of the mode's
        cameras: every new goal and zone is anchored to the tissue where it was drawn and
        moves with it (the tissue's image velocity fed forward to the law); the laser does
        not emit while an anchor is lost (fire condition ``anchored``). ``None``: goals and
        zones stay on their pixels (still tissue, the paper's setting).
    """

    def __init__(
        self,
        bench: Bench,
        kinematics: TipTiltGeometry | None = None,
        *,
        calibration: Calibration | None = None,
        config: LoopConfig | None = None,
        detect: Callable[[str, np.ndarray], Spot | None] | None = None,
        safety: SafetyConfig | None = None,
        clock: Callable[[], float] | None = None,
        health: CalibrationHealth | None = None,
        dose: DoseTracker | None = None,
        tracking: TissueTracker | None = None,
    ) -> None:
        self.bench = bench
        self.tracking = tracking
        # The frame the dose map could not be fixed to the tissue on (too little texture):
        # tried again on the next one.
        self._dose_anchor_failed_s: float | None = None
        self._zone_anchors: dict[int, tuple[Anchor, np.ndarray]] = {}
        self.anchor_problem: str | None = None  # why an anchor in use is lost (None: all ok)
        self.cameras = bench.cameras
        self.kinematics = kinematics if kinematics is not None else bench.kinematics
        self._truth = bench if isinstance(bench, GroundTruth) else None
        self.calibration = calibration
        self.health = health
        self.dose = dose
        self._gated_emitting = False  # what the last step's gate left the laser doing
        self._last_status = bench.driver.status()
        self._health_q: np.ndarray | None = None  # mirror angles at the previous step
        self.config = config or LoopConfig()
        self.camera_names = list(bench.cameras.camera_names)
        # The learned tissue assumes it stays put in the image: not with tissue tracking.
        learn = self.config.learn_background and tracking is None
        self._detectors = {c: SpotDetector(learn_background=learn) for c in self.camera_names}
        self._detect = detect or (lambda c, img: self._detectors[c].detect(img))
        self._K = {c: np.asarray(bench.cameras.intrinsics(c), float) for c in self.camera_names}
        self._Kinv = {c: np.linalg.inv(K) for c, K in self._K.items()}
        self._goals: deque[Goal] = deque()
        self._goal: Goal | None = None
        self._goal_t0 = 0.0
        self._last_desired: dict[str, np.ndarray] | None = None
        self.enabled = False
        self.state: ServoState = "idle"
        self.t_s = 0.0
        self._n = _Counters()
        self.last_frames: dict[str, np.ndarray] = {}  # images of the last grab
        self.last_grab: dict[str, Frame] = {}
        self._detections: dict[str, tuple] = {}  # camera -> (frame, detector, spot): see _sense
        self._new_frame = True  # the last grab brought a new exposure
        self.last_spots: dict[str, Spot | None] = {}
        self._law = self._make_law(self.config)
        self.safety = safety or SafetyConfig()
        self.clock: Callable[[], float] = clock or (lambda: self.t_s)
        self.interlock = LaserInterlock(self.safety, bench.treatment)
        self.zones = ZoneSet()
        self._lost_n = 0
        self._presence = False
        # A goal was set (or queued) while the treatment laser was armed: presence loss
        # stops that motion. Goals set in STANDBY only move the aiming beam and go on.
        self._armed_motion = False
        self._frame_ages: dict[str, float] = {}
        self.last_tracked_rad: np.ndarray | None = None  # mirror angles, spot seen everywhere
        self.overruns = 0  # late steps in standby (held, not latched)
        self.last_overrun: str | None = None

    @property
    def frame_ages_s(self) -> dict[str, float]:
        """Age (s) of each camera's last frame, as checked in the last step."""
        return dict(self._frame_ages)

    # -- configuration ----------------------------------------------------------------------
    def _make_law(self, cfg: LoopConfig):
        if cfg.mode == "stereo":
            if self.calibration is None or not {"left", "right"} <= set(
                    self.calibration.cameras):
                raise ValueError("stereo mode needs a weak calibration of both cameras")
            cls = StereoEpipolarLaw if cfg.law == "geodesic" else StereoLinearLaw
            return cls(self.calibration.F("left"), self.calibration.F("right"), cfg.gain)
        c_R_m = None
        if self.calibration is not None and "left" in self.calibration.cameras:
            c_R_m = self.calibration.cameras["left"].c_R_m
        if cfg.law == "linear":
            return MonoLinearLaw(cfg.gain, c_R_m)
        if cfg.mono_jacobian == "adaptive":
            return AdaptiveMonoGeodesicLaw(cfg.gain, c_R_m)
        return MonoGeodesicLaw(cfg.gain, c_R_m)

    def configure(self, **changes) -> LoopConfig:
        """Change mode / law / gain / tolerance_px / settle_iterations (validated; nothing
        changes when a value is bad). Changing the mode clears the goals (their pixels are per
        camera) and holds the mirror."""
        unknown = set(changes) - {"mode", "law", "gain", "tolerance_px", "settle_iterations",
                                  "mono_jacobian"}
        if unknown:
            raise ValueError(f"unknown setting(s): {sorted(unknown)}")
        new = replace(self.config, **changes)
        law = self._make_law(new)
        orphans = self.zones.cameras() - set(new.cameras)
        if orphans:
            raise ValueError(f"no-fire zones are drawn on the {sorted(orphans)} image(s), "
                             f"which {new.mode} mode does not use: delete them first")
        mode_changed = new.mode != self.config.mode
        self.config, self._law = new, law
        if mode_changed:
            self.clear_goals()
        return new

    # -- goals ------------------------------------------------------------------------------
    def _check_pixels(self, pixels: Mapping[str, Iterable[float]]) -> dict[str, np.ndarray]:
        out = {}
        for cam in self.config.cameras:
            if cam not in pixels or pixels[cam] is None:
                raise ValueError(f"target needs a pixel for camera {cam!r} in {self.config.mode}"
                                 " mode")
            p = np.asarray(pixels[cam], float)
            if p.shape != (2,) or not np.all(np.isfinite(p)):
                raise ValueError(f"target pixel for {cam!r} must be two finite numbers")
            out[cam] = p
        return out

    def set_target(self, pixels: Mapping[str, Iterable[float]]) -> None:
        """Replace all goals by one desired spot (pixels per camera of the mode)."""
        goal = PointGoal(self._check_pixels(pixels))
        self.check_goal(goal)
        goal = self.anchored(goal)
        self._goals.clear()
        self._armed_motion = False
        self._note_armed_motion()
        self._start_goal(goal)

    def _note_armed_motion(self) -> None:
        if self.laser != "standby":
            self._armed_motion = True

    def check_goal(self, goal: Goal) -> None:
        """Raises SafetyError while a fault or stop is latched, or when the goal enters a
        no-fire zone (a point inside, a path crossing one); ValueError when it lacks a
        camera of the mode."""
        missing = set(self.config.cameras) - set(goal.cameras)
        if missing:
            raise ValueError(f"goal lacks camera(s) {sorted(missing)} for {self.config.mode}")
        if not all(_finite(p) for p in goal_pixels(goal).values()):
            raise ValueError("goal pixels must be finite numbers")
        if self.interlock.faults:
            raise SafetyError(f"no new goal: {self.interlock.describe_faults()}; reset first")
        hit = self.zone_violation(goal_pixels(goal))
        if hit is not None:
            zone, i, what = hit
            raise SafetyError(f"{what} {i} lies in no-fire zone {zone.id} "
                              f"({zone.camera} image)" if what == "path point" else
                              f"target lies in no-fire zone {zone.id} ({zone.camera} image)")

    def zone_violation(self, pixels: Mapping[str, np.ndarray]
                       ) -> tuple[NoFireZone, int, str] | None:
        """The first no-fire zone entered by points (N = 1) or paths (N > 1) given per camera
        (N, 2): (zone, index, "target" | "path point"), or None."""
        pts = {c: np.asarray(p, float).reshape(-1, 2) for c, p in pixels.items()}
        crossing = self.zones.crossing(pts)
        if crossing is None:
            return None
        zone, i = crossing
        return zone, i, "path point" if len(pts[zone.camera]) > 1 else "target"

    def anchored(self, goal: Goal, *, label: str = "target", drawn_s: float | None = None
                 ) -> Goal:
        """``goal`` anchored to the tissue where it was drawn (with tissue tracking; as it
        is without): on the frames exposed at ``drawn_s`` (the ones a page showed; default
        the last). SafetyError when too little texture is tracked around it."""
        if self.tracking is None or _anchor_of(goal) is not None:
            return goal
        inner = goal.inner if isinstance(goal, LeadGoal) else goal
        try:
            anchor = self.tracking.anchor(goal_pixels(inner), label=label, at_s=drawn_s)
        except AnchorError as exc:
            raise SafetyError(f"cannot anchor the {exc}") from None
        wrapped = AnchoredGoal(inner, anchor)
        return replace(goal, inner=wrapped) if isinstance(goal, LeadGoal) else wrapped

    def add_goal(self, goal: Goal) -> None:
        """Queue a goal; it starts when the ones before it are reached."""
        self.check_goal(goal)
        goal = self.anchored(goal, label="path" if isinstance(
            getattr(goal, "inner", goal), PathGoal) else "target")
        self._note_armed_motion()
        if self._goal is None:
            self._start_goal(goal)
        else:
            self._goals.append(goal)

    def queue_targets(self, targets: Iterable[Mapping[str, Iterable[float]]]) -> None:
        goals = [PointGoal(self._check_pixels(t)) for t in targets]  # validate all first
        for g in goals:
            self.check_goal(g)
        goals = [self.anchored(g) for g in goals]
        for g in goals:
            self.add_goal(g)

    def clear_goals(self) -> None:
        self._goals.clear()
        self._goal = None
        self._armed_motion = False
        self._last_desired = None
        self.bench.driver.hold()
        if self.state not in ("spot_lost", "fault", "stopped"):
            self.state = "idle"

    def drop_last_goal(self) -> bool:
        """Undo: drop the last queued goal, or the current one when none is queued (then
        hold the mirror). False when there was nothing to drop."""
        if self._goals:
            self._goals.pop()
            return True
        if self._goal is not None:
            self.clear_goals()
            return True
        return False

    @property
    def pending_goals(self) -> int:
        return len(self._goals) + (self._goal is not None)

    @property
    def goal(self) -> Goal | None:
        return self._goal

    def goals(self) -> list[Goal]:
        """The current goal, then the queued ones (a copy)."""
        return ([self._goal] if self._goal is not None else []) + list(self._goals)

    def _start_goal(self, goal: Goal) -> None:
        self._goal = goal
        self._goal_t0 = self.t_s
        self._n.under_tol = 0
        if self.enabled:
            self.state = "servoing"

    def start(self) -> None:
        """Start servoing (SafetyError while a fault or stop is latched)."""
        if self.interlock.faults:
            raise SafetyError(f"cannot start: {self.interlock.describe_faults()}; reset first")
        self.enabled = True
        self.state = "servoing" if self._goal is not None else "idle"

    def stop(self) -> None:
        """Stop servoing and hold the mirror where it is (goals are kept)."""
        self.enabled = False
        self.bench.driver.hold()
        if self.state not in ("fault", "stopped"):
            self.state = "idle"

    # -- safety -----------------------------------------------------------------------------
    @property
    def laser(self) -> LaserState:
        return self.interlock.state

    @property
    def faults(self) -> list:
        return list(self.interlock.faults)

    def arm(self) -> LaserState:
        """Treatment laser STANDBY -> READY (SafetyError with a fault or stop latched, or
        with the calibration reported drifted)."""
        if self.health is not None and not self.health.ok:
            raise SafetyError(f"cannot arm: {self.health.message}")
        return self.interlock.arm(self.clock())

    def disarm(self) -> LaserState:
        state = self.interlock.disarm()
        self.interlock.update(self.clock(), self.interlock.conditions)
        return state

    @property
    def learns_background(self) -> bool:
        """Whether the spot detectors learn the tissue under the spot
        (``LoopConfig.learn_background``; never with tissue tracking)."""
        return any(d.background is not None for d in self._detectors.values())

    def spot_exposure(self) -> dict[str, dict | None]:
        """Per camera, the exposure of the last spot seen: ``{"saturation", "contrast",
        "advice"}`` with ``advice`` ``"saturated"``, ``"too_dim"`` or None
        (:func:`servo.detect.exposure_advice`, by that camera's detector thresholds); None
        without a spot (or a spot from a custom ``detect`` that reports no exposure).

        ``saturation`` is the fraction of the spot's pixels clipped, ``contrast`` its peak
        over the local background.  Read from any thread: each step replaces the spots.
        """
        spots = self.last_spots
        out: dict[str, dict | None] = {}
        for c in self.camera_names:
            spot = spots.get(c)
            if not isinstance(spot, Spot) or not (
                    math.isfinite(spot.saturation) and math.isfinite(spot.contrast)
                    and spot.contrast > 0.0):
                out[c] = None
                continue
            advice = exposure_advice(spot, self._detectors[c].config)
            out[c] = {"saturation": round(spot.saturation, 3),
                      "contrast": round(spot.contrast, 3),
                      "advice": None if advice is None else advice[0]}
        return out

    def heartbeat(self, fire: bool, *, received_s: float | None = None) -> None:
        """Operator presence (every 100 ms from the page); ``fire``: hold-to-fire pressed.

        ``received_s``: when the heartbeat reached the server (the loop's clock), if it waited
        in a queue before this step applied it. The presence timeout then runs from its
        arrival, not from now: never later than now, so the interlock can only get stricter
        (the operator was there when it was sent, before it arrived)."""
        now_s = self.clock()
        if received_s is None:
            at_s = now_s
        elif isinstance(received_s, bool) or not isinstance(received_s, (int, float)) \
                or not math.isfinite(received_s):
            raise ValueError(f"received_s must be a finite time (s), got {received_s!r}")
        else:
            at_s = min(float(received_s), now_s)
        self.interlock.heartbeat(at_s, fire)

    def trip(self, code: str, message: str) -> None:
        """Latch a fault now: laser STANDBY, servoing stopped, goals dropped, mirror held."""
        self.interlock.trip(code, message, self.clock())
        self._goals.clear()
        self._goal = None
        self._armed_motion = False
        self._last_desired = None
        self.enabled = False
        try:
            self.bench.driver.hold()
        except Exception as exc:  # a failing driver: the fault stands, say why it did not hold
            self.interlock.trip("internal_error", f"mirror driver failed to hold: {exc}",
                                self.clock())
        self.state = "stopped" if all(f.code == "stop" for f in self.interlock.faults) \
            else "fault"

    def emergency_stop(self) -> None:
        """The laser stop: latches (as the ``stop`` fault) until :meth:`reset`."""
        self.trip("stop", "stop requested")

    def reset(self) -> list:
        """Clear latched faults and the stop, once their causes are gone (SafetyError names
        the one that is still there). The laser stays in STANDBY until armed again."""
        stale = {c: a for c, a in self._frame_ages.items()
                 if c in self.config.cameras and a > self.safety.stale_frame_s}
        if stale:
            c, a = next(iter(stale.items()))
            raise SafetyError(f"cannot reset: the {c} camera frame is still stale "
                              f"({a * 1e3:.0f} ms old)")
        st = self.bench.driver.status()
        if not _finite(st.angles_rad, st.command_rad, st.output_v, self.bench.m_z()):
            raise SafetyError("cannot reset: the mirror reports non-finite values")
        cleared = self.interlock.reset()
        self._lost_n = 0
        if self.state in ("fault", "stopped"):
            self.state = "idle"
        return cleared

    def recover(self) -> np.ndarray:
        """Move the mirror (rate-limited, open loop, laser in STANDBY) back to where the spot
        was last seen in every camera, e.g. after a spot_lost fault. Not while servoing."""
        if self.enabled:
            raise SafetyError("stop servoing before moving the mirror back")
        if self.last_tracked_rad is None:
            raise SafetyError("the spot has not been seen in every camera yet")
        self.interlock.disarm()
        self.bench.driver.command_angles(self.last_tracked_rad)
        return self.last_tracked_rad.copy()

    def add_zone(self, camera: str, points_px: Iterable[Iterable[float]], *,
                 drawn_s: float | None = None) -> NoFireZone:
        """A no-fire zone drawn on ``camera``'s image (a camera of the mode); with tissue
        tracking, anchored on the frame exposed at ``drawn_s`` (default the last)."""
        if camera not in self.config.cameras:
            raise ValueError(f"camera {camera!r} is not used in {self.config.mode} mode: a "
                             "zone drawn there could not be enforced")
        if self.tracking is None:
            return self.zones.add(camera, points_px)
        polygon = check_polygon(points_px)
        closed = np.vstack([polygon, polygon[:1]])
        try:
            anchor = self.tracking.anchor({camera: closed}, label="no-fire zone", at_s=drawn_s)
        except AnchorError as exc:
            raise SafetyError(f"cannot anchor the {exc}") from None
        zone = self.zones.add(camera, polygon)
        self._zone_anchors[zone.id] = (anchor, polygon)
        return zone

    def _move_zones(self) -> None:
        """Zones anchored to the tissue: their polygons where the tissue is now."""
        live = {z.id for z in self.zones}
        for zid in list(self._zone_anchors):
            if zid not in live:
                del self._zone_anchors[zid]  # deleted: its anchor goes with it
                continue
            anchor, drawn = self._zone_anchors[zid]
            camera = next(iter(anchor.cameras))
            self.zones.move(zid, anchor.map(camera, drawn))

    def anchors(self) -> list[Anchor]:
        """The anchors in use, followed in every frame: the current goal's, the next one's,
        the zones'. Goals further down the queue are searched for again when their turn
        comes (until then they are not followed, and do not count as lost)."""
        near = [a for g in self.goals()[:2] if (a := _anchor_of(g)) is not None]
        return near + [a for a, _ in self._zone_anchors.values()]

    # -- the loop ---------------------------------------------------------------------------
    def _sense(self) -> dict[str, Spot | None | np.ndarray]:
        frames = self.cameras.grab()
        self._new_frame = not frames or any(
            self._detections.get(c, (None, None))[0] is not f for c, f in frames.items())
        self.last_grab = frames
        self.last_frames = {c: f.image for c, f in frames.items()}
        if frames:
            return {c: self._detect_frame(c, frames[c]) for c in self.camera_names}
        if self._truth is None:
            raise RuntimeError("the cameras returned no frames")
        return self._truth.ideal_spots()

    def _detect_frame(self, camera: str, frame: Frame) -> Spot | None:
        """The spot in ``frame``; a camera slower than the loop delivers the same frame
        (the same object) again until its next exposure: its detection is reused."""
        cached = self._detections.get(camera)
        if cached is not None and cached[0] is frame and cached[1] is self._detect:
            return cached[2]
        spot = self._detect(camera, frame.image)
        self._detections[camera] = (frame, self._detect, spot)
        return spot

    @staticmethod
    def _uv(s) -> np.ndarray | None:
        if s is None:
            return None
        if isinstance(s, Spot):
            return np.array([s.u, s.v])
        return np.asarray(s, float)

    def step(self, *, late_s: float = 0.0) -> Telemetry:
        """One period. ``late_s``: how late the real-time caller started this step (checked
        with the compute time against ``SafetyConfig.overrun_s``)."""
        cfg = self.config
        now = self.clock()
        t0 = time.perf_counter()
        found: list[tuple[str, str]] = []  # faults seen in this step: (code, message)
        try:
            sensed = self._sense()
        except Exception as exc:  # a camera that fails is a fault, not a crash
            found.append(("internal_error", f"camera read failed: {exc}"))
            sensed = {c: None for c in self.camera_names}
        t1 = time.perf_counter()
        self.last_spots = {c: s for c, s in sensed.items() if isinstance(s, Spot) or s is None}
        uv = {c: self._uv(sensed.get(c)) for c in self.camera_names}
        for c in cfg.cameras:
            if uv[c] is not None and not _finite(uv[c]):
                found.append(("non_finite", f"spot position in the {c} image is {uv[c]}"))
                uv[c] = None
        self._frame_ages = self.cameras.frame_ages_s()
        for c in cfg.cameras:
            age = self._frame_ages.get(c, 0.0)
            if age > self.safety.stale_frame_s:
                found.append(("stale_frame", f"the {c} camera frame is {age * 1e3:.0f} ms old"))
        try:
            m_z = self.bench.m_z()
        except Exception as exc:  # a driver whose read-back fails is a fault, not a crash
            found.append(("internal_error", f"mirror read-back failed: {exc}"))
            m_z = np.full(3, np.nan)
        else:
            if not _finite(m_z):
                found.append(("non_finite", "beam direction from the mirror is not finite"))
        lost = any(uv[c] is None for c in cfg.cameras)
        q_now = self.bench.driver.angles_rad if _finite(m_z) else None
        if not lost and q_now is not None:
            self.last_tracked_rad = q_now
        if (self.health is not None and self._new_frame and q_now is not None
                and self._health_q is not None
                and np.max(np.abs(q_now - self._health_q)) < HEALTH_STILL_RAD_S * cfg.period_s):
            # A new exposure with the mirror (nearly) still: its spots and this m_z belong
            # together. Mid-motion, a camera's latency would inflate the residual.
            self.health.update_spots(m_z, {c: u for c, u in uv.items()
                                           if u is not None and _finite(u)})
        self._health_q = q_now
        watched = (self.enabled and self._goal is not None) or self.laser != "standby"
        # Count camera frames, not loop steps: a camera slower than the loop repeats a frame
        # (and its missing spot) until the next exposure.
        if not (lost and watched):
            self._lost_n = 0
        elif self._new_frame:
            self._lost_n += 1
        if self._lost_n >= self.safety.lost_frames:
            gone = [c for c in cfg.cameras if uv[c] is None]
            found.append(("spot_lost", f"no spot in the {', '.join(gone)} image for "
                                       f"{self._lost_n} frames"))
        if self.tracking is not None and self._new_frame:
            self._track_tissue(uv, found)
        budget = self.safety.overrun_s
        overrun = (f"step started {late_s * 1e3:.1f} ms late"
                   if budget is not None and late_s > budget else None)
        # Late while the laser is in standby: nothing could emit and the mirror stood still
        # (the driver holds only one step's request), so this step holds and servoing goes
        # on; armed, it is a fault (the interlock was not watching).
        hold_only = overrun is not None and self.laser == "standby"
        if overrun is not None and not hold_only:
            found.append(("loop_overrun", overrun))

        omega = np.zeros(3)
        event = None
        desired: dict[str, np.ndarray] | None = None
        errors: dict[str, np.ndarray | None] = {c: None for c in cfg.cameras}
        if self._goal is not None and not found:
            desired = self._goal.desired(self.t_s - self._goal_t0, {c: uv[c] for c in
                                                                    cfg.cameras})
            if not all(_finite(desired[c]) for c in cfg.cameras):
                found.append(("non_finite", "the goal gave a non-finite desired pixel"))
                desired = None
            else:
                self._last_desired = desired
                for c in cfg.cameras:
                    if uv[c] is not None:
                        errors[c] = uv[c] - desired[c]
        if not found and not hold_only and self.enabled and self._goal is not None:
            if lost:
                if self.state != "spot_lost":
                    event = "spot_lost"
                    self._hold(found)
                self.state = "spot_lost"
            else:
                if self.state == "spot_lost":
                    event = "spot_found"
                    self.state = "servoing"
                omega = self._omega(uv, desired, m_z, self._desired_rates())
                q_cmd = self.bench.driver.command_rad
                rates = self.kinematics.rates_from_omega(omega, q_cmd) if _finite(omega) \
                    else np.full(2, np.nan)
                if not _finite(rates):
                    found.append(("non_finite", f"control output is not finite "
                                                f"(omega {omega.round(6).tolist()})"))
                    omega = np.zeros(3)
                else:
                    q_new = q_cmd + rates * cfg.period_s
                    st = self.bench.driver.command_angles(q_new)
                    if st.at_limit:
                        found.append(("mirror_limit", "the command reached the mirror's "
                                      f"limit (asked {np.round(q_new, 4).tolist()} rad)"))
                    else:
                        event = self._check_reached(errors) or event
        if not any(code == "internal_error" for code, _ in found):
            try:
                st = self.bench.driver.status()
            except Exception as exc:
                found.append(("internal_error", f"mirror driver status failed: {exc}"))
            else:
                if not _finite(st.angles_rad, st.command_rad, st.output_v):
                    found.append(("non_finite", "the mirror driver reports non-finite values"))
        t2 = time.perf_counter()
        if overrun is None and budget is not None and late_s + (t2 - t0) > budget:
            overrun = f"step took {(t2 - t0) * 1e3:.1f} ms ({late_s * 1e3:.1f} ms late)"
            hold_only = self.laser == "standby" and not found
            if not hold_only:
                found.append(("loop_overrun", overrun))
        if hold_only:
            self._hold(found)  # cancel this step's command
            omega = np.zeros(3)
            event = "overrun"
            self.overruns += 1
            self.last_overrun = overrun
        if found:
            for code, message in found:
                self.trip(code, message)
            omega = np.zeros(3)
            event = "fault"
        presence = self.interlock.presence(now)
        if self._presence and not presence:
            event = event or "heartbeat_lost"
            # Motion commanded under the armed laser, or running while it is armed, stops
            # with presence; a goal set in STANDBY (aiming beam only) is still reached.
            if self.enabled and (self._armed_motion or self.laser != "standby"):
                self.stop()
                self.clear_goals()
                omega = np.zeros(3)
        self._presence = presence
        if self.dose is not None:
            # The laser kept what the previous step's gate set until now (a fault or a
            # disarm since can only have cut it short: counting the whole interval errs on
            # the safe side). The position (0.1 ms) is needed only while armed or emitting.
            placed = (self.interlock.state != "standby" or self._gated_emitting) and not lost
            self.dose.step(self._dose_position_mm(uv) if placed else None, now,
                           emitted=self._gated_emitting)
        self._gate_laser(now, uv, desired, lost)
        self._gated_emitting = self.interlock.state == "emitting"
        try:
            self.bench.advance(cfg.period_s)  # the driver's one write of this period
        except Exception as exc:  # a driver that raises: fault now, laser standby
            self.trip("internal_error", f"mirror driver failed: {exc}")
            omega = np.zeros(3)
            event = "fault"
        tel = self._telemetry(uv, desired, errors, omega, t1 - t0, t2 - t1, event, now)
        self.t_s += cfg.period_s
        self._n.iteration += 1
        return tel

    def _dose_position_mm(self, uv: dict) -> np.ndarray | None:
        """The spot's place (2,) mm in the dose map, or None. On moving tissue (tissue
        tracking on) the map is first fixed to the tissue around the spot, in the frame the
        spot was seen in by every camera of the mode (tried again on the next frame when
        there is too little texture); until then, and while that anchor is lost, the spot
        is not placed."""
        cams = self.config.cameras
        dose = self.dose
        if self.tracking is not None and dose.anchor is None:
            frame_s = self.last_grab["left"].stamp_s if "left" in self.last_grab else None
            if any(uv.get(c) is None for c in cams) or frame_s == self._dose_anchor_failed_s:
                return None
            try:
                dose.anchor = self.tracking.anchor({c: uv[c] for c in cams}, label="dose map",
                                                   radius_px=DOSE_ANCHOR_RADIUS_PX)
            except AnchorError:
                self._dose_anchor_failed_s = frame_s
                return None
        return dose.position_mm({c: uv[c] for c in cams}, stereo=self.config.mode == "stereo")

    def _track_tissue(self, uv: dict, found: list[tuple[str, str]]) -> None:
        """Follow the tissue into the new frames; move the anchored zones; note an anchor
        that is lost (the fire condition ``anchored`` reads it)."""
        grab = self.last_grab
        cams = [c for c in self.tracking.cameras if c in grab]
        if len(cams) < len(self.tracking.cameras):
            return
        try:
            dose = self.dose.anchor if self.dose is not None else None
            self.tracking.update({c: grab[c].image for c in cams},
                                 {c: grab[c].stamp_s for c in cams}, {c: uv.get(c) for c in cams},
                                 anchors=self.anchors() + ([dose] if dose is not None else []))
            self._move_zones()
        except Exception as exc:  # a tracking failure is a fault, not a crash
            found.append(("internal_error", f"tissue tracking failed: {exc}"))
            return
        lost = [a.reason for a in self.anchors() if not a.ok]
        self.anchor_problem = lost[0] if lost else None

    def _hold(self, found: list[tuple[str, str]]) -> None:
        """Hold the mirror; a driver that raises adds an ``internal_error`` to ``found``."""
        try:
            self.bench.driver.hold()
        except Exception as exc:
            found.append(("internal_error", f"mirror driver failed to hold: {exc}"))

    def _gate_laser(self, now: float, uv: dict, desired: dict | None, lost: bool) -> None:
        """Evaluate the fire conditions for this period and set the treatment laser."""
        cams = self.config.cameras
        on_target = outside = False
        if (not lost and desired is not None and self.enabled and self._goal is not None
                and self.state in ("servoing", "converged")):
            err = tracking_error_px(self._goal, self.t_s - self._goal_t0,
                                    {c: uv[c] for c in cams}, desired)
            on_target = max(err.values()) < self.safety.fire_tolerance_px
            outside = (self.zones.containing({c: uv[c] for c in cams}) is None
                       and self.zones.containing(desired) is None)
        cond = FireConditions(
            armed=self.interlock.state != "standby",
            presence=self.interlock.fire_held(now),
            tracked=not lost,
            on_target=on_target,
            outside_zones=outside,
            no_fault=not self.interlock.faults,
            calibrated=self.health is None or self.health.ok,
            # The next step may come late: the check looks 4 periods (or the last interval)
            # ahead, so the limit holds unless a step is later than that (loop_overrun
            # bounds it: SafetyConfig.overrun_s).
            under_fluence_limit=self.dose is None or self.interlock.state == "standby"
            or not self.dose.blocks(max(4 * self.config.period_s,
                                        self.dose.last_interval_s or 0.0)),
            anchored=all(a.ok for a in self.anchors()),
        )
        self.interlock.update(now, cond)

    def _desired_rates(self) -> dict[str, np.ndarray]:
        """The goal's desired pixel velocity (px/s) over the coming period (taken at its
        middle: the command of this step moves the mirror until the next one)."""
        t = self.t_s - self._goal_t0 + 0.5 * self.config.period_s
        v = desired_velocity(self._goal, t)
        return {c: np.asarray(v[c], float) for c in self.config.cameras}

    def _omega(self, uv: dict, desired: dict, m_z: np.ndarray,
               rates_px: dict | None = None) -> np.ndarray:
        """The law's beam angular velocity; ``rates_px``: desired pixel velocities fed
        forward as bearing velocities, ``d/dt (K^-1 p / |K^-1 p|) = (I - x x^T) K^-1 p_dot /
        |K^-1 p|`` (p homogeneous, p_dot with a zero third component)."""
        cams = self.config.cameras
        x = {c: pixels2bearings(self._K[c], uv[c]) for c in cams}
        xs = {c: pixels2bearings(self._K[c], desired[c]) for c in cams}
        xs_dot: dict[str, np.ndarray | None] = {c: None for c in cams}
        if rates_px is not None:
            for c in cams:
                if np.any(rates_px[c]):
                    Kinv = self._Kinv[c]
                    r = Kinv @ np.array([desired[c][0], desired[c][1], 1.0])
                    d = Kinv @ np.array([rates_px[c][0], rates_px[c][1], 0.0])
                    xc = xs[c]
                    xs_dot[c] = (d - (xc @ d) * xc) / np.linalg.norm(r)
        if self.config.mode == "mono":
            return self._law.omega(x["left"], xs["left"], m_z, xs_dot["left"])
        return self._law.omega(x["left"], x["right"], xs["left"], xs["right"], m_z,
                               xs_dot["left"], xs_dot["right"])

    def _check_reached(self, errors: dict) -> str | None:
        err = max(float(np.hypot(*e)) for e in errors.values())
        if err < self.config.tolerance_px and self._goal.finished(self.t_s - self._goal_t0):
            self._n.under_tol += 1
        else:
            self._n.under_tol = 0
            if self.state == "converged":
                self.state = "servoing"
        if self._n.under_tol >= self.config.settle_iterations and self.state == "servoing":
            if self._goals:
                self._start_goal(self._goals.popleft())
                return "goal_reached"
            self.state = "converged"
            return "converged"
        return None

    def _telemetry(self, uv, desired, errors, omega, detect_s, control_s, event,
                   clock_s) -> Telemetry:
        cams = self.config.cameras
        try:
            st = self._last_status = self.bench.driver.status()
        except Exception:  # a failing driver (a fault this step): its last known status
            st = self._last_status
        errs = [float(np.hypot(*e)) for e in errors.values() if e is not None]
        tup = lambda a: None if a is None else (float(a[0]), float(a[1]))  # noqa: E731
        return Telemetry(
            t_s=self.t_s, iteration=self._n.iteration, state=self.state, mode=self.config.mode,
            spots={c: tup(uv.get(c)) for c in cams},
            targets={c: tup(None if desired is None else desired[c]) for c in cams},
            errors_px={c: tup(errors[c]) for c in cams},
            error_px=max(errs) if errs and len(errs) == len(cams) else None,
            omega_rad_s=tuple(float(w) for w in omega),
            mirror_rad=st.angles_rad, command_rad=st.command_rad, output_v=st.output_v,
            detect_s=detect_s, control_s=control_s, event=event,
            laser=self.interlock.state,
            faults=tuple(f.code for f in self.interlock.faults), clock_s=clock_s,
        )

    def run(self, n_steps: int) -> list[Telemetry]:
        return [self.step() for _ in range(n_steps)]

    def run_until(self, done: Callable[[Telemetry], bool], *, max_s: float) -> list[Telemetry]:
        """Step until ``done(telemetry)`` or ``max_s`` of simulated time."""
        out: list[Telemetry] = []
        for _ in range(int(math.ceil(max_s / self.config.period_s))):
            out.append(self.step())
            if done(out[-1]):
                break
        return out
