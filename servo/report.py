"""Figures and a JSON summary of a recorded session (like the paper's Figs. 8-9).

    python -m servo.report SESSION [--db PATH] [--out DIR]

``SESSION`` is a session id or ``latest``; ``--db`` defaults to
:func:`servo.recording.default_db_path`, ``--out`` to ``out/session-<id>``. Writes
``image_<camera>.png`` (spot trajectory in the image, u right / v down, desired spots
marked), ``dose.png`` (the fluence on the tissue, when the laser emitted), ``error.png``
(x and y error vs time per camera), ``velocity.png`` (beam angular velocity vs time) and
``laser.png`` (laser state vs time, fault events as vertical lines), then prints a JSON
summary on stdout. Exit code 2 (message on stderr) for a missing database or an unknown
session.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .dose import load_fluence
from .imagestore import session_dir
from .plots import image_plot, pyplot, time_plot
from .recording import default_db_path, events, list_sessions, session_info, telemetry_arrays

__all__ = ["LASER_LEVELS", "SessionError", "desired_spots", "main", "resolve_session",
           "session_arg", "write_report"]

#: Laser states, bottom to top of ``laser.png``.
LASER_LEVELS: dict[str, int] = {"standby": 0, "ready": 1, "emitting": 2}
DEFAULT_SIZE_PX = (640, 480)  # Table II cameras, when the session meta has no image size


def desired_spots(target_px: np.ndarray, *, min_rows: int = 5, max_spots: int = 200
                  ) -> np.ndarray:
    """The desired spots a session held: the target (N, 2) of every run of at least
    ``min_rows`` consecutive identical finite rows (point goals; a path's samples change
    every row, only its end is held). At most ``max_spots`` (the first ones), shape (M, 2).
    """
    tg = np.asarray(target_px, float).reshape(-1, 2)
    if len(tg) == 0:
        return np.empty((0, 2))
    start = np.r_[True, np.any(tg[1:] != tg[:-1], axis=1)]  # NaN rows each start a run
    run = np.cumsum(start) - 1
    length = np.bincount(run)
    firsts = np.flatnonzero(start)
    keep = (length >= min_rows) & np.all(np.isfinite(tg[firsts]), axis=1)
    return tg[firsts[keep]][:max_spots]


def _cameras(tel: Mapping[str, np.ndarray]) -> list[str]:
    stereo = bool(np.any(tel["mode"] == "stereo")) or bool(
        np.any(np.isfinite(tel["right_u"])) or np.any(np.isfinite(tel["right_target_u"])))
    return ["left", "right"] if stereo else ["left"]


def _image_size(meta: Any, camera: str) -> tuple[int, int]:
    try:
        w, h = meta["image_size_px"][camera]
        return int(w), int(h)
    except (KeyError, TypeError, ValueError):
        return DEFAULT_SIZE_PX


def _laser_plot(plt, path: Path, t: np.ndarray, laser: np.ndarray, faults: np.ndarray,
                fault_events: Sequence[Mapping[str, Any]]) -> Path:
    """Laser state vs time (step plot), latched faults shaded, fault events as lines."""
    level = np.array([LASER_LEVELS.get(s, np.nan) for s in laser], float)
    fig, ax = plt.subplots(figsize=(6.4, 3.2), dpi=100)
    ax.step(t, level, where="post", color="tab:red", lw=1.5, label="laser")
    latched = np.array([bool(f) for f in faults], bool)
    if latched.any():
        ax.fill_between(t, -0.5, 2.5, where=latched, step="post", color="orange", alpha=0.25,
                        label="fault latched")
    for k, e in enumerate(fault_events):
        ax.axvline(e["t_s"], color="k", ls="--", lw=1, label="fault event" if k == 0 else None)
        ax.annotate(e["code"], (e["t_s"], 2.45), rotation=90, fontsize=7, va="top",
                    ha="right")
    ax.set_yticks(list(LASER_LEVELS.values()), list(LASER_LEVELS))
    ax.set_ylim(-0.5, 2.5)
    ax.set_xlabel("time (s)")
    ax.set_title("Laser state")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def write_report(db: Path, session_id: int, out: Path) -> dict[str, Any]:
    """Write the figures of one session into ``out`` and return the JSON summary.

    Parameters
    ----------
    db : pathlib.Path
        The sessions database.
    session_id : int
        The session.
    out : pathlib.Path
        Folder for the PNG files (created).

    Returns
    -------
    dict
        ``session_id``, ``mode``, ``started_utc``, ``ended_utc``, ``duration_s``,
        ``n_rows``, ``n_events``, ``n_faults``, ``final_error_px`` (last finite error; None
        when never measured), ``dose`` (the fluence on the tissue after the last stroke of
        emission: ``energy_j``, ``peak_j_cm2``, ``emitting_s``, the spot, the limit and
        ``strokes``; None without emission) and ``files`` (paths written).

    Raises
    ------
    KeyError
        When there is no such session.
    """
    info = session_info(db, session_id)
    tel = telemetry_arrays(db, session_id)
    evts = events(db, session_id)
    out.mkdir(parents=True, exist_ok=True)
    t = tel["t_s"]
    written: list[Path] = []
    cams = _cameras(tel)
    for c in cams:
        traj = np.column_stack([tel[f"{c}_u"], tel[f"{c}_v"]])
        target = np.column_stack([tel[f"{c}_target_u"], tel[f"{c}_target_v"]])
        goals = desired_spots(target)
        moving = len(np.unique(target[np.all(np.isfinite(target), axis=1)], axis=0)) > len(goals)
        written.append(image_plot(out / f"image_{c}.png", traj, goals,
                                  title=f"{c} image, session {session_id}",
                                  size_px=_image_size(info["meta"], c),
                                  desired_px=target if moving else None))
    errors = []
    for c in cams:
        errors += [(tel[f"{c}_err_x"], "-", f"{c} x"), (tel[f"{c}_err_y"], "--", f"{c} y")]
    written.append(time_plot(out / "error.png", t, errors, ylabel="error (px)",
                             title="Error versus time"))
    omegas = [(tel[f"omega_{k}"], "-", f"omega_{k}") for k in "xyz"]
    written.append(time_plot(out / "velocity.png", t, omegas,
                             ylabel="beam angular velocity (rad/s)", title="Mirror velocity"))
    faults = [e for e in evts if e["kind"] == "fault" and e["t_s"] is not None]
    written.append(_laser_plot(pyplot(), out / "laser.png", t, tel["laser"], tel["faults"], faults))
    err = tel["error_px"][np.isfinite(tel["error_px"])]
    strokes = [e for e in evts if e["kind"] == "dose"]
    try:  # the console writes the dose so far at the end of each stroke of emission
        dose = json.loads(strokes[-1]["detail"]) if strokes else None
    except (ValueError, TypeError):
        dose = None
    if dose is not None:
        dose["strokes"] = len(strokes)
    dose_file = session_dir(db, session_id) / "dose.npz"
    if dose_file.exists():
        try:
            written.append(_dose_plot(pyplot(), out / "dose.png", load_fluence(dose_file),
                                      title=f"Fluence on the tissue, session {session_id}"))
        except (OSError, ValueError, KeyError) as exc:
            print(f"servo.report: the dose map {dose_file} is unreadable ({exc})",
                  file=sys.stderr)
    return {
        "session_id": session_id, "mode": info["mode"], "started_utc": info["started_utc"],
        "ended_utc": info["ended_utc"], "duration_s": info["duration_s"],
        "n_rows": int(len(t)), "n_events": len(evts),
        "n_faults": sum(e["kind"] == "fault" for e in evts),
        "final_error_px": float(err[-1]) if len(err) else None,
        "dose": dose,
        "files": [str(p) for p in written],
    }


def _dose_plot(plt: Any, path: Path, dose: Mapping[str, Any], *, title: str) -> Path:
    """The fluence map (J/cm^2) in tissue coordinates (mm), cropped to where dose fell."""
    F = dose["fluence_j_cm2"]
    cell, (x0, y0) = dose["cell_mm"], dose["origin_mm"]
    rows, cols = np.nonzero(F > 0)
    fig, ax = plt.subplots(figsize=(6.0, 5.0))
    if len(rows):
        pad = 10
        r0, r1 = max(rows.min() - pad, 0), min(rows.max() + pad + 1, F.shape[0])
        c0, c1 = max(cols.min() - pad, 0), min(cols.max() + pad + 1, F.shape[1])
        sub = F[r0:r1, c0:c1]
        extent = (x0 + c0 * cell, x0 + c1 * cell, y0 + r1 * cell, y0 + r0 * cell)
        im = ax.imshow(sub, extent=extent, cmap="inferno", interpolation="nearest")
        fig.colorbar(im, ax=ax, label="fluence (J/cm²)")
    s = dose.get("summary", {})
    limit = s.get("max_fluence_j_cm2")
    ax.set_title(f"{title}\n{s.get('energy_j', 0):.2f} J, peak {s.get('peak_j_cm2', 0):.0f} "
                 f"J/cm²" + (f", limit {limit:g}" if limit else ""), fontsize=9)
    ax.set_xlabel("tissue x (mm)")
    ax.set_ylabel("tissue y (mm)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def session_arg(text: str) -> int | str:
    """argparse type of a SESSION argument: an id (>= 1) or ``'latest'``."""
    if text == "latest":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a session id or 'latest': {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"session ids start at 1, got {value}")
    return value


class SessionError(LookupError):
    """No such session, or no readable database (the CLIs' exit code 2, with the reason)."""


def resolve_session(db: Path, session: int | str) -> int:
    """A session id from an id or ``'latest'`` (:class:`SessionError` with the reason)."""
    if not db.is_file():
        raise SessionError(f"no sessions database at {db}")
    try:
        sessions = list_sessions(db)
    except (ValueError, sqlite3.DatabaseError) as exc:
        raise SessionError(f"cannot read {db}: {exc}") from exc
    if session == "latest":
        if not sessions:
            raise SessionError(f"no sessions in {db}")
        return int(sessions[0]["id"])
    if session not in {s["id"] for s in sessions}:
        raise SessionError(f"no session {session} in {db} (sessions: "
                           f"{', '.join(str(s['id']) for s in sessions[:10]) or 'none'}"
                           f"{', ...' if len(sessions) > 10 else ''})")
    return int(session)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m servo.report", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", type=session_arg, metavar="SESSION",
                    help="session id, or 'latest'")
    ap.add_argument("--db", type=Path, default=None,
                    help=f"sessions database (default {default_db_path()})")
    ap.add_argument("--out", type=Path, default=None,
                    help="folder for the figures (default out/session-<id>)")
    args = ap.parse_args(argv)
    db: Path = args.db if args.db is not None else default_db_path()

    def fail(message: str) -> int:
        print(f"servo.report: {message}", file=sys.stderr)
        return 2

    try:
        sid = resolve_session(db, args.session)
    except SessionError as exc:
        return fail(str(exc))
    out = args.out if args.out is not None else Path("out") / f"session-{sid}"
    summary = write_report(db, sid, out)
    print(json.dumps(summary, indent=2, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
