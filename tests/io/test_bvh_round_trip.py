"""animate -> BVH -> keyframe playback gives the same postures back, frame by frame."""

import numpy as np
import pytest

from mocapd.io.bvh import read_bvh, write_bvh
from mocapd.scenario.animate import render
from mocapd.scenario.script import load_scenario, parse_scenario
from mocapd.tomlsource import TomlDocument

RATE = 30.0

PLAYBACK = """
rate = {rate}
duration = {duration}
[[agents]]
name = "copy"
[[agents.actions]]
name = "play"
kind = "keyframe"
clip = "{clip}"
[[timeline]]
time = 0.0
action = "play"
command = "start"
duration = 0.0
"""


@pytest.fixture(scope="module")
def original():
    """The demo (five actions, a takeover, a spin of the location) rendered at 30 Hz."""
    return render(load_scenario("demo"), rate=RATE)


@pytest.fixture(scope="module")
def clip(original, tmp_path_factory):
    path = tmp_path_factory.mktemp("round_trip") / "demo.bvh"
    write_bvh(path, original.skeleton, original.dof, original.gm, 1.0 / RATE)
    return path


def _play_back(clip, rate, duration):
    text = PLAYBACK.format(rate=rate, duration=duration, clip=clip)
    return render(parse_scenario(TomlDocument(text, str(clip.parent / "playback.toml"))))


def test_the_bvh_holds_every_frame(original, clip):
    bvh = read_bvh(clip)
    assert bvh.n_frames == original.n_frames == 301
    assert bvh.frame_time == pytest.approx(1.0 / RATE, rel=1e-12)
    assert bvh.joint_names[0] == "global_motion"
    assert all(len(c) == 3 for c in bvh.channels[1:]) and len(bvh.channels[0]) == 6


def test_playback_reproduces_dof_and_gm_frame_by_frame(original, clip):
    copy = _play_back(clip, RATE, original.duration)
    assert copy.n_frames == original.n_frames
    # the demo moves: a round trip of a still posture would prove little
    assert np.ptp(original.dof, axis=0).max() > 0.5
    assert np.ptp(original.gm[:, 0, 0]) > 0.5  # the spin turns the body
    np.testing.assert_allclose(copy.dof, original.dof, rtol=0, atol=1e-9)
    np.testing.assert_allclose(copy.gm, original.gm, rtol=0, atol=1e-9)


def test_playback_at_twice_the_rate_interpolates_between_frames(original, clip):
    copy = _play_back(clip, 2 * RATE, original.duration)
    assert copy.n_frames == 2 * original.n_frames - 1
    np.testing.assert_allclose(copy.dof[::2], original.dof, atol=1e-9)
    np.testing.assert_allclose(copy.dof[1::2], 0.5 * (original.dof[:-1] + original.dof[1:]),
                               atol=1e-9)
    np.testing.assert_allclose(copy.gm[::2], original.gm, atol=1e-9)
    # the location half-way: position midpoint, rotation on the great arc between
    mid_pos = 0.5 * (original.gm[:-1, :3, 3] + original.gm[1:, :3, 3])
    np.testing.assert_allclose(copy.gm[1::2, :3, 3], mid_pos, atol=1e-9)
    relative_before = np.einsum("fji,fjk->fik", original.gm[:-1, :3, :3],
                                copy.gm[1::2, :3, :3])
    relative_after = np.einsum("fji,fjk->fik", copy.gm[1::2, :3, :3],
                               original.gm[1:, :3, :3])
    np.testing.assert_allclose(relative_before, relative_after, atol=1e-9)
