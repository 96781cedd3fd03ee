"""The faster routines of the per-frame path give what the general ones give.

Each fast path (single-posture FK, the cached blend layout, one-matrix quaternion, the
schema's scalar checks) is compared with the general routine on random inputs.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.animation.agent import Agent
from mocapd.animation.blending import mix_weights, priority_levels
from mocapd.animation.kinematics import KinematicState, forward_kinematics, local_transforms
from mocapd.models.humanoid import build_humanoid
from mocapd.rotations import matrix_to_quat, matrix_to_quat_single, quat_to_matrix

RNG = np.random.default_rng(20261213)


def _random_rotations(n: int) -> np.ndarray:
    q = RNG.normal(size=(n, 4))
    return quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


def test_matrix_to_quat_single_matches_matrix_to_quat() -> None:
    rotations = _random_rotations(2000)
    # and the awkward ones: half turns about each axis (three candidates tie), identity
    special = np.array([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                        np.diag([-1.0, -1, 1])])
    for r in np.concatenate([rotations, special]):
        expected = matrix_to_quat(r)
        got = matrix_to_quat_single(r)
        assert got.shape == (4,)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)
        assert got[0] >= 0


def test_matrix_to_quat_single_of_a_bad_matrix_is_that_of_matrix_to_quat() -> None:
    with np.errstate(invalid="ignore"):
        for bad in (np.full((3, 3), np.nan), np.zeros((3, 3)), np.diag([np.inf, 1, 1])):
            np.testing.assert_array_equal(matrix_to_quat_single(bad), matrix_to_quat(bad))


def test_single_posture_fk_matches_the_batch_path(fk_path, same_fk) -> None:
    human = build_humanoid()
    lo, hi = human.dof_limits.T
    dofs = RNG.uniform(lo, hi, (20, human.n_dof))
    gms = np.tile(np.eye(4), (20, 1, 1))
    gms[:, :3, :3] = _random_rotations(20)
    gms[:, :3, 3] = RNG.normal(size=(20, 3))
    # batches of 2 go through the broadcasting pointer-jumping path, 20 through levels
    pairs = forward_kinematics(human, dofs.reshape(10, 2, -1), gms.reshape(10, 2, 4, 4))
    levels = forward_kinematics(human, dofs, gms)
    local_batch = local_transforms(human, dofs[:2], gms[:2])
    state = KinematicState(human)
    for i in range(20):
        one = forward_kinematics(human, dofs[i], gms[i])
        np.testing.assert_allclose(one, pairs.reshape(20, *one.shape)[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(one, levels[i], rtol=0, atol=1e-12)
        state.update(dofs[i], gms[i])
        same_fk(state.global_, one)  # the numpy path to the bit, the kernel to 1e-12
        if i < 2:
            np.testing.assert_array_equal(local_transforms(human, dofs[i], gms[i]),
                                          local_batch[i])


def _mix_weights_reference(own: np.ndarray, presence: np.ndarray, priority: np.ndarray):
    """The level loop written out with boolean masks, then the occupancy (docs/blending.md)."""
    effective = np.empty_like(own)
    free = np.ones(own.shape[1])
    for level in sorted(set(priority.tolist()))[::-1]:
        rows = priority == level
        layer = own[rows]
        total = layer.sum(axis=0)
        effective[rows] = layer * (free / np.maximum(total, 1.0))
        free = free * (1.0 - np.minimum(total, 1.0))
    used = effective.sum(axis=0)
    occupied = np.array([min(p, 1.0) if u > 1e-12 else 0.0
                         for p, u in zip(presence.sum(axis=0), used, strict=True)])
    scale = np.array([o / u if u > 1e-12 else 0.0 for o, u in zip(occupied, used, strict=True)])
    return effective * scale, 1.0 - occupied


@pytest.mark.parametrize("n_levels", [1, 2, 4])
def test_mix_weights_with_cached_levels_matches_the_reference(n_levels: int) -> None:
    for _ in range(50):
        actions = int(RNG.integers(1, 7))
        own = RNG.uniform(0, 1, (actions, 30)) * (RNG.uniform(size=(actions, 30)) < 0.7)
        priority = RNG.integers(0, n_levels, actions)
        presence = np.where(own > 0, RNG.uniform(0, 1, own.shape) ** 0.3, 0.0)
        ref_eff, ref_free = _mix_weights_reference(own, presence, priority)
        for levels in (None, priority_levels(priority)):
            eff, free = mix_weights(own, presence, priority, levels)
            np.testing.assert_allclose(eff, ref_eff, rtol=0, atol=1e-15)
            np.testing.assert_allclose(free, ref_free, rtol=0, atol=1e-15)


def _scripted_agent(name: str, human) -> Agent:
    agent = Agent(name, human)
    agent.create_action("oscillate", "arm", parts=["L_U_ARM", "L_L_ARM"], amplitude=0.4)
    agent.create_action("oscillate", "arm2", parts=["L_L_ARM"], amplitude=0.2, frequency=0.7)
    agent.create_action("breathing", "breath")
    agent.create_action("spin", "spin", speed=0.5)
    agent.create_action("spin", "spin2", speed=-0.3)
    return agent


def test_cached_blend_layout_gives_the_rebuilt_layout_result() -> None:
    """The agent reuses its dense buffers while the blended set is unchanged; an agent
    that rebuilds them every frame must publish the same postures through starts,
    a priority takeover, stops and fades."""
    human = build_humanoid()
    cached, fresh = _scripted_agent("cached", human), _scripted_agent("fresh", human)
    script = {0: [("start", "arm", {"duration": 0.1}), ("start", "breath", {}),
                  ("start", "spin", {"duration": 0.0})],
              10: [("start", "arm2", {"priority": 3, "duration": 0.05})],
              20: [("start", "spin2", {"duration": 0.2, "weight": 0.5, "priority": 2})],
              35: [("stop", "arm2", {"duration": 0.05})],
              50: [("stop", "spin", {"duration": 0.0})]}
    for frame in range(70):
        for agent in (cached, fresh):
            for command, name, kwargs in script.get(frame, []):
                getattr(agent, command)(name, **kwargs)
        fresh._layout = None
        t = frame / 60.0
        a, b = cached.update(t), fresh.update(t)
        np.testing.assert_array_equal(a.dof, b.dof)
        np.testing.assert_array_equal(a.gm, b.gm)
        assert cached.effective_weights() == fresh.effective_weights()


def _random_posture(joints: bool, dtype=np.float64):
    from mocapd.protocol.schema import ActionInfo, PostureMessage, Stamps

    n = int(RNG.integers(1, 140))
    q = RNG.normal(size=4)
    return PostureMessage(
        agent="alice", seq=int(RNG.integers(0, 2**40)), skeleton_version=int(RNG.integers(5)),
        dof=RNG.normal(size=n).astype(dtype), gm_position=RNG.normal(size=3),
        gm_quaternion=q / np.linalg.norm(q),
        joints=RNG.normal(size=(int(RNG.integers(1, 150)), 3)) if joints else None,
        actions=[ActionInfo("live", "live-mocap", "active", float(RNG.uniform()))],
        stamps=Stamps(receive_ns=int(RNG.integers(2**62)), publish_ns=12),
    )


@pytest.mark.parametrize("joints", [False, True])
def test_posture_fast_encode_and_decode_match_the_general_routines(joints: bool) -> None:
    from mocapd.protocol import schema

    for dtype in (np.float64, np.float32):
        for _ in range(40):
            msg = _random_posture(joints, dtype)
            fast: dict = {}
            general: dict = {}
            assert schema._pack_posture_arrays_fast(fast, np.asarray(msg.dof), msg.gm_position,
                                                    msg.gm_quaternion, msg.joints)
            schema._pack_posture_arrays(general, np.asarray(msg.dof), msg.gm_position,
                                        msg.gm_quaternion, msg.joints)
            assert list(fast) == list(general)
            assert fast == general
            payload = msg.to_payload()
            decoded = schema._posture_fast_path(payload)
            assert decoded is not None
            # the general reader on the same payload (a Mapping that is not a dict
            # skips the fast path)
            from types import MappingProxyType

            reference = schema.PostureMessage.from_payload(MappingProxyType(payload))
            for name in ("agent", "seq", "skeleton_version", "actions", "stamps"):
                assert getattr(decoded, name) == getattr(reference, name)
            for name in ("dof", "gm_position", "gm_quaternion", "joints"):
                a, b = getattr(decoded, name), getattr(reference, name)
                if b is None:
                    assert a is None
                    continue
                assert a.dtype == b.dtype == np.float32 and a.flags.writeable
                np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("change", [
    {"seq": True}, {"seq": -1}, {"n_dof": 3}, {"agent": "bad name"}, {"v": [2, 0]},
    {"dof": "text"}, {"gm_quaternion": np.array([1.0, 1, 0, 0], "<f4").tobytes()},
    {"dof": np.full(4, np.nan, "<f4").tobytes()}, {"stamps": {"publish_ns": -5}},
    {"actions": [{"name": "a", "kind": "k", "state": "active", "weight": 1.5}]},
    {"actions": [{"name": "a", "kind": "k", "state": "active", "weight": True}]},
    {"skeleton_version": 2**64},
])
def test_posture_fast_decode_leaves_every_defect_to_the_general_reader(change: dict) -> None:
    from mocapd.protocol import schema

    payload = {"v": [1, 0], "seq": 1, "agent": "alice", "skeleton_version": 0, "n_dof": 4,
               "dof": np.zeros(4, "<f4").tobytes(),
               "gm_position": np.zeros(3, "<f4").tobytes(),
               "gm_quaternion": np.array([1.0, 0, 0, 0], "<f4").tobytes()}
    assert schema._posture_fast_path(payload) is not None
    payload.update(change)
    assert schema._posture_fast_path(payload) is None
    with pytest.raises(schema.ProtocolError):
        schema.PostureMessage.from_payload(payload)


def test_one_level_mix_on_concatenated_scopes_matches_the_dense_mix() -> None:
    """blend_one_level (the agent's fast path) against mix_weights + blend_values on
    dense matrices, to the last bit, for random scopes (some driving the location)."""
    from types import SimpleNamespace

    from mocapd.animation.agent import _Layout
    from mocapd.animation.blending import blend_one_level, blend_values

    n = 40
    for _ in range(200):
        actions = []
        for _ in range(int(RNG.integers(1, 6))):
            dof = RNG.choice(n, size=int(RNG.integers(0, n)), replace=False)
            moves = bool(RNG.integers(2))
            scope = SimpleNamespace(dof=dof, drives_location=moves, size=len(dof))
            actions.append(SimpleNamespace(scope=scope, priority=0, location_track=None))
        layout = _Layout((), actions, n)
        own_flat = RNG.uniform(0, 1, len(layout.own_cols)) * (
            RNG.uniform(size=len(layout.own_cols)) < 0.8)
        presence_flat = np.where(own_flat > 0, RNG.uniform(0, 1, len(own_flat)) ** 0.3, 0.0)
        values = RNG.normal(size=len(layout.value_cols))
        previous = RNG.normal(size=n)
        flat, free, base = blend_one_level(own_flat, presence_flat, layout.own_cols,
                                           layout.value_cols, layout.value_pos, values,
                                           previous)

        own = np.zeros((len(actions), n + 1))
        own[layout.own_rows, layout.own_cols] = own_flat
        presence = np.zeros((len(actions), n + 1))
        presence[layout.own_rows, layout.own_cols] = presence_flat
        dense_values = np.zeros((len(actions), n))
        dense_values[layout.value_rows, layout.value_cols] = values
        effective, dense_free = mix_weights(own, presence, layout.priority)
        dense_base = blend_values(previous, dense_values, effective[:, :n],
                                  dense_free[:n])
        np.testing.assert_array_equal(flat, effective[layout.own_rows, layout.own_cols])
        np.testing.assert_array_equal(flat[layout.location_pos],
                                      effective[layout.mover_cols, n])
        np.testing.assert_array_equal(free, dense_free)
        np.testing.assert_array_equal(base, dense_base)


def test_name_check_with_its_cache_gives_the_pattern_verdict() -> None:
    from mocapd.protocol import schema

    names = ["alice", "bob-2", "x" * 64, "x" * 65, "", "a b", "é", "a.b", "A_z-9"]
    for _ in range(2):  # the second round answers valid names from the cache
        for name in names:
            expected = schema.NAME_PATTERN.fullmatch(name) is not None
            assert schema.is_valid_name(name) is expected
    assert not schema.is_valid_name(None) and not schema.is_valid_name(b"alice")
    assert "a b" not in schema._VALID_NAMES and "alice" in schema._VALID_NAMES
    assert len(schema._VALID_NAMES) <= schema._VALID_NAMES_MAX
