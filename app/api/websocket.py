"""The WebSocket ``/ws``: commands in, replies and telemetry out.

``/ws?token=<token>&client=<id>[&role=main|presence]``. Every socket takes the commands of
:data:`.commands.COMMANDS` (and ``state``) as JSON text messages and gets a reply for
each. The ``main`` socket (default) also gets telemetry pushed at :data:`TELEMETRY_HZ`; a
``presence`` socket (the page's heartbeat worker) gets none, only its replies. Closing
either releases the client's control lease and ends presence at once, without waiting for
the heartbeat timeout. Refusals close with 1008 (origin, token, client id, role).
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from typing import Literal, get_args

from fastapi import APIRouter, WebSocket
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect, WebSocketDisconnected, WebSocketState

from ..control import check_client_id
from ..runtime import CommandError
from .dependencies import ApiContext, context_of
from .jsonutil import json_default
from .security import origin_allowed, token_from, token_matches

__all__ = ["ROLES", "TELEMETRY_HZ", "Role", "router"]

log = logging.getLogger(__name__)

TELEMETRY_HZ = 40.0
Role = Literal["main", "presence"]
ROLES: tuple[str, ...] = get_args(Role)

router = APIRouter()


def _telemetry_message(ctx: ApiContext, client: str) -> dict | None:
    """The telemetry message of the last loop step (None before the first)."""
    console = ctx.console
    tel = console.last_telemetry()
    if tel is None:
        return None
    msg = tel.to_json()
    msg.update(type="telemetry", **console.live_status(),
               control=ctx.executor.lease.to_json(), client=client)
    return msg


async def _push_telemetry(ws: WebSocket, ctx: ApiContext, client: str, sent: list[int]
                          ) -> None:
    """Send each new loop record, at most :data:`TELEMETRY_HZ`. Only the socket going away
    ends this: a record that cannot be made into a message is logged and skipped (the page
    would otherwise sit silent on an open socket)."""
    period = 1.0 / TELEMETRY_HZ
    last_t = None
    failures = 0
    while True:
        tel = ctx.console.last_telemetry()
        if tel is not None and tel.t_s != last_t:
            last_t = tel.t_s
            try:
                text = json.dumps(_telemetry_message(ctx, client), allow_nan=False,
                                  default=json_default)
            except Exception:
                failures += 1
                if failures in (1, 10) or failures % 1000 == 0:  # say it, do not flood
                    log.exception("telemetry message for %s failed (%d so far)", client,
                                  failures)
            else:
                await ws.send_text(text)
                sent[0] += 1
        await asyncio.sleep(period)


async def _pusher(ws: WebSocket, ctx: ApiContext, client: str, sent: list[int]) -> None:
    try:
        await _push_telemetry(ws, ctx, client, sent)
    except (WebSocketDisconnect, WebSocketDisconnected, OSError, asyncio.CancelledError):
        pass  # client gone: the receive side ends the session
    except RuntimeError as exc:  # starlette: a send after the close
        if ws.client_state == WebSocketState.CONNECTED:
            log.warning("telemetry to %s stopped on an open socket: %s", client, exc)
    except Exception:
        log.exception("telemetry push to %s failed", client)


def _release_presence(ctx: ApiContext) -> None:
    try:
        ctx.console.release_presence()
    except CommandError:
        pass  # shutting down


@router.websocket("/ws")
async def ws_endpoint(ws: WebSocket) -> None:
    ctx = context_of(ws)
    if not origin_allowed(ws.headers, ctx.allowed_origins):
        await ws.close(code=1008, reason="origin not allowed")
        return
    if not token_matches(token_from(ws.headers, ws.query_params), ctx.token):
        await ws.close(code=1008, reason="missing or wrong token")
        return
    raw_client = ws.query_params.get("client")
    try:
        client = check_client_id(raw_client) if raw_client else f"ws-{next(ctx.ws_ids)}"
    except ValueError:
        await ws.close(code=1008, reason="bad client id")
        return
    role = ws.query_params.get("role", "main")
    if role not in ROLES:
        await ws.close(code=1008, reason=f"unknown role (one of {', '.join(ROLES)})")
        return
    await ws.accept()
    sent = [0]  # telemetry messages sent on this socket
    opened_s = time.monotonic()
    pusher = (asyncio.create_task(_pusher(ws, ctx, client, sent)) if role == "main"
              else None)
    try:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                break
            raw = message.get("text")
            if raw is None:  # a binary frame: not a command
                await ws.close(code=1003, reason="text frames (JSON) only")
                break
            reply = await run_in_threadpool(ctx.executor.handle_message, raw, client)
            await ws.send_text(json.dumps(reply, default=json_default))
    except (WebSocketDisconnect, WebSocketDisconnected, RuntimeError):
        pass  # the client went away, possibly while its reply was being sent
    finally:
        if pusher is not None:
            ended = pusher.done()
            pusher.cancel()
            open_s = time.monotonic() - opened_s
            if sent[0] == 0 and open_s > 3.0:  # the page replaces such a socket after 4 s
                log.warning("main socket of %s closed after %.1f s without a telemetry "
                            "message (its sender had %s)", client, open_s,
                            "ended" if ended else "not ended")
        # The operator's page (or its heartbeat worker) is gone: do not wait for the
        # heartbeat timeout.
        if ctx.executor.lease.release(client):
            await run_in_threadpool(_release_presence, ctx)
        if ws.client_state == WebSocketState.CONNECTED:
            try:
                await ws.close()
            except RuntimeError:
                pass
