"""Path following: the speed profile, the goals' velocities, and the feed-forward tracking
laws (kinematic checks from random starts on random smooth paths, then the loop)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from servo.calibration import fundamental_from_pose
from servo.control import (
    AdaptiveMonoGeodesicLaw,
    MonoGeodesicLaw,
    MonoLinearLaw,
    StereoEpipolarLaw,
    StereoLinearLaw,
)
from servo.geometry import rotation_about_axis
from servo.goals import LeadGoal, PathGoal, PointGoal
from servo.sim import DriverConfig
from servo.timing import MirrorLimits, SpeedProfile

F_PX = 1100.0  # focal length used to express bearing errors in pixels


# -- speed profile ---------------------------------------------------------------------------
def _square(side=100.0):
    return np.array([[0, 0], [side, 0], [side, side], [0, side]], float)


def test_profile_respects_speed_acceleration_and_corner_caps():
    lim = MirrorLimits(max_speed_px_s=2000.0, accel_px_s2=20000.0, period_s=0.002)
    g = PathGoal({"left": _square()}, 100.0, limits=lim)
    ts = np.arange(0.0, g.duration_s + 0.01, 1e-4)
    sv = np.array([g.profile.at(t) for t in ts])
    s, v = sv[:, 0], sv[:, 1]
    assert np.all(np.diff(s) >= -1e-12) and s[-1] == pytest.approx(300.0)
    assert v.max() <= 100.0 + 1e-9 and v.min() >= 0
    assert np.abs(np.diff(v) / 1e-4).max() <= 20000.0 * 1.0001
    # corners: 90 deg turns at a * dt / (2 sin 45 deg)
    cap = 20000.0 * 0.002 / (2 * math.sin(math.pi / 4))
    assert g.profile.vertex_speed[1:3] == pytest.approx([cap, cap])
    assert g.finished(g.duration_s) and not g.finished(g.duration_s - 1e-3)
    # each 100 px side: ~1 s at 100 px/s plus what the slow-downs cost
    assert 3.0 < g.duration_s < 3.0 + 3 * 100.0 / 20000.0 * 2
    nominal = g.profile.nominal_intervals()
    assert len(nominal) == 3 and sum(b - a for a, b in nominal) > 2.95


def test_desired_velocity_is_the_derivative_of_the_desired_point():
    rng = np.random.default_rng(3)
    left = np.cumsum(rng.normal(0, 5, (40, 2)), axis=0)
    right = left * 0.97 + [3.0, -1.0]
    g = PathGoal({"left": left, "right": right}, 120.0)
    ts = np.linspace(0, g.duration_s, 20001)
    h = ts[1] - ts[0]
    for cam in ("left", "right"):
        P = np.array([g.desired(t, {})[cam] for t in ts])
        V = np.array([g.desired_velocity(t)[cam] for t in ts])
        num = np.gradient(P, h, axis=0)
        err = np.linalg.norm(num - V, axis=1)
        # exact except in the samples straddling a vertex (the velocity turns there)
        assert np.mean(err < 1e-6) > 0.9
    # stereo: both desired points at the same fraction of matched segments
    for t in ts[::997]:
        d = g.desired(t, {})
        i = int(np.searchsorted(g._s, g.arc_length_at(t), side="right") - 1)
        i = min(i, len(left) - 2)
        fl = np.linalg.norm(d["left"] - left[i]) / max(np.linalg.norm(left[i + 1] - left[i]),
                                                       1e-12)
        fr = np.linalg.norm(d["right"] - right[i]) / max(
            np.linalg.norm(right[i + 1] - right[i]), 1e-12)
        assert fl == pytest.approx(fr, abs=1e-9)


def test_geometry_is_followed_whatever_the_speed():
    path = _square()
    for speed in (10.0, 100.0, 1000.0):
        g = PathGoal({"left": path}, speed)
        for t in np.linspace(0, g.duration_s, 777):
            p = g.desired(t, {})["left"]
            assert min(abs(p[0]), abs(p[0] - 100), abs(p[1]), abs(p[1] - 100)) < 1e-9


def test_speed_above_the_mirror_is_refused_and_on_tissue_speeds():
    lim = MirrorLimits.from_rate(DriverConfig().max_rate_rad_s, 1470.0)
    assert lim.max_speed_px_s == pytest.approx(0.5 * 2.5 * 1470.0)
    with pytest.raises(ValueError, match="speed_px_s .* mirror"):
        PathGoal({"left": _square()}, 5000.0, limits=lim)
    mm = _square() / 20.0  # 20 px/mm on the first half ...
    mm[2:] = mm[1] + (mm[2:] - mm[1]) * 2.0  # ... 10 px/mm after the first segment
    g = PathGoal.on_tissue({"left": _square()}, mm, 10.0)
    assert g.profile.at(0.5 * 100 / 200.0)[1] == pytest.approx(200.0)  # 10 mm/s at 20 px/mm
    i = g.profile.nominal_intervals()[-1]
    assert g.profile.at(0.5 * (i[0] + i[1]))[1] == pytest.approx(100.0)


def test_point_and_lead_goals_give_velocities():
    p = PointGoal({"left": (1.0, 2.0)})
    assert np.all(p.desired_velocity(0.3)["left"] == 0)
    path = PathGoal({"left": _square(), "right": _square() + 5}, 100.0)
    lead = LeadGoal(path, "left", "right", np.eye(3))
    v = lead.desired_velocity(0.5)
    assert v["left"] == pytest.approx([100.0, 0.0]) and v["right"] == pytest.approx([100.0, 0])
    assert np.all(lead.desired_velocity(path.duration_s + 1)["right"] == 0)


def test_lookahead_is_deprecated():
    with pytest.warns(DeprecationWarning):
        PathGoal({"left": _square()}, 100.0, lookahead_s=0.1)


def test_profile_rejects_bad_input():
    with pytest.raises(ValueError):
        SpeedProfile(np.array([0.0, 1.0]), np.array([0.0]), np.array([0.0, 0.0]), 1.0)
    with pytest.raises(ValueError, match="accel"):
        SpeedProfile(np.array([0.0, 1.0]), np.array([1.0]), np.array([0.0, 0.0]), -1.0)


# -- the laws, kinematically -----------------------------------------------------------------
class _Scene:
    """Mirror frame = world; the beam from the pivot hits a tilted plane (the virtual
    tissue); cameras at ``t_c`` (mm) with rotations ``c_R_m``."""

    def __init__(self, rng, *, offsets_mm):
        self.n = rotation_about_axis(np.array([1.0, 0, 0]), math.radians(30)) @ [0, 0, 1.0]
        self.d = 53.0
        self.cams = {}
        for name, off in offsets_mm.items():
            R = rotation_about_axis(rng.normal(size=3), rng.uniform(0.0, 0.05))
            c_T_m = np.eye(4)
            c_T_m[:3, :3] = R
            c_T_m[:3, 3] = -R @ np.asarray(off, float)
            self.cams[name] = c_T_m
        self.u = np.cross(self.n, [1.0, 0, 0])
        self.u /= np.linalg.norm(self.u)
        self.v = np.cross(self.n, self.u)

    def point(self, z):
        return (self.d / (self.n @ z)) * z

    def bearing(self, cam, X):
        T = self.cams[cam]
        y = T[:3, :3] @ X + T[:3, 3]
        return y / np.linalg.norm(y)

    def F(self, cam):
        return fundamental_from_pose(self.cams[cam])


def _random_curve(rng, scene):
    """A smooth random tissue curve X*(t) on the plane, ~5 mm across, over 1 s."""
    c = scene.point(np.array([0.0, 0.0, 1.0]))
    coef = rng.normal(0, 1.0, (3, 2))
    ph = rng.uniform(0, 2 * np.pi, (3, 2))

    def X(t):
        a = sum(coef[k] * np.sin(2 * np.pi * (k + 1) * 0.5 * t + ph[k]) for k in range(3))
        return c + a[0] * scene.u + a[1] * scene.v

    return X


def _rotate(z, w, dt):
    n = np.linalg.norm(w)
    if n == 0:
        return z
    return rotation_about_axis(w / n, n * dt) @ z


def _track(law_name, rng, *, feed_forward, seconds=1.0, dt=0.002):
    mono = law_name.startswith("mono")
    offsets = {"left": (0.0, 0.0, 0.0)} if law_name in ("mono_geodesic", "mono_linear") \
        else {"left": (-2.5, 3.0, 0.0), "right": (2.5, 3.0, 0.0)}
    scene = _Scene(rng, offsets_mm=offsets)
    cams = ["left"] if mono else ["left", "right"]
    gain = 10.0
    if law_name == "mono_geodesic":
        law = MonoGeodesicLaw(gain, scene.cams["left"][:3, :3])
    elif law_name == "mono_linear":
        law = MonoLinearLaw(gain, scene.cams["left"][:3, :3])
    elif law_name == "mono_adaptive":
        law = AdaptiveMonoGeodesicLaw(gain, scene.cams["left"][:3, :3])
    elif law_name == "stereo_geodesic":
        law = StereoEpipolarLaw(scene.F("left"), scene.F("right"), gain)
    else:
        law = StereoLinearLaw(scene.F("left"), scene.F("right"), gain)
    X = _random_curve(rng, scene)
    # random start: ~0.5 mm (10 px) off the path's start
    z = X(0.0) + rng.normal(0, 0.3, 3)
    z /= np.linalg.norm(z)
    errs = []
    for k in range(int(seconds / dt)):
        t = k * dt
        xs = {c: scene.bearing(c, X(t)) for c in cams}
        h = 1e-5
        tm = t + 0.5 * dt
        xs_dot = {c: (scene.bearing(c, X(tm + h)) - scene.bearing(c, X(tm - h))) / (2 * h)
                  for c in cams}
        Xz = scene.point(z)
        x = {c: scene.bearing(c, Xz) for c in cams}
        errs.append(max(F_PX * np.linalg.norm(x[c] - xs[c]) for c in cams))
        if mono:
            w = law.omega(x["left"], xs["left"], z, xs_dot["left"] if feed_forward else None)
        else:
            w = law.omega(x["left"], x["right"], xs["left"], xs["right"], z,
                          *(xs_dot["left"], xs_dot["right"]) if feed_forward else (None, None))
        z = _rotate(z, w, dt)
    return np.array(errs)


LAWS = ["mono_geodesic", "mono_linear", "mono_adaptive", "stereo_geodesic", "stereo_linear"]


@pytest.mark.parametrize("law", LAWS)
def test_feed_forward_tracks_random_smooth_paths_from_random_starts(law):
    rng = np.random.default_rng(LAWS.index(law))
    for _ in range(5):
        seed = int(rng.integers(1 << 30))
        err = _track(law, np.random.default_rng(seed), feed_forward=True)
        lag = _track(law, np.random.default_rng(seed), feed_forward=False)
        tail = slice(int(0.7 * len(err)), None)  # after 7 time constants
        limit = 0.15 if law == "mono_adaptive" else 0.02
        assert err[tail].max() < limit, (law, seed, err[tail].max())
        assert lag[tail].mean() > 20 * err[tail].mean() + 0.5, (law, seed)
