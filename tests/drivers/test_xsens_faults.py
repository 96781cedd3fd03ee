"""Fault injection on an Xsens MTi bus, at the CAN message level (what an SLCAN line or a
misbehaving node can do): dropped messages, inserted messages, flipped data bits.

Claims checked (docs/devices/xsens-can.md, "What a decoder can see"):
- inserted messages with a foreign id or a wrong DLC are counted exactly
  (``unknown_id``, ``bad_dlc``) and change nothing;
- no wrong sample: every valid sensor reading equals the true sample its SampleTime
  names (orientation within 2 lsb), except a flipped quaternion bit that leaves the norm
  within the quantisation bound, which no decoder can see; the decoder rejects a flipped
  quaternion exactly when its norm leaves the bound, and a SampleTime flip is either
  rejected or below 256 us;
- resync within one record: every sample not touched by a fault is delivered valid.
"""

from __future__ import annotations

import can
import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from mocapd.drivers.xsens.codec import XsensCanDecoder, XsensCanLayout, quaternion_norm_bound
from mocapd.simulators.source import TrackSource
from mocapd.simulators.xsens_can import MtiNode

SENSORS = 3
SAMPLES = 10
PERIOD = 0.01
OUTPUTS = ("SampleTime", "StatusWord", "Quaternion")
LSB = 2.0**-15
BOUND = quaternion_norm_bound(LSB)
OFFSETS_US = [3_000_000, 5_000_000, 7_000_000]


def make_source() -> TrackSource:
    times = np.linspace(0.0, 0.2, 41)
    rates = np.array([3.0, -2.0, 5.0])  # rad/s about x, y, z
    q = np.zeros((len(times), SENSORS, 4))
    q[..., 0] = np.cos(np.outer(times, rates) / 2)
    for i in range(SENSORS):
        q[:, i, 1 + i] = np.sin(times * rates[i] / 2)
    return TrackSource(times, np.zeros((len(times), SENSORS, 3)), q, loop=False)


SOURCE = make_source()
NODES = [MtiNode(i, SOURCE, outputs=OUTPUTS, clock_offset_s=OFFSETS_US[i] * 1e-6)
         for i in range(SENSORS)]
STREAM = []  # (sensor, k, kind, CanFrame) in bus order
for _k in range(SAMPLES):
    for _node in NODES:
        for _kind, _frame in zip(OUTPUTS, _node.sample_frames(_k * PERIOD, _k), strict=True):
            STREAM.append((_node.sensor, _k, _kind, _frame))
TRUTH = np.array([[SOURCE.sample(k * PERIOD).orientation[i] for i in range(SENSORS)]
                  for k in range(SAMPLES)])
LAYOUT = XsensCanLayout(sensors=SENSORS)
FIRST_FAULTABLE = next(j for j, item in enumerate(STREAM) if item[1] == 2)

op = st.tuples(st.sampled_from(["drop", "insert", "flip"]),
               st.integers(FIRST_FAULTABLE, len(STREAM) - 1),
               st.integers(0, 63), st.integers(0, 2**32 - 1))


def stamp(j: int) -> int:
    """Host receive time of stream message j: a sample's messages come back to back
    (100 us apart), samples one output period apart."""
    k = STREAM[j][1]
    first = next(n for n, item in enumerate(STREAM) if item[1] == k)
    return int(k * PERIOD * 1e9) + (j - first) * 100_000


def apply(ops):
    """The corrupted message list and what was done to which sample."""
    drops, flips, inserts = set(), {}, {}
    for kind, pos, bit, seed in ops:
        if kind == "drop":
            drops.add(pos)
        elif kind == "flip":
            length = len(STREAM[pos][3].data)
            flips.setdefault(pos, set()).add(bit % (8 * length))
        else:
            inserts.setdefault(pos, []).append(seed)
    out, times, touched, foreign, bad_dlc = [], [], set(), 0, 0
    flipped_quats, flipped_times = {}, {}
    rng_kinds = ("SampleTime", "StatusWord", "Quaternion")
    lengths = {"SampleTime": 4, "StatusWord": 4, "Quaternion": 8}
    for j, (sensor, k, kind, frame) in enumerate(STREAM):
        for seed in inserts.get(j, []):
            rng = np.random.default_rng(seed)
            choice = seed % 3
            if choice == 0:  # a foreign node
                out.append(can.Message(arbitration_id=0x700 + int(rng.integers(0, 0xFF)),
                                       data=rng.bytes(int(rng.integers(0, 9))),
                                       is_extended_id=False))
                foreign += 1
                continue
            s = int(rng.integers(0, SENSORS))
            name = rng_kinds[int(rng.integers(0, 3))]
            can_id = LAYOUT.can_id(s, name)
            if choice == 1:  # right id, wrong length
                size = int(rng.choice([n for n in range(9) if n != lengths[name]]))
                out.append(can.Message(arbitration_id=can_id, data=rng.bytes(size),
                                       is_extended_id=False))
                bad_dlc += 1
                continue
            out.append(can.Message(arbitration_id=can_id, data=rng.bytes(lengths[name]),
                                   is_extended_id=False))
            # It can spoil the next sample of sensor s whose Quaternion comes after it.
            nxt = next((kk for (ss, kk, kd, _f) in STREAM[j:] if ss == s and kd == "Quaternion"),
                       None)
            if nxt is not None:
                touched.add((s, nxt))
        while len(times) < len(out):
            times.append(stamp(j) - 1000)  # inserted just before message j
        if j in drops:
            touched.add((sensor, k))
            continue
        data = bytearray(frame.data)
        for bit in flips.get(j, ()):
            data[bit // 8] ^= 0x80 >> (bit % 8)
        if j in flips:
            touched.add((sensor, k))
            if kind == "Quaternion":
                flipped_quats[(sensor, k)] = bytes(data)
            elif kind == "SampleTime":
                flipped_times[(sensor, k)] = bytes(data)
        out.append(can.Message(arbitration_id=frame.arbitration_id, data=bytes(data),
                               is_extended_id=False))
        times.append(stamp(j))
    return out, times, touched, foreign, bad_dlc, flipped_quats, flipped_times


def raw_norm(data: bytes) -> float:
    return float(np.linalg.norm(np.frombuffer(data, ">i2").astype(float) * LSB))


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(op, max_size=6))
def test_faults_never_give_a_wrong_sample_and_resync(ops):
    messages, times, touched, foreign, bad_dlc, flipped_quats, flipped_times = apply(ops)
    decoder = XsensCanDecoder("bus", LAYOUT)
    frames = []
    for m, t in zip(messages, times, strict=True):
        frames += decoder.feed(m, t)
    frames += decoder.flush()
    faults = decoder.faults.snapshot()
    assert faults.get("unknown_id", 0) == foreign
    assert faults.get("bad_dlc", 0) == bad_dlc

    delivered = set()
    for frame in frames:
        for i in np.flatnonzero(frame.valid):
            st_us = int(frame.extras["sample_time_us"][i])
            k_real = (st_us - OFFSETS_US[i]) / (PERIOD * 1e6)
            k = round(k_real)
            assert 0 <= k < SAMPLES, (i, st_us)
            if (i, k) in flipped_times:
                assert abs(k_real - k) * PERIOD * 1e6 < 256
            else:
                assert abs(k_real - k) < 1e-6
            assert (i, k) not in delivered, "a sample delivered twice"
            delivered.add((i, k))
            if (i, k) in flipped_quats:
                # Accepted although flipped: only possible inside the norm bound.
                assert abs(raw_norm(flipped_quats[(i, k)]) - 1) <= BOUND
                continue
            np.testing.assert_allclose(frame.orientation[i], TRUTH[k, i], atol=2 * LSB)
    for (i, k), data in flipped_quats.items():
        if abs(raw_norm(data) - 1) > BOUND and (i, k) in delivered:
            raise AssertionError(f"flipped quaternion of {(i, k)} outside the bound accepted")
    for i in range(SENSORS):
        for k in range(SAMPLES):
            if (i, k) not in touched:
                assert (i, k) in delivered, f"untouched sample {(i, k)} lost; ops={ops}"
    if len(delivered) < SENSORS * SAMPLES:
        assert decoder.faults.total() > 0


def _decode(order: list[int], stamps: dict[int, int]) -> tuple[list, XsensCanDecoder]:
    decoder = XsensCanDecoder("bus", LAYOUT)
    frames = []
    for n in order:
        f = STREAM[n][3]
        msg = can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False)
        frames += decoder.feed(msg, stamps.get(n, stamp(n)))
    return frames + decoder.flush(), decoder


def _delivered(frames: list) -> dict[tuple[int, int], np.ndarray]:
    out = {}
    for frame in frames:
        for i in np.flatnonzero(frame.valid):
            k = round((int(frame.extras["sample_time_us"][i]) - OFFSETS_US[i]) / 1e4)
            out[(int(i), k)] = frame.orientation[i]
    return out


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sets(st.integers(FIRST_FAULTABLE, len(STREAM) - 1), max_size=8))
# sensor 0's sample 2 keeps only its SampleTime, sample 3 loses its SampleTime, and a
# single message of the others (sensor 2's StatusWord) is left between them: the rest of
# sample 3 must not complete sample 2 (its orientation a period late)
@example(drops={19, 20, 21, 22, 23, 24, 26, 27})
@example(drops={83, 84, 85, 86, 87, 88, 89})  # the last sample's Quaternion and the others
def test_dropped_messages_are_counted_as_lost_samples_exactly(drops):
    """With drops only, every sample lost between two delivered samples of a sensor is
    counted in ``sample_gap`` (from the SampleTime steps), exactly."""
    frames, decoder = _decode([n for n in range(len(STREAM)) if n not in drops], {})
    delivered = {i: set() for i in range(SENSORS)}
    for frame in frames:
        assert frame.valid[frame.extras["sample_time_us"] >= 0].all()
        for i in np.flatnonzero(frame.valid):
            k_real = (int(frame.extras["sample_time_us"][i]) - OFFSETS_US[i]) / 1e4
            k = round(k_real)
            assert abs(k - k_real) < 1e-6 and k not in delivered[i]
            np.testing.assert_allclose(frame.orientation[i], TRUTH[k, i], atol=2 * LSB)
            delivered[i].add(k)
    hit = {(STREAM[j][0], STREAM[j][1]) for j in drops}
    expected_gaps = 0
    for i in range(SENSORS):
        # A sample that lost only a StatusWord may still be delivered (after 3 in a row the
        # sensor's profile is learnt again); its data is right, which is checked above.
        assert {k for k in range(SAMPLES) if (i, k) not in hit} <= delivered[i]
        last = max(delivered[i])
        expected_gaps += sum(1 for k in range(last) if k not in delivered[i])
    assert decoder.faults["sample_gap"] == expected_gaps
    # (a drop in the capture's last sample has nothing after it to show it)
    if any(STREAM[j][1] < SAMPLES - 1 for j in drops):
        assert decoder.faults.total() > 0


def test_a_late_read_that_splits_a_sample_keeps_it_whole():
    # Sensor 0's SampleTime of sample 2 is read on time; the host then reads 10 ms late,
    # and its read holds sensor 1's SampleTime (the bus interleaved it), the rest of
    # sensor 0's sample and the others', all stamped alike: no bus time passed within
    # the sample.
    k, first = 2, 18
    assert STREAM[first][:3] == (0, k, "SampleTime")
    order = list(range(len(STREAM)))
    order[first + 1], order[first + 2], order[first + 3] = first + 3, first + 1, first + 2
    late = stamp(first) + int(1.0 * PERIOD * 1e9)  # (sample 3 comes after it)
    stamps = {n: late for n in range(first + 1, first + 9)}
    frames, decoder = _decode(order, stamps)
    got = _delivered(frames)
    assert (0, k) in got and decoder.faults["sample_gap"] == 0
    np.testing.assert_allclose(got[(0, k)], TRUTH[k, 0], atol=2 * LSB)
    # and nothing else lost or moved: every sample of every sensor, each its own
    assert set(got) == {(i, j) for i in range(SENSORS) for j in range(SAMPLES)}
    for (i, j), orientation in got.items():
        np.testing.assert_allclose(orientation, TRUTH[j, i], atol=2 * LSB)
    assert decoder.faults["incomplete_sample"] == 0


def test_a_drop_burst_that_leaves_one_message_between_two_samples_splits_them():
    # The hypothesis example, on its own: sensor 0's sample 2 keeps only its SampleTime,
    # sensor 2's StatusWord (received on time) is all that is left between it and the
    # rest of sensor 0's sample 3: sample 2 is lost, not given sample 3's Quaternion.
    drops = {19, 20, 21, 22, 23, 24, 26, 27}
    frames, decoder = _decode([n for n in range(len(STREAM)) if n not in drops], {})
    got = _delivered(frames)
    assert (0, 2) not in got and (0, 3) not in got
    assert decoder.faults["incomplete_sample"] >= 1
