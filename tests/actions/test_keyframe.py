"""The keyframe action: clip time (loop, speed, offset), interpolation, scope, location."""

from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from support import DATA

from mocapd.actions.keyframe import KeyframeAction, shipped_clips
from mocapd.animation.action import (
    ActionParameterError,
    ActionState,
    Param,
    SpecialisedAction,
)
from mocapd.animation.agent import Agent
from mocapd.io.bvh import read_bvh, write_bvh
from mocapd.models.humanoid import build_humanoid
from mocapd.rotations import axis_angle_to_matrix, matrix_to_rotvec, rigid_matrix

CMU = DATA / "cmu_walk.bvh"
FRAME_TIME = 0.1
FRAMES = 11  # clip time 0 .. 1 s
DOF = "l_elbow_flexion"


@pytest.fixture(scope="module")
def human():
    return build_humanoid(1.75)


def _ramp_clip(human, path: Path, frames: int = FRAMES, walk: float = 0.0) -> Path:
    """A clip whose DOF value equals its clip time (rad = s) and whose GM walks ``walk``
    metres along +Z and turns 0.5 rad about Y per second, from the rest placement."""
    t = np.arange(frames) * FRAME_TIME
    dof = np.tile(human.rest_dof, (frames, 1))
    dof[:, human.dof_index(DOF)] = t
    dof[:, human.dof_index("r_knee_flexion")] = 2 * t
    gm = np.tile(human.rest_gm, (frames, 1, 1))
    gm[:, :3, :3] = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 0.5 * t)
    gm[:, 2, 3] += walk * t
    write_bvh(path, human, dof, gm, FRAME_TIME)
    return path


@pytest.fixture(scope="module")
def ramp(human, tmp_path_factory):
    return _ramp_clip(human, tmp_path_factory.mktemp("clips") / "ramp.bvh")


def _play(action: KeyframeAction, times) -> np.ndarray:
    """The action's value of DOF at each time (action started at times[0], no fade)."""
    index = int(np.nonzero(action.scope.dof == action.skeleton.dof_index(DOF))[0][0])
    action.start(weight=1.0, duration=0.0)
    out = []
    for t in times:
        action.execute(t)
        out.append(action.scope.values[index])
    return np.array(out)


TIMES = np.arange(0, 241) / 120.0  # 2 s at 120 Hz: between clip frames and past the end


def test_plays_once_and_holds_the_last_pose(human, ramp):
    values = _play(KeyframeAction("k", human, clip=str(ramp)), TIMES)
    np.testing.assert_allclose(values, np.minimum(TIMES, 1.0), atol=1e-9)


def test_speed_scales_clip_time(human, ramp):
    values = _play(KeyframeAction("k", human, clip=str(ramp), speed=2.0), TIMES)
    np.testing.assert_allclose(values, np.minimum(2 * TIMES, 1.0), atol=1e-9)


def test_start_offset(human, ramp):
    values = _play(KeyframeAction("k", human, clip=str(ramp), start_offset=0.3), TIMES)
    np.testing.assert_allclose(values, np.minimum(0.3 + TIMES, 1.0), atol=1e-9)


def _assert_same_loop_time(values, clip_times):
    """Equal modulo the 1 s loop (at a wrap, the last frame and the first are one pose)."""
    difference = np.mod(values - clip_times + 0.5, 1.0) - 0.5
    np.testing.assert_allclose(difference, 0.0, atol=1e-9)
    assert values.min() >= -1e-9 and values.max() <= 1.0 + 1e-9


def test_loop_wraps_from_the_last_frame_to_the_first(human, ramp):
    values = _play(KeyframeAction("k", human, clip=str(ramp), loop=True, start_offset=0.25),
                   TIMES)
    _assert_same_loop_time(values, 0.25 + TIMES)


def test_backwards_loop(human, ramp):
    values = _play(KeyframeAction("k", human, clip=str(ramp), loop=True, speed=-1.5,
                                  start_offset=0.5), TIMES)
    _assert_same_loop_time(values, 0.5 - 1.5 * TIMES)


def test_speed_change_while_playing_does_not_jump(human, ramp):
    action = KeyframeAction("k", human, clip=str(ramp), loop=True)
    index = int(np.nonzero(action.scope.dof == human.dof_index(DOF))[0][0])
    action.start(weight=1.0, duration=0.0)
    for t in np.arange(0, 31) / 100.0:
        action.execute(t)
    before = action.scope.values[index]
    action.modify(speed=0.5)
    action.execute(0.31)
    assert action.scope.values[index] == pytest.approx(before + 0.005, abs=1e-9)
    assert action.clip_time == pytest.approx(0.305, abs=1e-9)


def test_at_end_stop_fades_out_by_itself(human, ramp):
    agent = Agent("a", human)
    agent.add_action(KeyframeAction("k", human, clip=str(ramp), at_end="stop", release=0.2))
    agent.start("k", duration=0.0)
    states = {}
    for t in np.arange(0, 181) / 120.0:
        agent.update(t)
        states[round(t, 4)] = agent.action("k").state
    assert states[0.5] == ActionState.ACTIVE
    assert states[1.0] == ActionState.STOPPING
    assert states[1.5] == ActionState.STOPPED
    # the DOF stays where the clip ended (Equation 1's remainder)
    assert agent.posture.dof[human.dof_index(DOF)] == pytest.approx(1.0, abs=1e-9)


def test_restart_plays_from_the_offset_again(human, ramp):
    action = KeyframeAction("k", human, clip=str(ramp))
    _play(action, [0.0, 0.4])
    action.stop(duration=0.0)
    action.execute(0.5)
    assert action.state == ActionState.STOPPED
    values = _play(action, [2.0, 2.2])
    np.testing.assert_allclose(values, [0.0, 0.2], atol=1e-9)


def test_interpolates_the_location(human, tmp_path):
    clip = _ramp_clip(human, tmp_path / "walk.bvh", walk=0.8)
    action = KeyframeAction("k", human, clip=str(clip))
    assert action.scope.drives_location and action.location_mode == "absolute"
    action.start(weight=1.0, duration=0.0)
    for t in (0.0, 0.05, 0.37):  # between frames: lerp position, slerp rotation
        action.execute(t)
        gm = action.scope.gm
        np.testing.assert_allclose(gm[:3, 3], human.rest_gm[:3, 3] + [0, 0, 0.8 * t],
                                   atol=1e-9)
        np.testing.assert_allclose(matrix_to_rotvec(gm[:3, :3]), [0, 0.5 * t, 0], atol=1e-9)


def _yaw(angle: float, position) -> np.ndarray:
    return rigid_matrix(axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), angle), position)


class _Placer(SpecialisedAction):
    """Holds the agent at a fixed placement (``where``: x, z and a heading)."""

    kind: ClassVar[str] = "placer"
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("where", "vec3", (0.0, 0.0, 0.0), "x, z (m) and heading (rad)"),
    )

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        return set(), np.zeros(0, dtype=np.intp), True

    def generate(self, t: float) -> None:
        x, z, yaw = self.params["where"]
        self.scope.gm[:] = _yaw(yaw, [x, 0.3, z])


def _placed_agent(human, where) -> Agent:
    agent = Agent("h", human)
    agent.add_action(_Placer("place", human, where=where))
    agent.start("place", duration=0.0, t=0.0)
    agent.update(0.0)
    return agent


def test_offset_location_starts_where_the_agent_stands(human, tmp_path):
    clip = _ramp_clip(human, tmp_path / "walk.bvh", walk=0.8)
    agent = _placed_agent(human, (2.0, -1.0, 1.2))
    agent.add_action(KeyframeAction("k", human, clip=str(clip), location="offset", loop=True))
    assert agent.actions["k"].default_location == "offset"  # the clip's own choice
    agent.stop("place", duration=0.0, t=0.5)
    agent.start("k", duration=0.0, t=0.5)
    height = human.rest_gm[1, 3]
    # floor position and heading from the agent, height (and tilt) from the clip
    np.testing.assert_allclose(agent.update(0.5).gm, _yaw(1.2, [2.0, height, -1.0]),
                               atol=1e-9)
    # 1.5 s later: one lap (0.8 m along Z, a 0.5 rad turn) carried over, then half a lap
    # more: correction @ lap @ clip(0.5)
    correction = _yaw(1.2, [2.0, 0.0, -1.0])
    lap = _yaw(0.5, [0.0, 0.0, 0.8])
    expected = correction @ lap @ _yaw(0.25, [0.0, height, 0.4])
    np.testing.assert_allclose(agent.update(2.0).gm, expected, atol=1e-9)


def test_dynamic_location_follows_the_agent(human, tmp_path):
    """Another action moves the agent 5 m sideways for a while; when it lets go, the
    clip's increments go on from there (no slide back to the clip's own path)."""
    clip = _ramp_clip(human, tmp_path / "walk.bvh", walk=0.8)
    agent = Agent("h", human)
    agent.add_action(KeyframeAction("k", human, clip=str(clip), location="dynamic", loop=True))
    agent.add_action(_Placer("shove", human, where=(5.0, 0.0, 0.0)))
    agent.start("k", duration=0.0, t=0.0)
    np.testing.assert_allclose(agent.update(0.0).gm, human.rest_gm, atol=1e-9)
    agent.start("shove", duration=0.0, t=0.1, priority=1)
    agent.update(0.1)
    agent.stop("shove", duration=0.0, t=0.2)
    at = agent.update(0.2).gm
    np.testing.assert_allclose(at[[0, 2], 3], [5.0, 0.0], atol=1e-9)
    after = agent.update(0.3).gm
    # one step of the clip from there, in the agent's frame as in the clip's own
    height = human.rest_gm[1, 3]
    clip_step = np.linalg.inv(_yaw(0.1, [0.0, height, 0.16])) @ _yaw(0.15, [0.0, height, 0.24])
    np.testing.assert_allclose(np.linalg.inv(at) @ after, clip_step, atol=1e-9)


def test_scope_is_what_the_clip_drives_or_the_chosen_parts(human, ramp):
    full = KeyframeAction("k", human, clip=str(ramp))
    assert full.scope.size == human.n_dof  # a humanoid clip has every joint
    arms = KeyframeAction("k", human, clip=str(ramp), body_parts=["L_U_ARM", "L_L_ARM"])
    expected = np.nonzero(human.body_part_mask(["L_U_ARM", "L_L_ARM"]))[0]
    np.testing.assert_array_equal(arms.scope.dof, expected)
    assert arms.parts == {"L_U_ARM", "L_L_ARM"}
    assert not arms.scope.drives_location  # auto: off when restricted to parts
    located = KeyframeAction("k", human, clip=str(ramp), body_parts=["L_L_ARM"],
                             location="absolute")
    assert located.scope.drives_location and located.conflict_parts == {"L_L_ARM", "GM"}
    off = KeyframeAction("k", human, clip=str(ramp), location="off")
    assert not off.scope.drives_location


def test_arm_clip_takes_over_from_a_full_body_clip(human, ramp, tmp_path):
    other = tmp_path / "still.bvh"
    write_bvh(other, human, np.tile(human.rest_dof, (2, 1)), human.rest_gm, FRAME_TIME)
    agent = Agent("a", human)
    agent.add_action(KeyframeAction("body", human, clip=str(other), loop=True))
    agent.add_action(KeyframeAction("arm", human, clip=str(ramp), body_parts=["L_L_ARM"],
                                    loop=True))
    agent.start("body", duration=0.0)
    agent.update(0.0)
    with pytest.raises(Exception, match="L_L_ARM"):
        agent.start("arm")
    agent.start("arm", duration=0.0, priority=1)
    for t in np.arange(1, 61) / 120.0:
        agent.update(t)
    # the arm's clip time counts from its first frame (t = 1/120 s)
    assert agent.posture.dof[human.dof_index(DOF)] == pytest.approx(0.5 - 1 / 120, abs=1e-9)
    assert agent.posture.dof[human.dof_index("r_knee_flexion")] == pytest.approx(0.0)


def test_foreign_clip_is_refused_without_a_joint_map(human):
    with pytest.raises(ActionParameterError) as err:
        KeyframeAction("walk", human, clip=str(CMU), scale=0.0254)
    message = str(err.value)
    assert "not a humanoid clip" in message and "joint map" in message
    for name in ("Hips", "LHipJoint", "LeftUpLeg"):
        assert name in message


def test_cmu_clip_plays_through_the_cmu_map(human):
    action = KeyframeAction("walk", human, clip=str(CMU), joint_map="cmu", scale=0.0254,
                            loop=True)
    driven = {human.joint(j).name for j in ("l_hip", "l_knee", "r_elbow", "skullbase")}
    for joint in driven:
        assert set(human.joint(joint).dofs) <= set(action.scope.dof.tolist())
    # hands are not in the map: not in the scope
    assert not set(human.body_parts["L_HAND"].tolist()) & set(action.scope.dof.tolist())
    assert action.scope.drives_location
    agent = Agent("a", human)
    agent.add_action(action)
    agent.start("walk", duration=0.0)
    knee = human.dof_index("l_knee_flexion")
    knees, roots = [], []
    for t in np.arange(0, 121) / 60.0:
        posture = agent.update(t)
        assert np.isfinite(posture.dof).all() and np.isfinite(posture.gm).all()
        knees.append(posture.dof[knee])
        roots.append(posture.gm[:3, 3].copy())
    assert np.ptp(knees) > 0.2  # the knee bends and straightens as it walks
    lo, hi = human.dof_limits[knee]
    assert min(knees) >= lo - 1e-12 and max(knees) <= hi + 1e-12
    assert np.ptp(np.array(roots)[:, [0, 2]], axis=0).max() > 0.1  # the root travels


def test_joint_map_from_a_toml_file(human, tmp_path):
    legs_only = tmp_path / "legs.toml"
    legs_only.write_text('name = "legs"\nroot = "Hips"\n[joints]\nLeftUpLeg = "l_hip"\n'
                         'LeftLeg = "l_knee"\nRightUpLeg = "r_hip"\nRightLeg = "r_knee"\n')
    action = KeyframeAction("walk", human, clip=str(CMU), joint_map=str(legs_only),
                            scale=0.0254)
    expected = sorted(d for j in ("l_hip", "l_knee", "r_hip", "r_knee")
                      for d in human.joint(j).dofs)
    assert action.scope.dof.tolist() == expected
    assert action.parts == {"L_THIGH", "L_LEG", "R_THIGH", "R_LEG"}


def test_bad_parameters_are_clear(human, ramp, tmp_path):
    with pytest.raises(ActionParameterError, match="'clip' is required"):
        KeyframeAction("k", human)
    with pytest.raises(ActionParameterError, match=r"shipped clips: .*wave"):
        KeyframeAction("k", human, clip="no-such-clip")
    with pytest.raises(ActionParameterError, match="unknown body part"):
        KeyframeAction("k", human, clip=str(ramp), body_parts=["TAIL"])
    with pytest.raises(ActionParameterError, match="no joint map"):
        KeyframeAction("k", human, clip=str(CMU), joint_map="nope")
    broken = tmp_path / "broken.bvh"
    broken.write_text(ramp.read_text().replace("Frames: 11", "Frames: 12"))
    with pytest.raises(ActionParameterError, match=r"broken.bvh:.*declares 12 frames"):
        KeyframeAction("k", human, clip=str(broken))
    with pytest.raises(ActionParameterError, match="speed"):
        KeyframeAction("k", human, clip=str(ramp), speed="fast")
    with pytest.raises(ActionParameterError, match="fixed at creation"):
        KeyframeAction("k", human, clip=str(ramp)).modify(body_parts=["HEAD"])


def test_created_by_kind_through_the_plugin_entry_point(human):
    agent = Agent("a", human)
    action = agent.create_action("keyframe", "w", clip="wave", loop=True)
    assert isinstance(action, KeyframeAction)
    described = {p["name"] for p in KeyframeAction.describe()["params"]}
    assert {"clip", "joint_map", "loop", "speed", "start_offset", "body_parts",
            "location"} <= described


@pytest.mark.parametrize("name", ["wave", "sway"])
def test_shipped_clips_are_seamless_loops(human, name):
    assert name in shipped_clips()
    clip = read_bvh(KeyframeAction("k", human, clip=name).clip_path)
    np.testing.assert_allclose(clip.frames[-1], clip.frames[0], atol=1e-6)
