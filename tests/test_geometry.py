"""Geometry (eqs. 1-9) against independent computations (OpenCV, explicit formulas)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from servo.geometry import (
    bearings2pixels,
    cross_residual,
    pixels2bearings,
    pose_from_rotation_translation,
    reflect_directions,
    reflect_points,
    reflect_pose,
    reflection_matrix,
    rotation_about_axis,
    world2image,
)


def test_reflection_matrix_is_an_involution_with_det_minus_one(rng):
    for _ in range(20):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        d = rng.uniform(-30, 30)
        D = reflection_matrix(n, d)
        np.testing.assert_allclose(D @ D, np.eye(4), atol=1e-12)
        assert np.linalg.det(D[:3, :3]) == pytest.approx(-1.0)


def test_reflected_point_is_the_mirror_image(rng):
    """X_R = D X (eq. 1): the midpoint of X and X_R lies on the plane, X_R - X is along n."""
    n = np.array([1.0, 0.0, -1.0]) / np.sqrt(2)
    d = n @ np.array([0.0, 0.0, 25.0])
    D = reflection_matrix(n, d)
    X = rng.uniform(-20, 40, size=(50, 3))
    XR = reflect_points(D, X)
    mid = 0.5 * (X + XR)
    np.testing.assert_allclose(mid @ n, d, atol=1e-12)
    cross = np.cross(XR - X, n)
    np.testing.assert_allclose(cross, 0.0, atol=1e-12)


def test_reflected_direction_obeys_the_law_of_reflection(rng):
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    D = reflection_matrix(n, 3.0)
    v = rng.normal(size=(10, 3))
    r = reflect_directions(D, v)
    np.testing.assert_allclose(r @ n, -(v @ n), atol=1e-12)  # normal component flips
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), np.linalg.norm(v, axis=1))


def test_reflect_pose_is_left_handed():
    D = reflection_matrix(np.array([0.0, 0.0, 1.0]), 10.0)
    T = reflect_pose(D, np.eye(4))
    assert np.linalg.det(T[:3, :3]) == pytest.approx(-1.0)
    np.testing.assert_allclose(T[:3, 3], [0, 0, 20.0])


def test_projection_matches_opencv(rng):
    K = np.array([[1100.0, 0, 319.5], [0, 1100.0, 239.5], [0, 0, 1]])
    R = rotation_about_axis(np.array([0.3, -1.0, 0.2]), 0.2)
    t = np.array([1.0, -2.0, 5.0])
    c_T_w = pose_from_rotation_translation(R, t)
    X = rng.uniform([-10, -10, 40], [10, 10, 60], size=(30, 3))
    ours = world2image(K, c_T_w, X)
    rvec, _ = cv2.Rodrigues(R)
    theirs, _ = cv2.projectPoints(X, rvec, t, K, None)
    np.testing.assert_allclose(ours, theirs.reshape(-1, 2), atol=1e-9)


def test_points_behind_camera_have_no_image():
    uv = world2image(np.eye(3), np.eye(4), np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 2.0]]))
    assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()


def test_bearings_round_trip_and_are_unit(rng):
    K = np.array([[900.0, 0, 320.0], [0, 950.0, 240.0], [0, 0, 1]])
    uv = rng.uniform([0, 0], [640, 480], size=(40, 2))
    x = pixels2bearings(K, uv)
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0)
    np.testing.assert_allclose(bearings2pixels(K, x), uv, atol=1e-9)
    # Same as OpenCV's undistortPoints (normalised coordinates) up to scale.
    norm = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, None).reshape(-1, 2)
    np.testing.assert_allclose(x[:, :2] / x[:, 2:], norm, atol=1e-9)


def test_cross_product_residual_vanishes_on_the_projection(rng):
    """[x]x G X = 0 (eq. 9) exactly for the true bearing, not for a perturbed one."""
    n = np.array([0.7, 0.0, -0.7]) / np.hypot(0.7, 0.7)
    D = reflection_matrix(n, 17.0)
    c_T_w = pose_from_rotation_translation(rotation_about_axis(np.array([0, 1.0, 0]), 0.1),
                                           np.array([0.5, 0.2, 0.0]))
    G = (c_T_w @ D)[:3, :]
    X = np.array([28.0, 1.0, 25.0, 1.0])
    x = G @ X
    assert np.linalg.norm(cross_residual(x / np.linalg.norm(x), G, X)) < 1e-9
    assert np.linalg.norm(cross_residual(x + np.array([0.01, 0, 0]), G, X)) > 1e-3


@pytest.mark.parametrize("bad", [[0, 0, 0], [1, np.nan, 0], [1, 2]])
def test_reflection_matrix_rejects_bad_normals(bad):
    with pytest.raises(ValueError, match="n"):
        reflection_matrix(np.array(bad, float), 1.0)
