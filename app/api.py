"""HTTP / WebSocket API of the surgeon console (FastAPI). OpenAPI at ``/docs``.

Every ``/api`` route and ``/ws`` need the access token: ``Authorization: Bearer <token>``
or ``?token=<token>`` (for ``<img>`` sources and the WebSocket, which cannot set headers).
Missing token: 401; wrong token: 403.
"""

from __future__ import annotations

import asyncio
import json
import logging
import secrets
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Query, Request, WebSocket
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect, WebSocketState

from .runtime import CommandError, Console

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
TELEMETRY_HZ = 40.0

Camera = Literal["left", "right"]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Point = Annotated[list[Finite], Field(min_length=2, max_length=2)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TargetIn(_Strict):
    camera: Camera
    u: Finite = Field(description="column, px; (0, 0) is the centre of the top-left pixel")
    v: Finite = Field(description="row, px")
    correct: bool = Field(False, description="stereo: correct the matched target in this "
                                             "camera instead of setting a new one")


class TargetsIn(_Strict):
    camera: Camera
    points: list[Point] = Field(min_length=1, max_length=2000)


class PathIn(_Strict):
    camera: Camera
    points: list[Point] = Field(min_length=2, max_length=2000)
    speed_px_s: Finite | None = Field(None, gt=0, le=2000)
    speed_mm_s: Finite | None = Field(None, gt=0, le=100)
    preview: bool = False


class ConfigPatch(_Strict):
    mode: Literal["mono", "stereo"] | None = None
    law: Literal["geodesic", "linear"] | None = None
    gain: Finite | None = Field(None, gt=0, le=200)
    tolerance_px: Finite | None = Field(None, gt=0, le=50)


class Command(BaseModel):
    """A WebSocket command: ``{"type": ..., "id": ..., ...fields of the REST body}``."""

    model_config = ConfigDict(extra="allow")
    type: str
    id: int | str | None = None


def _token_from(request_headers: Any, query_params: Any) -> str | None:
    auth = request_headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value:
            return value.strip()
    return query_params.get("token")


def create_app(console: Console, *, token: str, viser_url: str | None = None,
               allowed_origins: tuple[str, ...] = ()) -> FastAPI:
    """The FastAPI app around a (started or not) :class:`Console`."""
    app = FastAPI(title="Laser visual servoing console",
                  description="Surgeon console for laser visual servoing through a mirror "
                              "(Odira et al., Robotica 2022). All /api routes need the token.",
                  version="0.1.0")

    def check_token(presented: str | None) -> None:
        if not presented:
            raise HTTPException(401, "missing access token (Authorization: Bearer <token>)",
                                headers={"WWW-Authenticate": "Bearer"})
        if not secrets.compare_digest(presented.encode(), token.encode()):
            raise HTTPException(403, "wrong access token")

    def auth(request: Request) -> None:
        check_token(_token_from(request.headers, request.query_params))

    def run(fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except CommandError as exc:
            raise HTTPException(exc.status, exc.message) from exc

    api = [Depends(auth)]

    @app.exception_handler(CommandError)
    async def _command_error(_: Request, exc: CommandError) -> JSONResponse:
        return JSONResponse({"detail": exc.message}, status_code=exc.status)

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html")

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/api/state", dependencies=api, summary="Servo state snapshot")
    def get_state() -> dict:
        return console.state()

    @app.get("/api/info", dependencies=api, summary="Cameras, calibration, viser URL")
    def get_info() -> dict:
        cal = console.calibration
        return {
            "cameras": {c: {"width": w, "height": h} for c, (w, h) in console.size_px.items()},
            "viser_url": viser_url,
            "calibration": {c: {"residual_rms_px": cc.residual_rms_px,
                                "n_inliers": cc.n_inliers} for c, cc in cal.cameras.items()},
            "F_left_right": None if cal.F_left_right is None else cal.F_left_right.tolist(),
            "period_s": console.loop.config.period_s,
        }

    @app.post("/api/target", dependencies=api, summary="Set the desired spot (a click)")
    def post_target(body: TargetIn) -> dict:
        return run(console.set_target, body.camera, body.u, body.v, correct=body.correct)

    @app.post("/api/targets", dependencies=api, summary="Targets visited in order")
    def post_targets(body: TargetsIn) -> dict:
        return run(console.set_targets, body.camera, body.points)

    @app.post("/api/path", dependencies=api, summary="Follow a drawn path at constant speed")
    def post_path(body: PathIn) -> dict:
        return run(console.set_path, body.camera, body.points, speed_px_s=body.speed_px_s,
                   speed_mm_s=body.speed_mm_s, preview=body.preview)

    @app.post("/api/servo/start", dependencies=api, summary="Start servoing")
    def servo_start() -> dict:
        return run(console.start_servo)

    @app.post("/api/servo/stop", dependencies=api, summary="Stop servoing, hold the mirror")
    def servo_stop() -> dict:
        return run(console.stop_servo)

    @app.post("/api/stop", dependencies=api, summary="Immediate stop: hold, clear targets")
    def stop_now() -> dict:
        return run(console.emergency_stop)

    @app.post("/api/clear", dependencies=api, summary="Clear targets and paths")
    def clear() -> dict:
        return run(console.clear)

    @app.post("/api/undo", dependencies=api, summary="Drop the last queued target or path")
    def undo() -> dict:
        return run(console.undo)

    @app.get("/api/config", dependencies=api, summary="Mode, law, gain, tolerance")
    def get_config() -> dict:
        return console.config()

    @app.patch("/api/config", dependencies=api, summary="Change mode, law, gain, tolerance")
    def patch_config(body: ConfigPatch) -> dict:
        return run(console.configure, **body.model_dump(exclude_none=True))

    @app.get("/api/telemetry", dependencies=api, summary="Recent telemetry records")
    def get_telemetry(since: Annotated[float | None, Query(allow_inf_nan=False)] = None,
                      max_records: Annotated[int, Query(ge=1, le=5000)] = 1000) -> dict:
        recs = console.history(since)
        step = max(1, len(recs) // max_records)
        return {"records": [r.to_json() for r in recs[::step]]}

    def camera_or_404(camera: str) -> str:
        if camera not in console.size_px:
            raise HTTPException(404, f"no camera {camera!r} (cameras: left, right)")
        return camera

    @app.get("/api/frames/{camera}.jpg", dependencies=api, summary="Latest frame (JPEG)",
             response_class=Response)
    def get_frame(camera: str) -> Response:
        data = console.latest_jpeg(camera_or_404(camera))
        if data is None:
            raise HTTPException(503, "no frame yet")
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

    @app.get("/api/stream/{camera}", dependencies=api, summary="Live MJPEG stream",
             response_class=StreamingResponse)
    def get_stream(camera: str) -> StreamingResponse:
        cam = camera_or_404(camera)

        def frames():
            seq = 0
            while console.running:
                seq, data = console.wait_jpeg(cam, seq)
                if data is None:
                    continue
                yield (b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                       + str(len(data)).encode() + b"\r\n\r\n" + data + b"\r\n")

        return StreamingResponse(frames(), media_type="multipart/x-mixed-replace; "
                                                        "boundary=frame",
                                 headers={"Cache-Control": "no-store"})

    # -- WebSocket ----------------------------------------------------------------------------
    handlers = {
        "target": (TargetIn, lambda b: console.set_target(b.camera, b.u, b.v,
                                                          correct=b.correct)),
        "targets": (TargetsIn, lambda b: console.set_targets(b.camera, b.points)),
        "path": (PathIn, lambda b: console.set_path(b.camera, b.points,
                                                    speed_px_s=b.speed_px_s,
                                                    speed_mm_s=b.speed_mm_s,
                                                    preview=b.preview)),
        "config": (ConfigPatch, lambda b: console.configure(**b.model_dump(exclude_none=True))),
        "servo_start": (None, lambda _: console.start_servo()),
        "servo_stop": (None, lambda _: console.stop_servo()),
        "stop": (None, lambda _: console.emergency_stop()),
        "clear": (None, lambda _: console.clear()),
        "undo": (None, lambda _: console.undo()),
        "state": (None, lambda _: console.state()),
    }

    def handle_command(raw: str) -> dict:
        try:
            msg = json.loads(raw)
            cmd = Command.model_validate(msg)
        except (ValueError, TypeError) as exc:
            return {"type": "reply", "id": None, "ok": False, "status": 422,
                    "error": f"malformed command: {exc}"}
        entry = handlers.get(cmd.type)
        if entry is None:
            return {"type": "reply", "id": cmd.id, "ok": False, "status": 422,
                    "error": f"unknown command type {cmd.type!r}; one of {sorted(handlers)}"}
        model, fn = entry
        try:
            body = None
            if model is not None:
                fields = {k: v for k, v in msg.items() if k not in ("type", "id")}
                body = model.model_validate(fields)
            return {"type": "reply", "id": cmd.id, "ok": True, "result": fn(body)}
        except CommandError as exc:
            return {"type": "reply", "id": cmd.id, "ok": False, "status": exc.status,
                    "error": exc.message}
        except ValueError as exc:  # pydantic ValidationError is a ValueError
            return {"type": "reply", "id": cmd.id, "ok": False, "status": 422,
                    "error": str(exc)}

    def origin_allowed(ws: WebSocket) -> bool:
        origin = ws.headers.get("origin")
        if origin is None:  # not a browser (scripts, tests)
            return True
        host = ws.headers.get("host", "")
        return origin in allowed_origins or origin in (f"http://{host}", f"https://{host}")

    @app.websocket("/ws")
    async def ws_endpoint(ws: WebSocket) -> None:
        if not origin_allowed(ws):
            await ws.close(code=1008, reason="origin not allowed")
            return
        presented = _token_from(ws.headers, ws.query_params)
        if not presented or not secrets.compare_digest(presented.encode(), token.encode()):
            await ws.close(code=1008, reason="missing or wrong token")
            return
        await ws.accept()

        async def push() -> None:
            try:
                await _push_telemetry()
            except (WebSocketDisconnect, RuntimeError, asyncio.CancelledError):
                pass  # client gone: the receive side ends the session
            except Exception:
                log.exception("telemetry push failed")

        async def _push_telemetry() -> None:
            period = 1.0 / TELEMETRY_HZ
            last_t = None
            while True:
                tel = console.last_telemetry()
                if tel is not None and tel.t_s != last_t:
                    last_t = tel.t_s
                    msg = tel.to_json()
                    msg.update(type="telemetry", loop_hz=round(console.loop_hz, 1),
                               fps=round(console.fps, 1), warnings=console.warnings(),
                               pending_goals=console.loop.pending_goals,
                               law=console.loop.config.law, gain=console.loop.config.gain)
                    await ws.send_text(json.dumps(msg, allow_nan=False, default=_json_default))
                await asyncio.sleep(period)

        pusher = asyncio.create_task(push())
        try:
            while True:
                raw = await ws.receive_text()
                reply = await run_in_threadpool(handle_command, raw)
                await ws.send_text(json.dumps(reply, default=_json_default))
        except WebSocketDisconnect:
            pass
        finally:
            pusher.cancel()
            if ws.client_state == WebSocketState.CONNECTED:
                try:
                    await ws.close()
                except RuntimeError:
                    pass

    return app


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.floating | np.integer):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
