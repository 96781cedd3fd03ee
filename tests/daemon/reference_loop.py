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

