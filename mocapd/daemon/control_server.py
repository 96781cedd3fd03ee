"""The control socket: a ROUTER that answers every op of ``mocapd.protocol.control``.

Requests are read without blocking and answered in the loop thread, between two
publications, so publishing continues while clients talk to the daemon. The loop gives
the server a time budget per iteration (:meth:`ControlServer.serve`), not a count:
requests are read into one queue per client (at most :data:`MAX_QUEUED_PER_CLIENT`; one
more gets a ``busy`` error reply at once) and answered one client after the other, so
neither a flood of cheap requests nor a few dear ones can starve publishing, and a
flooding client does not make the others wait behind it. The large results that rarely
change are packed once per change (the skeleton, by the publisher; the action kinds of
``list_actions``, here). Every request is parsed and validated against the shared op
table (``parse_request``, the contract of ``handle_request``, with the failures counted
by code in ``errors``): a malformed, unknown or oversized request gets a structured
error reply and changes nothing. Errors of the animation layer map to error codes: a bad
action parameter is ``bad_argument`` (field ``params``, or ``kind``), a start refused for
body parts held by another action ``conflict``, a request that does not fit an action's
life-cycle state ``conflict``, an unknown agent, action, device or recording
``not_found``, a file that cannot be written ``failed``, a recording beyond the caps of
the recordings directory ``limit`` (:mod:`mocapd.daemon.recording_store`).

Frames: ``[identity, b"", request]`` from REQ and ``ControlClient`` (DEALER) alike;
``[identity, request]`` (a DEALER without the empty delimiter) is answered the same way.
Any other envelope is refused with ``bad_request`` (counted in ``bad_envelopes``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import msgpack
import zmq

from mocapd.animation import plugins
from mocapd.animation.attachment import AttachmentError
from mocapd.animation.frame_consumer import is_frame_consumer
from mocapd.daemon.config import param_named
from mocapd.daemon.recording_store import (
    MIB,
    WATCH_INTERVAL_S,
    RecordingStore,
    private_files,
)
from mocapd.protocol.control import (
    MAX_REQUEST_SIZE,
    ControlError,
    ErrorCode,
    Prepacked,
    error_reply,
    make_error,
    make_reply,
    parse_request,
    prepack,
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
#: requests of one client read and waiting at most; one more gets a ``busy`` reply
MAX_QUEUED_PER_CLIENT = 64
#: refused or failed requests logged per second at most (all are counted in ``errors``)
LOG_REFUSALS_PER_S = 10


def _request_id(raw: bytes) -> Any:
    """The ``id`` of a request frame, or None when it cannot be read (for error replies)."""
    if len(raw) > MAX_REQUEST_SIZE:
        return None
    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=False)
    except (ValueError, TypeError, OverflowError):
        return None
    return data.get("id") if isinstance(data, dict) else None


class LoopAccess(Protocol):
    """What the control server needs of the loop that runs it (``DaemonLoop`` has it)."""

    agents: dict[str, AgentRuntime]
    devices: dict[str, Any]
    scene: Any
    settings: DaemonSettings
    recordings: Any
    recording_store: RecordingStore
    publisher: Publisher | None

    def action_status(self, action: Any, weight: float) -> ActionStatus: ...
    def device_statuses(self) -> list[DeviceStatus]: ...
    def mark_status_dirty(self) -> None: ...
    def call_later(self, delay: float, fn: Callable[[], None]) -> None: ...
    def call_soon(self, fn: Callable[[], None]) -> None: ...
    def publish_skeleton(self, name: str) -> Any: ...
    def set_bones(self, name: str, enabled: bool, joints: list[str] | None,
                  target: Any = None) -> list[str]: ...
    def status_message(self) -> StatusMessage: ...
    def status_extras(self) -> dict[str, Any]: ...
    def daemon_extras(self) -> dict[str, Any]: ...


class ControlServer:
    """The ROUTER socket and the op handlers, run by the loop thread."""

    def __init__(self, socket: zmq.Socket, loop: LoopAccess,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.socket = socket
        self.loop = loop
        #: the clock the serving budget is measured on (a test may step it)
        self.clock = clock
        #: requests answered (busy and envelope refusals not included)
        self.requests = 0
        #: messages read from the socket
        self.received = 0
        self.unaddressable = 0
        #: requests refused with ``busy`` (their client had MAX_QUEUED_PER_CLIENT waiting)
        self.busy = 0
        #: messages refused for a malformed envelope
        self.bad_envelopes = 0
        #: replies ZeroMQ could not take (client not reading, or gone)
        self.replies_dropped = 0
        #: most requests one client had waiting, and most answered in one serve()
        self.queue_peak = 0
        self.served_peak = 0
        self._queues: dict[bytes, deque[tuple[list[bytes], bytes]]] = {}
        #: requests read and waiting in the per-client queues (kept as they change: the
        #: loop asks twice per iteration)
        self.pending = 0
        self._busy_logged_at = -math.inf
        self._log_window = -math.inf
        self._log_count = self._log_skipped = 0
        self._kinds_cache: tuple[tuple, Prepacked] | None = None
        self._watching = False
        #: times the list_actions kinds were built and packed
        self.kinds_encodes = 0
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
            "set_bones": self.set_bones,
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
        # A reply that cannot be queued raises (counted) instead of vanishing silently.
        sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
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

    def serve(self, budget_s: float) -> int:
        """Read waiting requests and answer them for about ``budget_s`` seconds (at least
        one answered when any waits); returns how many were answered.

        Half the budget at most goes to reading the socket into the per-client queues
        (a request beyond a client's :data:`MAX_QUEUED_PER_CLIENT` gets ``busy`` at once,
        a malformed envelope ``bad_request``); the rest answers the queues in turn, one
        request of each client with requests waiting, so a flooding client does not make
        another wait behind its flood.
        """
        start = self.clock()
        self._intake(start + 0.5 * budget_s)
        deadline = start + budget_s
        served = 0
        queues = self._queues
        while queues:
            identity = next(iter(queues))
            queue = queues.pop(identity)
            envelope, raw = queue.popleft()
            self.pending -= 1
            if queue:
                queues[identity] = queue  # to the end of the round
            self._raw = raw
            reply = self._reply(raw)
            self.requests += 1
            served += 1
            self._send(envelope, reply)
            if self.clock() >= deadline:
                break
        if served > self.served_peak:
            self.served_peak = served
        return served

    def _intake(self, deadline: float) -> None:
        """Read requests into the per-client queues until none waits or ``deadline``."""
        queues = self._queues
        while True:
            try:
                parts = self.socket.recv_multipart(zmq.NOBLOCK, copy=True)
            except zmq.Again:
                return
            self.received += 1
            if len(parts) < 2:
                self.unaddressable += 1  # no identity frame: nobody to answer
            elif len(parts) == 2 or (len(parts) == 3 and parts[1] == b""):
                identity, raw = parts[0], parts[-1]
                queue = queues.get(identity)
                if queue is None:
                    queue = queues[identity] = deque()
                if len(queue) >= MAX_QUEUED_PER_CLIENT:
                    self._refuse_busy(identity, raw)
                else:
                    queue.append(([identity, b""], raw))
                    self.pending += 1
                    if len(queue) > self.queue_peak:
                        self.queue_peak = len(queue)
            else:
                self._refuse_envelope(parts)
            if self.clock() >= deadline:
                return

    def _refuse_busy(self, identity: bytes, raw: bytes) -> None:
        self.busy += 1
        self.errors[ErrorCode.BUSY.value] += 1
        now = time.monotonic()
        if now - self._busy_logged_at >= 1.0:
            self._busy_logged_at = now
            log.warning("control client %s has %d requests waiting: refusing more with "
                        "'busy' (%d so far)", identity.hex(), MAX_QUEUED_PER_CLIENT, self.busy)
        self._send([identity, b""], make_error(
            _request_id(raw), ErrorCode.BUSY,
            f"{MAX_QUEUED_PER_CLIENT} requests of this client are waiting: not executed, "
            "send it again once replies come back"))

    def _refuse_envelope(self, parts: list[bytes]) -> None:
        self.bad_envelopes += 1
        self.errors[ErrorCode.BAD_REQUEST.value] += 1
        shape = ", ".join("empty" if not p else f"{len(p)} B" for p in parts[1:])
        self._log_refusal("refused control request with a malformed envelope: %d frames "
                          "after the identity (%s)", len(parts) - 1, shape)
        self._send([parts[0], b""], make_error(
            None, ErrorCode.BAD_REQUEST,
            f"malformed envelope: {len(parts) - 1} frames; a request is one frame "
            "(REQ), or an empty delimiter then one frame (DEALER)"))

    def _log_refusal(self, message: str, *args: Any) -> None:
        """Log a refused or failed request at info, at most LOG_REFUSALS_PER_S a second (a
        flood of bad requests must not flood the log; every one is counted anyway)."""
        now = time.monotonic()
        if now - self._log_window >= 1.0:
            if self._log_skipped:
                log.info("... and %d more refused or failed control requests",
                         self._log_skipped)
            self._log_window, self._log_count, self._log_skipped = now, 0, 0
        if self._log_count < LOG_REFUSALS_PER_S:
            self._log_count += 1
            log.info(message, *args)
        else:
            self._log_skipped += 1

    def _send(self, envelope: list[bytes], reply: bytes) -> None:
        try:
            self.socket.send_multipart([*envelope, reply], zmq.NOBLOCK)
        except zmq.ZMQError as exc:
            # EAGAIN: the client does not read its replies (its queue is full);
            # EHOSTUNREACH: it is gone. Either way nobody would read this one.
            self.replies_dropped += 1
            log.debug("control reply not sent: %s", exc)

    def counters(self) -> dict[str, Any]:
        """The control socket's counters (``status.daemon.control``)."""
        return {"requests": self.requests, "busy": self.busy,
                "bad_envelopes": self.bad_envelopes, "unaddressable": self.unaddressable,
                "replies_dropped": self.replies_dropped, "queue_peak": self.queue_peak,
                "errors": dict(self.errors)}

    def _reply(self, raw: bytes) -> bytes:
        """The reply frame: ``handle_request``'s contract, with the failures counted."""
        try:
            request = parse_request(raw)
        except ControlError as exc:
            self.errors[exc.code] += 1
            self._log_refusal("refused control request: %s", exc)
            return error_reply(exc)
        try:
            return make_reply(request.id, self._handlers[request.op](**request.args))
        except ControlError as exc:
            exc.request_id = request.id
            self.errors[exc.code] += 1
            self._log_refusal("control %s failed: %s", request.op, exc)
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
        return {"actions": actions, "kinds": self._kinds()}

    def _kinds(self) -> Prepacked:
        """The action kinds with their parameters, packed once per set of loaded plugins
        (``plugins.refresh`` or a new install changes the classes: built again)."""
        key = tuple((kind, id(cls)) for kind, cls in plugins.action_classes().items())
        if self._kinds_cache is not None and self._kinds_cache[0] == key:
            return self._kinds_cache[1]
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
        packed = prepack(kinds)
        self._kinds_cache = (key, packed)
        self.kinds_encodes += 1
        return packed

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

    def set_bones(self, agent: str, enabled: bool, bones: list[str] | None,
                  target: str | None = None) -> dict[str, Any]:
        from mocapd.io.bvh import BvhError
        from mocapd.io.retarget import Retargeter, load_rig_map

        rt = self._agent(agent)
        for name, value in (("bones", bones), ("target", target)):
            if not enabled and value is not None:
                raise ControlError(ErrorCode.BAD_ARGUMENT, f"{name}: only with enabled = true",
                                   field=name)
        rig = None
        if target is not None:
            try:
                rig = load_rig_map(target)
                Retargeter(rt.agent.skeleton, rig)
            except BvhError as exc:
                raise ControlError(ErrorCode.BAD_ARGUMENT, f"target: {exc}",
                                   field="target") from None
        try:
            names = self.loop.set_bones(agent, enabled, bones, rig)
        except BvhError as exc:
            raise ControlError(ErrorCode.BAD_ARGUMENT, f"agent {agent!r} has no bones: {exc}",
                               field="agent") from None
        except KeyError as exc:
            raise ControlError(ErrorCode.BAD_ARGUMENT, f"bones: {exc.args[0]}",
                               field="bones") from None
        return {"agent": agent, "enabled": enabled, "bones": names,
                "target": None if rig is None else rig.name}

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

    def get_skeleton(self, agent: str) -> Prepacked:
        self._agent(agent)
        return self.loop.publish_skeleton(agent)

    def _active_recordings(self) -> int:
        devices = sum(1 for r in (self.loop.recordings or {}).values() if r.path is not None)
        return devices + sum(len(recs) for recs in self.loop.publisher.recordings.values())

    def start_recording(self, device: str | None, agent: str | None, path: str
                        ) -> dict[str, Any]:
        store = self.loop.recording_store
        store.path_for(path)
        if device is not None:
            recordings = self.loop.recordings
            if recordings is None or device not in recordings:
                known = ", ".join(self.loop.devices) or "none"
                raise ControlError(ErrorCode.NOT_FOUND,
                                   f"no device {device!r} (devices: {known})")
            if recordings[device].path is not None:
                raise ControlError(ErrorCode.CONFLICT, f"device {device} is already recording "
                                                       f"to {recordings[device].path}")
            target = store.prepare(path, self._active_recordings())
            try:
                with private_files():
                    recordings[device].start(target)
            except FileExistsError:
                raise ControlError(ErrorCode.FAILED, f"{target} exists") from None
            except RuntimeError as exc:
                raise ControlError(ErrorCode.CONFLICT, str(exc)) from None
            except (OSError, ValueError) as exc:
                raise ControlError(ErrorCode.FAILED, f"cannot record to {target}: {exc}"
                                   ) from None
            store.make_private(target)
            self._watch_recordings_soon()
            return {"path": str(target), "name": path, "device": device}
        assert agent is not None
        rt = self._agent(agent)
        from mocapd.daemon.publisher import PostureRecording

        publisher = self.loop.publisher
        recs = publisher.recordings.get(agent, [])
        if any(r.path.name == path and r.path.parent == store.directory for r in recs):
            raise ControlError(ErrorCode.CONFLICT, f"{path} is already being recorded")
        target = store.prepare(path, self._active_recordings())
        try:
            skeleton = publisher.skeleton_header(agent, rt.agent.skeleton)
            with private_files():
                rec = PostureRecording(target, agent, skeleton)
        except FileExistsError:
            raise ControlError(ErrorCode.FAILED, f"{target} exists") from None
        except OSError as exc:
            raise ControlError(ErrorCode.FAILED, f"cannot record to {target}: {exc}") from None
        store.make_private(target)
        publisher.recordings.setdefault(agent, []).append(rec)
        self._watch_recordings_soon()
        return {"path": str(target), "name": path, "agent": agent}

    def stop_recording(self, device: str | None, agent: str | None, path: str | None
                       ) -> dict[str, Any]:
        wanted = self.loop.recording_store.path_for(path) if path else None
        if device is not None:
            recordings = self.loop.recordings
            if recordings is None or device not in recordings:
                raise ControlError(ErrorCode.NOT_FOUND, f"no device {device!r}")
            rec = recordings[device]
            if rec.path is None or (wanted is not None and rec.path != wanted):
                raise ControlError(ErrorCode.NOT_FOUND, f"device {device!r} is not recording"
                                   + (f" to {path}" if path else ""))
            closed_path = self._stop_device_recording(rec)
            return {"path": str(closed_path), "name": closed_path.name, "device": device}
        assert agent is not None
        self._agent(agent)
        recs = self.loop.publisher.recordings.get(agent, [])
        match = [r for r in recs if wanted is None or r.path == wanted]
        if not match:
            raise ControlError(ErrorCode.NOT_FOUND, f"agent {agent!r} is not recording"
                               + (f" to {path}" if path else ""))
        rec = match[-1]
        recs.remove(rec)
        rec.close()
        return {"path": str(rec.path), "name": rec.path.name, "agent": agent,
                "postures": rec.written}

    def _stop_device_recording(self, rec: Any) -> Path:
        closed_path, writer = rec.stop()
        # The reader thread may be inside a read that records: close a little later.
        self.loop.call_later(RECORDING_CLOSE_DELAY, writer.close)
        return closed_path

    def _watch_recordings_soon(self) -> None:
        if not self._watching:
            self._watching = True
            self.loop.call_later(WATCH_INTERVAL_S, self._watch_recordings)

    def _watch_recordings(self) -> None:
        """Stop the recordings of the recordings directory once it outgrows its cap."""
        self._watching = False
        store = self.loop.recording_store
        inside = store.directory
        devices = [r for r in (self.loop.recordings or {}).values()
                   if r.path is not None and r.path.parent == inside]
        postures = [(agent, r) for agent, recs in self.loop.publisher.recordings.items()
                    for r in recs if r.path.parent == inside]
        if not devices and not postures:
            return
        if store.over_cap():
            log.error("recordings directory %s is over its cap of %d MiB: stopping %d "
                      "recordings", inside, store.max_bytes // MIB, len(devices) + len(postures))
            for rec in devices:
                self._stop_device_recording(rec)
            for agent, prec in postures:
                self.loop.publisher.recordings[agent].remove(prec)
                prec.close()
            store.stopped_at_cap += len(devices) + len(postures)
            self.loop.mark_status_dirty()
            return
        self._watch_recordings_soon()

    def status(self) -> dict[str, Any]:
        from mocapd.daemon.publisher import status_payload

        message = self.loop.status_message()
        message.seq = self.loop.publisher.next_seq("status")
        return status_payload(message, self.loop.status_extras(), self.loop.daemon_extras())
