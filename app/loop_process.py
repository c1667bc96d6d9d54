"""The servo loop in its own process, so that nothing the web side does can delay a step.

``python -m app --loop-process`` runs the :class:`~app.runtime.Console` (bench I/O, detection, fault
checks, control, mirror driver, laser gate, session recording, JPEG encoding of the panes)
in a child process, and the web server (uvicorn, the API, the WebSocket, the viser 3D view)
in the parent. The web side talks to the child through a :class:`RemoteConsole`, which has
the surface of the Console the API uses; every call is a message on a pipe, answered once
the child's Console answered it, so a command is still answered after the step that applied
it was published.

The command executor (rate limits, the control lease, audit; :mod:`app.api.commands`)
runs in the child too, and so does the page's presence link: the child serves its own
presence WebSocket (:mod:`app.presence_socket`), so that the heartbeats, the one signal
with a deadline, reach the loop without the web process, which runs at normal priority and
shares the machine with the browser. (Through the web process they reached the loop
430-760 ms apart in the browser tests, seconds apart at worst.) The web side's commands
reach the same executor as one call each (:class:`app.api.remote.RemoteExecutor`).

Not the default yet (issue 11 is open): see README, "The servo loop process", for what it
measures and what is still missing.

Why a process: in one interpreter the loop shares the GIL with the web server's threads.
When the machine is loaded (a browser rendering the 3D view in software, another job), the
operating system leaves a web thread holding the GIL off the CPU for tens to hundreds of
milliseconds, and the loop waits behind it, even at a real-time priority (measured on this
2-core machine: 140-200 ms steps with Chromium showing the page; see ``tools.loop_benchmark``).

Scheduling
    The child raises its priority before it starts any thread, so that every thread of the
    loop's process inherits it: ``SCHED_FIFO`` (priority 10 by default) where the OS
    permits (root, or ``CAP_SYS_NICE``, or an ``rtprio`` limit), else ``nice -10``, else
    none; what was obtained is in ``GET /api/state`` as ``loop_process.priority``. The
    loop thread itself then goes one priority higher: at equal priority a ``SCHED_FIFO``
    thread is never preempted by another, and the JPEG encoder and the simulated cameras'
    renderer can keep both cores for milliseconds. (The loop thread alone at ``SCHED_FIFO``,
    the others at normal priority, was tried on 2026-12-22 and is worse: the loop then waits
    for the GIL behind a normal-priority thread that the OS took off the CPU. Loop benchmark
    with one core busy and the page open, 15 s: 385-404 steps/s, p99 step interval
    19-21 ms, against 483 steps/s and 8.6 ms, and the page's heartbeats no closer together,
    p99 279-332 / max 414-495 ms against 233 / 334 ms.) Linux throttles real-time threads to
    95 % of the CPU, so a runaway loop cannot lock the machine. Start-up objects are
    frozen out of the garbage collector's scans (``gc.freeze``) and full collections are
    made rare (:data:`GC_FULL_EVERY`): with one core busy, p99 step interval 3.8 ms and
    max 22.7 ms, against 4.5 and 30.3 ms with CPython's default (``tools.loop_benchmark
    --busy 1 --loop-process``, 15 s). A thread waiting for the GIL gets it after at most
    :data:`SWITCH_INTERVAL_S` (CPython's 5 ms default is more than a period), and the
    telemetry history is streamed to the web process rather than pickled whole on every
    request (:func:`_serve`).

Liveness and the laser watchdog
    After every step the child writes the time (``CLOCK_MONOTONIC``, shared by processes)
    and whether the treatment laser is emitting into shared memory. A watcher thread in the
    parent wakes every millisecond. When the child exited, it knows at once (the process
    sentinel); when the child wrote no step for ``watchdog_s`` it is hung. Either way the
    parent kills the child (a hung loop must not wake up and emit), latches the fault
    ``loop_process`` in what it shows, answers every command with 503 and reports the
    laser off. ``watchdog_s`` defaults to 1 s: a step that is merely late is the loop's own
    business (it latches ``loop_overrun`` from 100 ms while armed, as in one process), and
    at ``SCHED_FIFO`` on this 2-core machine, with a core kept busy and Chromium rendering
    the page, steps were still measured up to 45 ms apart, once 103 ms (issue 11), so a
    10 ms watchdog would stop healthy consoles. The simulated treatment output is a watchdog:
    :meth:`RemoteConsole.laser_output` is on only while the child refreshes it every
    period. Real hardware needs the same in hardware (README, "Running on a real bench": a
    retriggerable enable line).
"""

from __future__ import annotations

import ctypes
import dataclasses
import gc
import itertools
import logging
import multiprocessing as mp
import multiprocessing.connection
import operator
import os
import pickle
import signal
import sys
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

from servo.loop import Telemetry

from .control import CommandLimits
from .runtime import CommandError, ConsoleOptions, records_since

if TYPE_CHECKING:
    from .presence_socket import PresenceSocketSpec

__all__ = ["LoopProcessError", "LoopProcessSpec", "RemoteConsole", "raise_priority"]

log = logging.getLogger(__name__)

# What the web side may ask of the child's Console: methods, and properties read by name.
_METHODS = frozenset({
    "add_zone", "arm", "audit", "calibration_health", "camera_health", "clear", "clear_dose",
    "config", "configure", "delete_zone", "disarm", "dose_map", "dose_overlay_png",
    "dose_summary", "emergency_stop", "flush_recording", "heartbeat", "heartbeat_summary",
    "last_telemetry", "latest_frames", "latest_jpeg", "live_status", "recover",
    "release_presence", "reset", "safety_json", "set_dose", "set_path", "set_pattern",
    "set_target", "set_targets", "start_servo", "state", "stop_servo", "undo", "wait_jpeg",
    "warnings", "zones",
})
_PROPERTIES = frozenset({"running", "loop_hz", "fps", "session_id"})
# Calls that may wait a second (an MJPEG stream's next frame): a pool of their own, so that
# they neither hold up the other calls nor start a thread per frame.
_BLOCKING = frozenset({"wait_jpeg"})
BLOCKING_WORKERS = 16  # streams waiting at once; more wait their turn
_FAULT = "loop_process"
GC_FULL_EVERY = 1000  # gen-1 collections per full one (CPython's default: 10)
HANG_S = 1.0  # no step for this long: hung (a long step is the loop's own loop_overrun)
_SHARED = ("step_monotonic_s", "emitting", "steps")
RECORDS_EVERY_S = 0.02  # the telemetry records go to the web process at least this often
# The longest a thread of the loop process holds the GIL while another one waits for it
# (CPython's default is 5 ms, more than a 2 ms period).
SWITCH_INTERVAL_S = 0.0005
_TEL_FIELDS = tuple(f.name for f in dataclasses.fields(Telemetry))
_tel_values = operator.attrgetter(*_TEL_FIELDS)
PR_SET_PDEATHSIG = 1


class LoopProcessError(RuntimeError):
    """The loop process could not be started (a bench that cannot be opened, ...)."""


@dataclass(frozen=True)
class LoopProcessSpec:
    """What the child builds: the console's options and the bench.

    Parameters
    ----------
    options : the Console's options (period, mode, recording, dose, ...).
    bench : ``"sim"`` (the simulated Table II bench) or the path of a bench file (TOML).
    sim : the simulated scene's options (``bench="sim"`` only;
        :func:`servo.assemble.sim_bench`: specular, tissue_motion, ...).
    fifo_priority : the ``SCHED_FIFO`` priority to ask for (1-99); 0 asks for none.
    commands : the per-client rate limits and the message size limit of the command
        executor, which runs in the child with the control lease (see
        :class:`app.api.remote.RemoteExecutor`).
    presence : the child's own presence WebSocket (:mod:`app.presence_socket`); None: none
        (heartbeats then come only through the web process).
    """

    options: ConsoleOptions
    bench: str = "sim"
    sim: dict = field(default_factory=dict)
    fifo_priority: int = 10
    commands: CommandLimits = field(default_factory=CommandLimits)
    presence: PresenceSocketSpec | None = None


def raise_priority(fifo_priority: int = 10) -> str:
    """Raise the calling thread's scheduling priority (threads it starts later inherit it).

    Tries ``SCHED_FIFO`` at ``fifo_priority``, then ``nice -10``; returns what was obtained,
    e.g. ``"SCHED_FIFO 10"``, ``"nice -10"`` or ``"normal (...why...)"``; never raises.
    """
    if fifo_priority <= 0:
        return "normal (not requested)"
    why = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
        return f"SCHED_FIFO {fifo_priority}"
    except (AttributeError, OSError) as exc:  # no SCHED_FIFO here, or not permitted
        why.append(f"SCHED_FIFO: {exc}")
    try:
        os.setpriority(os.PRIO_PROCESS, 0, -10)
        return "nice -10"
    except (AttributeError, OSError) as exc:
        why.append(f"nice: {exc}")
    return f"normal ({'; '.join(why)})"


def _raise_loop_thread(console, fifo_priority: int) -> str | None:
    """Put the console's loop thread one real-time priority above the process's other
    threads (which inherited ``SCHED_FIFO`` from the main thread): at equal priority a
    ``SCHED_FIFO`` thread is never preempted by another, so the JPEG encoder and the
    frame renderer, busy on both cores, held the waking loop thread off for milliseconds.
    Returns what the process's threads got, or None when it failed."""
    loop = next((t for t in console._threads if t.name == "servo-loop"), None)
    if loop is None or loop.native_id is None:
        return None
    try:
        os.sched_setscheduler(loop.native_id, os.SCHED_FIFO, os.sched_param(fifo_priority))
    except OSError as exc:
        log.warning("the loop thread stays at the process's priority: %s", exc)
        return None
    return f"SCHED_FIFO {fifo_priority} (loop thread), {fifo_priority - 1} (others)"


def _die_with_parent() -> None:
    """Ask Linux to send SIGTERM to this process when its parent dies (best effort)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def _portable(exc: BaseException) -> BaseException:
    """An exception that survives pickling (the API maps CommandError to its status)."""
    try:
        return pickle.loads(pickle.dumps(exc))
    except Exception:  # noqa: BLE001 - any exception type may come out of a command
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _child_main(conn, shared, spec: LoopProcessSpec) -> None:
    """The loop process: open the bench, run the Console, answer the web side's calls."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which stops us

    def terminate(signum: int, frame: object) -> None:
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, terminate)
    _die_with_parent()
    priority = raise_priority(spec.fifo_priority)
    from servo.assemble import open_bench, sim_bench

    from .runtime import Console

    try:
        opened = sim_bench(**spec.sim) if spec.bench == "sim" \
            else open_bench(spec.bench)
        console = Console(spec.options, bench=opened)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which exits with it
        conn.send(("failed", str(exc)))
        return
    treatment = console.bench.treatment

    def publish() -> None:  # after every step, in the loop thread
        shared[1] = 1.0 if treatment.emitting else 0.0
        shared[2] += 1.0
        shared[0] = time.monotonic()

    console.step_hook = publish
    records: deque[Telemetry] = deque()  # made by the loop thread, not yet sent
    console.record_hook = records.append
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        console.start()
    except Exception as exc:  # noqa: BLE001
        conn.send(("failed", f"the console did not start: {exc}"))
        console.stop()
        return
    publish()
    if priority.startswith("SCHED_FIFO"):
        priority = _raise_loop_thread(console, spec.fifo_priority + 1) or priority
    executor = _executor(console, spec)
    presence = None
    if spec.presence is not None:  # its threads inherit the process's priority
        from .presence_socket import PresenceSocket

        try:
            presence = PresenceSocket(executor, spec.presence).start()
        except OSError as exc:
            conn.send(("failed", f"the presence socket cannot listen on "
                                 f"{spec.presence.host}:{spec.presence.port}: {exc}"))
            console.stop()
            return
    # Garbage collection under control: what start-up made leaves the collector's scans,
    # and full collections (15-29 ms pauses of this process, measured) come 100 times
    # less often; the young generations are collected as usual (about 1 ms).
    gc.freeze()
    gc.set_threshold(700, 10, GC_FULL_EVERY)
    conn.send(("ready", {
        "calibration": console.calibration,
        "size_px": console.size_px, "safety": console.safety, "rig": console.opened.rig,
        "bench_name": console.bench.name, "priority": priority, "pid": os.getpid(),
        "presence_port": None if presence is None else presence.port}))
    try:
        _serve(conn, console, records, executor)
    finally:
        if presence is not None:
            presence.close()
        console.stop()
        try:
            conn.send(("stopped", None))
        except (OSError, ValueError):
            pass


def _executor(console, spec: LoopProcessSpec):
    """The command executor of the loop process: rate limits, the control lease, audit. It
    is here, not in the web process, so that the presence socket's heartbeats and the web
    side's commands meet one lease without crossing the pipe
    (:class:`app.api.remote.RemoteExecutor`)."""
    from .api.commands import CommandExecutor
    from .control import ControlLease

    limits = spec.commands
    return CommandExecutor(
        console, lease=ControlLease(heartbeat_timeout_s=console.safety.heartbeat_timeout_s),
        rate_hz=limits.rate_hz, burst=limits.burst,
        max_message_bytes=limits.max_message_bytes)


def _serve(conn, console, records: deque, executor) -> None:
    """Answer the web side's calls, and stream the telemetry records to it.

    The web process keeps its own copy of the recent records (``history``): pickling the
    whole history for each ``GET /api/telemetry`` here took 45-80 ms, in Python code that
    handed the GIL to the loop thread only every switch interval. Records go in small
    batches instead, every :data:`RECORDS_EVERY_S` and before every answer, so that a
    caller that reads the history once its command returned finds the record of the step
    that applied it (the pipe keeps the order).
    """
    send_lock = threading.Lock()
    pool = ThreadPoolExecutor(max_workers=8, thread_name_prefix="rpc")
    waits = ThreadPoolExecutor(max_workers=BLOCKING_WORKERS, thread_name_prefix="rpc-wait")
    stop = threading.Event()

    def send_records() -> None:  # with send_lock held
        batch = []
        while records:
            batch.append(_tel_values(records.popleft()))
        if batch:
            conn.send_bytes(pickle.dumps(("records", batch), pickle.HIGHEST_PROTOCOL))

    def pump() -> None:
        while not stop.wait(RECORDS_EVERY_S):
            with send_lock:
                try:
                    send_records()
                except (OSError, ValueError):
                    return  # the parent is gone

    def reply(call_id: int, ok: bool, value: Any) -> None:
        try:
            payload = pickle.dumps(("reply", call_id, ok, value), pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # noqa: BLE001 - an answer that cannot cross the pipe
            payload = pickle.dumps(("reply", call_id, False,
                                    RuntimeError(f"unpicklable answer: {exc}")))
        with send_lock:
            try:
                send_records()
                conn.send_bytes(payload)
            except (OSError, ValueError):
                pass  # the parent is gone: the receive side ends

    executor_calls = {"execute": executor.execute, "control_json": executor.lease.to_json,
                      "release_lease": executor.lease.release,
                      "telemetry_parts": executor.telemetry_parts}

    def run(call_id: int, name: str, args: tuple, kwargs: dict) -> None:
        try:
            if name in executor_calls:
                reply(call_id, True, executor_calls[name](*args, **kwargs))
                return
            attr = getattr(console, name)
            reply(call_id, True, attr if name in _PROPERTIES else attr(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - every failure goes back to the caller
            reply(call_id, False, _portable(exc))

    threading.Thread(target=pump, name="records", daemon=True).start()
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return  # the web process is gone
            if msg[0] == "stop":
                return
            _, call_id, name, args, kwargs = msg
            if name not in _METHODS and name not in _PROPERTIES and \
                    name not in executor_calls:
                reply(call_id, False, AttributeError(f"not a console call: {name!r}"))
            elif name in _BLOCKING:
                waits.submit(run, call_id, name, args, kwargs)
            else:
                pool.submit(run, call_id, name, args, kwargs)
    finally:
        stop.set()
        pool.shutdown(wait=False, cancel_futures=True)
        waits.shutdown(wait=False, cancel_futures=True)


class RemoteConsole:
    """The web process's handle on the Console running in the loop process.

    It has the members of :class:`~app.runtime.Console` the API, the WebSocket and the 3D
    view use (commands, ``state``, ``last_telemetry``, ``latest_jpeg``, ...), each a call
    answered by the child, and the start-up facts as attributes (``options``,
    ``calibration``, ``size_px``, ``safety``, ``rig``). After the loop process died or hung
    (see the module docstring) it answers from what it saw last, with the fault
    ``loop_process`` latched and the laser off, and refuses commands with 503.

    Parameters
    ----------
    spec : what the child builds.
    watchdog_s : how long without a step means "hung" (default :data:`HANG_S`, 1 s).
    start_timeout_s : how long the child may take to open the bench and take its first step.
    """

    def __init__(self, spec: LoopProcessSpec, *, watchdog_s: float | None = None,
                 start_timeout_s: float = 120.0) -> None:
        self.spec = spec
        self.options = spec.options
        self._watchdog_s = watchdog_s
        self._start_timeout_s = start_timeout_s
        self._ids = itertools.count(1)
        self._pending: dict[int, Future] = {}
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._dead: str | None = None
        self._dead_at: float | None = None
        self._closing = False
        self._seen: dict[str, Any] = {}  # last answers of the reads, for after a death
        self._proc = None
        self._conn = None
        self.priority = "not started"
        self.pid: int | None = None
        self.presence_port: int | None = None  # the child's presence socket, when it has one
        self.watchdog_s = watchdog_s
        self.max_step_gap_s = 0.0  # the longest time without a step the watcher saw
        self.calls = 0  # calls made to the child (each a round trip on the pipe)
        # The recent records, streamed by the child (see _serve): the same window as the
        # child's own history.
        self._history: deque[Telemetry] = deque(
            maxlen=int(spec.options.history_s / spec.options.period_s))
        self._history_lock = threading.Lock()

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> RemoteConsole:
        if self._proc is not None:
            return self
        ctx = mp.get_context("spawn")  # a fresh interpreter: no threads or locks inherited
        self._shared = ctx.RawArray("d", len(_SHARED))
        self._shared[0] = time.monotonic()
        parent_conn, child_conn = ctx.Pipe()
        self._proc = ctx.Process(target=_child_main, args=(child_conn, self._shared, self.spec),
                                 name="servo-loop", daemon=True)
        self._proc.start()
        child_conn.close()
        self._conn = parent_conn
        try:
            if not parent_conn.poll(self._start_timeout_s):
                raise LoopProcessError(f"the loop process did not start in "
                                       f"{self._start_timeout_s:.0f} s")
            kind, info = parent_conn.recv()
        except (EOFError, OSError) as exc:
            self._proc.join(5.0)
            raise LoopProcessError(f"the loop process exited while starting (code "
                                   f"{self._proc.exitcode})") from exc
        except LoopProcessError:
            self._proc.kill()
            raise
        if kind != "ready":
            self._proc.join(10.0)
            raise LoopProcessError(info)
        self.calibration = info["calibration"]
        self.size_px = info["size_px"]
        self.safety = info["safety"]
        self.rig = info["rig"]
        self.bench_name = info["bench_name"]
        self.priority = info["priority"]
        self.pid = info["pid"]
        self.presence_port = info["presence_port"]
        if self._watchdog_s is None:
            self.watchdog_s = HANG_S
        self._reader = threading.Thread(target=self._read, name="loop-rpc", daemon=True)
        self._watcher = threading.Thread(target=self._watch, name="loop-watchdog", daemon=True)
        self._reader.start()
        self._watcher.start()
        log.info("servo loop process %d at %s, watchdog %.0f ms", self.pid, self.priority,
                 self.watchdog_s * 1e3)
        return self

    def stop(self, timeout_s: float = 15.0) -> None:
        """Stop the child's Console (laser standby, mirror held, recording closed)."""
        if self._proc is None:
            return
        self._closing = True
        if self._proc.is_alive():
            try:
                with self._send_lock:
                    self._conn.send(("stop",))
            except (OSError, ValueError):
                pass
            self._proc.join(timeout_s)
            if self._proc.is_alive():
                log.error("the loop process did not stop in %.0f s: killed", timeout_s)
                self._proc.kill()
                self._proc.join(5.0)
        self._fail_pending(CommandError(503, "console is shutting down"))
        try:
            self._conn.close()
        except OSError:
            pass

    def __enter__(self) -> RemoteConsole:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the pipe ----------------------------------------------------------------------------
    def _read(self) -> None:
        while True:
            try:
                data = self._conn.recv_bytes()
            except (EOFError, OSError):
                self._fail_pending(CommandError(503, self._dead or "console is shutting down"))
                return
            try:
                msg = pickle.loads(data)
            except Exception:  # noqa: BLE001 - its caller times out (503); the others go on
                log.exception("an answer of the loop process could not be read")
                continue
            if msg[0] == "stopped":
                continue
            if msg[0] == "records":
                recs = [Telemetry(*values) for values in msg[1]]
                with self._history_lock:
                    self._history.extend(recs)
                continue
            _, call_id, ok, value = msg
            with self._lock:
                fut = self._pending.pop(call_id, None)
            if fut is not None:
                (fut.set_result if ok else fut.set_exception)(value)

    def _fail_pending(self, exc: BaseException) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        for fut in pending.values():
            if not fut.done():
                fut.set_exception(exc)

    def _call(self, name: str, *args: Any, _timeout_s: float = 10.0, **kwargs: Any) -> Any:
        if self._dead is not None:
            raise CommandError(503, self._dead)
        call_id = next(self._ids)
        self.calls = call_id
        fut: Future = Future()
        with self._lock:
            self._pending[call_id] = fut
        try:
            with self._send_lock:
                self._conn.send(("call", call_id, name, args, kwargs))
        except (OSError, ValueError) as exc:
            with self._lock:
                self._pending.pop(call_id, None)
            raise CommandError(503, self._dead or "the servo loop process is gone") from exc
        try:
            return fut.result(timeout=_timeout_s)
        except TimeoutError as exc:
            with self._lock:
                self._pending.pop(call_id, None)
            raise CommandError(503, "the servo loop process did not answer in time") from exc

    def __getattr__(self, name: str) -> Any:
        if name in _METHODS:
            def call(*args: Any, **kwargs: Any) -> Any:
                return self._call(name, *args, **kwargs)
            call.__name__ = name
            return call
        raise AttributeError(name)

    # -- liveness ----------------------------------------------------------------------------
    def _watch(self) -> None:
        sentinel = self._proc.sentinel
        while not self._closing:
            if mp.connection.wait([sentinel], timeout=0.001):
                if not self._closing:
                    self._declare_dead(f"the servo loop process exited (code "
                                       f"{self._proc.exitcode}): laser off, servo stopped; "
                                       "restart the console")
                return
            age_s = time.monotonic() - self._shared[0]
            self.max_step_gap_s = max(self.max_step_gap_s, age_s)
            if age_s > self.watchdog_s and not self._closing:
                self._proc.kill()  # a hung loop must not wake up and emit
                self._declare_dead(f"the servo loop process hung (no step for "
                                   f"{age_s * 1e3:.0f} ms): killed, laser off, servo "
                                   "stopped; restart the console")
                return

    def _declare_dead(self, message: str) -> None:
        self._dead_at = time.monotonic()
        self._dead = message
        log.error(message)
        self._fail_pending(CommandError(503, message))

    @property
    def dead(self) -> str | None:
        """Why the loop process is gone (None while it runs)."""
        return self._dead

    def laser_output(self) -> bool:
        """The simulated treatment output as a watchdog: on only while the loop process
        says it emits and refreshed that within two periods."""
        if self._dead is not None:
            return False
        fresh = time.monotonic() - self._shared[0] < 2 * self.options.period_s + 1e-3
        return fresh and self._shared[1] > 0.5

    def process_json(self) -> dict:
        """The loop process for ``GET /api/state``: pid, priority, liveness, watchdog."""
        age_s = (self._dead_at or time.monotonic()) - self._shared[0]
        return {"pid": self.pid, "priority": self.priority, "alive": self._dead is None,
                "step_age_ms": round(age_s * 1e3, 2), "steps": int(self._shared[2]),
                "watchdog_ms": round(self.watchdog_s * 1e3, 1),
                "max_step_gap_ms": round(self.max_step_gap_s * 1e3, 1), "calls": self.calls,
                "laser_output": self.laser_output(), "problem": self._dead}

    def _fault_json(self) -> dict:
        return {"code": _FAULT, "message": self._dead, "t": None}

    # -- reads that outlive the process ------------------------------------------------------
    def _read_or_last(self, name: str, *args: Any, **kwargs: Any) -> Any:
        if self._dead is None:
            try:
                value = self._call(name, *args, **kwargs)
                self._seen[name] = value
                return value
            except CommandError:
                if self._dead is None:
                    raise
        return self._seen.get(name)

    def state(self) -> dict:
        out = self._read_or_last("state")
        out = dict(out or {})
        out["loop_process"] = self.process_json()
        if self._dead is not None:
            out.update(laser="standby", enabled=False, loop_hz=0.0, pending_goals=0,
                       faults=list(out.get("faults") or []) + [self._fault_json()])
        return out

    def history(self, since_s: float | None = None) -> list[Telemetry]:
        """The recent records (the child's ``history``, from the web process's copy)."""
        with self._history_lock:
            return records_since(self._history, since_s)

    def last_telemetry(self) -> Telemetry | None:
        # Asked of the child (one record: fast to pickle), so that it is the record of the
        # last step, not of the last batch streamed.
        tel = self._read_or_last("last_telemetry")
        if self._dead is not None and tel is not None:
            tel = replace(tel, laser="standby", faults=tuple(tel.faults) + (_FAULT,))
        return tel

    def live_status(self) -> dict:
        out = dict(self._read_or_last("live_status") or {})
        if self._dead is not None:
            out.update(loop_hz=0.0, pending_goals=0,
                       fault_list=list(out.get("fault_list") or []) + [self._fault_json()],
                       warnings=[self._dead])
        return out

    def warnings(self, *args: Any, **kwargs: Any) -> list[str]:
        if self._dead is not None:
            return [self._dead]
        return self._call("warnings", *args, **kwargs)

    # -- the command executor (in the child, with the control lease) --------------------------
    def execute_command(self, name: str, client: str, body: Any, *,
                        received_s: float | None = None) -> Any:
        """Run command ``name`` through the child's executor (rate limit, lease, run, audit;
        :meth:`app.api.commands.CommandExecutor.execute`)."""
        return self._call("execute", name, client, body, received_s=received_s)

    def control_json(self) -> dict:
        """The control lease (``{holder, expires_in_s, paused}``); nobody's once the loop
        process is gone."""
        if self._dead is None:
            try:
                return self._call("control_json")
            except CommandError:
                if self._dead is None:
                    raise
        return {"holder": None, "expires_in_s": None, "paused": False}

    def telemetry_parts(self) -> tuple[Telemetry | None, dict, dict]:
        """The last record, the live status and the lease, in one call
        (:meth:`app.api.commands.CommandExecutor.telemetry_parts`); after the loop process
        died, what :meth:`last_telemetry`, :meth:`live_status` and :meth:`control_json`
        answer then."""
        if self._dead is None:
            try:
                parts = self._call("telemetry_parts")
                self._seen["last_telemetry"], self._seen["live_status"] = parts[:2]
                return parts
            except CommandError:
                if self._dead is None:
                    raise
        return self.last_telemetry(), self.live_status(), self.control_json()

    def release_lease(self, client: str) -> bool:
        """``client`` gives up the lease (True if it held it)."""
        return False if self._dead is not None else self._call("release_lease", client)

    def release_presence(self) -> None:
        if self._dead is None:
            self._call("release_presence")

    def audit(self, **kwargs: Any) -> None:
        if self._dead is None:  # the session recorder died with the process
            self._call("audit", **kwargs)

    def flush_recording(self, timeout_s: float = 2.0) -> None:
        if self._dead is None:
            self._call("flush_recording", timeout_s, _timeout_s=timeout_s + 5.0)

    def wait_jpeg(self, camera: str, after_seq: int, timeout_s: float = 1.0):
        return self._call("wait_jpeg", camera, after_seq, timeout_s,
                          _timeout_s=timeout_s + 5.0)

    @property
    def running(self) -> bool:
        return self._dead is None and not self._closing and self._call("running")

    @property
    def loop_hz(self) -> float:
        return 0.0 if self._dead is not None else self._call("loop_hz")

    @property
    def fps(self) -> float:
        return 0.0 if self._dead is not None else self._call("fps")

    @property
    def session_id(self) -> int | None:
        return self._read_or_last("session_id") if self._dead is None \
            else self._seen.get("session_id")
