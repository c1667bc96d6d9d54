"""The command table and its executor: one table for the REST routes and the WebSocket.

Each command has a body model (or none), whether it needs the control lease, the rate
limiter's kind (``"command"``, ``"heartbeat"``, or ``"safe"``: never limited) and its REST
method and path. :class:`CommandExecutor` runs every command the same way, whatever it came
through: rate limit, lease, run (in the console), audit. The page gets the same table as
``static/js/protocol.js`` (``python -m app.protocol``).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel

from ..control import ControlLease, LeaseHeld, RateLimiter
from ..runtime import CommandError, Console
from .jsonutil import json_default
from .models import (
    Command,
    ConfigPatch,
    DosePatch,
    HeartbeatIn,
    PathIn,
    PatternIn,
    TargetIn,
    TargetsIn,
    ZoneIn,
    ZoneRef,
)

__all__ = ["COMMANDS", "READS", "CommandCall", "CommandExecutor", "CommandSpec", "RateKind",
           "release_control"]

RateKind = Literal["command", "heartbeat", "safe", "read"]


Method = Literal["GET", "POST", "PATCH", "DELETE"]


@dataclass(frozen=True)
class CommandCall:
    """Who sent a command, when it reached the server (``time.monotonic``; None: now) and
    the control lease: what a command may need besides the console and its body."""

    client: str
    received_s: float | None
    lease: ControlLease


Run = Callable[[Console, Any, CommandCall], Any]


@dataclass(frozen=True)
class CommandSpec:
    """One command: body model, lease, rate kind, REST route and what it runs."""

    body: type[BaseModel] | None
    lease: bool
    kind: RateKind
    method: Method
    path: str
    run: Run


def _call_spec(body: type[BaseModel] | None, method: Method, path: str, run: Run, *,
               lease: bool = True, kind: RateKind = "command") -> CommandSpec:
    return CommandSpec(body=body, lease=lease, kind=kind, method=method, path=path, run=run)


def _spec(body: type[BaseModel] | None, method: Method, path: str,
          run: Callable[[Console, Any], Any], **kw: Any) -> CommandSpec:
    """A command that needs only the console and its body (most of them)."""
    return _call_spec(body, method, path, lambda c, b, _call: run(c, b), **kw)


def release_control(console: Console, lease: ControlLease, client: str) -> dict:
    """``client`` gives up the control lease, if it holds it, so another may take it at once
    (not after the 2 s command lease); the holder's presence ends with it (laser STANDBY),
    as when its socket closes. ``{released, control}``."""
    released = lease.release(client)
    if released:
        console.release_presence()
    return {"released": released, "control": lease.to_json()}


COMMANDS: dict[str, CommandSpec] = {
    "target": _spec(TargetIn, "POST", "/api/target",
                    lambda c, b: c.set_target(b.camera, b.u, b.v, correct=b.correct)),
    "targets": _spec(TargetsIn, "POST", "/api/targets",
                     lambda c, b: c.set_targets(b.camera, b.points)),
    "path": _spec(PathIn, "POST", "/api/path",
                  lambda c, b: c.set_path(b.camera, b.points, speed_px_s=b.speed_px_s,
                                          speed_mm_s=b.speed_mm_s, preview=b.preview)),
    "pattern": _spec(PatternIn, "POST", "/api/pattern",
                     lambda c, b: c.set_pattern(b.camera, **b.model_dump(exclude={"camera"}))),
    "config": _spec(ConfigPatch, "PATCH", "/api/config",
                    lambda c, b: c.configure(**b.model_dump(exclude_none=True))),
    "dose_set": _spec(DosePatch, "PATCH", "/api/dose",
                      lambda c, b: c.set_dose(b.model_dump(exclude_unset=True))),
    "dose_clear": _spec(None, "DELETE", "/api/dose", lambda c, _: c.clear_dose()),
    "servo_start": _spec(None, "POST", "/api/servo/start", lambda c, _: c.start_servo()),
    "servo_stop": _spec(None, "POST", "/api/servo/stop", lambda c, _: c.stop_servo()),
    "clear": _spec(None, "POST", "/api/clear", lambda c, _: c.clear()),
    "undo": _spec(None, "POST", "/api/undo", lambda c, _: c.undo()),
    "arm": _spec(None, "POST", "/api/laser/arm", lambda c, _: c.arm()),
    "heartbeat": _call_spec(HeartbeatIn, "POST", "/api/heartbeat",
                            lambda c, b, call: c.heartbeat(b.fire, received_s=call.received_s),
                            kind="heartbeat"),
    "reset": _spec(None, "POST", "/api/stop/reset", lambda c, _: c.reset()),
    "zone_add": _spec(ZoneIn, "POST", "/api/zones", lambda c, b: c.add_zone(b.camera, b.points)),
    "zone_delete": _spec(ZoneRef, "DELETE", "/api/zones/{zone}",
                         lambda c, b: c.delete_zone(b.zone)),
    "zones_clear": _spec(None, "DELETE", "/api/zones", lambda c, _: c.delete_zone(None)),
    "recover": _spec(None, "POST", "/api/mirror/recover", lambda c, _: c.recover()),
    # Anyone may stop or disarm, at any rate: these only ever make things safer.
    "stop": _spec(None, "POST", "/api/stop", lambda c, _: c.emergency_stop(), lease=False,
                  kind="safe"),
    "disarm": _spec(None, "POST", "/api/laser/disarm", lambda c, _: c.disarm(), lease=False,
                    kind="safe"),
    # Give up control (a script done, a page handing over).
    "control_release": _call_spec(None, "POST", "/api/control/release",
                                  lambda c, _, call: release_control(c, call.lease, call.client),
                                  lease=False, kind="safe"),
}

#: Reads the WebSocket also answers (no lease, no rate limit, not audited).
READS: dict[str, tuple[str, str]] = {"state": ("GET", "/api/state")}


def _reply(cmd_id: Any, *, result: Any = None, status: int = 200,
           error: str | None = None) -> dict:
    if error is None:
        return {"type": "reply", "id": cmd_id, "ok": True, "result": result}
    return {"type": "reply", "id": cmd_id, "ok": False, "status": status, "error": error}


class CommandExecutor:
    """Rate limit, lease, run, audit: every command goes through :meth:`execute`.

    Parameters
    ----------
    console : Console
        Runs the commands.
    lease : ControlLease
        Who may command.
    rate_hz, burst : float, int
        Per-client token bucket for each rate kind.
    max_message_bytes : int
        Larger WebSocket messages are refused (413).
    """

    def __init__(self, console: Console, *, lease: ControlLease, rate_hz: float, burst: int,
                 max_message_bytes: int) -> None:
        self.console = console
        self.lease = lease
        self.rate_hz = rate_hz
        self.burst = burst
        self.max_message_bytes = max_message_bytes
        self._limiter = RateLimiter(rate_hz, burst)
        self._last_heartbeat: dict[str, tuple[bool, int]] = {}

    def telemetry_parts(self) -> tuple[Any, dict, dict]:
        """What a telemetry message of ``/ws`` is made of, read together: the last loop
        record (None before the first step), the console's live status and the lease."""
        return (self.console.last_telemetry(), self.console.live_status(),
                self.lease.to_json())

    def state(self) -> dict:
        """``GET /api/state``: the console's snapshot and the control lease."""
        out = self.console.state()
        out["control"] = self.lease.to_json()
        return out

    def execute(self, name: str, client: str, body: BaseModel | None, *,
                received_s: float | None = None) -> Any:
        """Run command ``name`` for ``client``; raises :class:`CommandError` (status,
        message) when refused. ``received_s`` (``time.monotonic``): when the message reached
        the server; a heartbeat's presence runs from then (the time it then waited for a
        worker thread, or behind the socket's previous message, is not the link's)."""
        spec = COMMANDS[name]
        args = None if body is None else body.model_dump()
        console = self.console
        try:
            if spec.kind != "safe" and not self._limiter.allow(f"{client}/{spec.kind}"):
                raise CommandError(429, f"too many {spec.kind}s from {client!r} (limit "
                                        f"{self.rate_hz:g}/s, burst {self.burst})")
            if spec.lease:
                try:
                    self.lease.claim(client, heartbeat=(name == "heartbeat"))
                except LeaseHeld as exc:
                    raise CommandError(409, str(exc)) from exc
            result = spec.run(console, body, CommandCall(client, received_s, self.lease))
        except CommandError as exc:
            if name != "heartbeat" or self._audit_heartbeat(client, body, exc.status):
                console.audit(client=client, command=name, args=args, ok=False,
                              status=exc.status, result=exc.message)
            raise
        if name != "heartbeat" or self._audit_heartbeat(client, body, 200):
            console.audit(client=client, command=name, args=args, ok=True, status=200,
                          result=json.dumps(result, default=json_default)[:500])
        return result

    def _audit_heartbeat(self, client: str, body: BaseModel | None, status: int) -> bool:
        """Heartbeats (10 per second per page) are logged when ``fire`` or the answer
        changes, not each one."""
        key = (bool(getattr(body, "fire", False)), status)
        last = self._last_heartbeat
        changed = last.get(client) != key
        last[client] = key
        if len(last) > 1000:
            last.pop(next(iter(last)))
        return changed

    def handle_message(self, raw: str, client: str, *, received_s: float | None = None
                       ) -> dict:
        """One WebSocket text message -> its reply (never raises); ``received_s`` as in
        :meth:`execute`."""
        if len(raw) > self.max_message_bytes:
            return _reply(None, status=413,
                          error=f"message too large (limit {self.max_message_bytes} bytes)")
        try:
            msg = json.loads(raw)
            cmd = Command.model_validate(msg)
        except (ValueError, TypeError) as exc:
            return _reply(None, status=422, error=f"malformed command: {exc}")
        if cmd.type == "state":
            return _reply(cmd.id, result=self.state())
        if cmd.type not in COMMANDS:
            names = sorted({*COMMANDS, *READS})
            return _reply(cmd.id, status=422,
                          error=f"unknown command type {cmd.type!r}; one of {names}")
        model = COMMANDS[cmd.type].body
        try:
            body = None
            if model is not None:
                fields = {k: v for k, v in msg.items() if k not in ("type", "id")}
                body = model.model_validate(fields)
            return _reply(cmd.id, result=self.execute(cmd.type, client, body,
                                                      received_s=received_s))
        except CommandError as exc:
            return _reply(cmd.id, status=exc.status, error=exc.message)
        except ValueError as exc:  # pydantic ValidationError is a ValueError
            return _reply(cmd.id, status=422, error=str(exc))
