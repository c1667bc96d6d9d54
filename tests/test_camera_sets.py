"""The CameraSet contract (servo.devices), over the camera sets the loop can be given: the
simulated bench's cameras and PairedCameras over file cameras (image folders), both opened
from bench files as the console opens them. (Each Camera backend has its own contract in
test_hardware_cameras.py; pylon's emulated pair is opened by test_benchfile.py's --check and
test_console_benches.py, in their own processes.)"""

from __future__ import annotations

import time

import numpy as np
import pytest

from servo.assemble import open_bench
from servo.devices import CameraSet, CameraStats, Frame

from .test_benchfile import SIM_TOML, _frames, _write


def _sim(tmp_path):
    return open_bench("sim")


def _folders(tmp_path):
    _frames(tmp_path / "l", 8)
    _frames(tmp_path / "r", 8)
    p = _write(tmp_path, SIM_TOML.replace(
        'left = { backend = "sim" }\nright = { backend = "sim" }',
        'max_skew_ms = 30.0\nleft = { backend = "file", path = "l", fps = 40.0 }\n'
        'right = { backend = "file", path = "r", fps = 40.0 }'))
    return open_bench(p)


@pytest.fixture(params=["sim", "file-folders"])
def opened(request, tmp_path):
    o = {"sim": _sim, "file-folders": _folders}[request.param](tmp_path)
    yield o
    o.close()


def _next_frames(opened, dt_s=0.005, timeout_s=3.0):
    """Advance the bench (simulated time and real time) until every camera has a new seq."""
    cams = opened.bench.cameras
    first = cams.grab()
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        opened.bench.advance(dt_s)
        time.sleep(dt_s)
        now = cams.grab()
        if all(now[c].seq > first[c].seq for c in first):
            return first, now
    raise AssertionError("no new frame from every camera")


def test_camera_set_contract(opened):
    cams = opened.bench.cameras
    assert isinstance(cams, CameraSet)
    names = cams.camera_names
    assert names == ["left", "right"]
    frames = cams.grab()
    assert set(frames) == set(names)
    for c in names:
        f = frames[c]
        assert isinstance(f, Frame)
        w, h = cams.image_size_px(c)
        assert f.image.shape[:2] == (h, w)
        K = cams.intrinsics(c)
        assert K.shape == (3, 3) and np.all(np.isfinite(K)) and K[2, 2] == 1.0
    # Nothing new yet: the very same Frame objects (the loop reuses their detection).
    again = cams.grab()
    assert all(again[c] is frames[c] for c in names if again[c].seq == frames[c].seq)
    first, later = _next_frames(opened)
    for c in names:
        assert later[c].seq > first[c].seq and later[c].stamp_s >= first[c].stamp_s
    ages = cams.frame_ages_s()
    assert set(ages) == set(names) and all(0 <= a < 1.0 for a in ages.values())
    stats = cams.stats()
    assert set(stats) == set(names)
    assert all(isinstance(s, CameraStats) and s.frames >= 2 for s in stats.values())
    cams.close()
    cams.close()  # idempotent
