"""The MirrorOutput contract, over every mirror backend that runs here.

A backend joins by adding a factory to :data:`MIRROR_BACKENDS`: it takes the pytest
``request`` (for fixtures and finalizers) and returns an open :class:`MirrorOutput` whose
range is non-empty on both axes. "sim" is the simulated chain (servo.sim.mirror, ideal mechanics so
one step reaches the command); "nidaq-fake" runs the NI backend on tests/fake_nidaqmx.py;
"pi-gcs" the PI backend through the real pipython client against tests/gcs_server.py. The
last tests put :class:`servo.mirror.LimitedMirror` in front of each backend: the clamps and
the rate limit hold whatever the backend.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from servo.devices import MirrorOutput

MirrorFactory = Callable[[pytest.FixtureRequest], MirrorOutput]


def make_sim(request: pytest.FixtureRequest) -> MirrorOutput:
    from servo.sim.mirror import DriverConfig, SimulatedTipTilt

    m = SimulatedTipTilt(DriverConfig(bandwidth_hz=1e9, slew_rad_s=1e6, dac_bits=32))
    request.addfinalizer(m.close)
    return m


def make_nidaq(request: pytest.FixtureRequest) -> MirrorOutput:
    pytest.importorskip("nidaqmx")
    from servo.hardware.nidaq import NidaqMirror

    from .fake_nidaqmx import FakeNidaqmx

    fake = FakeNidaqmx()
    # Sensors wired back to the outputs (the fake's loopback), so read-back is exercised.
    fake.loopback.update({"Dev1/ai0": "Dev1/ao0", "Dev1/ai1": "Dev1/ao1"})
    m = NidaqMirror(("Dev1/ao0", "Dev1/ao1"), volts_per_rad=5000.0, offset_v=5.0,
                    sign=(1, -1), limits_v=(-2.0, 12.0),
                    sensor_channels=("Dev1/ai0", "Dev1/ai1"),
                    sensor_volts_per_rad=(5000.0, -5000.0), sensor_offset_v=5.0,
                    nidaqmx_module=fake)
    request.addfinalizer(m.close)
    return m


def make_pi(request: pytest.FixtureRequest) -> MirrorOutput:
    pytest.importorskip("pipython")
    from servo.hardware.pi import PiMirror

    from .gcs_server import GcsServer

    srv = GcsServer(axes=("A", "B"), tmn=(-2000.0, -2500.0), tmx=(2000.0, 3000.0))
    request.addfinalizer(srv.stop)
    m = PiMirror(host="127.0.0.1", port=srv.port, axes=("A", "B"), units_per_rad=1e6,
                 sign=(1, -1))
    request.addfinalizer(m.close)
    return m


MIRROR_BACKENDS: dict[str, MirrorFactory] = {
    "sim": make_sim,
    "nidaq-fake": make_nidaq,
    "pi-gcs": make_pi,
}


@pytest.fixture(params=sorted(MIRROR_BACKENDS))
def mirror(request: pytest.FixtureRequest) -> MirrorOutput:
    return MIRROR_BACKENDS[request.param](request)


def test_is_a_mirror_output(mirror: MirrorOutput) -> None:
    assert isinstance(mirror, MirrorOutput)


def test_range_shape_and_order(mirror: MirrorOutput) -> None:
    lo, hi = mirror.range_rad
    assert isinstance(lo, np.ndarray) and isinstance(hi, np.ndarray)
    assert lo.shape == hi.shape == (2,)
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
    assert np.all(lo < hi)
    lo[:] = 99.0  # a copy: the caller cannot change the backend's range
    assert np.all(mirror.range_rad[0] < 99.0)


def test_write_read_round_trip(mirror: MirrorOutput) -> None:
    lo, hi = mirror.range_rad
    for f in (0.5, 0.25, 0.9, 0.0, 1.0):
        a = lo + f * (hi - lo)
        mirror.write_angles(a)
        mirror.advance(0.002)
        np.testing.assert_allclose(mirror.read_angles(), a, atol=1e-9)
        out = mirror.output_v
        assert out.shape == (2,) and np.all(np.isfinite(out))


def test_output_changes_with_the_command(mirror: MirrorOutput) -> None:
    lo, hi = mirror.range_rad
    mirror.write_angles(lo + 0.25 * (hi - lo))
    first = mirror.output_v
    mirror.write_angles(lo + 0.75 * (hi - lo))
    assert np.all(mirror.output_v != first)


@pytest.mark.parametrize(("axis", "side"), [(0, -1), (0, 1), (1, -1), (1, 1)])
def test_out_of_range_refused(mirror: MirrorOutput, axis: int, side: int) -> None:
    lo, hi = mirror.range_rad
    mid = 0.5 * (lo + hi)
    mirror.write_angles(mid)
    a = mid.copy()
    a[axis] = (hi if side > 0 else lo)[axis] + side * 0.01 * (hi - lo)[axis]
    with pytest.raises(ValueError):
        mirror.write_angles(a)
    np.testing.assert_allclose(mirror.read_angles(), mid, atol=1e-9)  # nothing moved


def test_non_finite_refused(mirror: MirrorOutput) -> None:
    with pytest.raises(ValueError):
        mirror.write_angles(np.array([np.nan, 0.0]))


def test_close_idempotent(mirror: MirrorOutput) -> None:
    lo, hi = mirror.range_rad
    mirror.write_angles(lo + 0.3 * (hi - lo))
    held = mirror.output_v
    mirror.close()
    mirror.close()
    np.testing.assert_allclose(mirror.output_v, held)  # the last output stays
    with pytest.raises(RuntimeError):
        mirror.write_angles(lo + 0.5 * (hi - lo))


def test_limited_mirror_clamps_and_rate_limits_in_front_of_the_backend(mirror) -> None:
    from servo.mirror import LimitedMirror

    lo, hi = mirror.range_rad
    mid = 0.5 * (lo + hi)
    mirror.write_angles(mid)
    mirror.advance(0.002)
    span = float(np.min(hi - lo))
    limit = 0.2 * span  # tighter than the backend's range around its middle
    drv = LimitedMirror(_Offset(mirror, mid), angle_limit_rad=limit,
                        max_rate_rad_s=0.01 * span / 0.002)
    st = drv.command_angles(np.array([10.0, -10.0]))  # far outside everything
    assert st.at_limit
    np.testing.assert_allclose(drv.requested_rad, [limit, -limit])
    prev = drv.command_rad
    for _ in range(5):
        drv.advance(0.002)
        step = drv.command_rad - prev
        np.testing.assert_allclose(np.abs(step), 0.01 * span, rtol=1e-9)
        assert drv.status().rate_limited
        prev = drv.command_rad
        np.testing.assert_allclose(mirror.read_angles() - mid, drv.command_rad, atol=1e-9)
    drv.close()


class _Offset:
    """The backend seen with its range's middle as zero (LimitedMirror's limit is
    symmetric about zero)."""

    def __init__(self, out, mid):
        self._o, self._mid = out, mid

    @property
    def range_rad(self):
        lo, hi = self._o.range_rad
        return lo - self._mid, hi - self._mid

    def write_angles(self, a):
        self._o.write_angles(np.asarray(a) + self._mid)

    def read_angles(self):
        return self._o.read_angles() - self._mid

    @property
    def output_v(self):
        return self._o.output_v

    def advance(self, dt_s):
        self._o.advance(dt_s)

    def close(self):
        self._o.close()
