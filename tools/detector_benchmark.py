"""Spot detection on independent frames: our detector against two references (JSON).

    python -m tools.detector_benchmark [--quick] [--frames N] [--seq N] [--only COND ...]
                                       [--ablate texture|noise|both] [--learn]

Frames come from :mod:`servo.spotframes` (not from :mod:`servo.sim.render`), per condition,
as sequences of one scene with the spot moving along a straight path.  For every condition
and method: median, 99th percentile and max error (px) against the beam centre, spots lost
(a count), false spots (frames without a spot where one was reported), and the time per
frame (ms).  ``hidden_spots`` counts frames whose spot is not in the image
(``servo.spotframes.Frame.hidden``: on tissue a high exposure clips): they count as frames
without a spot (not lost when missed, a false spot when one is reported).  Methods, all in
the same run and on the same frames:

* ``ours``: :class:`servo.detect.SpotDetector` with ``max_size_px=10`` (the frames hold
  spots up to sigma 8 px; the default, 6, is cheaper on the full frame), full-frame
  search on every frame (``detect_full``, stateless) and tracking (``detect``: ROI
  around the last spot; lost and median reported as ``tracking_lost`` /
  ``tracking_median_px``); time of the full frame and of the tracking ROI.
* ``simple_blob``: OpenCV's ``SimpleBlobDetector`` set for one bright blob (thresholds
  30-250 step 10, area 3-6000 px, circularity >= 0.5, inertia >= 0.3); the keypoint on the
  brightest pixel is the spot.
* ``centroid``: intensity-weighted centroid of the pixels above mean + 3 std in a 41x41
  window around the brightest pixel (of a 3x3-blurred image), reported only when that pixel
  is 20 grey levels above the window's median.

``--learn`` makes the tracking detector learn the tissue under the spot
(``learn_background=True``, as the servo loop does); it needs scenes long enough for the
spot to uncover its window (``--seq 60``).

``--ablate`` runs the same frames with a uniform tissue albedo (``texture``), without sensor
noise (``noise``) or both, to tell the error sources apart.

The references see the same 8-bit signal channel as ours (the beam's channel of a BGR or
demosaiced Bayer frame, 16-bit and float frames scaled to 0..255).  Output: strict JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import cv2
import numpy as np

from servo.detect import SpotDetector
from servo.spotframes import CONDITIONS, Frame, make_sequence

_MIN_PEAK = 20.0  # centroid reference: brightest pixel above the window median


def _signal8(frame: Frame) -> np.ndarray:
    """The 8-bit signal the references work on."""
    image = frame.image
    if frame.bayer is not None:
        image = cv2.cvtColor(image, getattr(cv2, f"COLOR_Bayer{frame.bayer}2BGR"))
    if image.ndim == 3:
        image = image[:, :, frame.channel if frame.channel is not None else 1]
    if image.dtype != np.uint8:
        image = np.clip(image.astype(np.float32) * (255.0 / frame.white_level), 0, 255)
        image = np.rint(image).astype(np.uint8)
    return np.ascontiguousarray(image)


def _blob_detector() -> cv2.SimpleBlobDetector:
    p = cv2.SimpleBlobDetector_Params()
    p.filterByColor, p.blobColor = True, 255
    p.minThreshold, p.maxThreshold, p.thresholdStep = 30, 250, 10
    p.minRepeatability = 2
    p.minDistBetweenBlobs = 5
    p.filterByArea, p.minArea, p.maxArea = True, 3, 6000
    p.filterByCircularity, p.minCircularity = True, 0.5
    p.filterByInertia, p.minInertiaRatio = True, 0.3
    p.filterByConvexity = False
    return cv2.SimpleBlobDetector_create(p)


def _simple_blob(detector, image: np.ndarray) -> tuple[float, float] | None:
    keypoints = detector.detect(image)
    if not keypoints:
        return None
    best = max(keypoints, key=lambda k: image[min(max(round(k.pt[1]), 0), image.shape[0] - 1),
                                             min(max(round(k.pt[0]), 0), image.shape[1] - 1)])
    return float(best.pt[0]), float(best.pt[1])


def _centroid(image: np.ndarray, half: int = 20, k: float = 3.0) -> tuple[float, float] | None:
    blurred = cv2.blur(image, (3, 3))
    _, _, _, (x, y) = cv2.minMaxLoc(blurred)
    h, w = image.shape
    x0, x1, y0, y1 = max(x - half, 0), min(x + half + 1, w), max(y - half, 0), min(y + half + 1, h)
    win = image[y0:y1, x0:x1].astype(np.float32)
    if float(blurred[y, x]) - float(np.median(win)) < _MIN_PEAK:
        return None
    weights = np.maximum(win - (win.mean() + k * win.std()), 0.0)
    m = cv2.moments(weights)
    if m["m00"] <= 0:
        return None
    return x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"]


# Spots up to sigma 8 px: the default max_size_px (6) keeps the full-frame search cheaper.
OPTIONS = {"max_size_px": 10.0}


def _ours(frame: Frame, *, learn: bool = False) -> SpotDetector:
    return SpotDetector(
        **OPTIONS,
        channel=frame.channel,
        bayer=frame.bayer,
        white_level=None if frame.image.dtype == np.uint8 else frame.white_level,
        learn_background=learn,
    )


def _stats(errors: list[float], lost: int, false: int, times: list[float]) -> dict:
    e = np.array(errors, float)
    out = {
        "median_px": round(float(np.median(e)), 4) if e.size else None,
        "p99_px": round(float(np.percentile(e, 99)), 4) if e.size else None,
        "max_px": round(float(e.max()), 4) if e.size else None,
        "lost": lost,
        "false_spots": false,
        "full_ms": round(1e3 * float(np.median(times)), 4) if times else None,
    }
    return out


def _score(found, frame: Frame, errors: list[float]) -> tuple[int, int]:
    """(lost, false) increments; appends the error.  A hidden spot (``Frame.hidden``: not
    in the image) counts as no spot: reporting one there is a false spot."""
    truth = frame.truth
    if truth is None or frame.hidden:
        return 0, int(found is not None)
    if found is None:
        return 1, 0
    errors.append(math.hypot(found[0] - truth[0], found[1] - truth[1]))
    return 0, 0


def _timed(fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t


def run_condition(name: str, frames: int, seq: int, ablate: str | None = None,
                  learn: bool = False) -> dict:
    blob = _blob_detector()
    acc = {m: {"errors": [], "lost": 0, "false": 0, "times": []}
           for m in ("ours", "simple_blob", "centroid")}
    track_errors: list[float] = []
    track_lost = track_false = 0
    roi_times: list[float] = []
    crlb: list[float] = []
    done, seed, hidden = 0, 0, 0
    while done < frames:
        sequence = make_sequence(name, seed, min(seq, frames - done), crlb=seed % 3 == 0,
                                 texture=ablate not in ("texture", "both"),
                                 sensor_noise=ablate not in ("noise", "both"))
        seed += 1
        tracker = _ours(sequence[0], learn=learn)
        for frame in sequence:
            done += 1
            hidden += frame.hidden
            if math.isfinite(frame.crlb_px):
                crlb.append(frame.crlb_px)
            detector = _ours(frame)
            spot, dt = _timed(detector.detect_full, frame.image)
            a = acc["ours"]
            a["times"].append(dt)
            lost, false = _score(None if spot is None else (spot.u, spot.v), frame,
                                 a["errors"])
            a["lost"] += lost
            a["false"] += false
            had_track = tracker.last is not None
            tracked, dt = _timed(tracker.detect, frame.image)
            if had_track and tracked is not None:
                roi_times.append(dt)
            lost, false = _score(None if tracked is None else (tracked.u, tracked.v),
                                 frame, track_errors)
            track_lost += lost
            track_false += false
            signal = _signal8(frame)
            for method, fn in (("simple_blob", lambda im: _simple_blob(blob, im)),
                               ("centroid", _centroid)):
                found, dt = _timed(fn, signal)
                a = acc[method]
                a["times"].append(dt)
                lost, false = _score(found, frame, a["errors"])
                a["lost"] += lost
                a["false"] += false
    result = {"description": CONDITIONS[name].description, "frames": done,
              "hidden_spots": hidden,
              "crlb_median_px": round(float(np.median(crlb)), 4) if crlb else None}
    for method, a in acc.items():
        result[method] = _stats(a["errors"], a["lost"], a["false"], a["times"])
    t = np.array(track_errors, float)
    result["ours"].update(
        tracking_median_px=round(float(np.median(t)), 4) if t.size else None,
        tracking_lost=track_lost,
        tracking_false_spots=track_false,
        roi_ms=round(1e3 * float(np.median(roi_times)), 4) if roi_times else None,
    )
    return result


def _grey_timing(repeats: int) -> dict:
    """Full-frame and tracking time on grey 640x480 uint8 frames (best of repeats)."""
    frames = make_sequence("gauss_sigma2-4", 99, 10)
    detector = SpotDetector(**OPTIONS)
    full, roi = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        for f in frames:
            detector.detect_full(f.image)
        full.append((time.perf_counter() - t) / len(frames))
        tracker = SpotDetector(**OPTIONS)
        tracker.detect(frames[0].image)
        t = time.perf_counter()
        for f in frames:
            tracker.detect(f.image)
        roi.append((time.perf_counter() - t) / len(frames))
    return {"full_frame_ms": round(1e3 * min(full), 4), "tracking_roi_ms": round(1e3 * min(roi), 4)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="40 frames per condition")
    parser.add_argument("--frames", type=int, default=None, help="frames per condition (300)")
    parser.add_argument("--seq", type=int, default=10, help="frames per scene (10)")
    parser.add_argument("--only", nargs="*", default=None, help="conditions to run")
    parser.add_argument("--learn", action="store_true",
                        help="tracking learns the tissue under the spot (learn_background, as "
                             "the servo loop does); use with a long --seq")
    parser.add_argument("--ablate", choices=("texture", "noise", "both"), default=None,
                        help="the same frames with a uniform tissue albedo, without sensor "
                             "noise, or both (to tell error sources apart)")
    args = parser.parse_args(argv)
    frames = args.frames or (40 if args.quick else 300)
    if frames < 1 or args.seq < 1:
        parser.error("--frames and --seq must be >= 1")
    names = args.only or list(CONDITIONS)
    unknown = sorted(set(names) - set(CONDITIONS))
    if unknown:
        parser.error(f"unknown conditions {unknown}; known: {sorted(CONDITIONS)}")
    cv2.setNumThreads(1)
    out = {"frames_per_condition": frames, "frames_per_scene": args.seq,
           "ablation": args.ablate, "tracking_learns_background": args.learn,
           "grey_640x480": _grey_timing(3 if args.quick else 10),
           "conditions": {name: run_condition(name, frames, args.seq, args.ablate, args.learn)
                          for name in names}}
    json.dump(out, sys.stdout, indent=1, allow_nan=False)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
