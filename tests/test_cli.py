"""The simulation and benchmark command lines."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _run(args, timeout=600):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          timeout=timeout, check=False)


@pytest.mark.parametrize("mode", ["mono", "stereo"])
def test_simulate_writes_figures_and_summary(tmp_path, mode):
    out = tmp_path / mode
    r = _run(["servo.simulate", "--mode", mode, "--law", "geodesic", "--out", str(out),
              "--json"])
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["converged"] and s["final_error_px"] < 0.2
    assert abs(s["decay_rate_over_gain"] - 1.0) < 0.1
    assert max(s["max_line_deviation_px"].values()) < 1.0
    for name in ["error.png", "velocity.png", "image_left.png"]:
        assert (out / name).stat().st_size > 10_000
    assert json.loads((out / "summary.json").read_text())["converged"]
    assert (out / "image_right.png").exists() == (mode == "stereo")


def test_simulate_rejects_bad_arguments(tmp_path):
    r = _run(["servo.simulate", "--mode", "tri", "--out", str(tmp_path)])
    assert r.returncode == 2 and "mode" in r.stderr
    r = _run(["servo.simulate", "--gain", "-1", "--out", str(tmp_path)])
    assert r.returncode == 2 and "gain" in r.stderr


def test_bench_prints_json():
    r = _run(["servo.bench", "--quick"])
    assert r.returncode == 0, r.stderr
    b = json.loads(r.stdout)
    assert b["control"]["stereo_epipolar_us"] > 0
    assert b["detection"]["false_spots_on_50_empty_frames"] == 0
    assert b["loop"]["stereo_loop_iterations_per_s"] > 0


def test_console_bench_prints_json():
    r = _run(["app.bench", "--seconds", "1.5"], timeout=300)
    assert r.returncode == 0, r.stderr
    b = json.loads(r.stdout)
    assert b["telemetry_hz"] >= 30
    assert min(b["mjpeg_fps"].values()) >= 25
    assert b["click_to_first_motion_ms"]["n"] == 6
    assert b["cpu_cores_used_streaming"] > 0
