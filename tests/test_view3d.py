"""Headless tests of the viser bench view (no browser): server, scene updates, click picking."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from types import SimpleNamespace

import httpx
import numpy as np
import pytest
import viser.transforms as vtf

from app.view3d import SCALE, BenchView, click_ray_to_tissue_point
from servo.geometry import reflect_points
from servo.sim.render import RenderConfig, render_background
from servo.sim.rig import Rig, table2_rig

from ._net import port_is_free

ANGLES = [np.array(q) for q in ((0.0, 0.0), (0.02, -0.01), (-0.05, 0.03), (0.2, 0.0))]


@pytest.fixture(scope="module")
def rig() -> Rig:
    return table2_rig()


@pytest.fixture(scope="module")
def frames(rig: Rig) -> dict[str, np.ndarray]:
    return {name: render_background(rig, cam, RenderConfig()) for name, cam in rig.cameras.items()}


@pytest.fixture()
def view(rig: Rig) -> Iterator[BenchView]:
    v = BenchView(rig, port=0)
    try:
        yield v
    finally:
        v.close()


def _beam_polyline(view: BenchView) -> np.ndarray:
    """The displayed beam back as an (N, 3) polyline in mm."""
    seg = np.asarray(view.beam.points, dtype=float)
    np.testing.assert_allclose(seg[1:, 0], seg[:-1, 1], atol=1e-9)  # segments are chained
    return np.vstack([seg[:, 0], seg[-1:, 1]]) / SCALE



def test_server_serves_client_and_close_releases_port(rig: Rig) -> None:
    view = BenchView(rig, port=0)
    port = view.port
    try:
        assert port > 0
        r = httpx.get(f"http://127.0.0.1:{port}/", timeout=10.0)
        assert r.status_code == 200
        assert "<html" in r.text.lower()
    finally:
        view.close()
    view.close()  # idempotent
    deadline = time.monotonic() + 5.0
    while not port_is_free(port) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert port_is_free(port)
    view.update(mirror_rad=np.zeros(2))  # after close: a no-op, not an error


def test_update_moves_mirror_and_beam(view: BenchView, rig: Rig,
                                      frames: dict[str, np.ndarray]) -> None:
    previous = None
    for q in ANGLES:
        view.update(mirror_rad=q, frames=frames, laser="ready",
                    spots={"left": (320.0, 240.0), "right": None})
        wxyz = np.array(view.steering_mirror.wxyz, dtype=float)  # a copy: updated in place
        if previous is not None:
            assert not np.allclose(wxyz, previous)
        previous = wxyz
        # The mirror's z axis is the actuator's live normal.
        R = vtf.SO3(wxyz).as_matrix()
        np.testing.assert_allclose(R[:, 2], rig.steering.w_normal(q), atol=1e-9)
        trace = rig.trace_beam(rig.steering.beam_direction(q))
        # float32 on the wire: ~1e-7 relative on metres.
        np.testing.assert_allclose(_beam_polyline(view), trace.points_mm, atol=1e-4)
        assert view.spot.visible == (trace.outcome == "hit")
        if trace.spot_mm is not None:
            np.testing.assert_allclose(np.asarray(view.spot.position) / SCALE, trace.spot_mm,
                                       atol=1e-4)
    for name in rig.cameras:
        img = view.frustums[name].image
        assert img is not None and img.shape == (120, 160, 3) and img.dtype == np.uint8


def test_frame_thumbnail_is_rgb(view: BenchView, rig: Rig) -> None:
    bgr = np.zeros((480, 640, 3), np.uint8)
    bgr[..., 0] = 255  # pure blue in BGR
    view.update(mirror_rad=np.zeros(2), frames={"left": bgr, "right": bgr})
    img = view.frustums["left"].image
    assert img[..., 2].min() == 255 and img[..., 0].max() == 0


def test_laser_state_styles_beam(view: BenchView) -> None:
    view.update(mirror_rad=np.zeros(2), laser="ready")
    ready_colour = np.asarray(view.beam.colors).copy()
    ready_thickness = view.beam.thickness
    view.update(mirror_rad=np.zeros(2), laser="emitting")
    assert "EMITTING" in view.laser_md.content
    assert view.beam.thickness > ready_thickness
    emitting = np.asarray(view.beam.colors)
    assert emitting[0] > emitting[1] and not np.array_equal(emitting, ready_colour)
    view.update(mirror_rad=np.zeros(2), laser="standby")
    assert "standby" in view.laser_md.content
    colour = np.asarray(view.beam.colors)
    assert colour[1] > colour[0]  # back to a green aiming beam


def test_laser_state_label_beam_and_spot_per_state(view: BenchView) -> None:
    """Each laser state has its own beam colour/thickness, spot colour and labels; the
    default (an old caller passing no ``laser``) is the standby aiming beam."""
    seen = {}
    for laser in ("ready", "emitting", "standby", "emitting", "ready"):
        view.update(mirror_rad=np.array([0.01, -0.01]), laser=laser)
        colour = tuple(int(c) for c in np.asarray(view.beam.colors).reshape(-1)[:3])
        seen.setdefault(laser, (colour, view.beam.thickness))
        assert seen[laser] == (colour, view.beam.thickness), "the same state, the same style"
        assert view.laser_label.text == f"laser: {laser}"
        assert tuple(int(c) for c in np.asarray(view.spot.color).reshape(-1)[:3]) == colour
    (r_c, r_t), (e_c, e_t), (s_c, s_t) = seen["ready"], seen["emitting"], seen["standby"]
    # Aiming beam: green; treatment beam: red and thicker than either aiming style.
    assert r_c[1] > r_c[0] and s_c[1] > s_c[0]
    assert e_c[0] > 200 and e_c[0] > 3 * e_c[1]
    assert e_t > r_t and e_t > s_t
    view.update(mirror_rad=np.array([0.01, -0.01]), laser="emitting")
    assert "EMITTING" in view.laser_md.content
    view.update(mirror_rad=np.array([0.01, -0.01]))  # no laser keyword: standby
    assert view.laser_label.text == "laser: standby"
    assert tuple(int(c) for c in np.asarray(view.beam.colors).reshape(-1)[:3]) == s_c
    assert view.beam.thickness == s_t


def test_view_publisher_passes_the_laser_state(frames: dict[str, np.ndarray]) -> None:
    """app.__main__.ViewPublisher feeds the live laser state (``tel.laser``) to the view."""
    from app.__main__ import ViewPublisher

    calls: list[dict] = []
    got = threading.Event()

    class FakeView:
        def update(self, **kwargs: object) -> None:
            calls.append(kwargs)
            got.set()

    tel = SimpleNamespace(mirror_rad=(0.01, 0.02), spots={"left": (1.0, 2.0)},
                          laser="emitting")
    console = SimpleNamespace(last_telemetry=lambda: tel, latest_frames=lambda: frames)
    pub = ViewPublisher(console, FakeView())  # type: ignore[arg-type]
    pub.start()
    try:
        assert got.wait(5.0), "the publisher never called view.update"
    finally:
        pub.stop()
    assert calls[0]["laser"] == "emitting"
    np.testing.assert_allclose(calls[0]["mirror_rad"], [0.01, 0.02])


def test_virtual_scene_checkbox(view: BenchView, rig: Rig) -> None:
    q = np.array([0.02, 0.01])
    view.update(mirror_rad=q)
    handles = (view.virtual_tissue, view.virtual_beam, view.virtual_spot)
    assert view.virtual_checkbox.value is False
    assert not any(h.visible for h in handles)
    view.virtual_checkbox.value = True  # runs the on_update callback synchronously
    assert all(h.visible for h in handles)
    trace = rig.trace_beam(rig.steering.beam_direction(q))
    np.testing.assert_allclose(np.asarray(view.virtual_spot.position) / SCALE,
                               trace.virtual_spot_mm, atol=1e-4)
    dashes = np.asarray(view.virtual_beam.points, dtype=float) / SCALE
    np.testing.assert_allclose(dashes[0, 0], rig.steering.pivot_mm, atol=1e-4)
    # Every dash lies on the straight virtual beam pivot -> D X (eq. 18).
    axis = trace.virtual_spot_mm - rig.steering.pivot_mm
    rel = dashes.reshape(-1, 3) - rig.steering.pivot_mm
    off_axis = np.linalg.norm(np.cross(rel, axis / np.linalg.norm(axis)), axis=1)
    assert off_axis.max() < 1e-3
    # A beam that misses the aux mirror has no virtual spot: the beam part hides itself.
    view.update(mirror_rad=np.array([0.2, 0.0]))
    assert view.virtual_tissue.visible and not view.virtual_beam.visible
    view.virtual_checkbox.value = False
    assert not any(h.visible for h in handles)


def test_click_ray_hits_known_point(rig: Rig) -> None:
    verts, _ = rig.tissue.sample_grid(7)
    X = verts[17]
    origin_mm = rig.aux.centre_mm + np.array([-3.0, 1.0, -2.0])  # in front of the lit side
    d = X - origin_mm
    got = click_ray_to_tissue_point(rig, origin_mm * SCALE, 7.0 * d, SCALE)
    assert got is not None
    np.testing.assert_allclose(got, X, atol=1e-6)
    # Other scales work the same (the ray parameter does not depend on the scale).
    got_mm = click_ray_to_tissue_point(rig, origin_mm, d, 1.0)
    np.testing.assert_allclose(got_mm, X, atol=1e-6)


def test_click_ray_misses(rig: Rig) -> None:
    origin = rig.aux.centre_mm * SCALE
    assert click_ray_to_tissue_point(rig, origin, np.array([-1.0, 0.0, 0.0])) is None
    assert click_ray_to_tissue_point(rig, origin, np.array([0.0, -1.0, 0.0])) is None
    # From behind the tissue the (single-sided) surface is not picked.
    behind = (rig.tissue.frame.centre_mm - 10.0 * rig.tissue.frame.normal) * SCALE
    assert click_ray_to_tissue_point(rig, behind, rig.tissue.frame.normal) is None
    assert click_ray_to_tissue_point(rig, origin, np.zeros(3)) is None


def test_click_on_virtual_tissue_maps_to_real_point(rig: Rig) -> None:
    verts, _ = rig.tissue.sample_grid(7)
    X = verts[24]
    X_R = reflect_points(rig.aux.w_D, X[None])[0]
    origin_mm = np.array([1.0, -1.0, 0.0])  # near the cameras, looking into the mirror
    got = click_ray_to_tissue_point(rig, origin_mm * SCALE, X_R - origin_mm, SCALE,
                                    virtual=True)
    assert got is not None
    np.testing.assert_allclose(got, X, atol=1e-6)


def test_tissue_click_calls_on_target(rig: Rig) -> None:
    targets: list[np.ndarray] = []
    view = BenchView(rig, port=0, on_target=targets.append)
    try:
        X = rig.tissue.frame.centre_mm
        origin_mm = rig.aux.centre_mm
        event = SimpleNamespace(ray_origin=tuple(origin_mm * SCALE),
                                ray_direction=tuple(X - origin_mm))
        view._on_tissue_click(event)  # what viser's click dispatch calls
        assert len(targets) == 1 and targets[0].shape == (3,)
        np.testing.assert_allclose(targets[0], X, atol=1e-6)
        miss = SimpleNamespace(ray_origin=tuple(origin_mm * SCALE), ray_direction=(-1, 0, 0))
        view._on_tissue_click(miss)
        assert len(targets) == 1
    finally:
        view.close()


def test_update_timing(view: BenchView, rig: Rig, frames: dict[str, np.ndarray],
                       capsys: pytest.CaptureFixture[str]) -> None:
    """Mean update() time, printed (run with -s); no assertion on speed."""
    n = 200
    rng = np.random.default_rng(0)
    angles = rng.uniform(-0.05, 0.05, (n, 2))
    spots = {"left": (320.0, 240.0), "right": (300.0, 250.0)}
    times = {}
    for label, hz in (("geometry + text", None), ("with frames every call", 0.0)):
        view._frame_period_s = np.inf if hz is None else hz
        t = []
        for i in range(n):
            t0 = time.perf_counter()
            view.update(mirror_rad=angles[i], frames=frames, laser="ready", spots=spots)
            t.append(time.perf_counter() - t0)
        times[label] = 1e3 * float(np.mean(t))
    with capsys.disabled():
        print("\nBenchView.update mean ms: "
              + ", ".join(f"{k}: {v:.2f}" for k, v in times.items()))


def test_unknown_laser_state_and_bad_angles(view: BenchView,
                                            caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("WARNING", logger="app.view3d"):
        view.update(mirror_rad=np.zeros(2), laser="fault")
    assert "fault" in caplog.text and "FAULT" in view.laser_md.content
    with pytest.raises(ValueError):
        view.update(mirror_rad=np.array([np.nan, 0.0]))


def test_plain_tissue_without_trimesh(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_trimesh(*_args: object, **_kwargs: object) -> None:
        raise ImportError("trimesh")

    monkeypatch.setattr(BenchView, "_add_textured", staticmethod(no_trimesh))
    view = BenchView(rig, port=0)
    try:
        assert not view.textured
        view.virtual_checkbox.value = True
        assert view.virtual_tissue.visible
    finally:
        view.close()


def test_concurrent_updates_and_toggles(view: BenchView, frames: dict[str, np.ndarray]) -> None:
    errors: list[BaseException] = []

    def publish(seed: int) -> None:
        rng = np.random.default_rng(seed)
        try:
            for _ in range(100):
                view.update(mirror_rad=rng.uniform(-0.05, 0.05, 2), frames=frames,
                            laser=str(rng.choice(["standby", "ready", "emitting"])))
        except BaseException as exc:  # re-raised in the main thread below
            errors.append(exc)

    threads = [threading.Thread(target=publish, args=(s,)) for s in range(2)]
    for t in threads:
        t.start()
    for i in range(50):
        view.virtual_checkbox.value = bool(i % 2)
    for t in threads:
        t.join(timeout=30)
    assert not errors, errors
    assert view.virtual_tissue.visible == view.virtual_checkbox.value


def test_still_scene_sends_nothing_but_the_idle_thumbnails(view: BenchView,
                                                          frames: dict[str, np.ndarray]) -> None:
    """viser renders on demand: a converged spot (sub-pixel detection noise, mirror
    corrections of a few microradians) must not make the browser redraw 20 times a second.
    Motion is still sent at once."""
    rng = np.random.default_rng(3)
    q0 = np.array([0.01, -0.01])
    view.update(mirror_rad=q0, frames=frames, spots={"left": (320.0, 240.0), "right": None})
    before = dict(view.sent)
    t_end = time.monotonic() + 1.5
    n = 0
    while time.monotonic() < t_end:  # 20 Hz, as the console's publisher
        noise = rng.normal(0, 0.05, 2)
        view.update(mirror_rad=q0 + rng.normal(0, 2e-6, 2), frames=frames, laser="ready",
                    spots={"left": (320.0 + noise[0], 240.0 + noise[1]), "right": None})
        n += 1
        time.sleep(0.05)
    assert n >= 20
    assert view.sent["geometry"] == before["geometry"], view.sent
    assert view.sent["frames"] == before["frames"], view.sent  # idle thumbnails: every 10 s
    assert view.sent["text"] - before["text"] <= 4, view.sent  # the read-out at most 2 Hz
    # A real motion goes out at once: the beam, and the thumbnails once the spot moved.
    time.sleep(0.25)
    view.update(mirror_rad=q0 + 1e-3, frames=frames, spots={"left": (330.0, 240.0),
                                                            "right": None})
    assert view.sent["geometry"] == before["geometry"] + 1
    assert view.sent["frames"] == before["frames"] + 1
    R = vtf.SO3(np.array(view.steering_mirror.wxyz, float)).as_matrix()
    np.testing.assert_allclose(R[:, 2], view.rig.steering.w_normal(q0 + 1e-3), atol=1e-9)
