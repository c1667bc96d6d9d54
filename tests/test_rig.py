"""Bench model: ray tracing, apertures, visibility, and the virtual scene (eqs. 15-18)
checked against independent ray casts."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from servo.geometry import reflect_points, rotation_about_axis
from servo.sim.rig import AuxMirror, table2_rig
from servo.sim.surfaces import PlanarPatch, SphericalCap


def _reflect(d, n):
    return d - 2.0 * (d @ n) * n


def _cast_from_pixel(rig, cam_name, uv):
    """Independent ray cast: pixel -> camera ray -> law of reflection at the auxiliary
    mirror -> first tissue hit (brute-force marching, no closed forms of the code)."""
    cam = rig.cameras[cam_name]
    d = cam.w_T_c[:3, :3] @ np.linalg.inv(cam.K) @ np.array([uv[0], uv[1], 1.0])
    d /= np.linalg.norm(d)
    c = cam.centre_mm
    n = rig.aux.normal
    t = (rig.aux.d_mm - c @ n) / (d @ n)
    P = c + t * d
    d2 = _reflect(d, n)
    # March along the reflected ray and bisect on the sign of the tissue's implicit function.
    surf = rig.tissue

    def f(X):
        if isinstance(surf, SphericalCap):
            return np.linalg.norm(X - surf.sphere_centre_mm) - surf.radius_mm
        return (X - surf.frame.centre_mm) @ surf.frame.normal

    s = np.linspace(0.0, 80.0, 8001)
    vals = np.array([f(P + si * d2) for si in s])
    k = int(np.argmax(np.sign(vals[:-1]) != np.sign(vals[1:])))
    lo, hi = s[k], s[k + 1]
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if np.sign(f(P + mid * d2)) == np.sign(vals[k]):
            lo = mid
        else:
            hi = mid
    return P + 0.5 * (lo + hi) * d2


@pytest.mark.parametrize("surface", ["plane", "sphere"])
def test_virtual_scene_gives_the_same_image_points_as_ray_tracing(surface, rng):
    """Project the virtual spot X_R = D X straight into the camera (eqs. 15, 17); casting a
    real ray back from that pixel through the mirror must land on the real spot X."""
    rig = table2_rig(surface=surface)
    checked = 0
    for _ in range(30):
        q = rng.uniform(-0.06, 0.06, 2)
        trace, views = rig.spot_views(rig.steering.beam_direction(q))
        for cam, v in views.items():
            if not v.visible:
                continue
            X = _cast_from_pixel(rig, cam, v.uv_px)
            np.testing.assert_allclose(X, trace.spot_mm, atol=1e-6)
            checked += 1
    assert checked > 40


def test_virtual_beam_is_straight(rig, rng):
    """The virtual spot lies on the straight beam from the pivot (eq. 18), at the depth of
    the folded path: the mirror drops out of the beam geometry."""
    for _ in range(20):
        m_z = rig.steering.beam_direction(rng.uniform(-0.06, 0.06, 2))
        tr = rig.trace_beam(m_z)
        assert tr.outcome == "hit"
        folded = np.linalg.norm(tr.points_mm[2] - tr.points_mm[1]) + np.linalg.norm(
            tr.points_mm[3] - tr.points_mm[2])
        np.testing.assert_allclose(rig.virtual_spot(m_z, folded), tr.virtual_spot_mm,
                                   atol=1e-9)


def test_beam_obeys_law_of_reflection_at_each_mirror(rig, rng):
    q = rng.uniform(-0.05, 0.05, 2)
    tr = rig.trace_beam(rig.steering.beam_direction(q))
    src, piv, P, X = tr.points_mm
    d_in = (piv - src) / np.linalg.norm(piv - src)
    d1 = (P - piv) / np.linalg.norm(P - piv)
    d2 = (X - P) / np.linalg.norm(X - P)
    np.testing.assert_allclose(_reflect(d_in, rig.steering.w_normal(q)), d1, atol=1e-12)
    np.testing.assert_allclose(_reflect(d1, rig.aux.normal), d2, atol=1e-12)
    assert abs((P - rig.aux.centre_mm) @ rig.aux.normal) < 1e-9


def test_table2_distances(rig):
    assert np.linalg.norm(rig.cameras["left"].centre_mm - rig.cameras["right"].centre_mm) == (
        pytest.approx(5.0))
    tr = rig.trace_beam(np.array([0.0, 0.0, 1.0]))
    assert np.linalg.norm(tr.spot_mm - rig.aux.centre_mm) == pytest.approx(28.0)
    assert rig.aux.centre_mm[2] == pytest.approx(25.0)
    # Fold turned by 30 deg from facing the mirror straight on.
    folded = (tr.spot_mm - rig.aux.centre_mm) / 28.0
    cosang = -folded @ rig.tissue.frame.normal
    assert np.degrees(np.arccos(cosang)) == pytest.approx(30.0)
    assert np.degrees(np.arccos(-rig.aux.normal[2])) == pytest.approx(45.0)


def test_beam_outside_the_aperture_misses_the_aux_mirror():
    rig = table2_rig()
    small = copy.copy(rig)
    small.aux = AuxMirror(rig.aux.centre_mm, rig.aux.normal, rig.aux.axis_s, (1.0, 1.0))
    tr = small.trace_beam(small.steering.beam_direction(np.array([0.06, 0.0])))
    assert tr.outcome == "missed_aux_mirror" and tr.spot_mm is None
    assert small.observe("left", tr).visibility == "no_spot"


def test_beam_past_the_tissue_edge_misses_the_tissue():
    rig = table2_rig()
    tiny = copy.copy(rig)
    f = rig.tissue.frame
    tiny.tissue = PlanarPatch(f.centre_mm, f.normal, f.axis_s, half_size_mm=(1.0, 1.0))
    tr = tiny.trace_beam(tiny.steering.beam_direction(np.array([0.05, 0.05])))
    assert tr.outcome == "missed_tissue"


def test_spot_behind_the_mirror_edge_is_not_visible():
    """The beam still reaches the tissue, but a camera's line of sight passes outside the
    (narrowed) aperture: visibility reports it."""
    rig = table2_rig()
    narrow = copy.copy(rig)
    # The beam leaves from 2.5 mm below the cameras and crosses the mirror ~1.3 mm below its
    # centre line, where the cameras' lines of sight cross it: a strip there passes the beam
    # and blocks the view.
    strip_centre = rig.aux.centre_mm + np.array([0.0, 1.3, 0.0])
    narrow.aux = AuxMirror(strip_centre, rig.aux.normal, rig.aux.axis_s, (9.0, 0.6))
    tr = narrow.trace_beam(np.array([0.0, 0.0, 1.0]))
    assert tr.outcome == "hit"
    views = {c: narrow.observe(c, tr).visibility for c in narrow.cameras}
    assert views == {"left": "outside_aperture", "right": "outside_aperture"}


def test_spot_sizes_differ_between_cameras_and_grow_with_distance(rig):
    _, v = rig.spot_views(np.array([0.0, 0.0, 1.0]))
    size = {c: np.sqrt(np.sqrt(np.linalg.det(s.cov_px2))) for c, s in v.items()}
    assert size["right"] > size["left"] * 1.05
    far = table2_rig(fold_offset_mm=40.0)
    t_near = rig.trace_beam(np.array([0.0, 0.0, 1.0]))
    t_far = far.trace_beam(np.array([0.0, 0.0, 1.0]))
    assert t_far.spot_radius_mm > t_near.spot_radius_mm * 1.2


def test_moving_the_aux_mirror_keeps_the_virtual_scene_consistent(rng):
    """Rotate/shift the auxiliary mirror: the spot moves, but still X_R = D X with the new D
    and the camera sees X_R (eqs. 15-16 hold for any mirror pose)."""
    rig = table2_rig()
    moved = copy.copy(rig)
    n = rotation_about_axis(np.array([1.0, 0.3, 0.0]), np.radians(3)) @ rig.aux.normal
    moved.aux = AuxMirror(rig.aux.centre_mm + [0.5, -0.3, 1.0], n, rig.aux.axis_s)
    tr = moved.trace_beam(moved.steering.beam_direction(np.array([0.01, -0.02])))
    assert tr.outcome == "hit"
    np.testing.assert_allclose(reflect_points(moved.aux.w_D, tr.spot_mm), tr.virtual_spot_mm)
    v = moved.observe("left", tr)
    np.testing.assert_allclose(_cast_from_pixel(moved, "left", v.uv_px), tr.spot_mm, atol=1e-6)


def test_sphere_intersection_matches_brute_force(rng):
    cap = table2_rig(surface="sphere").tissue
    o = cap.frame.centre_mm + 20.0 * cap.frame.normal
    for _ in range(10):
        target = cap.frame.centre_mm + rng.uniform(-5, 5) * cap.frame.axis_s + rng.uniform(
            -5, 5) * cap.frame.axis_t
        d = target - o
        t = cap.intersect(o, d)[0]
        X = o + t * d
        assert abs(np.linalg.norm(X - cap.sphere_centre_mm) - cap.radius_mm) < 1e-9
        # No earlier crossing of the sphere along the ray.
        ts = np.linspace(0, t * 0.999, 500)
        dist = np.linalg.norm(o + ts[:, None] * d - cap.sphere_centre_mm, axis=1)
        assert np.all(dist > cap.radius_mm)


def test_trace_rejects_bad_direction(rig):
    with pytest.raises(ValueError, match="m_z"):
        rig.trace_beam(np.array([0.0, np.inf, 1.0]))
    with pytest.raises(ValueError, match="m_z"):
        rig.trace_beam(np.zeros(3))
