"""A small PI GCS 2 controller on a local TCP port, for testing :mod:`servo.hardware.pi`.

It speaks the ASCII protocol of PI's E-7xx controllers as the real ``pipython`` client uses
it over TCP (``PISocket``): one command per line terminated by LF; an answer of several
lines ends every line but the last with a space before the LF (``"A=1.0 \\nB=2.0\\n"``); the
error is a number that ``ERR?`` returns and clears (``pipython`` sends ``ERR?`` after every
command). Only what the backend and ``pipython``'s connect need is answered: ``*IDN?``,
``CSV?``, ``ERR?``, ``SAI?``, ``SVO``, ``SVO?``, ``MOV``, ``MOV?``, ``POS?``, ``ONT?``,
``TMN?``, ``TMX?``, ``HLT``, ``STP``; anything else sets error 2 (unknown command), as a
controller does. Positions reach their target instantly, or after ``lag_s`` (then ``ONT?``
is false meanwhile).

It is an emulator of the protocol, not of an E-727: the error numbers are PI's (1 parameter
syntax, 2 unknown command, 5 move with servo off, 7 position out of limits, 15 invalid axis
identifier) but nothing else of a real controller's behaviour is modelled.

Usage::

    with GcsServer(axes=("A", "B"), tmn=(-2500.0, -2500.0), tmx=(2500.0, 2500.0)) as srv:
        ...  # connect to ("127.0.0.1", srv.port); srv.received lists the lines it got
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Sequence

__all__ = ["GcsServer"]

IDN = "(c)2024 Physik Instrumente (PI) GmbH & Co. KG, E-727, 0000000000, 00.000 (emulated)"

# PI GCS error numbers (the controller returns only the number; pipython translates it).
E_PARAM_SYNTAX = 1
E_UNKNOWN_COMMAND = 2
E_MOVE_WITHOUT_SERVO = 5
E_POS_OUT_OF_LIMITS = 7
E_INVALID_AXIS = 15


class GcsServer:
    """A threaded GCS 2 controller on 127.0.0.1 (a free port unless ``port`` is given).

    Parameters
    ----------
    axes : axis identifiers as the controller names them (``SAI?``).
    tmn, tmx : travel limits per axis in the controller's unit (``TMN?``, ``TMX?``).
    position : start position per axis (default 0 for every axis).
    servo : start servo state per axis (default off, as after power-up).
    lag_s : time a move takes; 0 moves instantly.
    """

    def __init__(
        self,
        *,
        axes: Sequence[str] = ("A", "B"),
        tmn: Sequence[float] = (-2500.0, -2500.0),
        tmx: Sequence[float] = (2500.0, 2500.0),
        position: Sequence[float] | None = None,
        servo: Sequence[bool] | None = None,
        lag_s: float = 0.0,
        port: int = 0,
    ) -> None:
        self.axes = [str(a) for a in axes]
        n = len(self.axes)
        self.tmn = dict(zip(self.axes, map(float, tmn), strict=True))
        self.tmx = dict(zip(self.axes, map(float, tmx), strict=True))
        pos = [0.0] * n if position is None else [float(p) for p in position]
        self._start = dict(zip(self.axes, pos, strict=True))
        self.target = dict(self._start)
        self._move_t0 = dict.fromkeys(self.axes, 0.0)
        self.servo = dict(zip(self.axes, [False] * n if servo is None else servo, strict=True))
        self.lag_s = float(lag_s)
        self.error = 0
        self.forced_error: int | None = None  # set by a test: the next command fails with it
        self.received: list[str] = []  # every line received, in order
        self._lock = threading.Lock()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", port))
        self._sock.listen(4)
        self._sock.settimeout(0.1)  # so the accept loop sees stop()
        self.port: int = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: list[socket.socket] = []
        self._accept = threading.Thread(target=self._serve, name="gcs-server", daemon=True)
        self._accept.start()

    # -- life cycle --------------------------------------------------------------------------

    def __enter__(self) -> GcsServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        """Close the listening socket and every connection; join the threads."""
        self._stop.set()
        self._accept.join(timeout=2.0)
        for c in self._conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()
        for t in self._threads:
            t.join(timeout=2.0)
        self._sock.close()

    @property
    def connections(self) -> int:
        """Connections accepted so far."""
        return len(self._conns)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._conns.append(conn)
            t = threading.Thread(target=self._client, args=(conn,), daemon=True)
            self._threads.append(t)
            t.start()

    def _client(self, conn: socket.socket) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                data = conn.recv(4096)
            except OSError:
                return
            if not data:
                return
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                answer = self.handle(line.decode("cp1252").strip())
                if answer is not None:
                    try:
                        conn.sendall(answer.encode("cp1252"))
                    except OSError:
                        return

    # -- the controller ----------------------------------------------------------------------

    def position(self, axis: str) -> float:
        """Present position of ``axis`` (linear from start to target over ``lag_s``)."""
        with self._lock:
            return self._position(axis, time.monotonic())

    def _position(self, axis: str, now: float) -> float:
        if self.lag_s <= 0.0:
            return self.target[axis]
        f = min(1.0, (now - self._move_t0[axis]) / self.lag_s)
        return self._start[axis] + f * (self.target[axis] - self._start[axis])

    def _set_error(self, code: int) -> None:
        if self.error == 0:  # a controller keeps the first error until ERR? reads it
            self.error = code

    def _axes_args(self, args: list[str]) -> list[str] | None:
        axes = args or list(self.axes)
        if any(a not in self.axes for a in axes):
            self._set_error(E_INVALID_AXIS)
            return None
        return axes

    @staticmethod
    def _multiline(lines: list[str]) -> str:
        return " \n".join(lines) + "\n"

    def handle(self, line: str) -> str | None:
        """Answer one command line (``None``: a command without an answer)."""
        with self._lock:
            self.received.append(line)
            if not line:
                return None
            cmd, *args = line.split()
            cmd = cmd.upper()
            if cmd == "ERR?":
                err, self.error = self.error, 0
                return f"{err}\n"
            if self.forced_error is not None and cmd not in ("*IDN?", "CSV?"):
                self._set_error(self.forced_error)
                self.forced_error = None
                return "\n" if cmd.endswith("?") else None
            now = time.monotonic()
            if cmd == "*IDN?":
                return IDN + "\n"
            if cmd == "CSV?":
                return "2.0\n"
            if cmd == "SAI?":
                return self._multiline(self.axes)
            if cmd in ("POS?", "MOV?", "SVO?", "ONT?", "TMN?", "TMX?"):
                axes = self._axes_args(args)
                if axes is None:
                    return "\n"
                values = {
                    "POS?": lambda a: f"{self._position(a, now):.6f}",
                    "MOV?": lambda a: f"{self.target[a]:.6f}",
                    "SVO?": lambda a: str(int(self.servo[a])),
                    "ONT?": lambda a: str(int(self._position(a, now) == self.target[a])),
                    "TMN?": lambda a: f"{self.tmn[a]:.6f}",
                    "TMX?": lambda a: f"{self.tmx[a]:.6f}",
                }[cmd]
                return self._multiline([f"{a}={values(a)}" for a in axes])
            if cmd in ("SVO", "MOV"):
                self._set_pairs(cmd, args, now)
                return None
            if cmd in ("HLT", "STP"):
                for a in self.axes:  # stop where it is
                    p = self._position(a, now)
                    self._start[a] = self.target[a] = p
                self._set_error(10)  # "controller was stopped by command", as PI does
                return None
            self._set_error(E_UNKNOWN_COMMAND)
            return "\n" if cmd.endswith("?") else None

    def _set_pairs(self, cmd: str, args: list[str], now: float) -> None:
        if not args or len(args) % 2:
            self._set_error(E_PARAM_SYNTAX)
            return
        pairs: list[tuple[str, float]] = []
        for axis, text in zip(args[::2], args[1::2], strict=True):
            if axis not in self.axes:
                self._set_error(E_INVALID_AXIS)
                return
            try:
                pairs.append((axis, float(text)))
            except ValueError:
                self._set_error(E_PARAM_SYNTAX)
                return
        if cmd == "SVO":
            for axis, v in pairs:
                self.servo[axis] = bool(v)
            return
        # MOV: all targets checked before any axis moves (PI: "if ALL given targets are in range")
        for axis, v in pairs:
            if not self.servo[axis]:
                self._set_error(E_MOVE_WITHOUT_SERVO)
                return
            if not self.tmn[axis] <= v <= self.tmx[axis]:
                self._set_error(E_POS_OUT_OF_LIMITS)
                return
        for axis, v in pairs:
            self._start[axis] = self._position(axis, now)
            self._move_t0[axis] = now
            self.target[axis] = v
