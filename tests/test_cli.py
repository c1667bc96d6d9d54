"""The command lines: each prints strict JSON (no NaN / Infinity)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from ._json import loads_strict


def _run(args, timeout=600):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          timeout=timeout, check=False)


@pytest.mark.parametrize("mode", ["mono", "stereo"])
def test_simulate_writes_figures_and_summary(tmp_path, mode):
    out = tmp_path / mode
    r = _run(["servo.simulate", "--mode", mode, "--law", "geodesic", "--out", str(out),
              "--json"])
    assert r.returncode == 0, r.stderr
    s = loads_strict(r.stdout)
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


def test_detector_benchmark_prints_strict_json():
    r = _run(["tools.detector_benchmark", "--frames", "4", "--seq", "4", "--learn",
              "--only", "gauss_sigma1-2", "no_spot"])
    assert r.returncode == 0, r.stderr
    b = loads_strict(r.stdout)
    assert b["tracking_learns_background"] is True and b["frames_per_scene"] == 4
    spot, empty = b["conditions"]["gauss_sigma1-2"], b["conditions"]["no_spot"]
    assert spot["frames"] == 4 and spot["ours"]["lost"] == 0 and spot["ours"]["median_px"] < 0.2
    assert empty["ours"]["false_spots"] == 0 and empty["ours"]["median_px"] is None
    r = _run(["tools.detector_benchmark", "--only", "nope"])
    assert r.returncode == 2 and "unknown conditions" in r.stderr


def test_bench_prints_json():
    r = _run(["tools.engine_benchmark", "--quick"])
    assert r.returncode == 0, r.stderr
    b = loads_strict(r.stdout)
    assert b["control"]["stereo_epipolar_us"] > 0
    assert b["detection"]["false_spots_on_50_empty_frames"] == 0
    assert b["loop"]["stereo_loop_iterations_per_s"] > 0
    assert b["dose"]["length_pairs"] > 10 and abs(b["dose"]["length_error_max_pct"]) < 5


def test_loop_benchmark_prints_json():
    r = _run(["tools.loop_benchmark", "--seconds", "2", "--loop-process"], timeout=300)
    assert r.returncode == 0, r.stderr
    b = loads_strict(r.stdout)
    assert b["loop"] == "own process" and b["priority"]
    assert b["intervals"] > 100 and b["interval_p50_ms"] > 0  # the loop stepped, timed
    assert not b["loop_overrun_latched"]
    assert b["steal_pct"] is None or 0 <= b["steal_pct"] <= 100
    r = _run(["tools.loop_benchmark", "--floor", "--seconds", "1", "--busy", "1"], timeout=120)
    assert r.returncode == 0, r.stderr
    f = loads_strict(r.stdout)
    assert f["loop"].startswith("empty") and f["busy_cores"] == 1
    # An empty loop keeps a 2 ms schedule (its jitter is the machine's: not asserted).
    assert 400 < f["steps_per_s"] <= 501 and f["interval_p50_ms"] > 0


def test_console_bench_prints_json():
    r = _run(["tools.console_benchmark", "--seconds", "1.5"], timeout=300)
    assert r.returncode == 0, r.stderr
    b = loads_strict(r.stdout)
    # Rates are the benchmark's to report (README), not a unit test's to time: here, that
    # telemetry and both streams delivered at all.
    assert b["telemetry_hz"] > 0
    assert min(b["mjpeg_fps"].values()) > 0
    assert b["click_to_first_motion_ms"]["n"] == 6
    assert b["cpu_cores_used_streaming"] > 0


def test_strict_parser_refuses_nan_and_infinity():
    for bad in ('{"x": NaN}', '{"x": Infinity}', '[-Infinity]'):
        with pytest.raises(ValueError):
            loads_strict(bad)
    assert loads_strict('{"x": null}') == {"x": None}


def test_engine_benchmark_counts_missed_spots():
    import numpy as np

    from servo.sim import SimulatedBench
    from tools.engine_benchmark import bench_detection

    b = bench_detection(SimulatedBench(), np.random.default_rng(0), 5)
    assert b["missed_spots"] >= 0 and b["accuracy_frames"] == 5
    assert b["accuracy_median_px"] is None or b["accuracy_median_px"] >= 0
    json.dumps(b, allow_nan=False)


def test_soak_prints_strict_json():
    r = _run(["tools.soak", "--seconds", "3", "--json"], timeout=300)
    assert r.returncode in (0, 1), r.stderr  # 1: a check failed, still a JSON summary
    s = loads_strict(r.stdout)
    assert s["duration_s"] > 0 and "ok" in s


@pytest.mark.parametrize("argv, words", [
    (["--image-every", "0"], "--image-every"),
    (["--power-w", "-1"], "power_w"),
    (["--spot-diameter-mm", "0"], "diameter_mm"),
    (["--max-fluence-j-cm2", "-5"], "--max-fluence-j-cm2"),
    (["--period-ms", "0"], "--period-ms"),
    (["--period-ms", "nan"], "--period-ms"),
    (["--loop-priority", "100"], "--loop-priority"),
    (["--loop-watchdog-ms", "3"], "--loop-watchdog-ms"),
    (["--presence-port", "9001"], "--presence-port is for --loop-process"),
    (["--loop-process", "--presence-port", "8000"], "--presence-port must differ"),
    (["--loop-process", "--presence-port", "70000"], "--presence-port must be a port"),
])
def test_console_refuses_bad_recording_and_dose_options(argv, words, capsys):
    from app.__main__ import parse_args

    with pytest.raises(SystemExit) as exc:
        parse_args(argv)
    assert exc.value.code == 2
    assert words in capsys.readouterr().err


def test_console_recording_and_dose_options_are_parsed():
    from app.__main__ import parse_args

    args = parse_args(["--image-every", "3", "--power-w", "4", "--spot-diameter-mm", "0.3",
                       "--max-fluence-j-cm2", "250"])
    assert (args.image_every, args.power_w, args.spot_diameter_mm,
            args.max_fluence_j_cm2) == (3, 4.0, 0.3, 250.0)
    args = parse_args(["--period-ms", "1", "--loop-process", "--loop-watchdog-ms", "50"])
    assert (args.period_ms, args.loop_process, args.loop_watchdog_ms) == (1.0, True, 50.0)
    assert parse_args([]).learn_background == "auto"
    assert parse_args(["--learn-background", "on"]).learn_background == "on"


def test_motion_benchmark_prints_json():
    r = _run(["tools.motion_benchmark", "--quick"], timeout=600)
    assert r.returncode == 0, r.stderr
    b = loads_strict(r.stdout)
    held = b["target"]["stereo"]
    assert held["tracked"]["rms_mm"] < 0.05 and held["tracked"]["max_mm"] < 0.15
    assert held["untracked"]["max_mm"] > 1.0  # the motion itself
    assert b["path"]["stereo"]["mean_mm"] < 0.1
    assert b["zones"]["emitting_periods"] > 0 and b["zones"]["emissions_inside_zone"] == 0
    timing = b["tracking_ms"]["stereo"]
    assert timing["alone"]["n"] > 100 and timing["in_loop"]["n"] > 100


@pytest.mark.parametrize("argv, words", [
    (["--tissue-motion", "breathing", "--bench", "benches/sim.toml"], "--tissue-motion"),
    (["--breathing-mm", "-1"], "--breathing-mm"),
    (["--pulse-mm", "11"], "--pulse-mm"),
    (["--tissue-motion", "sneeze"], "--tissue-motion"),
    (["--tissue-tracking", "maybe"], "--tissue-tracking"),
    (["--learn-background", "yes"], "--learn-background"),
])
def test_console_refuses_bad_tissue_motion_options(argv, words, capsys):
    from app.__main__ import parse_args

    with pytest.raises(SystemExit) as exc:
        parse_args(argv)
    assert exc.value.code == 2 and words in capsys.readouterr().err


def test_simulate_on_moving_tissue_reports_the_error_on_the_tissue(tmp_path):
    r = _run(["servo.simulate", "--tissue-motion", "all", "--duration", "3", "--out",
              str(tmp_path), "--json"])
    assert r.returncode == 0, r.stderr
    t = loads_strict(r.stdout)["tissue"]
    assert t["tracking"] and t["target_error_max_mm"] < 0.15
    r = _run(["servo.simulate", "--tissue-motion", "all", "--no-render", "--out",
              str(tmp_path)])
    assert r.returncode == 2 and "rendered images" in r.stderr
