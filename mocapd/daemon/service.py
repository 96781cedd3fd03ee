"""The daemon as an object: devices and agents built from a config, the loop in a thread.

::

    service = Service.from_config(load_config("rig.toml"))
    service.start()            # loop thread + device reader threads; returns when bound
    service.endpoints          # {"control": "tcp://127.0.0.1:7700", "publish": ...}
    service.call(lambda: service.agent("alice").start("breath"))   # on the loop thread
    service.stop()             # devices put to rest (driver shutdown), recordings closed

``run()`` does the same in the foreground and stops on SIGINT / SIGTERM. Agents and
sockets belong to the loop thread: touch an agent through :meth:`call` (or before
``start``), never directly from another thread while the service runs.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import zmq

from mocapd.animation.frame_consumer import FrameConsumer
from mocapd.daemon.config import (
    ActionConfig,
    AgentConfig,
    Config,
    DeviceConfig,
    endpoint_problem,
)
from mocapd.daemon.frames import FrameHandover
from mocapd.daemon.loop import DaemonLoop
from mocapd.daemon.runtime import AgentRuntime, PendingStart
from mocapd.daemon.signal_wakeup import SignalWakeup
from mocapd.os_thread_name import name_os_thread

log = logging.getLogger(__name__)


class ServiceError(RuntimeError):
    """The service could not start (a socket would not bind, a recording would not open)."""


# --------------------------------------------------------------------------- recording


class DeviceRecording:
    """Raw-traffic recording of one device, switchable at run time.

    ``wrap`` is the device's ``link_wrapper``: every link the device opens goes through a
    proxy that records into the current capture writer, if any. ``start`` and ``stop``
    swap the writer (one tuple assignment, atomic for the reader thread).
    """

    def __init__(self, config: DeviceConfig, transport: str, sensor_count: int) -> None:
        self.config = config
        self.transport = transport
        self.sensor_count = sensor_count
        self._state: tuple[int, Any, Path | None] = (0, None, None)
        #: a capture writer is set (a plain attribute: a direct reader of the link looks
        #: at it every read, and goes through the proxy while it is true)
        self.tapped = False

    @property
    def path(self) -> Path | None:
        return self._state[2]

    @property
    def writer(self) -> Any:
        return self._state[1]

    def start(self, path: Path, overwrite: bool = False) -> None:
        from mocapd.drivers.capture import CaptureHeader, CaptureWriter
        from mocapd.drivers.capture.can_log import CanCaptureWriter

        if self.path is not None:
            raise RuntimeError(f"device {self.config.name} is already recording to {self.path}")
        link = {k: v for k, v in self.config.link.items()
                if isinstance(v, str | int | float | bool) or v is None}
        header = CaptureHeader.new(self.config.model, self.transport, self.config.settings,
                                   sensor_count=self.sensor_count, link=link)
        writer_cls = CanCaptureWriter if self.transport == "can" else CaptureWriter
        writer = writer_cls(path, header, overwrite=overwrite)
        self.tapped = True  # before the writer: a read in between takes the proxy
        self._state = (self._state[0] + 1, writer, Path(path))
        log.info("device %s: recording raw traffic to %s", self.config.name, path)

    def stop(self) -> tuple[Path, Any]:
        """Stop recording; returns the path and the writer, which the caller closes."""
        generation, writer, path = self._state
        if writer is None or path is None:
            raise RuntimeError(f"device {self.config.name} is not recording")
        self._state = (generation + 1, None, None)
        self.tapped = False
        return path, writer

    def wrap(self, link: Any) -> Any:
        if getattr(link, "kind", None) == "serial":
            return _RecordableSerialLink(link, self)
        return _RecordableLink(link, self)


class _RecordableLink:
    """A link whose calls go through a recording wrapper while a recording runs."""

    def __init__(self, link: Any, recording: DeviceRecording) -> None:
        self._link = link
        self._recording = recording
        self._generation = -1
        self._target = link

    def _current(self) -> Any:
        generation, writer, _ = self._recording._state
        if generation != self._generation:
            from mocapd.drivers.capture.recorder import record_link

            self._target = self._link if writer is None else record_link(self._link, writer)
            self._generation = generation
        return self._target

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._current(), name)


class _RecordableSerialLink(_RecordableLink):
    """A serial link's recordable proxy with the per-frame calls made cheap: ``read``
    (the recording's generation looked at inline, not through ``__getattr__``) and
    ``received_ns``, copied here after each read (only a read changes a serial link's)
    so that a reader finds it without a call."""

    def __init__(self, link: Any, recording: DeviceRecording) -> None:
        super().__init__(link, recording)
        self._stamped = "received_ns" in getattr(link, "__dict__", ())

    def direct_read(self) -> tuple[Any, DeviceRecording] | None:
        """The serial link's ``direct_read`` with this proxy's recording as its tap (a
        direct reader reads through :meth:`read` while it records); None where the link
        has no direct read of its own, or a tap already."""
        inner = getattr(type(self._link), "direct_read", None)
        source = inner(self._link) if inner is not None else None
        if source is None or source[1] is not None:
            return None
        return source[0], self._recording

    def read(self, size: int, timeout: float) -> bytes:
        if self._recording._state[0] != self._generation:
            self._current()
        data: bytes = self._target.read(size, timeout)
        if self._stamped:
            self.received_ns = self._link.received_ns
        return data


# --------------------------------------------------------------------------- the service


class Service:
    """Devices, agents and the loop of one daemon (see the module docstring)."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.handover = FrameHandover(config.daemon.handover_depth)
        self.devices: dict[str, Any] = {}
        self.recordings: dict[str, DeviceRecording] = {}
        self.agents: dict[str, AgentRuntime] = {}
        self._server_keys = None
        self._authenticator: Any = None
        self._context: zmq.Context | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stopped = threading.Event()
        #: called once the loop ended (from its thread): wakes :meth:`run`'s wait
        self._on_stopped: Callable[[], None] | None = None
        self._error: BaseException | None = None
        self._stop_lock = threading.Lock()
        self.loop: DaemonLoop | None = None
        try:
            for agent_config in config.agents:
                self._build_agent(agent_config)
            for device_config in config.devices:
                self._build_device(device_config)
        except BaseException:
            self.handover.close()
            raise

    @classmethod
    def from_config(cls, config: Config) -> Service:
        return cls(config)

    # -- building ------------------------------------------------------------------------

    def _build_device(self, cfg: DeviceConfig) -> None:
        from mocapd.drivers import registry
        from mocapd.drivers.device import Device

        cls = registry.get_driver(cfg.model)
        driver = cls(cfg.name, cfg.settings)
        link = dict(cfg.link)
        if not link and callable(getattr(driver, "link_settings", None)):
            link = dict(driver.link_settings())
        recording = DeviceRecording(replace(cfg, link=link), cls.transport_kind,
                                    driver.sensor_count)
        self.recordings[cfg.name] = recording
        self.devices[cfg.name] = Device(
            driver, link, self.handover.put, watchdog_s=cfg.watchdog, backoff=cfg.backoff,
            on_state=lambda device, old, new, reason: self.handover.notify(),
            link_wrapper=recording.wrap, stream_host=self.handover,
        )

    def _build_agent(self, cfg: AgentConfig) -> AgentRuntime:
        from mocapd.animation.agent import Agent

        agent = Agent(cfg.name, cfg.skeleton.build())
        if cfg.floor is not None:
            agent.corrections.append(cfg.floor.build(agent.skeleton))
        rt = AgentRuntime(agent=agent, config=cfg)
        calibration = cfg.calibration
        for a in cfg.actions:
            action = agent.create_action(a.kind, a.name, **a.params)
            if isinstance(action, FrameConsumer):
                rt.consumers[a.name] = action
                for dev in action.devices:
                    rt.listeners.setdefault(dev, []).append(action)
                if action.needs_calibration and not action.calibrated \
                        and calibration is not None and calibration.exists():
                    try:
                        action.load_calibration(calibration)
                    except (ValueError, OSError) as exc:
                        log.error("agent %s: %s not applied to %s: %s", cfg.name,
                                  calibration, a.name, exc)
            if a.start:
                self._configured_start(rt, a, action)
        self.agents[cfg.name] = rt
        return rt

    @staticmethod
    def _configured_start(rt: AgentRuntime, a: ActionConfig, action: Any) -> None:
        if isinstance(action, FrameConsumer) and not action.calibrated:
            rt.pending_starts[a.name] = PendingStart(a.weight, a.duration, a.priority, a.mode,
                                                     a.location, a.root)
            log.info("agent %s: %s starts once it is calibrated (control op calibrate, "
                     "or a calibration file)", rt.name, a.name)
            return
        rt.agent.start(a.name, weight=a.weight, duration=a.duration, priority=a.priority,
                       mode=a.mode, location=a.location, root=a.root)

    def add_device(self, cfg: DeviceConfig) -> None:
        """Add a device before :meth:`start` (e.g. a simulator the demo just started)."""
        if self._thread is not None:
            raise RuntimeError("devices are added before start()")
        if cfg.name in self.devices:
            raise ValueError(f"a device called {cfg.name!r} exists")
        self.config.devices.append(cfg)
        self._build_device(cfg)

    def add_agent(self, cfg: AgentConfig) -> AgentRuntime:
        """Add an agent before :meth:`start`."""
        if self._thread is not None:
            raise RuntimeError("agents are added before start()")
        if cfg.name in self.agents:
            raise ValueError(f"an agent called {cfg.name!r} exists")
        self.config.agents.append(cfg)
        return self._build_agent(cfg)

    # -- access --------------------------------------------------------------------------

    def agent(self, name: str) -> Any:
        """The ``mocapd.animation.agent.Agent`` called ``name`` (use it on the loop thread only)."""
        return self.agents[name].agent

    def device(self, name: str) -> Any:
        """The ``mocapd.drivers.device.Device`` called ``name`` (thread-safe ``stats()``)."""
        return self.devices[name]

    @property
    def endpoints(self) -> dict[str, str]:
        """The bound control and publish endpoints (resolved when a port was ``*``)."""
        if self.loop is None:
            return {"control": self.config.daemon.control,
                    "publish": self.config.daemon.publish}
        return {"control": self.loop.control_endpoint, "publish": self.loop.publish_endpoint}

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def inject(self, frame: Any) -> None:
        """Hand a frame to the loop as if a device had read it (thread-safe)."""
        self.handover.put(frame)

    def call(self, fn: Callable[[], Any], timeout: float = 2.0) -> Any:
        """Run ``fn()`` on the loop thread and return its result (or raise its error)."""
        if not self.running:
            return fn()
        done = threading.Event()
        box: dict[str, Any] = {}

        def wrapped() -> None:
            try:
                box["result"] = fn()
            except BaseException as exc:
                box["error"] = exc
            finally:
                done.set()

        self.handover.call_soon(wrapped)
        if not done.wait(timeout):
            raise TimeoutError("the daemon loop did not run the call in time")
        if "error" in box:
            raise box["error"]
        return box.get("result")

    # -- life cycle ----------------------------------------------------------------------

    def _security(self) -> None:
        keys_dir = self.config.daemon.curve_keys
        for endpoint in (self.config.daemon.control, self.config.daemon.publish):
            problem = endpoint_problem(endpoint, keys_dir)
            if problem:
                raise ServiceError(problem)
        if keys_dir is None:
            return
        from mocapd.protocol.security import (
            AUTHORIZED_DIR,
            KeyFileError,
            load_server_keys,
            start_authenticator,
        )

        try:
            self._server_keys = load_server_keys(keys_dir)
            assert self._context is not None
            self._authenticator = start_authenticator(self._context,
                                                      Path(keys_dir) / AUTHORIZED_DIR)
        except KeyFileError as exc:
            raise ServiceError(str(exc)) from None

    def start(self, timeout: float = 5.0) -> Service:
        """Bind the sockets, start the loop thread, then the devices. Returns when serving."""
        if self._thread is not None:
            raise RuntimeError("service already started")
        if self.handover.closed:
            raise RuntimeError("a stopped service cannot start again: make a new one")
        self._context = zmq.Context()
        if any("://[" in ep for ep in (self.config.daemon.control, self.config.daemon.publish)):
            # tcp://[::1]:PORT: ZeroMQ binds IPv6 only when its sockets are told so (a
            # context default, for the sockets the loop makes).
            self._context.setsockopt(zmq.IPV6, 1)
        try:
            self._security()
            self._start_configured_recordings()
        except BaseException:
            self._close_context()
            self.handover.close()
            raise
        self.loop = DaemonLoop(self.config, self.agents, self.devices, self.handover,
                               server_keys=self._server_keys, recordings=self.recordings)
        self._thread = threading.Thread(target=self._run_loop, name="mocapd-loop", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            error = self._error
            self._thread.join(2.0)
            self._thread = None
            self._close_recordings()
            self._close_context()
            self.handover.close()
            raise ServiceError(f"the daemon could not start: {error}") from error
        for device in self.devices.values():
            device.start()
        log.info("mocapd serving: control %s, publish %s (%d devices, %d agents)",
                 self.loop.control_endpoint, self.loop.publish_endpoint, len(self.devices),
                 len(self.agents))
        return self

    def _start_configured_recordings(self) -> None:
        for cfg in self.config.devices:
            if cfg.record is None:
                continue
            try:
                self.recordings[cfg.name].start(cfg.record)
            except FileExistsError:
                self._close_recordings()
                raise ServiceError(f"device {cfg.name}: recording {cfg.record} exists "
                                   "(move it away or choose another path)") from None
            except (OSError, ValueError) as exc:
                self._close_recordings()
                raise ServiceError(f"device {cfg.name}: cannot record to {cfg.record}: "
                                   f"{exc}") from None

    def _run_loop(self) -> None:
        assert self.loop is not None and self._context is not None
        name_os_thread("mocapd-loop")  # (top -H and ps -L show it by that name)
        try:
            self.loop.bind(self._context)
        except zmq.ZMQError as exc:
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            self.loop.run()
        except Exception as exc:
            self._error = exc
            log.exception("the daemon loop failed")
        finally:
            self.loop.close()
            self._stopped.set()
            on_stopped = self._on_stopped
            if on_stopped is not None:
                on_stopped()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the devices (drivers' shutdown), the loop, close recordings and sockets.

        Idempotent; safe to call from a signal handler's thread or any other.
        """
        with self._stop_lock:
            if self._thread is None:
                self._close_context()
                self.handover.close()
                return
            stoppers = [threading.Thread(target=d.stop, args=(timeout,), daemon=True)
                        for d in self.devices.values()]
            for t in stoppers:
                t.start()
            for t in stoppers:
                t.join(timeout + 1.5)
            self.handover.request_stop()
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.error("the daemon loop did not stop within %.1f s", timeout)
            self._thread = None
            self._close_recordings()
            self.handover.close()
            self._close_context()
            log.info("mocapd stopped")

    def _close_recordings(self) -> None:
        for rec in self.recordings.values():
            if rec.path is not None:
                _, writer = rec.stop()
                try:
                    writer.close()
                except OSError as exc:
                    log.error("recording not closed cleanly: %s", exc)

    def _close_context(self) -> None:
        if self._authenticator is not None:
            self._authenticator.stop()
            self._authenticator = None
        if self._context is not None:
            self._context.term()
            self._context = None

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the loop ends (True) or ``timeout`` passes."""
        return self._stopped.wait(timeout)

    @property
    def failed(self) -> BaseException | None:
        """The error that ended the loop, if it ended by failing."""
        return self._error

    def run(self, on_ready: Callable[[Service], None] | None = None) -> int:
        """Serve in the foreground until SIGINT or SIGTERM; returns the exit code: 0 when
        stopped by a signal, 1 when the loop failed. ``on_ready(service)`` is called once
        the sockets are bound and the devices started."""
        stop = threading.Event()
        previous = {}
        main = threading.current_thread() is threading.main_thread()
        with contextlib.ExitStack() as scope:
            if main:
                # The thread sleeps on the signals' wake-up descriptor, woken by a signal
                # (then its handler has run) or by the loop's end: no wake-ups of its own.
                wakeup = scope.enter_context(SignalWakeup())
                self._on_stopped = wakeup.wake
                scope.callback(setattr, self, "_on_stopped", None)
                for sig in (signal.SIGINT, signal.SIGTERM):
                    previous[sig] = signal.signal(sig, lambda signum, frame: stop.set())
            try:
                self.start()
                if on_ready is not None:
                    on_ready(self)
                while not stop.is_set() and not self._stopped.is_set():
                    if main:
                        wakeup.wait()
                    else:  # no signal handler here: the loop's end alone ends it
                        self._stopped.wait()
            finally:
                self.stop()
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
        return 1 if self._error is not None else 0

    def __enter__(self) -> Service:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


__all__ = ["DeviceRecording", "Service", "ServiceError"]
