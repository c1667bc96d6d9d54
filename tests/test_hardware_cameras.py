"""Camera backends (servo.hardware): one contract over every backend that runs here, and
PairedCameras on fake cameras with deterministic stamps.

pylon's emulation needs ``PYLON_CAMEMU`` before pypylon is imported, so its contract runs in a
subprocess (this file's ``_pylon_child``): the test process never imports pypylon.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from servo.devices import Camera, CameraSet, CameraStats, Frame
from servo.hardware.opencv import FileCamera, OpenCVCamera
from servo.hardware.pairing import PairedCameras, nominal_intrinsics

ROOT = Path(__file__).resolve().parents[1]
W_PX, H_PX = 160, 120


def spot_image(i: int, *, width_px: int = W_PX, height_px: int = H_PX, colour: bool = False
               ) -> np.ndarray:
    """A bright Gaussian spot moving over a textured background, (H, W) or (H, W, 3) uint8."""
    rng = np.random.default_rng(7)
    texture = cv2.GaussianBlur(rng.uniform(40, 120, (height_px, width_px)), (0, 0), 2.0)
    y, x = np.mgrid[0:height_px, 0:width_px]
    cx, cy = 20 + (5 * i) % (width_px - 40), height_px / 2
    spot = 200 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * 3.0 ** 2))
    grey = np.clip(texture + spot, 0, 255).astype(np.uint8)
    return cv2.merge([grey, grey // 2, grey // 3]) if colour else grey


def write_folder(folder: Path, n: int = 8, *, colour: bool = False) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"frame_{i:03d}.png"), spot_image(i, colour=colour))
    return folder


def write_video(path: Path, n: int = 20, fps: float = 25.0) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W_PX, H_PX))
    assert writer.isOpened()
    for i in range(n):
        writer.write(spot_image(i, colour=True))
    writer.release()
    return path


def measure(cam: Camera, seconds: float) -> list[Frame]:
    frames = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        f = cam.read(0.1)
        if f is not None:
            frames.append(f)
    return frames


def check_contract(cam: Camera, *, size_px, dtype, channels: int | None, fps: float,
                   seconds: float = 1.0) -> dict:
    """The Camera contract; returns the measured figures."""
    assert isinstance(cam, Camera)
    assert tuple(cam.image_size_px) == size_px
    frames = measure(cam, seconds)
    assert len(frames) >= 3, "too few frames"
    for f in frames:
        assert f.image.shape[:2] == (size_px[1], size_px[0])
        assert f.image.dtype == dtype
        assert (f.image.ndim == 2) if channels is None else (f.image.shape[2] == channels)
    seqs = [f.seq for f in frames]
    stamps = [f.stamp_s for f in frames]
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False)), seqs
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert abs(stamps[-1] - time.monotonic()) < 1.0  # the bench clock
    rate = (len(frames) - 1) / (stamps[-1] - stamps[0])
    # Generous: this 2-core machine is loaded by other work.
    assert 0.4 * fps < rate < 1.3 * fps, (rate, fps)
    st = cam.stats()
    assert isinstance(st, CameraStats) and st.frames >= len(frames)
    cam.close()
    cam.close()  # idempotent
    return {"frames": len(frames), "rate": rate}


# -- the contract over every backend -----------------------------------------------------------


def test_file_camera_video_contract(tmp_path):
    video = write_video(tmp_path / "spot.avi", fps=25.0)
    cam = FileCamera(video)  # the file's own rate
    assert cam.fps == pytest.approx(25.0)
    check_contract(cam, size_px=(W_PX, H_PX), dtype=np.uint8, channels=3, fps=25.0)


def test_file_camera_folder_contract(tmp_path):
    folder = write_folder(tmp_path / "frames")
    check_contract(FileCamera(folder, fps=40.0), size_px=(W_PX, H_PX), dtype=np.uint8,
                   channels=None, fps=40.0)


def test_file_camera_folder_colour_stays_bgr(tmp_path):
    folder = write_folder(tmp_path / "frames", n=2, colour=True)
    cam = FileCamera(folder, fps=100.0)
    f = cam.read(1.0)
    assert f.image.shape == (H_PX, W_PX, 3)
    assert np.array_equal(f.image, spot_image(0, colour=True))  # B, G, R as written
    cam.close()


def test_pylon_emulation_contract(tmp_path):
    """Two emulated Basler cameras serving the folder's images, in a subprocess."""
    folder = write_folder(tmp_path / "frames", n=4)
    env = {k: v for k, v in os.environ.items() if k != "PYLON_CAMEMU"}
    proc = subprocess.run([sys.executable, "-m", "tests.test_hardware_cameras", "--pylon-child",
                           str(folder)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["ok"], result
    assert result["pair_skew_ok"], result


def test_aravis_fake_contract():
    aravis = pytest.importorskip("gi", reason="PyGObject (gi) is not installed")
    del aravis
    from servo.hardware.aravis import AravisCamera, aravis_module

    try:
        aravis_module()
    except RuntimeError as exc:
        pytest.skip(str(exc))
    cam = AravisCamera(fake=True, width_px=W_PX, height_px=H_PX, fps=30.0)
    assert cam.image_size_px == (W_PX, H_PX)
    check_contract(cam, size_px=(W_PX, H_PX), dtype=np.uint8, channels=None, fps=30.0)


# -- bad arguments and edge cases --------------------------------------------------------------


def test_file_camera_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="source"):
        FileCamera(tmp_path / "missing.avi")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="source"):
        FileCamera(empty)
    folder = write_folder(tmp_path / "frames", n=2)
    for bad in (0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="fps"):
            FileCamera(folder, fps=bad)
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video")
    with pytest.raises(ValueError, match="source"):
        FileCamera(junk)


def test_file_camera_mixed_sizes_refused(tmp_path):
    folder = write_folder(tmp_path / "frames", n=2)
    cv2.imwrite(str(folder / "frame_999.png"), np.zeros((10, 10), np.uint8))
    cam = FileCamera(folder, fps=200.0, loop=False)
    with pytest.raises(ValueError, match="frame_999"):
        for _ in range(5):
            cam.read(0.5)


def test_file_camera_end_without_loop(tmp_path):
    cam = FileCamera(write_folder(tmp_path / "frames", n=3), fps=100.0, loop=False)
    frames = [cam.read(0.5) for _ in range(3)]
    assert [f.seq for f in frames] == [0, 1, 2]
    t0 = time.monotonic()
    assert cam.read(0.05) is None and cam.read(0.05) is None  # for ever
    assert time.monotonic() - t0 < 1.0
    cam.close()


def test_file_camera_loops_and_counts_skipped_frames(tmp_path):
    cam = FileCamera(write_folder(tmp_path / "frames", n=3), fps=100.0, loop=True)
    first = cam.read(0.5)
    time.sleep(0.2)  # about 20 exposures pass unread
    f = cam.read(0.5)
    assert f.seq - first.seq >= 10
    assert cam.stats().dropped == f.seq - first.seq - 1
    assert np.array_equal(f.image, spot_image(f.seq % 3))  # the folder loops
    cam.close()


def test_file_camera_video_loops(tmp_path):
    cam = FileCamera(write_video(tmp_path / "v.avi", n=4), fps=200.0, loop=True)
    seqs = [f.seq for f in (cam.read(0.5) for _ in range(12)) if f is not None]
    assert len(seqs) >= 10 and seqs == sorted(seqs)
    cam.close()


def test_opencv_camera_reports_what_it_got(tmp_path):
    """No V4L2 device here: the same class on a video through OpenCV's own backend."""
    video = write_video(tmp_path / "v.avi", n=30)
    cam = OpenCVCamera(str(video), api="any", width_px=1920, height_px=1080, fps=999.0)
    try:
        assert cam.image_size_px == (W_PX, H_PX)  # not the 1920x1080 asked for
        assert cam.settings["requested"]["width_px"] == 1920
        assert cam.settings["accepted"]["width_px"] == W_PX
        f = cam.read(1.0)
        assert f is not None and f.image.shape == (H_PX, W_PX, 3)
    finally:
        cam.close()
        cam.close()


def test_opencv_camera_returns_its_last_frame_then_reports_the_stop(tmp_path):
    """A device that stops (here a video's end, read as fast as it decodes) after a frame
    nobody read yet: that frame is returned first, then the stop is an error."""
    cam = OpenCVCamera(str(write_video(tmp_path / "v.avi", n=5)), api="any")
    try:
        cam._thread.join(timeout=10.0)  # the grab thread ends at the video's end
        assert not cam._thread.is_alive()
        f = cam.read(0.1)
        assert f is not None and f.seq == 4  # the last of the 5 frames, not lost
        with pytest.raises(RuntimeError, match="delivered no frame"):
            cam.read(0.1)
    finally:
        cam.close()


def test_opencv_camera_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="device"):
        OpenCVCamera("/dev/video-none")
    with pytest.raises(ValueError, match="device"):
        OpenCVCamera(-1)
    with pytest.raises(ValueError, match="width_px"):
        OpenCVCamera(0, width_px=640)
    with pytest.raises(ValueError, match="fps"):
        OpenCVCamera(0, fps=0)
    with pytest.raises(ValueError, match="api"):
        OpenCVCamera(0, api="dshow")


def test_pylon_bad_arguments_without_importing_pypylon(tmp_path):
    from servo.hardware.pylon import PylonCamera

    with pytest.raises(ValueError, match="trigger"):
        PylonCamera(trigger="sometimes")
    with pytest.raises(ValueError, match="exposure_us"):
        PylonCamera(exposure_us=-5)
    with pytest.raises(ValueError, match="image_source"):
        PylonCamera(emulate=True, image_source=tmp_path / "none")
    with pytest.raises(ValueError, match="image_source"):
        PylonCamera(image_source=tmp_path)  # a real camera serves no files
    assert "pypylon.pylon" not in sys.modules


def test_hardware_package_imports_without_vendor_libraries():
    code = ("import sys, builtins\n"
            "real = builtins.__import__\n"
            "def imp(name, *a, **k):\n"
            "    if name.split('.')[0] in ('pypylon', 'gi'):\n"
            "        raise ImportError(name)\n"
            "    return real(name, *a, **k)\n"
            "builtins.__import__ = imp\n"
            "import servo.hardware, servo.hardware.pairing, servo.hardware.opencv\n"
            "import servo.hardware.pylon, servo.hardware.aravis, servo.hardware.template\n"
            "from servo.hardware.pylon import PylonCamera\n"
            "try:\n"
            "    PylonCamera()\n"
            "except RuntimeError as e:\n"
            "    assert 'pip install pypylon' in str(e), e\n"
            "from servo.hardware.aravis import AravisCamera\n"
            "try:\n"
            "    AravisCamera(fake=True)\n"
            "except RuntimeError as e:\n"
            "    assert 'PyGObject' in str(e), e\n"
            "print('ok')\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.stdout.strip() == "ok", proc.stderr


def test_template_backends_satisfy_protocols():
    from servo.devices import MirrorOutput
    from servo.hardware.template import TemplateCamera, TemplateMirrorOutput

    cam = TemplateCamera(width_px=32, height_px=24)
    assert isinstance(cam, Camera)
    f = cam.read(0.1)
    assert f.image.shape == (24, 32) and cam.stats().frames == 1
    cam.close()
    mirror = TemplateMirrorOutput(range_rad=0.01)
    assert isinstance(mirror, MirrorOutput)
    mirror.write_angles(np.array([0.001, -0.002]))
    assert np.allclose(mirror.read_angles(), [0.001, -0.002])
    with pytest.raises(ValueError, match="angles_rad"):
        mirror.write_angles(np.array([0.5, 0.0]))
    mirror.close()


# -- PairedCameras on fake cameras -------------------------------------------------------------


class FakeCamera:
    """Delivers a scripted list of (stamp offset s, seq) at their time; then stays silent,
    or raises ``error`` once the script is done."""

    def __init__(self, script, *, t0_s: float, error: Exception | None = None,
                 dropped: int = 0, size_px=(8, 6)) -> None:
        self._script = list(script)
        self._t0_s = t0_s
        self._error = error
        self._dropped = dropped
        self.image_size_px = size_px
        self.closed = 0
        self.delivered = 0

    def read(self, timeout_s: float) -> Frame | None:
        if not self._script:
            if self._error is not None:
                raise self._error
            time.sleep(timeout_s)
            return None
        offset_s, seq = self._script[0]
        wait_s = self._t0_s + offset_s - time.monotonic()
        if wait_s > timeout_s:
            time.sleep(timeout_s)
            return None
        time.sleep(max(0.0, wait_s))
        self._script.pop(0)
        self.delivered += 1
        image = np.zeros((self.image_size_px[1], self.image_size_px[0]), np.uint8)
        return Frame(image=image, stamp_s=self._t0_s + offset_s, seq=seq)

    def stats(self) -> CameraStats:
        return CameraStats(frames=self.delivered, dropped=self._dropped)

    def close(self) -> None:
        self.closed += 1


def wait_until(cond, timeout_s: float = 3.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, "timed out"
        time.sleep(0.005)


def test_pairing_within_max_skew_late_and_dropped():
    t0 = time.monotonic() + 0.05
    period = 0.02
    left = [(k * period, k) for k in range(10)]
    # Right: 0.5 ms after left, except k=3 (6 ms after: late), k=5 lost (seq gap), k=7 has
    # 3 more lost exposures that the camera reports itself.
    right = [(k * period + (0.006 if k == 3 else 0.0005), k) for k in range(10) if k != 5]
    lcam, rcam = FakeCamera(left, t0_s=t0), FakeCamera(right, t0_s=t0)
    cams = PairedCameras({"right": rcam, "left": lcam}, max_skew_s=0.002,
                         intrinsics={"left": np.diag([500.0, 500.0, 1.0])})
    assert isinstance(cams, CameraSet)
    assert cams.camera_names == ["left", "right"]
    seen = []
    wait_until(lambda: (seen.append(cams.grab()) or True) and lcam.delivered == 10
               and rcam.delivered == 9)
    time.sleep(0.05)
    pairs = seen + [cams.grab()]
    for p in pairs:
        assert p["left"].seq == p["right"].seq  # only true pairs
        assert abs(p["right"].stamp_s - p["left"].stamp_s) <= 0.002
    assert {p["left"].seq for p in pairs} >= {9}
    assert 3 not in {p["left"].seq for p in pairs} and 5 not in {p["left"].seq for p in pairs}
    st = cams.stats()
    assert st["left"].frames == 10 and st["right"].frames == 9
    assert st["right"].dropped == 1 and st["left"].dropped == 0
    # Frames left without a mate within 2 ms: left 3 and 5 (mate lost), right 3.
    assert st["left"].late == 2 and st["right"].late == 1
    assert st["right"].skew_s == pytest.approx(0.0005)
    assert cams.intrinsics("left")[0, 0] == 500.0
    assert cams.intrinsics_nominal == {"left": False, "right": True}
    assert np.allclose(cams.intrinsics("right"), nominal_intrinsics((8, 6)))
    assert cams.image_size_px("right") == (8, 6)
    assert st["left"].to_json()["skew_ms"] == 0.0
    cams.close()
    cams.close()
    assert lcam.closed == 1 and rcam.closed == 1


def test_pairing_same_objects_when_nothing_new_and_silent_camera_ages():
    t0 = time.monotonic() + 0.05
    lcam = FakeCamera([(0.0, 0), (0.01, 1), (0.02, 2), (0.03, 3)], t0_s=t0)
    rcam = FakeCamera([(0.0, 0), (0.01, 1)], t0_s=t0)  # then silent
    cams = PairedCameras({"left": lcam, "right": rcam}, max_skew_s=0.001)
    wait_until(lambda: lcam.delivered == 4)
    a = cams.grab()
    b = cams.grab()
    assert a["left"] is b["left"] and a["right"] is b["right"] and a["left"].seq == 1
    age1 = cams.frame_ages_s()
    time.sleep(0.1)
    age2 = cams.frame_ages_s()
    assert age2["right"] - age1["right"] == pytest.approx(0.1, abs=0.05)
    assert age2["right"] > 0.1
    assert cams.stats()["left"].frames == 4 and cams.stats()["right"].frames == 2
    cams.close()


def test_pairing_raising_camera_named_by_grab():
    t0 = time.monotonic() + 0.05
    lcam = FakeCamera([(k * 0.01, k) for k in range(100)], t0_s=t0)
    rcam = FakeCamera([(0.0, 0), (0.01, 1)], t0_s=t0, error=OSError("link down"))
    cams = PairedCameras({"left": lcam, "right": rcam}, max_skew_s=0.001)
    wait_until(lambda: rcam.delivered == 2)
    time.sleep(0.05)
    with pytest.raises(RuntimeError, match=r"'right'.*link down"):
        cams.grab()
    with pytest.raises(RuntimeError, match="'right'"):
        cams.grab()  # it stays failed
    cams.close()


def test_pairing_grab_never_blocks():
    """grab() while readers deliver at 500 Hz: never more than 20 ms."""
    t0 = time.monotonic() + 0.05
    n = 400
    lcam = FakeCamera([(k * 0.002, k) for k in range(n)], t0_s=t0)
    rcam = FakeCamera([(k * 0.002 + 0.0001, k) for k in range(n)], t0_s=t0)
    cams = PairedCameras({"left": lcam, "right": rcam}, max_skew_s=0.0005)
    worst_s = 0.0
    t_end = time.monotonic() + 0.6
    while time.monotonic() < t_end:
        t = time.perf_counter()
        cams.grab()
        cams.frame_ages_s()
        worst_s = max(worst_s, time.perf_counter() - t)
        time.sleep(0.001)
    cams.close()
    assert worst_s < 0.020, worst_s


def test_pairing_mono_counts_late_by_interval():
    t0 = time.monotonic() + 0.05
    stamps = [0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.09, 0.10]  # 0.09: 40 ms after 0.05
    cam = FakeCamera([(s, k) for k, s in enumerate(stamps)], t0_s=t0)
    cams = PairedCameras({"left": cam}, max_skew_s=0.001)
    wait_until(lambda: cam.delivered == len(stamps))
    time.sleep(0.02)
    assert cams.grab()["left"].seq == 7
    assert cams.stats()["left"].late == 1 and cams.stats()["left"].skew_s == 0.0
    cams.close()


def test_pairing_bad_arguments_and_start_failures():
    t0 = time.monotonic()
    def cam():
        return FakeCamera([(0.0, 0)], t0_s=t0)
    with pytest.raises(ValueError, match="cameras"):
        PairedCameras({})
    with pytest.raises(ValueError, match="cameras"):
        PairedCameras({"a": cam(), "b": cam(), "c": cam()})
    with pytest.raises(ValueError, match="cameras"):
        PairedCameras({"left": object()})
    with pytest.raises(ValueError, match="lead"):
        PairedCameras({"a": cam()})
    with pytest.raises(ValueError, match="max_skew_s"):
        PairedCameras({"left": cam()}, max_skew_s=0)
    with pytest.raises(ValueError, match="intrinsics"):
        PairedCameras({"left": cam()}, intrinsics={"left": np.eye(2)})
    with pytest.raises(ValueError, match="intrinsics"):
        PairedCameras({"left": cam()}, intrinsics={"right": np.eye(3)})
    silent = FakeCamera([], t0_s=t0)
    with pytest.raises(RuntimeError, match=r"no frame from \['left'\]"):
        PairedCameras({"left": silent}, start_timeout_s=0.2)
    assert silent.closed == 1
    broken = FakeCamera([], t0_s=t0, error=OSError("no power"))
    with pytest.raises(RuntimeError, match="'left'.*no power"):
        PairedCameras({"left": broken})


def test_paired_file_cameras_end_to_end(tmp_path):
    """Two free-running file cameras at 50 Hz pair within half a period."""
    folder = write_folder(tmp_path / "frames", n=4)
    cams = PairedCameras({"left": FileCamera(folder, fps=50.0),
                          "right": FileCamera(folder, fps=50.0)}, max_skew_s=0.011)
    seqs = set()
    t_end = time.monotonic() + 0.5
    while time.monotonic() < t_end:
        seqs.add(cams.grab()["left"].seq)
        time.sleep(0.005)
    assert len(seqs) >= 8
    cams.close()


# -- the pylon child (PYLON_CAMEMU set before pypylon is imported) ----------------------------


def _pylon_child(folder: str) -> None:
    from servo.hardware.pylon import PylonCamera

    assert "pypylon.pylon" not in sys.modules
    out: dict = {"ok": False}
    errors = {}
    for kwargs, match in (({"trigger": "often"}, "trigger"), ({"fps": 0}, "fps"),
                          ({"serial": "nope"}, "serial"), ({"index": 7}, "index")):
        try:
            PylonCamera(emulate=True, **kwargs)
            errors[match] = "no error"
        except (ValueError, RuntimeError) as exc:
            errors[match] = match in str(exc)
    out["errors"] = errors
    assert os.environ["PYLON_CAMEMU"] == "2"
    cams = [PylonCamera(emulate=True, index=i, image_source=folder, fps=60.0) for i in range(2)]
    size = cams[0].image_size_px
    assert size == (W_PX, H_PX), size
    figures = []
    for cam in cams[:1]:
        figures.append(check_contract(cam, size_px=size, dtype=np.uint8, channels=None,
                                      fps=60.0))
    cams[1].close()
    expected = spot_image(0)
    # Paired: two fresh emulated cameras, free running, paired within half a period.
    pair = PairedCameras({"left": PylonCamera(emulate=True, index=0, image_source=folder),
                          "right": PylonCamera(emulate=True, index=1, image_source=folder)},
                         max_skew_s=0.006)
    n_pairs = set()
    t_end = time.monotonic() + 1.0
    served = False
    while time.monotonic() < t_end:
        p = pair.grab()
        n_pairs.add(p["left"].seq)
        served = served or any(np.array_equal(p["left"].image, spot_image(i))
                               for i in range(4))
        time.sleep(0.003)
    skew_ms = pair.stats()["right"].skew_s * 1e3
    pair.close()
    pair.close()
    sw = PylonCamera(emulate=True, index=0, trigger="software")
    sw_seqs = [sw.read(1.0).seq for _ in range(3)]
    sw.close()
    hw = PylonCamera(emulate=True, index=1, trigger="hardware", trigger_source="Line1")
    hw_frame = hw.read(0.2)  # no pulse on Line1: no frame
    hw.close()
    out.update(figures=figures, pairs=len(n_pairs), skew_ms=skew_ms, served=served,
               sw_seqs=sw_seqs, hw_none=hw_frame is None, first_equal=bool(expected.any()))
    out["pair_skew_ok"] = abs(skew_ms) <= 6.0
    out["ok"] = (all(v is True for v in errors.values()) and len(n_pairs) >= 10 and served
                 and sw_seqs == sorted(sw_seqs) and len(set(sw_seqs)) == 3 and hw_frame is None)
    print(json.dumps(out))


if __name__ == "__main__" and sys.argv[1:2] == ["--pylon-child"]:
    _pylon_child(sys.argv[2])
