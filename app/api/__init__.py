"""HTTP / WebSocket API of the surgeon console (FastAPI). OpenAPI at ``/docs``.

Every ``/api`` route and ``/ws`` need the access token (:mod:`.security`). Clients name
themselves with ``X-Client-Id: <id>`` (or ``?client=<id>``); one client holds the control
lease (:mod:`app.control`) and the others get 409 naming it, except for ``/api/stop`` and
``/api/laser/disarm``, which anyone may send. Commands are rate-limited per client (429),
bodies over the limit get 413, and a ``Host`` header outside the allowlist gets 400 (DNS
rebinding). Every command, refused or not, goes to the audit log.

The package follows FastAPI's "bigger applications" layout: :mod:`.models` (bodies),
:mod:`.security` (token, client id, Host/Origin, body size), :mod:`.commands` (the command
table and its executor, shared by REST and WebSocket), :mod:`.routes` (REST routers),
:mod:`.streams` (frames, MJPEG, CSV), :mod:`.websocket` (``/ws``); :func:`create_app` only
wires them, storing an :class:`.dependencies.ApiContext` on ``app.state`` for the routes.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.routing import BaseRoute

from ..control import CommandLimits, ControlLease
from ..loop_process import RemoteConsole
from ..runtime import CommandError, Console
from . import routes, streams, websocket
from .commands import COMMANDS, CommandExecutor
from .dependencies import ApiContext
from .jsonutil import json_safe
from .remote import RemoteExecutor
from .security import install_middleware
from .websocket import TELEMETRY_HZ

__all__ = ["COMMANDS", "DEFAULT_HOSTS", "MAX_BODY_BYTES", "STATIC_DIR", "TELEMETRY_HZ",
           "create_app", "iter_routes"]

STATIC_DIR = Path(__file__).resolve().parent.parent.parent / "static"
DEFAULT_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")
MAX_BODY_BYTES = CommandLimits.max_message_bytes


def create_app(console: Console, *, token: str, viser_url: str | None = None,
               allowed_origins: tuple[str, ...] = (),
               allowed_hosts: Sequence[str] = DEFAULT_HOSTS,
               lease: ControlLease | None = None,
               command_rate_hz: float = CommandLimits.rate_hz,
               command_burst: int = CommandLimits.burst,
               max_body_bytes: int = MAX_BODY_BYTES) -> FastAPI:
    """The FastAPI app around a (started or not) :class:`Console`.

    Parameters
    ----------
    console : Console
        Runs the commands.
    token : str
        The access token.
    viser_url : str, optional
        The 3D view's URL, for ``/api/info``.
    allowed_origins : tuple of str
        Extra WebSocket ``Origin`` values accepted besides the page's own.
    allowed_hosts : sequence of str
        ``Host`` header values accepted (``"*"`` disables the check).
    lease : ControlLease, optional
        The control lease (default: heartbeat timeout of the console's interlock).
    command_rate_hz, command_burst : float, int
        Per-client token bucket for commands; heartbeats get their own bucket of the same
        size.
    max_body_bytes : int
        Larger HTTP bodies and WebSocket messages are refused (413).

    Returns
    -------
    fastapi.FastAPI
        The app (serve it with uvicorn).
    """
    app = FastAPI(title="Laser visual servoing console",
                  description="Surgeon console for laser visual servoing through a mirror "
                              "(Odira et al., Robotica 2022). All /api routes need the token.",
                  version="0.2.0")
    install_middleware(app, allowed_hosts=allowed_hosts, max_body_bytes=max_body_bytes)
    remote = isinstance(console, RemoteConsole)
    if remote:
        executor = _remote_executor(console, lease=lease, command_rate_hz=command_rate_hz,
                                    command_burst=command_burst,
                                    max_body_bytes=max_body_bytes)
    else:
        lease = lease or ControlLease(heartbeat_timeout_s=console.safety.heartbeat_timeout_s)
        executor = CommandExecutor(console, lease=lease, rate_hz=command_rate_hz,
                                   burst=command_burst, max_message_bytes=max_body_bytes)
    app.state.api = ApiContext(console=console, executor=executor, token=token,
                               viser_url=viser_url, allowed_origins=tuple(allowed_origins),
                               presence_port=console.presence_port if remote else None)
    app.state.static_dir = STATIC_DIR

    app.add_exception_handler(CommandError, _command_error)
    app.add_exception_handler(RequestValidationError, _invalid)
    app.include_router(routes.page)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    for router in (routes.reads, routes.commands, routes.sessions, streams.router,
                   websocket.router):
        app.include_router(router)
    return app


def _remote_executor(console: RemoteConsole, *, lease: ControlLease | None,
                     command_rate_hz: float, command_burst: int,
                     max_body_bytes: int) -> RemoteExecutor:
    """The executor of a console in the loop process, whose lease and limits are there
    (``LoopProcessSpec.commands``): other ones asked of ``create_app`` are an error."""
    limits = console.spec.commands
    if lease is not None:
        raise ValueError("lease: a console in the loop process keeps its control lease "
                         "there; it cannot take one from create_app")
    if (command_rate_hz, command_burst, max_body_bytes) != (
            limits.rate_hz, limits.burst, limits.max_message_bytes):
        raise ValueError(f"command_rate_hz, command_burst, max_body_bytes: a console in the "
                         f"loop process limits commands there ({limits}); set "
                         f"LoopProcessSpec.commands instead")
    return RemoteExecutor(console)


async def _command_error(_: Request, exc: CommandError) -> JSONResponse:
    return JSONResponse({"detail": exc.message}, status_code=exc.status)


async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
    # The default handler echoes the input, which cannot be JSON when it is NaN/inf.
    return JSONResponse({"detail": json_safe(jsonable_encoder(exc.errors()))}, status_code=422)


def iter_routes(routes: FastAPI | Iterable[BaseRoute]) -> Iterator[BaseRoute]:
    """Every route of an app (or a route list), included routers flattened.

    Recent FastAPI versions keep an included router as one entry of ``app.routes``; the
    routers here carry their prefix themselves, so their routes hold their full paths.
    """
    for r in routes.routes if isinstance(routes, FastAPI) else routes:
        inner = getattr(r, "original_router", None)
        if inner is not None:
            yield from iter_routes(inner.routes)
        else:
            yield r
