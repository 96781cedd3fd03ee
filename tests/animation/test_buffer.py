"""Buffer actions (paper 4.5, Figure 16): "be attentive" then "what's the time"."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support.buffer_clips import (
    ATTENTIVE,
    RATE,
    TRANSITION,
    WATCH,
    hand_trunk,
    keyframes,
    play,
    pose,
    sequence,
    write_clips,
)

from mocapd.actions.keyframe import KeyframeAction
from mocapd.animation.action import ActionParameterError, ActionState
from mocapd.animation.agent import Agent
from mocapd.animation.buffer import (
    RestLeadIn,
    RestPoseAction,
    concerned_parts,
    plan_buffer,
)
from mocapd.animation.collision import SelfCollision
from mocapd.io.bvh import write_bvh


@pytest.fixture
def clips(humanoid, tmp_path):
    return write_clips(humanoid, tmp_path)


def sequence_depth(skeleton, clips, plan=None, query=None) -> float:
    """The largest hand-trunk penetration over the whole sequence on a real agent."""
    _, g, _ = sequence(skeleton, clips, plan)
    return float((query or hand_trunk(skeleton)).depths(g).max())


def test_each_clip_alone_is_flawless(humanoid, clips):
    query = SelfCollision(humanoid)
    for action in keyframes(humanoid, clips):
        agent = Agent("h", humanoid)
        agent.add_action(action)
        agent.start(action.name, duration=TRANSITION)
        _, g = play(agent, [], action.duration + TRANSITION)
        assert query.depths(g).max() < 0.0, action.name


def test_the_direct_transition_puts_a_hand_through_the_trunk_and_the_buffer_clears_it(
        humanoid, clips):
    a, b = keyframes(humanoid, clips)
    plan = plan_buffer(humanoid, a, b, transition=TRANSITION, rate=RATE)
    assert plan.direct.collides
    assert plan.buffer == "action" and plan.cleared
    assert {"L_U_ARM", "L_L_ARM"} <= set(plan.parts)
    assert not {"R_U_ARM", "R_L_ARM", "HEAD"} & set(plan.parts)  # only what collides
    assert plan.direct.pairs[0][:2] == ("pelvis", "l_hand")
    # the given actions were only copied, never run
    assert a.state == ActionState.CREATED and b.state == ActionState.CREATED
    # measured on a real agent over the whole sequence
    without = sequence_depth(humanoid, clips)
    with_buffer = sequence_depth(humanoid, clips, plan)
    print(f"hand-trunk penetration: {1000 * without:.1f} mm direct, "
          f"{1000 * with_buffer:.1f} mm with the rest-pose buffer")
    assert without > 0.02  # the left hand goes 2 cm and more into the pelvis
    assert with_buffer <= 0.0
    # and no other pair of the body collides either
    assert sequence_depth(humanoid, clips, plan, SelfCollision(humanoid)) <= 0.0


def test_the_rest_frame_merged_into_the_second_clip_also_clears_it(humanoid, clips):
    a, b = keyframes(humanoid, clips)
    plan = plan_buffer(humanoid, a, b, transition=TRANSITION, rate=RATE, strategy="frame")
    assert plan.buffer == "frame" and plan.cleared
    assert plan.direct.max_depth > 0.02 and plan.buffered.max_depth <= 0.0
    assert isinstance(plan.buffer_action, RestLeadIn)
    # B starts on time (through its lead-in), no action in between
    cmds = plan.commands(a.duration)
    assert [(c.command, c.action) for c in cmds] == [
        ("stop", "attentive"), ("start", "whats_the_time-rest-lead-in")]
    with_frame = sequence_depth(humanoid, clips, plan)
    print(f"hand-trunk penetration with the merged rest frame: {1000 * with_frame:.1f} mm")
    assert with_frame <= 0.0


def test_auto_reports_what_it_tried(humanoid, clips):
    a, b = keyframes(humanoid, clips)
    plan = plan_buffer(humanoid, a, b, transition=TRANSITION, rate=RATE)
    summary = plan.describe()
    assert summary["buffer"] == "action" and summary["cleared"] is True
    assert summary["direct_max_depth_mm"] > 20.0
    assert summary["buffered_max_depth_mm"] <= 0.0
    assert list(summary["tried_mm"]) == ["action"]
    cmds = plan.commands(2.0)
    assert [(c.time, c.command, c.action) for c in cmds] == [
        (2.0, "stop", "attentive"), (2.0, "start", "attentive-whats_the_time-rest"),
        (2.5, "stop", "attentive-whats_the_time-rest"), (2.5, "start", "whats_the_time")]


def test_no_buffer_when_the_direct_transition_is_clear(humanoid, clips, tmp_path):
    a, _ = keyframes(humanoid, clips)
    near = pose(humanoid, {f"{s}_{k}": v for s in "lr" for k, v in ATTENTIVE.items()})
    near[humanoid.dof_index("head_flexion")] = 0.3
    path = tmp_path / "nod.bvh"
    write_bvh(path, humanoid, np.repeat(near[None], 10, 0), humanoid.rest_gm, 1 / 30)
    b = KeyframeAction("nod", humanoid, clip=str(path), location="off")
    plan = plan_buffer(humanoid, a, b, transition=TRANSITION, rate=RATE)
    assert plan.buffer == "none" and plan.cleared and plan.buffer_action is None
    assert plan.direct.max_depth < 0.0
    off = plan_buffer(humanoid, *keyframes(humanoid, clips), strategy="off")
    assert off.buffer == "none" and not off.cleared


def test_rest_pose_action_holds_the_rest_values(humanoid):
    agent = Agent("h", humanoid)
    agent.create_action("oscillate", "arm", dofs=["l_elbow_flexion"], amplitude=0.5,
                        offset=1.0, frequency=0.0, phase=math.pi / 2)
    rest = agent.add_action(RestPoseAction("rest", humanoid, body_parts=["L_L_ARM"]))
    agent.start("arm", duration=0.0)
    elbow = humanoid.dof_index("l_elbow_flexion")
    assert agent.update(0.0).dof[elbow] == pytest.approx(1.5)
    agent.stop("arm", duration=0.2)
    agent.start("rest", duration=0.2)
    for k in range(1, 20):
        posture = agent.update(k * 0.02)
    assert posture.dof[elbow] == pytest.approx(humanoid.rest_dof[elbow], abs=1e-12)
    assert rest.parts == frozenset({"L_L_ARM"})
    with pytest.raises(ActionParameterError, match="unknown body part"):
        RestPoseAction("bad", humanoid, body_parts=["WINGS"])


def test_rest_lead_in_holds_then_leads_in_then_plays_the_clip_late(humanoid, clips):
    inner = KeyframeAction("watch", humanoid, clip=clips[1], location="off")
    lead_in = RestLeadIn("watch-lead-in", inner, lead=0.4, hold=0.2, parts=["L_L_ARM"])
    agent = Agent("h", humanoid)
    agent.add_action(lead_in)
    elbow = humanoid.dof_index("l_elbow_flexion")
    shoulder = humanoid.dof_index("l_shoulder_flexion")
    first = pose(humanoid, WATCH)
    agent.start("watch-lead-in", duration=0.0)
    seen = {}
    for k in range(0, 61):
        t = k / 60
        seen[k] = agent.update(t).dof.copy()
    assert seen[6][elbow] == pytest.approx(0.0)                      # held at rest (0.1 s)
    assert seen[24][elbow] == pytest.approx(0.5 * first[elbow])      # half way (0.4 s)
    assert seen[6][shoulder] == pytest.approx(first[shoulder])       # not a merged part
    # after hold + lead (0.6 s) the clip plays with its clock 0.6 s late
    assert lead_in.inner.clip_time == pytest.approx(1.0 - 0.6, abs=1e-9)
    with pytest.raises(ActionParameterError, match="lead"):
        RestLeadIn("x", KeyframeAction("w2", humanoid, clip=clips[1]), lead=0.0)


def test_concerned_parts_follow_the_tree_path(humanoid):
    every = set(humanoid.body_part_names)
    parts = concerned_parts(humanoid, [("pelvis", "l_hand")], every)
    # pelvis up to the spine base, down the spine to the thorax, out along the left arm
    assert set(parts) == {"PELVIS", "ABDOMEN", "THORAX", "L_U_ARM", "L_L_ARM", "L_FIST"}
    only_arm = concerned_parts(humanoid, [("pelvis", "l_hand")], {"L_U_ARM", "L_L_ARM"})
    assert only_arm == ("L_U_ARM", "L_L_ARM")


def test_planning_errors(humanoid, clips):
    a, b = keyframes(humanoid, clips)
    with pytest.raises(ActionParameterError, match="strategy"):
        plan_buffer(humanoid, a, b, strategy="pray")
    with pytest.raises(ActionParameterError, match="transition"):
        plan_buffer(humanoid, a, b, transition=0.0)
