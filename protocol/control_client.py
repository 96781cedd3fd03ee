"""``ControlClient``: one method per control op over a ZeroMQ DEALER socket.

Why DEALER and not REQ: a REQ socket is stuck after a lost reply (it must receive before
it may send again) and needs the "lazy pirate" close-and-reopen. A DEALER can always
send; each request carries an increasing ``id`` and replies with another id (late answers
to requests that timed out) are discarded. On a timeout the socket is still closed and
reopened, so a request queued while the daemon was unreachable cannot fire later, when
it comes back. Frames are ``[b"", request]``: the empty delimiter makes the daemon's
ROUTER see the same envelope as from a REQ client.

A ControlClient is not thread-safe (ZeroMQ sockets are not): use one per thread.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import zmq

from mocapd.protocol.control import ControlError, make_request, parse_reply
from mocapd.protocol.schema import StatusMessage
from mocapd.protocol.security import ClientKeys, configure_client, load_client_keys
from mocapd.protocol.skeleton_message import SkeletonMessage

log = logging.getLogger(__name__)

DEFAULT_CONTROL_ENDPOINT = "tcp://127.0.0.1:7700"


class ControlTimeout(TimeoutError):
    """No reply within the timeout. The client stays usable for the next request."""


class ControlClient:
    """Client of the daemon's control socket.

    ``curve``: :class:`~mocapd.protocol.security.ClientKeys`, or a key folder made by
    ``mocapd keys`` (its ``client.key_secret`` and ``server.key`` are used).
    A failed reply raises :class:`~mocapd.protocol.control.ControlError` (``code``,
    ``message``); bad arguments are refused before sending, with the same error the daemon
    would give (``bad_argument`` naming the field).
    """

    def __init__(
        self,
        endpoint: str = DEFAULT_CONTROL_ENDPOINT,
        timeout: float = 2.0,
        curve: ClientKeys | str | os.PathLike[str] | None = None,
        context: zmq.Context | None = None,
    ) -> None:
        self.endpoint = endpoint
        self.timeout = timeout
        self._keys = (
            curve if curve is None or isinstance(curve, ClientKeys) else load_client_keys(curve)
        )
        self._own_context = context is None
        self._context = context or zmq.Context()
        self._socket: zmq.Socket | None = None
        self._next_id = 1
        #: Replies dropped because they answered an earlier (timed-out) request or were malformed.
        self.stale_replies = 0
        self.bad_replies = 0
        self._open()

    def _open(self) -> None:
        sock = self._context.socket(zmq.DEALER)
        sock.linger = 0
        if "://[" in self.endpoint:
            sock.ipv6 = True  # tcp://[::1]:PORT: ZeroMQ connects to IPv6 only when asked
        if self._keys is not None:
            configure_client(sock, self._keys)
        sock.connect(self.endpoint)
        self._socket = sock

    def _reset(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
        self._open()

    def close(self) -> None:
        """Close the socket (and the context if this client made it)."""
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None
        if self._own_context:
            self._context.term()
            self._own_context = False

    def __enter__(self) -> ControlClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ requests

    def request(self, op: str, timeout: float | None = None, **args: Any) -> Any:
        """Send ``op`` with ``args`` (None values are omitted) and return the reply's result."""
        if self._socket is None:
            raise RuntimeError("ControlClient is closed")
        request_id = self._next_id
        self._next_id += 1
        frame = make_request(op, request_id, **args)
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        # A DEALER with no usable peer (nothing listening, a failed CURVE handshake)
        # blocks in send: wait for it to be writable within the same deadline.
        remaining = deadline - time.monotonic()
        if not self._socket.poll(max(1, int(remaining * 1000)), zmq.POLLOUT):
            self._reset()
            raise ControlTimeout(f"cannot send {op} to {self.endpoint}: no peer within "
                                 f"{self.timeout if timeout is None else timeout:g} s")
        try:
            self._socket.send_multipart([b"", frame], flags=zmq.NOBLOCK)
        except zmq.Again:
            self._reset()
            raise ControlTimeout(f"cannot send {op} to {self.endpoint}: peer not ready") from None
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not self._socket.poll(max(1, int(remaining * 1000))):
                self._reset()
                raise ControlTimeout(
                    f"no reply to {op} from {self.endpoint} within "
                    f"{self.timeout if timeout is None else timeout:g} s"
                )
            parts = self._socket.recv_multipart()
            if len(parts) != 2 or parts[0] != b"":
                self.bad_replies += 1
                log.warning("control reply from %s is not [b'', reply]: dropped", self.endpoint)
                continue
            try:
                reply = parse_reply(parts[1])
            except ControlError as exc:
                self.bad_replies += 1
                log.warning("malformed control reply from %s dropped: %s", self.endpoint, exc)
                continue
            if reply.id != request_id:
                self.stale_replies += 1
                log.debug("dropped reply to request %r (waiting for %d)", reply.id, request_id)
                continue
            if reply.ok:
                return reply.result
            assert reply.error is not None
            raise reply.error

    def list_devices(self) -> list[dict[str, Any]]:
        """Every configured device (fields as a status message's ``devices`` entries)."""
        return self.request("list_devices")

    def list_agents(self) -> list[dict[str, Any]]:
        """Every agent (name, skeleton_version, n_dof, actions)."""
        return self.request("list_agents")

    def list_actions(self, agent: str | None = None) -> dict[str, Any]:
        """``{"actions": [...], "kinds": [...]}``: the agent's actions (if given), every kind."""
        return self.request("list_actions", agent=agent)

    def start_action(
        self, agent: str, action: str, kind: str | None = None,
        params: dict[str, Any] | None = None, weight: float | None = None,
        duration: float | None = None, priority: int | None = None, mode: str | None = None,
        location: str | None = None, root: str | None = None, after: str | None = None,
        buffer: str | None = None,
    ) -> dict[str, Any]:
        """Create (when ``kind`` is given) and start an action; returns its status entry.

        ``location``: the location mode of an action that drives the location
        (``default``, ``offset``, ``dynamic``); ``root``: the motion-flow root it asks
        for (a joint, segment or node name); ``after``: an action to stop now, which this
        one follows, with a ``buffer`` between them when their transition would collide
        (``auto``, ``action``, ``frame``, ``off``)."""
        return self.request(
            "start_action", agent=agent, action=action, kind=kind, params=params,
            weight=weight, duration=duration, priority=priority, mode=mode, location=location,
            root=root, after=after, buffer=buffer,
        )

    def attach(self, agent: str, to: str, node: str) -> dict[str, Any]:
        """Carry ``agent`` by ``to``'s ``node`` (a joint, segment or node name)."""
        return self.request("attach", agent=agent, to=to, node=node)

    def set_floor(self, agent: str, mode: str, point: list[float] | None = None,
                  normal: list[float] | None = None,
                  offset: float | None = None) -> dict[str, Any]:
        """Floor contact for ``agent`` (``touch``, ``no_penetration``) or ``off``."""
        return self.request("set_floor", agent=agent, mode=mode, point=point, normal=normal,
                            offset=offset)

    def set_bones(self, agent: str, enabled: bool = True, bones: list[str] | None = None,
                  target: str | None = None) -> dict[str, Any]:
        """Switch the bones field of ``agent``'s postures on (all, or ``bones`` and their
        ancestors; of the rig map ``target`` if given) or off; the result lists the bones
        sent (``docs/protocol.md`` 4.1)."""
        return self.request("set_bones", agent=agent, enabled=enabled, bones=bones,
                            target=target)

    def detach(self, agent: str) -> dict[str, Any]:
        """Let a carried ``agent`` go where it is."""
        return self.request("detach", agent=agent)

    def stop_action(self, agent: str, action: str, duration: float | None = None) -> dict[str, Any]:
        """Fade an action out over ``duration`` seconds."""
        return self.request("stop_action", agent=agent, action=action, duration=duration)

    def modify_action(
        self, agent: str, action: str, params: dict[str, Any] | None = None,
        weight: float | None = None, duration: float | None = None,
    ) -> dict[str, Any]:
        """Change a running action's parameters and/or its desired weight (over ``duration``)."""
        return self.request(
            "modify_action", agent=agent, action=action, params=params, weight=weight,
            duration=duration,
        )

    def calibrate(self, agent: str) -> Any:
        """Take the current readings as the agent's calibration (rest) posture."""
        return self.request("calibrate", agent=agent)

    def get_skeleton(self, agent: str) -> SkeletonMessage:
        """The agent's current skeleton (a malformed one raises ProtocolError)."""
        return SkeletonMessage.from_payload(self.request("get_skeleton", agent=agent))

    def start_recording(self, path: str, device: str | None = None,
                        agent: str | None = None) -> Any:
        """Record a device's raw traffic or an agent's postures to ``path`` (one of the two)."""
        return self.request("start_recording", device=device, agent=agent, path=path)

    def stop_recording(self, device: str | None = None, agent: str | None = None,
                       path: str | None = None) -> Any:
        """Stop a recording started with :meth:`start_recording`."""
        return self.request("stop_recording", device=device, agent=agent, path=path)

    def status(self) -> StatusMessage:
        """The daemon's status, as in the ``status`` topic."""
        return StatusMessage.from_payload(self.request("status"))
