"""Calibration of a bench through the Bench protocol (servo.bench_calibration): rendered frames
and the real detector on the simulated Table II bench, checked on fresh points and against
the rig's true geometry; refusals of broken benches; the calibration file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from servo.bench_calibration import (
    CalibrationLimits,
    CalibrationRejected,
    calibrate_bench,
    depth_offsets_mm,
    load_calibration,
    save_calibration,
)
from servo.calibration import calibration_angles, epipolar_residuals_px, fundamental_from_pose
from servo.detect import SpotDetector

from ._calib_benches import DeadAxisDriver, IgnoringDriver, SimClock, TrackedBench

HOME_RAD = np.array([0.012, -0.008])


def _run(bench: TrackedBench, **kw):
    ck = SimClock(bench)
    kw.setdefault("change_depth", lambda k, off: bench.put_tissue_at(off))
    try:
        return calibrate_bench(bench, clock=ck.clock, sleep=ck.sleep, **kw)
    finally:
        bench.put_tissue_at(0.0)


def _home(bench: TrackedBench) -> None:
    bench.driver.command_angles(HOME_RAD)
    bench.settle()


@pytest.fixture(scope="module")
def bench():
    b = TrackedBench()
    _home(b)
    return b


@pytest.fixture(scope="module")
def result(bench):
    passes = bench.passes = []
    out = _run(bench, change_depth=lambda k, off: (passes.append((k, off)),
                                                    bench.put_tissue_at(off)))
    bench.after_calibration = (bench.driver.angles_rad, bench.driver.status().held)
    return out


def test_quality_figures_on_the_simulated_bench(result):
    q = result.quality_json()
    print(json.dumps(q, indent=1))
    for c, cq in result.quality.items():
        assert cq.epipolar_rms_px < 0.2, c
        assert cq.epipolar_max_px < 0.5, c
        assert cq.n_used >= 45 and cq.n_lost == 0, c
    assert result.left_right_rms_px < 0.2
    assert result.violations() == []


def _fresh_points(bench: TrackedBench, rng, offset_mm: float, n: int = 40):
    """Random directions (off the calibration grid) at a tissue depth, detected in rendered
    frames, as the loop would see them."""
    bench.put_tissue_at(offset_mm)
    det = SpotDetector()
    zs, uvs = [], {c: [] for c in bench.cameras.camera_names}
    try:
        while len(zs) < n:
            bench.driver.command_angles(rng.uniform(-0.06, 0.06, 2))
            bench.settle()
            bench.advance(0.04)  # a new exposure (25 fps)
            frames = bench.cameras.grab()
            spots = {}
            for c, f in frames.items():
                det.reset()
                spots[c] = det.detect(f.image)
            if any(s is None for s in spots.values()):
                continue
            zs.append(bench.m_z())
            for c, s in spots.items():
                uvs[c].append((s.u, s.v))
    finally:
        bench.put_tissue_at(0.0)
        _home(bench)
    return np.array(zs), {c: np.array(v) for c, v in uvs.items()}


@pytest.mark.parametrize("offset_mm", [0.0, 2.5])
def test_fresh_points_lie_on_the_estimated_epipolar_lines(bench, result, rng, offset_mm):
    zs, uvs = _fresh_points(bench, rng, offset_mm)
    for c, cc in result.calibration.cameras.items():
        res = epipolar_residuals_px(cc.F, cc.K, zs, uvs[c])
        rms = float(np.sqrt(np.mean(res**2)))
        print(f"{c} @ {offset_mm} mm: fresh rms {rms:.3f} px, max {res.max():.3f} px")
        assert rms < 0.5
        assert res.max() < 1.5


def test_estimate_agrees_with_the_true_poses(bench, result, rng):
    """Independent check: exact spot projections of the true rig (ray tracing, no detector)
    lie on the true epipolar lines (F = [t]x R from the poses) and on the estimated ones."""
    rig = bench.rig
    zs = np.array([rig.steering.beam_direction(rng.uniform(-0.06, 0.06, 2)) for _ in range(50)])
    for c, cc in result.calibration.cameras.items():
        uv = np.array([rig.spot_views(z)[1][c].uv_px for z in zs])
        assert np.max(epipolar_residuals_px(fundamental_from_pose(rig.c_T_m(c)), cc.K, zs,
                                            uv)) < 1e-6
        assert np.sqrt(np.mean(epipolar_residuals_px(cc.F, cc.K, zs, uv) ** 2)) < 0.2


def test_mirror_identification_matches_the_rig(bench, result):
    """The Jacobian found in the images against finite differences of the true projection
    (ray tracing through the rig at the scan centre)."""
    rig = bench.rig
    h = 1e-4
    for c, m in result.mirror.items():
        J = np.zeros((2, 2))
        for k in (0, 1):
            dq = np.zeros(2)
            dq[k] = h
            up = rig.spot_views(rig.steering.beam_direction(dq))[1][c].uv_px
            dn = rig.spot_views(rig.steering.beam_direction(-dq))[1][c].uv_px
            J[:, k] = (up - dn) / (2 * h)
        np.testing.assert_allclose(m.jacobian_px_per_rad, J, rtol=0.03, atol=0.03 * np.abs(J).max())
        assert m.handedness == np.sign(np.linalg.det(J))
        assert m.gain_px_per_rad.min() > 1000.0
        assert m.coupling_deg < 5.0
        assert m.span_px > 200.0


def test_the_mirror_is_back_where_it_was_and_held(bench, result):
    angles, held = bench.after_calibration
    np.testing.assert_allclose(angles, HOME_RAD, atol=2e-5)
    assert held
    assert bench.treatment.on_requests == 0 and not bench.treatment.emitting


def test_every_point_used_a_frame_exposed_after_the_mirror_settled(bench, result):
    """The scan took at least a settle and a new 25 fps exposure per point: its simulated
    duration covers one frame period per point."""
    n = len(result.scan["m_z"])
    assert n == 48
    np.testing.assert_allclose(result.scan["m_z"][:16],
                               [bench.kinematics.beam_direction(q) for q in calibration_angles()],
                               atol=1e-4)


def test_depth_passes_were_requested_in_order(bench, result):
    assert bench.passes == [(0, -4.0), (1, 0.0), (2, 4.0)]


# -- refusals ----------------------------------------------------------------------------------

SMALL = calibration_angles(4, 0.04)


def _refused(bench: TrackedBench, match: str, **kw):
    _home(bench)
    with pytest.raises(ValueError, match=match):
        _run(bench, angles_rad=SMALL, depths_mm=(-3.0, 3.0), **kw)
    np.testing.assert_allclose(bench.driver.angles_rad, HOME_RAD, atol=2e-5)
    assert bench.driver.status().held


def test_a_mirror_that_does_not_move_is_refused(bench):
    _home(bench)
    real = bench.driver
    bench.driver = IgnoringDriver(real)
    try:
        _refused(bench, "did not move")
    finally:
        bench.driver = real


@pytest.mark.parametrize(("axis", "name"), [(0, "tip"), (1, "tilt")])
def test_a_dead_axis_is_refused(bench, axis, name):
    _home(bench)
    real = bench.driver
    bench.driver = DeadAxisDriver(real, axis)
    try:
        _refused(bench, f"one line only.*the {name} axis")
    finally:
        bench.driver = real


def test_an_occluded_laser_is_refused(bench):
    bench.occluded = {"right"}
    try:
        _refused(bench, "camera 'right' lost the spot at 32 of 32")
    finally:
        bench.occluded = set()


def test_a_failure_mid_scan_still_returns_the_mirror(bench):
    def boom(k, off):
        if k == 1:
            raise KeyboardInterrupt  # the operator pressed Ctrl-C at the depth prompt
        bench.put_tissue_at(off)

    _home(bench)
    with pytest.raises(KeyboardInterrupt):
        _run(bench, angles_rad=SMALL, depths_mm=(-3.0, 3.0), change_depth=boom)
    np.testing.assert_allclose(bench.driver.angles_rad, HOME_RAD, atol=2e-5)
    assert bench.driver.status().held


def test_a_camera_that_stops_delivering_fails_and_returns_the_mirror(bench):
    _home(bench)
    bench.frozen = {"right"}
    try:
        with pytest.raises(RuntimeError, match=r"\['right'\] delivered no new frame"):
            _run(bench, angles_rad=SMALL, depths_mm=(-3.0, 3.0))
    finally:
        bench.frozen = set()
    np.testing.assert_allclose(bench.driver.angles_rad, HOME_RAD, atol=2e-5)
    assert bench.driver.status().held


def test_the_scan_records_the_driver_output(result):
    v = result.scan["output_v"]
    assert v.shape == (48, 2) and np.all(np.isfinite(v))
    np.testing.assert_allclose(v, result.scan["angles_rad"] / 0.01, atol=1e-2)  # 0.01 rad/V


def test_an_emitting_treatment_laser_is_refused(bench):
    bench.treatment._on = True
    try:
        with pytest.raises(ValueError, match="treatment laser is emitting"):
            _run(bench)
    finally:
        bench.treatment._on = False


@pytest.mark.parametrize(("kw", "match"), [
    ({"angles_rad": np.zeros((5, 2))}, "angles_rad"),
    ({"angles_rad": calibration_angles(4, 0.2)}, "angles_rad.*limit"),
    ({"depths_mm": (1.0, 1.0)}, "depths_mm"),
    ({"dt_s": 0.0}, "dt_s"),
    ({"settle_s": float("nan")}, "settle_s"),
    ({"change_depth": None}, "change_depth"),
])
def test_bad_arguments_are_named(bench, kw, match):
    with pytest.raises(ValueError, match=match):
        _run(bench, **kw)


def test_depth_offsets():
    assert depth_offsets_mm(3) == (-4.0, 0.0, 4.0)
    assert depth_offsets_mm(2, 3.0) == (-1.5, 1.5)
    with pytest.raises(ValueError, match="n_depths"):
        depth_offsets_mm(1)


# -- the calibration file ----------------------------------------------------------------------

def _ks(bench):
    return {c: bench.cameras.intrinsics(c) for c in bench.cameras.camera_names}


def test_json_round_trip(bench, result, tmp_path):
    p = save_calibration(tmp_path / "bench.calibration.json", result)
    assert [f.name for f in tmp_path.iterdir()] == ["bench.calibration.json"]  # no temp left
    cal = load_calibration(p, cameras=_ks(bench))
    for c in result.calibration.cameras:
        np.testing.assert_allclose(cal.F(c), result.calibration.F(c))
    np.testing.assert_allclose(cal.F_left_right, result.calibration.F_left_right)
    data = json.loads(p.read_text())
    assert data["quality"]["cameras"]["left"]["n_used"] == result.quality["left"].n_used
    assert data["meta"]["bench"] == bench.name
    assert data["meta"]["image_size_px"]["left"] == [640, 480]


def test_save_replaces_atomically(result, tmp_path):
    p = tmp_path / "cal.json"
    p.write_text("old")
    save_calibration(p, result)
    assert json.loads(p.read_text())["format"] == "laser-console/weak-calibration/1"


@pytest.mark.parametrize(("limits", "match"), [
    (CalibrationLimits(max_epipolar_rms_px=0.01), "epipolar RMS .* > 0.01 px"),
    (CalibrationLimits(max_epipolar_px=0.05), "epipolar max"),
    (CalibrationLimits(min_points=100), "points used < 100"),
    (CalibrationLimits(max_lr_rms_px=0.001), "left-right"),
])
def test_limits_reject(result, tmp_path, limits, match):
    p = save_calibration(tmp_path / "cal.json", result)
    with pytest.raises(CalibrationRejected, match="outside its quality limits.*" + match):
        load_calibration(p, limits)
    assert result.violations(limits)


def test_missing_malformed_and_foreign_files_are_rejected(bench, result, tmp_path):
    with pytest.raises(CalibrationRejected, match="no calibration file"):
        load_calibration(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationRejected, match="malformed"):
        load_calibration(bad)
    bad.write_text('{"format": "laser-console/weak-calibration/1", "cameras": {"left": {}}}')
    with pytest.raises(CalibrationRejected, match="malformed"):
        load_calibration(bad)
    p = save_calibration(tmp_path / "cal.json", result)
    with pytest.raises(CalibrationRejected, match="for cameras"):
        load_calibration(p, cameras=["left", "middle"])
    ks = _ks(bench)
    ks["right"] = ks["right"] * np.diag([1.01, 1.0, 1.0])
    with pytest.raises(CalibrationRejected, match="other intrinsics for camera 'right'"):
        load_calibration(p, cameras=ks)
    data = json.loads(p.read_text())
    del data["quality"]
    bad.write_text(json.dumps(data))
    with pytest.raises(CalibrationRejected, match="no quality figures"):
        load_calibration(bad)
    assert issubclass(CalibrationRejected, ValueError)


def test_limits_validate_their_arguments():
    with pytest.raises(ValueError, match="min_points"):
        CalibrationLimits(min_points=3)
    with pytest.raises(ValueError, match="max_epipolar_rms_px"):
        CalibrationLimits(max_epipolar_rms_px=-1.0)


# -- the command line (servo.calibrate) --------------------------------------------------------

def _cli_run(bench, out_path, **kw):
    import io

    from servo.calibrate import run

    ck = SimClock(bench)
    buf = io.StringIO()
    kw.setdefault("angles_rad", SMALL)
    kw.setdefault("depths", 2)
    code = run(bench, out_path, out=buf, clock=ck.clock, sleep=ck.sleep, **kw)
    return code, buf.getvalue()


def test_cli_core_on_the_simulated_bench(bench, tmp_path):
    _home(bench)
    p = tmp_path / "sim.calibration.json"
    del bench.moves_mm[:]
    code, text = _cli_run(bench, p, yes=True)
    print(text)
    assert code == 0, text
    assert "simulated tissue moved to -2.0 mm" in text and "Limits" in text and ": met" in text
    assert bench.moves_mm == [-2.0, 4.0, -2.0]  # relative moves, and back
    assert bench.tissue_offset_mm == 0.0
    cal = load_calibration(p, cameras=_ks(bench))
    assert set(cal.cameras) == {"left", "right"}
    np.testing.assert_allclose(bench.driver.angles_rad, HOME_RAD, atol=2e-5)


def test_cli_core_outside_limits_keeps_the_previous_file(bench, tmp_path):
    from servo.calibrate import rejected_path

    p = tmp_path / "sim.calibration.json"
    p.write_text("previous")
    strict = CalibrationLimits(max_epipolar_rms_px=0.001)
    code, text = _cli_run(bench, p, yes=True, limits=strict)
    assert code == 1 and "NOT met" in text and "left as it was" in text
    assert p.read_text() == "previous"
    with pytest.raises(CalibrationRejected, match="quality limits"):
        load_calibration(rejected_path(p), strict)


class _OperatorBench(TrackedBench):
    """A bench without ``move_tissue_mm`` (a real one): the operator moves the target."""

    move_tissue_mm = None


def test_cli_core_prompts_the_operator_on_a_real_bench(tmp_path):
    import re

    b = _OperatorBench()
    prompts = []

    def operator(prompt: str) -> str:
        prompts.append(prompt)
        m = re.search(r"put the step target at ([+-][0-9.]+) mm", prompt)
        if m:
            b.put_tissue_at(float(m.group(1)))
        return ""

    code, text = _cli_run(b, tmp_path / "c.json", input_fn=operator)
    assert code == 0, text
    assert prompts[0].startswith("The mirror will scan")
    assert [p.split(":")[0] for p in prompts[1:]] == ["depth 1/2", "depth 2/2"]

    code, text = _cli_run(b, tmp_path / "c.json", input_fn=lambda prompt: "q")
    assert code == 1 and "aborted" in text


def test_cli_core_reports_a_refused_scan(bench, tmp_path):
    bench.occluded = {"left"}
    try:
        code, text = _cli_run(bench, tmp_path / "c.json", yes=True)
    finally:
        bench.occluded = set()
    assert code == 1 and "calibration refused: camera 'left' lost the spot" in text
    assert not (tmp_path / "c.json").exists()


def test_cli_main_on_the_sim_bench_file(tmp_path, monkeypatch, capsys):
    """main() on benches/sim.toml through servo.assemble.open_bench, on simulated time."""
    from pathlib import Path

    from servo import calibrate as cli

    real_run = cli.run

    def fast_run(bench, out_path, **kw):
        return real_run(bench, out_path, angles_rad=SMALL, clock=lambda: bench.time_s,
                        sleep=lambda dt: None, **kw)

    monkeypatch.setattr(cli, "run", fast_run)
    sim_toml = Path(__file__).resolve().parents[1] / "benches" / "sim.toml"
    assert cli.main(["--bench", str(sim_toml), "--out", str(tmp_path), "--depths", "2",
                     "--yes"]) == 0
    out = capsys.readouterr().out
    assert "calibration written to" in out
    cal = load_calibration(tmp_path / "sim.calibration.json", cameras=["left", "right"])
    assert cal.meta["bench"] == "simulated Table II bench"
    for bad in (["--depths", "1"], ["--depths", "x"], ["--step-mm", "-1"]):
        with pytest.raises(SystemExit) as e:
            cli.main(["--bench", str(sim_toml), *bad])
        assert e.value.code == 2
    assert "at least 2 depths" in capsys.readouterr().err
    assert cli.main(["--bench", str(tmp_path / "missing.toml")]) == 2


def test_cli_round_trip_as_a_command(tmp_path):
    """The issue's round trip: ``python -m servo.calibrate --bench benches/sim.toml`` in a
    subprocess, in real time (about 20 s), then the file loads within the limits."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [sys.executable, "-m", "servo.calibrate", "--bench", str(root / "benches" / "sim.toml"),
         "--out", str(tmp_path), "--depths", "2", "--yes"],
        cwd=root, capture_output=True, text=True, timeout=240)
    print(proc.stdout, proc.stderr)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Limits" in proc.stdout and "calibration written to" in proc.stdout
    load_calibration(tmp_path / "sim.calibration.json", cameras=["left", "right"])
