"""Tip/tilt kinematics and the simulated DAC -> controller -> piezo chain."""

from __future__ import annotations

import math

import numpy as np
import pytest

from servo.devices import MirrorDriver
from servo.mirror import TipTiltGeometry
from servo.sim.mirror import DriverConfig, SimulatedMirrorDriver


def test_tip_turns_the_beam_by_twice_the_mirror_angle(rig):
    g = rig.steering
    z0 = g.beam_direction(np.zeros(2))
    for a in (1e-3, 0.02, 0.08):
        z = g.beam_direction(np.array([a, 0.0]))
        assert math.acos(np.clip(z @ z0, -1, 1)) == pytest.approx(2 * a, rel=1e-9)


def test_tilt_turns_the_beam_by_2a_cos_incidence_to_first_order(rig):
    g = rig.steering
    incidence = math.acos(-g.w_incoming @ g.w_n0)
    z0 = g.beam_direction(np.zeros(2))
    a = 1e-5
    z = g.beam_direction(np.array([0.0, a]))
    assert math.acos(np.clip(z @ z0, -1, 1)) == pytest.approx(2 * a * math.cos(incidence),
                                                               rel=1e-4)


def test_jacobian_matches_finite_differences(rig, rng):
    g = rig.steering
    for _ in range(10):
        q = rng.uniform(-0.08, 0.08, 2)
        J = g.jacobian(q)
        h = 1e-7
        num = np.column_stack([(g.beam_direction(q + h * e) - g.beam_direction(q - h * e))
                               / (2 * h) for e in np.eye(2)])
        np.testing.assert_allclose(J, num, atol=1e-7)


def test_rates_from_omega_realise_the_beam_velocity(rig, rng):
    g = rig.steering
    for _ in range(10):
        q = rng.uniform(-0.05, 0.05, 2)
        z = g.beam_direction(q)
        w = np.cross(z, rng.normal(size=3))  # any omega orthogonal to z
        qd = g.rates_from_omega(w, q)
        np.testing.assert_allclose(g.jacobian(q) @ qd, np.cross(w, z), atol=1e-12)


def test_angles_for_direction_inverts_beam_direction(rig):
    q = np.array([0.03, -0.05])
    z = rig.steering.beam_direction(q)
    np.testing.assert_allclose(rig.steering.angles_for_direction(z), q, atol=1e-10)


def test_geometry_rejects_parallel_beams():
    with pytest.raises(ValueError, match="rest_beam"):
        TipTiltGeometry(np.zeros(3), np.array([0, 0, 1.0]), np.array([0, 0, 1.0]))


def test_driver_satisfies_the_protocol():
    assert isinstance(SimulatedMirrorDriver(), MirrorDriver)


def test_angle_voltage_conversion_with_gain_and_offset():
    cfg = DriverConfig(gain_rad_per_v=0.02, offset_v=(1.0, -0.5))
    v = cfg.angles2volts(np.array([0.04, -0.02]))
    np.testing.assert_allclose(v, [3.0, -1.5])
    np.testing.assert_allclose(cfg.volts2angles(v), [0.04, -0.02])


def test_limits_are_enforced_and_reported():
    d = SimulatedMirrorDriver(DriverConfig(angle_limit_rad=0.05))
    st = d.command_angles(np.array([0.2, -0.01]))
    assert st.at_limit
    np.testing.assert_allclose(d.requested_rad, [0.05, -0.01], atol=1e-12)
    assert not d.command_angles(np.array([0.01, 0.01])).at_limit
    # Voltage range tighter than the angle limit.
    d2 = SimulatedMirrorDriver(DriverConfig(voltage_range_v=(-2.0, 2.0)))
    d2.command_angles(np.array([0.09, 0.0]))
    assert d2.status().at_limit and d2.requested_rad[0] == pytest.approx(0.02)


def test_rate_limit_caps_the_setpoint_per_step_whatever_is_asked():
    """The driver's own safety rate limit: the setpoint moves at most max_rate * dt per
    step and axis toward any request (here a jump to the limit), and says so."""
    cfg = DriverConfig(max_rate_rad_s=2.5, bandwidth_hz=1e6)
    d = SimulatedMirrorDriver(cfg)
    d.command_angles(np.array([0.09, -0.09]))
    prev = d.command_rad
    for _ in range(10):
        d.advance(0.002)
        st = d.status()
        assert st.rate_limited
        step = d.command_rad - prev
        np.testing.assert_allclose(np.abs(step), 2.5 * 0.002, rtol=1e-9)
        prev = d.command_rad
    for _ in range(100):
        d.advance(0.002)
    assert not d.status().rate_limited and d.settled(1e-5)
    np.testing.assert_allclose(d.angles_rad, [0.09, -0.09], atol=1e-5)


def test_hold_writes_the_hold_value_and_cancels_the_request():
    d = SimulatedMirrorDriver(DriverConfig(bandwidth_hz=1e6))
    d.command_angles(np.array([0.09, 0.0]))
    for _ in range(3):
        d.advance(0.002)
    d.hold()
    here = d.angles_rad
    for _ in range(50):
        d.advance(0.002)
    np.testing.assert_allclose(d.angles_rad, here, atol=1e-6)
    np.testing.assert_allclose(d.requested_rad, d.command_rad)


def test_slew_rate_limits_output_motion():
    cfg = DriverConfig(slew_rad_s=1.0, bandwidth_hz=1e6, max_rate_rad_s=1e3)
    d = SimulatedMirrorDriver(cfg)
    d.command_angles(np.array([0.05, 0.0]))
    d.advance(0.002)
    assert d.status().slew_limited
    assert cfg.volts2angles(d.output.amplifier_v)[0] == pytest.approx(0.002,
                                                                     abs=cfg.lsb_v * 0.01)


def test_dac_quantisation():
    cfg = DriverConfig(dac_bits=8, bandwidth_hz=1e6, slew_rad_s=1e3, max_rate_rad_s=1e3)
    d = SimulatedMirrorDriver(cfg)
    d.command_angles(np.array([0.0123, 0.0]))
    d.advance(0.01)
    lo = cfg.voltage_range_v[0]
    steps = (d.output_v[0] - lo) / cfg.lsb_v
    assert steps == pytest.approx(round(steps), abs=1e-9)
    assert abs(d.angles_rad[0] - 0.0123) <= cfg.gain_rad_per_v * cfg.lsb_v / 2 + 1e-12


def test_first_order_step_response():
    cfg = DriverConfig(bandwidth_hz=100.0, slew_rad_s=1e3, max_rate_rad_s=1e3)
    d = SimulatedMirrorDriver(cfg)
    d.command_angles(np.array([0.01, 0.0]))
    tau = 1.0 / (2 * math.pi * cfg.bandwidth_hz)
    n = 1000
    for _ in range(n):
        d.advance(tau / n)
    assert d.angles_rad[0] == pytest.approx(0.01 * (1 - math.exp(-1)), rel=2e-3)


def test_hold_stops_where_the_mirror_is():
    d = SimulatedMirrorDriver(DriverConfig(bandwidth_hz=50.0))
    d.command_angles(np.array([0.05, 0.05]))
    d.advance(0.002)
    here = d.angles_rad
    st = d.hold()
    assert st.held
    for _ in range(50):
        d.advance(0.002)
    np.testing.assert_allclose(d.angles_rad, here, atol=DriverConfig().gain_rad_per_v
                               * DriverConfig().lsb_v)


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf], [1.0], "x"])
def test_driver_rejects_bad_commands_and_keeps_state(bad):
    d = SimulatedMirrorDriver()
    d.command_angles(np.array([0.01, 0.02]))
    with pytest.raises(ValueError, match="angles_rad"):
        d.command_angles(bad)
    np.testing.assert_allclose(d.requested_rad, [0.01, 0.02], atol=1e-6)


def test_driver_config_rejects_bad_values():
    with pytest.raises(ValueError, match="bandwidth_hz"):
        DriverConfig(bandwidth_hz=0.0)
    with pytest.raises(ValueError, match="dt_s"):
        SimulatedMirrorDriver().advance(-1.0)
