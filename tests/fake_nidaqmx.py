"""A fake of exactly the ``nidaqmx`` calls :mod:`servo.hardware.nidaq` makes, with a card model.

Covered: ``Task()``; ``ao_channels.add_ao_voltage_chan(chan, min_val=, max_val=)`` (returning
a channel whose ``ao_idle_output_behavior`` can be set); ``ai_channels.add_ai_voltage_chan(
chan, terminal_config=, min_val=, max_val=)``; ``do_channels.add_do_chan(line,
line_grouping=)``; ``timing.cfg_samp_clk_timing(rate, sample_mode=)``; ``control(TaskMode)``;
``start()``, ``stop()``, ``close()``; ``write(data, auto_start=, timeout=)`` and
``read(timeout=)`` with nidaqmx's single-sample shapes (a scalar for one channel, a list of
one value per channel for several). ``constants`` are the real ``nidaqmx.constants`` (pure
Python, importable without NI's driver); ``errors.Error``/``errors.DaqError`` are stand-ins.

The card: :attr:`FakeNidaqmx.ao_v` holds every AO channel's present output (kept after the
task is closed, as an NI card does), :attr:`FakeNidaqmx.ai_v` the AI inputs a test sets,
:attr:`FakeNidaqmx.do_level` the DO line levels; :attr:`FakeNidaqmx.loopback` wires an AI
channel to an AO channel (a sensor reading the output back). Like DAQmx it refuses a value
outside a channel's ``min_val``/``max_val``, the wrong number of values, use of a closed task,
and (``hw_single_point=False``, a USB card) hardware-timed single point at commit or start.
Every call is appended to :attr:`FakeNidaqmx.calls` as ``(task_id, method, args, kwargs)``.

Use ``FakeNidaqmx()`` as the ``nidaqmx_module=`` argument, or install it as
``sys.modules["nidaqmx"]`` (with ``monkeypatch.setitem``) to test the lazy import.
"""

from __future__ import annotations

import itertools
from types import SimpleNamespace
from typing import Any

from nidaqmx import constants as _constants

__all__ = ["FakeDaqError", "FakeNidaqmx"]


class FakeDaqError(Exception):
    """Stands for ``nidaqmx.errors.DaqError``."""

    def __init__(self, message: str, error_code: int = -200000) -> None:
        super().__init__(f"{message} (error {error_code})")
        self.error_code = error_code


class _Channel(SimpleNamespace):
    """One virtual channel; attribute writes (``ao_idle_output_behavior``) are recorded."""

    def __init__(self, task: _Task, kind: str, name: str, **config: Any) -> None:
        super().__init__(kind=kind, name=name, config=config)
        object.__setattr__(self, "_task", task)

    def __setattr__(self, key: str, value: Any) -> None:
        if key not in ("kind", "name", "config"):
            self._task._log(f"{self.name}.{key}=", (value,), {})
            self._task.fake.channel_props[(self.name, key)] = value
        super().__setattr__(key, value)


class _Collection:
    def __init__(self, task: _Task, kind: str) -> None:
        self._task = task
        self._kind = kind


class _AoChannels(_Collection):
    def add_ao_voltage_chan(self, physical_channel: str, name_to_assign_to_channel: str = "",
                            min_val: float = -10.0, max_val: float = 10.0, **kw: Any) -> _Channel:
        self._task._log("add_ao_voltage_chan", (physical_channel,),
                        {"min_val": min_val, "max_val": max_val, **kw})
        return self._task._add("ao", physical_channel, min_val=min_val, max_val=max_val)


class _AiChannels(_Collection):
    def add_ai_voltage_chan(self, physical_channel: str, name_to_assign_to_channel: str = "",
                            terminal_config: Any = _constants.TerminalConfiguration.DEFAULT,
                            min_val: float = -5.0, max_val: float = 5.0, **kw: Any) -> _Channel:
        self._task._log("add_ai_voltage_chan", (physical_channel,),
                        {"terminal_config": terminal_config, "min_val": min_val,
                         "max_val": max_val, **kw})
        return self._task._add("ai", physical_channel, min_val=min_val, max_val=max_val,
                               terminal_config=terminal_config)


class _DoChannels(_Collection):
    def add_do_chan(self, lines: str, name_to_assign_to_lines: str = "",
                    line_grouping: Any = _constants.LineGrouping.CHAN_FOR_ALL_LINES) -> _Channel:
        self._task._log("add_do_chan", (lines,), {"line_grouping": line_grouping})
        return self._task._add("do", lines, line_grouping=line_grouping)


class _Timing:
    def __init__(self, task: _Task) -> None:
        self._task = task

    def cfg_samp_clk_timing(self, rate: float, source: str = "", active_edge: Any = None,
                            sample_mode: Any = _constants.AcquisitionType.FINITE,
                            samps_per_chan: int = 1000) -> None:
        self._task._log("cfg_samp_clk_timing", (rate,), {"sample_mode": sample_mode})
        self._task._check_open()
        self._task.sample_mode = sample_mode
        self._task.rate = rate


class _Task:
    def __init__(self, fake: FakeNidaqmx, new_task_name: str = "") -> None:
        self.fake = fake
        self.id = next(fake._ids)
        self.name = new_task_name or f"_unnamedTask<{self.id}>"
        self.channels: list[_Channel] = []
        self.sample_mode: Any = None  # on demand
        self.rate: float | None = None
        self.running = False
        self.closed = False
        self.ao_channels = _AoChannels(self, "ao")
        self.ai_channels = _AiChannels(self, "ai")
        self.do_channels = _DoChannels(self, "do")
        self.timing = _Timing(self)
        fake.tasks.append(self)
        self._log("Task", (new_task_name,), {})

    def _log(self, method: str, args: tuple, kwargs: dict) -> None:
        self.fake.calls.append((self.id, method, args, kwargs))

    def _check_open(self) -> None:
        if self.closed:
            raise FakeDaqError(f"task {self.name} is closed", -200088)

    def _add(self, kind: str, name: str, **config: Any) -> _Channel:
        self._check_open()
        if self.channels and self.channels[0].kind != kind:
            raise FakeDaqError("one task holds channels of one type", -200559)
        if name in self.fake.reserved:
            raise FakeDaqError(f"{name} is reserved by another task", -50103)
        if name in self.fake.missing:
            raise FakeDaqError(f"physical channel {name} does not exist", -200170)
        ch = _Channel(self, kind, name, **config)
        self.channels.append(ch)
        self.fake.reserved.add(name)
        return ch

    def _commit(self) -> None:
        hwtsp = self.sample_mode == _constants.AcquisitionType.HW_TIMED_SINGLE_POINT
        if hwtsp and not self.fake.hw_single_point:
            raise FakeDaqError("hardware-timed single point is not supported by the device",
                               -200077)

    def control(self, action: Any) -> None:
        self._log("control", (action,), {})
        self._check_open()
        if action == _constants.TaskMode.TASK_COMMIT:
            self._commit()

    def start(self) -> None:
        self._log("start", (), {})
        self._check_open()
        self._commit()
        self.running = True

    def stop(self) -> None:
        self._log("stop", (), {})
        self._check_open()
        self.running = False

    def close(self) -> None:
        self._log("close", (), {})
        if self.closed:
            return  # nidaqmx warns (DaqResourceWarning) and returns
        self.closed = True
        self.running = False
        for ch in self.channels:
            self.fake.reserved.discard(ch.name)  # outputs keep their value, as on a card

    def write(self, data: Any, auto_start: Any = None, timeout: float = 10.0) -> int:
        self._log("write", (data,), {"auto_start": auto_start, "timeout": timeout})
        self._check_open()
        if self.fake.fail_writes:
            raise FakeDaqError("the device was removed", -50405)
        values = data if isinstance(data, list) else [data]
        if len(values) != len(self.channels):
            raise FakeDaqError(f"write of {len(values)} values to {len(self.channels)} channels",
                               -200524)
        if not self.running:
            if auto_start is False:
                raise FakeDaqError("task not started and auto_start is False", -200462)
            self._commit()
            self.running = True
        for ch, v in zip(self.channels, values, strict=True):
            if ch.kind == "ao":
                v = float(v)
                if not ch.config["min_val"] <= v <= ch.config["max_val"]:
                    raise FakeDaqError(f"{v} V outside [{ch.config['min_val']}, "
                                       f"{ch.config['max_val']}] on {ch.name}", -200561)
                self.fake.ao_v[ch.name] = v
            elif ch.kind == "do":
                self.fake.do_level[ch.name] = bool(v)
            else:
                raise FakeDaqError(f"cannot write to an input channel {ch.name}", -200012)
        return 1

    def read(self, number_of_samples_per_channel: Any = None, timeout: float = 10.0) -> Any:
        self._log("read", (), {"timeout": timeout})
        self._check_open()
        if number_of_samples_per_channel is not None:
            raise NotImplementedError("the backend reads one sample per channel")
        values = [self.fake.ai_value(ch.name) for ch in self.channels if ch.kind == "ai"]
        return values[0] if len(values) == 1 else values


class FakeNidaqmx:
    """A stand-in for the ``nidaqmx`` module and the card behind it.

    Parameters
    ----------
    hw_single_point : whether the "card" supports hardware-timed single point (PCIe: yes,
        USB: no).
    missing : physical channels that do not exist on the card.
    """

    def __init__(self, *, hw_single_point: bool = True, missing: tuple[str, ...] = ()) -> None:
        self.constants = _constants
        self.errors = SimpleNamespace(Error=FakeDaqError, DaqError=FakeDaqError)
        self.hw_single_point = hw_single_point
        self.missing = set(missing)
        self.calls: list[tuple[int, str, tuple, dict]] = []
        self.tasks: list[_Task] = []
        self.ao_v: dict[str, float] = {}
        self.ai_v: dict[str, float] = {}
        self.do_level: dict[str, bool] = {}
        self.channel_props: dict[tuple[str, str], Any] = {}
        self.reserved: set[str] = set()
        self.loopback: dict[str, str] = {}  # AI channel -> the AO channel wired to it
        self.fail_writes = False
        self._ids = itertools.count(1)

    def ai_value(self, channel: str) -> float:
        """What an AI channel reads: its looped-back AO output, else ``ai_v`` (0 V unset)."""
        if channel in self.loopback:
            return float(self.ao_v.get(self.loopback[channel], 0.0))
        return float(self.ai_v.get(channel, 0.0))

    def Task(self, new_task_name: str = "") -> _Task:  # noqa: N802 - nidaqmx's name
        return _Task(self, new_task_name)

    def methods(self, task_id: int | None = None) -> list[str]:
        """The method names called, in order (of one task when ``task_id`` is given)."""
        return [m for t, m, _, _ in self.calls if task_id is None or t == task_id]

    def writes(self) -> list[Any]:
        """The data of every ``write`` call, in order."""
        return [a[0] for _, m, a, _ in self.calls if m == "write"]
