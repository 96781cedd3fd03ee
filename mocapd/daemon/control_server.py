"""The control socket: a ROUTER that answers every op of ``mocapd.protocol.control``.

Requests are read without blocking and answered in the loop thread, between two
publications, so publishing continues while clients talk to the daemon (the loop answers
at most a bounded number per iteration). Every request is parsed and validated against
the shared op table (``parse_request``, the contract of ``handle_request``, with the
failures counted by code in ``errors``): a malformed, unknown or oversized request gets a
structured error reply and changes nothing. Errors of the animation layer map to error
codes: a bad action parameter is ``bad_argument`` (field ``params``, or ``kind``), a
start refused for body parts held by another action ``conflict``, a request that does
not fit an action's life-cycle state ``conflict``, an unknown agent, action, device or
recording ``not_found``, a file that cannot be written ``failed``.

Frames: ``[identity, b"", request]`` from REQ and ``ControlClient`` (DEALER) alike;
``[identity, request]`` (a DEALER without the empty delimiter) is answered the same way.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import msgpack
import zmq

from mocapd.animation import plugins
from mocapd.animation.attachment import AttachmentError
from mocapd.animation.frame_consumer import is_frame_consumer
from mocapd.daemon.config import param_named
from mocapd.protocol.control import (
    MAX_REQUEST_SIZE,
    ControlError,
    ErrorCode,
    error_reply,
    make_error,
    make_reply,
    parse_request,
)

if TYPE_CHECKING:
    from mocapd.daemon.config import DaemonSettings
    from mocapd.daemon.publisher import Publisher
    from mocapd.daemon.runtime import AgentRuntime
    from mocapd.protocol.schema import ActionStatus, DeviceStatus, StatusMessage

log = logging.getLogger(__name__)

#: ZeroMQ drops (disconnects) a peer sending more than this; below it, requests over
#: MAX_REQUEST_SIZE get a ``too_large`` reply.
MAX_MESSAGE_SIZE = 16 * MAX_REQUEST_SIZE
#: seconds a stopped device recording stays open for the reader thread's last write
RECORDING_CLOSE_DELAY = 0.25


class LoopAccess(Protocol):
    """What the control server needs of the loop that runs it (``DaemonLoop`` has it)."""

    agents: dict[str, AgentRuntime]
    devices: dict[str, Any]
    scene: Any
    settings: DaemonSettings
    recordings: Any
    publisher: Publisher | None

    def action_status(self, action: Any, weight: float) -> ActionStatus: ...
    def device_statuses(self) -> list[DeviceStatus]: ...
    def mark_status_dirty(self) -> None: ...
    def call_later(self, delay: float, fn: Callable[[], None]) -> None: ...
    def call_soon(self, fn: Callable[[], None]) -> None: ...
    def publish_skeleton(self, name: str) -> dict[str, Any]: ...
    def status_message(self) -> StatusMessage: ...
    def status_extras(self) -> dict[str, Any]: ...


class ControlServer:
    """The ROUTER socket and the op handlers, run by the loop thread."""

    def __init__(self, socket: zmq.Socket, loop: LoopAccess) -> None:
        self.socket = socket
        self.loop = loop
        self.requests = 0
        self.unaddressable = 0
        #: failed requests by error code
        self.errors: Counter[str] = Counter()
        self._raw = b""
        self._handlers = {
            "list_devices": self.list_devices,
            "list_agents": self.list_agents,
            "list_actions": self.list_actions,
            "start_action": self.start_action,
            "attach": self.attach,
            "detach": self.detach,
            "set_floor": self.set_floor,
            "stop_action": self.stop_action,
            "modify_action": self.modify_action,
            "calibrate": self.calibrate,
            "get_skeleton": self.get_skeleton,
            "start_recording": self.start_recording,
            "stop_recording": self.stop_recording,
            "status": self.status,
        }

    @classmethod
    def bind(cls, context: zmq.Context, endpoint: str, loop: LoopAccess,
             curve: Any = None) -> ControlServer:
        from mocapd.protocol.security import configure_server

        sock = context.socket(zmq.ROUTER)
        sock.linger = 0
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_SIZE)
        sock.setsockopt(zmq.ROUTER_MANDATORY, 0)
        sock.sndhwm = 1000
        if curve is not None:
            configure_server(sock, curve)
        try:
            sock.bind(endpoint)
        except zmq.ZMQError:
            sock.close(linger=0)
            raise
        return cls(sock, loop)

    def close(self) -> None:
        self.socket.close(linger=0)

    # -- serving -------------------------------------------------------------------------

    def serve(self, limit: int) -> int:
        """Answer up to ``limit`` waiting requests without blocking; returns how many."""
        served = 0
        while served < limit:
            try:
                parts = self.socket.recv_multipart(zmq.NOBLOCK, copy=True)
            except zmq.Again:
                break
            served += 1
            if len(parts) < 2:
                self.unaddressable += 1  # no identity frame: nobody to answer
                continue
            envelope, raw = parts[:-1], parts[-1]
            if len(envelope) == 1:
                envelope = [envelope[0], b""]
            self._raw = raw
            reply = self._reply(raw)
            self.requests += 1
            try:
                self.socket.send_multipart([*envelope, reply], zmq.NOBLOCK)
            except zmq.ZMQError as exc:
                log.info("control reply not sent: %s", exc)
        return served

    def _reply(self, raw: bytes) -> bytes:
        """The reply frame: ``handle_request``'s contract, with the failures counted."""
        try:
            request = parse_request(raw)
        except ControlError as exc:
            self.errors[exc.code] += 1
            log.info("refused control request: %s", exc)
            return error_reply(exc)
        try:
            return make_reply(request.id, self._handlers[request.op](**request.args))
        except ControlError as exc:
            exc.request_id = request.id
            self.errors[exc.code] += 1
            log.info("control %s failed: %s", request.op, exc)
            return error_reply(exc)
        except Exception as exc:  # a bug: answered, logged with its traceback, counted
            self.errors[ErrorCode.INTERNAL.value] += 1
            log.exception("control op %s failed", request.op)
            return make_error(request.id, ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}")

    def _given(self, key: str) -> bool:
        """Whether the request being handled gave ``key`` itself (not a default)."""
        try:
            data = msgpack.unpackb(self._raw, raw=False, strict_map_key=False)
        except (ValueError, TypeError, OverflowError):
            return False
        return isinstance(data, dict) and data.get(key) is not None

    # -- helpers -------------------------------------------------------------------------

    def _agent(self, name: str) -> AgentRuntime:
        rt = self.loop.agents.get(name)
        if rt is None:
            raise ControlError(ErrorCode.NOT_FOUND, f"no agent {name!r} (agents: "
                                                    f"{', '.join(self.loop.agents) or 'none'})")
        return rt

    def _action(self, rt: AgentRuntime, name: str) -> Any:
        action = rt.agent.actions.get(name)
        if action is None:
            raise ControlError(ErrorCode.NOT_FOUND, f"agent {rt.name!r} has no action "
                                                    f"{name!r} (actions: "
                                                    f"{', '.join(rt.agent.actions) or 'none'})")
        return action

    def _action_entry(self, rt: AgentRuntime, action: Any) -> dict[str, Any]:
        weight = rt.agent.effective_weights().get(action.name, 0.0)
        entry = self.loop.action_status(action, weight).to_payload("action")
        entry["desired_weight"] = float(action.weight)
        entry["parts"] = sorted(action.conflict_parts)
        return entry

    @staticmethod
    def _translate(exc: Exception) -> ControlError:
        from mocapd.animation.action import (
            ActionConflictError,
            ActionParameterError,
            ActionStateError,
        )
        from mocapd.animation.plugins import UnknownActionKind

        if isinstance(exc, UnknownActionKind):
            return ControlError(ErrorCode.BAD_ARGUMENT, f"kind: {exc}", field="kind")
        if isinstance(exc, ActionConflictError):
            return ControlError(ErrorCode.CONFLICT, str(exc))
        if isinstance(exc, ActionStateError):
            return ControlError(ErrorCode.CONFLICT, str(exc))
        if isinstance(exc, ActionParameterError):
            param = param_named(str(exc))
            name = f"params.{param}" if param else "params"
            return ControlError(ErrorCode.BAD_ARGUMENT, f"{name}: {exc}", field=name)
        return ControlError(ErrorCode.FAILED, f"{type(exc).__name__}: {exc}")

    # -- ops -----------------------------------------------------------------------------

    def list_devices(self) -> list[dict[str, Any]]:
        return [d.to_payload(f"devices[{i}]")
                for i, d in enumerate(self.loop.device_statuses())]

    def list_agents(self) -> list[dict[str, Any]]:
        out = []
        for rt in self.loop.agents.values():
            out.append({
                "name": rt.name,
                "skeleton_version": int(rt.agent.skeleton.version),
                "skeleton_name": str(rt.agent.skeleton.name),
                "n_dof": int(rt.agent.skeleton.n_dof),
                "actions": [self._action_entry(rt, a) for a in rt.agent.actions.values()],
            })
        return out

    def list_actions(self, agent: str | None) -> dict[str, Any]:

        actions: list[dict[str, Any]] = []
        if agent is not None:
            rt = self._agent(agent)
            actions = [self._action_entry(rt, a) for a in rt.agent.actions.values()]
        kinds = []
        for kind, info in sorted(plugins.describe_actions().items()):
            kinds.append({
                "kind": kind,
                "description": info.get("doc", ""),
                "mode": info.get("default_mode", "blended"),
                "modes": info.get("modes", []),
                "parameters": [
                    {"name": p["name"], "type": p["type"], "default": p.get("default"),
                     "min": p.get("min"), "max": p.get("max"),
                     "description": p.get("doc", ""), "unit": p.get("unit", ""),
                     "runtime": p.get("runtime", True)}
                    for p in info.get("params", [])
                ],
            })
        return {"actions": actions, "kinds": kinds}

    def start_action(self, agent: str, action: str, kind: str | None, params: dict[str, Any],
                     weight: float, duration: float, priority: int, mode: str,
                     location: str | None = None, root: str | None = None,
                     after: str | None = None, buffer: str | None = None
                     ) -> dict[str, Any]:
        rt = self._agent(agent)
        if after is not None:
            return self._start_after(rt, action, after, weight, duration, buffer or "auto")
        if buffer is not None:
            raise ControlError(ErrorCode.BAD_ARGUMENT, "buffer: a buffer goes between two "
                               "actions: name the one this start follows with 'after'",
                               field="buffer")
        existing = rt.agent.actions.get(action)
        created = None
        restore: dict[str, Any] = {}
        # The op table's default mode is "blended"; an action that only mixes in another
        # mode (breathing is "added") starts in its own default unless a mode was asked.
        explicit_mode: str | None = mode if self._given("mode") else None
        try:
            if existing is None:
                if kind is None:
                    raise ControlError(
                        ErrorCode.NOT_FOUND,
                        f"agent {agent!r} has no action {action!r}; give kind to create it")
                if is_frame_consumer(plugins.action_class(kind)):
                    raise ControlError(ErrorCode.BAD_ARGUMENT,
                                       f"kind: {kind} actions read device frames; they are "
                                       "configured in the daemon's config with their devices",
                                       field="kind")
                created = rt.agent.create_action(kind, action, **params)
                existing = created
            else:
                if kind is not None and kind != existing.kind:
                    raise ControlError(
                        ErrorCode.BAD_ARGUMENT,
                        f"kind: action {action!r} exists and is a {existing.kind}, not {kind}",
                        field="kind")
                if params:
                    existing.check_start(weight, duration, priority, explicit_mode)
                    before = dict(getattr(existing, "params", {}))
                    existing.set_params(**params)
                    restore = {k: before[k] for k in params if k in before}
            rt.agent.start(action, weight=weight, duration=duration, priority=priority,
                           mode=explicit_mode, location=location, root=root)
        except Exception as exc:
            self._undo(rt, created, existing, restore)
            if isinstance(exc, ControlError):
                raise
            raise self._translate(exc) from None
        rt.pending_starts.pop(action, None)
        self.loop.mark_status_dirty()
        return self._action_entry(rt, existing)

    def _start_after(self, rt: AgentRuntime, action: str, after: str, weight: float,
                     duration: float, strategy: str) -> dict[str, Any]:
        """Stop ``after`` and start ``action`` in sequence with a buffer if needed. The
        collision check takes a tenth of a second or so: it runs beside the loop, on
        copies of the two actions, and the loop starts the sequence when it is ready."""
        from mocapd.animation.buffer import Sequencer, clone_action, plan_buffer

        first, second = self._action(rt, after), self._action(rt, action)
        if not first.running or first.activated_at is None:
            raise ControlError(ErrorCode.CONFLICT, f"action {after!r} is not running: there "
                               f"is nothing for {action!r} to follow", field="after")
        try:
            copies = clone_action(first), clone_action(second)
        except Exception as exc:
            raise self._translate(exc) from None
        switch = (rt.agent.time or 0.0) - first.activated_at
        skeleton, loop = rt.agent.skeleton, self.loop

        def plan() -> None:
            try:
                made = plan_buffer(skeleton, *copies, switch=max(switch, 0.0),
                                   transition=duration, strategy=strategy)
            except Exception as exc:
                log.error("agent %s: no buffer planned for %s after %s: %s", rt.name, action,
                          after, exc)
                return

            def begin() -> None:
                made.install(rt.agent)
                if rt.sequencer is None:
                    rt.sequencer = Sequencer(rt.agent)
                rt.sequencer.add(made.commands(rt.agent.time or 0.0, weight))
                rt.last_buffer = made.describe()
                loop.mark_status_dirty()
                log.info("agent %s: %s after %s: %s", rt.name, action, after,
                         rt.last_buffer)

            loop.call_soon(begin)

        threading.Thread(target=plan, name=f"mocapd-buffer-{rt.name}", daemon=True).start()
        return {**self._action_entry(rt, second), "after": after, "buffer": strategy,
                "planning": True}

    @staticmethod
    def _undo(rt: AgentRuntime, created: Any, existing: Any, restore: dict[str, Any]) -> None:
        """A start that failed leaves no trace: no action it created, no parameter it set."""
        if created is not None and created.name in rt.agent.actions and not created.running:
            rt.agent.remove_action(created.name)
        elif restore:
            existing.set_params(**restore)

    def stop_action(self, agent: str, action: str, duration: float) -> dict[str, Any]:
        rt = self._agent(agent)
        act = self._action(rt, action)
        if rt.pending_starts.pop(action, None) is not None and not act.running:
            self.loop.mark_status_dirty()
            return self._action_entry(rt, act)
        try:
            rt.agent.stop(action, duration=duration)
        except Exception as exc:
            raise self._translate(exc) from None
        self.loop.mark_status_dirty()
        return self._action_entry(rt, act)

    def modify_action(self, agent: str, action: str, params: dict[str, Any] | None,
                      weight: float | None, duration: float) -> dict[str, Any]:
        rt = self._agent(agent)
        act = self._action(rt, action)
        try:
            if params and hasattr(act, "validate_params"):
                act.validate_params(params, creating=False)  # all checked before any change
            if weight is not None and act.state.value not in ("starting", "active"):
                raise ControlError(ErrorCode.CONFLICT,
                                   f"action {action!r} is {act.state.value}: its weight can "
                                   "only change while it is starting or active")
            rt.agent.modify(action, weight=weight,
                            duration=duration if weight is not None else None,
                            **(params or {}))
        except ControlError:
            raise
        except Exception as exc:
            raise self._translate(exc) from None
        self.loop.mark_status_dirty()
        return self._action_entry(rt, act)

    def attach(self, agent: str, to: str, node: str) -> dict[str, Any]:
        self._agent(agent)
        self._agent(to)
        try:
            self.loop.scene.attach(to, node, agent)
        except AttachmentError as exc:
            field = "node" if "no joint, segment or node" in str(exc) else "to"
            raise ControlError(ErrorCode.CONFLICT if "cycle" in str(exc) or "already" in
                               str(exc) else ErrorCode.BAD_ARGUMENT, str(exc),
                               field=field) from None
        self.loop.mark_status_dirty()
        return {"agent": agent, "to": to, "node": node,
                "chain": self.loop.scene.chain(agent)}

    def set_floor(self, agent: str, mode: str, point: list[float], normal: list[float],
                  offset: float) -> dict[str, Any]:
        from mocapd.animation.floor_contact import FloorContact

        rt = self._agent(agent)
        corrections = rt.agent.corrections
        at = next((i for i, c in enumerate(corrections) if isinstance(c, FloorContact)), None)
        if at is not None:
            del corrections[at]
        if mode == "off":
            self.loop.mark_status_dirty()
            return {"agent": agent, "mode": "off"}
        try:
            floor = FloorContact(rt.agent.skeleton, point=point, normal=normal, offset=offset,
                                 mode=mode)
        except ValueError as exc:
            raise ControlError(ErrorCode.BAD_ARGUMENT, str(exc), field="mode") from None
        # before the attachment, which stays last (a carried agent stays on its node)
        from mocapd.animation.attachment import Attached

        hook = next((i for i, c in enumerate(corrections) if isinstance(c, Attached)),
                    len(corrections))
        corrections.insert(hook if at is None else min(at, hook), floor)
        self.loop.mark_status_dirty()
        return {"agent": agent, **floor.describe()}

    def detach(self, agent: str) -> dict[str, Any]:
        self._agent(agent)
        try:
            self.loop.scene.detach(agent)
        except AttachmentError as exc:
            raise ControlError(ErrorCode.CONFLICT, str(exc), field="agent") from None
        self.loop.mark_status_dirty()
        return {"agent": agent}

    def calibrate(self, agent: str) -> dict[str, Any]:
        rt = self._agent(agent)
        action = next((a for a in rt.consumers.values() if a.needs_calibration), None)
        if action is None:
            raise ControlError(ErrorCode.FAILED, f"agent {agent!r} has no action that takes "
                                                 "a calibration (e.g. live-mocap)")
        try:
            action.calibrate(window_s=self.loop.settings.calibration_window)
        except Exception as exc:
            raise self._translate(exc) from None
        rt.calibrating = action
        rt.last_calibration = {"action": action.name, "state": "waiting", "progress": 0.0,
                               "reason": "no samples yet"}
        self.loop.mark_status_dirty()
        return {**rt.last_calibration, "window_s": self.loop.settings.calibration_window,
                "devices": list(action.devices),
                "save_to": str(rt.config.calibration) if rt.config.calibration else None}

    def get_skeleton(self, agent: str) -> dict[str, Any]:
        self._agent(agent)
        return self.loop.publish_skeleton(agent)

    def start_recording(self, device: str | None, agent: str | None, path: str
                        ) -> dict[str, Any]:
        target = Path(path).expanduser()
        if device is not None:
            recordings = self.loop.recordings
            if recordings is None or device not in recordings:
                known = ", ".join(self.loop.devices) or "none"
                raise ControlError(ErrorCode.NOT_FOUND,
                                   f"no device {device!r} (devices: {known})")
            try:
                recordings[device].start(target)
            except FileExistsError:
                raise ControlError(ErrorCode.FAILED, f"{target} exists") from None
            except RuntimeError as exc:
                raise ControlError(ErrorCode.CONFLICT, str(exc)) from None
            except (OSError, ValueError) as exc:
                raise ControlError(ErrorCode.FAILED, f"cannot record to {target}: {exc}"
                                   ) from None
            return {"path": str(target), "device": device}
        assert agent is not None
        rt = self._agent(agent)
        from mocapd.daemon.publisher import PostureRecording
        from mocapd.protocol.skeleton_message import SkeletonMessage

        recs = self.loop.publisher.recordings.setdefault(agent, [])
        if any(r.path == target for r in recs):
            raise ControlError(ErrorCode.CONFLICT, f"{target} is already being recorded")
        try:
            skeleton = SkeletonMessage.from_skeleton(rt.agent.skeleton, agent).to_payload()
            recs.append(PostureRecording(target, agent, skeleton))
        except FileExistsError:
            raise ControlError(ErrorCode.FAILED, f"{target} exists") from None
        except OSError as exc:
            raise ControlError(ErrorCode.FAILED, f"cannot record to {target}: {exc}") from None
        return {"path": str(target), "agent": agent}

    def stop_recording(self, device: str | None, agent: str | None, path: str | None
                       ) -> dict[str, Any]:
        wanted = Path(path).expanduser() if path else None
        if device is not None:
            recordings = self.loop.recordings
            if recordings is None or device not in recordings:
                raise ControlError(ErrorCode.NOT_FOUND, f"no device {device!r}")
            rec = recordings[device]
            if rec.path is None or (wanted is not None and rec.path != wanted):
                raise ControlError(ErrorCode.NOT_FOUND, f"device {device!r} is not recording"
                                   + (f" to {wanted}" if wanted else ""))
            closed_path, writer = rec.stop()
            # The reader thread may be inside a read that records: close a little later.
            self.loop.call_later(RECORDING_CLOSE_DELAY, writer.close)
            return {"path": str(closed_path), "device": device}
        assert agent is not None
        self._agent(agent)
        recs = self.loop.publisher.recordings.get(agent, [])
        match = [r for r in recs if wanted is None or r.path == wanted]
        if not match:
            raise ControlError(ErrorCode.NOT_FOUND, f"agent {agent!r} is not recording"
                               + (f" to {wanted}" if wanted else ""))
        rec = match[-1]
        recs.remove(rec)
        rec.close()
        return {"path": str(rec.path), "agent": agent, "postures": rec.written}

    def status(self) -> dict[str, Any]:
        from mocapd.daemon.publisher import status_payload

        message = self.loop.status_message()
        message.seq = self.loop.publisher.next_seq("status")
        return status_payload(message, self.loop.status_extras())
