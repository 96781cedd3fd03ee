"""FROZEN copy of the ``mocapd.daemon.loop.DaemonLoop`` methods rewritten for fewer calls
per iteration and per evaluation (issue 12): the poll's timeout, the control credit, the
loop rate and what follows an agent's update (stamps, actions, status dirtiness).

Do not edit: ``test_daemon_loop_equivalence.py`` runs these and the current methods side
by side on fake loops and requires identical timeouts, credits, published arguments and
status dirtiness. Each function is the method as it was, unchanged, taking the loop as
``self``.
"""

# ruff: noqa
from __future__ import annotations

import math
import time
from typing import Any

from mocapd.daemon.loop import SKELETON_REPUBLISH_INTERVAL_S, STATUS_MIN_GAP_S, CONTROL_SHARE
from mocapd.io.retarget import bone_stream
from mocapd.protocol.schema import ActionInfo, Stamps

AgentRuntime = SensorTrigger = Any


def _control_wait(self, now: float) -> float:
    """Seconds until the loop may do control work again (0: now)."""
    credit = min(self.control_budget_s,
                 self._control_credit + (now - self._credit_at) * CONTROL_SHARE)
    self._control_credit, self._credit_at = credit, now
    return 0.0 if credit > 0.0 else -credit / CONTROL_SHARE

def _timeout_ms(self, now: float) -> int:
    due = min([rt.due for rt in self.agents.values()] + [self._status_due])
    if self.control is not None:
        wait = self._control_wait(now)
        if wait > 0.0:
            due = min(due, now + wait)  # then the socket is polled again
        elif self.control.pending:
            return 0  # requests read and waiting: answer them in the next iteration
    for rt in self.agents.values():
        if rt.skeleton_pending:
            due = min(due, rt.skeleton_sent_at + SKELETON_REPUBLISH_INTERVAL_S)
    if self._timers:
        due = min(due, self._timers[0][0])
    if self._streams:  # a hosted port's watchdog
        now_ns = time.monotonic_ns()
        due = min(due, now + min(st.timeout_s(now_ns) for st in self._streams.values()))
    if self._status_dirty:
        due = min(due, self._last_status + STATUS_MIN_GAP_S)
    return math.ceil(max(0.0, due - now) * 1000.0)

def loop_rate_hz(self) -> float:
    now = time.monotonic()
    return float(sum(1 for t in self._iteration_times if t > now - 1.0))


def _publish_evaluation(self, rt: AgentRuntime, t: float, trigger: SensorTrigger | None,
                        posture: Any, blend_ns: int) -> None:
    """What follows an agent's update: its schedule, stamps, posture, outputs."""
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
        rt.due = now + max(self.period, 1.5 * min(rt.frame_interval, 1.0))
    if agent.skeleton.version != rt.skeleton_version:
        self._publish_skeleton(rt, time.monotonic())
    stamps = Stamps(blend_ns=blend_ns)
    if trigger is not None:
        frame = trigger.frame
        # the sample time the posture stands for (the live-mocap action's aligned
        # time, on the device's clock mapped to the host's), else the receive time
        sampled = [a.sample_time_ns for a in rt.consumers.values()
                   if a.running and getattr(a, "sample_time_ns", None)]
        stamps.sample_ns = max(sampled) if sampled else frame.received_ns or None
        stamps.receive_ns = frame.received_ns or None
        stamps.decode_ns = frame.decoded_ns or None
        solved = [a.solved_ns for a in rt.consumers.values()
                  if a.running and a.solved_ns]
        stamps.solve_ns = max(solved) if solved else None
    joints = agent.kinematics.joint_positions() if self.settings.publish_joints else None
    weights = agent.effective_weights()
    actions = [ActionInfo(a.name, a.kind, a.state.value, min(1.0, max(0.0, weights[a.name])))
               for a in agent.actions.values() if a.state.value != "stopped"]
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
    self.publisher.posture(agent.name, int(agent.skeleton.version), posture.dof,
                           posture.gm, joints, actions, stamps, bones, timecode)
    if self.outputs.wants(agent.name):
        self.outputs.posture(agent.name, agent.kinematics.global_, t)
    states = tuple((a.name, a.state.value) for a in agent.actions.values())
    if states != rt.action_states:
        rt.action_states = states
        self._status_dirty = True
    if rt.calibrating is not None:
        self._calibration_progress(rt)


# -- issue 12, the hosted streams' round: the methods as they were before the loop read
# the streams' watchdog time and stop flag as attributes (and checked a stream only when
# one of them said so). ``_timeout_ms_with_wait`` is ``DaemonLoop._timeout_ms``,
# ``_read_streams`` ``DaemonLoop._read_streams``, ``stream_check`` and
# ``stream_timeout_s`` ``HostedStream.check`` and ``HostedStream.timeout_s`` (taking the
# stream as ``self``), all unchanged.

def _timeout_ms_with_wait(self, now: float, wait: float | None = None) -> int:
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
    if self._streams:  # a hosted port's watchdog
        now_ns = time.monotonic_ns()
        for st in self._streams.values():
            at = now + st.timeout_s(now_ns)
            if at < due:
                due = at
    if self._status_dirty and self._last_status + STATUS_MIN_GAP_S < due:
        due = self._last_status + STATUS_MIN_GAP_S
    left = due - now
    return math.ceil(left * 1000.0) if left > 0.0 else 0

def _read_streams(self, events: dict[Any, int]) -> bool:
    """Read the hosted ports that are readable (their frames go to the hand-over) and
    hand back those whose watchdog fired, whose read failed or whose device stops;
    whether a read delivered frames (put by this thread: no wake-up of the pipe)."""
    now_ns = time.monotonic_ns()
    fresh = False
    for fd, stream in list(self._streams.items()):
        keep = True
        if fd in events:
            keep = stream.on_readable()
            fresh = fresh or stream.fresh
        if not (keep and stream.check(now_ns)):
            self._unhost(stream)
    return fresh

def stream_check(self, now_ns: int) -> bool:
    """The watchdog and the stop (host thread, every iteration); False: hand it back."""
    stop = self._stop
    if self._ended or (stop.asked if self._flagged else stop.is_set()):
        return False
    if now_ns - self._last_valid > self._watchdog_ns:
        self.stalled = f"no valid reading for {self.device.watchdog_s:g} s"
        return False
    return True

def stream_timeout_s(self, now_ns: int) -> float:
    """Seconds until :meth:`check` must run again (the watchdog's deadline)."""
    left = (self._last_valid + self._watchdog_ns - now_ns) / 1e9
    return left if left > 0.0 else 0.0  # max(0.0, left) without its call
