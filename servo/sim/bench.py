"""Simulated bench: rig + mirror driver + cameras, behind the same protocols as hardware.

:class:`SimulatedBench` is a :class:`servo.devices.Bench` (the loop uses only that) and a
:class:`servo.devices.GroundTruth` (:meth:`SimulatedBench.ideal_spots`,
:meth:`SimulatedBench.truth`: for tests, figures and geometry-only runs).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Literal

import numpy as np

from ..calibration import Calibration, calibrate, calibration_angles
from ..detect import SpotDetector
from ..devices import CameraStats, Frame
from .laser import SimulatedTreatmentLaser
from .mirror import DriverConfig, SimulatedMirrorDriver
from .motion import MovingSurface, TissueMotion
from .render import CameraRenderer, MovingTissueRenderer, RenderConfig
from .rig import BeamTrace, Rig, SpotView, table2_rig

__all__ = ["SimulatedBench", "SimulatedCameras"]

_STEEL = (112, 110, 108)  # BGR of an instrument's shaft over the tissue


class SimulatedCameras:
    """The simulated bench's cameras as a :class:`servo.devices.CameraSet` (frames rendered
    at the mirror's present angles; stamps and ages in bench time)."""

    def __init__(self, bench: SimulatedBench) -> None:
        self._bench = bench

    @property
    def camera_names(self) -> list[str]:
        return list(self._bench.rig.cameras)

    def image_size_px(self, camera: str) -> tuple[int, int]:
        cam = self._bench.rig.cameras[camera]
        return (cam.width_px, cam.height_px)

    def intrinsics(self, camera: str) -> np.ndarray:
        return self._bench.rig.cameras[camera].K

    def grab(self) -> dict[str, Frame]:
        return self._bench._grab()

    def frame_ages_s(self) -> dict[str, float]:
        b = self._bench
        return {c: b.time_s - t for c, (t, _) in b._last.items()}

    def stats(self) -> dict[str, CameraStats]:
        return {c: CameraStats(frames=self._bench._seq.get(c, 0)) for c in self.camera_names}

    def close(self) -> None:
        """Nothing to release."""


class SimulatedBench:
    """The paper's Table II bench in simulation.

    Parameters
    ----------
    rig : the geometry (default :func:`servo.sim.rig.table2_rig`).
    render : image formation settings; ``None`` skips rendering (geometry-only runs, where
        :meth:`grab` returns no images and :meth:`ideal_spots` gives exact pixels).
    driver_config : the tip/tilt chain.
    initial_rad : starting mirror angles.
    camera_fps : frames per second of the simulated cameras (bench time). ``None``: a new
        frame at every :meth:`grab` (the paper's simulation: a camera as fast as the loop).
        With a rate, :meth:`grab` between two exposures returns the last frames again (the
        same arrays), as a real camera slower than the loop does; the loop then reuses
        its detection. The console uses this so that the 2 ms loop keeps its period on a
        small machine.
    tissue_motion : physiological motion of the tissue (:mod:`servo.sim.motion`) in bench
        time; ``None``: still (also when the rig's tissue already moves, it keeps its own).
    readout : with a ``camera_fps``, when an exposure's frames are delivered.
        ``"sync"``: rendered in the :meth:`grab` that takes the exposure and returned by
        it. ``"pipelined"``: rendered in a worker thread from the mirror's angles at the
        exposure, and returned by the first :meth:`grab` ``readout_s`` after it (stamped
        with the exposure time), as a real camera hands over a finished frame after its
        readout: the loop thread then only detects, and its steps keep the period
        (rendering the stereo pair took 2-3 ms of a 2 ms step). The console's benches use
        it.
    readout_s : the pipelined readout's latency (bench time, s; less than a frame
        interval). The worker has that long to render the pair. Default 4 ms (two loop
        periods), or half a frame interval for cameras faster than 125 fps.
    """

    def __init__(
        self,
        rig: Rig | None = None,
        *,
        render: RenderConfig | None = RenderConfig(),  # noqa: B008 (frozen dataclass)
        driver_config: DriverConfig | None = None,
        initial_rad: Sequence[float] = (0.0, 0.0),
        surface: Literal["plane", "sphere"] = "plane",
        camera_fps: float | None = None,
        tissue_motion: TissueMotion | None = None,
        readout: Literal["sync", "pipelined"] = "sync",
        readout_s: float | None = None,
    ) -> None:
        if camera_fps is not None and not (np.isfinite(camera_fps) and camera_fps > 0):
            raise ValueError(f"camera_fps must be positive and finite, got {camera_fps!r}")
        if readout not in ("sync", "pipelined"):
            raise ValueError(f"readout must be 'sync' or 'pipelined', got {readout!r}")
        if readout_s is None:
            readout_s = 0.004 if camera_fps is None else min(0.004, 0.5 / camera_fps)
        elif camera_fps is not None and not 0 <= readout_s < 1.0 / camera_fps:
            raise ValueError(f"readout_s must be in [0, 1/camera_fps), got {readout_s!r}")
        self.readout = readout
        self.readout_s = float(readout_s)
        self._exposure = None  # pipelined: (stamp_s, future of {camera: image})
        self.camera_fps = camera_fps
        self._next_exposure_s = 0.0
        self.rig = rig if rig is not None else table2_rig(surface=surface)
        if tissue_motion is not None and tissue_motion.moving:
            self.rig = copy.copy(self.rig)
            rest = self.rig.tissue
            self.rig.tissue = MovingSurface(rest.rest if isinstance(rest, MovingSurface)
                                            else rest, tissue_motion)
        self.driver = SimulatedMirrorDriver(driver_config or DriverConfig(),
                                            tuple(float(a) for a in initial_rad))
        self.render_config = render
        self.time_s = 0.0
        self.renderers: dict[str, CameraRenderer] = {}
        self._make_renderers()
        self.occluded: set[str] = set()  # cameras whose view of the spot is blocked (tests)
        self.frozen: set[str] = set()  # cameras that keep delivering their last frame (tests)
        # Camera -> (H, W) bool: pixels covered by an instrument (flat steel grey; tests of
        # the tissue tracking: texture hidden, the spot itself where it is not covered).
        self.covers: dict[str, np.ndarray] = {}
        self.laser_on = True  # the aiming beam
        self.treatment = SimulatedTreatmentLaser()  # gated by the loop's interlock
        self._last: dict[str, tuple[float, object]] = {}  # camera -> (stamp_s, frame)
        # camera -> (stamp_s, exact spot pixel) on a rendered bench: apart from the frames,
        # so that asking for the ground truth does not replace its cameras' last frames.
        # (Without rendering the exact spots are what the cameras give: in _last.)
        self._last_ideal: dict[str, tuple[float, object]] = {}
        self._seq: dict[str, int] = {}
        self.cameras = SimulatedCameras(self)
        self._dt_s = 0.0  # the last advance (predicts when the next exposure is grabbed)
        self._executor = None
        self._ahead = None  # (bench time, future of {camera: clean frame})
        self.name = "simulated Table II bench"

    @property
    def kinematics(self):
        """The steering mirror's tip/tilt model (:class:`servo.mirror.TipTiltGeometry`)."""
        return self.rig.steering

    # Conveniences for scripts and tests (the loop goes through :attr:`cameras`).
    @property
    def camera_names(self) -> list[str]:
        return self.cameras.camera_names

    def intrinsics(self, camera: str) -> np.ndarray:
        return self.cameras.intrinsics(camera)

    def move_tissue_mm(self, offset_mm: float) -> None:
        """Shift the tissue along its normal by ``offset_mm`` from where it is (a calibration
        target moved to another depth)."""
        self.rig = copy.copy(self.rig)
        self.rig.tissue = self.rig.tissue.shifted(float(offset_mm))
        self._make_renderers()

    def _make_renderers(self) -> None:
        self._ahead = None  # rendered for the renderers replaced here
        if self.readout == "pipelined":  # the next grab renders the new scene at once
            self._exposure = None
            self._last = {}
        self.renderers = {}
        if self.render_config is not None:
            cls = MovingTissueRenderer if self.tissue_moves else CameraRenderer
            self.renderers = {c: cls(self.rig, c, self.render_config) for c in self.rig.cameras}

    # -- the tissue and its motion (ground truth) -------------------------------------------
    @property
    def tissue_moves(self) -> bool:
        return isinstance(self.rig.tissue, MovingSurface)

    @property
    def tissue_motion(self) -> TissueMotion | None:
        return self.rig.tissue.motion if self.tissue_moves else None

    def tissue_point(self, camera: str, uv_px: Sequence[float], *,
                     time_s: float | None = None) -> np.ndarray | None:
        """Material coordinates (2,) mm (:mod:`servo.sim.motion`) of the tissue point seen
        at pixel ``uv_px`` of ``camera`` (through the auxiliary mirror) at ``time_s``
        (default now; a frame's ``stamp_s`` for the point shown in that frame), None where
        the pixel does not see the tissue."""
        cam = self.rig.cameras[camera]
        uv = np.asarray(uv_px, float)
        d = cam.w_T_c[:3, :3] @ np.linalg.inv(cam.K) @ np.array([uv[0], uv[1], 1.0])
        d = d / np.linalg.norm(d)
        t1, inside = self.rig.aux.intersect(cam.centre_mm[None], d[None])
        if not inside[0]:
            return None
        P = cam.centre_mm + t1[0] * d
        n = self.rig.aux.normal
        d2 = d - 2.0 * (d @ n) * n
        tissue = self.rig.tissue
        if time_s is not None and isinstance(tissue, MovingSurface):
            tissue = MovingSurface(tissue.rest, tissue.motion, time_s=time_s)
        t2 = tissue.intersect(P[None], d2[None])[0]
        if not np.isfinite(t2):
            return None
        return tissue.texture_coords(P + t2 * d2)[0]

    def tissue_point_mm(self, st_mm: Sequence[float], *, time_s: float | None = None
                        ) -> np.ndarray:
        """World position (3,) mm at ``time_s`` (default now) of the material point
        ``st_mm`` (2,)."""
        st = np.asarray(st_mm, float)[None]
        tissue = self.rig.tissue
        if isinstance(tissue, MovingSurface):
            return tissue.material2world_mm(st, time_s)[0]
        return MovingSurface(tissue, TissueMotion()).material2world_mm(st)[0]

    def rig_at(self, time_s: float) -> Rig:
        """A copy of the rig with the tissue where it is at ``time_s`` (the rig itself when
        the tissue does not move): for the ground truth of a past instant, from any
        thread."""
        if not self.tissue_moves:
            return self.rig
        rig = copy.copy(self.rig)
        rig.tissue = MovingSurface(self.rig.tissue.rest, self.rig.tissue.motion, time_s=time_s)
        return rig

    def spot_mm(self) -> np.ndarray | None:
        """Where the beam hits the tissue now (3,) mm, None when it misses."""
        trace, _ = self.truth()
        return None if trace.outcome != "hit" else np.asarray(trace.spot_mm, float)

    def m_z(self) -> np.ndarray:
        """Beam direction (3,) in the mirror frame from the driver's measured angles: the
        steering mirror as a virtual camera (eq. 13) needs no sensor beyond the actuator."""
        return self.rig.steering.beam_direction(self.driver.angles_rad)

    def truth(self) -> tuple[BeamTrace, dict[str, SpotView]]:
        """Ground-truth beam trace and spot views at the mirror's actual angles."""
        return self.rig.spot_views(self.rig.steering.beam_direction(self.driver.angles_rad))

    def _fresh(self, camera: str, make, last: dict | None = None):
        """A new frame (or spot) from ``make()``, or the last one again if the camera is
        frozen; stamps it in ``last`` (the frames' by default)."""
        last = self._last if last is None else last
        if camera in self.frozen and camera in last:
            return last[camera][1]
        value = make()
        last[camera] = (self.time_s, value)
        return value

    def ideal_spots(self) -> dict[str, np.ndarray | None]:
        """Exact spot pixels per camera (None when not visible): a perfect detector."""
        _, views = self.truth()
        return {c: self._fresh(c, lambda v=v, c=c: (
            v.uv_px if v.visible and c not in self.occluded and self.laser_on else None),
            self._last_ideal if self.renderers else None) for c, v in views.items()}

    def _new_frame(self, camera: str, image: np.ndarray, stamp_s: float | None = None
                   ) -> Frame:
        """The camera's next frame, stamped ``stamp_s`` (its exposure; default now)."""
        self._seq[camera] = self._seq.get(camera, 0) + 1
        return Frame(image, self.time_s if stamp_s is None else stamp_s, self._seq[camera])

    def _grab(self) -> dict[str, Frame]:
        """One frame per camera at the current mirror position."""
        if not self.renderers:
            return {}
        if self.camera_fps is not None and self.readout == "pipelined" and (
                self._exposure is not None or self._frames_recent()):
            return self._grab_pipelined()
        if self.camera_fps is not None:
            if self.time_s + 1e-9 < self._next_exposure_s and set(self._last) >= set(
                    self.renderers):
                return {c: self._last[c][1] for c in self.renderers}  # no new exposure yet
            self._next_exposure_s = max(self._next_exposure_s + 1.0 / self.camera_fps,
                                        self.time_s)
        _, views = self.truth()
        cleans = self._rendered_ahead()
        out = {}
        for c, r in self.renderers.items():
            show = self.laser_on and c not in self.occluded
            kw = {"clean": cleans[c]} if cleans is not None else {}
            out[c] = self._fresh(c, lambda r=r, c=c, show=show, kw=kw: self._new_frame(
                c, self._covered(c, r.render(views[c] if show else None, **kw))))
        self._render_ahead()
        return out

    def _covered(self, camera: str, image: np.ndarray, covers: dict | None = None
                 ) -> np.ndarray:
        mask = (self.covers if covers is None else covers).get(camera)
        if mask is not None:
            image[mask] = _STEEL
        return image

    def _render_worker(self):
        """The one thread that renders ahead (started at first use)."""
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(1, thread_name_prefix="sim-render")
        return self._executor

    def _frames_recent(self) -> bool:
        """Every camera has a frame from one of the last two exposure periods."""
        return set(self._last) >= set(self.renderers) and all(
            self.time_s - t < 2.0 / self.camera_fps for t, _ in self._last.values())

    def _grab_pipelined(self) -> dict[str, Frame]:
        """``readout="pipelined"``: deliver the exposure taken ``readout_s`` ago or more
        (waiting for its worker if it is not done), then take the next one if it is due.
        (When no grab came for a while, e.g. the first, the exposure is rendered in the
        grab, so that the frames given are not old.)"""
        due = self.time_s + 1e-9 >= self._next_exposure_s
        if self._exposure is not None and (
                due or self.time_s + 1e-9 >= self._exposure[0] + self.readout_s):
            stamp, fut = self._exposure
            self._exposure = None
            for c, image in fut.result().items():
                if c not in self.frozen or c not in self._last:
                    self._last[c] = (stamp, self._new_frame(c, image, stamp))
        if due:
            self._next_exposure_s = max(self._next_exposure_s + 1.0 / self.camera_fps,
                                        self.time_s)
            self._expose_in_worker()
        return {c: self._last[c][1] for c in self.renderers}

    def _expose_in_worker(self) -> None:
        """Hand the exposure of this instant to the render worker: everything it needs is
        taken now (mirror angles, tissue pose, which cameras see the beam, instruments),
        because the loop goes on moving the mirror while it renders."""
        t = self.time_s
        rig = self.rig_at(t)
        m_z = rig.steering.beam_direction(self.driver.angles_rad)
        shown = {c: self.laser_on and c not in self.occluded for c in self.renderers}
        renderers = dict(self.renderers)
        covers = dict(self.covers)
        moving = self.tissue_moves

        def render() -> dict[str, np.ndarray]:
            _, views = rig.spot_views(m_z)
            out = {}
            for c, r in renderers.items():
                kw = {"clean": r.clean_frame(t)} if moving else {}
                out[c] = self._covered(c, r.render(views[c] if shown[c] else None, **kw),
                                       covers)
            return out

        self._exposure = (t, self._render_worker().submit(render))

    # Moving tissue at a camera rate: the next exposure's tissue (2-3 ms per camera) is
    # rendered ahead in a worker thread (OpenCV releases the GIL), so the loop step that
    # grabs it only draws the spot, as a real camera delivers a finished frame.
    def _render_ahead(self) -> None:
        if not (self.tissue_moves and self.camera_fps is not None and self._dt_s > 0):
            return
        # The next exposure is taken at the first step at or after _next_exposure_s.
        k = max(1, int(np.ceil((self._next_exposure_s - self.time_s) / self._dt_s - 1e-6)))
        t = self.time_s + k * self._dt_s
        renderers = dict(self.renderers)
        self._ahead = (t, self._render_worker().submit(
            lambda: {c: r.clean_frame(t) for c, r in renderers.items()}))

    def _rendered_ahead(self) -> dict[str, np.ndarray] | None:
        if self._ahead is None:
            return None
        t, fut = self._ahead
        self._ahead = None
        if abs(t - self.time_s) > 1e-6:  # not the instant it was rendered for
            fut.cancel()
            return None
        return fut.result()

    def advance(self, dt_s: float) -> None:
        self._dt_s = dt_s
        self.driver.advance(dt_s)
        self.treatment.advance(dt_s)
        self.time_s += dt_s
        if self.tissue_moves:
            self.rig.tissue.time_s = self.time_s

    def close(self) -> None:
        """Laser off, mirror held; the renderer's worker thread (moving tissue) stopped."""
        self.treatment.set_emission(False)
        self.driver.hold()
        self._exposure = None
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None

    def settle(self, duration_s: float = 0.05, dt_s: float = 0.002) -> None:
        """Let ``duration_s`` pass, longer if needed (up to 2 s) for the rate-limited mirror
        to reach the last command."""
        for _ in range(int(round(duration_s / dt_s))):
            self.advance(dt_s)
        for _ in range(int(round(2.0 / dt_s))):
            if self.driver.settled():
                break
            self.advance(dt_s)

    # -- weak calibration -------------------------------------------------------------------
    def calibrate(
        self,
        *,
        angles_rad: np.ndarray | None = None,
        target_offsets_mm: Sequence[float] = (-4.0, 0.0, 4.0),
        detector: SpotDetector | None = None,
    ) -> Calibration:
        """Weak calibration on this bench (:func:`servo.calibration.calibrate`): a flat target
        placed where the tissue is, at several depths; spots found by the detector in
        rendered images (or exactly, without rendering)."""
        det = detector or SpotDetector()
        benches: dict[float, SimulatedBench] = {}

        # A moving bench is calibrated on the tissue at rest (a still target where it is).
        rest = self.rig.tissue.rest if self.tissue_moves else self.rig.tissue

        def at_depth(offset: float) -> SimulatedBench:
            if offset not in benches:
                if offset == 0.0 and not self.tissue_moves:
                    benches[offset] = self
                else:
                    rig = copy.copy(self.rig)
                    rig.tissue = rest.shifted(offset)
                    benches[offset] = SimulatedBench(rig, render=self.render_config,
                                                     driver_config=self.driver.config)
            return benches[offset]

        saved = self.driver.command_rad

        def point_and_detect(q: np.ndarray, offset: float):
            b = at_depth(offset)
            b.driver.command_angles(q)
            b.settle()
            if b.renderers:
                frames = b.cameras.grab()
                seen = {}
                for c, frame in frames.items():
                    det.reset()
                    s = det.detect(frame.image)
                    seen[c] = None if s is None else np.array([s.u, s.v])
            else:
                seen = b.ideal_spots()
            return b.m_z(), seen

        cams = {c: self.intrinsics(c) for c in self.camera_names}
        angles = calibration_angles() if angles_rad is None else angles_rad
        cal = calibrate(point_and_detect, cams, angles_rad=angles,
                        target_offsets_mm=target_offsets_mm)
        self.driver.command_angles(saved)
        self.settle()
        return cal
