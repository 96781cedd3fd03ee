"""The daemon configuration: a TOML file read into validated dataclasses.

Everything that can be checked without opening a port is checked here, before anything
starts, and every error names the file, the line and the key (``mocapd.tomlsource``):
unknown keys, wrong types, unknown device models and action kinds, driver settings the
driver refuses, link settings the transport refuses, action parameters the action
refuses (the action is built against the agent's skeleton), devices that an action
names but the file does not define, and endpoints off loopback without CURVE keys.
``docs/configuration.md`` describes every key.
"""

from __future__ import annotations

import inspect
import logging
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mocapd import timecode as tc
from mocapd.animation.frame_consumer import DEVICES_PARAM, is_frame_consumer
from mocapd.animation.location import LOCATION_MODES
from mocapd.daemon.recording_store import default_recordings_dir, directory_problem
from mocapd.protocol.schema import is_valid_name
from mocapd.protocol.security import (
    AUTHORIZED_DIR,
    KeyFileError,
    check_authorized_dir,
    check_key_dir,
    is_loopback_endpoint,
    load_server_keys,
)
from mocapd.tomlsource import Section, TomlDocument, TomlError, number_problem, port_problem

log = logging.getLogger(__name__)

DEFAULT_CONTROL = "tcp://127.0.0.1:7700"
DEFAULT_PUBLISH = "tcp://127.0.0.1:7701"
SKELETON_TYPES = ("humanoid", "object")
MODES = ("blended", "added")
_SERIAL_KEYS = ("port", "baudrate", "bytesize", "parity", "stopbits", "xonxoff", "rtscts",
                "exclusive", "write_timeout")
_HID_KEYS = ("path", "vendor_id", "product_id", "serial_number", "nonblocking")
#: serial line rates accepted (pyserial takes any rate the adapter can make; beyond these
#: bounds a value is a typo, not a rate)
BAUDRATE_RANGE = (50, 4_000_000)
#: CAN bit rates accepted (classic CAN: 10 kbit/s .. 1 Mbit/s)
BITRATE_RANGE = (5_000, 1_000_000)


#: where a timecode's start comes from besides a label: the time of day, local or UTC
TIMECODE_CLOCKS = ("clock", "utc")


@dataclass
class TimecodeSettings:
    """The ``[daemon.timecode]`` table: postures carry an SMPTE timecode."""

    rate: tc.Rate = field(default_factory=lambda: tc.RATES["30"])
    #: ``clock`` (local time of day), ``utc``, or a label ``HH:MM:SS:FF`` at the start
    start: str = "clock"
    #: ``time``: the frame the posture's time falls in; ``posture``: one frame a posture
    advance: str = "time"

    def clock(self, monotonic_ns: int, wall_ns: int, utc_offset_s: int) -> tc.TimecodeClock:
        """The timecode clock starting now (``monotonic_ns`` and ``wall_ns`` read
        together; ``utc_offset_s`` the local zone's for ``start = "clock"``)."""
        if self.start in TIMECODE_CLOCKS:
            offset = utc_offset_s if self.start == "clock" else 0
            # The frame the time of day falls in begins before now: anchor at its start,
            # so labels change on the clock's frame boundaries.
            day_ns = tc.time_of_day_ns(wall_ns, offset)
            frame = tc.frame_at_ns(day_ns, self.rate)
            anchor = monotonic_ns - (day_ns - tc.frame_start_ns(frame, self.rate))
        else:
            frame, anchor = tc.from_timecode(self.start, self.rate), monotonic_ns
        return tc.TimecodeClock(self.rate, frame, anchor, self.advance)


@dataclass
class DaemonSettings:
    """The ``[daemon]`` table."""

    control: str = DEFAULT_CONTROL
    publish: str = DEFAULT_PUBLISH
    #: Hz; agents without a live device frame are evaluated at this rate
    rate: float = 60.0
    #: seconds between periodic ``status`` messages
    status_interval: float = 1.0
    publish_joints: bool = True
    publish_sensors: bool = True
    #: run each frame-driven agent's frame again shortly before its next device frame is
    #: due, dropping the result, so that the frame runs on warm caches
    warm_up: bool = True
    #: every agent's postures carry bones (docs/protocol.md 4.1) unless its ``bones`` says
    publish_bones: bool = False
    #: CURVE key folder made by ``mocapd keys`` (None: plain ZeroMQ, loopback only)
    curve_keys: Path | None = None
    #: ZeroMQ send high-water mark of the data socket, messages per subscriber
    send_hwm: int = 1000
    #: frames per device waiting for the loop before the oldest is dropped
    handover_depth: int = 8
    #: seconds of stillness a ``calibrate`` request collects
    calibration_window: float = 1.0
    #: where ``start_recording`` writes (clients give names, not paths), how many
    #: recordings may run at once, and how many MiB the directory may hold
    recordings_dir: Path = field(default_factory=default_recordings_dir)
    max_recordings: int = 4
    recordings_max_mb: int = 10240
    #: postures' SMPTE timecode (None: no ``[daemon.timecode]``, postures carry none)
    timecode: TimecodeSettings | None = None


@dataclass
class DeviceConfig:
    """One ``[[devices]]`` entry: a tracker, its link and its model settings."""

    name: str
    model: str
    link: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    watchdog: float = 2.0
    backoff: tuple[float, ...] = (0.5, 1.0, 2.0, 5.0)
    #: raw-traffic capture written from the start (None: no recording)
    record: Path | None = None
    #: the driver's short handshake waits (a simulated device answers at once); already
    #: merged into ``settings`` by the loader
    short_waits: bool = False
    #: ``simulate``: the options of the simulator ``mocapd run`` starts in-process and
    #: connects this device to ({} for its defaults); None: a real device
    simulate: dict[str, Any] | None = None


@dataclass
class SkeletonConfig:
    """The ``[agents.skeleton]`` table: a humanoid of some height, or an object."""

    type: str = "humanoid"
    height: float = 1.75
    #: shipped object name (``box``) or a TOML object file
    object: str | None = None

    def build(self) -> Any:
        """A fresh ``mocapd.animation.skeleton.Skeleton``."""
        if self.type == "humanoid":
            from mocapd.models.humanoid import build_humanoid

            return build_humanoid(self.height)
        from mocapd.models.objects import load_object

        assert self.object is not None
        return load_object(self.object)


@dataclass
class ActionConfig:
    """One ``[[agents.actions]]`` entry."""

    kind: str
    name: str
    params: dict[str, Any] = field(default_factory=dict)
    start: bool = False
    weight: float = 1.0
    duration: float = 0.5
    priority: int = 0
    mode: str | None = None
    #: location mode of an action that drives the location (None: default)
    location: str | None = None
    #: motion-flow root the action asks for (None: the default flow)
    root: str | None = None
    #: the devices feeding the action, when it is a frame consumer (else empty)
    devices: list[str] = field(default_factory=list)


@dataclass
class FloorConfig:
    """An ``[agents.floor]`` table: floor contact (paper 4.4) for the agent."""

    mode: str = "touch"
    point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    normal: tuple[float, float, float] = (0.0, 1.0, 0.0)
    offset: float = 0.0

    def build(self, skeleton: Any) -> Any:
        """The agent's :class:`~mocapd.animation.floor_contact.FloorContact`."""
        from mocapd.animation.floor_contact import FloorContact

        return FloorContact(skeleton, point=self.point, normal=self.normal,
                            offset=self.offset, mode=self.mode)


@dataclass
class AgentConfig:
    """One ``[[agents]]`` entry."""

    name: str
    skeleton: SkeletonConfig = field(default_factory=SkeletonConfig)
    #: calibration file: loaded at start when it exists, written by each calibration
    calibration: Path | None = None
    actions: list[ActionConfig] = field(default_factory=list)
    #: floor contact, if the agent has an ``[agents.floor]`` table
    floor: FloorConfig | None = None
    #: ``[agents.carried_by]``: (carrier agent, its node, offset in the node's frame or
    #: None to keep the placements as configured)
    carried_by: tuple[str, str, tuple[float, float, float] | None] | None = None
    #: ``bones``: True/False, or the bone names to send (their ancestors come too);
    #: None follows ``[daemon] publish_bones``
    bones: bool | list[str] | None = None
    #: ``bones_target``: the rig map the bones are sent on (None: the skeleton's own)
    bones_target: str | None = None

    @property
    def fed_by(self) -> set[str]:
        """The devices whose frames the agent's actions read."""
        return {d for a in self.actions for d in a.devices}


@dataclass
class OutputConfig:
    """One ``[[outputs]]`` entry: its plugin kind, agent and settings (checked by the plugin)."""

    kind: str
    agent: str
    settings: dict[str, Any] = field(default_factory=dict)


@dataclass
class Config:
    """A whole daemon configuration (also buildable in code, e.g. by ``mocapd demo``)."""

    daemon: DaemonSettings = field(default_factory=DaemonSettings)
    devices: list[DeviceConfig] = field(default_factory=list)
    agents: list[AgentConfig] = field(default_factory=list)
    outputs: list[OutputConfig] = field(default_factory=list)
    source: str = "<config>"

    def device(self, name: str) -> DeviceConfig:
        for d in self.devices:
            if d.name == name:
                return d
        raise KeyError(name)

    def agent(self, name: str) -> AgentConfig:
        for a in self.agents:
            if a.name == name:
                return a
        raise KeyError(name)


# --------------------------------------------------------------------------- loading


def load_config(path: str | Path) -> Config:
    """Read and validate a configuration file; :class:`TomlError` says where it is wrong."""
    return _Loader(TomlDocument.load(path)).load()


def parse_config(text: str, file: str = "<string>") -> Config:
    """Read and validate configuration text (``file`` names it in errors)."""
    return _Loader(TomlDocument(text, file)).load()


def _name(section: Section, key: str) -> str:
    value = section.get(key, str)
    if not is_valid_name(value):
        raise section.error(key, f"{value!r} is not a valid name: 1 to 64 characters of "
                                 "A-Z a-z 0-9 _ -")
    return value


def _resolve_path(section: Section, key: str) -> Path | None:
    value = section.get(key, str, None)
    if value is None:
        return None
    if not value or "\0" in value:
        raise section.error(key, "must be a file path")
    path = Path(value).expanduser()
    if not path.is_absolute() and section.doc.file not in ("<string>", "<config>"):
        path = Path(section.doc.file).resolve().parent / path
    return path


def _simulate_options(section: Section) -> dict[str, Any] | None:
    """A device's ``simulate``: true (the simulator's defaults), false, or a table of the
    simulator's options (checked by ``mocapd run``, which starts the simulator)."""
    value = section.get("simulate", object, False)
    if isinstance(value, bool):
        return {} if value else None
    if isinstance(value, Mapping):
        return _plain(value)
    raise section.error("simulate", "must be true, false or a table of the simulator's "
                                    f"options ([devices.simulate]), not {value!r}")


def _plain(value: Any) -> Any:
    """TOML values as plain Python (tables to dicts, arrays to lists)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


class _Loader:
    """Reads one document into a :class:`Config`, raising located errors."""

    def __init__(self, doc: TomlDocument) -> None:
        self.doc = doc

    def load(self) -> Config:
        self.doc.refuse_nonfinite()
        root = self.doc.root()
        daemon = self._daemon(root.section("daemon"))
        devices = [self._device(s) for s in root.sections("devices")]
        seen: dict[str, Section] = {}
        ports: dict[str, DeviceConfig] = {}
        for s, d in zip(root.sections("devices"), devices, strict=True):
            if d.name in seen:
                raise s.error("name", f"a second device called {d.name!r}")
            seen[d.name] = s
            port = _serial_port_key(d)
            if port is not None:
                if port in ports:
                    other = ports[port]
                    raise s.section("link").error(
                        "port", f"{d.link['port']} is already the port of device "
                                f"{other.name!r}: one serial port serves one device")
                ports[port] = d
        agents = []
        agent_names: set[str] = set()
        for s in root.sections("agents"):
            agent = self._agent(s, devices)
            if agent.name in agent_names:
                raise s.error("name", f"a second agent called {agent.name!r}")
            agent_names.add(agent.name)
            agents.append(agent)
        self._check_carried(list(root.sections("agents")), agents)
        outputs = [self._output(o, agents) for o in root.sections("outputs")]
        root.reject_unknown()
        if not devices and not agents:
            raise self.doc.error((), "no [[devices]] and no [[agents]]: nothing to run")
        return Config(daemon=daemon, devices=devices, agents=agents, outputs=outputs,
                      source=self.doc.file)

    # -- [daemon] ------------------------------------------------------------------------

    def _daemon(self, s: Section) -> DaemonSettings:
        d = DaemonSettings(
            control=s.get("control", str, DEFAULT_CONTROL),
            publish=s.get("publish", str, DEFAULT_PUBLISH),
            rate=s.get("rate", float, 60.0, minimum=1.0, maximum=1000.0),
            status_interval=s.get("status_interval", float, 1.0, minimum=0.05, maximum=3600.0),
            publish_joints=s.get("publish_joints", bool, True),
            publish_sensors=s.get("publish_sensors", bool, True),
            warm_up=s.get("warm_up", bool, True),
            publish_bones=s.get("publish_bones", bool, False),
            curve_keys=_resolve_path(s, "curve_keys"),
            send_hwm=s.get("send_hwm", int, 1000, minimum=1, maximum=10_000_000),
            handover_depth=s.get("handover_depth", int, 8, minimum=1, maximum=1024),
            calibration_window=s.get("calibration_window", float, 1.0, minimum=0.05,
                                     maximum=60.0),
            recordings_dir=_resolve_path(s, "recordings_dir") or default_recordings_dir(),
            max_recordings=s.get("max_recordings", int, 4, minimum=1, maximum=1000),
            recordings_max_mb=s.get("recordings_max_mb", int, 10240, minimum=1,
                                    maximum=100_000_000),
            timecode=self._timecode(s),
        )
        s.reject_unknown()
        for key in ("control", "publish"):
            endpoint = getattr(d, key)
            problem = endpoint_problem(endpoint, d.curve_keys)
            if problem:
                raise s.error(key, problem)
        if d.control == d.publish and not d.control.endswith((":*", ":0")):
            raise s.error("publish", "the publish and control endpoints must differ")
        if d.curve_keys is not None:
            try:
                load_server_keys(d.curve_keys)
            except KeyFileError as exc:
                raise s.error("curve_keys", str(exc)) from None
            authorized = d.curve_keys / AUTHORIZED_DIR
            if not authorized.is_dir():
                raise s.error("curve_keys", f"{authorized}: no folder of "
                                            "authorized client keys (made by 'mocapd keys')")
            try:
                check_key_dir(d.curve_keys)
                check_authorized_dir(authorized)
            except KeyFileError as exc:
                raise s.error("curve_keys", str(exc)) from None
        problem = directory_problem(d.recordings_dir)
        if problem:
            raise s.error("recordings_dir", problem)
        return d

    @staticmethod
    def _timecode(daemon: Section) -> TimecodeSettings | None:
        present = daemon.has("timecode")
        s = daemon.section("timecode")
        if not present:
            return None
        try:
            rate = tc.parse_rate(s.get("rate", object, "30"))
        except ValueError as exc:
            raise s.error("rate", str(exc)) from None
        start = s.get("start", str, "clock")
        if start not in TIMECODE_CLOCKS:
            try:
                tc.from_timecode(start, rate)
            except ValueError as exc:
                raise s.error("start", f"{exc}; or one of {', '.join(TIMECODE_CLOCKS)} "
                                       "(the time of day)") from None
        advance = s.get("advance", str, "time", choices=tc.TimecodeClock.ADVANCES)
        s.reject_unknown()
        return TimecodeSettings(rate=rate, start=start, advance=advance)

    # -- [[devices]] ---------------------------------------------------------------------

    def _device(self, s: Section) -> DeviceConfig:
        from mocapd.drivers import registry

        name = _name(s, "name")
        model = s.get("model", str)
        try:
            cls = registry.get_driver(model)
        except registry.UnknownModelError as exc:
            raise s.error("model", str(exc)) from None
        settings_s = s.section("settings")
        settings = _plain(settings_s.data)
        link_s = s.section("link")
        link = _plain(link_s.data)
        backoff = s.get("backoff", list, [0.5, 1.0, 2.0, 5.0])
        if not backoff or any(number_problem(b, 0.0, 3600.0) for b in backoff):
            raise s.error("backoff", "must be a non-empty array of delays of 0..3600 s; got "
                                     f"{backoff!r}")
        device = DeviceConfig(
            name=name, model=model, link=link, settings=settings,
            watchdog=s.number("watchdog", 2.0, minimum=0.05, maximum=600.0),
            backoff=tuple(float(b) for b in backoff),
            record=_resolve_path(s, "record"),
            short_waits=s.get("short_waits", bool, False),
            simulate=_simulate_options(s),
        )
        s.reject_unknown()
        if device.short_waits:
            preset = getattr(cls, "short_wait_settings", None)
            if not preset:
                raise s.error("short_waits", f"the {model} driver has no short handshake "
                                             "waits to choose")
            # Settings written in the file win over the preset.
            device.settings = settings = {**dict(preset), **settings}
        try:
            driver = cls(name, settings)
            check = getattr(driver, "check_plausibility", None)
            if check is not None:  # per-sensor limits: one per sensor of this driver
                check()
        except (ValueError, TypeError, KeyError) as exc:
            raise self._settings_error(settings_s, exc, model) from None
        except Exception as exc:  # a plugin's own failure is still a config problem here
            raise settings_s.error(None, f"the {model} driver refused these settings: "
                                         f"{type(exc).__name__}: {exc}") from None
        if not device.link:
            default = getattr(driver, "link_settings", None)
            if callable(default):
                device.link = dict(default())
        self._check_link(link_s, cls.transport_kind, device.link,
                         simulated=device.simulate is not None)
        if device.record is not None:
            suffixes = "".join(device.record.suffixes[-2:]).lower()
            wanted = ((".log", ".asc", ".log.gz", ".asc.gz") if cls.transport_kind == "can"
                      else (".mcr", ".mcr.gz"))
            if not any(suffixes.endswith(w) for w in wanted):
                raise s.error("record", f"a {cls.transport_kind} capture file ends with "
                                        f"{' or '.join(wanted)}")
        return device

    @staticmethod
    def _settings_error(section: Section, exc: BaseException, model: str) -> TomlError:
        from mocapd.drivers.settings import SettingError

        if isinstance(exc, SettingError):  # a declared setting: the error names its key
            if exc.key is not None and exc.key in section.data:
                return section.error(exc.key, exc.message)
            where = f"{exc.key}: " if exc.key is not None else ""
            return section.error(None, f"{model}: {where}{exc.message}")
        text = str(exc).strip("'\"")
        # A plugin without declared settings: point at the key its message names, if any.
        for key in section.data:
            if re.search(rf"\b{re.escape(str(key))}\b", text):
                return section.error(str(key), f"{model}: {text}")
        return section.error(None, f"{model}: {text}")

    @staticmethod
    def _check_link(section: Section, kind: str, link: dict[str, Any], *,
                    simulated: bool = False) -> None:
        # A simulated device's port, channel or HID module is the simulator's.
        if kind == "serial":
            if "port" not in link and not simulated:
                raise section.error("port", "missing (required for a serial device: "
                                            "/dev/ttyUSB0, a pty, a pyserial URL)")
            allowed: tuple[str, ...] | None = _SERIAL_KEYS
        elif kind == "can":
            if "interface" not in link and not simulated:
                raise section.error("interface", "missing (python-can interface: socketcan, "
                                                 "slcan, pcan, kvaser, virtual...)")
            allowed = None  # every other key goes to can.Bus
        elif kind == "hid":
            if not simulated and "path" not in link and not (
                    "vendor_id" in link and "product_id" in link):
                raise section.error(None, "a HID device needs path, or vendor_id and "
                                          "product_id")
            allowed = _HID_KEYS
        else:
            raise section.error(None, f"unknown transport {kind!r}")
        if allowed is not None:
            for key in link:
                if key not in allowed:
                    raise section.error(key, f"unknown {kind} link key (known: "
                                             f"{', '.join(allowed)})")
        types = {"port": str, "baudrate": int, "interface": str, "bitrate": int,
                 "vendor_id": int, "product_id": int, "path": str, "bytesize": int,
                 "parity": str, "exclusive": bool, "xonxoff": bool, "rtscts": bool}
        for key, kind_ in types.items():
            if key in link:
                value = link[key]
                if not isinstance(value, kind_) or (kind_ is int and isinstance(value, bool)):
                    raise section.error(key, f"must be {kind_.__name__}, got {value!r}")
        ranges = {"baudrate": BAUDRATE_RANGE, "bitrate": BITRATE_RANGE,
                  "vendor_id": (0, 0xFFFF), "product_id": (0, 0xFFFF),
                  "write_timeout": (0.0, 600.0), "stopbits": (1, 2), "bytesize": (5, 8)}
        for key, (low, high) in ranges.items():
            if key in link:
                problem = number_problem(link[key], low, high)
                if problem:
                    unit = {"baudrate": " baud", "bitrate": " bit/s"}.get(key, "")
                    raise section.error(key, f"{problem} (accepted: {low}..{high}{unit})")
        if kind == "serial":
            from mocapd.drivers.transports.serial_link import SerialLink

            try:
                inspect.signature(SerialLink).bind(**({"port": ""} if simulated else {}),
                                                   **{k: v for k, v in link.items()
                                                      if not (simulated and k == "port")})
            except TypeError as exc:
                raise section.error(None, f"bad serial link settings: {exc}") from None

    # -- [[agents]] ----------------------------------------------------------------------

    def _agent(self, s: Section, devices: list[DeviceConfig]) -> AgentConfig:
        name = _name(s, "name")
        skeleton = self._skeleton(s.section("skeleton"))
        agent = AgentConfig(name=name, skeleton=skeleton,
                            calibration=_resolve_path(s, "calibration"))
        floor_s = s.section("floor") if s.has("floor") else None
        carried_s = s.section("carried_by") if s.has("carried_by") else None
        bones = s.get("bones", object, None)
        bones_target = s.get("bones_target", str, None)
        action_sections = list(s.sections("actions"))
        s.reject_unknown()
        try:
            built_skeleton = skeleton.build()
        except (ValueError, OSError) as exc:
            raise s.error("skeleton", str(exc)) from None
        if bones_target is not None:
            agent.bones_target = self._bones_target(s, bones_target, built_skeleton)
        if bones is not None:
            agent.bones = self._bones(s, bones, built_skeleton, agent.bones_target)
        from mocapd.animation.agent import Agent

        if floor_s is not None:
            agent.floor = self._floor(floor_s, built_skeleton)
        if carried_s is not None:
            agent.carried_by = self._carried_by(carried_s)
        trial = Agent(name, built_skeleton)
        device_names = [d.name for d in devices]
        calibrating = []
        for a in action_sections:
            action = self._action(a, device_names)
            if action.name in trial.actions:
                raise a.error("name", f"agent {name!r} has a second action {action.name!r}")
            created = self._try_action(a, trial, action)
            if getattr(created, "needs_calibration", False) and not created.calibrated:
                calibrating.append(created)
            if action.start:
                self._try_start(a, trial, action)
            agent.actions.append(action)
        if agent.calibration is not None and agent.calibration.exists():
            for created in calibrating:
                try:
                    created.load_calibration(agent.calibration)
                except (ValueError, OSError) as exc:
                    raise s.error("calibration", f"{created.name}: {exc}") from None
        return agent

    @staticmethod
    def _bones_target(s: Section, value: str, skeleton: Any) -> str:
        """``bones_target = "mixamo"``: a rig map the skeleton's bones can be put on."""
        from mocapd.io.bvh import BvhError
        from mocapd.io.retarget import Retargeter, load_rig_map

        path = Path(value).expanduser()
        if value.endswith(".toml") and not path.is_absolute() and s.doc.file not in (
                "<string>", "<config>"):
            value = str(Path(s.doc.file).resolve().parent / path)
        try:
            Retargeter(skeleton, load_rig_map(value))
        except BvhError as exc:
            raise s.error("bones_target", str(exc)) from None
        return value

    @staticmethod
    def _bones(s: Section, value: Any, skeleton: Any,
               target: str | None = None) -> bool | list[str]:
        """``bones = true | false | ["bone", ...]`` checked against the skeleton's bones
        (the rig's with a ``bones_target``)."""
        from mocapd.io.bvh import BvhError
        from mocapd.io.retarget import Retargeter, load_rig_map
        from mocapd.io.retarget_bones import bone_layout

        if isinstance(value, bool) and not value:
            return False
        if not (isinstance(value, bool) or (isinstance(value, list) and value and all(
                isinstance(v, str) for v in value))):
            raise s.error("bones", "must be true, false or a list of bone names")
        try:
            layout = bone_layout(skeleton)
        except BvhError as exc:
            raise s.error("bones", f"this skeleton has no bones: {exc}") from None
        if value is True:
            return True
        names = layout.names if target is None else tuple(
            Retargeter(skeleton, load_rig_map(target)).names)
        unknown = [v for v in value if v not in names]
        if unknown:
            where = (f"{skeleton.name} (bones are its joints and {layout.names[0]})"
                     if target is None else f"the rig of bones_target {target!r}")
            raise s.error("bones", f"no bone {unknown[0]!r} in {where}")
        return list(value)

    def _output(self, s: Section, agents: list[AgentConfig]) -> OutputConfig:
        """One ``[[outputs]]`` table; its plugin checks its own keys."""
        from mocapd.outputs.base import OutputError, output_class

        kind = s.get("kind", str)
        agent = _name(s, "agent")
        config = next((a for a in agents if a.name == agent), None)
        if config is None:
            raise s.error("agent", f"no agent {agent!r} (agents: "
                                   f"{', '.join(a.name for a in agents) or 'none'})")
        try:
            settings = output_class(kind).check_settings(_plain(s.data), config.skeleton.build())
        except OutputError as exc:
            raise s.error(exc.key, exc.message) from None
        s.reject_unknown(set(s.data))
        return OutputConfig(kind, agent, settings)

    @staticmethod
    def _check_carried(sections: list[Section], agents: list[AgentConfig]) -> None:
        """Every ``carried_by`` names an agent and a node of it, and makes no cycle."""
        if not any(a.carried_by for a in agents):
            return
        from mocapd.animation.agent import Agent
        from mocapd.animation.attachment import AttachmentError, Scene

        trial = Scene(Agent(a.name, a.skeleton.build()) for a in agents)
        for s, agent in zip(sections, agents, strict=True):
            if agent.carried_by is None:
                continue
            carrier, node, _ = agent.carried_by
            where = s.section("carried_by")
            if carrier not in trial.agents:
                raise where.error("agent", f"no agent {carrier!r} (agents: "
                                           f"{', '.join(trial.agents)})")
            try:
                trial.attach(carrier, node, agent.name)
            except AttachmentError as exc:
                key = "node" if "no joint, segment or node" in str(exc) else "agent"
                raise where.error(key, str(exc)) from None

    @staticmethod
    def _carried_by(s: Section) -> tuple[str, str, tuple[float, float, float] | None]:
        carrier = _name(s, "agent")
        node = s.get("node", str)
        offset = None
        if s.has("offset"):
            value = s.get("offset", list)
            if len(value) != 3 or not all(
                    isinstance(v, int | float) and not isinstance(v, bool) for v in value):
                raise s.error("offset", f"must be three numbers, got {value!r}")
            offset = (float(value[0]), float(value[1]), float(value[2]))
        s.reject_unknown()
        return carrier, node, offset

    @staticmethod
    def _floor(s: Section, skeleton: Any) -> FloorConfig:
        from mocapd.animation.floor_contact import read_floor_table

        cfg = FloorConfig(**read_floor_table(s))
        try:
            cfg.build(skeleton)
        except ValueError as exc:
            raise s.error(None, str(exc)) from None
        return cfg

    @staticmethod
    def _skeleton(s: Section) -> SkeletonConfig:
        kind = s.get("type", str, "humanoid", choices=SKELETON_TYPES)
        cfg = SkeletonConfig(type=kind)
        if kind == "humanoid":
            cfg.height = s.get("height", float, 1.75, minimum=0.3, maximum=3.0)
        else:
            value = s.get("object", str)
            path = Path(value).expanduser()
            if path.suffix == ".toml" and not path.is_absolute() \
                    and s.doc.file not in ("<string>", "<config>"):
                path = Path(s.doc.file).resolve().parent / path
                value = str(path)
            cfg.object = value
        s.reject_unknown()
        return cfg

    @staticmethod
    def _action(s: Section, devices: list[str]) -> ActionConfig:
        from mocapd.animation import plugins

        kind = s.get("kind", str)
        if kind not in plugins.action_kinds():
            raise s.error("kind", f"unknown action kind {kind!r}; known kinds: "
                                  f"{', '.join(plugins.action_kinds())}")
        name = _name(s, "name") if s.has("name") else kind
        if not is_valid_name(name):
            raise s.error("kind", f"give the action a name: {kind!r} is not a valid name")
        params_s = s.section("params")
        params = _plain(params_s.data)
        action = ActionConfig(
            kind=kind, name=name, params=params,
            start=s.get("start", bool, False),
            weight=s.get("weight", float, 1.0, minimum=0.0, maximum=1.0),
            duration=s.get("duration", float, 0.5, minimum=0.0, maximum=3600.0),
            priority=s.get("priority", int, 0, minimum=-(2**31), maximum=2**31 - 1),
            mode=s.get("mode", str, None, choices=MODES),
            location=s.get("location", str, None, choices=LOCATION_MODES),
            root=s.get("root", str, None),
        )
        s.reject_unknown()
        try:
            cls = plugins.action_class(kind)
        except plugins.UnknownActionKind as exc:
            raise s.error("kind", str(exc)) from None
        if is_frame_consumer(cls):
            action.devices = _fed_devices(params_s, params, devices)
        # Files named in the params are relative to the config file, like every path.
        specs = getattr(cls, "param_specs", dict)()
        for key, spec in specs.items():
            if spec.names_file(params.get(key)):
                params[key] = str(_resolve_path(params_s, key))
        return action

    @staticmethod
    def _try_action(s: Section, agent: Any, action: ActionConfig) -> Any:
        """Build the action for the agent's skeleton: its own validation of params."""
        from mocapd.animation.action import ActionError

        params_s = s.section("params")
        try:
            created = agent.create_action(action.kind, action.name, **action.params)
        except ActionError as exc:
            text = str(exc)
            key = param_named(text)
            if key is None:
                key = next((str(k) for k in params_s.data
                            if re.search(rf"\b{re.escape(str(k))}\b", text)), None)
            raise params_s.error(key, text) from None
        except (ValueError, TypeError, OSError) as exc:
            raise params_s.error(None, f"{action.kind}: {exc}") from None
        try:
            created.check_start(action.weight, action.duration, action.priority, action.mode,
                                action.location, action.root)
        except ActionError as exc:
            text = str(exc)
            key = ("root" if action.root and text.startswith("root:") else
                   "location" if action.location and "location" in text else
                   "mode" if action.mode else "weight")
            raise s.error(key, str(exc)) from None
        return created

    @staticmethod
    def _try_start(s: Section, agent: Any, action: ActionConfig) -> None:
        """A configured start that would be refused (body parts held) is a config error."""
        from mocapd.animation.action import ActionError, ActionStateError

        try:
            agent.start(action.name, weight=action.weight, duration=action.duration,
                        priority=action.priority, mode=action.mode, location=action.location,
                        root=action.root)
        except ActionStateError:
            pass  # a frame consumer not yet calibrated: it starts once calibrated
        except ActionError as exc:
            raise s.error("start", str(exc)) from None


def _fed_devices(params_s: Section, params: dict[str, Any], devices: list[str]) -> list[str]:
    """A frame consumer's ``devices`` parameter, checked against the configured devices
    (default: the only device, when there is one); written back into ``params``."""
    listed = params.get(DEVICES_PARAM)
    if listed is None:
        if len(devices) != 1:
            raise params_s.error(DEVICES_PARAM, "missing: name the devices feeding this "
                                                f"action (configured: {', '.join(devices)})"
                                 if devices else "missing: no [[devices]] configured")
        listed = [devices[0]]
    elif isinstance(listed, str):
        listed = [v.strip() for v in listed.split(",") if v.strip()]
    if not isinstance(listed, list) or not listed or not all(
            isinstance(v, str) for v in listed):
        raise params_s.error(DEVICES_PARAM, "must be an array of device names")
    for dev in listed:
        if dev not in devices:
            raise params_s.error(DEVICES_PARAM, f"no device called {dev!r} (configured: "
                                                f"{', '.join(devices) or 'none'})")
    params[DEVICES_PARAM] = listed
    return list(listed)


_PARAM_NAME = re.compile(r"parameter '([A-Za-z0-9_]+)'|parameter\(s\) ([A-Za-z0-9_]+)")


def param_named(text: str) -> str | None:
    """The parameter an action's error message is about ("parameter 'rate' must...")."""
    m = _PARAM_NAME.search(text)
    return (m.group(1) or m.group(2)) if m else None


def _serial_port_key(device: DeviceConfig) -> str | None:
    """What identifies a serial device's port (a device node's real path, or the URL)."""
    from mocapd.drivers import registry

    if registry.get_driver(device.model).transport_kind != "serial":
        return None
    port = device.link.get("port")
    if not isinstance(port, str) or not port:
        return None
    if "://" in port:
        return port
    return str(Path(port).expanduser().resolve())


def endpoint_problem(endpoint: str, curve_keys: Path | None) -> str:
    """Why ``endpoint`` cannot be bound ('' if it can): syntax, a port outside 1..65535,
    an IPv6 host without brackets, or off loopback without keys."""
    transport, sep, address = endpoint.partition("://")
    if not sep or transport not in ("tcp", "ipc", "inproc") or not address:
        return f"{endpoint!r} is not a ZeroMQ bind endpoint (tcp://HOST:PORT, ipc://PATH)"
    if transport == "tcp":
        host, colon, port = address.rpartition(":")
        if not colon or not host:
            return f"{endpoint!r}: expected tcp://HOST:PORT"
        if host.startswith("[") != host.endswith("]") or (":" in host
                                                          and not host.startswith("[")):
            return (f"{endpoint!r}: an IPv6 address goes in brackets "
                    "(tcp://[::1]:PORT)")
        if port not in ("*", "0"):  # both: any free port (0 as the OS spells it)
            problem = port_problem(port)
            if problem:
                return f"{endpoint!r}: {problem}"
    if not is_loopback_endpoint(endpoint) and curve_keys is None:
        return (f"binding {endpoint} (off loopback) needs CURVE keys: make them with "
                "'mocapd keys' and set [daemon] curve_keys")
    return ""


__all__ = [
    "DEFAULT_CONTROL",
    "DEFAULT_PUBLISH",
    "ActionConfig",
    "AgentConfig",
    "Config",
    "DaemonSettings",
    "DeviceConfig",
    "SkeletonConfig",
    "TomlError",
    "endpoint_problem",
    "load_config",
    "parse_config",
]
