"""The console's engine room: the servo loop thread, commands, snapshots and frames.

Threads
-------
- *loop*: owns the bench and the :class:`servo.loop.ServoLoop`; steps it every period,
  then runs queued commands (so nothing else ever touches the loop), and publishes a
  snapshot. Web requests never run servo code themselves, and never wait on the loop for
  longer than a command takes.
- *frames*: JPEG-encodes the latest frames at the camera rate for the web panes
  (:class:`app.frames.JpegEncoder`).

Commands raise :class:`CommandError` (with an HTTP status the API passes on) when a request
cannot be honoured; state is left as it was. Safety refusals (:class:`servo.safety.
SafetyError`: a latched fault, a no-fire zone) are 409s.

Recording: with ``ConsoleOptions.db_path`` set, a :class:`servo.recording.SessionRecorder`
gets the configuration and calibration at start, every loop record (queued, never blocking
the loop), every fault and laser state change, and the API's audit log.
"""

from __future__ import annotations

import gc
import json
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, fields
from queue import Empty, SimpleQueue
from typing import Any, Literal

import cv2
import numpy as np

from servo import imagestore
from servo.assemble import OpenedBench, sim_bench
from servo.calhealth import CalibrationHealth
from servo.calibration import Calibration
from servo.dose import DoseTracker, SpotModel, fluence_overlay_rgba, save_fluence
from servo.goals import Goal, LeadGoal, PathGoal, PointGoal, unwrap_goal
from servo.imagestore import ImageRecorder
from servo.loop import LoopConfig, ServoLoop, Telemetry
from servo.planning import PlanningError, PlanningOptions, TargetPlanner
from servo.recording import SessionRecorder
from servo.safety import SafetyConfig, SafetyError
from servo.timing import MirrorLimits, image_gain_px_per_rad
from servo.tissue_tracking import TissueTracker

from .frames import JpegEncoder, RateMeter
from .heartbeats import HeartbeatMonitor

log = logging.getLogger(__name__)

__all__ = ["CommandError", "Console", "ConsoleOptions", "records_since"]

Camera = Literal["left", "right"]


class CommandError(Exception):
    """A command that cannot be carried out; ``status`` is the HTTP status to answer."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message

    def __reduce__(self):  # crosses the pipe from the loop process (app.loop_process)
        return (type(self), (self.status, self.message))


@dataclass(frozen=True)
class ConsoleOptions:
    """Start-up options of the console runtime."""

    mode: Literal["mono", "stereo"] = "stereo"
    period_s: float = 0.002
    camera_fps: float = 30.0  # JPEG frames per second for the page's panes
    jpeg_quality: int = 80
    history_s: float = 6.0
    # The planner's settings (servo.planning.PlanningOptions, whose defaults these are).
    match_min_score: float = PlanningOptions.match_min_score
    # Stereo matches are searched within this distance of the clicked pixel along the
    # epipolar line: both cameras aim at the fold, so the tissue's depth range maps to a
    # small disparity range (measured -8..+15 px on the Table II bench).
    match_search_px: float = PlanningOptions.match_search_px
    max_path_points: int = PlanningOptions.max_path_points
    max_path_length_px: float = PlanningOptions.max_path_length_px
    max_speed_px_s: float = PlanningOptions.max_speed_px_s
    path_step_px: float = PlanningOptions.path_step_px
    # f / working distance (1100 px / 53 mm): for mm/s paths
    nominal_px_per_mm: float = PlanningOptions.nominal_px_per_mm
    # A loop step that starts this late, or computes this long, latches loop_overrun. A
    # general-purpose OS under load delays the 2 ms loop by up to 20-60 ms now and then
    # (measured: python -m tools.soak); a real installation needs a real-time kernel.
    overrun_s: float = 0.1
    fire_tolerance_px: float = 2.0
    db_path: str | None = None  # session recording (SQLite); None: not recorded
    # Camera images in the session (servo.imagestore), beside the database.
    images: bool = True
    image_fps: float = 10.0
    image_every_n: int | None = None  # every N-th camera frame instead of image_fps
    image_codec: str = "jpeg"
    image_segment_s: float = 5.0
    max_sessions_gb: float | None = 20.0  # all sessions' images; oldest removed first
    # Dose on the tissue (servo.dose): the treatment spot, and the interlock's limit.
    power_w: float = 2.0
    spot_diameter_mm: float = 0.5
    spot_profile: Literal["top_hat", "gaussian"] = "top_hat"
    max_fluence_j_cm2: float | None = None
    # Anchor targets, paths and zones to the tissue (servo.tissue_tracking): "auto" is on
    # when the simulated tissue moves (--tissue-motion), off on still or real benches.
    tissue_tracking: Literal["auto", "on", "off"] = "auto"
    # The spot detectors learn the tissue under a moving spot (servo.spot_background):
    # "auto" is on where the tissue is known to stay still (the simulated bench without
    # --tissue-motion), off on real benches; never with tissue tracking.
    learn_background: Literal["auto", "on", "off"] = "auto"


def records_since(records: Iterable[Telemetry], since_s: float | None) -> list[Telemetry]:
    """The records (oldest first) made after ``since_s`` (bench time, s); all when None."""
    if since_s is None:
        return list(records)
    return [t for t in records if t.t_s > since_s]


class Console:
    """A bench + servo loop running in the background.

    Use :meth:`start` / :meth:`stop` (or a ``with`` block); commands are methods that run in
    the loop thread and return JSON-ready dicts.

    Parameters
    ----------
    options : start-up options.
    bench : the opened, calibrated bench (:func:`servo.assemble.open_bench`); default the
        simulated Table II bench (:func:`servo.assemble.sim_bench`). The console closes it
        in :meth:`stop`.
    """

    def __init__(self, options: ConsoleOptions | None = None, *,
                 bench: OpenedBench | None = None) -> None:
        self.options = opts = options or ConsoleOptions()
        self.opened = bench if bench is not None else sim_bench()
        if self.opened.calibration is None:
            raise ValueError("bench: the console needs a calibrated bench (open it with "
                             "calibrated=True)")
        self.bench = self.opened.bench
        self.calibration: Calibration = self.opened.calibration
        self.safety = SafetyConfig(overrun_s=opts.overrun_s,
                                   fire_tolerance_px=opts.fire_tolerance_px,
                                   stale_frame_s=self.opened.spec.cameras.stale_frame_ms * 1e-3)
        self.health = CalibrationHealth(
            self.calibration, limit_px=self.opened.spec.calibration.health_limit_px)
        self._health_ok = True
        self.dose: DoseTracker | None = None
        self.dose_problem: str | None = None
        self._dose_writer: threading.Thread | None = None
        spot = SpotModel(opts.power_w, opts.spot_diameter_mm, opts.spot_profile)
        if self.calibration.stereo is not None:
            self.dose = DoseTracker(self.calibration.stereo, spot,
                                    max_fluence_j_cm2=opts.max_fluence_j_cm2)
        else:
            self.dose_problem = ("the calibration has no metric stereo (written before it "
                                 "existed, or one camera): no dose is counted; recalibrate "
                                 f"with python -m servo.calibrate --bench {self.opened.path}")
            if opts.max_fluence_j_cm2 is not None:
                raise ValueError(f"max_fluence_j_cm2: {self.dose_problem}")
        self.loop = ServoLoop(self.bench, calibration=self.calibration,
                              config=LoopConfig(mode=opts.mode, period_s=opts.period_s,
                                                learn_background=self._learns(opts)),
                              safety=self.safety, clock=time.monotonic, health=self.health,
                              dose=self.dose, tracking=self._tissue_tracker(opts))
        self.recorder: SessionRecorder | None = None
        self.images: ImageRecorder | None = None
        self._seen_laser = self.loop.laser
        self._seen_faults: tuple[str, ...] = ()
        self._seen_anchor_lost: str | None = None
        self._truth_st: dict[int, np.ndarray] = {}  # id(goal) -> clicked tissue point (sim)
        self.size_px = {c: self.bench.cameras.image_size_px(c)
                        for c in self.bench.cameras.camera_names}
        self.planner = TargetPlanner(
            self.calibration, image_size_px=self.size_px, kinematics=self.loop.kinematics,
            angle_limit_rad=self.bench.driver.angle_limit_rad,
            zone_violation=self.loop.zone_violation,
            options=PlanningOptions(**{f.name: getattr(opts, f.name)
                                       for f in fields(PlanningOptions)}),
            path_limits=self._path_limits())
        self._commands: SimpleQueue[tuple[Callable[[], Any], Future]] = SimpleQueue()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        n_hist = int(opts.history_s / opts.period_s)
        self._history: deque[Telemetry] = deque(maxlen=n_hist)
        self._last: Telemetry | None = None
        self._frames: dict[str, np.ndarray] = {}
        self._stamps: dict[str, float] = {}  # the frames' exposure times (bench clock)
        self.jpeg = JpegEncoder(self._stamped_frames, fps=opts.camera_fps,
                                quality=opts.jpeg_quality)
        self._loop_rate = RateMeter(0.5)
        self.overruns = 0
        self.max_late_s = 0.0
        self._snap: dict | None = None
        self._warnings: deque[tuple[float, str]] = deque(maxlen=16)
        self.heartbeats = HeartbeatMonitor()  # gaps between heartbeats reaching the server
        # Called by the loop thread after every step (app.loop_process: the liveness word
        # and the laser watchdog the web process reads).
        self.step_hook: Callable[[], None] | None = None
        # Called by the loop thread with each record once it is in the history, before the
        # step's commands are answered (app.loop_process streams the records with it).
        self.record_hook: Callable[[Telemetry], None] | None = None

    def _path_limits(self) -> MirrorLimits:
        """The spot's speed and acceleration limits on paths, in the left (lead) image, from
        the mirror driver's rate limits and the calibration's image scale."""
        left = self.calibration.cameras["left"]
        gain = image_gain_px_per_rad(left.K, left.c_R_m, self.loop.kinematics)
        return MirrorLimits.from_driver(self.bench.driver, gain,
                                        period_s=self.options.period_s)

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
                        "bench_file": self.opened.spec.model_dump(mode="json"),
                        "bench_path": str(self.opened.path)},
                calibration=self.calibration.to_json(),
                meta={"bench": self.bench.name, "python": sys.version.split()[0],
                      "image_size_px": {c: list(wh) for c, wh in self.size_px.items()}})
            if self.options.images:
                self._start_images()
        # Python switches threads every 5 ms by default: make the GIL change hands more
        # often so the 2 ms loop is not kept waiting behind a request thread.
        sys.setswitchinterval(0.0005)
        gc.freeze()  # start-up objects (bench, calibration, textures) leave the GC's scans
        self._step_once(0.0)  # frames and a snapshot exist before the first request
        t = threading.Thread(target=self._run_loop, name="servo-loop", daemon=True)
        t.start()
        self._threads.append(t)
        self.jpeg.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.jpeg.stop()
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads.clear()
        self.loop.interlock.disarm()
        self.bench.driver.hold()
        try:
            self.bench.close()  # laser off, mirror held and released, cameras closed
        except Exception:
            log.exception("closing the bench failed")
        if self.loop.tracking is not None:
            self.loop.tracking.close()
        if self.images is not None:
            self.images.stop()
        if self.recorder is not None and self.dose is not None and self.dose.emitting_s > 0:
            self.wait_dose_map()
            self._dose_map_writer(self.dose.summary())()  # the final map, whatever was skipped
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

    def _start_images(self) -> None:
        """Camera images into the session (:mod:`servo.imagestore`), fed from the frames
        and the record the loop publishes. When they cannot be written (disk full), the
        laser goes to standby and cannot be armed: an unrecorded treatment is not allowed."""
        opts, rec = self.options, self.recorder
        assert rec is not None and rec.session_id is not None

        def failed(message: str) -> None:
            self._warn(message)
            rec.event("recording", "images_failed", message)
            try:
                self.submit(self.loop.disarm)
            except Exception:  # stopping: the bench is closed anyway
                log.exception("disarming after the recording failed")

        self.images = ImageRecorder(
            rec.path, rec.session_id, lambda: (self.latest_frames(), self.last_telemetry()),
            fps=opts.image_fps, every_n=opts.image_every_n, codec=opts.image_codec,
            segment_s=opts.image_segment_s,
            max_bytes=None if opts.max_sessions_gb is None else int(opts.max_sessions_gb * 1e9),
            on_failure=failed).start()

    def recording_problem(self) -> str | None:
        """Why the session cannot be recorded now (None when it can, or is not recorded)."""
        if self.images is not None and self.images.error is not None:
            return self.images.error
        if self.recorder is not None and self.recorder.write_failing:
            return f"session recording is failing ({self.recorder.last_error})"
        return None

    def __enter__(self) -> Console:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def rig(self):
        """The bench's geometry (:class:`servo.sim.rig.Rig`; None for hardware benches)."""
        return self.opened.rig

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
            self._stamps = {c: f.stamp_s for c, f in self.loop.last_grab.items()}
        if self.record_hook is not None:
            self.record_hook(tel)
        if self.health.ok != self._health_ok:
            self._health_ok = self.health.ok
            self._warn(self.calibration_hint() if not self._health_ok else self.health.message)
            if self.recorder is not None:
                self.recorder.event("calibration", "drifted" if not self._health_ok else "ok",
                                    self.health.message, t_s=tel.t_s)
        lost = self.loop.anchor_problem
        if lost != self._seen_anchor_lost:
            if lost is None:
                self._warn("tissue tracking found again")
            if self.recorder is not None:
                self.recorder.event("tracking", "lost" if lost else "found", lost or "",
                                    t_s=tel.t_s)
            self._seen_anchor_lost = lost
        if tel.event == "spot_lost":
            self._warn("spot lost: mirror held")
        elif tel.event == "heartbeat_lost":
            self._warn("operator presence lost: laser standby" + (
                "" if self.loop.enabled else ", servo stopped"))
        elif tel.event == "overrun":
            self._warn(f"servo loop late ({self.loop.last_overrun}): mirror held one step")
        self._record(tel)
        return tel

    def _learns(self, opts: ConsoleOptions) -> bool:
        if opts.learn_background not in ("auto", "on", "off"):
            raise ValueError(f"learn_background must be 'auto', 'on' or 'off', got "
                             f"{opts.learn_background!r}")
        sim = self.opened.sim
        # Moving tissue slides under the spot between the frames it was learned from.
        return opts.learn_background == "on" or (
            opts.learn_background == "auto" and sim is not None and not sim.tissue_moves)

    def _tissue_tracker(self, opts: ConsoleOptions) -> TissueTracker | None:
        if opts.tissue_tracking not in ("auto", "on", "off"):
            raise ValueError(f"tissue_tracking must be 'auto', 'on' or 'off', got "
                             f"{opts.tissue_tracking!r}")
        sim = self.opened.sim
        on = opts.tissue_tracking == "on" or (
            opts.tissue_tracking == "auto" and sim is not None and sim.tissue_moves)
        cams = tuple(c for c in ("left", "right") if c in self.bench.cameras.camera_names)
        # A real bench: its own thread, the loop steps on while a frame pair is tracked
        # (2-3 ms). The simulated bench's clock moves only with the loop's steps, so a
        # thread running in wall time falls behind it under load (60-400 ms of bench time
        # seen in CI): there the loop tracks each frame itself, as it renders it.
        simulated = sim is not None and self.bench is sim
        return TissueTracker(cams, threaded=not simulated,
                             F_left_right=self.calibration.F_left_right) if on else None

    def _loop_snapshot(self, faults: list[dict] | None = None) -> dict:
        loop = self.loop
        return {"pending_goals": loop.pending_goals, "enabled": loop.enabled,
                "fire_conditions": loop.interlock.conditions.to_json(),
                "faults": faults if faults is not None else [f.to_json() for f in loop.faults],
                "anchors": [a.to_json() for a in loop.anchors()],
                "truth": self._truth_inputs()}

    def _record(self, tel: Telemetry) -> None:
        """Telemetry to the recorder (queued), and the laser/fault transitions as events."""
        rec = self.recorder
        if tel.laser != self._seen_laser:
            if rec is not None:
                rec.event("laser", tel.laser, f"{self._seen_laser} -> {tel.laser}", t_s=tel.t_s)
                if self._seen_laser == "emitting" and self.dose is not None:
                    # The dose so far, at the end of each stroke (servo.report shows it).
                    summary = self.dose.summary()
                    rec.event("dose", "stroke", json.dumps(summary), t_s=tel.t_s)
                    self._save_dose_map(summary)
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
                self._fail_safe(f"servo loop step failed: {exc!r}")
            finally:
                for fut, ok, value in answers:
                    (fut.set_result if ok else fut.set_exception)(value)
            now = time.perf_counter()
            self._loop_rate.tick(now)
            if self.step_hook is not None:
                self.step_hook()
            next_t += period
            delay = next_t - now
            if delay > 0:
                time.sleep(delay)
            elif delay < -10 * period:  # fell behind: do not try to catch up in a burst
                self.overruns += 1
                next_t = now

    def _fail_safe(self, message: str) -> None:
        """Latch ``internal_error`` and make sure, whatever else raises, that the laser is
        off and the mirror asked to hold; never raises (the loop thread must survive)."""
        for action in (lambda: self.loop.trip("internal_error", message),
                       lambda: self.bench.treatment.set_emission(False),
                       self.bench.driver.hold):
            try:
                action()
            except Exception:
                log.exception("fail-safe action failed")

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

    # -- access from other threads -------------------------------------------------------------
    @property
    def loop_hz(self) -> float:
        return self._loop_rate.hz

    @property
    def fps(self) -> float:
        return self.jpeg.hz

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
        return self.jpeg.latest(camera)

    def wait_jpeg(self, camera: str, after_seq: int, timeout_s: float = 1.0
                  ) -> tuple[int, bytes | None]:
        """Block until a frame newer than ``after_seq`` (for MJPEG streams)."""
        return self.jpeg.wait(camera, after_seq, timeout_s)

    def latest_frames(self) -> dict[str, np.ndarray]:
        with self._lock:
            return dict(self._frames)

    def _stamped_frames(self) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        """The latest frames and their exposure times, taken together (for the streams)."""
        with self._lock:
            return dict(self._frames), dict(self._stamps)

    def history(self, since_s: float | None = None) -> list[Telemetry]:
        with self._lock:
            return records_since(self._history, since_s)

    def last_telemetry(self) -> Telemetry | None:
        with self._lock:
            return self._last

    def live_status(self) -> dict:
        """What the page's telemetry message adds to the last record (JSON-ready): rates,
        warnings, goals, law, faults, fire conditions, zones, cameras, calibration, dose."""
        loop = self.loop
        return {"loop_hz": round(self.loop_hz, 1), "fps": round(self.fps, 1),
                "warnings": self.warnings(), "pending_goals": loop.pending_goals,
                "law": loop.config.law, "gain": loop.config.gain,
                "fault_list": [f.to_json() for f in loop.faults],
                "fire_conditions": loop.interlock.conditions.to_json(),
                "zones": loop.zones.to_json(), "cameras": self.camera_health(),
                "calibration_health": self.calibration_health(),
                "dose": self.dose_summary(), "moving_path": self.moving_path()}

    def moving_path(self) -> dict | None:
        """The path being followed (or next, after the move to its start) where the tissue
        has carried it (per camera, pixels to 0.1 px), when it is anchored to moving
        tissue; None otherwise (the page then draws the path as planned)."""
        for goal in self.loop.goals():
            path, anchored = unwrap_goal(goal)
            if anchored is not None and isinstance(path, PathGoal):
                now = anchored.map_pixels(path.paths)
                return {c: np.round(p, 1).tolist() for c, p in now.items()}
        return None

    def heartbeat_summary(self, since_s: float | None = None) -> dict:
        """Gaps between the heartbeats that reached the console (``GET /api/presence``)."""
        return self.heartbeats.summary(since_s=since_s)

    @property
    def session_id(self) -> int | None:
        """The recorded session's id (None when not recording)."""
        return None if self.recorder is None else self.recorder.session_id

    def flush_recording(self, timeout_s: float = 2.0) -> None:
        """Let the recorder write what it queued (before a session is read)."""
        if self.recorder is not None:
            self.recorder.flush(timeout_s=timeout_s)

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
        if not self.health.ok:  # stays shown while it lasts
            out.insert(0, self.calibration_hint())
        lost = self.loop.anchor_problem
        if lost is not None:  # as long as it lasts
            out.insert(0, f"{lost}: the laser cannot emit; place it again")
        dose = self.dose
        anchor = dose.anchor if dose is not None else None
        if anchor is not None and not anchor.ok:  # the map's tissue, as long as it is lost
            out.insert(0, f"{anchor.reason}: the dose is not mapped" + (
                ", and under the fluence limit the laser cannot emit"
                if dose.map.max_fluence_j_cm2 is not None else ""))
        problem = self.recording_problem()
        if problem is not None:
            out.insert(0, problem + ": laser cannot be armed")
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
            "tissue_tracking": self.loop.tracking is not None,
            "learn_background": self.loop.learns_background,
            "anchors": snap["anchors"],
            "presence": self.heartbeats.summary(),
            "cameras": self.camera_health(),
            "calibration_health": self.calibration_health(),
            "dose": self.dose_summary(),
            "recording": None if self.recorder is None else {
                "session": self.recorder.session_id, "dropped": self.recorder.dropped,
                "images": None if self.images is None else self.images.status(),
                "problem": self.recording_problem()},
            **({"truth": self._truth_json(snap["truth"])} if self.opened.sim is not None
               and self.opened.bench is self.opened.sim else {}),
        }

    # -- dose -------------------------------------------------------------------------------
    def dose_summary(self) -> dict:
        """Totals of :class:`servo.dose.DoseTracker` (``available`` false, with the reason,
        when the calibration has no lengths)."""
        if self.dose is None:
            return {"available": False, "problem": self.dose_problem}
        out = self.dose.summary()
        out["available"] = True
        if out["limit_reached"]:
            out["problem"] = (f"fluence limit {out['max_fluence_j_cm2']:g} J/cm^2 reached "
                              "at the spot: no emission there (move on, or raise the limit)")
        elif out["unplaced"]:
            why = (out["fixed_to_tissue"] or {}).get("reason") or "the spot is not seen"
            out["problem"] = (f"the spot cannot be placed on the dose map ({why}): no "
                              "emission while a fluence limit is set")
        return out

    def _dose_map_writer(self, summary: dict) -> Callable[[], None]:
        """What writes the map as it is now beside the session's images (``dose.npz``, for
        the report's heat map): copied here (0.1 ms), compressed when called."""
        m = self.dose.map
        path = imagestore.session_dir(self.options.db_path, self.recorder.session_id) / \
            "dose.npz"
        F, origin = m.fluence_j_cm2.copy(), m.origin.copy()

        def write() -> None:
            try:
                save_fluence(path, F, origin_mm=origin, cell_mm=m.cell_mm, summary=summary)
            except OSError as exc:
                self._warn(f"dose map not saved: {exc}")
                log.warning("dose map not saved: %s", exc)

        return write

    def _save_dose_map(self, summary: dict) -> None:
        """The map written in a thread of its own (at each stroke's end)."""
        write = self._dose_map_writer(summary)
        with self._lock:
            if self._dose_writer is not None and self._dose_writer.is_alive():
                return  # one at a time; the next stroke's end writes the newer map
            self._dose_writer = threading.Thread(target=write, name="dose-map", daemon=True)
            self._dose_writer.start()

    def wait_dose_map(self, timeout_s: float = 5.0) -> None:
        """Until the dose map of the last stroke is on disk (the report reads it)."""
        w = self._dose_writer
        if w is not None:
            w.join(timeout=timeout_s)

    def _dose_or_409(self) -> DoseTracker:
        if self.dose is None:
            raise CommandError(409, f"no dose: {self.dose_problem}")
        return self.dose

    def dose_map(self, *, stride: int = 4) -> dict:
        """The fluence grid (``GET /api/dose``), read outside the loop thread (a copy: the
        loop adds to a few cells per period; a half-added period only delays a display)."""
        dose = self._dose_or_409()
        out = self.dose_summary()
        out["grid"] = dose.map.to_json(stride=stride)
        return out

    def dose_overlay_png(self, camera: str) -> bytes:
        """The fluence as a heat map over ``camera``'s image: PNG, RGBA, the image's size."""
        dose = self._dose_or_409()
        if camera not in self.size_px:
            raise CommandError(404, f"no camera {camera!r}")
        rgba = fluence_overlay_rgba(dose, camera, self.size_px[camera])
        ok, png = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
        if not ok:
            raise CommandError(500, "the dose overlay could not be encoded")
        return png.tobytes()

    def set_dose(self, changes: dict[str, Any]) -> dict:
        """``PATCH /api/dose``: power, diameter, profile, limit (``None`` removes it). Checked
        whole before anything changes."""
        dose = self._dose_or_409()
        for key in ("power_w", "spot_diameter_mm", "profile"):
            if key in changes and changes[key] is None:
                raise CommandError(422, f"{key} cannot be null (leave it out to keep it)")

        def run() -> dict:
            spot = dose.spot
            try:
                new = SpotModel(changes.get("power_w", spot.power_w),
                                changes.get("spot_diameter_mm", spot.diameter_mm),
                                changes.get("profile", spot.profile))
                limit = changes.get("max_fluence_j_cm2", dose.map.max_fluence_j_cm2)
                dose.set_limit(limit)
            except ValueError as exc:
                raise CommandError(422, str(exc)) from exc
            dose.set_spot(new)
            return self.dose_summary()

        return self.submit(run)

    def clear_dose(self) -> dict:
        """``DELETE /api/dose``: zero the map (a new treatment area)."""
        dose = self._dose_or_409()

        def run() -> dict:
            dose.clear()
            return self.dose_summary()

        return self.submit(run)

    def calibration_hint(self) -> str:
        """What the surgeon reads when the calibration drifted: the reason and the fix."""
        return (f"{self.health.message}: python -m servo.calibrate --bench "
                f"{self.opened.path}, then restart the console")

    def calibration_health(self) -> dict:
        """The runtime calibration check (:class:`servo.calhealth.CalibrationHealth`)."""
        d = self.health.to_json()
        d["hint"] = None if self.health.ok else self.calibration_hint()
        return d

    def camera_health(self) -> dict:
        """Per camera: frames, dropped and late frames, last pair skew, frame age (ms), and
        the last spot's exposure (``spot``: saturation, contrast, advice; see
        :meth:`servo.loop.ServoLoop.spot_exposure`)."""
        ages = self.loop.frame_ages_s
        exposure = self.loop.spot_exposure()
        out = {}
        for c, st in self.bench.cameras.stats().items():
            d = st.to_json()
            age = ages.get(c)
            d["age_ms"] = None if age is None else round(age * 1e3, 1)
            d["spot"] = exposure.get(c)
            out[c] = d
        return out

    def safety_json(self) -> dict:
        """The interlock and fault thresholds in force (for /api/info and the recording)."""
        s = self.safety
        return {"heartbeat_timeout_s": s.heartbeat_timeout_s,
                "fire_tolerance_px": s.fire_tolerance_px, "lost_frames": s.lost_frames,
                "stale_frame_s": s.stale_frame_s, "overrun_s": s.overrun_s}

    # -- commands (planned in the caller's thread, installed in the loop thread) -----------
    @contextmanager
    def _planning(self) -> Iterator[None]:
        """A :class:`servo.planning.PlanningError` as the command's HTTP answer (invalid:
        422, refused: 409)."""
        try:
            yield
        except PlanningError as exc:
            raise CommandError(422 if exc.kind == "invalid" else 409, exc.reason) from exc

    @staticmethod
    def _targets_json(pixels: dict[str, np.ndarray]) -> dict:
        return {c: {"u": float(p[0]), "v": float(p[1])} for c, p in pixels.items()}

    def _install(self, mode: str, goals: list[Goal], shown_s: float | None = None) -> None:
        """In the loop thread: replace the goals (fails if the mode changed meanwhile).
        ``shown_s``: the exposure time of the frame the page showed when they were drawn
        (on moving tissue they are anchored there)."""
        if self.loop.config.mode != mode:
            raise CommandError(409, "the mode changed while the request was prepared")
        for g in goals:  # all checked (latched faults, zones) before anything is replaced
            self.loop.check_goal(g)
        goals = [self.loop.anchored(g, drawn_s=shown_s) for g in goals]  # to the tissue
        self.loop.clear_goals()
        self._truth_st.clear()
        for g in goals:
            self._note_truth(g, shown_s)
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
        if correct:
            uv = np.array([u, v], float)
            with self._planning():
                self.planner.check_camera(camera, mode=mode)
                self.planner.check_in_image(camera, uv)
            return self.submit(lambda: self._correct(camera, uv))
        shown_s = self.jpeg.shown_s(camera)  # the frame the page shows (its last JPEG)
        with self._planning():
            pixels, goal = self.planner.plan_target(camera, u, v, self.latest_frames(),
                                                    mode=mode)
        self.submit(lambda: self._install(mode, [goal], shown_s))
        return {"targets": self._targets_json(pixels), "lead": camera}

    def _correct(self, camera: str, uv: np.ndarray) -> dict:
        goal = self.loop.goal
        if self.loop.config.mode != "stereo":
            raise CommandError(409, "corrections apply to the matched target in stereo mode")
        if not isinstance(goal, LeadGoal) or goal.follower != camera:
            raise CommandError(409, f"no matched target in the {camera} image to correct")
        point, anchored = unwrap_goal(goal)
        if not isinstance(point, PointGoal):
            raise CommandError(409, f"no matched target in the {camera} image to correct")
        anchor = None if anchored is None else anchored.anchor
        now = {c: (p if anchor is None else anchor.map(c, p)) for c, p in point.pixels.items()}
        now[camera] = uv
        with self._planning():
            self.planner.check_reachable(now, label="corrected target")
        drawn = dict(point.pixels)
        drawn[camera] = uv if anchor is None else anchor.unmap(camera, uv)
        if anchored is None:
            goal.inner = PointGoal(drawn)
        else:
            anchored.inner = PointGoal(drawn)
        return {"targets": self._targets_json(now), "lead": goal.lead}

    # -- ground truth of the simulated bench (tests, benchmarks) ---------------------------
    def _note_truth(self, goal: Goal, shown_s: float | None = None) -> None:
        """On the simulated bench: the tissue point a point target was clicked on (the lead
        camera's pixel, as drawn on the frame shown at ``shown_s``, default the last), to
        say where it is now (``truth`` in the state)."""
        sim = self.opened.sim
        if sim is None or self.opened.bench is not sim:
            return
        lead = goal.lead if isinstance(goal, LeadGoal) else self.loop.config.cameras[0]
        inner = unwrap_goal(goal)[0]
        if isinstance(inner, PointGoal):
            # The point shown in the frame the goal was anchored in.
            frame = self.loop.last_grab.get(lead)
            t = shown_s if shown_s is not None else (None if frame is None else frame.stamp_s)
            st = sim.tissue_point(lead, inner.pixels[lead], time_s=t)
            if st is not None:
                self._truth_st[id(goal)] = st

    def _truth_inputs(self) -> tuple | None:
        """In the loop thread, per step: what the ground truth of this instant depends on
        (the mirror's angles, the bench's time, the goal's clicked tissue point); the
        tracing itself is left to whoever reads the state (:meth:`_truth_json`)."""
        sim = self.opened.sim
        if sim is None or self.opened.bench is not sim:
            return None
        goal = self.loop.goal
        st = None if goal is None else self._truth_st.get(id(goal))
        return sim.driver.angles_rad.copy(), sim.time_s, st, sim.laser_on

    def _truth_json(self, inputs: tuple | None) -> dict | None:
        """``{target_mm, spot_mm}`` (world frame, mm) on the simulated bench, else None: the
        beam traced at the snapshot's angles on the tissue at the snapshot's time."""
        if inputs is None:
            return None
        angles, t_s, st, beam_on = inputs
        sim = self.opened.sim
        rig = sim.rig_at(t_s)
        trace = rig.trace_beam(rig.steering.beam_direction(angles))
        spot = trace.spot_mm if beam_on and trace.outcome == "hit" else None
        return {"target_mm": None if st is None else sim.tissue_point_mm(st, time_s=t_s).tolist(),
                "spot_mm": None if spot is None else np.asarray(spot, float).tolist()}

    def set_targets(self, camera: str, points: Sequence[Sequence[float]]) -> dict:
        """Targets visited in order (each when the one before is reached); all-or-nothing."""
        mode = self.loop.config.mode
        shown_s = self.jpeg.shown_s(camera)
        with self._planning():
            resolved, goals = self.planner.plan_targets(camera, points, self.latest_frames(),
                                                        mode=mode)
        self.submit(lambda: self._install(mode, goals, shown_s))
        return {"targets": [self._targets_json(px) for px in resolved], "lead": camera}

    def plan_path(self, camera: str, points: Sequence[Sequence[float]], speed_px_s: float
                  ) -> tuple[dict[str, np.ndarray], float]:
        """Resample (every ``path_step_px``), check and match a drawn path; no side effect."""
        with self._planning():
            return self.planner.plan_path(camera, points, speed_px_s, self.latest_frames(),
                                          mode=self.loop.config.mode)

    def set_path(self, camera: str, points: Sequence[Sequence[float]], *,
                 speed_px_s: float | None = None, speed_mm_s: float | None = None,
                 preview: bool = False) -> dict:
        """Follow a drawn path at constant spot speed (first moves to its start): in px/s
        in the image, or in mm/s on the tissue (each segment at its own px/mm)."""
        with self._planning():
            speed = self.planner.speed_px_s(
                speed_px_s=speed_px_s, speed_mm_s=speed_mm_s, camera=camera,
                at_px=points[0] if len(points) else None)
        return self._follow(camera, points, float(speed), preview=preview,
                            speed_mm_s=speed_mm_s)

    def set_pattern(self, camera: str, *, preview: bool = False, **pattern: Any) -> dict:
        """Scan a pattern (``kind``, ``center``, ``size_px | size_mm``, ``angle_deg``,
        ``spacing_px``, ``passes``, ``sweep_deg``, ``polygon``, ``speed_px_s |
        speed_mm_s``; :meth:`servo.planning.TargetPlanner.pattern_polyline`), followed like
        a drawn path: refused whole if any part crosses a no-fire zone or leaves what the
        cameras see and the beam reaches."""
        with self._planning():
            self.planner.check_camera(camera, mode=self.loop.config.mode)
            points, speed = self.planner.pattern_polyline(camera=camera, **pattern)
        out = self._follow(camera, points, speed, preview=preview,
                           speed_mm_s=pattern.get("speed_mm_s"))
        out["pattern"] = pattern["kind"]
        return out

    def _follow(self, camera: str, points: Sequence[Sequence[float]], speed_px_s: float, *,
                preview: bool, speed_mm_s: float | None = None) -> dict:
        mode = self.loop.config.mode
        shown_s = self.jpeg.shown_s(camera)  # drawn on the frame the page shows
        paths, spd = self.plan_path(camera, points, speed_px_s)
        with self._planning():
            # Tissue coordinates once, for both the mm/s goal and the answer's length_mm.
            mm = self.planner.tissue_mm(paths, lead=camera)
            goals = self.planner.path_goals(camera, paths, spd, mode=mode,
                                            speed_mm_s=speed_mm_s, tissue_mm=mm)
        path = goals[-1].inner if isinstance(goals[-1], LeadGoal) else goals[-1]
        # The duration of the speed profile: slower than length / speed at corners and ends.
        out = {"camera": camera, "speed_px_s": path.speed_px_s, "speed_mm_s": speed_mm_s,
               "length_px": path.length_px,
               "length_mm": None if mm is None else round(float(np.sum(np.linalg.norm(
                   np.diff(mm, axis=0), axis=1))), 4),
               "duration_s": path.duration_s, "preview": preview,
               "paths": {c: p.round(3).tolist() for c, p in paths.items()}}
        if preview:
            return out
        self.submit(lambda: self._install(mode, goals, shown_s))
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
        problem = self.recording_problem()
        if problem is not None:
            raise CommandError(409, f"cannot arm: {problem}")
        return self.submit(lambda: {"laser": self.loop.arm()})

    def disarm(self) -> dict:
        return self.submit(lambda: {"laser": self.loop.disarm()})

    def heartbeat(self, fire: bool, *, received_s: float | None = None) -> dict:
        """Operator presence. ``received_s``: when it reached the server (``time.monotonic``,
        the loop's clock here; now if None): the gap statistics and the presence timeout run
        from its arrival, not from when the queue behind it let it through."""
        self.heartbeats.beat(at_s=received_s)

        def run() -> dict:
            self.loop.heartbeat(fire, received_s=received_s)
            return {"laser": self.loop.laser, "fire": fire}
        return self.submit(run)

    def release_presence(self) -> None:
        """The operator's client went away: end presence now (laser STANDBY within one
        period; motion started under it stops), without waiting for the timeout."""
        def run() -> None:
            self.loop.interlock.release_presence()
        self.heartbeats.restart()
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
        with self._planning():
            self.planner.check_camera(camera, mode=self.loop.config.mode)
            pts = self.planner.validate_points(camera, points, what="zone vertex")
        shown_s = self.jpeg.shown_s(camera)  # drawn on the frame the page shows

        def run() -> dict:
            try:
                return self.loop.add_zone(camera, pts, drawn_s=shown_s).to_json()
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
