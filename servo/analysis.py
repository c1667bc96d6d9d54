"""Numbers that describe a servo run: convergence, straightness, decay rate."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .loop import Telemetry

__all__ = ["decay_rate", "line_deviation_px", "summarise_run"]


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
