"""Bench files: validation (every error names the field), the benches shipped in benches/,
``laser-console --bench FILE --check``, and benches assembled from hardware backends (the
NI backend on the fake nidaqmx, file cameras on image folders)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from servo.assemble import AssembledBench, open_bench, sim_bench
from servo.benchfile import SIM_BENCH, BenchFileError, load_bench_spec
from servo.devices import Bench, CameraSet, MirrorDriver, TreatmentLaser

ROOT = Path(__file__).resolve().parents[1]
BENCHES = ROOT / "benches"

SIM_TOML = SIM_BENCH.read_text()


def _write(tmp_path: Path, text: str, name: str = "bench.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_shipped_bench_files_validate():
    for f in sorted(BENCHES.glob("*.toml")):
        spec = load_bench_spec(f)
        assert spec.name, f


def test_sim_bench_file_is_the_default_bench():
    a = load_bench_spec(SIM_BENCH)
    b = sim_bench().spec
    assert a == b
    opened = open_bench("sim")
    try:
        bench = opened.bench
        for proto in (Bench,):
            assert isinstance(bench, proto)
        assert isinstance(bench.cameras, CameraSet)
        assert isinstance(bench.driver, MirrorDriver)
        assert isinstance(bench.treatment, TreatmentLaser)
        assert opened.calibration is not None and opened.rig is not None
        assert bench.driver.angle_limit_rad == a.mirror.angle_limit_rad
        assert bench.driver.max_rate_rad_s == a.mirror.max_rate_rad_s
    finally:
        opened.close()


@pytest.mark.parametrize(("edit", "field"), [
    (lambda s: s + "\n[foo]\nbar = 1\n", "foo: unknown key"),
    (lambda s: s.replace('backend = "sim"\ngain_rad_per_v', 'backend = "sim"\nvolts = 3\n'
                         'gain_rad_per_v'), "mirror.sim.volts: unknown key"),
    (lambda s: s.replace('left = { backend = "sim" }', 'left = { backend = "gopro" }'),
     "cameras.left: unknown backend 'gopro'"),
    (lambda s: s.replace('left = { backend = "sim" }', 'left = { backend = "opencv" }'),
     "cameras.left.opencv.device: Field required"),
    (lambda s: s.replace("angle_limit_rad = 0.095", "angle_limit_rad = -0.1"),
     "mirror.sim.angle_limit_rad"),
    (lambda s: s.replace("name = ", "nom = "), "name: Field required"),
    (lambda s: s.replace("[laser]", "[laser"), "not valid TOML"),
])
def test_broken_files_are_refused_naming_the_field(tmp_path, edit, field):
    p = _write(tmp_path, edit(SIM_TOML))
    with pytest.raises(BenchFileError) as err:
        open_bench(p)
    assert field in str(err.value), str(err.value)
    assert str(p) in str(err.value)


def test_nidaq_limits_must_be_ordered(tmp_path):
    p = _write(tmp_path, """
        name = "x"
        [cameras]
        left = { backend = "file", path = "frames" }
        [mirror]
        backend = "nidaq"
        channels = ["Dev1/ao0", "Dev1/ao1"]
        volts_per_rad = [1000.0, 1000.0]
        limits_v = [12.0, -2.0]
        [laser]
        backend = "sim"
        [calibration]
        file = "cal.json"
        """)
    with pytest.raises(BenchFileError, match=r"mirror\.nidaq: Value error, limits_v: low 12"):
        load_bench_spec(p)


def test_a_missing_bench_file_is_named(tmp_path):
    with pytest.raises(BenchFileError, match="no such bench file"):
        load_bench_spec(tmp_path / "nope.toml")


def _frames(folder: Path, n: int = 6) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:120, 0:160]
    for k in range(n):
        img = (40 + 200 * np.exp(-((xx - 60 - 4 * k) ** 2 + (yy - 60) ** 2) / 8.0))
        cv2.imwrite(str(folder / f"{k:03d}.png"), img.astype(np.uint8))
    return folder


def _nidaq_bench(tmp_path: Path, *, calibration: str = "cal.json") -> Path:
    _frames(tmp_path / "left")
    _frames(tmp_path / "right")
    return _write(tmp_path, f"""
        name = "file cameras, NI mirror and laser line"
        [cameras]
        max_skew_ms = 30.0
        left = {{ backend = "file", path = "left", fps = 50.0 }}
        right = {{ backend = "file", path = "right", fps = 50.0 }}
        [mirror]
        backend = "nidaq"
        channels = ["Dev1/ao0", "Dev1/ao1"]
        volts_per_rad = [1000.0, 1000.0]
        offset_v = [5.0, 5.0]
        sign = [1, -1]
        limits_v = [-2.0, 12.0]
        angle_limit_rad = 0.004
        max_rate_rad_s = 1.0
        [laser]
        backend = "nidaq"
        line = "Dev1/port0/line0"
        [calibration]
        file = "{calibration}"
        """)


@pytest.fixture
def fake_nidaqmx(monkeypatch):
    pytest.importorskip("nidaqmx")
    from .fake_nidaqmx import FakeNidaqmx

    fake = FakeNidaqmx()
    monkeypatch.setitem(sys.modules, "nidaqmx", fake)
    monkeypatch.setitem(sys.modules, "nidaqmx.constants", fake.constants)
    return fake


def test_hardware_bench_assembled_from_backends(tmp_path, fake_nidaqmx):
    p = _nidaq_bench(tmp_path)
    opened = open_bench(p, calibrated=False)
    bench = opened.bench
    try:
        assert isinstance(bench, AssembledBench) and isinstance(bench, Bench)
        assert opened.calibration is None and "no calibration file" in opened.notes[0]
        assert opened.rig is None
        assert bench.cameras.camera_names == ["left", "right"]
        assert bench.cameras.image_size_px("left") == (160, 120)
        # The shared clamp in front of the NI output: a request far out stops at 4 mrad,
        # and the rate limit moves the setpoint 2 mrad per 2 ms step.
        st = bench.driver.command_angles(np.array([1.0, 0.0]))
        assert st.at_limit
        bench.advance(0.002)
        np.testing.assert_allclose(bench.driver.command_rad, [0.002, 0.0], atol=1e-12)
        bench.advance(0.002)
        bench.advance(0.002)
        np.testing.assert_allclose(bench.driver.command_rad, [0.004, 0.0], atol=1e-12)
        # volts = offset + sign * volts_per_rad * angle on the fake card
        np.testing.assert_allclose([fake_nidaqmx.ao_v["Dev1/ao0"],
                                    fake_nidaqmx.ao_v["Dev1/ao1"]], [9.0, 5.0])
        bench.treatment.set_emission(True)
        assert bench.treatment.emitting
    finally:
        opened.close()
    assert not bench.treatment.emitting
    # The card keeps its last output after close (the mirror is held, not dropped to 0 V).
    assert fake_nidaqmx.ao_v["Dev1/ao0"] == pytest.approx(9.0)


def test_console_refuses_an_uncalibrated_bench(tmp_path, fake_nidaqmx):
    p = _nidaq_bench(tmp_path)
    with pytest.raises(BenchFileError,
                       match="run `python -m servo.calibrate --bench .*bench.toml`"):
        open_bench(p)
    # Nothing left open: the laser line is off and the fake's tasks are closed.
    assert all(t.closed for t in fake_nidaqmx.tasks), fake_nidaqmx.tasks


def _check(path: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app", "--bench", path, "--check"],
                          capture_output=True, text=True, timeout=180, check=False, cwd=ROOT)


def test_check_passes_on_the_emulated_basler_bench():
    pytest.importorskip("pypylon")
    r = _check("benches/emulated-basler.toml")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "result: PASS" in r.stdout
    assert "camera left:" in r.stdout and "640x480 (expected 640x480)" in r.stdout
    assert "mirror: step" in r.stdout and "treatment laser: off" in r.stdout


def test_check_names_the_field_of_a_broken_file(tmp_path):
    p = _write(tmp_path, SIM_TOML.replace('left = { backend = "sim" }',
                                          'left = { backend = "pylon", serail = "1" }'))
    r = _check(str(p))
    assert r.returncode == 2, r.stdout + r.stderr
    assert "cameras.left.pylon.serail: unknown key" in r.stderr


def test_check_fails_on_a_missing_device(tmp_path):
    p = _write(tmp_path, SIM_TOML.replace(
        'left = { backend = "sim" }\nright = { backend = "sim" }',
        'left = { backend = "file", path = "no-such-folder" }'))
    r = _check(str(p))
    assert r.returncode == 2, r.stdout + r.stderr
    assert "cameras.left:" in r.stderr and "no-such-folder" in r.stderr


def test_calibration_round_trip_then_the_console_servos_with_it(tmp_path):
    """``python -m servo.calibrate --bench`` on a bench file, then the same bench with
    ``[calibration] file = ...`` opened as the console opens it: the loop converges on a
    clicked target with the file's calibration."""
    bench_file = _write(tmp_path, SIM_TOML.replace(
        'source = "simulated"           # weak calibration computed at start, as on a real '
        'bench', 'file = "sim.calibration.json"'))
    assert 'file = "sim.calibration.json"' in bench_file.read_text()
    with pytest.raises(BenchFileError, match="no calibration file"):
        open_bench(bench_file)
    r = subprocess.run([sys.executable, "-m", "servo.calibrate", "--bench", str(bench_file),
                        "--depths", "2", "--yes"], cwd=ROOT, capture_output=True, text=True,
                       timeout=240, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (tmp_path / "sim.calibration.json").is_file()

    from app.runtime import Console, ConsoleOptions

    opened = open_bench(bench_file)
    assert opened.calibration_path == tmp_path / "sim.calibration.json"
    con = Console(ConsoleOptions(mode="stereo"), bench=opened)
    con.start()
    try:
        con.set_target("left", 300.0, 230.0)
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end:
            st = con.state()
            if st["servo"] == "converged":
                break
            time.sleep(0.1)
        assert st["servo"] == "converged", st
        assert st["error_px"] < 0.5
    finally:
        con.stop()
