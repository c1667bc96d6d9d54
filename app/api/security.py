"""Access checks: the token, the client id, ``Host`` and ``Origin``, the body size.

Every ``/api`` route and ``/ws`` need the access token: ``Authorization: Bearer <token>``
or ``?token=<token>`` (for ``<img>`` sources and the WebSocket, which cannot set headers).
Missing token: 401; wrong token: 403. A ``Host`` header outside the allowlist gets 400 (DNS
rebinding), a WebSocket ``Origin`` other than the page's own (or an allowed one) is closed,
and bodies over the limit get 413.
"""

from __future__ import annotations

import secrets
from collections.abc import Mapping, Sequence

from fastapi import FastAPI, HTTPException, Request
from starlette.middleware.trustedhost import TrustedHostMiddleware

from ..control import BodySizeLimit, check_client_id
from .dependencies import Context

__all__ = ["client_of", "install_middleware", "origin_allowed", "require_token",
           "token_from", "token_matches"]


def install_middleware(app: FastAPI, *, allowed_hosts: Sequence[str],
                       max_body_bytes: int) -> None:
    """The ``Host`` allowlist (``"*"`` disables it) and the body size limit."""
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=list(allowed_hosts))
    app.add_middleware(BodySizeLimit, max_bytes=max_body_bytes)


def token_from(headers: Mapping[str, str], query_params: Mapping[str, str]) -> str | None:
    """The presented token: the bearer token of ``Authorization``, else ``?token=``."""
    auth = headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value:
            return value.strip()
    return query_params.get("token")


def token_matches(presented: str | None, token: str) -> bool:
    """Whether ``presented`` is the token (constant-time comparison)."""
    return bool(presented) and secrets.compare_digest(presented.encode(), token.encode())


def require_token(request: Request, ctx: Context) -> None:
    """Dependency of every ``/api`` route: 401 without a token, 403 with a wrong one (both
    audited)."""
    presented = token_from(request.headers, request.query_params)
    where = f"{request.method} {request.url.path}"
    if not presented:
        ctx.console.audit(client="?", command=where, args=None, ok=False, status=401,
                          result="missing token")
        raise HTTPException(401, "missing access token (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})
    if not token_matches(presented, ctx.token):
        ctx.console.audit(client="?", command=where, args=None, ok=False, status=403,
                          result="wrong token")
        raise HTTPException(403, "wrong access token")


def client_of(request: Request) -> str:
    """Dependency: ``X-Client-Id`` header or ``?client=``; default ``api@<peer address>``
    (422 for a malformed id)."""
    raw = request.headers.get("x-client-id") or request.query_params.get("client")
    if raw is None:
        host = request.client.host if request.client else "unknown"
        return f"api@{host}"[:64]
    try:
        return check_client_id(raw)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from exc


def origin_allowed(headers: Mapping[str, str], allowed_origins: Sequence[str]) -> bool:
    """A WebSocket's ``Origin``: none (not a browser), the page's own, or an allowed one."""
    origin = headers.get("origin")
    if origin is None:  # not a browser (scripts, tests)
        return True
    host = headers.get("host", "")
    return origin in allowed_origins or origin in (f"http://{host}", f"https://{host}")
