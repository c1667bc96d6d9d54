"""servo.hardware.pi through the real pipython client talking TCP to tests/gcs_server.py."""

from __future__ import annotations

import gc
import time
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("pipython")

from servo.devices import MirrorOutput  # noqa: E402
from servo.hardware.pi import PiMirror  # noqa: E402

from .gcs_server import GcsServer  # noqa: E402

# An S-330 axis configured in µrad, travel asymmetric on purpose.
TMN = (-2000.0, -2500.0)
TMX = (2000.0, 3000.0)


@pytest.fixture
def server() -> Iterator[GcsServer]:
    with GcsServer(axes=("A", "B", "C"), tmn=TMN + (0.0,), tmx=TMX + (100.0,)) as srv:
        yield srv


def make(server: GcsServer, **kw: object) -> PiMirror:
    opts: dict = {"host": "127.0.0.1", "port": server.port, "units_per_rad": 1e6, **kw}
    return PiMirror(**opts)


def commands(server: GcsServer) -> list[str]:
    return [line.split()[0] for line in server.received if line]


def test_connect_identify_servo_on(server: GcsServer) -> None:
    m = make(server)
    assert isinstance(m, MirrorOutput)
    assert "E-727" in m.idn
    assert server.servo == {"A": True, "B": True, "C": False}  # only the mirror's axes
    assert "SVO A 1 B 1" in server.received
    cmds = commands(server)
    assert cmds[:2] == ["CSV?", "ERR?"]  # pipython's GCS 2/3 probe on connect
    for cmd in ("*IDN?", "SAI?", "SVO?", "TMN?", "TMX?", "MOV?"):
        assert cmd in cmds
    m.close()


def test_limits_to_range(server: GcsServer) -> None:
    m = make(server, sign=(1, -1), offset_units=(0.0, 500.0))
    lo, hi = m.range_rad
    assert lo.shape == hi.shape == (2,)
    np.testing.assert_allclose(lo, [-2000e-6, -2500e-6])
    np.testing.assert_allclose(hi, [2000e-6, 3000e-6])
    m.close()


def test_move_and_read_back(server: GcsServer) -> None:
    m = make(server, sign=(1, -1), offset_units=(0.0, 100.0))
    m.write_angles(np.array([1e-3, 0.5e-3]))
    assert server.target["A"] == pytest.approx(1000.0)
    assert server.target["B"] == pytest.approx(-400.0)  # 100 - 500
    np.testing.assert_allclose(m.output_v, [1000.0, -400.0])
    np.testing.assert_allclose(m.read_angles(), [1e-3, 0.5e-3], atol=1e-12)
    m.close()


def test_axis_names_and_order(server: GcsServer) -> None:
    m = make(server, axes=("B", "A"))
    m.write_angles(np.array([1e-3, -1e-3]))
    assert server.target["B"] == pytest.approx(1000.0)
    assert server.target["A"] == pytest.approx(-1000.0)
    np.testing.assert_allclose(m.range_rad[0], [-2500e-6, -2000e-6])
    m.close()


def test_numeric_axis_names() -> None:
    with GcsServer(axes=("1", "2")) as srv:
        m = PiMirror(host="127.0.0.1", port=srv.port, axes=("1", "2"), units_per_rad=1e3)
        m.write_angles(np.array([1e-3, 2e-3]))
        assert srv.target == pytest.approx({"1": 1.0, "2": 2.0})
        m.close()


def test_read_back_follows_lagging_platform() -> None:
    with GcsServer(lag_s=0.2) as srv:
        m = PiMirror(host="127.0.0.1", port=srv.port, units_per_rad=1e6)
        m.write_angles(np.array([1e-3, 0.0]))
        assert m.read_angles()[0] < 1e-3  # still on its way
        time.sleep(0.25)
        np.testing.assert_allclose(m.read_angles(), [1e-3, 0.0], atol=1e-12)
        m.close()


def test_initial_target_reported(server: GcsServer) -> None:
    server.target.update({"A": 100.0, "B": -50.0})
    m = make(server)
    np.testing.assert_allclose(m.output_v, [100.0, -50.0])
    m.close()


@pytest.mark.parametrize("angles", [[2.1e-3, 0.0], [0.0, -2.6e-3], [0.0, np.inf]])
def test_refuses_outside_range(server: GcsServer, angles: list[float]) -> None:
    m = make(server)
    n = len(server.received)
    with pytest.raises(ValueError, match="angles_rad"):
        m.write_angles(np.array(angles))
    assert len(server.received) == n  # nothing sent
    m.close()


def test_limits_reached_exactly(server: GcsServer) -> None:
    m = make(server)
    lo, hi = m.range_rad
    m.write_angles(hi)
    m.write_angles(lo)
    assert server.target["A"] == pytest.approx(-2000.0)
    assert server.target["B"] == pytest.approx(-2500.0)
    m.close()


def test_controller_error_surfaces(server: GcsServer) -> None:
    m = make(server)
    server.forced_error = 7
    with pytest.raises(RuntimeError, match="Position out of limits"):
        m.write_angles(np.zeros(2))
    server.forced_error = 15
    with pytest.raises(RuntimeError, match="Invalid axis identifier"):
        m.read_angles()
    m.write_angles(np.array([1e-4, 1e-4]))  # the error was read and cleared
    m.close()


def test_servo_off_refused_when_not_switching_it_on(server: GcsServer) -> None:
    with pytest.raises(RuntimeError, match="servo off"):
        make(server, servo_on=False)
    server.servo.update({"A": True, "B": True})
    make(server, servo_on=False).close()


def test_unknown_axis(server: GcsServer) -> None:
    with pytest.raises(ValueError, match="axes"):
        make(server, axes=("A", "D"))


def test_errcheck_off(server: GcsServer) -> None:
    m = make(server, errcheck=False)
    n = len(server.received)
    m.write_angles(np.array([1e-4, 1e-4]))
    # MOV has no reply: a query answered on the same connection orders it (the server
    # handles lines in turn), so the lines it has received are known after the answer.
    m.read_angles()
    assert server.received[n:] == ["MOV A 100 B 100", "POS? A B"]  # no ERR? round trip
    server.forced_error = 7
    m.write_angles(np.array([1e-4, 1e-4]))
    with pytest.raises(RuntimeError, match="Position out of limits"):
        m.check_error()
    m.close()


def test_close_keeps_servo_and_position(server: GcsServer) -> None:
    m = make(server)
    m.write_angles(np.array([1e-3, -1e-3]))
    n = len(server.received)
    m.close()
    m.close()
    assert server.received[n:] == []  # no HLT, no SVO 0, no MOV
    assert server.servo["A"] and server.servo["B"]
    assert server.target["A"] == pytest.approx(1000.0)
    with pytest.raises(RuntimeError, match="closed"):
        m.write_angles(np.zeros(2))
    del m
    gc.collect()  # pipython's __del__ closes again: must not raise


def test_two_mirrors_do_not_cross_talk(server: GcsServer) -> None:
    first = make(server)
    before = commands(server).count("CSV?")
    second = make(server)
    first.close()
    third = make(server)
    # One CSV? per connection: a connect does not make the other devices probe again.
    assert commands(server).count("CSV?") == before + 2
    second.close()
    third.close()


def test_connection_refused() -> None:
    with GcsServer() as srv:
        port = srv.port
    with pytest.raises(RuntimeError, match="cannot connect"):
        PiMirror(host="127.0.0.1", port=port, units_per_rad=1e6, connect_timeout_s=1.0)


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"host": None}, "host / usb_serial"),
    ({"usb_serial": "0123456789"}, "host / usb_serial"),
    ({"host": ""}, "host"),
    ({"port": 0}, "port"),
    ({"axes": ("A",)}, "axes"),
    ({"axes": ("A", "A")}, "axes"),
    ({"axes": "AB"}, "axes"),
    ({"units_per_rad": 0.0}, "units_per_rad"),
    ({"units_per_rad": np.nan}, "units_per_rad"),
    ({"units_per_rad": -1e6}, "units_per_rad"),
    ({"sign": (1, 0)}, "sign"),
    ({"timeout_s": 0.0}, "timeout_s"),
])
def test_bad_arguments(kwargs: dict, name: str) -> None:
    opts: dict = {"host": "127.0.0.1", "port": 9, "units_per_rad": 1e6, **kwargs}
    with pytest.raises(ValueError, match=name):
        PiMirror(**opts)
