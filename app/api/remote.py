"""The command executor of a console in the loop process (``--loop-process``).

The executor (rate limits, the control lease, audit) runs in the loop process, next to the
presence socket that takes the page's heartbeats there (:mod:`app.presence_socket`), so
that one lease sees both. On the web side, :class:`RemoteExecutor` has the executor's
surface: WebSocket messages are parsed and validated here (a malformed one never crosses
the pipe), and each command is one call to the child, which answers after the loop step
that applied it, as in one process.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from .commands import CommandExecutor

if TYPE_CHECKING:
    from ..loop_process import RemoteConsole

__all__ = ["RemoteExecutor", "RemoteLease"]


class RemoteLease:
    """The child's control lease, as the web side reads and releases it."""

    def __init__(self, console: RemoteConsole) -> None:
        self._console = console

    def to_json(self) -> dict:
        return self._console.control_json()

    def holder(self) -> str | None:
        return self.to_json()["holder"]

    def release(self, client: str) -> bool:
        return self._console.release_lease(client)


class RemoteExecutor(CommandExecutor):
    """:class:`~app.api.commands.CommandExecutor` whose commands run in the loop process
    (its limits are the loop process's: ``LoopProcessSpec.commands``)."""

    def __init__(self, console: RemoteConsole) -> None:
        limits = console.spec.commands
        super().__init__(console, lease=RemoteLease(console), rate_hz=limits.rate_hz,
                         burst=limits.burst, max_message_bytes=limits.max_message_bytes)

    def telemetry_parts(self) -> tuple[Any, dict, dict]:
        # One call instead of three: each is a round trip to the loop process (4-6 thread
        # wake-ups), and /ws asks 40 times a second per page.
        return self.console.telemetry_parts()

    def execute(self, name: str, client: str, body: BaseModel | None, *,
                received_s: float | None = None) -> Any:
        return self.console.execute_command(name, client, body, received_s=received_s)
