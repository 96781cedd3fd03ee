"""The real-time loop: the one thread that owns every agent and every ZeroMQ socket.

One ``zmq.Poller`` waits on the control ROUTER, the data XPUB (subscription events) and
the frame hand-over's pipe (:mod:`mocapd.daemon.frames`) and the streaming serial ports
the loop reads itself (hosted streams, ibid.), with a timeout that ends at
the next due agent, status message or timer: the loop sleeps in the poller and never
spins. Each iteration:

1. takes every frame handed over since the last one, publishes ``sensors.<device>``
   for each (if enabled) and feeds them to the frame consumers (the actions reading
   devices, :mod:`mocapd.animation.frame_consumer`) that listen to their device. An
   agent with a *running* consumer fed by a new frame of its first device is evaluated in
   this iteration, once, however many frames arrived: frames of a device that queued
   while the loop was busy coalesce into that one evaluation (counted in ``coalesced``;
   frames the hand-over itself had to drop are counted in ``dropped``);
2. answers waiting control requests for at most ``control_budget_s``
   (``mocapd.daemon.control_server``; requests left over are answered in the next
   iterations), and over time for at most :data:`CONTROL_SHARE` of the loop's time;
3. republishes skeletons to new subscribers and to ``get_skeleton`` (at most once per
   :data:`SKELETON_REPUBLISH_INTERVAL_S` per agent; a changed skeleton at once);
4. evaluates the agents that are due: every agent not evaluated for one output period
   (``[daemon] rate``), so an agent whose device stops (unplugged) keeps publishing and
   its consumers fade out;
5. publishes ``status`` when something changed and every ``status_interval``;
6. then runs the cyclic garbage collection that is due (:mod:`mocapd.daemon.idle_gc`:
   the automatic collector is off while the loop runs, so a collection never falls
   between a frame and its posture).

Agent time: an evaluation triggered by frames runs at the newest frame's sample time
(its host receive time), a rate-driven one at the loop's monotonic clock (read once per
iteration for all of them); both are ``time.monotonic_ns`` based and never go back for
one agent. Agents evaluated one after the other at the same time (rate-driven ones,
those driven by one device's frame, carried ones) are updated as one batch
(``mocapd.animation.agent.update_agents``: one forward-kinematics step for all of them),
with the postures of one update each.
"""

from __future__ import annotations

import bisect
import contextlib
import gc
import heapq
import logging
import math
import select
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import zmq

from mocapd.animation.agent import update_agents
from mocapd.animation.attachment import Scene
from mocapd.daemon.config import Config
from mocapd.daemon.frames import FrameHandover
from mocapd.daemon.idle_gc import IdleCollector
from mocapd.daemon.publisher import Publisher
from mocapd.daemon.recording_store import RecordingStore
from mocapd.daemon.runtime import AgentRuntime
from mocapd.io.retarget import bone_stream
from mocapd.io.retarget_bones import BoneStream
from mocapd.outputs.hub import OutputHub
from mocapd.protocol.schema import (
    ActionInfo,
    ActionStatus,
    AgentStatus,
    DaemonStatus,
    DeviceStatus,
    Stamps,
    StatusMessage,
)

log = logging.getLogger(__name__)
#: how long before a device's next frame is due the loop warms its agents' frames up
#: (``[daemon] warm_up``, docs/performance.md); seconds
WARM_UP_LEAD_S = 0.002

#: seconds of control work (reading and answering requests) per iteration at most, and
#: at most this fraction of the output period: a flood of requests cannot starve
#: publishing, it only delays a posture by about that much
CONTROL_BUDGET_S = 0.002
CONTROL_BUDGET_FRACTION = 0.2
#: and over time at most this share of the loop thread's time: under a flood the loop
#: still sleeps in its poller most of the time, so the devices' reader threads get the
#: interpreter when their bytes arrive (a loop serving back to back would make each of
#: their reads wait for the interpreter's switch interval); a quarter of a second per
#: second still answers thousands of requests
CONTROL_SHARE = 0.25
#: an agent's skeleton is republished (get_skeleton, a new subscriber) at most once per
#: this many seconds; a changed skeleton is published at once
SKELETON_REPUBLISH_INTERVAL_S = 0.25
#: the loop polls its sockets' descriptors (``zmq.FD``: readable when a socket has
#: commands to process) with ``select.poll``, one system call per wake-up where
#: ``zmq_poll`` made seven to nine; a socket's own sends can take that wake-up, so after
#: any send the publisher is asked for subscriptions within this many seconds (and the
#: control socket after each time it was served)
SUBSCRIPTION_CHECK_S = 0.05
#: shortest gap between two on-change status messages (a calibration in progress
#: changes something every frame)
STATUS_MIN_GAP_S = 0.1


@dataclass
class LoopStats:
    """Counters of the loop (also in ``status.daemon``)."""

    iterations: int = 0
    evaluations: int = 0
    coalesced: int = 0
    late: int = 0
    agent_errors: int = 0
    control_requests: int = 0
    #: warm-ups run (``[daemon] warm_up``: an agent's frame and its posture's encoding
    #: run again shortly before its device's next frame is due)
    rehearsals: int = 0


class DaemonLoop:
    """The loop thread's state. :meth:`run` binds the sockets and serves until stopped."""

    def __init__(self, config: Config, agents: dict[str, AgentRuntime],
                 devices: dict[str, Any], handover: FrameHandover, *,
                 server_keys: Any = None, recordings: Any = None) -> None:
        self.config = config
        self.settings = config.daemon
        self.agents = agents
        self.devices = devices
        self.handover = handover
        self.server_keys = server_keys
        self.recordings = recordings
        #: where recordings asked for over control go, and their caps
        self.recording_store = RecordingStore(self.settings.recordings_dir,
                                              self.settings.max_recordings,
                                              self.settings.recordings_max_mb)
        #: which agent carries which (paper 4.3): carriers are evaluated first
        self.scene = Scene(rt.agent for rt in agents.values())
        for rt in agents.values():
            if rt.config.carried_by is not None:
                carrier, node, offset = rt.config.carried_by
                relative = None
                if offset is not None:
                    relative = np.eye(4)
                    relative[:3, 3] = offset
                self.scene.attach(carrier, node, rt.name, relative)
        self.period = 1.0 / self.settings.rate
        self._warm_up = self.settings.warm_up
        self.control_budget_s = min(CONTROL_BUDGET_S, CONTROL_BUDGET_FRACTION * self.period)
        #: seconds of control work the loop may do now (a token bucket refilled at
        #: CONTROL_SHARE, holding at most one budget), and when it was last refilled
        self._control_credit = self.control_budget_s
        self._credit_at = time.monotonic()
        self.stats = LoopStats()
        self.started = time.monotonic()
        self.publisher: Publisher | None = None
        self.control: Any = None
        self._status_due = 0.0
        self._status_dirty = True
        self._last_status = -math.inf
        self._iteration_times: deque[float] = deque()
        self._timers: list[tuple[float, int, Callable[[], None]]] = []
        self._timer_seq = 0
        #: counts what the loop did that may change an agent or its inputs (frames taken,
        #: calls, timers and control requests run, schedules): a warm-up runs only if
        #: nothing did since its agent's posture
        self._activity = 0
        #: the loop iteration whose postures scheduled a warm-up (one an iteration)
        self._warmed_iteration = -1
        self._stop = False
        #: streaming ports the loop reads itself, by file descriptor (mocapd.daemon.frames)
        self._streams: dict[int, Any] = {}
        #: hosted streams whose read in this iteration delivered frames: rearmed (their
        #: VMIN set for the next frame) once the iteration handled the frames
        self._rearm: list[Any] = []
        self._poller: select.poll | None = None
        #: what ``iterate``'s events say of the control and publisher sockets: the sockets
        #: (as ``zmq.Poller`` gives them) until ``run`` polls their descriptors
        self._control_key: Any = None
        self._publisher_key: Any = None
        #: garbage collection at the loop's idle points while it runs (idle_gc)
        self.collector = IdleCollector()
        self.context: zmq.Context | None = None
        self.control_endpoint = self.settings.control
        self.publish_endpoint = self.settings.publish
        #: the agents whose postures carry bones (docs/protocol.md 4.1), by name
        self.bones: dict[str, BoneStream] = {}
        #: the bone trees of target rigs, by agent (shared with the publisher)
        self.bone_trees: dict[str, Any] = {}
        for rt in agents.values():
            wanted = getattr(rt.config, "bones", None)
            wanted = self.settings.publish_bones if wanted is None else wanted
            if wanted:
                self.set_bones(rt.name, True, None if wanted is True else wanted,
                               getattr(rt.config, "bones_target", None))
        #: the postures' SMPTE timecode (``[daemon.timecode]``), anchored now, or None
        self.timecode = None
        if self.settings.timecode is not None:
            self.timecode = self.settings.timecode.clock(
                time.monotonic_ns(), time.time_ns(), time.localtime().tm_gmtoff)
        self.outputs = OutputHub([(o.kind, o.agent, o.settings) for o in config.outputs],
                                 {name: rt.agent.skeleton for name, rt in agents.items()})

    def set_bones(self, name: str, enabled: bool, joints: list[str] | None = None,
                  target: Any = None) -> list[str]:
        """Switch agent ``name``'s bones field on (every bone, or ``joints`` and their
        ancestors; of the rig ``target`` if given) or off; the names of the bones sent.
        KeyError/BvhError if impossible. A change of rig republishes the skeleton."""
        rt = self.agents[name]
        stream = bone_stream(rt.agent.skeleton, joints, target) if enabled else None
        before = self.bones.pop(name, None)
        if stream is not None:
            self.bones[name] = stream
        trees = self.bone_trees
        trees.pop(name, None)
        if stream is not None and stream.rig is not None:
            trees[name] = stream.tree
        if self.publisher is not None and (before and before.rig) != (stream and stream.rig):
            self._publish_skeleton(rt, time.monotonic())
        return [] if stream is None else stream.names

    # -- sockets -------------------------------------------------------------------------

    def bind(self, context: zmq.Context) -> None:
        """Create and bind the sockets (in the loop thread: they are used only there)."""
        from mocapd.daemon.control_server import ControlServer

        self.context = context
        self.publisher = Publisher.bind(context, self.publish_endpoint, self.settings.send_hwm,
                                        self.server_keys)
        try:
            self.control = ControlServer.bind(context, self.control_endpoint, self,
                                              self.server_keys)
        except zmq.ZMQError:
            self.publisher.close()
            raise
        self._control_key, self._publisher_key = self.control.socket, self.publisher.socket
        self.publish_endpoint = _last_endpoint(self.publisher.socket, self.publish_endpoint)
        self.control_endpoint = _last_endpoint(self.control.socket, self.control_endpoint)
        self.publisher.bone_trees = self.bone_trees
        self.outputs.open()

    def close(self) -> None:
        self.outputs.close()
        if self.control is not None:
            self.control.close()
        if self.publisher is not None:
            self.publisher.close()

    # -- timers --------------------------------------------------------------------------

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` on the loop thread at its next iteration (from any thread)."""
        self.handover.call_soon(fn)

    def call_later(self, delay: float, fn: Callable[[], None]) -> None:
        """Run ``fn`` on the loop thread after ``delay`` seconds."""
        self.call_at(time.monotonic() + delay, fn)

    def call_at(self, when: float, fn: Callable[[], None]) -> None:
        """Run ``fn`` on the loop thread at ``when`` (``time.monotonic()``'s clock)."""
        self._timer_seq += 1
        heapq.heappush(self._timers, (when, self._timer_seq, fn))

    def _run_timers(self, now: float) -> None:
        while self._timers and self._timers[0][0] <= now:
            _, _, fn = heapq.heappop(self._timers)
            try:
                fn()
            except Exception:
                log.exception("loop timer failed")
            self._activity += 1  # (a timer may change an agent: no warm-up after it)

    def mark_status_dirty(self) -> None:
        self._status_dirty = True

    # -- the loop ------------------------------------------------------------------------

    def run(self) -> None:
        """Serve until :meth:`FrameHandover.request_stop`; publishes a last status."""
        assert self.publisher is not None and self.control is not None
        control_socket, publisher_socket = self.control.socket, self.publisher.socket
        control_fd = control_socket.getsockopt(zmq.FD)
        publisher_fd = publisher_socket.getsockopt(zmq.FD)
        poller = select.poll()
        poller.register(control_fd, select.POLLIN)
        control_polled = True
        poller.register(publisher_fd, select.POLLIN)
        poller.register(self.handover.fd, select.POLLIN)
        self._poller = poller
        self._control_key, self._publisher_key = control_fd, publisher_fd
        now = time.monotonic()
        for rt in self.agents.values():
            self._publish_skeleton(rt, now)
            rt.due = now
        self.collector.start()  # its full collection before the ports are read
        try:
            self.handover.start_hosting()
        except BaseException:
            self.collector.stop()
            raise
        # What every iteration calls, looked up once (a 64 Hz loop runs with cold caches:
        # its cost follows the number of calls and lookups).
        monotonic, control_wait, timeout_ms = time.monotonic, self._control_wait, self._timeout_ms
        iterate, collect = self.iterate, self.collector.collect
        stats, times = self.stats, self._iteration_times
        budget, rearm, publisher = self.control_budget_s, self._rearm, self.publisher
        control = self.control
        # plain ints: pyzmq's enums would make ``getsockopt(EVENTS) & POLLIN`` two enum
        # constructions and an enum operator, all in Python
        poll, events_of, ready = poller.poll, int(zmq.EVENTS), int(zmq.POLLIN)
        # the collector's thresholds checked here, so that an iteration with nothing to
        # collect (nearly all of them) makes no call for it
        get_count, limits = gc.get_count, self.collector.limits()
        collecting = limits is not None
        limit0, limit1, limit2 = limits if limits is not None else (0, 0, 0)
        # Sockets whose descriptor may not wake the loop for what they hold: the
        # publisher's subscriptions are asked for by then, the control socket when it was
        # served and still had requests.
        subscriptions_due = 0.0
        control_waiting = False
        try:
            while not self._stop:
                now = monotonic()
                # a full credit stays full whenever it is refilled: nothing to compute
                wait = control_wait(now) if self._control_credit < budget else 0.0
                may_serve = wait == 0.0
                if may_serve != control_polled:  # out of credit: do not wake for requests
                    poller.modify(control_fd, select.POLLIN if may_serve else 0)
                    control_polled = may_serve
                timeout = timeout_ms(now, wait)
                if timeout:
                    if control_waiting and may_serve:
                        timeout = 0
                    elif publisher.sent:
                        left = subscriptions_due - now
                        due_ms = math.ceil(left * 1000.0) if left > 0.0 else 0
                        if due_ms < timeout:
                            timeout = due_ms
                events = dict(poll(timeout))
                began = monotonic()
                if control_waiting and may_serve:
                    events[control_fd] = ready
                if publisher.sent and began >= subscriptions_due:
                    publisher.sent = False
                    subscriptions_due = began + SUBSCRIPTION_CHECK_S
                    if publisher_socket.getsockopt(events_of) & ready:
                        events[publisher_fd] = ready
                served = control.pending or control_fd in events  # iterate may serve
                iterate(began, events)
                if served:  # its replies' sends may have taken a request's wake-up
                    control_waiting = bool(control_socket.getsockopt(events_of) & ready)
                if rearm:  # the postures of their frames are out
                    for stream in rearm:
                        stream.rearm()
                    rearm.clear()
                stats.iterations += 1
                times.append(began)
                second_ago = began - 1.0  # (``began`` itself stays: times is never empty)
                while times[0] < second_ago:
                    times.popleft()
                if collecting:  # the posture is out: nobody waits
                    count0, count1, count2 = get_count()
                    if count0 > limit0 or count1 > limit1 or count2 > limit2:
                        collect()
        finally:
            self.collector.stop()
            # the device threads read their ports themselves again
            for stream in [*self._streams.values(), *self.handover.stop_hosting()]:
                self._unhost(stream)
        self._publish_status(time.monotonic())

    def _control_wait(self, now: float) -> float:
        """Seconds until the loop may do control work again (0: now)."""
        credit = self._control_credit + (now - self._credit_at) * CONTROL_SHARE
        if not credit < self.control_budget_s:
            credit = self.control_budget_s
        self._control_credit, self._credit_at = credit, now
        return 0.0 if credit > 0.0 else -credit / CONTROL_SHARE

    def _timeout_ms(self, now: float, wait: float | None = None) -> int:
        """The poll's timeout: milliseconds until the next due agent, skeleton, status,
        timer or watchdog. ``wait``: :meth:`_control_wait` of ``now``, if taken already
        (a second call at the same time gives the same)."""
        # min() of each candidate as comparisons (no calls; the values are never NaN)
        due = self._status_due
        for rt in self.agents.values():
            if rt.due < due:
                due = rt.due
            if rt.skeleton_pending:
                at = rt.skeleton_sent_at + SKELETON_REPUBLISH_INTERVAL_S
                if at < due:
                    due = at
        control = self.control
        if control is not None:
            if wait is None:
                wait = self._control_wait(now)
            if wait > 0.0:
                if now + wait < due:
                    due = now + wait  # then the socket is polled again
            elif control.pending:
                return 0  # requests read and waiting: answer them in the next iteration
        if self._timers and self._timers[0][0] < due:
            due = self._timers[0][0]
        if self._streams:  # the hosted ports' first watchdog
            now_ns = time.monotonic_ns()
            first = -1
            for st in self._streams.values():
                at_ns = st.watchdog_due_ns
                if first < 0 or at_ns < first:
                    first = at_ns
            left = (first - now_ns) / 1e9
            at = now + left if left > 0.0 else now
            if at < due:
                due = at
        if self._status_dirty and self._last_status + STATUS_MIN_GAP_S < due:
            due = self._last_status + STATUS_MIN_GAP_S
        left = due - now
        return math.ceil(left * 1000.0) if left > 0.0 else 0

    def iterate(self, now: float, events: dict[Any, int]) -> None:
        """One iteration (see the module docstring); ``events`` from the poller."""
        #: the newest frame that triggers an agent's evaluation in this iteration, by name
        triggered: dict[str, Any] = {}
        fresh = False
        if self._streams:
            # The hosted ports (inline: this runs about twice per frame).
            # Read those that are readable (their frames go to the hand-over, put by this
            # thread: no wake-up of the pipe) and hand back those whose watchdog fired,
            # whose read failed or whose device stops; a stream is checked only when one
            # of those may be so.
            now_ns = time.monotonic_ns()
            gone = None
            for fd, stream in self._streams.items():
                if fd in events:
                    if not stream.on_readable():
                        gone = [stream] if gone is None else [*gone, stream]
                        continue
                    if stream.fresh:
                        fresh = True
                        self._rearm.append(stream)
                    else:
                        stream.rearm()  # no frame: nothing to publish first
                if (stream.stop_flag.asked or stream.ended
                        or now_ns > stream.watchdog_due_ns) and not stream.check(now_ns):
                    gone = [stream] if gone is None else [*gone, stream]
            if gone is not None:
                for stream in gone:
                    self._unhost(stream)
        if fresh or self.handover.fd in events:
            self._activity += 1
            batch = self.handover.take()
            for stream in batch.hosted:
                self._host(stream)
            for fn in batch.calls:
                try:
                    fn()
                except Exception:
                    log.exception("loop call failed")
            if batch.states_changed:
                self._status_dirty = True
            for device, frames in batch.frames.items():
                self._frames(device, frames, triggered)
            if batch.stop:
                self._stop = True
        control = self.control
        if (self._control_key in events or control.pending) and self._control_wait(now) == 0.0:
            self._activity += 1
            began = time.monotonic()
            self.control.serve(min(self.control_budget_s, self._control_credit))
            self._control_credit -= time.monotonic() - began
        if self._publisher_key in events:
            self._subscriptions()
        agents = self.agents  # by name (each runtime's agent's name)
        # (runtime, time, triggering frame or None) of each agent to evaluate, by name
        runs: dict[str, tuple[AgentRuntime, float, Any]] = {}
        if triggered:
            for name, trigger in triggered.items():
                runs[name] = (agents[name], trigger.received_ns * 1e-9, trigger)
        clock = None  # one time for every rate-driven agent: they can share a batch
        for name, rt in agents.items():
            if rt.skeleton_pending:  # (published before any evaluation)
                self._want_skeleton(rt, time.monotonic())
            if now >= rt.due and name not in runs:
                if clock is None:
                    clock = time.monotonic()
                runs[name] = (rt, clock, None)
                # A fixed-rate schedule (not "period after the last one"), so the poll's
                # millisecond timeout does not slow the rate; a missed slot is skipped.
                rt.due += self.period
                if rt.due <= now:
                    rt.due = now + self.period
        if self.scene.links:
            # A carried agent follows its carrier's node of the same evaluation.
            for name in self.scene.order():
                carrier = self.scene.links.get(name)
                if carrier is not None and carrier[0] in runs and name not in runs:
                    runs[name] = (agents[name], runs[carrier[0]][1], None)
            self._evaluate_all([runs[name] for name in self.scene.order() if name in runs])
        elif len(runs) == 1:
            # The usual one agent: _evaluate_all's one batch of one, written out (one
            # Python call per layer on every frame, and cold).
            (rt, t, trigger), = runs.values()
            agent = rt.agent
            at = agent.time
            if at is not None and t < at:
                t = at
            try:
                sequencer = rt.sequencer
                if sequencer is not None and sequencer.pending:
                    sequencer.run_due(t)
                    self._status_dirty = True
                    self._activity += 1
                posture = agent.update(t)
            except Exception as exc:  # a bug in an action or correction must not stop
                self._agent_failed(rt, exc)  # the loop
            else:
                self._publish_evaluation(rt, t, trigger, posture, time.monotonic_ns())
        elif runs:
            self._evaluate_all(list(runs.values()))
        if self._timers:
            self._run_timers(time.monotonic())
        end = time.monotonic()
        if end >= self._status_due or (
                self._status_dirty and end >= self._last_status + STATUS_MIN_GAP_S):
            self._publish_status(end)
        if end - now > self.period:
            self.stats.late += 1

    @property
    def loop_rate_hz(self) -> float:
        # the times are in order (one monotonic reading per iteration): those in the last
        # second are after the last one at or before ``now - 1.0``
        times = self._iteration_times
        return float(len(times) - bisect.bisect_right(times, time.monotonic() - 1.0))

    # -- frames --------------------------------------------------------------------------

    def _host(self, stream: Any) -> None:
        assert self._poller is not None
        if stream.fd in self._streams:  # a stale stream on a reused fd: never both
            self._unhost(self._streams[stream.fd])
        self._poller.register(stream.fd, select.POLLIN)
        self._streams[stream.fd] = stream

    def _unhost(self, stream: Any) -> None:
        """Unregister the port, then give it back (the device thread may then close it)."""
        if self._streams.get(stream.fd) is stream:
            del self._streams[stream.fd]
            if self._poller is not None:
                with contextlib.suppress(KeyError):
                    self._poller.unregister(stream.fd)
        stream.finish()

    def _frames(self, device: str, frames: list[Any],
                triggered: dict[str, Any]) -> None:
        if self.settings.publish_sensors:
            for frame in frames:
                self.publisher.sensors(frame)
        newest = frames[-1]
        for name, rt in self.agents.items():
            listeners = rt.listeners.get(device)
            if not listeners:
                continue
            for action in listeners:
                for frame in frames:
                    try:
                        action.feed(frame)
                    except Exception as exc:
                        rt.agent.faults.count("feed_failed", f"{action.name}: {exc!r}")
            # An agent fed by several devices (three Fastraks, one port per bird) is
            # evaluated on the frames of its consumer's first device (a consumer without
            # a device list: on every device's), the others being fed as they come: one
            # posture per frame of that device, not one per frame of each (the rate
            # takes over if the first device falls silent).
            for a in listeners:
                if a.running:
                    devices = getattr(a, "devices", None)
                    if not devices or devices[0] == device:
                        break
            else:
                continue
            trigger = triggered.get(name)
            if trigger is None or newest.received_ns > trigger.received_ns:
                triggered[name] = newest
            self.stats.coalesced += len(frames) - 1

    # -- agents --------------------------------------------------------------------------

    def _evaluate_all(self, runs: list[tuple[AgentRuntime, float, Any]]
                      ) -> None:
        """Evaluate and publish the agents of ``runs`` (in that order) at their times.
        Consecutive agents at the same time are updated as one batch
        (:func:`mocapd.animation.agent.update_agents`: their forward kinematics in one
        step); their postures are those of one update each."""
        batch: list[tuple[AgentRuntime, float, Any]] = []
        for rt, t, trigger in runs:
            agent = rt.agent
            if agent.time is not None and t < agent.time:
                t = agent.time
            if batch and t != batch[0][1]:
                self._evaluate_batch(batch)
                batch = []
            batch.append((rt, t, trigger))
        if batch:
            self._evaluate_batch(batch)

    def _evaluate_batch(self, batch: list[tuple[AgentRuntime, float, Any]]
                        ) -> None:
        """Update the agents of ``batch`` (one time ``t``) and publish their postures."""
        t = batch[0][1]
        ready = []
        for rt, _, trigger in batch:
            try:
                if rt.sequencer is not None and rt.sequencer.pending:
                    rt.sequencer.run_due(t)
                    self._status_dirty = True
                    self._activity += 1
            except Exception as exc:
                self._agent_failed(rt, exc)
                continue
            ready.append((rt, trigger))
        if len(ready) > 1:
            try:
                postures = update_agents([rt.agent for rt, _ in ready], t)
            except Exception:
                # Which agent failed is not known: each is evaluated on its own (those
                # updated before the failure once more, at the same time).
                log.debug("a batch of %d agents failed; one by one", len(ready),
                          exc_info=True)
                postures = None
            if postures is not None:
                blend_ns = time.monotonic_ns()
                for (rt, trigger), posture in zip(ready, postures, strict=True):
                    self._publish_evaluation(rt, t, trigger, posture, blend_ns)
                return
        for rt, trigger in ready:
            try:
                posture = rt.agent.update(t)
            except Exception as exc:  # a bug in an action or correction must not stop
                self._agent_failed(rt, exc)  # the loop
                continue
            self._publish_evaluation(rt, t, trigger, posture, time.monotonic_ns())

    def _agent_failed(self, rt: AgentRuntime, exc: Exception) -> None:
        self.stats.agent_errors += 1
        rt.agent.faults.count("update_failed", repr(exc))
        log.debug("agent %s update failed", rt.name, exc_info=True)

    def _publish_evaluation(self, rt: AgentRuntime, t: float, trigger: Any,
                            posture: Any, blend_ns: int) -> None:
        """What follows an agent's update: its schedule, stamps, posture, outputs.
        ``trigger``: the frame that triggered the evaluation (its device's newest in the
        iteration), None for a rate-driven one."""
        agent = rt.agent
        self.stats.evaluations += 1
        if trigger is not None:
            # Frames drive this agent. The rate takes over when they stop: one output
            # period after the last one, or 1.5 frame intervals for a device slower than
            # the output rate (no extra postures between its frames).
            now = time.monotonic()
            gap = now - rt.last_triggered if rt.last_triggered is not None else 1.0
            if gap < 0.5:  # a pause of the device is not its frame interval
                rt.frame_interval = gap if not rt.frame_interval else (
                    0.9 * rt.frame_interval + 0.1 * gap)
            rt.last_triggered = now
            # max(self.period, 1.5 * min(rt.frame_interval, 1.0)) as comparisons
            interval = rt.frame_interval
            after = 1.5 * (1.0 if interval > 1.0 else interval)
            rt.due = now + (after if after > self.period else self.period)
        if agent.skeleton.version != rt.skeleton_version:
            self._publish_skeleton(rt, time.monotonic())
        if trigger is not None:
            frame = trigger
            # the sample time the posture stands for (the live-mocap action's aligned
            # time, on the device's clock mapped to the host's), else the receive time;
            # the newest of the running consumers' (max() as comparisons)
            sampled = solved = None
            for a in rt.consumers.values():
                if a.running:
                    at = getattr(a, "sample_time_ns", None)
                    if at and (sampled is None or at > sampled):
                        sampled = at
                    at = a.solved_ns
                    if at and (solved is None or at > solved):
                        solved = at
            received = frame.received_ns
            stamps = Stamps(sample_ns=sampled if sampled is not None else received or None,
                            receive_ns=received or None, decode_ns=frame.decoded_ns or None,
                            solve_ns=solved, blend_ns=blend_ns)
        else:
            stamps = Stamps(blend_ns=blend_ns)
        joints = agent.kinematics.joint_positions() if self.settings.publish_joints else None
        weights = agent.effective_weights()
        # The posture's actions (those not stopped) and every action's state, for the
        # status; ``_value_`` is the state's ``.value`` without the enum's property.
        actions = []
        states = []
        for a in agent.actions.values():
            name, state = a.name, a.state._value_
            states.append((name, state))
            if state != "stopped":
                weight = weights[name]  # clipped to [0, 1] as min(1.0, max(0.0, weight))
                weight = weight if weight > 0.0 else 0.0
                actions.append(ActionInfo(name, a.kind, state, weight if weight < 1.0 else 1.0))
        stream = self.bones.get(agent.name)
        if stream is not None and stream.version != agent.skeleton.version:
            stream = self.bones[agent.name] = bone_stream(agent.skeleton, stream.subset,
                                                          stream.retargeter
                                                          and stream.retargeter.rig)
        bones = None if stream is None else (*stream.compute(posture.dof, posture.gm),
                                             stream.indices, stream.rig)
        timecode = None
        if self.timecode is not None:
            # the time the posture stands for: its device sample's, else the agent's
            label, frame = self.timecode.stamp(agent.name, stamps.sample_ns or round(t * 1e9))
            timecode = (label, frame, self.timecode.rate.name)
        # The agent's usual frame tested its DOF and joints for the encoder (their sum
        # of squares, in its kernel): the encoder skips its own test (numpy calls) only
        # for those very arrays of this frame (the DOF of the posture, the joints the
        # kernel wrote, unless none are published).
        checked = agent.checked_posture
        checked = checked is not None and checked[1] is posture.dof and (
            joints is None or joints is checked[2]) and checked[0] == agent.frames
        self.publisher.posture(agent.name, int(agent.skeleton.version), posture.dof,
                               posture.gm, joints, actions, stamps, bones, timecode, checked)
        if agent.name in self.outputs.by_agent:  # OutputHub.wants, without its call
            self.outputs.posture(agent.name, agent.kinematics.global_, t)
        action_states = tuple(states)
        if action_states != rt.action_states:
            rt.action_states = action_states
            self._status_dirty = True
        if rt.calibrating is not None:
            self._calibration_progress(rt)
        elif (trigger is not None and self._warm_up and rt.frame_interval > 2 * WARM_UP_LEAD_S
                and self._warmed_iteration != self.stats.iterations):
            # (a device faster than 250 Hz keeps its frame's caches warm by itself; the
            # agents a frame drives run the same code: one warm-up warms it for them all,
            # and a rig of many agents pays for one, scheduled by the first posture of
            # the iteration) The next frame is due an interval after this one came.
            self._warmed_iteration = self.stats.iterations
            came = trigger.received_ns * 1e-9 if trigger.received_ns else rt.last_triggered
            at = came + rt.frame_interval - WARM_UP_LEAD_S
            if at > rt.last_triggered:
                mark = (rt.last_triggered, agent.frames, self._activity)
                self.call_at(at, lambda: self._rehearse(rt, mark))

    def _rehearse(self, rt: AgentRuntime, mark: tuple[Any, ...]) -> None:
        """The warm-up of ``rt`` marked at its last posture by ``mark``: if nothing
        happened since (no frame, request, call or schedule; the agent not updated), its
        frame (:meth:`Agent.rehearse`) and its posture's encoding run again, dropped."""
        agent = rt.agent
        if mark != (rt.last_triggered, agent.frames, self._activity) or self.scene.links:
            return
        if agent.rehearse():
            agent.effective_weights()
            self.publisher.rehearse(agent.name)
            self.stats.rehearsals += 1

    def _calibration_progress(self, rt: AgentRuntime) -> None:
        action = rt.calibrating
        if action is None:
            return
        status = action.calibration_progress()
        if status is None:
            return
        info = {"action": action.name, "state": status.state,
                "progress": float(status.progress), "reason": status.reason}
        if info != rt.last_calibration:
            rt.last_calibration = info
            self._status_dirty = True
        if status.state != "done" or not action.calibrated:
            return
        rt.calibrating = None
        path = rt.config.calibration
        if path is not None:
            try:
                action.save_calibration(path)
                info["saved"] = str(path)
                log.info("agent %s: calibration saved to %s", rt.name, path)
            except OSError as exc:
                info["save_error"] = str(exc)
                log.error("agent %s: calibration not saved to %s: %s", rt.name, path, exc)
        rt.last_calibration = info
        pending = rt.pending_starts.pop(action.name, None)
        if pending is not None:
            try:
                rt.agent.start(action.name, weight=pending.weight, duration=pending.duration,
                               priority=pending.priority, mode=pending.mode,
                               location=pending.location, root=pending.root)
                log.info("agent %s: %s started after its calibration", rt.name, action.name)
            except Exception as exc:
                log.error("agent %s: %s could not start after calibration: %s", rt.name,
                          action.name, exc)

    def _publish_skeleton(self, rt: AgentRuntime, now: float) -> None:
        rt.skeleton_version = int(rt.agent.skeleton.version)
        rt.skeleton_sent_at = now
        rt.skeleton_pending = False
        self.publisher.skeleton(rt.name, rt.agent.skeleton)

    def _want_skeleton(self, rt: AgentRuntime, now: float) -> None:
        """Republish ``rt``'s skeleton now, or when its republish interval has passed."""
        if (rt.agent.skeleton.version != rt.skeleton_version
                or now >= rt.skeleton_sent_at + SKELETON_REPUBLISH_INTERVAL_S):
            self._publish_skeleton(rt, now)
        else:
            rt.skeleton_pending = True

    def publish_skeleton(self, name: str) -> Any:
        """The ``get_skeleton`` result (packed, from the publisher's cache); the skeleton is
        republished too, at most once per SKELETON_REPUBLISH_INTERVAL_S."""
        rt = self.agents[name]
        self._want_skeleton(rt, time.monotonic())
        return self.publisher.skeleton_payload(name, rt.agent.skeleton)

    def _subscriptions(self) -> None:
        from mocapd.protocol import topics

        names = list(self.agents)
        wanted: set[str] = set()
        for prefix in self.publisher.subscriptions():
            wanted.update(topics.matching_names(prefix, topics.SKELETON, names))
        now = time.monotonic()
        for name in sorted(wanted):
            self._want_skeleton(self.agents[name], now)

    # -- status --------------------------------------------------------------------------

    def device_statuses(self) -> list[DeviceStatus]:
        out = []
        for name, device in self.devices.items():
            s = device.stats()
            faults = dict(s.faults)
            dropped = self.handover.dropped.get(name, 0)
            if dropped:
                faults["handover_dropped"] = dropped
            out.append(DeviceStatus(name=name, model=s.model, state=s.state,
                                    rate_hz=s.rate_hz, frames=s.frames, faults=faults,
                                    last_frame_age_s=s.last_frame_age_s))
        return out

    @staticmethod
    def action_status(action: Any, weight: float) -> ActionStatus:
        return ActionStatus(name=action.name, kind=action.kind, state=action.state.value,
                            weight=min(1.0, max(0.0, weight)), priority=int(action.priority),
                            mode=action.mode)

    def agent_statuses(self) -> list[AgentStatus]:
        out = []
        for rt in self.agents.values():
            weights = rt.agent.effective_weights()
            out.append(AgentStatus(rt.name, [self.action_status(a, weights[a.name])
                                             for a in rt.agent.actions.values()]))
        return out

    def status_message(self) -> StatusMessage:
        published = dict(self.publisher.published) if self.publisher else {}
        dropped = self.handover.total_dropped() + (self.publisher.dropped if self.publisher
                                                   else 0)
        return StatusMessage(
            seq=0, devices=self.device_statuses(), agents=self.agent_statuses(),
            daemon=DaemonStatus(uptime_s=time.monotonic() - self.started,
                                loop_rate_hz=self.loop_rate_hz, published=published,
                                dropped=dropped, late=self.stats.late,
                                warm_ups=self.stats.rehearsals),
        )

    def status_extras(self) -> dict[str, Any]:
        """Per-agent fields added to the status payload (calibration progress, pending)."""
        out: dict[str, Any] = {}
        for rt in self.agents.values():
            extra: dict[str, Any] = {}
            if rt.last_calibration:
                extra["calibration"] = dict(rt.last_calibration)
            if rt.last_buffer:
                extra["buffer"] = dict(rt.last_buffer)
            if rt.pending_starts:
                extra["waiting_for_calibration"] = sorted(rt.pending_starts)
            if self.outputs.wants(rt.name):
                extra["outputs"] = [o.describe() for o in self.outputs.by_agent[rt.name]]
            if extra:
                out[rt.name] = extra
        return out

    def daemon_extras(self) -> dict[str, Any]:
        """Fields added to ``status.daemon``: the control socket's counters."""
        if self.control is None:
            return {}
        return {"control": self.control.counters(),
                "recordings": self.recording_store.counters()}

    def _publish_status(self, now: float) -> None:
        self._status_dirty = False
        self._last_status = now
        self._status_due = now + self.settings.status_interval
        self.publisher.status(self.status_message(), self.status_extras(),
                              self.daemon_extras())


def _last_endpoint(sock: zmq.Socket, fallback: str) -> str:
    """The endpoint really bound (resolves ``tcp://127.0.0.1:*``)."""
    try:
        value = sock.getsockopt(zmq.LAST_ENDPOINT)
    except zmq.ZMQError:
        return fallback
    text = value.decode() if isinstance(value, bytes) else str(value)
    return text or fallback


__all__ = ["DaemonLoop", "LoopStats"]
