"""Simulated Xsens MTi sensors on a CAN bus behind a simulated SLCAN adapter.

Each node is one MTi: it measures at its output rate (1-400 Hz) from its own clock (its
SampleTime counts microseconds since its own power-up, so the nodes are not in phase)
and sends, per sample, its enabled messages in ascending data-identifier order. Bytes are
packed here with ``struct`` (big-endian int16/uint32,
docs/devices/xsens-can.md#xsens-byte-order), independently
of the driver's DBC, so a mistake in either shows up in the tests.
"""

from __future__ import annotations

import argparse
import logging
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np

from mocapd.simulators.base import require_positive
from mocapd.simulators.slcan import CanFrame, SlcanAdapter
from mocapd.simulators.source import SensorSource, StaticSource
from mocapd.simulators.stepping import CanBusStepper

log = logging.getLogger(__name__)

#: Offsets inside a sensor's id block, kept here independently of the driver.
SLOTS = {
    "compact": {"Error": 0x00, "Warning": 0x01, "SampleTime": 0x02, "GroupCounter": 0x03,
                "StatusWord": 0x05, "Quaternion": 0x06},
    "xsens": {"Error": 0x001, "Warning": 0x002, "SampleTime": 0x005, "GroupCounter": 0x006,
              "StatusWord": 0x011, "Quaternion": 0x021},
}

#: Quaternion divisors: "dbc" 2^-15 (1.0 saturates at 0x7FFF), "32767" 1/32767.
QUAT_DIVISORS = {"dbc": 32768.0, "32767": 32767.0}

#: StatusWord: self test passed (bit 0) and orientation filter valid (bit 1).
STATUS_OK = 0x00000003
STATUS_FILTER_INVALID = 0x00000001

DEFAULT_OUTPUTS = ("SampleTime", "GroupCounter", "StatusWord", "Quaternion")

#: Error code 0x01: output buffer overflow
#: (docs/devices/xsens-can.md#xsens-messages).
ERROR_BUFFER_OVERFLOW = 0x01

#: How late the simulator's thread may reach a sample and still send it (seconds).
CATCH_UP_S = 0.1


def encode_quaternion(q: Sequence[float], scale: str = "dbc") -> bytes:
    """Quaternion w, x, y, z as 4 big-endian int16, rounded to nearest, saturated."""
    divisor = QUAT_DIVISORS[scale]
    raw = [max(-32768, min(32767, round(float(c) * divisor))) for c in q]
    return struct.pack(">4h", *raw)


def encode_sample_time(microseconds: int) -> bytes:
    return struct.pack(">I", microseconds % (1 << 32))


def encode_group_counter(counter: int) -> bytes:
    return struct.pack(">H", counter % (1 << 16))


def encode_status_word(status: int) -> bytes:
    return struct.pack(">I", status)


class MtiNode:
    """One MTi on the bus: ``sensor`` is its index in the source and in the id layout."""

    def __init__(self, sensor: int, source: SensorSource, *, rate_hz: float = 100.0,
                 base_id: int = 0x100, id_stride: int = 0x20, id_map: str = "compact",
                 extended: bool = False, quat_scale: str = "dbc",
                 outputs: Sequence[str] = DEFAULT_OUTPUTS, clock_offset_s: float = 0.0,
                 start_time: float = 0.0) -> None:
        if not 1.0 <= rate_hz <= 400.0:
            raise ValueError(f"MTi output rate must be 1..400 Hz, got {rate_hz}")
        unknown = set(outputs) - set(SLOTS[id_map])
        if unknown:
            raise ValueError(f"unsupported outputs {sorted(unknown)}")
        if "Quaternion" not in outputs:
            raise ValueError("the Quaternion output is required")
        self.sensor = sensor
        self.source = source
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.extended = extended
        self.quat_scale = quat_scale
        self.clock_offset_s = clock_offset_s
        order = list(SLOTS["xsens"])  # data-identifier order
        self.outputs = [name for name in order if name in outputs]
        block = base_id + sensor * id_stride
        self.ids = {name: block + off for name, off in SLOTS[id_map].items()}
        self.start_time = start_time
        self.next_sample = start_time
        self.counter = 0
        self.skipped = 0
        self._overflowed = False

    def sample_frames(self, t: float, index: int) -> list[CanFrame]:
        """The messages of sample number ``index``, measured at bus time ``t``."""
        reading = self.source.sample(t - self.start_time)
        quat = reading.orientation[self.sensor]
        valid = bool(reading.valid[self.sensor])
        microseconds = round((t - self.start_time + self.clock_offset_s) * 1e6)
        payload = {
            "Error": bytes([ERROR_BUFFER_OVERFLOW]),
            "SampleTime": encode_sample_time(microseconds),
            "GroupCounter": encode_group_counter(index),
            "StatusWord": encode_status_word(STATUS_OK if valid else STATUS_FILTER_INVALID),
            "Quaternion": encode_quaternion(quat, self.quat_scale),
        }
        frames = [CanFrame(self.ids[name], payload[name], self.extended, ready=t)
                  for name in self.outputs]
        if self._overflowed:
            frames.insert(0, CanFrame(self.ids["Error"], payload["Error"], self.extended,
                                      ready=t))
            self._overflowed = False
        return frames

    def due(self, now: float, busy: bool) -> list[CanFrame]:
        """Frames of every sample due by ``now``, each measured and stamped at its own
        time. An MTi samples on its own clock, so a sample this simulator's thread
        reaches late (a busy host) is still sent as the hardware would have sent it;
        only a sample due while ``busy`` (the node's previous frames still wait for the
        bus), or older than ``CATCH_UP_S`` (the simulator stalled), is lost as when the
        MTi's output buffer overflows: the next sample sent carries an Error 0x01
        message and the GroupCounter shows the gap."""
        frames: list[CanFrame] = []
        while self.next_sample <= now:
            t, index = self.next_sample, self.counter
            self.counter += 1
            self.next_sample = self.start_time + self.counter * self.period
            if busy or now - t > CATCH_UP_S:
                self.skipped += 1
                self._overflowed = True
                continue
            frames += self.sample_frames(t, index)
        return frames


class XsensCanBus:
    """The simulated bus: ``nodes`` MTi nodes (``CanBusModel`` for ``SlcanAdapter``)."""

    def __init__(self, nodes: Sequence[MtiNode], bitrate: int = 1_000_000) -> None:
        self.nodes = list(nodes)
        self.bitrate = bitrate
        self.host_frames: list[CanFrame] = []
        self._pending_per_node = [0] * len(self.nodes)

    def next_deadline(self, now: float) -> float | None:
        return min((n.next_sample for n in self.nodes), default=None)

    def due_frames(self, now: float, pending: int) -> list[CanFrame]:
        out: list[CanFrame] = []
        # The adapter's queue length is shared; a node is busy when the bus backlog is
        # longer than one sample of every node (its own frames are still in it).
        per_sample = sum(len(n.outputs) for n in self.nodes)
        busy = pending > per_sample
        for node in self.nodes:
            out += node.due(now, busy)
        return out

    def receive(self, frame: CanFrame, now: float) -> None:
        # MTi nodes accept no CAN commands in this model; keep what the host sent.
        self.host_frames.append(frame)


def default_orientations(sensors: int) -> np.ndarray:
    """Distinct, exactly known orientations: sensor i turned (i * 15 degrees) about z."""
    angles = np.radians(15.0 * np.arange(sensors))
    q = np.zeros((sensors, 4))
    q[:, 0] = np.cos(angles / 2)
    q[:, 3] = np.sin(angles / 2)
    return q


class XsensCanSimulator:
    """12 (by default) MTi nodes on a 1 Mbit/s bus behind an SLCAN adapter on a pty.

    ``start()`` returns self; ``path`` is the adapter's tty; ``connection_info()`` says
    how to connect. ``source`` defaults to a static pose of ``sensors`` sensors.
    ``faults`` (a ``FaultInjector``) and ``link_dir`` go to the ``SlcanAdapter``;
    ``unplug()`` / ``replug()`` pull and plug back the adapter's USB cable (the nodes
    stay powered on the bus). With ``synchronised`` every node samples at the same
    instants (units on one sync line) instead of at its own random phase.
    """

    def __init__(self, *, sensors: int = 12, rate_hz: float = 100.0, base_id: int = 0x100,
                 id_stride: int = 0x20, id_map: str = "compact", extended: bool | None = None,
                 quat_scale: str = "dbc", bitrate: int = 1_000_000,
                 serial_baud: int | None = None, source: SensorSource | None = None,
                 outputs: Sequence[str] = DEFAULT_OUTPUTS, seed: int = 1,
                 faults: Any = None, link_dir: str | None = None,
                 synchronised: bool = False) -> None:
        if not (isinstance(sensors, int) and sensors >= 1):
            raise ValueError(f"sensors must be an integer >= 1, not {sensors!r}")
        require_positive(bitrate=bitrate)
        if serial_baud is not None:
            require_positive(serial_baud=serial_baud)
        if source is None:
            source = StaticSource(np.zeros((sensors, 3)), default_orientations(sensors))
        if source.sensor_count < sensors:
            raise ValueError(f"source has {source.sensor_count} sensors, need {sensors}")
        span = max(SLOTS[id_map].values())
        if extended is None:
            extended = base_id + (sensors - 1) * id_stride + span > 0x7FF
        rng = np.random.default_rng(seed)
        self.source = source
        self.nodes = [
            MtiNode(i, source, rate_hz=rate_hz, base_id=base_id, id_stride=id_stride,
                    id_map=id_map, extended=extended, quat_scale=quat_scale, outputs=outputs,
                    clock_offset_s=float(rng.uniform(1.0, 100.0)))
            for i in range(sensors)
        ]
        self.bus = XsensCanBus(self.nodes, bitrate)
        self.adapter = SlcanAdapter(self.bus, serial_baud=serial_baud, faults=faults,
                                    link_dir=link_dir, link_name="ttyXSENSCAN")
        # Free-running MTi sample at their own phases; units wired to one sync line
        # (``synchronised``) sample together.
        self._phases = (np.zeros(sensors) if synchronised
                        else rng.uniform(0.0, 1.0 / rate_hz, sensors))

    @property
    def path(self) -> str:
        return self.adapter.path

    def start(self) -> XsensCanSimulator:
        import time

        self._power_nodes(time.monotonic())
        self.adapter.start()
        return self

    def in_process(self, now: float) -> CanBusStepper:
        """The bus without its adapter, nodes powered at ``now``, to be stepped by the
        caller (``simulators.stepping``): no pty, no thread."""
        self._power_nodes(now)
        return CanBusStepper(self.bus)

    def _power_nodes(self, now: float) -> None:
        for node, phase in zip(self.nodes, self._phases, strict=True):
            node.start_time = now + float(phase)
            node.next_sample = node.start_time
            node.counter = 0

    def stop(self) -> None:
        self.adapter.stop()

    def unplug(self) -> None:
        """Pull the adapter's cable (its pty path vanishes)."""
        self.adapter.unplug()

    def replug(self) -> None:
        """Plug the adapter back (same path, adapter in power-on state)."""
        self.adapter.replug()

    def __enter__(self) -> XsensCanSimulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def connection_info(self) -> str:
        return (f"slcan serial port: {self.path} (python-can interface=slcan, "
                f"bitrate={self.bus.bitrate}, {len(self.nodes)} MTi nodes)")

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--sensors", type=int, default=12, help="MTi nodes on the bus")
        parser.add_argument("--rate", type=float, default=100.0, help="output rate, 1-400 Hz")
        parser.add_argument("--base-id", type=lambda s: int(s, 0), default=0x100)
        parser.add_argument("--id-stride", type=lambda s: int(s, 0), default=0x20)
        parser.add_argument("--id-map", choices=sorted(SLOTS), default="compact")
        parser.add_argument("--quat-scale", choices=sorted(QUAT_DIVISORS), default="dbc")
        parser.add_argument("--bus-bitrate", type=int, default=1_000_000,
                            help="bit rate the nodes use (the host must open at it)")
        parser.add_argument("--serial-baud", type=int, default=None,
                            help="UART rate of the adapter (default: USB CDC, no UART)")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> XsensCanSimulator:
        return cls(sensors=args.sensors, rate_hz=args.rate, base_id=args.base_id,
                   id_stride=args.id_stride, id_map=args.id_map, quat_scale=args.quat_scale,
                   bitrate=args.bus_bitrate, serial_baud=args.serial_baud)
