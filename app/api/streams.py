"""Streams: the latest frame (JPEG), live MJPEG, a session's telemetry (CSV) and export
(MCAP)."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path as FsPath
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Path, Query
from fastapi.responses import FileResponse, Response, StreamingResponse
from starlette.background import BackgroundTask

from servo import export, imagestore, recording

from ..runtime import CommandError
from .dependencies import ApiContext, Context
from .models import SessionId
from .routes import session_or_404
from .security import require_token

__all__ = ["router"]

router = APIRouter(prefix="/api", dependencies=[Depends(require_token)])


def _camera_or_404(ctx: ApiContext, camera: str) -> str:
    if camera not in ctx.console.size_px:
        raise HTTPException(404, f"no camera {camera!r} (cameras: left, right)")
    return camera


@router.get("/sessions/{session_id}/telemetry.csv",
            summary="A session's telemetry at the loop rate (CSV)",
            response_class=StreamingResponse)
def get_session_csv(session_id: SessionId, ctx: Context) -> StreamingResponse:
    path = session_or_404(ctx, session_id)
    return StreamingResponse(
        recording.iter_telemetry_csv(path, session_id), media_type="text/csv",
        headers={"Content-Disposition":
                 f'attachment; filename="session-{session_id}-telemetry.csv"'})


@router.get("/sessions/{session_id}/export.mcap",
            summary="A session as ROS 2 MCAP (telemetry, images, events; see servo.export)",
            response_class=FileResponse)
def get_session_mcap(session_id: SessionId, ctx: Context) -> FileResponse:
    path = session_or_404(ctx, session_id)
    tmp = tempfile.mkdtemp(prefix="laser-export-")
    out = FsPath(tmp) / f"session-{session_id}.mcap"
    try:
        export.export_session(FsPath(path), session_id, "mcap", out)
    except export.ExportError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise HTTPException(500, str(exc)) from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return FileResponse(out, media_type="application/octet-stream",
                        filename=out.name, headers={"Cache-Control": "no-store"},
                        background=BackgroundTask(shutil.rmtree, tmp, True))


@router.get("/sessions/{session_id}/replay.json",
            summary="A session for the replay page: telemetry at most `hz` rows/s, frame list")
def get_session_replay(session_id: SessionId, ctx: Context,
                       hz: Annotated[float, Query(ge=0.1, le=1000)] = 50.0) -> dict:
    path = session_or_404(ctx, session_id)
    tel = recording.telemetry_arrays(path, session_id)
    t = tel["t_s"]
    step = 1
    if len(t) > 1 and t[-1] > t[0]:
        # rows per second of the recording over the rate asked, never more than all rows
        step = int(min(len(t), max(1.0, round((len(t) - 1) / (t[-1] - t[0]) / hz))))
    keep = slice(None, None, step)

    def col(name: str) -> list:
        a = tel[name][keep]
        if a.dtype == object:
            return [None if x is None else str(x) for x in a]
        return [None if not np.isfinite(x) else round(float(x), 4) for x in a]

    names = ("t_s", "iteration", "laser", "state", "faults", "left_u", "left_v", "right_u",
             "right_v", "left_target_u", "left_target_v", "right_target_u", "right_target_v",
             "left_err_x", "left_err_y", "right_err_x", "right_err_y", "error_px",
             "omega_x", "omega_y", "omega_z")
    frames = {c: [[r["frame_index"], r["t_s"], r["iteration"]]
                  for r in imagestore.frame_rows(path, session_id, c)]
              for c in imagestore.cameras(path, session_id)}
    info = recording.session_info(path, session_id)
    return {"session": session_id, "started_utc": info["started_utc"], "mode": info["mode"],
            "image_size_px": (info["meta"] or {}).get("image_size_px"),
            "telemetry": {n: col(n) for n in names}, "frames": frames,
            "events": recording.events(path, session_id)}


@router.get("/sessions/{session_id}/frames/{camera}/{index}",
            summary="One recorded camera frame (JPEG or PNG, as stored)",
            response_class=Response)
def get_session_frame(session_id: SessionId, camera: str, index: Annotated[int, Path(ge=0)],
                      ctx: Context) -> Response:
    # No flush: the replay page asks for one frame per image it shows, without waiting.
    path = session_or_404(ctx, session_id, flush=False)
    rows = imagestore.frame_rows(path, session_id, camera)
    if index >= len(rows):
        raise HTTPException(404, f"no frame {index} of camera {camera!r} in session "
                                 f"{session_id} ({len(rows)} frames)")
    row = rows[index]
    try:
        data = imagestore.read_encoded(path, row)
    except OSError as exc:
        raise HTTPException(410, f"the image is gone ({exc})") from exc
    return Response(data, media_type="image/jpeg" if row["codec"] == "jpeg" else "image/png",
                    headers={"Cache-Control": "private, max-age=3600"})


@router.get("/frames/{camera}.jpg", summary="Latest frame (JPEG)", response_class=Response)
def get_frame(camera: str, ctx: Context) -> Response:
    data = ctx.console.latest_jpeg(_camera_or_404(ctx, camera))
    if data is None:
        raise HTTPException(503, "no frame yet")
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})


@router.get("/stream/{camera}", summary="Live MJPEG stream", response_class=StreamingResponse)
def get_stream(camera: str, ctx: Context) -> StreamingResponse:
    cam = _camera_or_404(ctx, camera)
    console = ctx.console

    def frames() -> Iterator[bytes]:
        seq = 0
        if not console.running:
            return
        while True:
            try:
                new_seq, data = console.wait_jpeg(cam, seq)
            except CommandError:  # shutting down, or the loop process is gone
                return
            # No new frame within the wait (or the encoder stopped): the console stopped?
            # (Asked only then: with --loop-process each question is a call to the loop
            # process, and the frames come 30 times a second per stream.)
            if data is None or new_seq == seq:
                if not console.running:
                    return
                continue
            seq = new_seq
            yield (b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                   + str(len(data)).encode() + b"\r\n\r\n" + data + b"\r\n")

    return StreamingResponse(frames(), media_type="multipart/x-mixed-replace; boundary=frame",
                             headers={"Cache-Control": "no-store"})
