"""The embedded demo: a simulated 12-sensor tracker through the real daemon, no hardware.

:class:`Demo` sets up, in one process:

1. a virtual performer (:mod:`mocapd.simulators.performer`) doing the studio warm-up of
   :func:`mocapd.evaluation.motions.warm_up` in a loop, which starts with the performer
   standing still in the reference posture; twelve sensors strapped on the segments of
   the ``default-12`` placement at arbitrary angles;
2. the device family's simulator(s) reading it (:func:`mocapd.evaluation.rigs.start_rig`): by
   default a Flock of Birds with 12 birds on one pseudo-terminal; also three FASTRAKs
   of four stations, a 12-station LIBERTY, or 12 Xsens MTi on a CAN bus behind an
   SLCAN adapter (orientation only);
3. the daemon :class:`~mocapd.daemon.service.Service` with those devices (the real
   drivers on the simulators' ports) and one humanoid agent, ``performer``, whose
   actions are live mocap (starts once calibrated), breathing (added on top) and a
   keyframe clip on the arms (created, not started);
4. the schedule, through the daemon's control socket as any client would do it: once the
   device streams the performer is released, ``calibrate`` is requested during the still
   start, and the keyframe clip is started on the arms with a higher priority than the
   live mocap (a takeover with a transition, ``docs/blending.md``) at the chosen time,
   and stopped again later (the live mocap regains the arms).

Instead of the performer, the device can be a serial capture replayed on a pty at its
recorded pace (:class:`~mocapd.simulators.replay.SerialReplayDevice`), anchored to what
the live driver sends: a file, or a capture bundled in ``mocapd/data/captures`` (picked
by default when the family has one, as the Flock of Birds does). Its header gives the
model and driver settings; the demo assumes the capture was made like its own runs
(transmitter pose, ``default-12`` sensor order, a still start), which
``DemoOptions.save_capture`` records (the daemon's device recording).

The daemon publishes on the default endpoints, or on free loopback ports when those are
taken (``Demo.used_free_ports``). ``mocapd demo`` prints its live line from a subscriber.
"""

from __future__ import annotations

import logging
import socket
import tempfile
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ARM_PARTS", "DEMO_AGENT", "DEMO_FAMILIES", "Demo", "DemoEvent", "DemoOptions",
           "port_free"]

log = logging.getLogger(__name__)

DEMO_AGENT = "performer"
#: Simulated device families with a 12-sensor rig (``mocapd.evaluation.rigs``).
DEMO_FAMILIES = ("flock", "fastrak", "liberty", "xsens-can")
PLACEMENT = "default-12"
LIVE_ACTION = "live"
BREATH_ACTION = "breath"
KEYFRAME_ACTION = "arms"
#: Body parts the keyframe clip takes over.
ARM_PARTS = ("L_U_ARM", "R_U_ARM", "L_L_ARM", "R_L_ARM", "L_FIST", "R_FIST")
#: Where the demo's transmitter hangs (behind and above the performer, Z down, X forward),
#: as the ground-truth evaluation places it.
TRANSMITTER_ORIGIN = (0.0, 2.0, -0.8)
TRANSMITTER_AXES = ("+z", "-x", "-y")


@dataclass
class DemoOptions:
    """What the demo runs.

    ``keyframe_at``: seconds after the performer's release at which the clip takes over
    the arms (at the earliest once live mocap runs; None: never); ``keyframe_for``:
    seconds it plays before it is stopped (None: until the end); ``keyframe_every``:
    period of the on/off cycle (None: once).
    """

    device: str = "flock"
    keyframe: bool = True
    clip: str = "wave"
    control: str = "tcp://127.0.0.1:7700"
    publish: str = "tcp://127.0.0.1:7701"
    motion_seconds: float = 20.0
    still_seconds: float = 3.0
    keyframe_at: float | None = 10.0
    keyframe_for: float | None = 8.0
    keyframe_every: float | None = 20.0
    keyframe_priority: int = 1
    transition_s: float = 1.0
    seed: int = 3
    start_timeout_s: float = 30.0
    #: a serial capture to replay instead of the performer ("" = the performer even if a
    #: capture of the family is bundled; None = a bundled capture if there is one)
    capture: str | None = None
    #: record the simulated device's raw traffic here (performer runs only)
    save_capture: Path | None = None


def port_free(endpoint: str) -> bool:
    """Whether a ``tcp://host:port`` endpoint can be bound now (other transports: True)."""
    transport, sep, address = endpoint.partition("://")
    if transport != "tcp" or not sep:
        return True
    host, _, port = address.rpartition(":")
    if not port.isdigit() or int(port) == 0:
        return True
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host.strip("[]") or "127.0.0.1", int(port)))
        except OSError:
            return False
    return True


def _free_endpoint(endpoint: str) -> str:
    """The same host with the port ZeroMQ will choose."""
    transport, _, address = endpoint.partition("://")
    host = address.rpartition(":")[0] or "127.0.0.1"
    return f"{transport}://{host}:0"


def bundled_captures(family: str | None = None) -> list[str]:
    """Names of the captures shipped in ``mocapd/data/captures`` (of ``family``)."""
    folder = resources.files("mocapd.data") / "captures"
    if not folder.is_dir():
        return []
    names = sorted(r.name for r in folder.iterdir()
                   if r.name.endswith((".mcr", ".mcr.gz")))
    return [n for n in names if family is None or n.startswith(f"{family}-")
            or n.split(".", 1)[0] == family]


def resolve_capture(capture: str) -> Path:
    """The file of ``capture``: an existing path or a bundled capture's name."""
    path = Path(capture)
    if path.is_file():
        return path
    resource = resources.files("mocapd.data") / "captures" / capture
    if resource.is_file():
        with resources.as_file(resource) as real:
            return Path(real)
    shipped = ", ".join(bundled_captures()) or "none"
    raise ValueError(f"no capture {capture!r} (bundled captures: {shipped})")


@dataclass
class _ReplayDevice:
    """The one device of a replayed capture, as the demo's config needs it."""

    name: str
    model: str
    settings: dict[str, Any]
    link: dict[str, Any]
    sensors: list[int]


@dataclass
class _ReplayRig:
    """A capture served on a pty by :class:`~mocapd.simulators.replay.SerialReplayDevice`."""

    family: str
    devices: list[_ReplayDevice]
    server: Any
    replay: Any
    path: Path
    duration_s: float
    has_position: bool = True

    def stop(self) -> None:
        self.server.stop()


def _start_replay(path: Path, loop: bool = False) -> _ReplayRig:
    from mocapd.simulators.pty_server import PtySerialServer
    from mocapd.simulators.replay import SerialReplayDevice

    try:
        from mocapd.drivers.capture.format import CaptureError, open_capture

        reader = open_capture(path)
        header = reader.header
        duration_s = max((r.t_ns for r in reader), default=0) / 1e9
    except (CaptureError, OSError) as exc:
        raise ValueError(f"{path}: not a readable capture ({exc})") from None
    if header.transport != "serial":
        raise ValueError(f"{path}: a {header.transport} capture; the demo replays serial ones")
    link = header.extra.get("link") if isinstance(header.extra.get("link"), dict) else {}
    baudrate = int(link.get("baudrate") or header.settings.get("baudrate") or 115200)
    # A bundled capture loops (it ends where it begins, the performer back in the
    # reference posture), so the embedded demo runs until Ctrl-C or --seconds; a capture
    # given by the user is served exactly once.
    splice = None
    if header.device_model == "flock":
        from mocapd.simulators.flock import stream_splice as splice
    replay = SerialReplayDevice(path, baudrate=baudrate, loop=loop, splice=splice)
    server = PtySerialServer(replay, link_name="ttyREPLAY").start()
    count = int(header.sensor_count or 12)
    device = _ReplayDevice(header.device_model, header.device_model, dict(header.settings),
                           {"port": server.path, "baudrate": baudrate}, list(range(count)))
    return _ReplayRig(header.device_model, [device], server, replay, path, duration_s)


@dataclass
class DemoEvent:
    """Something the demo's schedule did (for the log and the summary)."""

    t: float
    what: str
    detail: dict[str, Any] = field(default_factory=dict)


class Demo:
    """The running demo (see the module docstring). ``start()`` then ``step()`` regularly,
    ``stop()`` at the end; or use it as a context manager."""

    def __init__(self, options: DemoOptions | None = None) -> None:
        self.options = options or DemoOptions()
        self.rig: Any = None
        self.service: Any = None
        self.control: Any = None
        self.used_free_ports = False
        self.events: list[DemoEvent] = []
        self.calibrated_at: float | None = None
        self.released_at: float | None = None
        self._calibrate_requested = False
        self._calibrate_at: float | None = None
        self._keyframe_on = False
        self._keyframe_next: float | None = None
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        #: the replayed capture's device (None: the virtual performer)
        self.replay: Any = None

    # ------------------------------------------------------------------ set-up

    def _performer(self) -> Any:
        from mocapd.evaluation.motions import warm_up
        from mocapd.evaluation.segment_poses import segment_poses
        from mocapd.mocap.placement import load_profile
        from mocapd.models.humanoid import build_humanoid
        from mocapd.rotations import rotvec_to_quat
        from mocapd.simulators.performer import SensorMount, VirtualPerformer, z_down_transmitter
        from mocapd.simulators.source import TrackSource

        o = self.options
        skeleton = build_humanoid()
        times, dof, gm = warm_up(skeleton, seconds=o.motion_seconds, still=o.still_seconds)
        profile = load_profile(PLACEMENT)
        seg_pos, seg_quat = segment_poses(skeleton, dof, gm, profile.segments)
        track = TrackSource(times, seg_pos, seg_quat, loop=True)
        rng = np.random.default_rng(o.seed)
        mounts = [SensorMount(i, rotvec_to_quat(rng.normal(0.0, 0.8, 3)),
                              rng.uniform(-0.05, 0.05, 3))
                  for i in range(len(profile.segments))]
        p_wt, q_wt = z_down_transmitter(TRANSMITTER_ORIGIN)
        return VirtualPerformer(track, mounts, transmitter_position=p_wt,
                                transmitter_orientation=q_wt, seed=o.seed)

    def _config(self, control: str, publish: str) -> Any:
        from mocapd.daemon.config import (
            ActionConfig,
            AgentConfig,
            Config,
            DaemonSettings,
            DeviceConfig,
        )

        o = self.options
        record = o.save_capture if self.replay is None else None
        if record is not None and len(self.rig.devices) != 1:
            raise ValueError(f"--save-capture records one device; the {o.device} rig has "
                             f"{len(self.rig.devices)}")
        devices = [DeviceConfig(name=d.name, model=d.model, link=dict(d.link),
                                settings=dict(d.settings), watchdog=3.0, record=record)
                   for d in self.rig.devices]
        live: dict[str, Any] = {"devices": [d.name for d in devices],
                                "placement": self._placement(),
                                "tracker_axes": list(TRANSMITTER_AXES),
                                "tracker_origin": list(TRANSMITTER_ORIGIN)}
        if not self.rig.has_position:
            live["drive_location"] = False
        actions = [
            ActionConfig(kind="live-mocap", name=LIVE_ACTION, start=True, duration=0.5,
                         params=live),
            ActionConfig(kind="breathing", name=BREATH_ACTION, start=True, mode="added",
                         duration=1.0, params={"rate": 0.25}),
        ]
        if o.keyframe:
            actions.append(ActionConfig(
                kind="keyframe", name=KEYFRAME_ACTION, start=False,
                params={"clip": o.clip, "body_parts": list(ARM_PARTS), "loop": True}))
        return Config(daemon=DaemonSettings(control=control, publish=publish),
                      devices=devices, agents=[AgentConfig(name=DEMO_AGENT, actions=actions)],
                      source="<mocapd demo>")

    def _placement(self) -> str:
        """The placement: the shipped one for a single device, else a file binding each
        sensor of it to the rig device (and index) that carries it."""
        from mocapd.mocap.placement import load_profile

        if len(self.rig.devices) == 1:
            return PLACEMENT
        owner = {sensor: (d.name, k) for d in self.rig.devices
                 for k, sensor in enumerate(d.sensors)}
        lines = [f'name = "{PLACEMENT}-{self.rig.family}"']
        for i, s in enumerate(load_profile(PLACEMENT).sensors):
            device, index = owner[i]
            lines += ["[[sensor]]", f'device = "{device}"', f"index = {index}",
                      f'segment = "{s.segment}"']
        self._tmp = tempfile.TemporaryDirectory(prefix="mocapd-demo-")
        path = Path(self._tmp.name) / "placement.toml"
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        return str(path)

    def start(self) -> Demo:
        """Start the rig and the daemon, wait for the device to stream, release the
        performer. Raises RuntimeError (device never streamed) or ServiceError."""
        from mocapd.daemon.service import Service, ServiceError
        from mocapd.drivers.device import DeviceState
        from mocapd.evaluation.rigs import start_rig
        from mocapd.protocol import ControlClient

        o = self.options
        if o.device not in DEMO_FAMILIES and not o.capture:
            raise ValueError(f"no 12-sensor demo rig for {o.device!r}; one of "
                             f"{', '.join(DEMO_FAMILIES)}")
        capture = o.capture
        bundled_default = capture is None
        if capture is None:
            # One capture per family only: a rig of several units (three Fastraks) is
            # several captures, which the demo does not replay together.
            bundled = bundled_captures(o.device)
            capture = bundled[0] if len(bundled) == 1 else ""
        if capture:
            self.rig = _start_replay(resolve_capture(capture), loop=bundled_default)
            self.replay = self.rig.replay
        else:
            self.rig = start_rig(o.device, self._performer())
        try:
            control, publish = o.control, o.publish
            if not (port_free(control) and port_free(publish)):
                control, publish = _free_endpoint(control), _free_endpoint(publish)
                self.used_free_ports = True
            try:
                self.service = Service(self._config(control, publish)).start()
            except ServiceError:
                if self.used_free_ports:
                    raise
                log.info("default endpoints taken; using free ports")
                self.used_free_ports = True
                self.service = Service(self._config(_free_endpoint(control),
                                                    _free_endpoint(publish))).start()
            self.control = ControlClient(self.service.endpoints["control"])
            for name in self.service.devices:
                device = self.service.device(name)
                if not device.wait_for_state(DeviceState.STREAMING, o.start_timeout_s):
                    raise RuntimeError(f"device {name} did not stream within "
                                       f"{o.start_timeout_s:g} s ({device.stats().state}: "
                                       f"{device.stats().last_error or device.stats().reason})")
        except BaseException:
            self.stop()
            raise
        self.released_at = time.monotonic()
        self._calibrate_at = self.released_at + 0.2
        if self.replay is None:
            self.rig.clock.arm()
            self._event("performer released (standing still in the reference posture)")
        else:
            self._event(f"replaying {self.rig.path.name} ({self.rig.duration_s:.1f} s)")
            if o.keyframe_at is not None:  # the takeover must happen within the capture
                o.keyframe_at = min(o.keyframe_at, 0.5 * self.rig.duration_s)
        return self

    @property
    def finished(self) -> bool:
        """Every device byte of a replayed capture has been served (a performer never
        finishes). The driver's closing commands, recorded at the end, never come."""
        return self.replay is not None and self.replay.remaining_bytes == 0

    @property
    def endpoints(self) -> dict[str, str]:
        """The daemon's bound control and publish endpoints."""
        return self.service.endpoints

    # ------------------------------------------------------------------ schedule

    def _event(self, what: str, **detail: Any) -> None:
        t0 = self.released_at or time.monotonic()
        self.events.append(DemoEvent(round(time.monotonic() - t0, 3), what, detail))
        log.info("demo: %s %s", what, detail or "")

    def step(self, now: float | None = None) -> list[DemoEvent]:
        """Run what is due in the schedule; returns the new events."""
        from mocapd.protocol import ControlError, ControlTimeout, ProtocolError

        now = time.monotonic() if now is None else now
        before = len(self.events)
        o = self.options
        try:
            if self.calibrated_at is None and self._calibrate_at is not None \
                    and now >= self._calibrate_at:
                # If this one fails, ask again at the next still start of the looped motion.
                self._calibrate_at += o.still_seconds + o.motion_seconds
                reply = self.control.calibrate(DEMO_AGENT)
                self._calibrate_requested = True
                self._event("calibration requested", window_s=reply.get("window_s"))
            if self._calibrate_requested and self.calibrated_at is None \
                    and self._live_running():
                self.calibrated_at = now
                self._event("calibrated: live mocap running")
                if o.keyframe and o.keyframe_at is not None:
                    self._keyframe_next = max(now, (self.released_at or now) + o.keyframe_at)
            if self._keyframe_next is not None and now >= self._keyframe_next:
                self._toggle_keyframe(now)
        except (ControlError, ControlTimeout, ProtocolError) as exc:
            self._event("control request failed", error=str(exc))
        return self.events[before:]

    def _live_running(self) -> bool:
        status = self.control.status()
        for agent in status.agents:
            if agent.name == DEMO_AGENT:
                return any(a.name == LIVE_ACTION and a.state in ("starting", "active")
                           for a in agent.actions)
        return False

    def _toggle_keyframe(self, now: float) -> None:
        o = self.options
        self._keyframe_next = now + 1.0  # if the request fails, try again in a second
        if not self._keyframe_on:
            self.control.start_action(DEMO_AGENT, KEYFRAME_ACTION, weight=1.0,
                                      duration=o.transition_s, priority=o.keyframe_priority)
            self._keyframe_on = True
            self._event("keyframe takes over the arms", clip=o.clip,
                        priority=o.keyframe_priority, transition_s=o.transition_s)
            self._keyframe_next = None if o.keyframe_for is None else now + o.keyframe_for
        else:
            self.control.stop_action(DEMO_AGENT, KEYFRAME_ACTION, duration=o.transition_s)
            self._keyframe_on = False
            self._event("keyframe stopped: live mocap regains the arms")
            self._keyframe_next = (None if o.keyframe_every is None or o.keyframe_for is None
                                   else now + max(o.keyframe_every - o.keyframe_for, 0.0))

    # ------------------------------------------------------------------ end

    def stop(self) -> None:
        """Stop the daemon (devices put to rest) and the simulators. Idempotent."""
        if self.control is not None:
            self.control.close()
            self.control = None
        if self.service is not None:
            self.service.stop()
            self.service = None
        if self.rig is not None:
            self.rig.stop()
            self.rig = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> Demo:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
