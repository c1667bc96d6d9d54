"""Who may command the console, how often, and with how much: the control lease, command
rate limits, client identities and the request-size limit.

- One controlling client at a time. A client takes the *control lease* with its first
  command and keeps it while it sends heartbeats (every 100 ms; the lease lapses
  ``heartbeat_timeout_s`` after the last one) or, for a script that sends no heartbeats,
  for ``command_lease_s`` after its last command. Others may watch (every GET) and may
  always *stop* and *disarm*; anything else they send is refused with 409 naming the holder.
- Watching pages heartbeat too. So that a hiccup of the holder's heartbeats (a page
  starved of CPU for a few hundred ms) does not hand control to a watcher, a lapsed lease of
  a heartbeating holder stays reserved for it against heartbeats *and commands* from others
  for ``takeover_s`` (shown as its holder, ``paused``); a holder that closes its WebSocket
  frees it for everyone at once. (The laser's presence is not the lease: it still lapses
  300 ms after the last heartbeat.)
- Each client gets a token bucket of commands per second (429 beyond it).
- Request bodies over ``max_body_bytes`` are refused with 413 before they are read whole.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from fastapi import HTTPException

__all__ = ["BodySizeLimit", "CommandLimits", "ControlLease", "LeaseHeld", "RateLimiter",
           "check_client_id"]

_CLIENT_RE = re.compile(r"^[A-Za-z0-9._@:\-]{1,64}$")


def check_client_id(value: str) -> str:
    """A client id: 1-64 characters of letters, digits and ``._@:-`` (ValueError else)."""
    if not isinstance(value, str) or not _CLIENT_RE.match(value):
        raise ValueError("client id must be 1-64 characters of letters, digits and ._@:-")
    return value


class LeaseHeld(Exception):
    """Another client holds the control lease."""

    def __init__(self, holder: str, remaining_s: float, *, lapsed: bool = False) -> None:
        if lapsed:
            text = (f"control is held by {holder!r} (its heartbeats paused; another client "
                    f"may take control in {remaining_s:.1f} s unless they resume); you may "
                    "watch, stop or disarm")
        else:
            text = (f"control is held by {holder!r} (lease ends {remaining_s:.1f} s after "
                    "its last heartbeat or command); you may watch, stop or disarm")
        super().__init__(text)
        self.holder = holder
        self.remaining_s = remaining_s


@dataclass
class _Lease:
    holder: str
    heartbeat_s: float | None
    command_s: float | None


class ControlLease:
    """The one-controlling-client lease (thread-safe).

    Parameters
    ----------
    heartbeat_timeout_s : a heartbeating holder keeps the lease this long after its last
        heartbeat (the laser's presence timeout).
    command_lease_s : a holder that sends no heartbeats keeps it this long after its last
        command.
    takeover_s : after a heartbeating holder's lease lapses, other clients may take it
        only this much later.
    """

    def __init__(self, *, heartbeat_timeout_s: float = 0.3, command_lease_s: float = 2.0,
                 takeover_s: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.command_lease_s = command_lease_s
        self.takeover_s = takeover_s
        self._clock = clock
        self._lock = threading.Lock()
        self._lease: _Lease | None = None
        self._lapsed: tuple[str, float] | None = None  # (holder, when its lease ended)

    def _expiry(self, lease: _Lease) -> float:
        ends = []
        if lease.heartbeat_s is not None:
            ends.append(lease.heartbeat_s + self.heartbeat_timeout_s)
        if lease.command_s is not None:
            ends.append(lease.command_s + self.command_lease_s)
        return max(ends)

    def _current(self, now: float) -> _Lease | None:
        if self._lease is not None and now > self._expiry(self._lease):
            # Reserved against others' heartbeats only if it was a heartbeating holder (a
            # page whose heartbeats hiccuped), not a script that only sent commands.
            if self._lease.heartbeat_s is not None:
                self._lapsed = (self._lease.holder, self._expiry(self._lease))
            else:
                self._lapsed = None
            self._lease = None
        return self._lease

    def claim(self, client: str, *, heartbeat: bool = False) -> bool:
        """Take or renew the lease for ``client``; raises LeaseHeld if another holds it.
        Returns True when the lease was newly taken."""
        now = self._clock()
        with self._lock:
            lease = self._current(now)
            if lease is not None and lease.holder != client:
                raise LeaseHeld(lease.holder, self._expiry(lease) - now)
            reserved = self._reserved(now) if lease is None else None
            if reserved is not None and reserved[0] != client:
                raise LeaseHeld(*reserved, lapsed=True)
            taken = lease is None
            if taken:
                lease = self._lease = _Lease(client, None, None)
            if heartbeat:
                lease.heartbeat_s = now
            else:
                lease.command_s = now
            return taken

    def release(self, client: str) -> bool:
        """Give the lease up (a client that disconnects); True if ``client`` held it."""
        with self._lock:
            if self._lease is not None and self._lease.holder == client:
                self._lease = None
                self._lapsed = None
                return True
            return False

    def _reserved(self, now: float) -> tuple[str, float] | None:
        """(holder, seconds left) of a lapsed lease still reserved for its holder."""
        if self._lapsed is None:
            return None
        holder, ended = self._lapsed
        left = self.takeover_s - (now - ended)
        return (holder, left) if left > 0 else None

    def holder(self) -> str | None:
        """Who holds control (also while a paused holder's lease is reserved for it)."""
        now = self._clock()
        with self._lock:
            lease = self._current(now)
            if lease is not None:
                return lease.holder
            reserved = self._reserved(now)
            return None if reserved is None else reserved[0]

    def to_json(self) -> dict:
        """``{holder, expires_in_s, paused}``: ``paused`` while a heartbeating holder's
        lease is lapsed but still reserved for it (``expires_in_s``: until others may take
        it)."""
        now = self._clock()
        with self._lock:
            lease = self._current(now)
            if lease is not None:
                return {"holder": lease.holder, "paused": False,
                        "expires_in_s": round(self._expiry(lease) - now, 3)}
            reserved = self._reserved(now)
            if reserved is None:
                return {"holder": None, "expires_in_s": None, "paused": False}
            return {"holder": reserved[0], "expires_in_s": round(reserved[1], 3),
                    "paused": True}


@dataclass(frozen=True)
class CommandLimits:
    """The command executor's limits: a token bucket of ``rate_hz`` sustained and ``burst``
    at once per client and rate kind, and the largest WebSocket message (bytes)."""

    rate_hz: float = 50.0
    burst: int = 100
    max_message_bytes: int = 256 * 1024


class RateLimiter:
    """Token buckets per (client, kind): ``rate_hz`` sustained, ``burst`` at once."""

    def __init__(self, rate_hz: float, burst: int, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (rate_hz > 0 and burst >= 1):
            raise ValueError("rate_hz must be > 0 and burst >= 1")
        self.rate_hz = rate_hz
        self.burst = burst
        self._clock = clock
        self._lock = threading.Lock()
        self._buckets: dict[str, tuple[float, float]] = {}

    def allow(self, key: str) -> bool:
        now = self._clock()
        with self._lock:
            tokens, t = self._buckets.get(key, (float(self.burst), now))
            tokens = min(float(self.burst), tokens + (now - t) * self.rate_hz)
            ok = tokens >= 1.0
            self._buckets[key] = (tokens - 1.0 if ok else tokens, now)
            if len(self._buckets) > 10_000:  # bounded memory whatever the clients claim
                self._buckets.pop(next(iter(self._buckets)))
            return ok


class BodySizeLimit:
    """ASGI middleware: 413 for HTTP request bodies over ``max_bytes`` (by Content-Length,
    or counted while streaming when there is none)."""

    def __init__(self, app, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    too_big = int(value) > self.max_bytes
                except ValueError:
                    too_big = True
                if too_big:
                    await self._refuse(send)
                    return
        seen = 0

        async def limited_receive():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise _TooLarge(self.max_bytes)
            return message

        try:
            await self.app(scope, limited_receive, send)
        except _TooLarge:
            await self._refuse(send)

    async def _refuse(self, send) -> None:
        body = (b'{"detail":"request body too large (limit %d bytes)"}' % self.max_bytes)
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class _TooLarge(HTTPException):
    """Raised while the body streams in; an HTTPException so that FastAPI, which turns other
    errors raised while it reads a body into 400, answers 413."""

    def __init__(self, max_bytes: int) -> None:
        super().__init__(413, f"request body too large (limit {max_bytes} bytes)")
