"""Start the surgeon console (default: on the simulated stereo bench).

    laser-console [--bench sim|FILE] [--host 127.0.0.1] [--port 8000] [--viser-port 8080]
                  [--mode stereo] [--token TOKEN] [--db PATH | --no-record]
                  [--no-images | --image-fps 10 --image-codec jpeg|png]
                  [--max-sessions-gb 20]
                  [--allowed-host NAME ...]
    laser-console --bench FILE --check     # bring-up check of a bench, exit 0 or 1

Prints the page URL (with the access token) and stops cleanly on Ctrl-C / SIGTERM: the
servo loop, frame and 3D-view threads are stopped, the laser put in standby, the mirror
held, the session recording closed and both ports released.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import math
import os
import secrets
import signal
import sys
import threading
from collections.abc import Sequence

import numpy as np
import uvicorn

from servo.assemble import open_bench, sim_bench
from servo.benchfile import BenchFileError
from servo.bringup import check_bench
from servo.dose import SpotModel
from servo.geometry import transform_points
from servo.recording import default_db_path
from servo.sim.motion import MOTION_PRESETS, amplitude_problem

from .api import DEFAULT_HOSTS, create_app
from .loop_process import LoopProcessError, LoopProcessSpec, RemoteConsole
from .presence_socket import PresenceSocketSpec
from .runtime import CommandError, Console, ConsoleOptions

log = logging.getLogger("laser-console")

VIEW_HZ = 20.0


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="laser-console", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bench", default="sim", metavar="sim|FILE",
                    help="the bench: 'sim' (the simulated Table II bench, default) or a bench "
                         "file (TOML, see benches/)")
    ap.add_argument("--check", action="store_true",
                    help="open every device of the bench, grab, move the mirror a small step "
                         "and back, check the calibration; print a report and exit 0 or 1")
    ap.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    ap.add_argument("--port", type=int, default=8000, help="web console port (default 8000)")
    ap.add_argument("--viser-port", type=int, default=8080,
                    help="viser 3D view port (default 8080; 0 = any free port)")
    ap.add_argument("--no-viser", action="store_true", help="do not start the 3D view")
    ap.add_argument("--mode", choices=["mono", "stereo"], default="stereo")
    ap.add_argument("--period-ms", type=float, default=2.0,
                    help="servo loop period (ms, default 2; 1 is supported)")
    ap.add_argument("--loop-process", action="store_true",
                    help="run the servo loop in a process of its own at a raised priority "
                         "(issue 11; see README, 'The servo loop process')")
    ap.add_argument("--loop-priority", type=int, default=10, metavar="N",
                    help="with --loop-process: its SCHED_FIFO priority where permitted "
                         "(1-99, default 10; 0 = normal priority)")
    ap.add_argument("--loop-watchdog-ms", type=float, default=None,
                    help="with --loop-process: declare it hung after this long without a step "
                         "(default 1000 ms; a late step latches loop_overrun from 100 ms)")
    ap.add_argument("--presence-port", type=int, default=0, metavar="PORT",
                    help="with --loop-process: the port of its presence socket, which takes "
                         "the page's heartbeats (default 0: any free port, in /api/info)")
    ap.add_argument("--specular", action="store_true",
                    help="render specular highlights on the simulated tissue (--bench sim)")
    ap.add_argument("--tissue-motion", choices=list(MOTION_PRESETS),
                    default="none",
                    help="physiological motion of the simulated tissue (--bench sim): "
                         "breathing 0.25 Hz, pulsation 1.2 Hz, or both (default none)")
    ap.add_argument("--breathing-mm", type=float, default=2.0,
                    help="breathing amplitude, peak (mm, default 2)")
    ap.add_argument("--pulse-mm", type=float, default=0.2,
                    help="pulsation amplitude, peak (mm, default 0.2)")
    ap.add_argument("--tissue-tracking", choices=["auto", "on", "off"], default="auto",
                    help="anchor targets, paths and zones to the tissue by its texture "
                         "(auto: on when the simulated tissue moves)")
    ap.add_argument("--learn-background", choices=["auto", "on", "off"], default="auto",
                    help="the spot detectors learn the tissue under a moving spot, for "
                         "still tissue (auto: on on the simulated bench without tissue "
                         "motion; never with tissue tracking)")
    ap.add_argument("--token", default=os.environ.get("LASER_CONSOLE_TOKEN"),
                    help="access token (default: $LASER_CONSOLE_TOKEN, else a random one)")
    ap.add_argument("--db", default=None,
                    help="session recording (SQLite) file (default: $LASER_CONSOLE_DB, else "
                         "~/.local/share/laser-console/sessions.sqlite)")
    ap.add_argument("--no-record", action="store_true", help="do not record the session")
    ap.add_argument("--no-images", action="store_true",
                    help="record telemetry and events only, not the camera images")
    ap.add_argument("--image-fps", type=float, default=10.0,
                    help="camera images recorded per second per camera (default 10)")
    ap.add_argument("--image-every", type=int, default=None, metavar="N",
                    help="record every N-th camera frame instead of --image-fps")
    ap.add_argument("--image-codec", choices=["jpeg", "png"], default="jpeg",
                    help="jpeg (quality 90, default) or png (lossless, slow)")
    ap.add_argument("--max-sessions-gb", type=float, default=20.0,
                    help="disk limit of all sessions' images, oldest session removed first "
                         "(default 20; 0 = no limit)")
    ap.add_argument("--power-w", type=float, default=2.0,
                    help="treatment laser power for the dose on the tissue (W, default 2)")
    ap.add_argument("--spot-diameter-mm", type=float, default=0.5,
                    help="treatment spot diameter on the tissue (mm, default 0.5)")
    ap.add_argument("--max-fluence-j-cm2", type=float, default=None,
                    help="fluence limit per area enforced by the interlock (J/cm^2; "
                         "default none)")
    ap.add_argument("--allowed-host", action="append", default=[], metavar="NAME",
                    help="extra Host header value to accept (DNS-rebinding allowlist; the "
                         "bind address and localhost are always accepted)")
    args = ap.parse_args(argv)
    for name in ("port", "viser_port", "presence_port"):
        p = getattr(args, name)
        if not 0 <= p <= 65535:
            ap.error(f"--{name.replace('_', '-')} must be a port number (0-65535)")
    if args.token is not None and len(args.token) < 8:
        ap.error("--token must be at least 8 characters")
    if not (args.image_fps > 0 and args.image_fps <= 1000):
        ap.error("--image-fps must be in (0, 1000]")
    if args.image_every is not None and args.image_every < 1:
        ap.error("--image-every must be an integer >= 1")
    if args.max_sessions_gb < 0:
        ap.error("--max-sessions-gb must be >= 0")
    try:
        SpotModel(args.power_w, args.spot_diameter_mm)
    except ValueError as exc:
        ap.error(f"--power-w / --spot-diameter-mm: {exc}")
    if args.max_fluence_j_cm2 is not None and not (
            math.isfinite(args.max_fluence_j_cm2) and args.max_fluence_j_cm2 > 0):
        ap.error("--max-fluence-j-cm2 must be a positive fluence (J/cm^2)")
    if not (math.isfinite(args.period_ms) and 0.5 <= args.period_ms <= 50):
        ap.error("--period-ms must be in [0.5, 50] ms")
    if not 0 <= args.loop_priority <= 99:
        ap.error("--loop-priority must be in 0-99")
    if args.loop_watchdog_ms is not None and not (
            math.isfinite(args.loop_watchdog_ms) and args.loop_watchdog_ms >= 2 * args.period_ms):
        ap.error("--loop-watchdog-ms must be at least two periods")
    if args.presence_port and not args.loop_process:
        ap.error("--presence-port is for --loop-process (the in-process console takes the "
                 "heartbeats on /ws)")
    if args.presence_port and args.presence_port in (args.port, args.viser_port):
        ap.error("--presence-port must differ from --port and --viser-port")
    if args.specular and args.bench != "sim":
        ap.error("--specular is for --bench sim (a bench file sets [sim] specular)")
    if args.tissue_motion != "none" and args.bench != "sim":
        ap.error("--tissue-motion is for --bench sim (a bench file sets [sim] tissue_motion)")
    if problem := amplitude_problem(breathing_mm=args.breathing_mm, pulse_mm=args.pulse_mm):
        ap.error(problem)
    return args


class ViewPublisher:
    """Feeds the viser 3D view from the console at ``VIEW_HZ`` in its own thread, so the
    servo loop never waits for the view."""

    def __init__(self, console: Console, view) -> None:
        self.console = console
        self.view = view
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="view3d", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while not self._stop.wait(1.0 / VIEW_HZ):
            try:
                tel = self.console.last_telemetry()
                if tel is None:
                    continue
                self.view.update(mirror_rad=np.array(tel.mirror_rad),
                                 frames=self.console.latest_frames, spots=tel.spots,
                                 laser=tel.laser)
            except CommandError:  # the loop process is gone: the page says so
                continue
            except Exception:  # the view is a convenience: never take the console down
                log.exception("3D view update failed")


def target_from_3d(console: Console, X_mm: np.ndarray) -> None:
    """A click on the tissue in the 3D view: project the point into the lead (left) image
    through the auxiliary mirror (eq. 15) and set it as the desired spot."""
    rig = console.rig
    uv = rig.cameras["left"].project(transform_points(rig.aux.w_D, np.asarray(X_mm)))[0]
    try:
        console.set_target("left", float(uv[0]), float(uv[1]))
    except CommandError as exc:
        log.warning("3D target refused: %s", exc.message)


def _raise_system_exit(signum: int, frame: object) -> None:
    raise SystemExit(0)


def _sim_options(args: argparse.Namespace) -> dict:
    """The simulated scene's options of the command line (:func:`servo.assemble.sim_bench`)."""
    return {"specular": args.specular, "tissue_motion": args.tissue_motion,
            "breathing_mm": args.breathing_mm, "pulse_mm": args.pulse_mm}


def _open(args: argparse.Namespace):
    """The bench of ``--bench``; a bench file or calibration that cannot be used exits 2
    with the reason."""
    try:
        if args.bench == "sim":
            return sim_bench(**_sim_options(args))
        return open_bench(args.bench)
    except BenchFileError as exc:
        print(f"laser-console: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.check:
        try:
            report = check_bench(args.bench)
        except BenchFileError as exc:
            print(f"laser-console: {exc}", file=sys.stderr)
            return 2
        print(report.text(), flush=True)
        return 0 if report.ok else 1
    token = args.token or secrets.token_urlsafe(18)
    if not _is_loopback(args.host):
        log.warning("binding %s: the console is reachable from the network; protect the "
                    "token", args.host)
    db = None if args.no_record else str(args.db or default_db_path())
    options = ConsoleOptions(
        mode=args.mode, period_s=args.period_ms * 1e-3, db_path=db, images=not args.no_images,
        image_fps=args.image_fps, image_every_n=args.image_every,
        image_codec=args.image_codec, max_sessions_gb=args.max_sessions_gb or None,
        power_w=args.power_w, spot_diameter_mm=args.spot_diameter_mm,
        max_fluence_j_cm2=args.max_fluence_j_cm2, tissue_tracking=args.tissue_tracking,
        learn_background=args.learn_background)
    hosts = list(DEFAULT_HOSTS) + [args.host] + list(args.allowed_host)
    if not args.loop_process:
        console = Console(options, bench=_open(args))
    else:
        # The page's heartbeats go straight to the loop process (app.presence_socket).
        presence = PresenceSocketSpec(host=args.host, port=args.presence_port, token=token,
                                      web_port=args.port, allowed_hosts=tuple(hosts))
        console = RemoteConsole(
            LoopProcessSpec(options, bench=args.bench, sim=_sim_options(args),
                            fifo_priority=args.loop_priority, presence=presence),
            watchdog_s=None if args.loop_watchdog_ms is None else args.loop_watchdog_ms * 1e-3)
        try:
            console.start()  # the bench is opened in the loop process
        except LoopProcessError as exc:
            print(f"laser-console: {exc}", file=sys.stderr)
            return 2
    view = publisher = None
    viser_url = None
    if not args.no_viser and console.rig is None:
        log.warning("no 3D view: the bench file describes hardware, whose geometry the "
                    "console does not know")
    elif not args.no_viser:
        from .view3d import BenchView

        view = BenchView(console.rig, host=args.host, port=args.viser_port,
                         on_target=lambda X: target_from_3d(console, X))
        shown = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
        viser_url = f"http://{shown}:{view.port}"
    if args.host in ("0.0.0.0", "::"):
        log.warning("binding all interfaces: only Host headers in %s are accepted; add the "
                    "machine's name or address with --allowed-host", sorted(set(hosts)))
    app = create_app(console, token=token, viser_url=viser_url, allowed_hosts=hosts)
    # MJPEG streams never end by themselves: give open connections 2 s at shutdown.
    config = uvicorn.Config(app, host=args.host, port=args.port, log_level="warning",
                            ws_ping_interval=20, timeout_graceful_shutdown=2.0,
                            ws_max_size=512 * 1024, limit_concurrency=64)
    server = uvicorn.Server(config)
    console.start()  # the in-process console starts here (a RemoteConsole already runs)
    if view is not None:
        publisher = ViewPublisher(console, view)
        publisher.start()
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
    print(f"Laser console: http://{shown}:{args.port}/?token={token}", flush=True)
    if viser_url:
        print(f"3D bench view: {viser_url}", flush=True)
    if db:
        print(f"Recording session {console.session_id} to {db}", flush=True)
    # uvicorn handles SIGINT/SIGTERM, shuts down, then re-raises the signal to the handler
    # that was installed before it: make that SIGTERM handler an exception, so the clean-up
    # below runs (the default one would kill the process with the mirror not held).
    signal.signal(signal.SIGTERM, _raise_system_exit)
    try:
        server.run()
    except (KeyboardInterrupt, SystemExit):
        pass
    finally:
        if publisher is not None:
            publisher.stop()
        console.stop()
        if view is not None:
            view.close()
        print("Laser console stopped.", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
