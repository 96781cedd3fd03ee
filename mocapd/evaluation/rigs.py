"""Simulated capture rigs: a virtual performer through each device family's simulator,
read back by the real driver stack.

A rig starts the simulator(s) of one family fed by a sensor source, and describes the
devices a host connects: driver, link settings, and the placement of their sensors.
Every simulator reads the source through a :class:`SampleLog`, which keeps what each
sensor truly read at each measurement so frames can be matched with truth.

- :func:`start_rig`: the simulators on their real transports (pty, SLCAN on a pty, the
  ``hid`` double), each in its own thread on the wall clock; hosts connect with
  ``Device``. Used by ``mocapd calibrate --simulate``, ``mocapd demo``, the capture
  maker and the transport tests.
- :func:`in_process_rig`: the same simulators stepped in-process on a
  :class:`~mocapd.simulators.stepping.StepClock` that is virtual from the outset and
  read by the real drivers (serial devices also get the real driver handshake, over a
  stepped link whose waits are measured on that clock). Nothing depends on thread
  timing or on the machine's load, the handshake included, so every run gives the same
  stream: the ground-truth comparison (``mocapd eval-mocap``) and the wire-fault
  properties run this way. Every device's frames pass its driver's plausibility stage,
  as the daemon's do (``DeviceDriver.read_frames`` is wrapped with it).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocapd.drivers.frame import SensorFrame
from mocapd.simulators.source import SensorSample, SensorSource
from mocapd.simulators.stepping import StepClock

FAMILIES = ("flock", "fastrak", "liberty", "xsens-can", "hydra")


class MotionClock:
    """Holds a motion at its start until armed, then plays it from the first sample on.

    Devices take seconds to initialise (resets, auto-configuration); a performer who
    starts moving only once every device streams keeps the calibration window intact.
    Shared by all simulators of a rig so that their devices see one motion time.
    """

    def __init__(self) -> None:
        self._armed_at: float | None = None
        self._armed = False
        self._lock = threading.Lock()

    def arm(self) -> None:
        with self._lock:
            self._armed = True

    def motion_time(self, t: float) -> float:
        with self._lock:
            if not self._armed:
                return 0.0
            if self._armed_at is None:
                self._armed_at = t
            return max(t - self._armed_at, 0.0)


class SampleLog:
    """A sensor source that remembers every sample it gave (motion time, readings).

    ``subset`` restricts it to some sensors of the wrapped source (one Fastrak unit of
    three). ``clock`` maps the simulator's time to the motion's; ``host_clock`` stamps
    each sample with the host's time in ns (the wall clock, or an in-process rig's
    step clock). Thread-safe: simulators sample from their own threads.

    ``zero_s``: where the simulator's own time (what it passes to :meth:`sample`, from
    its power-on) starts on the host clock, when known (in-process rigs). Samples are
    then stamped with the host time they were measured at exactly, rather than with the
    time the simulator was run up to it.
    """

    def __init__(self, source: SensorSource, subset: list[int] | None = None,
                 clock: MotionClock | None = None,
                 host_clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.source = source
        self.clock = clock
        self.host_clock = host_clock
        self.subset = None if subset is None else np.asarray(subset, dtype=np.intp)
        self.zero_s: float | None = None
        self.times: list[float] = []
        self.host_ns: list[int] = []
        self.orientations: list[np.ndarray] = []
        self.positions: list[np.ndarray] = []
        self._lock = threading.Lock()

    @property
    def sensor_count(self) -> int:
        return self.source.sensor_count if self.subset is None else len(self.subset)

    def sample(self, t: float) -> SensorSample:
        zero = self.zero_s
        host_ns = self.host_clock() if zero is None else round((t + zero) * 1e9)
        if self.clock is not None:
            t = self.clock.motion_time(t)
        s = self.source.sample(t)
        if self.subset is not None:
            s = SensorSample(s.position[self.subset], s.orientation[self.subset],
                             s.valid[self.subset])
        with self._lock:
            self.times.append(float(t))
            self.host_ns.append(host_ns)
            self.orientations.append(np.array(s.orientation))
            self.positions.append(np.array(s.position))
        return s

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(motion times (K,), host monotonic ns (K,), positions (K, N, 3),
        orientations (K, N, 4))`` so far."""
        with self._lock:
            return (np.array(self.times), np.array(self.host_ns, dtype=np.int64),
                    np.array(self.positions), np.array(self.orientations))


@dataclass
class RigDevice:
    """One device of a rig as a host sees it."""

    name: str
    model: str
    settings: dict[str, Any]
    link: dict[str, Any]
    log: SampleLog
    sensors: list[int]           # indices into the performer's sensor list, in device order
    #: in-process rigs: the frames decoded from what the device sent by the step clock's
    #: time (None on a real transport, where a ``Device`` reads the link).
    read: Callable[[], list[SensorFrame]] | None = None
    #: in-process rigs: the driver whose decoder reads the device (its ``faults``).
    driver: Any = None


@dataclass
class Rig:
    """Running simulators and the devices to connect to them."""

    family: str
    devices: list[RigDevice]
    stop: Callable[[], None]
    clock: MotionClock
    has_position: bool = True
    notes: list[str] = field(default_factory=list)
    #: solver shares the rig's placement needs (None: the defaults).
    shares: dict[str, float] | None = None
    #: in-process rigs: the clock the simulators are stepped on.
    step_clock: StepClock | None = None


def _flock(source: SensorSource, sensors: int, clock: MotionClock) -> Rig:
    from mocapd.drivers.flock.driver import SHORT_WAITS
    from mocapd.simulators.flock import FlockSimulator

    log = SampleLog(source, clock=clock)
    sim = FlockSimulator(birds=sensors, ert=True, source=log, autoconfig_s=0.05).start()
    settings = {"birds": sensors, "ert": True, "format": "pos-quat", **SHORT_WAITS}
    dev = RigDevice("flock", "flock", settings, {"port": sim.path, "baudrate": 115200}, log,
                    list(range(sensors)))
    return Rig("flock", [dev], sim.stop, clock,
               notes=[f"{sensors} birds + ERT on one 115200 baud port (group mode)"])


#: Handshake timings for simulated Polhemus units, which answer at once.
_POLHEMUS_SHORT = {"char_gap": 0.05, "reset_wait": 0.2, "silence": 0.05, "command_gap": 0.0,
                   "filter_gap": 0.0}


def _fastrak(source: SensorSource, sensors: int, clock: MotionClock) -> Rig:
    from mocapd.simulators.fastrak import FastrakSimulator

    devices, sims = [], []
    for unit, first in enumerate(range(0, sensors, 4)):
        subset = list(range(first, min(first + 4, sensors)))
        log = SampleLog(source, subset, clock=clock)
        sim = FastrakSimulator(log, stations=len(subset), reset_delay_s=0.2).start()
        sims.append(sim)
        settings = {"stations": len(subset), "format": "binary", "status_wait": 0.2,
                    **_POLHEMUS_SHORT}
        devices.append(RigDevice(f"fastrak-{unit}", "fastrak", settings,
                                 {"port": sim.path, "baudrate": 115200}, log, subset))

    def stop() -> None:
        for sim in sims:
            sim.stop()

    return Rig("fastrak", devices, stop, clock,
               notes=[f"{len(devices)} FASTRAK units of up to 4 stations, binary, 115200 baud; "
                      "each unit measures its stations in turn (120 Hz shared)"])


def _liberty(source: SensorSource, sensors: int, clock: MotionClock) -> Rig:
    from mocapd.simulators.liberty import LibertySimulator

    # A 12-sensor LIBERTY cannot reach 240 Hz on RS-232
    # (docs/devices/liberty.md#liberty-rates-units); its USB port shows up as a fast
    # serial line, simulated here at 921600 baud.
    log = SampleLog(source, clock=clock)
    sim = LibertySimulator(log, stations=sensors, baudrate=921600, reset_delay_s=0.2).start()
    settings = {"stations": sensors, "model": "liberty", "reply_wait": 0.2, **_POLHEMUS_SHORT}
    dev = RigDevice("liberty", "liberty", settings, {"port": sim.path, "baudrate": 921600},
                    log, list(range(sensors)))
    return Rig("liberty", [dev], sim.stop, clock,
               notes=[f"LIBERTY with {sensors} stations at 240 Hz on a 921600 baud line"])


#: The MTi's usual output rate: 12 nodes at 100 Hz through the SLCAN adapter lose no
#: sample with FastSlcanBus, quiet or loaded (docs/performance.md, "Xsens over CAN").
XSENS_RATE_HZ = 100.0


def _xsens(source: SensorSource, sensors: int, clock: MotionClock) -> Rig:
    from mocapd.simulators.xsens_can import XsensCanSimulator

    log = SampleLog(source, clock=clock)
    # MTi nodes wired to one sync line sample together; free-running units (the
    # simulator's default) would each have their own phase, a skew the rig does not want.
    sim = XsensCanSimulator(sensors=sensors, rate_hz=XSENS_RATE_HZ, source=log,
                            synchronised=True).start()
    settings = {"sensors": sensors, "base_id": 0x100, "id_stride": 0x20, "rate": XSENS_RATE_HZ}
    link = {"interface": "slcan", "channel": sim.path, "bitrate": 1_000_000,
            "sleep_after_open": 0}
    dev = RigDevice("xsens", "xsens-can", settings, link, log, list(range(sensors)))
    return Rig("xsens-can", [dev], sim.stop, clock, has_position=False,
               notes=[f"{sensors} MTi nodes (orientation only) at {XSENS_RATE_HZ:g} Hz on a "
                      "1 Mbit/s bus behind a simulated SLCAN adapter"])


def _hydra(source: SensorSource, sensors: int, clock: MotionClock) -> Rig:
    from mocapd.simulators.hydra import PRODUCT_ID, VENDOR_ID, HydraSimulator

    if sensors != 2:
        raise ValueError(f"a Razer Hydra has 2 controllers, the placement has {sensors}")
    log = SampleLog(source, clock=clock)
    sim = HydraSimulator(log, mode_switch_s=0.05).start()
    settings = {"initial_wait": 0.2, "mode_switch_wait": 2.0}
    link = {"vendor_id": VENDOR_ID, "product_id": PRODUCT_ID, "hid_module": sim.hid}
    dev = RigDevice("hydra", "hydra", settings, link, log, [0, 1])
    # Two sensors on the left arm: the shoulder alone takes the upper arm's rotation
    # relative to the (unsensed, still) trunk.
    shares = {name: 0.0 for name in ("lumbar_lower", "lumbar_upper", "thoracic_lower",
                                      "thoracic_upper")}
    return Rig("hydra", [dev], sim.stop, clock, shares=shares,
               notes=["Razer Hydra, 2 controllers strapped to the left upper arm and forearm; "
                      "the trunk is not sensed"])


_BUILDERS: dict[str, Callable[[SensorSource, int, MotionClock], Rig]] = {
    "flock": _flock, "fastrak": _fastrak, "liberty": _liberty, "xsens-can": _xsens,
    "hydra": _hydra,
}


def start_rig(family: str, source: SensorSource, *, armed: bool = False) -> Rig:
    """Start the simulators of ``family`` reading ``source`` (all its sensors).

    The motion holds at its start until ``rig.clock.arm()`` (or from the start with
    ``armed``)."""
    try:
        builder = _BUILDERS[family]
    except KeyError:
        raise ValueError(f"unknown device family {family!r}; known: "
                         f"{', '.join(_BUILDERS)}") from None
    clock = MotionClock()
    if armed:
        clock.arm()
    return builder(source, source.sensor_count, clock)


def default_placement(family: str) -> str:
    """The placement profile a family's rig carries by default."""
    return "hydra-2" if family == "hydra" else "default-12"


# -- in-process rigs -------------------------------------------------------------------

def _serial_in_process(model: str, units: list[tuple[str, dict[str, Any], Any]],
                       clock: StepClock, **driver_args: Any,
                       ) -> list[tuple[Any, Callable[[], list[SensorFrame]]]]:
    """Devices ``(name, settings, device state machine)`` powered together, then each
    through the real driver's handshake and stream start over a stepped link; per unit
    the driver (made with ``driver_args`` besides its name and settings) and the read
    step of its frames (``read_frames``: through the plausibility stage)."""
    from mocapd.drivers.registry import get_driver
    from mocapd.simulators.stepping import SerialStepper, SteppedSerialLink

    now = clock.now()
    links = [SteppedSerialLink(SerialStepper(device, now), clock, label=name)
             for name, _, device in units]
    for _, _, device in units:  # each device's time starts at its power-on
        device.source.zero_s = now
    out = []
    for (name, settings, _), link in zip(units, links, strict=True):
        driver = get_driver(model)(name, settings, **driver_args)
        driver.initialise(link)
        driver.start_streaming(link)
        out.append((driver, lambda d=driver, lk=link: d.read_frames(lk, 0.0)))
    return out


def _flock_in_process(source: SensorSource, sensors: int, motion: MotionClock,
                      clock: StepClock) -> Rig:
    from mocapd.drivers.flock.driver import SHORT_WAITS
    from mocapd.simulators.flock import FlockDevice

    log = SampleLog(source, clock=motion, host_clock=clock.now_ns)
    device = FlockDevice(log, birds=sensors, ert=True, autoconfig_s=0.05)
    settings = {"birds": sensors, "ert": True, "format": "pos-quat", **SHORT_WAITS}
    # The Flock driver's handshake waits are a clock's sleeps when it is given one.
    [(driver, read)] = _serial_in_process("flock", [("flock", settings, device)], clock,
                                          sleep=clock.sleep)
    dev = RigDevice("flock", "flock", settings, {}, log, list(range(sensors)), read, driver)
    return Rig("flock", [dev], lambda: None, motion, step_clock=clock,
               notes=[f"{sensors} birds + ERT on one 115200 baud line (group mode)"])


def _fastrak_in_process(source: SensorSource, sensors: int, motion: MotionClock,
                        clock: StepClock) -> Rig:
    from mocapd.simulators.fastrak import FastrakDevice

    units, logs, subsets = [], [], []
    for unit, first in enumerate(range(0, sensors, 4)):
        subset = list(range(first, min(first + 4, sensors)))
        log = SampleLog(source, subset, clock=motion, host_clock=clock.now_ns)
        device = FastrakDevice(log, stations=len(subset), reset_delay_s=0.2)
        settings = {"stations": len(subset), "format": "binary", "status_wait": 0.2,
                    **_POLHEMUS_SHORT}
        units.append((f"fastrak-{unit}", settings, device))
        logs.append(log)
        subsets.append(subset)
    devices = [RigDevice(name, "fastrak", settings, {}, log, subset, read, driver)
               for (name, settings, _), log, subset, (driver, read)
               in zip(units, logs, subsets, _serial_in_process("fastrak", units, clock),
                      strict=True)]
    return Rig("fastrak", devices, lambda: None, motion, step_clock=clock,
               notes=[f"{len(devices)} FASTRAK units of up to 4 stations, binary, 115200 baud; "
                      "each unit measures its stations in turn (120 Hz shared)"])


def _liberty_in_process(source: SensorSource, sensors: int, motion: MotionClock,
                        clock: StepClock) -> Rig:
    from mocapd.simulators.liberty import LibertyDevice

    log = SampleLog(source, clock=motion, host_clock=clock.now_ns)
    device = LibertyDevice(log, stations=sensors, baudrate=921600, reset_delay_s=0.2)
    settings = {"stations": sensors, "model": "liberty", "reply_wait": 0.2, **_POLHEMUS_SHORT}
    [(driver, read)] = _serial_in_process("liberty", [("liberty", settings, device)], clock)
    dev = RigDevice("liberty", "liberty", settings, {}, log, list(range(sensors)), read,
                    driver)
    return Rig("liberty", [dev], lambda: None, motion, step_clock=clock,
               notes=[f"LIBERTY with {sensors} stations at 240 Hz on a 921600 baud line"])


@dataclass(frozen=True)
class _BusMessage:
    """A received CAN frame with the attributes of ``can.Message`` the decoder reads."""

    arbitration_id: int
    data: bytes
    dlc: int
    is_extended_id: bool
    is_remote_frame: bool
    timestamp: float


def _xsens_in_process(source: SensorSource, sensors: int, motion: MotionClock,
                      clock: StepClock, read_stamps: bool = False) -> Rig:
    from mocapd.drivers.registry import get_driver
    from mocapd.simulators.xsens_can import XsensCanSimulator

    log = SampleLog(source, clock=motion, host_clock=clock.now_ns)
    sim = XsensCanSimulator(sensors=sensors, rate_hz=XSENS_RATE_HZ, source=log,
                            synchronised=True)
    log.zero_s = clock.now()
    bus = sim.in_process(log.zero_s)  # synchronised: every node's time starts there
    settings = {"sensors": sensors, "base_id": 0x100, "id_stride": 0x20, "rate": XSENS_RATE_HZ}
    driver = get_driver("xsens-can")("xsens", settings)
    driver.start_streaming(None)  # the MTi stream by themselves: a fresh decoder

    def read() -> list[SensorFrame]:
        frames: list[SensorFrame] = []
        sent = bus.advance(clock.now())
        for end, f in sent:
            msg = _BusMessage(f.arbitration_id, f.data, f.length, f.extended, f.remote, end)
            # The end of each message's transmission, or (a host reading the adapter
            # late) the time of the read that got it.
            frames += driver.decoder.feed(msg, clock.now_ns() if read_stamps
                                          else round(end * 1e9))
        if not sent:  # a quiet bus closes a group whose window has passed
            frames += driver.decoder.poll(clock.now_ns())
        # What the daemon's read_frames returns: the driver's own plausibility stage.
        # (The driver's read_frames itself waits on the wall clock: not on a virtual one.)
        driver.plausibility.apply(frames)
        return frames

    dev = RigDevice("xsens", "xsens-can", settings, {}, log, list(range(sensors)), read,
                    driver)
    return Rig("xsens-can", [dev], lambda: None, motion, has_position=False,
               step_clock=clock,
               notes=[f"{sensors} MTi nodes (orientation only) at {XSENS_RATE_HZ:g} Hz on a "
                      "1 Mbit/s bus"])


def _hydra_in_process(source: SensorSource, sensors: int, motion: MotionClock,
                      clock: StepClock) -> Rig:
    from mocapd.drivers.hydra.driver import MOTION_MODE, mode_command
    from mocapd.drivers.registry import get_driver
    from mocapd.simulators.hydra import HydraSimulator

    if sensors != 2:
        raise ValueError(f"a Razer Hydra has 2 controllers, the placement has {sensors}")
    log = SampleLog(source, clock=motion, host_clock=clock.now_ns)
    sim = HydraSimulator(log, mode_switch_s=0.05, clock=clock.now)
    log.zero_s = sim.base._t0  # the base station's time starts where it was made
    settings = {"initial_wait": 0.2, "mode_switch_wait": 2.0}
    driver = get_driver("hydra")("hydra", settings)
    data, control = sim.base.interfaces
    if control.set_feature(mode_command(MOTION_MODE)) < 0:  # what the driver sends
        raise RuntimeError("hydra: the simulated base refused the mode switch")
    gone = threading.Event()

    def read() -> list[SensorFrame]:
        frames: list[SensorFrame] = []
        while (report := data.read_report(0.0, gone)) is not None:
            frames += driver.decoder.feed(report, clock.now_ns())
        # What the daemon's read_frames returns: the driver's own plausibility stage.
        driver.plausibility.apply(frames)
        return frames

    dev = RigDevice("hydra", "hydra", settings, {}, log, [0, 1], read, driver)
    shares = {name: 0.0 for name in ("lumbar_lower", "lumbar_upper", "thoracic_lower",
                                      "thoracic_upper")}
    return Rig("hydra", [dev], lambda: None, motion, step_clock=clock, shares=shares,
               notes=["Razer Hydra, 2 controllers strapped to the left upper arm and forearm; "
                      "the trunk is not sensed"])


#: Where an in-process rig's virtual clock starts, s (any fixed value: every run the same).
VIRTUAL_START_S = 1000.0

_IN_PROCESS: dict[str, Callable[[SensorSource, int, MotionClock, StepClock], Rig]] = {
    "flock": _flock_in_process, "fastrak": _fastrak_in_process,
    "liberty": _liberty_in_process, "xsens-can": _xsens_in_process,
    "hydra": _hydra_in_process,
}


def in_process_rig(family: str, source: SensorSource, *, read_stamps: bool = False) -> Rig:
    """The simulators of ``family`` reading ``source``, stepped in-process (module doc).

    ``rig.step_clock`` is virtual from the outset, at :data:`VIRTUAL_START_S`: serial
    devices have been through their driver's handshake when this returns, on that clock
    (its waits cost no wall time), so the devices' sampling phase against the motion is
    the same in every run. Every device's ``read()`` then gives the frames its driver
    decoded (through its plausibility stage) from what the simulator sent by the
    clock's time; the caller moves time on with ``rig.step_clock.advance``. The motion
    holds at its start until ``rig.clock.arm()``. With ``read_stamps`` CAN messages are
    stamped with the time of the read that got them, as by a host that reads its
    adapter late (serial and HID reads always are).
    """
    try:
        builder = _IN_PROCESS[family]
    except KeyError:
        raise ValueError(f"unknown device family {family!r}; known: "
                         f"{', '.join(_IN_PROCESS)}") from None
    clock = StepClock(start=VIRTUAL_START_S)
    if family == "xsens-can":
        return _xsens_in_process(source, source.sensor_count, MotionClock(), clock,
                                 read_stamps=read_stamps)
    return builder(source, source.sensor_count, MotionClock(), clock)
