"""The wired API context, stored on ``app.state`` and handed to routes as a dependency."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request
from starlette.requests import HTTPConnection

from ..runtime import Console
from .commands import CommandExecutor

__all__ = ["ApiContext", "Context", "context_of", "get_context"]


@dataclass
class ApiContext:
    """What the routes share: the console, the command executor and the access settings."""

    console: Console
    executor: CommandExecutor
    token: str
    viser_url: str | None = None
    allowed_origins: tuple[str, ...] = ()
    presence_port: int | None = None  # the loop process's presence socket (None: /ws only)
    ws_ids: itertools.count = field(default_factory=lambda: itertools.count(1))


def context_of(conn: HTTPConnection) -> ApiContext:
    """The context of the app serving ``conn`` (a request or a WebSocket)."""
    return conn.app.state.api


def get_context(request: Request) -> ApiContext:
    """Dependency: the wired :class:`ApiContext`."""
    return context_of(request)


Context = Annotated[ApiContext, Depends(get_context)]
