"""Small location drivers and set-ups of the paper's section 4, shared by the tests and
the figures of ``docs/fine-tuning.md`` (``tools/fine_tuning_figures.py``)."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from mocapd.animation.action import Param, SpecialisedAction
from mocapd.animation.agent import Agent
from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import Skeleton

DT = 1 / 60


class LineMover(SpecialisedAction):
    """Places the agent at ``start + velocity * tau``, facing along the velocity."""

    kind: ClassVar[str] = "line-mover"
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("start", "vec3", (0.0, 0.0, 0.0), "first placement"),
        Param("velocity", "vec3", (0.0, 0.0, 1.0), "metres per second"),
    )

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        return set(), np.zeros(0, dtype=np.intp), True

    def generate(self, t: float) -> None:
        tau = t - (self.activated_at or 0.0)
        start, velocity = np.array(self.params["start"]), np.array(self.params["velocity"])
        gm = np.eye(4)
        yaw = math.atan2(velocity[0], velocity[2])
        gm[:3, :3] = [[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0],
                      [-math.sin(yaw), 0, math.cos(yaw)]]
        gm[:3, 3] = start + velocity * tau
        gm[1, 3] = 1.0
        self.scope.gm[:] = gm


S, A = np.array([0.0, 0.0, 0.0]), np.array([5.0, 0.0, -3.0])
TO_C, TO_B = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
C = S + 2.0 * TO_C
INNER_START, INNER_VELOCITY = np.array([4.0, 0.0, -2.0]), np.array([1.5, 0.0, 0.0])


def walk_then_keyframe(skeleton: Skeleton, mode: str,
                        until: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Walk S -> C for 2 s, then a motion recorded at A heading for B, in ``mode``."""
    agent = Agent("h", skeleton)
    agent.add_action(LineMover("walk", skeleton, start=tuple(S), velocity=tuple(TO_C)))
    agent.add_action(LineMover("keyframe", skeleton, start=tuple(A), velocity=tuple(TO_B)))
    agent.start("walk", duration=0.0, t=0.0)
    times, path = [], []
    k = 0
    while k * DT <= until + 1e-9:
        t = k * DT
        if k == round(2.0 / DT):
            agent.stop("walk", duration=0.5, t=t)
            agent.start("keyframe", duration=0.5, t=t, location=mode)
        times.append(t)
        path.append(agent.update(t).gm[:3, 3].copy())
        k += 1
    return np.array(times), np.array(path)


def nested(skeleton: Skeleton, outer_mode: str) -> tuple[np.ndarray, np.ndarray]:
    """The outer motion (recorded at A) in ``outer_mode``; an absolute inner one from
    1 s to 3 s with a higher priority."""
    agent = Agent("h", skeleton)
    agent.add_action(LineMover("outer", skeleton, start=tuple(A), velocity=tuple(TO_B)))
    agent.add_action(LineMover("inner", skeleton, start=tuple(INNER_START),
                               velocity=tuple(INNER_VELOCITY)))
    agent.start("outer", duration=0.0, t=0.0, location=outer_mode)
    times, path = [], []
    for k in range(round(6.0 / DT) + 1):
        t = k * DT
        if k == round(1.0 / DT):
            agent.start("inner", duration=0.3, t=t, priority=1)
        if k == round(3.0 / DT):
            agent.stop("inner", duration=0.3, t=t)
        times.append(t)
        path.append(agent.update(t).gm[:3, 3].copy())
    return np.array(times), np.array(path)


class Swing(SpecialisedAction):
    """The whole body swinging about a horizontal axis through the pelvis, drifting
    forward (a giant swing recorded with the default root)."""

    kind: ClassVar[str] = "swing"
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("amplitude", "float", 0.6, "swing amplitude", unit="rad"),
    )

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        return set(), np.zeros(0, dtype=np.intp), True

    def generate(self, t: float) -> None:
        tau = t - (self.activated_at or 0.0)
        a = self.params["amplitude"] * math.sin(2 * math.pi * 0.5 * tau)
        gm = np.eye(4)
        gm[1:3, 1:3] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
        gm[:3, 3] = [0.0, 1.0 + 0.05 * math.sin(2 * math.pi * tau), 0.1 * tau]
        self.scope.gm[:] = gm


def hanging(skeleton: Skeleton, root: str | None) -> np.ndarray:
    """(F, N, 4, 4) the gymnast's world transforms over 4 s with that root."""
    agent = Agent("gymnast", skeleton)
    agent.create_action("oscillate", "arms", dofs=["r_shoulder_flexion", "l_shoulder_flexion"],
                        amplitude=0.3, offset=2.6, frequency=0.5)
    agent.add_action(Swing("swing", skeleton))
    agent.start("arms", duration=0.0, t=0.0)
    agent.start("swing", duration=0.0, t=0.0, root=root)
    frames = []
    for k in range(round(4.0 / DT) + 1):
        posture = agent.update(k * DT)
        frames.append(forward_kinematics(skeleton, posture.dof, posture.gm))
    return np.array(frames)


class Drift(SpecialisedAction):
    """Moves the agent along ``velocity`` from where it started, turning slowly."""

    kind: ClassVar[str] = "drift"
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("velocity", "vec3", (0.3, 0.0, 0.2), "metres per second"),
        Param("start", "vec3", (0.0, 1.0, 0.0), "first position"),
    )

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        return set(), np.zeros(0, dtype=np.intp), True

    def generate(self, t: float) -> None:
        tau = t - (self.activated_at or 0.0)
        yaw = 0.4 * tau
        gm = np.eye(4)
        gm[:3, :3] = [[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0],
                      [-math.sin(yaw), 0, math.cos(yaw)]]
        gm[:3, 3] = np.array(self.params["start"]) + np.array(self.params["velocity"]) * tau
        self.scope.gm[:] = gm


class Bob(SpecialisedAction):
    """The location bobbing up and down about the rest placement while it travels."""

    kind: ClassVar[str] = "bob"
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("amplitude", "float", 0.06, "metres", 0.0, 1.0),
        Param("frequency", "float", 0.45, "Hz", 0.0, 10.0),
    )

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        return set(), np.zeros(0, dtype=np.intp), True

    def generate(self, t: float) -> None:
        gm = np.array(self.skeleton.rest_gm)
        gm[1, 3] += self.params["amplitude"] * math.sin(2 * math.pi * self.params["frequency"] * t)
        gm[0, 3] += 0.2 * t
        self.scope.gm[:] = gm
