"""The REST routes (``APIRouter``): reads, and the commands of :data:`.commands.COMMANDS`
at their table's method and path."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import BaseModel

from servo import imagestore, recording

from ..runtime import CommandError
from .commands import COMMANDS
from .dependencies import ApiContext, Context
from .models import (
    Camera,
    ConfigPatch,
    DosePatch,
    HeartbeatIn,
    PathIn,
    PatternIn,
    SessionId,
    TargetIn,
    TargetsIn,
    ZoneId,
    ZoneIn,
    ZoneRef,
)
from .security import client_of, require_token

__all__ = ["commands", "page", "reads", "sessions", "db_or_404", "session_info_or_404",
           "session_or_404"]

page = APIRouter()
reads = APIRouter(prefix="/api", dependencies=[Depends(require_token)])
commands = APIRouter(dependencies=[Depends(require_token)])
sessions = APIRouter(prefix="/api", dependencies=[Depends(require_token)])


def _run(name: str, request: Request, ctx: ApiContext, body: BaseModel | None = None, *,
         received_s: float | None = None) -> Any:
    """A REST command through the executor; a refusal becomes its HTTP status."""
    try:
        return ctx.executor.execute(name, client_of(request), body, received_s=received_s)
    except CommandError as exc:
        raise HTTPException(exc.status, exc.message) from exc


def _read(fn: Callable[[], Any]) -> Any:
    """A read the console may refuse (:class:`CommandError`): its refusal as HTTP status."""
    try:
        return fn()
    except CommandError as exc:
        raise HTTPException(exc.status, exc.message) from exc


def _route(name: str, summary: str):
    """Register on :data:`commands` at the table's method and path for ``name``."""
    spec = COMMANDS[name]
    return commands.api_route(spec.path, methods=[spec.method], summary=summary)


# -- the page -------------------------------------------------------------------------------
@page.get("/", include_in_schema=False)
def index(request: Request) -> FileResponse:
    return FileResponse(request.app.state.static_dir / "index.html")


# -- reads ----------------------------------------------------------------------------------
@reads.get("/state", summary="Servo, laser and fault snapshot")
def get_state(ctx: Context) -> dict:
    return ctx.executor.state()


@reads.get("/info", summary="Cameras, calibration, viser URL")
def get_info(ctx: Context) -> dict:
    console = ctx.console
    cal = console.calibration
    return {
        "cameras": {c: {"width": w, "height": h} for c, (w, h) in console.size_px.items()},
        "viser_url": ctx.viser_url,
        # The loop process's own presence socket (app.presence_socket), when it has one:
        # the page's heartbeat worker connects there instead of to /ws.
        "presence_port": ctx.presence_port,
        "calibration": {c: {"residual_rms_px": cc.residual_rms_px,
                            "n_inliers": cc.n_inliers} for c, cc in cal.cameras.items()},
        "F_left_right": None if cal.F_left_right is None else cal.F_left_right.tolist(),
        "period_s": console.options.period_s,
        "safety": console.safety_json(),
    }


@reads.get("/zones", summary="No-fire zones")
def get_zones(ctx: Context) -> dict:
    return ctx.console.zones()


@reads.get("/config", summary="Mode, law, gain, tolerance")
def get_config(ctx: Context) -> dict:
    return ctx.console.config()


@reads.get("/telemetry", summary="Recent telemetry records")
def get_telemetry(ctx: Context,
                  since: Annotated[float | None, Query(allow_inf_nan=False)] = None,
                  max_records: Annotated[int, Query(ge=1, le=5000)] = 1000) -> dict:
    recs = ctx.console.history(since)
    step = max(1, len(recs) // max_records)
    return {"records": [r.to_json() for r in recs[::step]]}


@reads.get("/presence", summary="Heartbeat gaps as they reached the server")
def get_presence(ctx: Context,
                 since: Annotated[float | None, Query(
                     allow_inf_nan=False, description="console clock (s, CLOCK_MONOTONIC): "
                     "only heartbeats after it; default the last 10 s")] = None) -> dict:
    """Gaps (ms) between consecutive heartbeats of the controlling client, measured where
    they arrive: ``{n, last_gap_ms, p50_gap_ms, p99_gap_ms, max_gap_ms, age_ms}``."""
    return ctx.console.heartbeat_summary(since)


@reads.get("/dose", summary="Dose on the tissue: totals and the fluence grid")
def get_dose(ctx: Context, stride: Annotated[int, Query(ge=1, le=100)] = 4) -> JSONResponse:
    """Totals (``energy_j``, ``peak_j_cm2``, ``emitting_s``, ``at_spot_j_cm2``, the spot and
    the limit) and the grid ``fluence_j_cm2`` (J/cm^2, rows along the tissue's y) with every
    ``stride``-th cell; 409 when the calibration has no lengths."""
    out = _read(lambda: ctx.console.dose_map(stride=stride))
    # Up to 160 000 numbers: json.dumps directly (FastAPI's encoder walks every one).
    return JSONResponse(out)


@reads.get("/dose/overlay/{camera}.png", summary="The fluence as a heat map over an image",
           response_class=Response, responses={200: {"content": {"image/png": {}}}})
def get_dose_overlay(camera: Camera, ctx: Context) -> Response:
    png = _read(lambda: ctx.console.dose_overlay_png(camera))
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})


# -- commands (one route each, at the command table's method and path) -----------------------
@_route("target", "Set the desired spot (a click)")
def post_target(body: TargetIn, request: Request, ctx: Context) -> dict:
    return _run("target", request, ctx, body)


@_route("targets", "Targets visited in order")
def post_targets(body: TargetsIn, request: Request, ctx: Context) -> dict:
    return _run("targets", request, ctx, body)


@_route("path", "Follow a drawn path at constant speed")
def post_path(body: PathIn, request: Request, ctx: Context) -> dict:
    return _run("path", request, ctx, body)


@_route("pattern", "Scan a pattern (line, arc, circle, spiral, raster) like a path")
def post_pattern(body: PatternIn, request: Request, ctx: Context) -> dict:
    return _run("pattern", request, ctx, body)


@_route("servo_start", "Start servoing")
def servo_start(request: Request, ctx: Context) -> dict:
    return _run("servo_start", request, ctx)


@_route("servo_stop", "Stop servoing, hold the mirror")
def servo_stop(request: Request, ctx: Context) -> dict:
    return _run("servo_stop", request, ctx)


@_route("stop", "STOP: laser standby, mirror held, targets cleared; latched")
def stop_now(request: Request, ctx: Context) -> dict:
    return _run("stop", request, ctx)


@_route("reset", "Clear the latched stop and faults (409 if a cause remains)")
def stop_reset(request: Request, ctx: Context) -> dict:
    return _run("reset", request, ctx)


@_route("arm", "Treatment laser STANDBY -> READY")
def laser_arm(request: Request, ctx: Context) -> dict:
    return _run("arm", request, ctx)


@_route("disarm", "Treatment laser -> STANDBY")
def laser_disarm(request: Request, ctx: Context) -> dict:
    return _run("disarm", request, ctx)


@_route("heartbeat", "Operator presence every 100 ms; fire = hold-to-fire pressed")
def heartbeat(body: HeartbeatIn, request: Request, ctx: Context) -> dict:
    return _run("heartbeat", request, ctx, body, received_s=time.monotonic())


@_route("control_release", "Give up the control lease (others may take it at once)")
def control_release(request: Request, ctx: Context) -> dict:
    return _run("control_release", request, ctx)


@_route("recover", "Move the mirror back to where the spot was last seen")
def mirror_recover(request: Request, ctx: Context) -> dict:
    return _run("recover", request, ctx)


@_route("zone_add", "Add a no-fire zone (polygon, px)")
def post_zone(body: ZoneIn, request: Request, ctx: Context) -> dict:
    return _run("zone_add", request, ctx, body)


@_route("zones_clear", "Delete every no-fire zone")
def delete_zones(request: Request, ctx: Context) -> dict:
    return _run("zones_clear", request, ctx)


@_route("zone_delete", "Delete one no-fire zone")
def delete_zone(zone: ZoneId, request: Request, ctx: Context) -> dict:
    # The path parameter has the body field's name: the page fills {zone} from {zone: id}.
    return _run("zone_delete", request, ctx, ZoneRef(zone=zone))


@_route("clear", "Clear targets and paths")
def clear(request: Request, ctx: Context) -> dict:
    return _run("clear", request, ctx)


@_route("undo", "Drop the last queued target or path")
def undo(request: Request, ctx: Context) -> dict:
    return _run("undo", request, ctx)


@_route("config", "Change mode, law, gain, tolerance")
def patch_config(body: ConfigPatch, request: Request, ctx: Context) -> dict:
    return _run("config", request, ctx, body)


@_route("dose_set", "Treatment power, spot diameter and the fluence limit")
def patch_dose(body: DosePatch, request: Request, ctx: Context) -> dict:
    return _run("dose_set", request, ctx, body)


@_route("dose_clear", "Zero the dose map (a new treatment area)")
def delete_dose(request: Request, ctx: Context) -> dict:
    return _run("dose_clear", request, ctx)


# -- recorded sessions ----------------------------------------------------------------------
def db_or_404(ctx: ApiContext) -> str:
    """The sessions database (404 when recording is off)."""
    path = ctx.console.options.db_path
    if path is None:
        raise HTTPException(404, "recording is off (start the console with --db PATH)")
    return path


def session_info_or_404(ctx: ApiContext, session_id: int, *,
                        flush: bool = True) -> tuple[str, dict]:
    """The database holding session ``session_id`` and the session's summary (404 when
    there is none); with ``flush``, read after the recorder wrote what it had queued."""
    path = db_or_404(ctx)
    if flush:
        flush_recorder(ctx)
    try:
        return path, recording.session_info(path, session_id)
    except KeyError as exc:
        raise HTTPException(404, f"no session {session_id}") from exc


def session_or_404(ctx: ApiContext, session_id: int, *, flush: bool = True) -> str:
    """The database holding session ``session_id`` (see :func:`session_info_or_404`)."""
    return session_info_or_404(ctx, session_id, flush=flush)[0]


def flush_recorder(ctx: ApiContext) -> None:
    """Let the recorder write what it queued before a session is read."""
    ctx.console.flush_recording(timeout_s=2.0)


@sessions.get("/sessions", summary="Recorded sessions, newest first")
def get_sessions(ctx: Context) -> dict:
    path = db_or_404(ctx)
    flush_recorder(ctx)
    listed = recording.list_sessions(path)
    frames = imagestore.frame_counts(path)
    for s in listed:
        s["n_frames"] = frames.get(s["id"], 0)
    return {"db": path, "current": ctx.console.session_id,
            "sessions": listed}


@sessions.get("/sessions/{session_id}",
              summary="A session: configuration, calibration, events, audit log")
def get_session(session_id: SessionId, ctx: Context,
                audit_limit: Annotated[int, Query(ge=1, le=100_000)] = 1000) -> dict:
    path, info = session_info_or_404(ctx, session_id)
    info["events"] = recording.events(path, session_id)
    info["audit"] = recording.audit_log(path, session_id, limit=audit_limit)
    return info
