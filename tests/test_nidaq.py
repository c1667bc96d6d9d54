"""servo.hardware.nidaq through tests/fake_nidaqmx.py (no NI card or driver here)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("nidaqmx")  # the fake uses nidaqmx.constants (pure Python)

from servo.devices import MirrorOutput, TreatmentLaser  # noqa: E402
from servo.hardware.nidaq import NidaqLaserLine, NidaqMirror  # noqa: E402

from .fake_nidaqmx import FakeNidaqmx  # noqa: E402

# An E-617 takes -2..+12 V; 5000 V/rad about a 5 V mid-point: +-1.4 mrad.
E617 = dict(volts_per_rad=5000.0, offset_v=5.0, limits_v=(-2.0, 12.0))


@pytest.fixture
def fake() -> FakeNidaqmx:
    return FakeNidaqmx()


def test_implements_protocols(fake: FakeNidaqmx) -> None:
    assert isinstance(NidaqMirror(**E617, nidaqmx_module=fake), MirrorOutput)
    assert isinstance(NidaqLaserLine(nidaqmx_module=fake), TreatmentLaser)


def test_volts_gain_offset_sign(fake: FakeNidaqmx) -> None:
    m = NidaqMirror(("Dev1/ao0", "Dev1/ao1"), volts_per_rad=(5000.0, 4000.0),
                    offset_v=(5.0, 4.0), sign=(1, -1), limits_v=(-2.0, 12.0),
                    nidaqmx_module=fake)
    m.write_angles(np.array([1e-3, 0.5e-3]))
    assert fake.ao_v == pytest.approx({"Dev1/ao0": 10.0, "Dev1/ao1": 2.0})
    np.testing.assert_allclose(m.output_v, [10.0, 2.0])
    np.testing.assert_allclose(m.read_angles(), [1e-3, 0.5e-3])  # no sensor: last written
    assert fake.writes() == [pytest.approx([10.0, 2.0])]


def test_channel_order(fake: FakeNidaqmx) -> None:
    m = NidaqMirror(("Dev1/ao1", "Dev1/ao0"), **E617, nidaqmx_module=fake)
    m.write_angles(np.array([1e-3, -1e-3]))
    assert fake.ao_v == pytest.approx({"Dev1/ao1": 10.0, "Dev1/ao0": 0.0})
    adds = [c for c in fake.calls if c[1] == "add_ao_voltage_chan"]
    assert [c[2][0] for c in adds] == ["Dev1/ao1", "Dev1/ao0"]


def test_limits_set_on_card_and_range(fake: FakeNidaqmx) -> None:
    m = NidaqMirror(**E617, sign=(1, -1), nidaqmx_module=fake)
    lo, hi = m.range_rad
    assert lo.shape == hi.shape == (2,)
    np.testing.assert_allclose(lo, [-7.0 / 5000, -7.0 / 5000])
    np.testing.assert_allclose(hi, [7.0 / 5000, 7.0 / 5000])
    adds = [c for c in fake.calls if c[1] == "add_ao_voltage_chan"]
    assert all(c[3]["min_val"] == -2.0 and c[3]["max_val"] == 12.0 for c in adds)
    # Asymmetric about the offset: the range is too (and sign swaps its ends).
    m2 = NidaqMirror(("Dev2/ao0", "Dev2/ao1"), volts_per_rad=1000.0, offset_v=0.0,
                     sign=(1, -1), limits_v=((-2.0, 12.0), (-1.0, 10.0)), nidaqmx_module=fake)
    np.testing.assert_allclose(m2.range_rad[0], [-2e-3, -10e-3])
    np.testing.assert_allclose(m2.range_rad[1], [12e-3, 1e-3])


def test_limits_reached_exactly(fake: FakeNidaqmx) -> None:
    m = NidaqMirror(**E617, nidaqmx_module=fake)
    lo, hi = m.range_rad
    m.write_angles(hi)
    m.write_angles(lo)
    assert fake.ao_v == pytest.approx({"Dev1/ao0": -2.0, "Dev1/ao1": -2.0})


@pytest.mark.parametrize("angles", [[1.5e-3, 0.0], [0.0, -1.5e-3], [np.nan, 0.0]])
def test_refuses_outside_range(fake: FakeNidaqmx, angles: list[float]) -> None:
    m = NidaqMirror(**E617, nidaqmx_module=fake)
    m.write_angles(np.array([1e-4, 2e-4]))
    before = dict(fake.ao_v)
    with pytest.raises(ValueError, match="angles_rad"):
        m.write_angles(np.array(angles))
    assert fake.ao_v == before
    assert len(fake.writes()) == 1


def test_refuses_wrong_shape(fake: FakeNidaqmx) -> None:
    m = NidaqMirror(**E617, nidaqmx_module=fake)
    with pytest.raises(ValueError, match="shape"):
        m.write_angles(np.zeros(3))


def test_hold_on_close(fake: FakeNidaqmx) -> None:
    m = NidaqMirror(**E617, nidaqmx_module=fake)
    m.write_angles(np.array([1e-3, -1e-3]))
    n_writes = len(fake.writes())
    m.close()
    m.close()  # idempotent
    assert len(fake.writes()) == n_writes  # nothing written at close: no jump to 0 V
    assert fake.ao_v == pytest.approx({"Dev1/ao0": 10.0, "Dev1/ao1": 0.0})
    assert all(t.closed for t in fake.tasks)
    assert fake.reserved == set()  # channels released
    with pytest.raises(RuntimeError, match="closed"):
        m.write_angles(np.zeros(2))


def test_nothing_written_at_open_unless_asked(fake: FakeNidaqmx) -> None:
    m = NidaqMirror(**E617, nidaqmx_module=fake)
    assert fake.writes() == []
    assert np.all(np.isnan(m.output_v)) and np.all(np.isnan(m.read_angles()))
    NidaqMirror(("Dev2/ao0", "Dev2/ao1"), **E617, initial_rad=(0.0, 0.0), nidaqmx_module=fake)
    assert fake.ao_v == pytest.approx({"Dev2/ao0": 5.0, "Dev2/ao1": 5.0})


def test_on_demand_started_once(fake: FakeNidaqmx) -> None:
    m = NidaqMirror(**E617, nidaqmx_module=fake)
    for _ in range(3):
        m.write_angles(np.zeros(2))
    assert fake.methods(1) == ["Task", "add_ao_voltage_chan", "add_ao_voltage_chan", "start",
                               "write", "write", "write"]
    assert all(c[1] != "cfg_samp_clk_timing" for c in fake.calls)


def test_hw_single_point(fake: FakeNidaqmx) -> None:
    m = NidaqMirror(**E617, timing="hw_single_point", sample_rate_hz=2000.0,
                    nidaqmx_module=fake)
    cfg = [c for c in fake.calls if c[1] == "cfg_samp_clk_timing"]
    assert cfg[0][2] == (2000.0,)
    assert cfg[0][3]["sample_mode"] == fake.constants.AcquisitionType.HW_TIMED_SINGLE_POINT
    assert "control" in fake.methods(1)  # committed at open
    m.write_angles(np.zeros(2))
    assert fake.tasks[0].running


def test_hw_single_point_refused_by_usb_card() -> None:
    usb = FakeNidaqmx(hw_single_point=False)
    with pytest.raises(RuntimeError, match="hw_single_point.*USB"):
        NidaqMirror(**E617, timing="hw_single_point", nidaqmx_module=usb)
    assert all(t.closed for t in usb.tasks) and usb.reserved == set()


def test_sensor_read_back(fake: FakeNidaqmx) -> None:
    m = NidaqMirror(**E617, sensor_channels=("Dev1/ai1", "Dev1/ai0"),
                    sensor_volts_per_rad=(1000.0, -2000.0), sensor_offset_v=(0.5, 0.0),
                    sensor_limits_v=(-5.0, 5.0), sensor_terminal="diff", nidaqmx_module=fake)
    fake.ai_v.update({"Dev1/ai1": 1.5, "Dev1/ai0": 1.0})
    np.testing.assert_allclose(m.read_angles(), [1e-3, -0.5e-3])
    adds = [c for c in fake.calls if c[1] == "add_ai_voltage_chan"]
    assert [c[2][0] for c in adds] == ["Dev1/ai1", "Dev1/ai0"]
    assert adds[0][3]["terminal_config"] == fake.constants.TerminalConfiguration.DIFF
    assert adds[0][3]["min_val"] == -5.0 and adds[0][3]["max_val"] == 5.0


def test_idle_maintain(fake: FakeNidaqmx) -> None:
    NidaqMirror(**E617, idle_maintain=True, nidaqmx_module=fake)
    want = fake.constants.AOIdleOutputBehavior.MAINTAIN_EXISTING_VALUE
    assert fake.channel_props[("Dev1/ao0", "ao_idle_output_behavior")] == want
    assert fake.channel_props[("Dev1/ao1", "ao_idle_output_behavior")] == want


def test_daq_errors_become_runtime_errors(fake: FakeNidaqmx) -> None:
    with pytest.raises(RuntimeError, match="does not exist"):
        NidaqMirror(**E617, nidaqmx_module=FakeNidaqmx(missing=("Dev1/ao1",)))
    m = NidaqMirror(**E617, nidaqmx_module=fake)
    fake.fail_writes = True
    with pytest.raises(RuntimeError, match="removed"):
        m.write_angles(np.zeros(2))


def test_lazy_import_through_sys_modules(monkeypatch: pytest.MonkeyPatch,
                                         fake: FakeNidaqmx) -> None:
    monkeypatch.setitem(sys.modules, "nidaqmx", fake)
    monkeypatch.setitem(sys.modules, "nidaqmx.constants", fake.constants)
    monkeypatch.setitem(sys.modules, "nidaqmx.errors", fake.errors)
    m = NidaqMirror(**E617)
    m.write_angles(np.zeros(2))
    assert fake.ao_v == pytest.approx({"Dev1/ao0": 5.0, "Dev1/ao1": 5.0})


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"channels": ("Dev1/ao0", "")}, r"channels\[1\]"),
    ({"channels": ("Dev1/ao0", "Dev1/ao0")}, "channels"),
    ({"channels": "Dev1/ao0"}, "channels"),
    ({"limits_v": (12.0, -2.0)}, "limits_v"),
    ({"limits_v": (1.0, 1.0)}, "limits_v"),
    ({"limits_v": (0.0, np.inf)}, "limits_v"),
    ({"volts_per_rad": 0.0}, "volts_per_rad"),
    ({"volts_per_rad": np.nan}, "volts_per_rad"),
    ({"volts_per_rad": np.inf}, "volts_per_rad"),
    ({"volts_per_rad": -5000.0}, "volts_per_rad"),
    ({"sign": 0}, "sign"),
    ({"sign": (1, 2)}, "sign"),
    ({"timing": "hw_timed"}, "timing"),
    ({"sample_rate_hz": 0.0}, "sample_rate_hz"),
    ({"sensor_channels": ("Dev1/ai0", " ")}, "sensor_channels"),
    ({"sensor_volts_per_rad": 0.0}, "sensor_volts_per_rad"),
    ({"sensor_terminal": "single"}, "sensor_terminal"),
    ({"initial_rad": (1.0, 0.0)}, "angles_rad"),
])
def test_bad_arguments(fake: FakeNidaqmx, kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        NidaqMirror(**{**E617, **kwargs}, nidaqmx_module=fake)
    assert fake.tasks == []  # refused before touching the card


# -- the laser line -------------------------------------------------------------------------


@pytest.mark.parametrize("active_high", [True, False])
def test_laser_line_off_at_open_and_close(fake: FakeNidaqmx, active_high: bool) -> None:
    off, on = (not active_high), active_high
    laser = NidaqLaserLine("Dev1/port0/line3", active_high=active_high, nidaqmx_module=fake)
    assert fake.do_level == {"Dev1/port0/line3": off}
    assert not laser.emitting
    laser.set_emission(True)
    assert fake.do_level["Dev1/port0/line3"] is on and laser.emitting
    laser.close()
    laser.close()
    assert fake.do_level["Dev1/port0/line3"] is off and not laser.emitting
    assert fake.tasks[0].closed
    add = [c for c in fake.calls if c[1] == "add_do_chan"][0]
    assert add[3]["line_grouping"] == fake.constants.LineGrouping.CHAN_PER_LINE
    with pytest.raises(RuntimeError, match="closed"):
        laser.set_emission(True)
    laser.set_emission(False)  # off after close is fine
    assert fake.do_level["Dev1/port0/line3"] is off


def test_laser_line_write_failure(fake: FakeNidaqmx) -> None:
    laser = NidaqLaserLine(nidaqmx_module=fake)
    fake.fail_writes = True
    with pytest.raises(RuntimeError, match="removed"):
        laser.set_emission(True)
    with pytest.raises(RuntimeError, match="unknown"):
        laser.close()
    assert fake.tasks[0].closed


@pytest.mark.parametrize("line", ["", "Dev1/port0/line0:3", "Dev1/port0", "Dev1/ao0"])
def test_laser_line_bad_line(fake: FakeNidaqmx, line: str) -> None:
    with pytest.raises(ValueError, match="line"):
        NidaqLaserLine(line, nidaqmx_module=fake)
