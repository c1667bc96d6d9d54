"""NI-DAQmx backends: the tip/tilt mirror on two analog outputs, the treatment laser's enable.

:class:`NidaqMirror` drives the piezo amplifier of a tip/tilt platform from two AO channels of
an NI card (the paper's bench, Section 5.1), optionally reading the platform's position
sensors back on two AI channels. :class:`NidaqLaserLine` is the treatment laser's emission
enable on one digital output line. Both import ``nidaqmx`` (NI's Python API, MIT) inside their
constructor, so :mod:`servo.hardware` imports without it; ``nidaqmx`` itself needs NI's
NI-DAQmx driver (Windows, or the supported Linux distributions), which this module does not.

Mapping, per axis ``i`` (tip = 0, tilt = 1)::

    volts_v[i] = offset_v[i] + sign[i] * volts_per_rad[i] * angle_rad[i]
    angle_rad[i] = (sensor_v[i] - sensor_offset_v[i]) / sensor_volts_per_rad[i]   (read-back)

``channels[0]`` carries the tip axis and ``channels[1]`` the tilt axis (swap them to swap the
wiring). The voltage limits bound the output on the card itself (``min_val``/``max_val`` of
the channel, so DAQmx refuses anything outside) and define :attr:`NidaqMirror.range_rad`.

Timing: ``"on_demand"`` (every card): each :meth:`NidaqMirror.write_angles` is one software-
timed update that returns once the sample is out. ``"hw_single_point"``: the card's sample
clock at ``sample_rate_hz`` latches each written sample on its next edge (constant latency,
no jitter from the host); PCI/PCIe/PXI cards support it, USB cards (X-series included) do not,
and opening then fails with a message that says so.

Hold on close: :meth:`NidaqMirror.close` writes nothing; it stops and clears the task. NI
cards keep generating an AO channel's last value after its task is cleared (until the device
is reset or powered off); cards that have the ``ao_idle_output_behavior`` property can be
told so explicitly with ``idle_maintain=True`` (others refuse the property, so it is off by
default).

Tested here (``tests/test_nidaq.py``, ``tests/test_hardware_mirror.py``) through
``tests/fake_nidaqmx.py``, a fake of exactly the ``nidaqmx`` calls made below, which records
them and models a card (channel limits, the held outputs, AI inputs set by the test, DO line
levels, no HWTSP on a "USB" card): the volts written for given angles (gain, offset, sign,
channel order), limits -> ``range_rad``, refusal outside it, hold on close, AI read-back, the
laser line off at open and close, active-low. Not tested: a real NI card or driver (none can
be installed here), real HWTSP timing, a card's actual idle behaviour.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from types import ModuleType
from typing import Any

import numpy as np

from ._common import axis_gains, axis_signs, check_positive, per_axis

__all__ = ["NidaqLaserLine", "NidaqMirror"]

TIMINGS = ("on_demand", "hw_single_point")
TERMINALS = {"default": "DEFAULT", "rse": "RSE", "nrse": "NRSE", "diff": "DIFF",
             "pseudo_diff": "PSEUDO_DIFF"}


def _import_nidaqmx(module: ModuleType | None) -> ModuleType:
    """The ``nidaqmx`` package (or the module given, e.g. a test's fake)."""
    if module is not None:
        return module
    try:
        import nidaqmx
        import nidaqmx.constants  # noqa: F401  (submodules used below)
        import nidaqmx.errors  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError(
            "the nidaqmx backend needs the 'nidaqmx' package (pip install nidaqmx) and NI's "
            "NI-DAQmx driver") from exc
    return nidaqmx


def _channel(name: str, value: object) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"{name}: a physical channel name such as 'Dev1/ao0', got {value!r}")
    return value.strip()


def _two_channels(name: str, value: object) -> tuple[str, str]:
    if isinstance(value, str) or not isinstance(value, Sequence) or len(value) != 2:
        raise ValueError(f"{name}: two channels (tip, tilt), got {value!r}")
    chans = (_channel(f"{name}[0]", value[0]), _channel(f"{name}[1]", value[1]))
    if chans[0] == chans[1]:
        raise ValueError(f"{name}: the two axes need two different channels, got {value!r}")
    return chans


def _limits(name: str, value: object) -> np.ndarray:
    """(lo, hi) for both axes or ((lo, hi), (lo, hi)) per axis, as a (2, 2) array [axis, lo|hi]."""
    try:
        arr = np.asarray(value, dtype=float)
        arr = np.broadcast_to(arr, (2, 2)).copy() if arr.shape in ((2,), (2, 2)) else None
    except (TypeError, ValueError):
        arr = None
    if arr is None:
        raise ValueError(f"{name}: (lo_v, hi_v) or one (lo_v, hi_v) per axis, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite, got {value!r}")
    if np.any(arr[:, 0] >= arr[:, 1]):
        raise ValueError(f"{name}: lo must be below hi, got {value!r}")
    return arr


def _angles2(angles_rad: object) -> np.ndarray:
    a = np.asarray(angles_rad, dtype=float)
    if a.shape != (2,):
        raise ValueError(f"angles_rad: shape (2,) (tip, tilt), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"angles_rad: must be finite, got {a.tolist()}")
    return a


class NidaqMirror:
    """A tip/tilt mirror on two NI analog outputs (implements :class:`servo.devices.MirrorOutput`).

    Parameters
    ----------
    channels : (tip, tilt) AO physical channels, e.g. ``("Dev1/ao0", "Dev1/ao1")``.
    volts_per_rad : amplifier input volts per rad of mechanical angle (> 0; scalar or per
        axis). E.g. an amplifier of gain 10 behind a platform tilting 2 mrad over 0..100 V:
        10 V / 2e-3 rad = 5000 V/rad (take the figure from the platform's data sheet or the
        calibration).
    offset_v : input volts at angle 0 (scalar or per axis), e.g. 5 V (the middle of 0..100 V
        at gain 10).
    sign : +1 or -1 per axis (the wiring's direction).
    limits_v : (lo_v, hi_v) for both axes, or one pair per axis: the amplifier's input range.
        Set on the card's channels and the source of :attr:`range_rad`.
    timing : ``"on_demand"`` or ``"hw_single_point"`` (PCI/PCIe/PXI cards only).
    sample_rate_hz : the sample clock of ``"hw_single_point"`` (the loop rate or above).
    sensor_channels : (tip, tilt) AI channels of the position sensors' monitor outputs, or
        ``None`` when not wired (then :meth:`read_angles` is the last written angle).
    sensor_volts_per_rad, sensor_offset_v : the sensors' mapping (non-zero, signed; scalar
        or per axis).
    sensor_limits_v : (lo_v, hi_v) input range of the AI channels.
    sensor_terminal : ``"default"``, ``"rse"``, ``"nrse"``, ``"diff"`` or ``"pseudo_diff"``.
    initial_rad : (tip, tilt) written once at open, or ``None`` to write nothing (the card
        keeps what it held; :attr:`output_v` is then NaN and, without sensors,
        :meth:`read_angles` too, until the first write).
    idle_maintain : set ``ao_idle_output_behavior`` to "maintain existing value" (only cards
        with that property accept it).
    write_timeout_s : timeout of one write (s).
    nidaqmx_module : the module to use instead of ``import nidaqmx`` (tests pass a fake).

    Raises
    ------
    ValueError : a bad argument, named in the message.
    RuntimeError : the driver is missing or the card refused the configuration (DAQmx's
        message included).
    """

    def __init__(
        self,
        channels: Sequence[str] = ("Dev1/ao0", "Dev1/ao1"),
        *,
        volts_per_rad: float | Sequence[float],
        offset_v: float | Sequence[float] = 0.0,
        sign: int | Sequence[int] = 1,
        limits_v: Sequence[float] | Sequence[Sequence[float]] = (-10.0, 10.0),
        timing: str = "on_demand",
        sample_rate_hz: float = 1000.0,
        sensor_channels: Sequence[str] | None = None,
        sensor_volts_per_rad: float | Sequence[float] = 1.0,
        sensor_offset_v: float | Sequence[float] = 0.0,
        sensor_limits_v: Sequence[float] = (-10.0, 10.0),
        sensor_terminal: str = "default",
        initial_rad: Sequence[float] | None = None,
        idle_maintain: bool = False,
        write_timeout_s: float = 0.1,
        nidaqmx_module: ModuleType | None = None,
    ) -> None:
        self._channels = _two_channels("channels", channels)
        self._gain = axis_gains("volts_per_rad", volts_per_rad, positive=True)
        self._offset_v = per_axis("offset_v", offset_v)
        self._sign = axis_signs(sign)
        self._limits_v = _limits("limits_v", limits_v)
        if timing not in TIMINGS:
            raise ValueError(f"timing: one of {', '.join(TIMINGS)}, got {timing!r}")
        self._timing = timing
        self._rate_hz = check_positive("sample_rate_hz", sample_rate_hz)
        self._write_timeout_s = check_positive("write_timeout_s", write_timeout_s)
        self._sensors = (None if sensor_channels is None
                         else _two_channels("sensor_channels", sensor_channels))
        self._sensor_gain = axis_gains("sensor_volts_per_rad", sensor_volts_per_rad,
                                     positive=False)
        self._sensor_offset_v = per_axis("sensor_offset_v", sensor_offset_v)
        self._sensor_limits_v = _limits("sensor_limits_v", sensor_limits_v)[0]
        if sensor_terminal not in TERMINALS:
            raise ValueError(f"sensor_terminal: one of {', '.join(TERMINALS)}, "
                             f"got {sensor_terminal!r}")
        initial = None if initial_rad is None else _angles2(initial_rad)

        # range_rad: the angles of both voltage limits, ordered per axis (sign may swap them).
        ends = (self._limits_v - self._offset_v[:, None]) / (self._sign * self._gain)[:, None]
        self._range_rad = (ends.min(axis=1), ends.max(axis=1))
        if initial is not None:
            self._check_range(initial)

        self._nidaqmx = _import_nidaqmx(nidaqmx_module)
        self._errors: Any = self._nidaqmx.errors.Error
        self._out_v = np.full(2, np.nan)
        self._last_rad = np.full(2, np.nan)
        self._ao: Any = None
        self._ai: Any = None
        self._closed = False
        try:
            self._open(sensor_terminal, idle_maintain)
            if initial is not None:
                self.write_angles(initial)
        except BaseException:
            self._closed = True
            with contextlib.suppress(Exception):  # the first error is the one to report
                self._release()
            raise

    def _open(self, sensor_terminal: str, idle_maintain: bool) -> None:
        c = self._nidaqmx.constants
        try:
            self._ao = self._nidaqmx.Task()
            for chan, (lo, hi) in zip(self._channels, self._limits_v, strict=True):
                ch = self._ao.ao_channels.add_ao_voltage_chan(
                    chan, min_val=float(lo), max_val=float(hi))
                if idle_maintain:
                    ch.ao_idle_output_behavior = c.AOIdleOutputBehavior.MAINTAIN_EXISTING_VALUE
            if self._timing == "hw_single_point":
                self._ao.timing.cfg_samp_clk_timing(
                    self._rate_hz, sample_mode=c.AcquisitionType.HW_TIMED_SINGLE_POINT)
                # Commit now, so a card without HWTSP (USB) fails at open, not mid-loop.
                try:
                    self._ao.control(c.TaskMode.TASK_COMMIT)
                except self._errors as exc:
                    raise RuntimeError(
                        f"NI-DAQmx refused timing='hw_single_point' on {self._channels} "
                        f"(USB cards do not support it; use 'on_demand'): {exc}") from exc
            else:
                self._ao.start()  # started once: each write is then a plain update
            if self._sensors is not None:
                self._ai = self._nidaqmx.Task()
                term = getattr(c.TerminalConfiguration, TERMINALS[sensor_terminal])
                lo, hi = self._sensor_limits_v
                for chan in self._sensors:
                    self._ai.ai_channels.add_ai_voltage_chan(
                        chan, terminal_config=term, min_val=float(lo), max_val=float(hi))
                self._ai.start()
        except self._errors as exc:
            raise RuntimeError(f"NI-DAQmx: {exc}") from exc

    # -- MirrorOutput ----------------------------------------------------------------------

    @property
    def range_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """(low (2,), high (2,)) angles in rad reachable within ``limits_v``."""
        return self._range_rad[0].copy(), self._range_rad[1].copy()

    @property
    def channels(self) -> tuple[str, str]:
        """(tip, tilt) AO channels."""
        return self._channels

    @property
    def timing(self) -> str:
        return self._timing

    def angles_to_volts(self, angles_rad: np.ndarray) -> np.ndarray:
        """Volts (2,) for (tip, tilt) angles in rad (no limit check)."""
        return self._offset_v + self._sign * self._gain * np.asarray(angles_rad, dtype=float)

    def _check_range(self, a: np.ndarray) -> None:
        lo, hi = self._range_rad
        tol = 1e-9 * (hi - lo)  # rounding of a clamp placed exactly on the limit
        if np.any(a < lo - tol) or np.any(a > hi + tol):
            raise ValueError(f"angles_rad {a.tolist()} outside range_rad "
                             f"[{lo.tolist()}, {hi.tolist()}]")

    def write_angles(self, angles_rad: np.ndarray) -> None:
        """Output (tip, tilt) in rad: one write of both channels.

        Raises ``ValueError`` outside :attr:`range_rad` (nothing written), ``RuntimeError``
        when closed or when DAQmx fails.
        """
        if self._closed:
            raise RuntimeError("NidaqMirror is closed")
        a = _angles2(angles_rad)
        self._check_range(a)
        # Clip the rounding-level overshoot the check tolerates: DAQmx refuses any.
        v = np.clip(self.angles_to_volts(a), self._limits_v[:, 0], self._limits_v[:, 1])
        try:
            self._ao.write([float(v[0]), float(v[1])], auto_start=True,
                           timeout=self._write_timeout_s)
        except self._errors as exc:
            raise RuntimeError(f"NI-DAQmx write to {self._channels}: {exc}") from exc
        self._out_v = v
        self._last_rad = a

    def read_angles(self) -> np.ndarray:
        """(tip, tilt) in rad from the sensors when wired, else the last written."""
        if self._sensors is None or self._closed:
            return self._last_rad.copy()
        try:
            volts = self._ai.read(timeout=self._write_timeout_s)
        except self._errors as exc:
            raise RuntimeError(f"NI-DAQmx read of {self._sensors}: {exc}") from exc
        return (np.asarray(volts, dtype=float) - self._sensor_offset_v) / self._sensor_gain

    @property
    def output_v(self) -> np.ndarray:
        """The last output (2,) in V (NaN before the first write)."""
        return self._out_v.copy()

    def advance(self, dt_s: float) -> None:
        """Hardware: nothing to simulate."""

    def close(self) -> None:
        """Stop driving and release the card; the outputs keep their last value. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._release()

    def _release(self) -> None:
        # No write here: a write of anything (0 V above all) would move the mirror.
        first: BaseException | None = None
        for task in (self._ao, self._ai):
            if task is None:
                continue
            with contextlib.suppress(Exception):  # a task that never started cannot stop
                task.stop()
            try:
                task.close()
            except Exception as exc:
                first = first or exc
        self._ao = self._ai = None
        if first is not None:
            raise RuntimeError(f"NI-DAQmx close: {first}") from first


class NidaqLaserLine:
    """The treatment laser's emission enable on one NI digital output line (implements
    :class:`servo.devices.TreatmentLaser`).

    Off at open and at close. Choose the polarity so that the line's unpowered state is
    "off": NI lines are high-impedance at power-up with a pull-down (X-series) or pull-up
    (many M-series) resistor, so active-high suits a pull-down, active-low a pull-up. Only
    :class:`servo.safety.LaserInterlock` calls :meth:`set_emission`.

    Parameters
    ----------
    line : one digital line, e.g. ``"Dev1/port0/line0"`` (not a range or a port).
    active_high : ``True``: emission when the line is high; ``False``: when it is low.
    nidaqmx_module : the module to use instead of ``import nidaqmx`` (tests pass a fake).
    """

    def __init__(
        self,
        line: str = "Dev1/port0/line0",
        *,
        active_high: bool = True,
        nidaqmx_module: ModuleType | None = None,
    ) -> None:
        self._line = _channel("line", line)
        if any(ch in self._line for ch in ",:") or "line" not in self._line.lower():
            raise ValueError(f"line: one digital line such as 'Dev1/port0/line0', got {line!r}")
        if not isinstance(active_high, bool):
            raise ValueError(f"active_high: True or False, got {active_high!r}")
        self._active_high = active_high
        self._nidaqmx = _import_nidaqmx(nidaqmx_module)
        self._errors: Any = self._nidaqmx.errors.Error
        self._emitting = False
        self._closed = False
        self._task: Any = None
        try:
            self._task = self._nidaqmx.Task()
            self._task.do_channels.add_do_chan(
                self._line, line_grouping=self._nidaqmx.constants.LineGrouping.CHAN_PER_LINE)
            self._task.start()
            self._write(False)
        except BaseException as exc:
            self._closed = True
            if self._task is not None:
                with contextlib.suppress(Exception):  # the first error is the one to report
                    self._task.close()
            if isinstance(exc, self._errors):
                raise RuntimeError(f"NI-DAQmx laser line {self._line}: {exc}") from exc
            raise

    @property
    def line(self) -> str:
        return self._line

    @property
    def active_high(self) -> bool:
        return self._active_high

    def _write(self, on: bool) -> None:
        level = on if self._active_high else not on
        self._task.write(bool(level))
        self._emitting = on

    def set_emission(self, on: bool) -> None:
        """Drive the enable; ``RuntimeError`` when closed (off is then a no-op) or on a DAQmx
        failure (the state is then unknown: the caller must treat the laser as faulty)."""
        if self._closed:
            if on:
                raise RuntimeError("NidaqLaserLine is closed: emission stays off")
            return
        try:
            self._write(bool(on))
        except self._errors as exc:
            raise RuntimeError(f"NI-DAQmx laser line {self._line}: {exc}") from exc

    @property
    def emitting(self) -> bool:
        """Whether the line was last driven to "emission on"."""
        return self._emitting

    def advance(self, dt_s: float) -> None:
        """Hardware: nothing to simulate."""

    def close(self) -> None:
        """Emission off, then release the line (it keeps the off level). Idempotent."""
        if self._closed:
            return
        self._closed = True
        task, self._task = self._task, None
        try:
            task.write(not self._active_high)  # the off level
            self._emitting = False
        except self._errors as exc:
            raise RuntimeError(f"NI-DAQmx laser line {self._line}: emission off failed at "
                               f"close, the laser's state is unknown: {exc}") from exc
        finally:
            with contextlib.suppress(Exception):
                task.stop()
            task.close()
