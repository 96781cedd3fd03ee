"""The compiled decoding plans (drivers/xsens/dbc_plan.py) decode exactly as cantools does:
every message of the shipped DBC on edge and random payloads, DBC layouts the plans do
not compile, and the bundled Xsens capture frame for frame through the whole decoder."""

from __future__ import annotations

from importlib import resources

import can
import cantools
import numpy as np
import pytest

from mocapd.drivers.xsens.codec import DBC_PATH, XsensCanDecoder, XsensCanLayout
from mocapd.drivers.xsens.dbc_plan import compile_plans, plan_for

DB = cantools.database.load_file(str(DBC_PATH))
MESSAGES = {m.name: m for m in DB.messages}


def raw_limits(signal) -> tuple[int, int]:
    if signal.is_signed:
        return -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    return 0, (1 << signal.length) - 1


def edge_payloads(message) -> list[bytes]:
    """All-zero and all-one bytes, each signal at its raw minimum and maximum (the others
    at 0 and at their opposite limit), raw -1, 1 and 3 (scale rounding), and 500 random
    payloads."""
    n = message.length
    out = [bytes(n), b"\xff" * n, b"\x7f" + b"\xff" * (n - 1), b"\x80" + bytes(n - 1)]
    for signal in message.signals:
        low, high = raw_limits(signal)
        for value in (low, high, 1, 3, -1 if signal.is_signed else 2):
            for others in ("zero", "opposite"):
                raw = {s.name: (0 if others == "zero" else raw_limits(s)[value <= 0])
                       for s in message.signals}
                raw[signal.name] = value
                out.append(message.encode(raw, scaling=False, strict=False))
    rng = np.random.default_rng(message.frame_id)
    out += [rng.bytes(n) for _ in range(500)]
    return out


def same_values(got: dict, want: dict) -> None:
    assert list(got) == list(want)
    for name in want:
        assert type(got[name]) is type(want[name]), name
        assert got[name] == want[name], name


@pytest.mark.parametrize("name", sorted(MESSAGES))
def test_plan_decodes_every_shipped_message_as_cantools(name):
    message = MESSAGES[name]
    plan = plan_for(message)
    assert plan.compiled, "the shipped DBC's messages are all whole-byte fields"
    assert plan.length == message.length and plan.frame_id == message.frame_id
    for data in edge_payloads(message):
        for scaling in (False, True):
            same_values(plan.decode(data, scaling=scaling),
                        message.decode(data, decode_choices=False, scaling=scaling))
        # a bytearray (what python-can's Message holds) decodes the same
        assert plan.unpack(bytearray(data)) == plan.unpack(data)


def test_quaternion_edge_values_and_scale():
    plan = plan_for(MESSAGES["Quaternion"])
    values = plan.decode(bytes.fromhex("7fff8000ffff0001"))
    assert values == {"Q1": 32767 * 2.0**-15, "Q2": -1.0, "Q3": -(2.0**-15), "Q4": 2.0**-15}
    assert plan.unpack(bytes.fromhex("7642000000 0030fc".replace(" ", ""))) == (
        0x7642, 0, 0, 0x30FC)
    utc = plan_for(MESSAGES["UtcTime"]).decode(bytes([26, 12, 23, 22, 5, 59, 0xFF, 0xFF]))
    assert utc["Year"] == 2026 and type(utc["Year"]) is int
    assert utc["TenthMs"] == 65535 * 0.0001


OTHER_DBC = """VERSION ""
NS_ :
BS_:
BU_: A

BO_ 256 LittleAligned: 8 A
 SG_ Word : 0|16@1- (0.5,-3) [0|0] "" A
 SG_ Level : 16|8@1+ (1,0) [0|0] "" A
 SG_ Count : 32|32@1+ (1,0) [0|0] "" A

BO_ 257 BitFields: 2 A
 SG_ Low : 0|4@1+ (1,0) [0|0] "" A
 SG_ High : 4|12@1- (0.25,0) [0|0] "" A

BO_ 258 Floats: 8 A
 SG_ Value : 7|32@0- (1,0) [0|0] "" A
 SG_ Other : 39|32@0- (2,1) [0|0] "" A

BO_ 259 Mixed: 4 A
 SG_ Big : 7|16@0+ (1,0) [0|0] "" A
 SG_ Little : 16|16@1+ (1,0) [0|0] "" A

BO_ 260 Reversed: 4 A
 SG_ Second : 23|16@0+ (1,0) [0|0] "" A
 SG_ First : 7|16@0- (1,0) [0|0] "" A

BO_ 261 Muxed: 3 A
 SG_ Mux M : 7|8@0+ (1,0) [0|0] "" A
 SG_ A m0 : 15|16@0+ (1,0) [0|0] "" A
 SG_ B m1 : 15|16@0- (1,0) [0|0] "" A

VAL_ 256 Level 0 "off" 1 "on" ;
SIG_VALTYPE_ 258 Value : 1;
SIG_VALTYPE_ 258 Other : 1;
"""


def test_plans_of_other_layouts_decode_as_cantools():
    """Layouts a user's DBC may have: aligned little-endian with offsets and choices,
    floats and signals out of order compile; bit fields, mixed byte orders and
    multiplexed messages keep cantools' decoding. Either way the result is cantools'."""
    db = cantools.database.load_string(OTHER_DBC, database_format="dbc")
    plans = compile_plans(db.messages)
    compiled = {name for name, plan in plans.items() if plan.compiled}
    assert compiled == {"LittleAligned", "Floats", "Reversed"}
    rng = np.random.default_rng(7)
    for message in db.messages:
        plan = plans[message.name]
        payloads = [bytes(message.length), b"\xff" * message.length]
        payloads += [rng.bytes(message.length) for _ in range(300)]
        if message.name == "Muxed":
            payloads = [bytes([m]) + p[1:] for p in payloads for m in (0, 1)]
        for data in payloads:
            for scaling in (False, True):
                want = message.decode(data, decode_choices=False, scaling=scaling)
                got = plan.decode(data, scaling=scaling)
                if message.name == "Floats":  # NaN payloads compare by their bits
                    assert np.array_equal(list(got.values()), list(want.values()),
                                          equal_nan=True)
                    continue
                same_values(got, want)


def capture_messages() -> list[can.Message]:
    ref = resources.files("mocapd.data").joinpath("captures/xsens.log.gz")
    with resources.as_file(ref) as path:
        return [m for m in can.LogReader(str(path)) if m.is_rx]


def same_frames(got: list, want: list) -> None:
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        assert (a.device, a.sequence, a.received_ns, a.device_time, a.has_position) == (
            b.device, b.sequence, b.received_ns, b.device_time, b.has_position)
        for key in ("position", "orientation", "valid", "sample_ns"):
            x, y = getattr(a, key), getattr(b, key)
            assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True), key
        assert a.extras.keys() == b.extras.keys()
        for key, value in b.extras.items():
            assert a.extras[key].dtype == value.dtype, key
            assert np.array_equal(a.extras[key], value), key


@pytest.mark.parametrize("kw", [{"rate_hz": 50.0},
                                {"rate_hz": 50.0, "max_angular_speed": 3.0},
                                {"rate_hz": 100.0, "quat_scale": "32767"}])
def test_bundled_capture_decodes_frame_for_frame_as_with_cantools(kw):
    """The whole decoder over the bundled 12-sensor capture (20 s at 50 Hz) gives the same
    frames and fault counts with the compiled plans as with cantools' own decoding; the
    100 Hz setting makes every step of the 50 Hz stream a lost sample and 3 rad/s rejects
    some turns, so the fault paths are compared too."""
    messages = capture_messages()
    reference = compile_plans(DB.messages, compiled=False)
    layout = XsensCanLayout(sensors=12)
    fast = XsensCanDecoder("xsens", layout, **kw)
    slow = XsensCanDecoder("xsens", layout, plans=reference, **kw)
    assert all(p.compiled for p in fast.plans.values())
    assert not any(p.compiled for p in slow.plans.values())
    got, want = [], []
    for msg in messages:
        stamp = int(msg.timestamp * 1e9)
        got += fast.feed(msg, stamp)
        want += slow.feed(msg, stamp)
    got += fast.flush()
    want += slow.flush()
    assert len(got) > 1000
    same_frames(got, want)
    assert fast.faults.snapshot() == slow.faults.snapshot()


def test_bundled_capture_messages_decode_as_cantools():
    by_id = {layout_id: name for layout_id, (_, name) in XsensCanLayout(sensors=12)
             .table().items()}
    plans = compile_plans(DB.messages)
    checked = 0
    for msg in capture_messages()[:6000]:
        name = by_id.get(msg.arbitration_id)
        if name is None or len(msg.data) != MESSAGES[name].length:
            continue
        same_values(plans[name].decode(msg.data),
                    MESSAGES[name].decode(bytes(msg.data), decode_choices=False))
        checked += 1
    assert checked > 5000
