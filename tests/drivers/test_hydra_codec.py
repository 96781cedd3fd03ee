"""Razer Hydra report decoder and the simulator's encoder, against literal reports built
by hand from the layout of docs/devices/hydra.md#hydra-input-report."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.drivers.hydra.codec import NORM_BOUND, HydraDecoder
from mocapd.simulators.hydra import (
    GAMEPAD_COMMAND,
    MOTION_COMMAND,
    command_bytes,
    encode_controller,
    encode_report,
)

# Controller 0: x=-100 mm, y=50, z=-50; quaternion w=1 (saturated 0x7FFF); buttons 0x21
# (bumper + start); joystick (0.5, -0.5); trigger 255.
LEFT = bytes.fromhex("9cff" "3200" "ceff" "ff7f" "0000" "0000" "0000" "21" "0040" "00c0" "ff"
                     "0000")
# Controller 1: x=+100 mm, y=50, z=-50; 90 degrees about y: w = y = 0.70711 -> 0x5A82;
# buttons 0, joystick 0, trigger 0.
RIGHT = bytes.fromhex("6400" "3200" "ceff" "825a" "0000" "825a" "0000" "00" "0000" "0000" "00"
                      "0000")
REPORT = bytes(8) + LEFT + RIGHT
Q90Y = (np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0)


def test_literal_report_decodes():
    dec = HydraDecoder("hydra")
    (frame,) = dec.feed(REPORT, 123)
    assert frame.valid.tolist() == [True, True]
    np.testing.assert_allclose(frame.position, [[-0.1, 0.05, -0.05], [0.1, 0.05, -0.05]])
    np.testing.assert_allclose(frame.orientation[0], (1, 0, 0, 0), atol=1e-12)
    np.testing.assert_allclose(frame.orientation[1], Q90Y, atol=2 / 32768)
    assert frame.extras["buttons"].tolist() == [0x21, 0]
    np.testing.assert_allclose(frame.extras["joystick"], [[0.5, -0.5], [0, 0]])
    np.testing.assert_allclose(frame.extras["trigger"], [1.0, 0.0])
    assert frame.received_ns == 123 and frame.has_position and frame.device_time is None
    assert dec.faults.total() == 0


def test_simulator_encoder_produces_the_literal_report():
    assert encode_controller((-0.1, 0.05, -0.05), (1, 0, 0, 0), 0x21, (0.5, -0.5), 1.0) == LEFT
    assert encode_controller((0.1, 0.05, -0.05), Q90Y) == RIGHT
    pos = np.array([[-0.1, 0.05, -0.05], [0.1, 0.05, -0.05]])
    quat = np.array([(1, 0, 0, 0), Q90Y])
    assert encode_report(pos, quat, (0x21, 0), ((0.5, -0.5), (0, 0)), (1.0, 0.0)) == REPORT


def test_edge_values():
    # -1.0 is exact (0x8000); full-scale position -32.768 m / +32.767 m; negative zero.
    block = encode_controller((-40.0, 40.0, -0.0), (-1, 0, 0, -0.0))
    assert block[:14] == bytes.fromhex("0080" "ff7f" "0000" "0080" "0000" "0000" "0000")
    report = bytes(8) + block + RIGHT
    (frame,) = HydraDecoder("h", hemisphere_tracking=False).feed(report, 0)
    np.testing.assert_allclose(frame.position[0], (-32.768, 32.767, 0.0))
    np.testing.assert_allclose(frame.orientation[0], (-1, 0, 0, 0))


def test_mode_commands_match_protocols_md():
    motion = command_bytes(MOTION_COMMAND)
    assert len(motion) == 91 and motion[0] == 0
    assert {i: b for i, b in enumerate(motion) if b} == {6: 1, 8: 4, 9: 3, 89: 6}
    gamepad = command_bytes(GAMEPAD_COMMAND)
    assert {i: b for i, b in enumerate(gamepad) if b} == {6: 1, 8: 4, 89: 5}


def test_wrong_report_size_counted_and_asks_for_reconnect():
    dec = HydraDecoder("h")
    for size in (0, 51, 53, 64):
        assert dec.feed(bytes(size), 0) == []
    assert dec.faults["bad_report_size"] == 4
    assert dec.reconnect_needed
    dec.reset()
    assert not dec.reconnect_needed


def test_quaternion_norm_rejected_per_controller():
    bad = bytearray(REPORT)
    bad[30 + 6:30 + 8] = (0x4000).to_bytes(2, "little")  # controller 1 w = 0.5
    (frame,) = HydraDecoder("h").feed(bytes(bad), 0)
    assert frame.valid.tolist() == [True, False]
    assert np.isnan(frame.position[1]).all()
    assert pytest.approx(2 / 32768) == NORM_BOUND


def test_hemisphere_calibration_and_flip():
    dec = HydraDecoder("h", max_speed=0)
    pos = np.array([[0.1, 0.05, -0.05], [-0.1, 0.05, -0.05]])  # both mirrored at start
    quat = np.array([(1.0, 0, 0, 0)] * 2)
    (f0,) = dec.feed(encode_report(pos, quat), 0)
    np.testing.assert_allclose(f0.position, -pos)
    # The field's symmetry: the device suddenly reports -p for controller 0.
    raw = np.array([-pos[0], pos[1]])
    (f1,) = dec.feed(encode_report(raw, quat), 4_000_000)
    np.testing.assert_allclose(f1.position, -pos, atol=1e-9)
    assert dec.faults["hemisphere_flip"] == 1


def test_x_flip_frame_is_a_rotation_about_x():
    (frame,) = HydraDecoder("h", frame="x-flip", hemisphere_tracking=False).feed(
        REPORT, 0)
    np.testing.assert_allclose(frame.position[1], (0.1, -0.05, 0.05))
    np.testing.assert_allclose(frame.orientation[1], (Q90Y[0], 0, -Q90Y[2], 0), atol=1e-4)


def test_speed_limit_rejects_a_jump_once_and_keeps_the_hemisphere():
    dec = HydraDecoder("h", max_speed=20.0)
    pos = np.array([[-0.1, 0.05, -0.05], [0.1, 0.05, -0.05]])
    quat = np.array([(1.0, 0, 0, 0)] * 2)
    frames = dec.feed(encode_report(pos, quat), 0)
    jumped = bytearray(encode_report(pos, quat))
    jumped[9] ^= 0x80  # sign bit of controller 0's x: -100 mm -> +32668 mm
    frames += dec.feed(bytes(jumped), 4_000_000)
    frames += dec.feed(encode_report(pos, quat), 8_000_000)
    assert [f.valid.tolist() for f in frames] == [[True, True], [False, True], [True, True]]
    np.testing.assert_allclose(frames[2].position, pos)
    assert dec.faults["jump"] == 1 and dec.faults["hemisphere_flip"] == 0
