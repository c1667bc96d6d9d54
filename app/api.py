"""HTTP / WebSocket API of the surgeon console (FastAPI). OpenAPI at ``/docs``.

Every ``/api`` route and ``/ws`` need the access token: ``Authorization: Bearer <token>``
or ``?token=<token>`` (for ``<img>`` sources and the WebSocket, which cannot set headers).
Missing token: 401; wrong token: 403.

Clients name themselves with ``X-Client-Id: <id>`` (or ``?client=<id>``); one client holds
the control lease (:mod:`app.control`) and the others get 409 naming it, except for
``/api/stop`` and ``/api/laser/disarm``, which anyone may send. Commands are rate-limited
per client (429), bodies over the limit get 413, and a ``Host`` header outside the
allowlist gets 400 (DNS rebinding). Every command, refused or not, goes to the audit log.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import secrets
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Query, Request, WebSocket
from fastapi import Path as PathParam
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, StrictBool
from starlette.concurrency import run_in_threadpool
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.websockets import WebSocketDisconnect, WebSocketDisconnected, WebSocketState

from servo import recording

from .control import BodySizeLimit, ControlLease, LeaseHeld, RateLimiter, check_client_id
from .runtime import CommandError, Console

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
TELEMETRY_HZ = 40.0
DEFAULT_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")
MAX_BODY_BYTES = 256 * 1024

Camera = Literal["left", "right"]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Point = Annotated[list[Finite], Field(min_length=2, max_length=2)]
# Module level: with postponed annotations FastAPI resolves these names in the module.
SessionId = Annotated[int, PathParam(ge=1, le=2**62)]
ZoneId = Annotated[int, PathParam(ge=1, le=2**31)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TargetIn(_Strict):
    camera: Camera
    u: Finite = Field(description="column, px; (0, 0) is the centre of the top-left pixel")
    v: Finite = Field(description="row, px")
    correct: StrictBool = Field(False, description="stereo: correct the matched target in this "
                                             "camera instead of setting a new one")


class TargetsIn(_Strict):
    camera: Camera
    points: list[Point] = Field(min_length=1, max_length=2000)


class PathIn(_Strict):
    camera: Camera
    points: list[Point] = Field(min_length=2, max_length=2000)
    speed_px_s: Finite | None = Field(None, gt=0, le=2000)
    speed_mm_s: Finite | None = Field(None, gt=0, le=100)
    preview: StrictBool = False


class HeartbeatIn(_Strict):
    fire: StrictBool = Field(description="hold-to-fire pressed (true) or released (false)")


class ZoneIn(_Strict):
    camera: Camera
    points: list[Point] = Field(min_length=3, max_length=256,
                                description="polygon vertices [u, v], px")


class ZoneRef(_Strict):
    zone: int = Field(ge=1, le=2**31, description="zone id")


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


# name -> (body model or None, needs the control lease, kind for the rate limiter)
_COMMANDS: dict[str, tuple[type[BaseModel] | None, bool, str]] = {
    "target": (TargetIn, True, "command"),
    "targets": (TargetsIn, True, "command"),
    "path": (PathIn, True, "command"),
    "config": (ConfigPatch, True, "command"),
    "servo_start": (None, True, "command"),
    "servo_stop": (None, True, "command"),
    "clear": (None, True, "command"),
    "undo": (None, True, "command"),
    "arm": (None, True, "command"),
    "heartbeat": (HeartbeatIn, True, "heartbeat"),
    "reset": (None, True, "command"),
    "zone_add": (ZoneIn, True, "command"),
    "zone_delete": (ZoneRef, True, "command"),
    "zones_clear": (None, True, "command"),
    "recover": (None, True, "command"),
    # Anyone may stop or disarm, at any rate: these only ever make things safer.
    "stop": (None, False, "safe"),
    "disarm": (None, False, "safe"),
}


def create_app(console: Console, *, token: str, viser_url: str | None = None,
               allowed_origins: tuple[str, ...] = (),
               allowed_hosts: Sequence[str] = DEFAULT_HOSTS,
               lease: ControlLease | None = None,
               command_rate_hz: float = 50.0, command_burst: int = 100,
               max_body_bytes: int = MAX_BODY_BYTES) -> FastAPI:
    """The FastAPI app around a (started or not) :class:`Console`.

    Parameters
    ----------
    allowed_origins : extra WebSocket ``Origin`` values accepted besides the page's own.
    allowed_hosts : ``Host`` header values accepted (``"*"`` disables the check).
    lease : the control lease (default: heartbeat timeout of the console's interlock).
    command_rate_hz, command_burst : per-client token bucket for commands; heartbeats get
        their own bucket of the same size.
    max_body_bytes : larger HTTP bodies and WebSocket messages are refused (413).
    """
    app = FastAPI(title="Laser visual servoing console",
                  description="Surgeon console for laser visual servoing through a mirror "
                              "(Odira et al., Robotica 2022). All /api routes need the token.",
                  version="0.2.0")
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=list(allowed_hosts))
    app.add_middleware(BodySizeLimit, max_bytes=max_body_bytes)
    lease = lease or ControlLease(
        heartbeat_timeout_s=console.safety.heartbeat_timeout_s)
    limiter = RateLimiter(command_rate_hz, command_burst)
    ws_ids = itertools.count(1)

    def check_token(presented: str | None, where: str) -> None:
        if not presented:
            console.audit(client="?", command=where, args=None, ok=False, status=401,
                          result="missing token")
            raise HTTPException(401, "missing access token (Authorization: Bearer <token>)",
                                headers={"WWW-Authenticate": "Bearer"})
        if not secrets.compare_digest(presented.encode(), token.encode()):
            console.audit(client="?", command=where, args=None, ok=False, status=403,
                          result="wrong token")
            raise HTTPException(403, "wrong access token")

    def auth(request: Request) -> None:
        check_token(_token_from(request.headers, request.query_params),
                    f"{request.method} {request.url.path}")

    def client_of(request: Request) -> str:
        """``X-Client-Id`` header or ``?client=``; default ``api@<peer address>``."""
        raw = request.headers.get("x-client-id") or request.query_params.get("client")
        if raw is None:
            host = request.client.host if request.client else "unknown"
            return f"api@{host}"[:64]
        try:
            return check_client_id(raw)
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from exc

    # What each command does with its (validated) body: one table for REST and WebSocket.
    actions: dict[str, Callable[[Any], Any]] = {
        "target": lambda b: console.set_target(b.camera, b.u, b.v, correct=b.correct),
        "targets": lambda b: console.set_targets(b.camera, b.points),
        "path": lambda b: console.set_path(b.camera, b.points, speed_px_s=b.speed_px_s,
                                           speed_mm_s=b.speed_mm_s, preview=b.preview),
        "config": lambda b: console.configure(**b.model_dump(exclude_none=True)),
        "servo_start": lambda _: console.start_servo(),
        "servo_stop": lambda _: console.stop_servo(),
        "stop": lambda _: console.emergency_stop(),
        "clear": lambda _: console.clear(),
        "undo": lambda _: console.undo(),
        "arm": lambda _: console.arm(),
        "disarm": lambda _: console.disarm(),
        "heartbeat": lambda b: console.heartbeat(b.fire),
        "reset": lambda _: console.reset(),
        "zone_add": lambda b: console.add_zone(b.camera, b.points),
        "zone_delete": lambda b: console.delete_zone(b.zone),
        "zones_clear": lambda _: console.delete_zone(None),
        "recover": lambda _: console.recover(),
    }
    assert set(actions) == set(_COMMANDS)

    def execute(name: str, client: str, body: BaseModel | None) -> Any:
        """Rate limit, lease, run, audit: every command goes through here (REST and WS).
        Raises CommandError (status, message) when refused."""
        _, needs_control, kind = _COMMANDS[name]
        args = None if body is None else body.model_dump()
        try:
            if kind != "safe" and not limiter.allow(f"{client}/{kind}"):
                raise CommandError(429, f"too many {kind}s from {client!r} (limit "
                                        f"{command_rate_hz:g}/s, burst {command_burst})")
            if needs_control:
                try:
                    lease.claim(client, heartbeat=(name == "heartbeat"))
                except LeaseHeld as exc:
                    raise CommandError(409, str(exc)) from exc
            result = actions[name](body)
        except CommandError as exc:
            if name != "heartbeat" or audit_heartbeat(client, body, exc.status):
                console.audit(client=client, command=name, args=args, ok=False,
                              status=exc.status, result=exc.message)
            raise
        if name != "heartbeat" or audit_heartbeat(client, body, 200):
            console.audit(client=client, command=name, args=args, ok=True, status=200,
                          result=json.dumps(result, default=_json_default)[:500])
        return result

    last_heartbeat: dict[str, tuple[bool, int]] = {}

    def audit_heartbeat(client: str, body: BaseModel | None, status: int) -> bool:
        """Heartbeats (10 per second per page) are logged when ``fire`` or the answer
        changes, not each one."""
        key = (bool(getattr(body, "fire", False)), status)
        changed = last_heartbeat.get(client) != key
        last_heartbeat[client] = key
        if len(last_heartbeat) > 1000:
            last_heartbeat.pop(next(iter(last_heartbeat)))
        return changed

    def rest(name: str, request: Request, body: BaseModel | None = None):
        try:
            return execute(name, client_of(request), body)
        except CommandError as exc:
            raise HTTPException(exc.status, exc.message) from exc

    api = [Depends(auth)]

    @app.exception_handler(CommandError)
    async def _command_error(_: Request, exc: CommandError) -> JSONResponse:
        return JSONResponse({"detail": exc.message}, status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        # The default handler echoes the input, which cannot be JSON when it is NaN/inf.
        return JSONResponse({"detail": _json_safe(jsonable_encoder(exc.errors()))},
                            status_code=422)

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html")

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    def state() -> dict:
        out = console.state()
        out["control"] = lease.to_json()
        return out

    @app.get("/api/state", dependencies=api, summary="Servo, laser and fault snapshot")
    def get_state() -> dict:
        return state()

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
            "safety": console.safety_json(),
        }

    @app.post("/api/target", dependencies=api, summary="Set the desired spot (a click)")
    def post_target(body: TargetIn, request: Request) -> dict:
        return rest("target", request, body)

    @app.post("/api/targets", dependencies=api, summary="Targets visited in order")
    def post_targets(body: TargetsIn, request: Request) -> dict:
        return rest("targets", request, body)

    @app.post("/api/path", dependencies=api, summary="Follow a drawn path at constant speed")
    def post_path(body: PathIn, request: Request) -> dict:
        return rest("path", request, body)

    @app.post("/api/servo/start", dependencies=api, summary="Start servoing")
    def servo_start(request: Request) -> dict:
        return rest("servo_start", request)

    @app.post("/api/servo/stop", dependencies=api, summary="Stop servoing, hold the mirror")
    def servo_stop(request: Request) -> dict:
        return rest("servo_stop", request)

    @app.post("/api/stop", dependencies=api,
              summary="STOP: laser standby, mirror held, targets cleared; latched")
    def stop_now(request: Request) -> dict:
        return rest("stop", request)

    @app.post("/api/stop/reset", dependencies=api,
              summary="Clear the latched stop and faults (409 if a cause remains)")
    def stop_reset(request: Request) -> dict:
        return rest("reset", request)

    @app.post("/api/laser/arm", dependencies=api, summary="Treatment laser STANDBY -> READY")
    def laser_arm(request: Request) -> dict:
        return rest("arm", request)

    @app.post("/api/laser/disarm", dependencies=api, summary="Treatment laser -> STANDBY")
    def laser_disarm(request: Request) -> dict:
        return rest("disarm", request)

    @app.post("/api/heartbeat", dependencies=api,
              summary="Operator presence every 100 ms; fire = hold-to-fire pressed")
    def heartbeat(body: HeartbeatIn, request: Request) -> dict:
        return rest("heartbeat", request, body)

    @app.post("/api/mirror/recover", dependencies=api,
              summary="Move the mirror back to where the spot was last seen")
    def mirror_recover(request: Request) -> dict:
        return rest("recover", request)

    @app.get("/api/zones", dependencies=api, summary="No-fire zones")
    def get_zones() -> dict:
        return console.zones()

    @app.post("/api/zones", dependencies=api, summary="Add a no-fire zone (polygon, px)")
    def post_zone(body: ZoneIn, request: Request) -> dict:
        return rest("zone_add", request, body)

    @app.delete("/api/zones", dependencies=api, summary="Delete every no-fire zone")
    def delete_zones(request: Request) -> dict:
        return rest("zones_clear", request)

    @app.delete("/api/zones/{zone_id}", dependencies=api, summary="Delete one no-fire zone")
    def delete_zone(zone_id: ZoneId, request: Request) -> dict:
        return rest("zone_delete", request, ZoneRef(zone=zone_id))

    @app.post("/api/clear", dependencies=api, summary="Clear targets and paths")
    def clear(request: Request) -> dict:
        return rest("clear", request)

    @app.post("/api/undo", dependencies=api, summary="Drop the last queued target or path")
    def undo(request: Request) -> dict:
        return rest("undo", request)

    @app.get("/api/config", dependencies=api, summary="Mode, law, gain, tolerance")
    def get_config() -> dict:
        return console.config()

    @app.patch("/api/config", dependencies=api, summary="Change mode, law, gain, tolerance")
    def patch_config(body: ConfigPatch, request: Request) -> dict:
        return rest("config", request, body)

    @app.get("/api/telemetry", dependencies=api, summary="Recent telemetry records")
    def get_telemetry(since: Annotated[float | None, Query(allow_inf_nan=False)] = None,
                      max_records: Annotated[int, Query(ge=1, le=5000)] = 1000) -> dict:
        recs = console.history(since)
        step = max(1, len(recs) // max_records)
        return {"records": [r.to_json() for r in recs[::step]]}

    # -- recorded sessions ----------------------------------------------------------------
    def db_or_404() -> str:
        path = console.options.db_path
        if path is None:
            raise HTTPException(404, "recording is off (start the console with --db PATH)")
        return path

    def session_or_404(session_id: int) -> str:
        path = db_or_404()
        try:
            recording.session_info(path, session_id)
        except KeyError as exc:
            raise HTTPException(404, f"no session {session_id}") from exc
        return path

    @app.get("/api/sessions", dependencies=api, summary="Recorded sessions, newest first")
    def get_sessions() -> dict:
        path = db_or_404()
        if console.recorder is not None:
            console.recorder.flush(timeout_s=2.0)
        return {"db": path, "current": None if console.recorder is None
                else console.recorder.session_id, "sessions": recording.list_sessions(path)}

    @app.get("/api/sessions/{session_id}", dependencies=api,
             summary="A session: configuration, calibration, events, audit log")
    def get_session(session_id: SessionId,
                    audit_limit: Annotated[int, Query(ge=1, le=100_000)] = 1000) -> dict:
        path = session_or_404(session_id)
        if console.recorder is not None:
            console.recorder.flush(timeout_s=2.0)
        info = recording.session_info(path, session_id)
        info["events"] = recording.events(path, session_id)
        info["audit"] = recording.audit_log(path, session_id, limit=audit_limit)
        return info

    @app.get("/api/sessions/{session_id}/telemetry.csv", dependencies=api,
             summary="A session's telemetry at the loop rate (CSV)",
             response_class=StreamingResponse)
    def get_session_csv(session_id: SessionId) -> StreamingResponse:
        path = session_or_404(session_id)
        if console.recorder is not None:
            console.recorder.flush(timeout_s=2.0)
        return StreamingResponse(
            recording.iter_telemetry_csv(path, session_id), media_type="text/csv",
            headers={"Content-Disposition":
                     f'attachment; filename="session-{session_id}-telemetry.csv"'})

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
    def handle_command(raw: str, client: str) -> dict:
        if len(raw) > max_body_bytes:
            return {"type": "reply", "id": None, "ok": False, "status": 413,
                    "error": f"message too large (limit {max_body_bytes} bytes)"}
        try:
            msg = json.loads(raw)
            cmd = Command.model_validate(msg)
        except (ValueError, TypeError) as exc:
            return {"type": "reply", "id": None, "ok": False, "status": 422,
                    "error": f"malformed command: {exc}"}
        if cmd.type == "state":
            return {"type": "reply", "id": cmd.id, "ok": True, "result": state()}
        names = sorted({*_COMMANDS, "state"})
        if cmd.type not in _COMMANDS:
            return {"type": "reply", "id": cmd.id, "ok": False, "status": 422,
                    "error": f"unknown command type {cmd.type!r}; one of {names}"}
        model = _COMMANDS[cmd.type][0]
        try:
            body = None
            if model is not None:
                fields = {k: v for k, v in msg.items() if k not in ("type", "id")}
                body = model.model_validate(fields)
            result = execute(cmd.type, client, body)
            return {"type": "reply", "id": cmd.id, "ok": True, "result": result}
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
        raw_client = ws.query_params.get("client")
        try:
            client = check_client_id(raw_client) if raw_client else f"ws-{next(ws_ids)}"
        except ValueError:
            await ws.close(code=1008, reason="bad client id")
            return
        await ws.accept()

        async def push() -> None:
            try:
                await _push_telemetry()
            except (WebSocketDisconnect, WebSocketDisconnected, RuntimeError,
                    asyncio.CancelledError):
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
                               law=console.loop.config.law, gain=console.loop.config.gain,
                               fault_list=[f.to_json() for f in console.loop.faults],
                               fire_conditions=console.loop.interlock.conditions.to_json(),
                               zones=console.loop.zones.to_json(),
                               control=lease.to_json(), client=client)
                    await ws.send_text(json.dumps(msg, allow_nan=False, default=_json_default))
                await asyncio.sleep(period)

        pusher = asyncio.create_task(push())
        try:
            while True:
                message = await ws.receive()
                if message["type"] == "websocket.disconnect":
                    break
                raw = message.get("text")
                if raw is None:  # a binary frame: not a command
                    await ws.close(code=1003, reason="text frames (JSON) only")
                    break
                reply = await run_in_threadpool(handle_command, raw, client)
                await ws.send_text(json.dumps(reply, default=_json_default))
        except (WebSocketDisconnect, WebSocketDisconnected, RuntimeError):
            pass  # the client went away, possibly while its reply was being sent
        finally:
            pusher.cancel()
            # The operator's page is gone: do not wait for the heartbeat timeout.
            if lease.release(client):
                await run_in_threadpool(_release_presence)
            if ws.client_state == WebSocketState.CONNECTED:
                try:
                    await ws.close()
                except RuntimeError:
                    pass

    def _release_presence() -> None:
        try:
            console.release_presence()
        except CommandError:
            pass  # shutting down

    return app


def _json_safe(o: Any) -> Any:
    """Non-finite floats (a NaN the client sent) as strings, so the answer is valid JSON."""
    if isinstance(o, float) and not np.isfinite(o):
        return str(o)
    if isinstance(o, dict):
        return {k: _json_safe(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_json_safe(v) for v in o]
    return o


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.floating | np.integer):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
