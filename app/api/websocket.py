"""The WebSocket ``/ws``: commands in, replies and telemetry out.

``/ws?token=<token>&client=<id>[&role=main|presence]``. Every socket takes the commands of
:data:`.commands.COMMANDS` (and ``state``) as JSON text messages and gets a reply for
each. The ``main`` socket (default) also gets telemetry pushed at :data:`TELEMETRY_HZ`; a
``presence`` socket (the page's heartbeat worker) gets none, only its replies. Closing
either releases the client's control lease and ends presence at once, without waiting for
the heartbeat timeout. Refusals close with 1008 (origin, token, client id, role).

A socket's messages are answered one at a time, in the order they came, but read as they
come: each is stamped with its arrival (``time.monotonic``) and queued (at most
:data:`QUEUED_MAX`; beyond that the socket is not read until one is answered). A
heartbeat's presence runs from its arrival, so the time the previous message's answer took
(it waits for the loop step that applied it) or a busy worker-thread pool does not widen the
gaps the interlock sees. When the socket closes, what was received is still carried out, in
order, and only then is presence released.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Literal, get_args

import anyio
from fastapi import APIRouter, WebSocket
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect, WebSocketDisconnected, WebSocketState

from ..control import check_client_id
from ..runtime import CommandError
from .commands import release_control
from .dependencies import ApiContext, context_of
from .jsonutil import json_default
from .security import origin_allowed, token_from, token_matches

__all__ = ["QUEUED_MAX", "ROLES", "TELEMETRY_HZ", "Role", "router"]

log = logging.getLogger(__name__)

TELEMETRY_HZ = 40.0
QUEUED_MAX = 32  # messages read ahead of the one being answered
Role = Literal["main", "presence"]
ROLES: tuple[str, ...] = get_args(Role)

router = APIRouter()


def _telemetry_message(tel, status: dict, control: dict, client: str) -> dict:
    """The telemetry message of loop record ``tel``, with the console's live status and
    the control lease read with it."""
    msg = tel.to_json()
    msg.update(type="telemetry", **status, control=control, client=client)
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
        text = None
        try:
            tel, status, control = ctx.executor.telemetry_parts()
            if tel is not None and tel.t_s != last_t:
                last_t = tel.t_s
                text = json.dumps(_telemetry_message(tel, status, control, client),
                                  allow_nan=False, default=json_default)
        except Exception:
            failures += 1
            if failures in (1, 10) or failures % 1000 == 0:  # say it, do not flood
                log.exception("telemetry message for %s failed (%d so far)", client,
                              failures)
        if text is not None:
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


async def _receive_into(ws: WebSocket, queue: asyncio.Queue, slots: asyncio.Semaphore
                        ) -> None:
    """Read the socket's text messages into ``queue`` as ``(arrival_s, text)`` until it
    closes (a binary frame closes it with 1003); ``slots`` (:data:`QUEUED_MAX`) bounds how
    many are read ahead of the one being answered."""
    try:
        while True:
            await slots.acquire()
            message = await ws.receive()
            arrival_s = time.monotonic()
            if message["type"] == "websocket.disconnect":
                return
            raw = message.get("text")
            if raw is None:  # a binary frame: not a command
                await ws.close(code=1003, reason="text frames (JSON) only")
                return
            queue.put_nowait((arrival_s, raw))
    except (WebSocketDisconnect, WebSocketDisconnected, RuntimeError):
        pass  # the client went away


async def _answer_then_end(ws: WebSocket, ctx: ApiContext, client: str,
                           queue: asyncio.Queue, slots: asyncio.Semaphore,
                           end: Callable[[], Awaitable[None]]) -> None:
    """Carry out the queued messages in order and send each reply, until ``None`` (the
    socket closed: the rest is still carried out, its replies dropped); then ``end``."""
    can_send = True
    try:
        while (item := await queue.get()) is not None:
            arrival_s, raw = item
            reply = await run_in_threadpool(ctx.executor.handle_message, raw, client,
                                            received_s=arrival_s)
            slots.release()
            if can_send:
                try:
                    await ws.send_text(json.dumps(reply, default=json_default))
                except (WebSocketDisconnect, WebSocketDisconnected, RuntimeError, OSError):
                    can_send = False  # gone while its reply was being sent
    except Exception:
        log.exception("answering the messages of %s failed", client)
    finally:
        await end()


def _release_control(ctx: ApiContext, client: str) -> None:
    try:
        release_control(ctx.console, ctx.executor.lease, client)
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
    queue: asyncio.Queue = asyncio.Queue()
    slots = asyncio.Semaphore(QUEUED_MAX)

    async def end() -> None:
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
        await run_in_threadpool(_release_control, ctx, client)
        if ws.client_state == WebSocketState.CONNECTED:
            try:
                await ws.close()
            except RuntimeError:
                pass

    answerer = asyncio.create_task(_answer_then_end(ws, ctx, client, queue, slots, end))
    try:
        await _receive_into(ws, queue, slots)
    finally:
        queue.put_nowait(None)
        # What was received is carried out, and only then the lease and presence released
        # (a "stop" sent just before closing still stops), before this endpoint returns,
        # even when it is cancelled (a test client closing, a server shutting down).
        with anyio.CancelScope(shield=True):
            await answerer
