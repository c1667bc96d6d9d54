"""Numbers that describe a servo run: convergence, straightness, decay rate."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .loop import Telemetry

__all__ = ["cross_track_and_progress_px", "decay_rate", "line_deviation_px",
           "path_tracking_stats", "summarise_run"]


def line_deviation_px(traj_px: np.ndarray, start_px: np.ndarray, goal_px: np.ndarray) -> float:
    """Largest distance (px) of an image trajectory (N, 2) from the straight start-goal line."""
    a = np.asarray(start_px, float)
    d = np.asarray(goal_px, float) - a
    L = np.linalg.norm(d)
    if L == 0:
        return float(np.max(np.linalg.norm(traj_px - a, axis=1)))
    normal = np.array([-d[1], d[0]]) / L
    return float(np.max(np.abs((np.asarray(traj_px) - a) @ normal)))


def decay_rate(t_s: np.ndarray, err_px: np.ndarray, *, lo_frac: float = 0.02,
               hi_frac: float = 0.8) -> float:
    """Exponential decay rate (1/s) of an error norm: slope of ``-log(err)`` fitted where the
    error lies between ``lo_frac`` and ``hi_frac`` of its initial value (away from the start
    transient and the noise floor)."""
    t = np.asarray(t_s, float)
    e = np.asarray(err_px, float)
    e0 = e[0]
    keep = (e < hi_frac * e0) & (e > lo_frac * e0)
    if keep.sum() < 5:
        raise ValueError("not enough samples in the decay window to fit a rate")
    slope, _ = np.polyfit(t[keep], np.log(e[keep]), 1)
    return float(-slope)


def summarise_run(tel: Sequence[Telemetry], gain: float, *, camera: str = "left") -> dict:
    """JSON summary of a point-to-point run (the goal of the first record)."""
    t = np.array([r.t_s for r in tel])
    err = np.array([np.nan if r.error_px is None else r.error_px for r in tel])
    conv = [i for i, r in enumerate(tel) if r.event == "converged"]
    traj = {c: np.array([r.spots[c] for r in tel if r.spots.get(c) is not None])
            for c in tel[0].spots}
    goal = {c: np.array(tel[0].targets[c]) for c in tel[0].targets}
    dev = {c: line_deviation_px(traj[c], traj[c][0], goal[c]) for c in traj}
    rate = decay_rate(t, err)
    return {
        "mode": tel[0].mode,
        "converged": bool(conv),
        "iterations_to_converge": conv[0] + 1 if conv else None,
        "seconds_to_converge": float(t[conv[0]] + (t[1] - t[0])) if conv else None,
        "initial_error_px": float(err[0]),
        "final_error_px": float(err[-1]),
        "move_px": {c: float(np.linalg.norm(goal[c] - traj[c][0])) for c in traj},
        "max_line_deviation_px": dev,
        "decay_rate_per_s": rate,
        "gain_per_s": gain,
        "decay_rate_over_gain": rate / gain,
    }


def cross_track_and_progress_px(points_px: np.ndarray, path_px: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray]:
    """Cross-track distance (N,) of each point (N, 2) to a polyline (M, 2), and the progress:
    the arc length (N,) of its closest point along the polyline (for one point's distance
    alone see :func:`servo.goals.distance_to_polyline_px`)."""
    p = np.asarray(points_px, float)[:, None, :]
    a = np.asarray(path_px, float)[:-1][None]
    b = np.asarray(path_px, float)[1:][None]
    ab = b - a
    L2 = np.maximum((ab**2).sum(-1), 1e-12)
    t = np.clip(((p - a) * ab).sum(-1) / L2, 0.0, 1.0)
    closest = a + t[..., None] * ab
    d = np.linalg.norm(p - closest, axis=-1)
    k = np.argmin(d, axis=1)
    seg_len = np.sqrt(L2[0])
    s0 = np.concatenate([[0.0], np.cumsum(seg_len)])[:-1]
    rows = np.arange(len(k))
    return d[rows, k], s0[k] + t[rows, k] * seg_len[k]


def path_tracking_stats(t_s: np.ndarray, traj_px: np.ndarray, path_px: np.ndarray,
                        speed_px_s: float) -> dict:
    """Cross-track error and spot speed of a path-following run.

    The speed is the slope of the arc-length progress against time over the middle 80 % of
    the path (away from the start and end transients).
    """
    t = np.asarray(t_s, float)
    d, s = cross_track_and_progress_px(traj_px, path_px)
    length = float(np.sum(np.linalg.norm(np.diff(path_px, axis=0), axis=1)))
    mid = (s > 0.1 * length) & (s < 0.9 * length)
    if mid.sum() < 5:
        raise ValueError("too few samples along the path to measure the speed")
    speed = float(np.polyfit(t[mid], s[mid], 1)[0])
    return {
        "cross_track_mean_px": float(d[mid].mean()),
        "cross_track_max_px": float(d[mid].max()),
        "speed_px_s": speed,
        "speed_error_rel": abs(speed - speed_px_s) / speed_px_s,
        "length_px": length,
    }
