"""The figures shared by :mod:`servo.simulate` and :mod:`servo.report` (PNG, matplotlib Agg).

Image-plane figures have u to the right and v down, (0, 0) the centre of the top-left pixel.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["image_plot", "pyplot", "time_plot"]


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def image_plot(path: Path, traj_px: np.ndarray, goals_px: np.ndarray, *, title: str,
               frame: np.ndarray | None = None, size_px: tuple[int, int] = (640, 480),
               desired_px: np.ndarray | None = None) -> Path:
    """One image-plane figure written to ``path``.

    Parameters
    ----------
    path : pathlib.Path
        The PNG file.
    traj_px : numpy.ndarray
        (N, 2) spot trajectory, NaN rows where the spot was not seen; its first seen point
        is marked "initial".
    goals_px : numpy.ndarray
        (M, 2) desired spot(s), marked.
    title : str
        The figure's title.
    frame : numpy.ndarray, optional
        A BGR image drawn underneath.
    size_px : tuple of int
        Image width and height (px).
    desired_px : numpy.ndarray, optional
        (K, 2) a moving desired spot (a path), dashed.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    plt = pyplot()
    w, h = size_px
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=100)
    if frame is not None:
        ax.imshow(frame[..., ::-1], extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    ax.plot(traj_px[:, 0], traj_px[:, 1], "b-", lw=1.5, label="spot trajectory")
    seen = traj_px[np.all(np.isfinite(traj_px), axis=1)]
    if len(seen):
        ax.plot(*seen[0], "*", color="orange", ms=12, label="initial")
    if desired_px is not None:
        ax.plot(desired_px[:, 0], desired_px[:, 1], "r--", lw=1, label="desired path")
    ax.plot(goals_px[:, 0], goals_px[:, 1], "r+", ms=14, mew=2, label="desired")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize=8)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def time_plot(path: Path, t: np.ndarray, series: Sequence[tuple[np.ndarray, str, str]], *,
              ylabel: str, title: str) -> Path:
    """Curves against time written to ``path``.

    Parameters
    ----------
    path : pathlib.Path
        The PNG file.
    t : numpy.ndarray
        (N,) times (s).
    series : sequence of (values, line style, label)
        The curves, each (N,).
    ylabel, title : str
        Axis label and figure title.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    for values, style, label in series:
        ax.plot(t, values, style, label=label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path
