"""The loop process's own presence WebSocket: the page's heartbeats without the web process.

With ``--loop-process`` the servo loop runs in a child process at a raised priority
(:mod:`app.loop_process`) and the web server, at normal priority, shares the machine with
the browser. Heartbeats that went through the web server then reached the loop late when
the web server waited for the CPU (seconds apart at worst on this 2-core machine, README,
"The servo loop process"): the web server was in the path of the one safety signal that
has a deadline. This socket is served by the loop process itself, so a heartbeat is read
by a thread of the loop's priority as soon as it arrives, and the interlock sees the gaps
the browser made, not the web server's.

``ws://<host>:<port>/presence?token=<token>&client=<id>`` (the port is in ``GET /api/info``
as ``presence_port``). It takes heartbeats only, ``{"type": "heartbeat", "fire": bool,
"id": ...}``, and answers each as ``/ws`` does (``{"type": "reply", "id", "ok", ...}``),
through the same command executor, which runs in the loop process with the control lease
(rate limit, lease, audit). Anything else is answered with 422. Closing the socket releases
the client's lease and ends its presence at once, as for ``/ws``.

Access is checked as for the web server, before the WebSocket opens (refusals are HTTP
errors of the handshake): the ``Host`` header against the same allowlist (400), the
``Origin`` against the console page's own origin (the web server's port) and the allowed
ones (403), the token (401 missing, 403 wrong), the client id (400: required, since the
page's presence is tied to its id).
"""

from __future__ import annotations

import http
import json
import logging
import threading
import time
from dataclasses import dataclass
from urllib.parse import parse_qs, urlsplit

from websockets.exceptions import ConnectionClosed
from websockets.sync.server import Request, Response, ServerConnection, serve

from .api.commands import CommandExecutor, release_control
from .api.jsonutil import json_default
from .api.security import token_from, token_matches
from .control import check_client_id

__all__ = ["PATH", "PresenceSocket", "PresenceSocketSpec"]

log = logging.getLogger(__name__)

PATH = "/presence"


@dataclass(frozen=True)
class PresenceSocketSpec:
    """Where the presence socket listens and whom it lets in.

    Parameters
    ----------
    host : bind address (the web server's).
    token : the console's access token.
    web_port : the web server's port: the page's ``Origin`` is ``http(s)://<host>:<web_port>``.
    allowed_hosts : ``Host`` header names accepted (the web server's allowlist; ``"*"``:
        any).
    allowed_origins : more ``Origin`` values accepted.
    port : the port to listen on (0: any free one; the one taken is reported).
    max_message_bytes : larger messages close the socket (1009).
    max_clients : sockets open at once (each has a thread); more are refused with 503.
    """

    host: str
    token: str
    web_port: int
    allowed_hosts: tuple[str, ...]
    allowed_origins: tuple[str, ...] = ()
    port: int = 0
    max_message_bytes: int = 4096
    max_clients: int = 16


def _hostname(value: str) -> str:
    """The name part of a ``Host`` header (``[::1]:8000`` -> ``[::1]``, ``a:80`` -> ``a``)."""
    if value.startswith("["):
        return value[: value.find("]") + 1] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


class PresenceSocket:
    """The presence WebSocket server (a thread, and one thread per connection).

    Parameters
    ----------
    executor : the command executor (with the control lease) of the console.
    spec : where to listen and whom to let in.
    """

    def __init__(self, executor: CommandExecutor, spec: PresenceSocketSpec) -> None:
        self.executor = executor
        self.spec = spec
        self._open = 0  # sockets being handled
        self._open_lock = threading.Lock()
        self._server = serve(self._handle, spec.host, spec.port,
                             process_request=self._check, compression=None,
                             max_size=spec.max_message_bytes, server_header=None)
        self.port: int = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever,
                                        name="presence-socket", daemon=True)

    def start(self) -> PresenceSocket:
        self._thread.start()
        log.info("presence socket on %s:%d", self.spec.host, self.port)
        return self

    def close(self) -> None:
        """Stop listening and close the open sockets (their clients' presence ends)."""
        self._server.shutdown()
        self._thread.join(5.0)

    # -- the handshake -------------------------------------------------------------------------
    def _host_allowed(self, host: str | None) -> bool:
        hosts = self.spec.allowed_hosts
        return "*" in hosts or (host is not None and _hostname(host) in hosts)

    def _origin_allowed(self, origin: str | None) -> bool:
        if origin is None:  # not a browser (scripts, tests)
            return True
        if origin in self.spec.allowed_origins:
            return True
        parts = urlsplit(origin)
        try:
            port = parts.port
        except ValueError:
            return False
        return (parts.scheme in ("http", "https") and port == self.spec.web_port
                and self._host_allowed(parts.netloc))

    def _check(self, connection: ServerConnection, request: Request) -> Response | None:
        url = urlsplit(request.path)
        query = {k: v[-1] for k, v in parse_qs(url.query).items()}
        if url.path != PATH:
            return connection.respond(http.HTTPStatus.NOT_FOUND, f"not found: the presence "
                                      f"socket is {PATH}\n")
        hosts, origins = (request.headers.get_all(h) for h in ("Host", "Origin"))
        if len(hosts) != 1 or not self._host_allowed(hosts[0]):
            return connection.respond(http.HTTPStatus.BAD_REQUEST, "Host not allowed\n")
        if len(origins) > 1 or not self._origin_allowed(origins[0] if origins else None):
            return connection.respond(http.HTTPStatus.FORBIDDEN, "origin not allowed\n")
        auth = request.headers.get_all("Authorization")
        presented = token_from({"authorization": auth[0]} if len(auth) == 1 else {}, query)
        if not presented:
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing access token "
                                      "(?token=)\n")
        if not token_matches(presented, self.spec.token):
            return connection.respond(http.HTTPStatus.FORBIDDEN, "wrong access token\n")
        try:
            check_client_id(query.get("client", ""))
        except ValueError as exc:
            return connection.respond(http.HTTPStatus.BAD_REQUEST, f"?client=: {exc}\n")
        if self._open >= self.spec.max_clients:
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"too many presence sockets open (limit "
                                      f"{self.spec.max_clients})\n")
        return None

    # -- an open socket ------------------------------------------------------------------------
    def _handle(self, ws: ServerConnection) -> None:
        client = parse_qs(urlsplit(ws.request.path).query)["client"][-1]
        with self._open_lock:
            self._open += 1
        try:
            while True:
                raw = ws.recv()
                # Stamped when read: the previous heartbeat's answer (one loop step, a few ms)
                # is all that can come between its arrival and this.
                arrival_s = time.monotonic()
                if not isinstance(raw, str):
                    ws.close(1003, "text frames (JSON) only")
                    return
                ws.send(json.dumps(self._answer(raw, client, arrival_s), default=json_default))
        except ConnectionClosed:
            pass
        except Exception:
            log.exception("presence socket of %s failed", client)
        finally:
            with self._open_lock:
                self._open -= 1
            # The page (or its worker) is gone: do not wait for the heartbeat timeout.
            try:
                release_control(self.executor.console, self.executor.lease, client)
            except Exception:
                log.exception("releasing the control of %s failed", client)

    def _answer(self, raw: str, client: str, arrival_s: float) -> dict:
        try:
            msg = json.loads(raw)
        except ValueError as exc:
            return {"type": "reply", "id": None, "ok": False, "status": 422,
                    "error": f"malformed command: {exc}"}
        kind = msg.get("type") if isinstance(msg, dict) else None
        if kind != "heartbeat":
            return {"type": "reply", "id": msg.get("id") if isinstance(msg, dict) else None,
                    "ok": False, "status": 422,
                    "error": f"the presence socket takes heartbeats only, not {kind!r}; "
                             "send other commands on /ws"}
        return self.executor.handle_message(raw, client, received_s=arrival_s)

