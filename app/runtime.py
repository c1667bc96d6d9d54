"""The console's engine room: the servo loop thread, commands, snapshots and frames.

Threads
-------
- *loop*: owns the bench and the :class:`servo.loop.ServoLoop`; steps it every period,
  then runs queued commands (so nothing else ever touches the loop), and publishes a
  snapshot. Web requests never run servo code themselves, and never wait on the loop for
  longer than a command takes.
- *frames*: JPEG-encodes the latest frames at the camera rate for the web panes.

Commands raise :class:`CommandError` (with an HTTP status the API passes on) when a request
cannot be honoured; state is left as it was. Safety refusals (:class:`servo.safety.
SafetyError`: a latched fault, a no-fire zone) are 409s.

Recording: with ``ConsoleOptions.db_path`` set, a :class:`servo.recording.SessionRecorder`
gets the configuration and calibration at start, every loop record (queued, never blocking
the loop), every fault and laser state change, and the API's audit log.
"""

from __future__ import annotations

import gc
import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from queue import Empty, SimpleQueue
from typing import Any, Literal

import cv2
import numpy as np

from servo.calibration import Calibration
from servo.goals import Goal, LeadGoal, PathGoal, PointGoal, resample_polyline
from servo.loop import MODE_CAMERAS, LoopConfig, ServoLoop, Telemetry
from servo.matching import match_along_epipolar
from servo.reach import beam_direction_for_targets, field_of_view_mask, mirror_angles_for
from servo.recording import SessionRecorder
from servo.render import RenderConfig
from servo.safety import SafetyConfig, SafetyError
from servo.sim import SimulatedBench

log = logging.getLogger(__name__)

__all__ = ["CommandError", "Console", "ConsoleOptions"]

Camera = Literal["left", "right"]


def _running_median(values: np.ndarray, width: int) -> np.ndarray:
    """Running median (N, k) over ``width`` rows, shrinking at the ends."""
    half = width // 2
    return np.array([np.median(values[max(0, i - half):i + half + 1], axis=0)
                     for i in range(len(values))])


def _shows_tissue(image: np.ndarray, uv: np.ndarray) -> bool:
    """Whether the pixel nearest ``uv`` (clamped to the image) shows lit tissue."""
    mask = field_of_view_mask(image)
    h, w = mask.shape
    u = min(max(int(round(uv[0])), 0), w - 1)
    v = min(max(int(round(uv[1])), 0), h - 1)
    return bool(mask[v, u])


class _RateMeter:
    """Events per second, refreshed every ``window_s`` (loop rate, frame rate)."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self.hz = 0.0
        self._t0 = time.perf_counter()
        self._n = 0

    def tick(self, now: float) -> None:
        self._n += 1
        if now - self._t0 >= self.window_s:
            self.hz = self._n / (now - self._t0)
            self._t0, self._n = now, 0


class CommandError(Exception):
    """A command that cannot be carried out; ``status`` is the HTTP status to answer."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass(frozen=True)
class ConsoleOptions:
    """Start-up options of the console runtime."""

    mode: Literal["mono", "stereo"] = "stereo"
    period_s: float = 0.002
    camera_fps: float = 30.0
    jpeg_quality: int = 80
    history_s: float = 6.0
    specular: bool = False  # optional wet-tissue highlights (laser-console --specular)
    match_min_score: float = 0.3
    # Stereo matches are searched within this distance of the clicked pixel along the
    # epipolar line: both cameras aim at the fold, so the tissue's depth range maps to a
    # small disparity range (measured -8..+15 px on the Table II bench).
    match_search_px: float = 40.0
    max_path_points: int = 2000
    max_path_length_px: float = 4000.0
    max_speed_px_s: float = 2000.0
    path_step_px: float = 2.0
    nominal_px_per_mm: float = 20.8  # f / working distance (1100 px / 53 mm): for mm/s paths
    # A loop step that starts this late, or computes this long, latches loop_overrun. A
    # general-purpose OS under load delays the 2 ms loop by up to 20-60 ms now and then
    # (measured: python -m app.soak); a real installation needs a real-time kernel.
    overrun_s: float = 0.1
    fire_tolerance_px: float = 2.0
    db_path: str | None = None  # session recording (SQLite); None: not recorded


class Console:
    """Simulated bench + servo loop running in the background.

    Use :meth:`start` / :meth:`stop` (or a ``with`` block); commands are methods that run in
    the loop thread and return JSON-ready dicts.
    """

    def __init__(self, options: ConsoleOptions | None = None) -> None:
        self.options = opts = options or ConsoleOptions()
        self.bench = SimulatedBench(render=RenderConfig(specular=opts.specular))
        self.calibration: Calibration = self.bench.calibrate()
        self.safety = SafetyConfig(overrun_s=opts.overrun_s,
                                   fire_tolerance_px=opts.fire_tolerance_px)
        self.loop = ServoLoop(self.bench, self.bench.rig.steering, calibration=self.calibration,
                              config=LoopConfig(mode=opts.mode, period_s=opts.period_s),
                              safety=self.safety, clock=time.monotonic)
        self.recorder: SessionRecorder | None = None
        self._seen_laser = self.loop.laser
        self._seen_faults: tuple[str, ...] = ()
        self.size_px = {c: (cam.width_px, cam.height_px)
                        for c, cam in self.bench.rig.cameras.items()}
        self._commands: SimpleQueue[tuple[Callable[[], Any], Future]] = SimpleQueue()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._frames_cv = threading.Condition()
        self._threads: list[threading.Thread] = []
        n_hist = int(opts.history_s / opts.period_s)
        self._history: deque[Telemetry] = deque(maxlen=n_hist)
        self._last: Telemetry | None = None
        self._frames: dict[str, np.ndarray] = {}
        self._jpeg: dict[str, bytes] = {}
        self.frame_seq = 0
        self._loop_rate = _RateMeter(0.5)
        self._frame_rate = _RateMeter(1.0)
        self.overruns = 0
        self.max_late_s = 0.0
        self._snap: dict | None = None
        self._warnings: deque[tuple[float, str]] = deque(maxlen=16)

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> Console:
        if self._threads:
            return self
        self._stop.clear()
        if self.options.db_path is not None and self.recorder is None:
            self.recorder = SessionRecorder(self.options.db_path)
            self.recorder.start_session(
                config={"mode": self.loop.config.mode,
                        "options": {k: getattr(self.options, k) for k in
                                    self.options.__dataclass_fields__},
                        "loop": self.config(), "safety": self.safety_json(),
                        "driver": {k: getattr(self.bench.driver.config, k) for k in
                                   self.bench.driver.config.__dataclass_fields__}},
                calibration=self.calibration.to_json(),
                meta={"bench": "simulated Table II", "python": sys.version.split()[0],
                      "image_size_px": {c: list(wh) for c, wh in self.size_px.items()}})
        # Python switches threads every 5 ms by default: make the GIL change hands more
        # often so the 2 ms loop is not kept waiting behind a request thread.
        sys.setswitchinterval(0.0005)
        gc.freeze()  # start-up objects (bench, calibration, textures) leave the GC's scans
        self._step_once(0.0)  # frames and a snapshot exist before the first request
        for name, target in (("servo-loop", self._run_loop), ("frames", self._run_frames)):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._frames_cv:
            self._frames_cv.notify_all()
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads.clear()
        self.loop.interlock.disarm()
        self.bench.driver.hold()
        if self.recorder is not None:
            self.recorder.event("servo", "shutdown", "console stopped: laser standby, "
                                "mirror held", t_s=self.loop.t_s)
            self.recorder.close()
        # Fail any command still queued so no caller waits forever.
        while True:
            try:
                _, fut = self._commands.get_nowait()
            except Empty:
                break
            if fut.set_running_or_notify_cancel():
                fut.set_exception(CommandError(503, "console is shutting down"))

    def __enter__(self) -> Console:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return bool(self._threads) and not self._stop.is_set()

    # -- threads -----------------------------------------------------------------------------
    def _step_once(self, late_s: float) -> Telemetry:
        tel = self.loop.step(late_s=late_s)
        # What the state snapshot shows besides the record, taken in the same instant (the
        # fault list is rebuilt only when it changed).
        unchanged = self._snap is not None and tel.faults == self._seen_faults
        snap = self._loop_snapshot(self._snap["faults"] if unchanged else None)
        with self._lock:
            self._snap = snap
            self._last = tel
            self._history.append(tel)
            self._frames = self.loop.last_frames
        if tel.event == "spot_lost":
            self._warn("spot lost: mirror held")
        elif tel.event == "heartbeat_lost":
            self._warn("operator presence lost: laser standby, servo stopped")
        elif tel.event == "overrun":
            self._warn(f"servo loop late ({self.loop.last_overrun}): mirror held one step")
        self._record(tel)
        return tel

    def _loop_snapshot(self, faults: list[dict] | None = None) -> dict:
        loop = self.loop
        return {"pending_goals": loop.pending_goals, "enabled": loop.enabled,
                "fire_conditions": loop.interlock.conditions.to_json(),
                "faults": faults if faults is not None else [f.to_json() for f in loop.faults]}

    def _record(self, tel: Telemetry) -> None:
        """Telemetry to the recorder (queued), and the laser/fault transitions as events."""
        rec = self.recorder
        if tel.laser != self._seen_laser:
            if rec is not None:
                rec.event("laser", tel.laser, f"{self._seen_laser} -> {tel.laser}", t_s=tel.t_s)
            self._seen_laser = tel.laser
        if tel.faults != self._seen_faults:
            new = [f for f in self.loop.faults if f.code not in self._seen_faults]
            for f in new:
                log.warning("fault %s: %s", f.code, f.message)
                self._warn(f"fault: {f.message}")
                if rec is not None:
                    rec.event("fault", f.code, f.message, t_s=tel.t_s)
            self._seen_faults = tel.faults
        if tel.event in ("heartbeat_lost", "goal_reached", "converged", "overrun") and \
                rec is not None:
            rec.event("servo", tel.event, "", t_s=tel.t_s)
        if rec is not None:
            rec.telemetry(tel)

    def audit(self, *, client: str, command: str, args: dict | None, ok: bool, status: int,
              result: str) -> None:
        """One audit-log row (no-op without recording)."""
        if self.recorder is not None:
            self.recorder.audit(client=client, command=command, args=args, ok=ok,
                                status=status, result=result)

    def _run_loop(self) -> None:
        period = self.options.period_s
        next_t = time.perf_counter()
        while not self._stop.is_set():
            # Commands run before the step and are answered after it: a caller that reads
            # the state once its command returned sees a record made with the command applied.
            answers = self._run_commands()
            late_s = max(0.0, time.perf_counter() - next_t)
            self.max_late_s = max(self.max_late_s, late_s)
            try:
                self._step_once(late_s)
            except Exception as exc:  # the loop must survive anything: latch, hold, report
                log.exception("servo loop step failed; fault latched, mirror held")
                try:
                    self.loop.trip("internal_error", f"servo loop step failed: {exc!r}")
                except Exception:
                    self.bench.driver.hold()
            finally:
                for fut, ok, value in answers:
                    (fut.set_result if ok else fut.set_exception)(value)
            now = time.perf_counter()
            self._loop_rate.tick(now)
            next_t += period
            delay = next_t - now
            if delay > 0:
                time.sleep(delay)
            elif delay < -10 * period:  # fell behind: do not try to catch up in a burst
                self.overruns += 1
                next_t = now

    def _run_commands(self, max_n: int = 16) -> list[tuple[Future, bool, Any]]:
        """Run up to ``max_n`` queued commands; returns (future, ok, result or exception)."""
        out = []
        for _ in range(max_n):
            try:
                fn, fut = self._commands.get_nowait()
            except Empty:
                break
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                out.append((fut, True, fn()))
            except SafetyError as exc:
                out.append((fut, False, CommandError(409, str(exc))))
            except Exception as exc:  # handed to the caller, never kills the loop
                out.append((fut, False, exc))
        return out

    def _run_frames(self) -> None:
        interval = 1.0 / self.options.camera_fps
        params = [int(cv2.IMWRITE_JPEG_QUALITY), int(self.options.jpeg_quality)]
        t_next = time.perf_counter()
        while not self._stop.is_set():
            with self._lock:
                frames = dict(self._frames)
            jpeg = {}
            for c, img in frames.items():
                ok, buf = cv2.imencode(".jpg", img, params)
                if ok:
                    jpeg[c] = buf.tobytes()
            with self._frames_cv:
                self._jpeg = jpeg
                self.frame_seq += 1
                self._frames_cv.notify_all()
            self._frame_rate.tick(time.perf_counter())
            t_next += interval
            time.sleep(max(0.0, t_next - time.perf_counter()))
            if time.perf_counter() - t_next > 5 * interval:
                t_next = time.perf_counter()

    # -- access from other threads -------------------------------------------------------------
    @property
    def loop_hz(self) -> float:
        return self._loop_rate.hz

    @property
    def fps(self) -> float:
        return self._frame_rate.hz

    def submit(self, fn: Callable[[], Any], *, timeout_s: float = 5.0) -> Any:
        """Run ``fn`` in the loop thread between two steps; returns its result or raises."""
        if not self.running:  # not started (tests, start-up): nothing else touches the loop
            try:
                return fn()
            except SafetyError as exc:
                raise CommandError(409, str(exc)) from exc
        fut: Future = Future()
        self._commands.put((fn, fut))
        try:
            return fut.result(timeout=timeout_s)
        except TimeoutError as exc:
            fut.cancel()
            raise CommandError(503, "the servo loop did not answer in time") from exc

    def latest_jpeg(self, camera: str) -> bytes | None:
        with self._frames_cv:
            return self._jpeg.get(camera)

    def wait_jpeg(self, camera: str, after_seq: int, timeout_s: float = 1.0
                  ) -> tuple[int, bytes | None]:
        """Block until a frame newer than ``after_seq`` (for MJPEG streams)."""
        with self._frames_cv:
            self._frames_cv.wait_for(lambda: self.frame_seq > after_seq or self._stop.is_set(),
                                     timeout=timeout_s)
            return self.frame_seq, self._jpeg.get(camera)

    def latest_frames(self) -> dict[str, np.ndarray]:
        with self._lock:
            return dict(self._frames)

    def history(self, since_s: float | None = None) -> list[Telemetry]:
        with self._lock:
            if since_s is None:
                return list(self._history)
            return [t for t in self._history if t.t_s > since_s]

    def last_telemetry(self) -> Telemetry | None:
        with self._lock:
            return self._last

    def _warn(self, text: str) -> None:
        with self._lock:
            self._warnings.append((time.time(), text))

    def warnings(self, max_age_s: float = 5.0) -> list[str]:
        now = time.time()
        with self._lock:
            out = [w for t, w in self._warnings if now - t <= max_age_s]
        last = self._last
        if last is not None and last.state == "spot_lost":
            out.insert(0, "spot lost: mirror held")
        return list(dict.fromkeys(out))

    def state(self) -> dict:
        """``GET /api/state``: a JSON snapshot (only the cameras of the mode), all of it from
        the last published loop step (commands are answered after that step, so a command's
        effect shows in the state read after it)."""
        with self._lock:
            tel, snap = self._last, self._snap
        if tel is None or snap is None:  # not stepped yet
            snap = self._loop_snapshot()
        cfg = self.loop.config
        cams = cfg.cameras

        def pix(p):
            return None if p is None else {"u": p[0], "v": p[1]}

        return {
            "mode": cfg.mode,
            "servo": tel.state if tel else self.loop.state,
            "law": cfg.law,
            "gain": cfg.gain,
            "tolerance_px": cfg.tolerance_px,
            "spots": {c: pix(tel.spots.get(c)) if tel else None for c in cams},
            "targets": {c: pix(tel.targets.get(c)) if tel else None for c in cams},
            "error_px": tel.error_px if tel else None,
            "loop_hz": round(self.loop_hz, 1),
            "fps": round(self.fps, 1),
            "t": tel.t_s if tel else 0.0,
            "pending_goals": snap["pending_goals"],
            "enabled": snap["enabled"],
            "mirror_rad": list(tel.mirror_rad) if tel else None,
            "warnings": self.warnings(),
            "overruns": self.overruns,
            "late_steps": self.loop.overruns,
            "max_late_ms": round(self.max_late_s * 1e3, 1),
            "laser": tel.laser if tel else self.loop.laser,
            "faults": snap["faults"],
            "fire_conditions": snap["fire_conditions"],
            "zones": self.loop.zones.to_json(),
            "recording": None if self.recorder is None else {
                "session": self.recorder.session_id, "dropped": self.recorder.dropped},
        }

    def safety_json(self) -> dict:
        """The interlock and fault thresholds in force (for /api/info and the recording)."""
        s = self.safety
        return {"heartbeat_timeout_s": s.heartbeat_timeout_s,
                "fire_tolerance_px": s.fire_tolerance_px, "lost_frames": s.lost_frames,
                "stale_frame_s": s.stale_frame_s, "overrun_s": s.overrun_s}

    # -- commands (run in the loop thread through submit) --------------------------------------
    def _check_camera(self, camera: str) -> None:
        if camera not in MODE_CAMERAS[self.loop.config.mode]:
            raise CommandError(409, f"camera {camera!r} is not used in "
                                    f"{self.loop.config.mode} mode")

    def _check_in_image(self, camera: str, uv: np.ndarray, what: str = "point") -> None:
        w, h = self.size_px[camera]
        if not (-0.5 <= uv[0] <= w - 0.5 and -0.5 <= uv[1] <= h - 0.5):
            raise CommandError(422, f"{what} ({uv[0]:.1f}, {uv[1]:.1f}) is outside the "
                                    f"{w}x{h} {camera} image")

    def _other(self, camera: str) -> str:
        return "right" if camera == "left" else "left"

    def _F_pixels(self, lead: str) -> np.ndarray:
        """F in pixels from ``lead`` to the other camera: ``p_other^T F p_lead = 0``."""
        F = self.calibration.F_left_right
        if F is None:
            raise CommandError(409, "no left-right calibration: stereo targets unavailable")
        return F if lead == "left" else F.T

    def _resolve(self, camera: str, uv: np.ndarray, frames: dict[str, np.ndarray],
                 *, label: str = "target") -> dict[str, np.ndarray]:
        """Pixels per camera of the mode for a desired spot clicked in ``camera``; raises
        409 when it cannot be placed there."""
        if not _shows_tissue(frames[camera], uv):
            raise CommandError(409, f"{label} is not visible: no tissue seen through the "
                                    f"auxiliary mirror there in the {camera} image")
        pixels = {camera: uv}
        if self.loop.config.mode == "stereo":
            other = self._other(camera)
            m = match_along_epipolar(frames[camera], uv, frames[other], self._F_pixels(camera),
                                     search_centre_px=uv,
                                     search_half_px=self.options.match_search_px)
            if m is None or m.score < self.options.match_min_score:
                score = "none" if m is None else f"{m.score:.2f}"
                raise CommandError(409, f"no stereo match for the {label} in the {other} "
                                        f"image (correlation {score})")
            if not _shows_tissue(frames[other], m.uv_px):
                raise CommandError(409, f"{label} is not visible in the {other} image")
            pixels[other] = m.uv_px
        hit = self.loop.zone_violation(pixels)
        if hit is not None:
            raise CommandError(409, f"{label} lies in no-fire zone {hit[0].id} "
                                    f"({hit[0].camera} image)")
        self._check_reachable(pixels, label)
        return pixels

    def _check_reachable(self, pixels: dict[str, np.ndarray], label: str) -> None:
        cal = self.calibration
        K = {c: cal.cameras[c].K for c in pixels}
        F = {c: cal.F(c) for c in pixels}
        c_R_m = cal.cameras["left"].c_R_m if "left" in cal.cameras else None
        z = beam_direction_for_targets(pixels, K, F, c_R_m)
        q = mirror_angles_for(self.loop.kinematics, z)
        limit = self.bench.driver.config.angle_limit_rad
        if q is None or np.max(np.abs(q)) > limit:
            need = "none" if q is None else f"{np.degrees(np.max(np.abs(q))):.2f} deg"
            raise CommandError(409, f"{label} is not reachable by the beam through the mirror "
                                    f"(mirror angle needed {need}, limit "
                                    f"{np.degrees(limit):.2f} deg)")

    def _goal_for(self, camera: str, pixels: dict[str, np.ndarray]) -> Goal:
        if self.loop.config.mode == "stereo":
            other = self._other(camera)
            return LeadGoal(PointGoal(pixels), camera, other, self._F_pixels(camera))
        return PointGoal(pixels)

    @staticmethod
    def _targets_json(pixels: dict[str, np.ndarray]) -> dict:
        return {c: {"u": float(p[0]), "v": float(p[1])} for c, p in pixels.items()}

    def _install(self, mode: str, goals: list[Goal]) -> None:
        """In the loop thread: replace the goals (fails if the mode changed meanwhile)."""
        if self.loop.config.mode != mode:
            raise CommandError(409, "the mode changed while the request was prepared")
        for g in goals:  # all checked (latched faults, zones) before anything is replaced
            self.loop.check_goal(g)
        self.loop.clear_goals()
        for g in goals:
            self.loop.add_goal(g)
        if not self.loop.enabled:
            self.loop.start()

    def set_target(self, camera: str, u: float, v: float, *, correct: bool = False) -> dict:
        """A click: new desired spot (stereo: matched in the other image), or with
        ``correct`` a correction of the current goal's matched pixel in ``camera``.

        Matching and checks run in the caller's thread (they read only frames and the
        calibration); only installing the goal runs in the loop thread.
        """
        mode = self.loop.config.mode
        self._check_camera(camera)
        uv = np.array([u, v], float)
        self._check_in_image(camera, uv)
        if correct:
            return self.submit(lambda: self._correct(camera, uv))
        pixels = self._resolve(camera, uv, self.latest_frames())
        self.submit(lambda: self._install(mode, [self._goal_for(camera, pixels)]))
        return {"targets": self._targets_json(pixels), "lead": camera}

    def _correct(self, camera: str, uv: np.ndarray) -> dict:
        goal = self.loop.goal
        if self.loop.config.mode != "stereo":
            raise CommandError(409, "corrections apply to the matched target in stereo mode")
        if not isinstance(goal, LeadGoal) or goal.follower != camera or not isinstance(
                goal.inner, PointGoal):
            raise CommandError(409, f"no matched target in the {camera} image to correct")
        pixels = dict(goal.inner.pixels)
        pixels[camera] = uv
        self._check_reachable(pixels, "corrected target")
        goal.inner = PointGoal(pixels)
        return {"targets": self._targets_json(pixels), "lead": goal.lead}

    def _validate_points(self, camera: str, points: Sequence[Sequence[float]], *,
                         what: str = "point") -> np.ndarray:
        """(N, 2) finite pixels inside ``camera``'s image, at most ``max_path_points``."""
        pts = np.asarray(points, float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
            raise CommandError(422, "points must be a non-empty list of [u, v] pairs")
        if len(pts) > self.options.max_path_points:
            raise CommandError(422, f"too many points ({len(pts)} > "
                                    f"{self.options.max_path_points})")
        if not np.all(np.isfinite(pts)):
            raise CommandError(422, "points must be finite numbers")
        for i, p in enumerate(pts):
            self._check_in_image(camera, p, what=f"{what} {i}")
        return pts

    def set_targets(self, camera: str, points: Sequence[Sequence[float]]) -> dict:
        """Targets visited in order (each when the one before is reached); all-or-nothing."""
        mode = self.loop.config.mode
        self._check_camera(camera)
        pts = self._validate_points(camera, points)
        frames = self.latest_frames()
        resolved = [self._resolve(camera, p, frames, label=f"target {i}")
                    for i, p in enumerate(pts)]
        self.submit(lambda: self._install(mode, [self._goal_for(camera, px) for px in resolved]))
        return {"targets": [self._targets_json(px) for px in resolved], "lead": camera}

    def plan_path(self, camera: str, points: Sequence[Sequence[float]], speed_px_s: float
                  ) -> tuple[dict[str, np.ndarray], float]:
        """Resample (every ``path_step_px``), check and match a drawn path; no side effect."""
        self._check_camera(camera)
        pts = self._validate_points(camera, points)
        if len(pts) < 2:
            raise CommandError(422, "a path needs at least 2 points")
        if not (math.isfinite(speed_px_s) and 0 < speed_px_s <= self.options.max_speed_px_s):
            raise CommandError(422, f"speed must be in (0, {self.options.max_speed_px_s}] px/s")
        length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
        if length > self.options.max_path_length_px:
            # Matching costs ~0.5 ms per px of path in the request thread: keep it bounded.
            raise CommandError(422, f"the path is too long ({length:.0f} px > "
                                    f"{self.options.max_path_length_px:.0f} px)")
        lead = resample_polyline(pts, self.options.path_step_px)
        if len(lead) < 2:
            raise CommandError(422, "the path has zero length")
        frames = self.latest_frames()
        paths = {camera: lead}
        if self.loop.config.mode == "stereo":
            other = self._other(camera)
            # Match every few px (texture changes slowly) and interpolate between.
            idx = np.unique(np.r_[np.arange(0, len(lead), 4), len(lead) - 1])
            matched = []
            for k in idx:
                pix = self._resolve(camera, lead[k], frames, label=f"path point {k}")
                matched.append(pix[other])
            # The disparity varies smoothly along a path: a running median over the matched
            # offsets rejects the odd wrong match before interpolating.
            offsets = np.array(matched) - lead[idx]
            offsets = _running_median(offsets, 5)
            paths[other] = lead + np.column_stack(
                [np.interp(np.arange(len(lead)), idx, offsets[:, j]) for j in range(2)])
        else:
            for k in range(0, len(lead), 4):
                self._resolve(camera, lead[k], frames, label=f"path point {k}")
        hit = self.loop.zone_violation(paths)
        if hit is not None:
            zone, i, _ = hit
            raise CommandError(409, f"the path crosses no-fire zone {zone.id} ({zone.camera} "
                                    f"image) at {paths[zone.camera][i].round(1).tolist()}")
        return paths, float(speed_px_s)

    def set_path(self, camera: str, points: Sequence[Sequence[float]], *,
                 speed_px_s: float | None = None, speed_mm_s: float | None = None,
                 preview: bool = False) -> dict:
        """Follow a drawn path at constant spot speed (first moves to its start)."""
        if (speed_px_s is None) == (speed_mm_s is None):
            raise CommandError(422, "give exactly one of speed_px_s and speed_mm_s")
        speed = speed_px_s if speed_px_s is not None else speed_mm_s * \
            self.options.nominal_px_per_mm

        mode = self.loop.config.mode
        paths, spd = self.plan_path(camera, points, float(speed))
        length = float(np.sum(np.linalg.norm(np.diff(paths[camera], axis=0), axis=1)))
        out = {"camera": camera, "speed_px_s": spd, "length_px": length,
               "duration_s": length / spd, "preview": preview,
               "paths": {c: p.round(3).tolist() for c, p in paths.items()}}
        if preview:
            return out
        start = {c: p[0] for c, p in paths.items()}
        path_goal = PathGoal(paths, spd, lead=camera, lookahead_s=1.0 / self.loop.config.gain)
        if mode == "stereo":
            other = self._other(camera)
            F = self._F_pixels(camera)
            goals: list[Goal] = [LeadGoal(PointGoal(start), camera, other, F),
                                 LeadGoal(path_goal, camera, other, F)]
        else:
            goals = [PointGoal(start), path_goal]
        self.submit(lambda: self._install(mode, goals))
        return out

    def start_servo(self) -> dict:
        return self.submit(lambda: (self.loop.start(), {"servo": self.loop.state})[1])

    def stop_servo(self) -> dict:
        return self.submit(lambda: (self.loop.stop(), {"servo": self.loop.state})[1])

    def emergency_stop(self) -> dict:
        """The stop: laser STANDBY, mirror held, every goal cleared; latched until
        :meth:`reset`."""
        def run() -> dict:
            self.loop.emergency_stop()
            return {"servo": self.loop.state, "pending_goals": 0, "laser": self.loop.laser}
        return self.submit(run)

    def reset(self) -> dict:
        """Clear the latched stop and faults (409 naming a cause that is still there)."""
        def run() -> dict:
            cleared = self.loop.reset()
            return {"cleared": [f.code for f in cleared], "faults": [],
                    "servo": self.loop.state, "laser": self.loop.laser}
        return self.submit(run)

    def arm(self) -> dict:
        return self.submit(lambda: {"laser": self.loop.arm()})

    def disarm(self) -> dict:
        return self.submit(lambda: {"laser": self.loop.disarm()})

    def heartbeat(self, fire: bool) -> dict:
        def run() -> dict:
            self.loop.heartbeat(fire)
            return {"laser": self.loop.laser, "fire": fire}
        return self.submit(run)

    def release_presence(self) -> None:
        """The operator's client went away: end presence now (laser STANDBY within one
        period; motion started under it stops), without waiting for the timeout."""
        def run() -> None:
            self.loop.interlock.release_presence()
        self.submit(run)

    def recover(self) -> dict:
        """Move the mirror back to where the spot was last seen in every camera."""
        def run() -> dict:
            q = self.loop.recover()
            return {"mirror_rad": q.tolist()}
        return self.submit(run)

    def zones(self) -> dict:
        return {"zones": self.loop.zones.to_json()}

    def add_zone(self, camera: str, points: Sequence[Sequence[float]]) -> dict:
        self._check_camera(camera)
        pts = self._validate_points(camera, points, what="zone vertex")

        def run() -> dict:
            try:
                return self.loop.add_zone(camera, pts).to_json()
            except ValueError as exc:
                raise CommandError(422, str(exc)) from exc
        return self.submit(run)

    def delete_zone(self, zone_id: int | None = None) -> dict:
        """Delete one zone (404 if unknown) or, with None, all of them."""
        def run() -> dict:
            if zone_id is None:
                self.loop.zones.clear()
            else:
                try:
                    self.loop.zones.remove(zone_id)
                except KeyError as exc:
                    raise CommandError(404, f"no zone {zone_id}") from exc
            return {"zones": self.loop.zones.to_json()}
        return self.submit(run)

    def clear(self) -> dict:
        def run() -> dict:
            self.loop.clear_goals()
            return {"servo": self.loop.state, "pending_goals": 0}
        return self.submit(run)

    def undo(self) -> dict:
        """Drop the last queued goal (the current one if it is the only one)."""
        def run() -> dict:
            if not self.loop.drop_last_goal():
                raise CommandError(409, "nothing to undo")
            return {"pending_goals": self.loop.pending_goals}
        return self.submit(run)

    def config(self) -> dict:
        cfg = self.loop.config
        return {"mode": cfg.mode, "law": cfg.law, "gain": cfg.gain,
                "tolerance_px": cfg.tolerance_px, "period_s": cfg.period_s}

    def configure(self, **changes: Any) -> dict:
        changes = {k: v for k, v in changes.items() if v is not None}

        def run() -> dict:
            try:
                self.loop.configure(**changes)
            except ValueError as exc:
                status = 409 if "no-fire zones" in str(exc) else 422
                raise CommandError(status, str(exc)) from exc
            return self.config()

        return self.submit(run)
