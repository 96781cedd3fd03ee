"""A simulated Razer Hydra behind the ``hid`` module double (``simulators.hid_double``).

The base station enumerates as two HID interfaces of 0x1532:0x0300: 0 (data) and 1
(control). After power-up it is in gamepad mode and sends no motion reports; the 91-byte
feature report 0 (docs/devices/hydra.md#hydra-mode-report) switches it to
motion-controller mode after ``mode_switch_s``, from then on interface 0 delivers one
52-byte report every 1/250 s (the rate is UNCONFIRMED, see
docs/devices/hydra.md#hydra-rate). The gamepad command switches back.
Reports are packed here with ``struct``, independently of the driver's decoder.
"""

from __future__ import annotations

import argparse
import struct
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from mocapd.simulators.base import require_non_negative, require_positive
from mocapd.simulators.hid_double import HidDouble, device_info
from mocapd.simulators.source import SensorSource, StaticSource

VENDOR_ID = 0x1532
PRODUCT_ID = 0x0300
REPORT_LEN = 52
FEATURE_LEN = 91
RATE_HZ = 250.0
#: Reports the kernel queues for a reader that falls behind (hidraw keeps 64).
QUEUE_DEPTH = 64
SERIAL_OFFSET = 216

#: Bytes that differ from zero in the two mode commands (index: value),
#: docs/devices/hydra.md#hydra-mode-report.
MOTION_COMMAND = {6: 0x01, 8: 0x04, 9: 0x03, 89: 0x06}
GAMEPAD_COMMAND = {6: 0x01, 8: 0x04, 9: 0x00, 89: 0x05}

_BLOCK = struct.Struct("<3h4hB2hB2x")


def command_bytes(values: dict[int, int]) -> bytes:
    out = bytearray(FEATURE_LEN)
    for index, value in values.items():
        out[index] = value
    return bytes(out)


def encode_controller(position_m: Sequence[float], quaternion: Sequence[float],
                      buttons: int = 0, joystick: Sequence[float] = (0.0, 0.0),
                      trigger: float = 0.0) -> bytes:
    """One controller block: int16 mm, int16 quaternion x 32768 (saturated), buttons,
    int16 joystick x 32768, uint8 trigger x 255, 2 unused bytes."""
    def i16(value: float, scale: float) -> int:
        return max(-32768, min(32767, round(float(value) * scale)))

    return _BLOCK.pack(*(i16(p, 1000.0) for p in position_m),
                       *(i16(q, 32768.0) for q in quaternion),
                       buttons & 0xFF, *(i16(j, 32768.0) for j in joystick),
                       max(0, min(255, round(trigger * 255.0))))


def encode_report(positions: np.ndarray, quaternions: np.ndarray,
                  buttons: Sequence[int] = (0, 0),
                  joysticks: Sequence[Sequence[float]] = ((0.0, 0.0), (0.0, 0.0)),
                  triggers: Sequence[float] = (0.0, 0.0)) -> bytes:
    """A 52-byte motion report: 8 header bytes (zero: their content is not published),
    controller 0 at byte 8, controller 1 at byte 30."""
    blocks = [encode_controller(positions[i], quaternions[i], buttons[i], joysticks[i],
                                triggers[i]) for i in range(2)]
    return bytes(8) + blocks[0] + blocks[1]


class HydraBase:
    """The base station's state machine and clock, shared by its two interfaces.

    ``clock`` gives the base station's time in seconds (the wall clock by default; a
    ``simulators.stepping.StepClock``'s ``now`` to step it in-process: a read with a zero
    timeout then returns the report due at that time, if any).
    """

    def __init__(self, source: SensorSource | None = None, *, rate_hz: float = RATE_HZ,
                 mode_switch_s: float = 0.3, start_in_motion_mode: bool = False,
                 serial: str = "SIMHYDRA000000001", path_prefix: bytes = b"sim-hydra",
                 clock: Callable[[], float] = time.monotonic) -> None:
        if source is None:
            # Docked: left controller at x < 0, right at x > 0, 5 cm above the base.
            source = StaticSource(np.array([[-0.1, 0.05, -0.05], [0.1, 0.05, -0.05]]),
                                  np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]]))
        if source.sensor_count < 2:
            raise ValueError("the Hydra source needs 2 sensors")
        require_positive(rate_hz=rate_hz)
        require_non_negative(mode_switch_s=mode_switch_s)
        self.source = source
        self.period = 1.0 / rate_hz
        self.mode_switch_s = mode_switch_s
        self.serial = serial
        self.buttons = [0, 0]
        self.joysticks = [[0.0, 0.0], [0.0, 0.0]]
        self.triggers = [0.0, 0.0]
        self.corrupt_sizes: list[int] = []
        self.dropped = 0
        self.reports_sent = 0
        self.feature = bytearray(256)
        self.feature[SERIAL_OFFSET:SERIAL_OFFSET + 17] = serial.encode()[:17].ljust(17, b"\0")
        self._cond = threading.Condition()
        self._clock = clock
        self._t0 = clock()
        self._motion_at: float | None = self._t0 if start_in_motion_mode else None
        self._next_index = 0
        self.interfaces = [HydraInterface(self, 0, path_prefix), HydraInterface(self, 1,
                                                                               path_prefix)]

    @property
    def in_motion_mode(self) -> bool:
        return self._motion_at is not None and self._clock() >= self._motion_at

    def power_cycle(self) -> None:
        """Back to the power-up state (gamepad mode), as after a replug."""
        with self._cond:
            self._motion_at = None
            self._cond.notify_all()

    def corrupt_next_reports(self, sizes: Sequence[int]) -> None:
        """The next reports come with these sizes (a mode change behind the driver's back)."""
        with self._cond:
            self.corrupt_sizes.extend(sizes)

    # -- interface 1: feature reports -----------------------------------------------------

    def set_feature(self, data: bytes) -> int:
        if len(data) != FEATURE_LEN or data[0] != 0:
            return -1  # the device stalls the request: hidapi reports -1
        with self._cond:
            self.feature[:FEATURE_LEN] = data
            if data == command_bytes(MOTION_COMMAND):
                if self._motion_at is None:
                    self._motion_at = self._clock() + self.mode_switch_s
                    self._next_index = 0
            elif data == command_bytes(GAMEPAD_COMMAND):
                self._motion_at = None
            self._cond.notify_all()
        return len(data)

    def get_feature(self, report_id: int, max_length: int) -> bytes | None:
        if report_id != 0:
            return None
        with self._cond:
            return bytes(self.feature[:max_length])

    # -- interface 0: input reports -------------------------------------------------------

    def read_report(self, timeout_s: float | None, gone: threading.Event) -> bytes | None:
        deadline = None if timeout_s is None else self._clock() + timeout_s
        with self._cond:
            while True:
                if gone.is_set():
                    return None
                now = self._clock()
                due = self._due_time()
                if due is not None and due <= now:
                    return self._take(now)
                wait = 0.5 if due is None else due - now
                if deadline is not None:
                    left = deadline - now
                    if left <= 0:
                        return None
                    wait = min(wait, left)
                self._cond.wait(max(wait, 0.0))

    def _due_time(self) -> float | None:
        if self._motion_at is None:
            return None
        return self._motion_at + self._next_index * self.period

    def _take(self, now: float) -> bytes:
        start = self._motion_at
        assert start is not None
        newest = int((now - start) / self.period)
        if newest - self._next_index >= QUEUE_DEPTH:
            skip = newest - self._next_index - QUEUE_DEPTH + 1
            self.dropped += skip
            self._next_index += skip
        t = start + self._next_index * self.period
        self._next_index += 1
        self.reports_sent += 1
        sample = self.source.sample(t - self._t0)
        report = encode_report(sample.position, sample.orientation, self.buttons,
                               self.joysticks, self.triggers)
        if self.corrupt_sizes:
            size = self.corrupt_sizes.pop(0)
            report = (report * 2)[:size]
        return report


class HydraInterface:
    """One of the base station's two HID interfaces (``SimulatedHidDevice``)."""

    def __init__(self, base: HydraBase, number: int, path_prefix: bytes) -> None:
        self.base = base
        self.number = number
        self.info = device_info(
            path_prefix + b":%d" % number, VENDOR_ID, PRODUCT_ID, serial_number=base.serial,
            manufacturer="Razer", product="Razer Hydra", release_number=0x0100,
            interface_number=number)

    def read_report(self, timeout_s: float | None, gone: threading.Event) -> bytes | None:
        if self.number != 0:
            # The control interface sends no input reports: wait out the timeout.
            if timeout_s is None:
                gone.wait()
            else:
                gone.wait(timeout_s)
            return None
        return self.base.read_report(timeout_s, gone)

    def write_report(self, data: bytes) -> int:
        return len(data)

    def set_feature(self, data: bytes) -> int:
        return self.base.set_feature(data)

    def get_feature(self, report_id: int, max_length: int) -> bytes | None:
        return self.base.get_feature(report_id, max_length)


class HydraSimulator:
    """A Hydra attached to a ``HidDouble`` (``hid_module`` for ``HidLink``).

    ``unplug()`` / ``replug()`` model pulling the USB cable (a replugged base is back in
    gamepad mode). ``connection_info()`` names the double and the interface paths.
    """

    def __init__(self, source: SensorSource | None = None, *, rate_hz: float = RATE_HZ,
                 mode_switch_s: float = 0.3, start_in_motion_mode: bool = False,
                 hid_module: HidDouble | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.hid = hid_module or HidDouble()
        self.base = HydraBase(source, rate_hz=rate_hz, mode_switch_s=mode_switch_s,
                              start_in_motion_mode=start_in_motion_mode, clock=clock)
        self._attached = False

    #: the controllers it serves (the first two sensors of its source)
    sensor_count = 2

    @property
    def data_path(self) -> bytes:
        return self.base.interfaces[0].info["path"]

    def start(self) -> HydraSimulator:
        if not self._attached:
            for interface in self.base.interfaces:
                self.hid.attach(interface)
            self._attached = True
        else:
            self.replug()  # started again after stop()
        return self

    def stop(self) -> None:
        for interface in self.base.interfaces:
            self.hid.unplug(interface)

    def unplug(self) -> None:
        for interface in self.base.interfaces:
            self.hid.unplug(interface)

    def replug(self) -> None:
        self.base.power_cycle()
        for interface in self.base.interfaces:
            self.hid.replug(interface)

    def __enter__(self) -> HydraSimulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def connection_info(self) -> str:
        return (f"hid double (pass as hid_module): {VENDOR_ID:04x}:{PRODUCT_ID:04x}, data "
                f"interface path {self.data_path.decode()}")

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--rate", type=float, default=RATE_HZ,
                            help="report rate, Hz (250; UNCONFIRMED for the real device)")
        parser.add_argument("--mode-switch", type=float, default=0.3,
                            help="seconds the base takes to enter motion mode")
        parser.add_argument("--motion-mode", action="store_true",
                            help="start in motion-controller mode")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> HydraSimulator:
        return cls(rate_hz=args.rate, mode_switch_s=args.mode_switch,
                   start_in_motion_mode=args.motion_mode)
