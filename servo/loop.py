"""The servo loop: sense -> detect -> control -> actuate at a fixed period (paper Fig. 5).

One :meth:`ServoLoop.step` is one loop period: grab a frame per camera, detect the spot,
compute the beam angular velocity with the chosen law, turn it into mirror axis rates and
command the driver, then let the period elapse. Each step returns a :class:`Telemetry`
record. When the spot is lost in any camera of the mode the mirror is *held*, never moved
blindly.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Literal, Protocol

import numpy as np

from .calibration import Calibration
from .control import (
    AdaptiveMonoGeodesicLaw,
    MonoGeodesicLaw,
    MonoLinearLaw,
    StereoEpipolarLaw,
    StereoLinearLaw,
)
from .detect import Spot, SpotDetector
from .geometry import pixels2bearings
from .goals import Goal, PointGoal
from .mirror import MirrorDriver, TipTiltGeometry

__all__ = ["Bench", "LoopConfig", "ServoLoop", "ServoState", "Telemetry"]

Mode = Literal["mono", "stereo"]
LawName = Literal["geodesic", "linear"]
ServoState = Literal["idle", "servoing", "converged", "spot_lost"]
MODE_CAMERAS: dict[str, tuple[str, ...]] = {"mono": ("left",), "stereo": ("left", "right")}


class Bench(Protocol):
    """What the loop needs from a bench, simulated (:class:`servo.sim.SimulatedBench`) or
    real."""

    driver: MirrorDriver

    @property
    def camera_names(self) -> list[str]: ...

    def intrinsics(self, camera: str) -> np.ndarray: ...

    def m_z(self) -> np.ndarray: ...

    def grab(self) -> dict[str, np.ndarray]: ...

    def advance(self, dt_s: float) -> None: ...


@dataclass(frozen=True)
class LoopConfig:
    """Loop settings. ``tolerance_px``: a goal is reached when every camera's error stays
    under it for ``settle_iterations`` consecutive periods. ``mono_jacobian``: the mono
    geodesic law's image model, ``"adaptive"`` (:class:`AdaptiveMonoGeodesicLaw`, straight
    image paths despite the camera-pivot parallax) or ``"rotation"`` (the paper's
    :class:`MonoGeodesicLaw`)."""

    mode: Mode = "stereo"
    law: LawName = "geodesic"
    gain: float = 10.0
    tolerance_px: float = 0.2
    settle_iterations: int = 10
    period_s: float = 0.002
    mono_jacobian: Literal["adaptive", "rotation"] = "adaptive"

    def __post_init__(self) -> None:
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
    bench : the bench (cameras + mirror driver).
    kinematics : the tip/tilt mirror model mapping beam angular velocity to axis rates.
    calibration : weak calibration (F per camera); required for stereo. The mono law uses its
        ``c_R_m`` estimate when given, identity otherwise.
    config : :class:`LoopConfig`.
    detect : ``f(camera, image) -> Spot | None``; default one :class:`SpotDetector` per camera.
        Benches without images (geometry-only simulation) provide ``ideal_spots()`` instead.
    """

    def __init__(
        self,
        bench: Bench,
        kinematics: TipTiltGeometry,
        *,
        calibration: Calibration | None = None,
        config: LoopConfig | None = None,
        detect: Callable[[str, np.ndarray], Spot | None] | None = None,
    ) -> None:
        self.bench = bench
        self.kinematics = kinematics
        self.calibration = calibration
        self.config = config or LoopConfig()
        self._detectors = {c: SpotDetector() for c in bench.camera_names}
        self._detect = detect or (lambda c, img: self._detectors[c].detect(img))
        self._K = {c: np.asarray(bench.intrinsics(c), float) for c in bench.camera_names}
        self._goals: deque[Goal] = deque()
        self._goal: Goal | None = None
        self._goal_t0 = 0.0
        self._last_desired: dict[str, np.ndarray] | None = None
        self.enabled = False
        self.state: ServoState = "idle"
        self.t_s = 0.0
        self._n = _Counters()
        self.last_frames: dict[str, np.ndarray] = {}
        self.last_spots: dict[str, Spot | None] = {}
        self._law = self._make_law(self.config)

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
        self._goals.clear()
        self._start_goal(goal)

    def add_goal(self, goal: Goal) -> None:
        """Queue a goal; it starts when the ones before it are reached."""
        missing = set(self.config.cameras) - set(goal.cameras)
        if missing:
            raise ValueError(f"goal lacks camera(s) {sorted(missing)} for {self.config.mode}")
        if self._goal is None:
            self._start_goal(goal)
        else:
            self._goals.append(goal)

    def queue_targets(self, targets: Iterable[Mapping[str, Iterable[float]]]) -> None:
        goals = [PointGoal(self._check_pixels(t)) for t in targets]  # validate all first
        for g in goals:
            self.add_goal(g)

    def clear_goals(self) -> None:
        self._goals.clear()
        self._goal = None
        self._last_desired = None
        self.bench.driver.hold()
        if self.state != "spot_lost":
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

    def _start_goal(self, goal: Goal) -> None:
        self._goal = goal
        self._goal_t0 = self.t_s
        self._n.under_tol = 0
        if self.enabled:
            self.state = "servoing"

    def start(self) -> None:
        self.enabled = True
        self.state = "servoing" if self._goal is not None else "idle"

    def stop(self) -> None:
        """Stop servoing and hold the mirror where it is (goals are kept)."""
        self.enabled = False
        self.bench.driver.hold()
        self.state = "idle"

    # -- the loop ---------------------------------------------------------------------------
    def _sense(self) -> dict[str, Spot | None | np.ndarray]:
        frames = self.bench.grab()
        self.last_frames = frames
        if frames:
            return {c: self._detect(c, frames[c]) for c in self.bench.camera_names}
        ideal = getattr(self.bench, "ideal_spots", None)
        if ideal is None:
            raise RuntimeError("bench returned no frames and has no ideal_spots()")
        return ideal()

    @staticmethod
    def _uv(s) -> np.ndarray | None:
        if s is None:
            return None
        if isinstance(s, Spot):
            return np.array([s.u, s.v])
        return np.asarray(s, float)

    def step(self) -> Telemetry:
        cfg = self.config
        t0 = time.perf_counter()
        sensed = self._sense()
        t1 = time.perf_counter()
        self.last_spots = {c: s for c, s in sensed.items() if isinstance(s, Spot) or s is None}
        uv = {c: self._uv(sensed.get(c)) for c in self.bench.camera_names}
        m_z = self.bench.m_z()
        omega = np.zeros(3)
        event = None
        desired: dict[str, np.ndarray] | None = None
        errors: dict[str, np.ndarray | None] = {c: None for c in cfg.cameras}
        if self._goal is not None:
            desired = self._goal.desired(self.t_s - self._goal_t0, {c: uv[c] for c in
                                                                    cfg.cameras})
            self._last_desired = desired
            for c in cfg.cameras:
                if uv[c] is not None:
                    errors[c] = uv[c] - desired[c]
        lost = any(uv[c] is None for c in cfg.cameras)
        if self.enabled and self._goal is not None:
            if lost:
                if self.state != "spot_lost":
                    event = "spot_lost"
                    self.bench.driver.hold()
                self.state = "spot_lost"
            else:
                if self.state == "spot_lost":
                    event = "spot_found"
                    self.state = "servoing"
                omega = self._omega(uv, desired, m_z)
                q_cmd = self.bench.driver.command_rad
                rates = self.kinematics.rates_from_omega(omega, q_cmd)
                self.bench.driver.command_angles(q_cmd + rates * cfg.period_s)
                event = self._check_reached(errors) or event
        t2 = time.perf_counter()
        self.bench.advance(cfg.period_s)
        tel = self._telemetry(uv, desired, errors, omega, t1 - t0, t2 - t1, event)
        self.t_s += cfg.period_s
        self._n.iteration += 1
        return tel

    def _omega(self, uv: dict, desired: dict, m_z: np.ndarray) -> np.ndarray:
        x = {c: pixels2bearings(self._K[c], uv[c]) for c in self.config.cameras}
        xs = {c: pixels2bearings(self._K[c], desired[c]) for c in self.config.cameras}
        if self.config.mode == "mono":
            return self._law.omega(x["left"], xs["left"], m_z)
        return self._law.omega(x["left"], x["right"], xs["left"], xs["right"], m_z)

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

    def _telemetry(self, uv, desired, errors, omega, detect_s, control_s, event) -> Telemetry:
        cams = self.config.cameras
        st = self.bench.driver.status()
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
