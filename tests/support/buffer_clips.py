"""The paper's Figure 16 set-up (section 4.5): "be attentive" then "what's the time", two
keyframe clips that are flawless alone and whose direct transition puts a hand through
the trunk. Shared by the buffer tests and the fine-tuning figures."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from mocapd.actions.keyframe import KeyframeAction
from mocapd.animation.agent import Agent
from mocapd.animation.buffer import PlannedCommand, Sequencer
from mocapd.animation.collision import SelfCollision
from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import Skeleton
from mocapd.io.bvh import write_bvh

RATE = 60.0
TRANSITION = 0.5
TRUNK = ["thorax", "abdomen", "pelvis"]
HANDS = ["l_hand", "r_hand"]

# Figure 16b: hands to the back (shoulders extended, forearms behind the waist).
ATTENTIVE = {"shoulder_flexion": -45, "shoulder_abduction": 10,
             "shoulder_medial_rotation": 40, "elbow_flexion": 60}
# Figure 16d: the left forearm raised in front of the chest, as if reading a watch;
# the right hand stays behind the back.
WATCH = {"l_shoulder_flexion": 40, "l_shoulder_medial_rotation": 50,
         "l_elbow_flexion": 130, "l_elbow_pronation": 30,
         **{f"r_{k}": v for k, v in ATTENTIVE.items()}}


def pose(skeleton: Skeleton, degrees: dict[str, float]) -> np.ndarray:
    """The rest DOF with the named ones set (degrees)."""
    dof = np.array(skeleton.rest_dof)
    for name, value in degrees.items():
        dof[skeleton.dof_index(name)] = math.radians(value)
    return dof


def write_clips(skeleton: Skeleton, folder: Path) -> tuple[str, str]:
    """"Be attentive" (1 s from rest to the hands behind the back, 0.5 s held) and
    "what's the time" (the left forearm in front of the chest, the wrist turning)."""
    rest = np.array(skeleton.rest_dof)
    attentive = pose(skeleton, {f"{s}_{k}": v for s in "lr" for k, v in ATTENTIVE.items()})
    w = np.linspace(0.0, 1.0, 31)[:, None]
    frames_a = np.vstack([(1 - w) * rest + w * attentive, np.repeat(attentive[None], 15, 0)])
    frames_b = np.repeat(pose(skeleton, WATCH)[None], 46, 0)
    wrist = skeleton.dof_index("l_wrist_flexion")
    frames_b[:, wrist] += math.radians(10) * np.sin(2 * math.pi * np.arange(46) / 45)
    a, b = Path(folder) / "be_attentive.bvh", Path(folder) / "whats_the_time.bvh"
    write_bvh(a, skeleton, frames_a, skeleton.rest_gm, 1 / 30)
    write_bvh(b, skeleton, frames_b, skeleton.rest_gm, 1 / 30)
    return str(a), str(b)


def keyframes(skeleton: Skeleton, clips: tuple[str, str]) -> tuple[Any, Any]:
    """The two clips as keyframe actions (no location)."""
    return (KeyframeAction("attentive", skeleton, clip=clips[0], location="off"),
            KeyframeAction("whats_the_time", skeleton, clip=clips[1], location="off"))


def hand_trunk(skeleton: Skeleton) -> SelfCollision:
    """The collision query between the hands and the trunk."""
    return SelfCollision(skeleton, only=(HANDS, TRUNK))


def play(agent: Agent, commands: Any, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Run the agent with the commands: the frame times and their world transforms."""
    sequencer = Sequencer(agent, commands)
    times = np.arange(round(seconds * RATE) + 1) / RATE
    dof, gm = [], []
    for t in times:
        sequencer.run_due(float(t))
        posture = agent.update(float(t))
        dof.append(posture.dof.copy())
        gm.append(posture.gm.copy())
    return times, forward_kinematics(agent.skeleton, np.array(dof), np.array(gm))


def sequence(skeleton: Skeleton, clips: tuple[str, str], plan: Any = None
             ) -> tuple[np.ndarray, np.ndarray, float]:
    """A then B on a real agent, directly or with ``plan``'s buffer: the frame times,
    their (F, N, 4, 4) world transforms and the switch time."""
    agent = Agent("h", skeleton)
    a, b = keyframes(skeleton, clips)
    agent.add_action(a)
    agent.add_action(b)
    switch = a.duration
    commands = [PlannedCommand(0.0, "start", a.name, 1.0, 0.0)]
    if plan is None:
        commands += [PlannedCommand(switch, "stop", a.name, duration=TRANSITION),
                     PlannedCommand(switch, "start", b.name, 1.0, TRANSITION)]
    else:
        plan.install(agent)
        commands += plan.commands(switch)
    times, g = play(agent, commands, switch + 2.5)
    return times, g, switch
