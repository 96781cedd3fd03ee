"""glTF export (``mocapd/io/gltf.py``, ``animate --gltf``, ``convert --gltf``), checked
with an independent reader: pygltflib parses the GLB, this file reads the accessors
from the binary chunk and rebuilds every joint's world position from the node hierarchy
and the sampled animation, to compare with the humanoid's own forward kinematics."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from mocapd.animation.kinematics import forward_kinematics
from mocapd.cli.main import main
from mocapd.io.gltf import gltf_bytes, write_gltf
from mocapd.io.retarget_bones import bone_layout

pygltflib = pytest.importorskip("pygltflib")

_COMPONENTS = {5126: np.float32, 5123: np.uint16, 5125: np.uint32, 5121: np.uint8}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


@pytest.fixture(scope="module")
def skeleton():
    from mocapd.models.humanoid import build_humanoid

    return build_humanoid()


def moving_clip(skeleton, frames=90, rate=60.0, seed=3):
    """Every DOF swinging with its own phase (up to +-1.2 rad), the GM walking a circle
    and turning about Y and tilting: large rotations, so a wrong order or sign shows."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / rate
    amp = rng.uniform(0.2, 1.2, skeleton.n_dof)
    phase = rng.uniform(0, 2 * np.pi, skeleton.n_dof)
    dof = amp * np.sin(2 * np.pi * 0.7 * t[:, None] + phase)
    gm = np.repeat(np.asarray(skeleton.rest_gm, dtype=np.float64)[None], frames, axis=0)
    yaw, tilt = 2.5 * t, 0.4 * np.sin(3 * t)
    cy, sy, ct, st = np.cos(yaw), np.sin(yaw), np.cos(tilt), np.sin(tilt)
    ry = np.zeros((frames, 3, 3))
    ry[:, 0, 0], ry[:, 0, 2], ry[:, 1, 1], ry[:, 2, 0], ry[:, 2, 2] = cy, sy, 1, -sy, cy
    rx = np.zeros((frames, 3, 3))
    rx[:, 0, 0], rx[:, 1, 1], rx[:, 1, 2], rx[:, 2, 1], rx[:, 2, 2] = 1, ct, -st, st, ct
    gm[:, :3, :3] = ry @ rx
    gm[:, 0, 3] = 1.5 * np.sin(t)
    gm[:, 2, 3] = 1.5 * np.cos(t) - 1.5
    return t, dof, gm


class Glb:
    """A GLB read with pygltflib; accessors decoded from its binary chunk here."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.gltf = pygltflib.GLTF2.load_from_bytes(data)
        self.blob = self.gltf.binary_blob()

    def accessor(self, index: int) -> np.ndarray:
        acc = self.gltf.accessors[index]
        view = self.gltf.bufferViews[acc.bufferView]
        assert view.byteStride is None  # tightly packed
        dtype = np.dtype(_COMPONENTS[acc.componentType]).newbyteorder("<")
        width = _WIDTH[acc.type]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        size = acc.count * width * dtype.itemsize
        assert (acc.byteOffset or 0) + size <= view.byteLength
        values = np.frombuffer(self.blob, dtype=dtype, count=acc.count * width, offset=start)
        return values.reshape(acc.count, width)


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) x, y, z, w (glTF order) -> (..., 3, 3)."""
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _slerp(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    dot = float(np.dot(a, b))
    if dot < 0:
        b, dot = -b, -dot
    if dot > 0.9995:
        q = a + u * (b - a)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - u) * theta) * a + np.sin(u * theta) * b) / np.sin(theta)


def sample(glb: Glb, t: float) -> dict[tuple[int, str], np.ndarray]:
    """Every animated (node, path) value at time ``t`` (LINEAR: lerp / slerp)."""
    anim = glb.gltf.animations[0]
    out = {}
    for channel in anim.channels:
        sampler = anim.samplers[channel.sampler]
        assert sampler.interpolation == "LINEAR"
        times = glb.accessor(sampler.input)[:, 0].astype(np.float64)
        values = glb.accessor(sampler.output).astype(np.float64)
        k = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1))
        if k == len(times) - 1 or t <= times[0]:
            value = values[k if t > times[0] else 0]
        else:
            u = (t - times[k]) / (times[k + 1] - times[k])
            if channel.target.path == "rotation":
                value = _slerp(values[k], values[k + 1], u)
            else:
                value = values[k] + u * (values[k + 1] - values[k])
        out[(channel.target.node, channel.target.path)] = value
    return out


def world_positions(glb: Glb, t: float) -> dict[str, np.ndarray]:
    """Node name -> world position at ``t``, walking the scene's node tree."""
    animated = sample(glb, t)
    positions: dict[str, np.ndarray] = {}

    def walk(index: int, parent: np.ndarray) -> None:
        node = glb.gltf.nodes[index]
        local = np.eye(4)
        trans = animated.get((index, "translation"), node.translation or [0, 0, 0])
        rot = animated.get((index, "rotation"), node.rotation or [0, 0, 0, 1])
        scale = animated.get((index, "scale"), node.scale or [1, 1, 1])
        local[:3, :3] = _quat_matrix(np.asarray(rot, dtype=np.float64)) * np.asarray(scale)
        local[:3, 3] = trans
        world = parent @ local
        positions[node.name] = world[:3, 3]
        for child in node.children or []:
            walk(child, world)

    for root in glb.gltf.scenes[glb.gltf.scene].nodes:
        walk(root, np.eye(4))
    return positions


def expected_positions(skeleton, dof, gm) -> tuple[list[str], np.ndarray]:
    """Bone names and (F, B, 3) world positions from the humanoid's forward kinematics."""
    layout = bone_layout(skeleton)
    world = forward_kinematics(skeleton, dof, gm)
    return list(layout.names), world[:, layout.nodes][..., :3, 3]


def test_joint_positions_rebuilt_from_the_glb_match_the_humanoid_fk(skeleton):
    t, dof, gm = moving_clip(skeleton)
    glb = Glb(gltf_bytes(skeleton, dof, gm, t))
    names, expected = expected_positions(skeleton, dof, gm)
    worst = 0.0
    for f in range(len(t)):
        got = world_positions(glb, float(t[f]))
        rebuilt = np.array([got[n] for n in names])
        worst = max(worst, float(np.abs(rebuilt - expected[f]).max()))
    assert worst < 1e-4, f"largest joint error {worst:.2e} m"
    assert np.ptp(expected[:, 0], axis=0).max() > 1.0  # the clip does move


def test_between_frames_the_samplers_interpolate_the_motion(skeleton):
    """Halfway between two frames of a smooth clip, the glTF pose lies close to the FK of
    the halfway posture (LINEAR slerps the short way: no sign flip between frames)."""
    t, dof, gm = moving_clip(skeleton, frames=240, rate=240.0)
    glb = Glb(gltf_bytes(skeleton, dof[::2], gm[::2], t[::2]))
    names, expected = expected_positions(skeleton, dof[1::2], gm[1::2])
    for f in (3, 40, 77, 110):
        got = world_positions(glb, float(t[2 * f + 1]))
        rebuilt = np.array([got[n] for n in names])
        assert np.abs(rebuilt - expected[f]).max() < 5e-3


def test_structure_follows_the_gltf_spec(skeleton):
    t, dof, gm = moving_clip(skeleton, frames=37, rate=30.0)
    data = gltf_bytes(skeleton, dof, gm, t, name="alice")
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    json_len, json_type = struct.unpack_from("<II", data, 12)
    bin_len, bin_type = struct.unpack_from("<II", data, 20 + json_len)
    assert json_type == 0x4E4F534A and bin_type == 0x004E4942
    assert json_len % 4 == 0 and bin_len % 4 == 0 and 28 + json_len + bin_len == len(data)
    glb = Glb(data)
    g = glb.gltf
    assert g.asset.version == "2.0"
    assert g.buffers[0].byteLength <= bin_len and g.buffers[0].uri is None
    for view in g.bufferViews:
        assert view.byteOffset % 4 == 0
        assert view.byteOffset + view.byteLength <= g.buffers[0].byteLength
    layout = bone_layout(skeleton)
    bones = layout.n_bones
    assert bones == 69
    skin = g.skins[0]
    assert len(skin.joints) == bones
    assert [g.nodes[j].name for j in skin.joints] == list(layout.names)
    ibm = glb.accessor(skin.inverseBindMatrices)
    assert ibm.shape == (bones, 16)
    anim = g.animations[0]
    assert anim.name == "alice"
    assert len(anim.channels) == bones + 1  # every rotation and the root's translation
    paths = sorted((c.target.node, c.target.path) for c in anim.channels)
    assert paths == sorted([(0, "translation")] + [(b, "rotation") for b in range(bones)])
    inputs = {anim.samplers[c.sampler].input for c in anim.channels}
    assert len(inputs) == 1
    time_acc = g.accessors[inputs.pop()]
    times = glb.accessor(g.animations[0].samplers[0].input)[:, 0]
    assert time_acc.count == len(t) and time_acc.type == "SCALAR"
    assert time_acc.min == [float(times.min())] and time_acc.max == [float(times.max())]
    assert time_acc.max[0] == pytest.approx(t[-1], abs=1e-6)
    for sampler in anim.samplers:
        out = glb.accessor(sampler.output)
        assert len(out) == len(t)
        if out.shape[1] == 4:
            assert np.allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-6)
    # the mesh is skinned to the skeleton and its POSITION has its bounds
    mesh_node = next(n for n in g.nodes if n.mesh is not None)
    assert mesh_node.skin == 0
    prim = g.meshes[mesh_node.mesh].primitives[0]
    pos = glb.accessor(prim.attributes.POSITION)
    acc = g.accessors[prim.attributes.POSITION]
    assert acc.min == pytest.approx(pos.min(axis=0).tolist())
    assert acc.max == pytest.approx(pos.max(axis=0).tolist())
    joints = glb.accessor(prim.attributes.JOINTS_0)
    weights = glb.accessor(prim.attributes.WEIGHTS_0)
    assert len(joints) == len(weights) == len(pos) and len(pos) % 3 == 0
    assert joints.max() < bones and np.allclose(weights.sum(axis=1), 1.0)
    # bound in the rest pose: inverse bind matrix x rest world = identity
    rest = world_positions(glb, -1.0)  # before the clip: the first frame's pose
    assert rest  # (the static node TRS is the rest posture, checked next)
    node_rest = np.eye(4)
    node_rest[:3, 3] = g.nodes[0].translation
    ibm0 = ibm[0].reshape(4, 4).T
    assert np.allclose(ibm0 @ node_rest, np.eye(4), atol=1e-5)


def test_bad_frames_are_refused(skeleton):
    t, dof, gm = moving_clip(skeleton, frames=5)
    with pytest.raises(ValueError, match="times must increase"):
        gltf_bytes(skeleton, dof, gm, t[::-1])
    with pytest.raises(ValueError, match="as many"):
        gltf_bytes(skeleton, dof[:0], gm[:0], t[:0])


def test_write_gltf_keeps_an_existing_file_without_overwrite(tmp_path, skeleton):
    t, dof, gm = moving_clip(skeleton, frames=5)
    out = tmp_path / "a.glb"
    out.write_bytes(b"keep")
    with pytest.raises(FileExistsError):
        write_gltf(out, skeleton, dof, gm, t)
    assert out.read_bytes() == b"keep"
    summary = write_gltf(out, skeleton, dof, gm, t, overwrite=True)
    assert summary.frames == 5 and summary.bones == 69 and out.stat().st_size == summary.size
    assert summary.vertices > 0 and summary.vertices % 3 == 0
    assert not list(tmp_path.glob(".*.part"))


def test_animate_gltf_writes_the_rendered_motion(tmp_path, skeleton, capsys):
    from mocapd.scenario.animate import render
    from mocapd.scenario.script import load_scenario

    out = tmp_path / "demo.glb"
    args = ["animate", "demo", "--rate", "30", "--duration", "3", "--gltf", str(out)]
    assert main(args) == 0
    assert f"wrote {out} (91 frames, 69 bones)" in capsys.readouterr().err
    result = render(load_scenario("demo"), 30.0, 3.0, None, keep_frames=True)
    names, expected = expected_positions(result.skeleton, result.dof, result.gm)
    glb = Glb(out.read_bytes())
    for f in (0, 45, 90):
        got = world_positions(glb, float(result.times[f]))
        assert np.abs(np.array([got[n] for n in names]) - expected[f]).max() < 1e-4
    # an existing file is refused in one line, exit 2, and kept
    before = out.read_bytes()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--gltf: {out} exists (use --overwrite)" in err
    assert out.read_bytes() == before
    assert main([*args, "--overwrite", "--quiet"]) == 0


def test_convert_gltf_writes_the_recording_at_its_sequence_times(tmp_path, skeleton, capsys):
    from cli.test_cli_convert_replay import FRAMES, MOVING, RATE, STEP, write_recording

    rec = write_recording(tmp_path / "take.mcp", skeleton, lose=(20,))
    out = tmp_path / "take.glb"
    facts = tmp_path / "s.json"
    assert main(["convert", str(rec), "--gltf", str(out), "--summary-json", str(facts)]) == 0
    err = capsys.readouterr().err
    summary = json.loads(facts.read_text())
    assert summary["frames"] == FRAMES - 1 and summary["gaps"] == 1 and summary["bones"] == 69
    assert f"{FRAMES - 1} frames of alice to {out}" in err and "1 lost (bridged)" in err
    glb = Glb(out.read_bytes())
    times = glb.accessor(glb.gltf.animations[0].samplers[0].input)[:, 0]
    assert len(times) == FRAMES - 1
    assert times[19] == pytest.approx(19 / RATE, abs=1e-5)
    assert times[20] == pytest.approx(21 / RATE, abs=1e-5)  # the lost 20th leaves a gap
    # the recorded motion: the GM walking along x, one DOF ramping
    dof = np.tile(np.asarray(skeleton.rest_dof, dtype=np.float64), (FRAMES, 1))
    dof[:, MOVING] = STEP * np.arange(FRAMES)
    gm = np.repeat(np.eye(4)[None], FRAMES, axis=0)
    gm[:, 0, 3], gm[:, 1, 3] = 0.01 * np.arange(FRAMES), 0.9
    names, expected = expected_positions(skeleton, dof.astype(np.float32), gm)
    for f in (0, 20, 39):  # 20: bridged halfway between 19 and 21, a straight ramp
        got = world_positions(glb, f / RATE)
        assert np.abs(np.array([got[n] for n in names]) - expected[f]).max() < 1e-4
    assert main(["convert", str(rec), "--gltf", str(out)]) == 2
    assert f"{out} exists (use --overwrite)" in capsys.readouterr().err
    both = tmp_path / "both.glb"
    assert main(["convert", str(rec), "--gltf", str(both), "--bvh", str(tmp_path / "b.bvh")]) == 0
    assert both.read_bytes() == out.read_bytes() and (tmp_path / "b.bvh").stat().st_size
    capsys.readouterr()
    assert main(["convert", str(rec)]) == 2
    assert "give --bvh OUT.bvh, --gltf OUT.glb or both" in capsys.readouterr().err
