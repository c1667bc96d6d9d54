"""PI GCS backend: a tip/tilt platform behind a PI piezo controller, through ``pipython``.

:class:`PiMirror` drives e.g. an S-330 tip/tilt platform on an E-727 controller in closed
loop: servo on (``SVO``) at open, one ``MOV`` of both axes per loop step, position read-back
(``POS?``), travel limits (``TMN?``/``TMX?``) as :attr:`PiMirror.range_rad`. ``pipython``
(PI's Python package) is imported inside the constructor, so :mod:`servo.hardware` imports
without it.

Connections (exactly one of ``host`` / ``usb_serial``):

- TCP (``host``, ``port`` 50000): through ``pipython``'s pure-Python ``PISocket`` gateway.
  ``GCSDevice().ConnectTCPIP()`` would go through PI's GCS shared library
  (``libpi_pi_gcs2.so``), which is not on PyPI; the socket needs nothing but ``pipython``.
- USB (``usb_serial``): with ``usb_pid`` through ``pipython``'s native ``PIUSB`` (pyusb and
  libusb; not every PI controller supports it on Linux), else ``GCSDevice().ConnectUSB()``
  through PI's GCS library (installed from PI's software CD).

Units: ``units_per_rad`` is the controller's position unit per rad (an S-330 axis configured
in mrad: 1e3; in µrad: 1e6); ``offset_units`` is the controller position of angle 0 and
``sign`` the axis direction, so ``position = offset_units + sign * units_per_rad * angle_rad``.
:attr:`PiMirror.output_v` is the last target in controller units (not volts).

Close: stops driving and keeps the position. It sends no ``HLT``/``STP`` (they would stop a
step still under way at an arbitrary point and set error 10) and leaves the servo on: in
closed loop the controller holds the last target; switching the servo off would let the
piezo creep and drift and, on some controllers, step the output. Switch the servo off on the
controller's own terms (PIMikroMove, or ``SVO`` by hand) when the bench is shut down.

Protocol (what ``tests/gcs_server.py`` answers): GCS 2 ASCII commands terminated by LF; a
multi-line answer ends every line but the last with a space before the LF; ``pipython`` sends
``CSV?`` on connect (to tell GCS 2 from GCS 3), and ``ERR?`` after every command unless
``errcheck=False``. A non-zero ``ERR?`` becomes ``RuntimeError`` with ``pipython``'s text for
the code (the controller itself returns only the number).

Tested here (``tests/test_pi.py``, ``tests/test_hardware_mirror.py``) through the real
``pipython`` client over TCP against ``tests/gcs_server.py`` on 127.0.0.1: connect,
identify, servo on, move and read back, limits -> ``range_rad``, refusal outside it, the
controller's errors, close. Not tested: a real PI controller, USB (native or through PI's
library), GCS 3 controllers, timing on a real network.
"""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Sequence
from typing import Any

import numpy as np

from ._common import check_positive, per_axis

__all__ = ["PiMirror"]


class PiMirror:
    """A tip/tilt platform on a PI GCS controller (implements
    :class:`servo.devices.MirrorOutput`).

    Parameters
    ----------
    host : controller address for TCP (e.g. ``"192.168.0.10"``), or ``None`` for USB.
    port : TCP port (PI controllers listen on 50000).
    usb_serial : controller serial number for USB, or ``None`` for TCP.
    usb_pid : USB product id for ``pipython``'s native USB (``PIUSB``); ``None`` uses PI's
        GCS library.
    axes : (tip, tilt) axis identifiers as the controller names them (``"A", "B"`` or
        ``"1", "2"``).
    units_per_rad : controller units per rad (> 0; scalar or per axis): 1e3 for mrad, 1e6
        for µrad.
    offset_units : controller position at angle 0 (scalar or per axis).
    sign : +1 or -1 per axis.
    servo_on : switch the servo on at open (closed loop); ``False`` requires it on already.
    errcheck : ``ERR?`` after every command (one more round trip each; errors are then
        raised by the call that caused them). Without it, call :meth:`check_error`.
    timeout_s : answer timeout (s).
    connect_timeout_s : TCP connect timeout (s); ``PISocket`` itself has none.

    Attributes
    ----------
    idn : the controller's ``*IDN?`` answer.

    Raises
    ------
    ValueError : a bad argument, named in the message (also an axis the controller lacks).
    RuntimeError : no connection, or the controller refused (its error text included).
    """

    def __init__(
        self,
        *,
        host: str | None = None,
        port: int = 50000,
        usb_serial: str | None = None,
        usb_pid: int | None = None,
        axes: Sequence[str] = ("A", "B"),
        units_per_rad: float | Sequence[float],
        offset_units: float | Sequence[float] = 0.0,
        sign: int | Sequence[int] = 1,
        servo_on: bool = True,
        errcheck: bool = True,
        timeout_s: float = 2.0,
        connect_timeout_s: float = 3.0,
    ) -> None:
        if (host is None) == (usb_serial is None):
            raise ValueError("host / usb_serial: give exactly one (TCP or USB)")
        if host is not None and (not isinstance(host, str) or not host.strip()):
            raise ValueError(f"host: an address, got {host!r}")
        if usb_serial is not None and (not isinstance(usb_serial, str) or not usb_serial.strip()):
            raise ValueError(f"usb_serial: a serial number, got {usb_serial!r}")
        if not isinstance(port, int) or isinstance(port, bool) or not 0 < port < 65536:
            raise ValueError(f"port: 1..65535, got {port!r}")
        if isinstance(axes, str) or not isinstance(axes, Sequence) or len(axes) != 2:
            raise ValueError(f"axes: two axis identifiers (tip, tilt), got {axes!r}")
        self._axes = [str(a).strip() for a in axes]
        if any(not a or " " in a for a in self._axes) or self._axes[0] == self._axes[1]:
            raise ValueError(f"axes: two different identifiers without spaces, got {axes!r}")
        self._upr = per_axis("units_per_rad", units_per_rad)
        if np.any(self._upr <= 0.0):
            raise ValueError(f"units_per_rad: must be positive (the sign is separate), "
                             f"got {units_per_rad!r}")
        self._offset = per_axis("offset_units", offset_units)
        self._sign = per_axis("sign", sign)
        if not np.all(np.isin(self._sign, (-1.0, 1.0))):
            raise ValueError(f"sign: +1 or -1 per axis, got {sign!r}")
        timeout_ms = int(round(check_positive("timeout_s", timeout_s) * 1e3))
        connect_timeout = check_positive("connect_timeout_s", connect_timeout_s)

        try:
            import pipython
            from pipython import GCSError
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise RuntimeError("the pi backend needs the 'pipython' package "
                               "(pip install pipython)") from exc
        self._gcs_error: Any = GCSError
        self._closed = False
        self._dev: Any = None
        where = f"{host}:{port}" if host is not None else f"USB {usb_serial}"
        self._where = where
        try:
            if host is not None:
                # PISocket connects without a timeout (minutes for a wrong address): probe.
                with socket.create_connection((host, port), timeout=connect_timeout):
                    pass
                from pipython.pidevice.interfaces.pisocket import PISocket

                class _Socket(PISocket):
                    # GCSDevice closes its gateway again in __del__; PISocket.close() on a
                    # closed socket raises OSError (EBADF), printed at garbage collection.
                    def close(self) -> None:
                        if not self.connected:
                            return
                        try:
                            super().close()
                        except OSError:
                            # A socket the peer or the OS has closed already: nothing
                            # left to release (shutdown raises ENOTCONN / EBADF).
                            self._socket.close()

                self._dev = pipython.GCSDevice(gateway=_Socket(host, port))
            elif usb_pid is not None:
                from pipython.pidevice.interfaces.piusb import PIUSB

                gateway = PIUSB()
                gateway.connect(usb_serial, int(usb_pid))
                self._dev = pipython.GCSDevice(gateway=gateway)
            else:
                self._dev = pipython.GCSDevice()
                self._dev.ConnectUSB(usb_serial)
            # pipython keeps one class-level list of "connection changed" callbacks for every
            # gateway: each GCSDevice's callback runs when ANY gateway connects, and sends CSV?
            # over its own link (from the connecting thread; on a closed link: EBADF). The
            # device is already typed (GCS 2/3) by now, so take ours off the list.
            from pipython.pidevice.interfaces.pigateway import PIGateway

            PIGateway.unregister_connection_status_changed_callback(
                self._dev.connection_status_changed)
            self._dev.timeout = timeout_ms
            self._dev.errcheck = bool(errcheck)
            self._open(bool(servo_on))
        except BaseException as exc:
            self._closed = True
            if self._dev is not None:
                with contextlib.suppress(Exception):  # the first error is the one to report
                    self._dev.close()
            if isinstance(exc, GCSError):
                raise RuntimeError(f"PI controller at {where}: {exc}") from exc
            if isinstance(exc, OSError):
                raise RuntimeError(f"PI controller at {where}: cannot connect: {exc}") from exc
            raise

    def _open(self, servo_on: bool) -> None:
        self.idn: str = self._dev.qIDN().strip()
        known = [str(a) for a in self._dev.qSAI()]
        missing = [a for a in self._axes if a not in known]
        if missing:
            raise ValueError(f"axes: {missing} not on the controller {self.idn!r} "
                             f"(its axes: {known})")
        if servo_on:
            self._dev.SVO(self._axes, [True, True])
        servo = self._dev.qSVO(self._axes)
        off = [a for a in self._axes if not servo[a]]
        if off:
            raise RuntimeError(f"PI controller at {self._where}: servo off on axes {off} "
                               "(servo_on=False needs them on already)")
        tmn = self._dev.qTMN(self._axes)
        tmx = self._dev.qTMX(self._axes)
        self._tmn_u = np.array([tmn[a] for a in self._axes], dtype=float)
        self._tmx_u = np.array([tmx[a] for a in self._axes], dtype=float)
        ends = np.stack([self._tmn_u, self._tmx_u], axis=1)
        ends = (ends - self._offset[:, None]) / (self._sign * self._upr)[:, None]
        self._range_rad = (ends.min(axis=1), ends.max(axis=1))
        target = self._dev.qMOV(self._axes)  # where the servo holds now
        self._target_u = np.array([target[a] for a in self._axes], dtype=float)

    def _call(self, what: str, method: str, *args: Any) -> Any:
        """``self._dev.<method>(*args)`` with pipython's errors as ``RuntimeError``."""
        if self._closed:
            raise RuntimeError("PiMirror is closed")
        try:
            return getattr(self._dev, method)(*args)
        except self._gcs_error as exc:
            raise RuntimeError(f"PI controller at {self._where}, {what}: {exc}") from exc
        except OSError as exc:
            raise RuntimeError(f"PI controller at {self._where}, {what}: {exc}") from exc

    # -- MirrorOutput ----------------------------------------------------------------------

    @property
    def range_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """(low (2,), high (2,)) angles in rad within the controller's travel limits."""
        return self._range_rad[0].copy(), self._range_rad[1].copy()

    @property
    def axes(self) -> tuple[str, str]:
        """(tip, tilt) controller axis identifiers."""
        return self._axes[0], self._axes[1]

    def angles_to_units(self, angles_rad: np.ndarray) -> np.ndarray:
        """Controller positions (2,) for (tip, tilt) in rad (no limit check)."""
        return self._offset + self._sign * self._upr * np.asarray(angles_rad, dtype=float)

    def units_to_angles(self, units: np.ndarray) -> np.ndarray:
        """(tip, tilt) in rad for controller positions (2,)."""
        return (np.asarray(units, dtype=float) - self._offset) / (self._sign * self._upr)

    def write_angles(self, angles_rad: np.ndarray) -> None:
        """``MOV`` both axes to (tip, tilt) in rad.

        Raises ``ValueError`` outside :attr:`range_rad` (nothing sent), ``RuntimeError``
        when closed or when the controller reports an error.
        """
        a = np.asarray(angles_rad, dtype=float)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"angles_rad: two finite angles (tip, tilt), got {a.tolist()}")
        lo, hi = self._range_rad
        tol = 1e-9 * (hi - lo)  # rounding of a clamp placed exactly on the limit
        if np.any(a < lo - tol) or np.any(a > hi + tol):
            raise ValueError(f"angles_rad {a.tolist()} outside range_rad "
                             f"[{lo.tolist()}, {hi.tolist()}]")
        # Clip the tolerated rounding: the controller refuses (error 7) anything past TMN/TMX.
        u = np.clip(self.angles_to_units(a), self._tmn_u, self._tmx_u)
        self._call("MOV", "MOV", self._axes, [float(u[0]), float(u[1])])
        self._target_u = u

    def read_angles(self) -> np.ndarray:
        """(tip, tilt) in rad from the controller's position sensors (``POS?``)."""
        pos = self._call("POS?", "qPOS", self._axes)
        return self.units_to_angles(np.array([pos[a] for a in self._axes], dtype=float))

    @property
    def output_v(self) -> np.ndarray:
        """The last target (2,) in controller units (e.g. µrad), not volts."""
        return self._target_u.copy()

    def check_error(self) -> None:
        """``ERR?``: ``RuntimeError`` with the controller's error if one is pending."""
        code = int(self._call("ERR?", "qERR"))
        if code:
            raise RuntimeError(f"PI controller at {self._where}: {self._gcs_error(code)}")

    def advance(self, dt_s: float) -> None:
        """Hardware: nothing to simulate."""

    def close(self) -> None:
        """Stop driving: the connection is closed, the servo stays on and holds the last
        target (no ``HLT``, no ``SVO`` off). Idempotent."""
        if self._closed:
            return
        self._closed = True
        dev, self._dev = self._dev, None
        try:
            dev.close()
        except (self._gcs_error, OSError) as exc:
            raise RuntimeError(f"PI controller at {self._where}, close: {exc}") from exc
