"""Damaged Flock streams: lost and extra bytes, flipped bits.

The exact claims (docs/devices/flock.md, "Faults"):

1. A record hit by one lost or inserted byte is never emitted; the decoder resumes with
   the next phasing byte, so the record after the damaged one (or the one after that,
   when the lost byte was a phasing byte) decodes again.
2. With faults at least three records apart, ``lost_sync`` equals the number of
   injected drops and inserts (one per broken run), whatever the read chunking.
3. A flipped phasing bit is a framing fault (claim 1). A flip inside a word is caught
   when it moves a quaternion's norm beyond the quantisation bound or makes the address
   byte name no configured bird; otherwise it is invisible to any decoder and may pass.
4. Two faults in one record whose lengths cancel (a drop and an insert, two inserts of
   which one is a phasing byte) leave its framing intact: only plausibility sees them.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support import wait_until

from mocapd.drivers.flock.codec import QUATERNION_NORM_TOLERANCE, FlockDecoder
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.flock import encode_record

BIRDS = 3
ADDRESSES = [2, 3, 4]  # with an ERT at 1
FRAMES = 24
IN = 0.0254


def _pose(k: int, i: int) -> tuple[np.ndarray, np.ndarray]:
    position = np.array([0.3 + 0.003 * k + 0.1 * i, 0.05 * i - 0.002 * k, 0.1])
    angle = 0.3 + 0.05 * k + 0.7 * i
    axis = np.array([0.3 + 0.1 * i, -0.5, 0.8])
    axis /= np.linalg.norm(axis)
    return position, np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def _records(command: int, group: bool) -> list[bytes]:
    out = []
    for k in range(FRAMES):
        for i in range(BIRDS if group else 1):
            p, q = _pose(k, i)
            out.append(encode_record(command, p, q, scale_in=144,
                                     address=ADDRESSES[i] if group else None))
    return out


GROUP_RECORDS = _records(0x5D, group=True)
SOLO_RECORDS = _records(0x59, group=False)


def _decoder(group: bool) -> FlockDecoder:
    if group:
        return FlockDecoder(addresses=ADDRESSES, record_format="pos-quat", scale_in=144)
    return FlockDecoder(record_format="pos-angles", scale_in=144)


def _truth(group: bool) -> tuple[set[tuple[int, bytes, bytes]], int]:
    records = GROUP_RECORDS if group else SOLO_RECORDS
    d = _decoder(group)
    frames = d.feed(b"".join(records) + b"\x80", 0)
    assert len(frames) == FRAMES and all(f.valid.all() for f in frames)
    assert d.faults.total() == 0
    readings = {(i, f.position[i].tobytes(), f.orientation[i].tobytes())
                for f in frames for i in range(f.sensor_count)}
    return readings, len(frames)


GROUP_TRUTH, _ = _truth(True)
SOLO_TRUTH, _ = _truth(False)


def _feed_in_chunks(d: FlockDecoder, data: bytes, cuts: list[int]) -> list:
    frames = []
    last = 0
    for cut in sorted({c % (len(data) + 1) for c in cuts}) + [len(data)]:
        frames += d.feed(data[last:cut], cut)
        last = cut
    return frames + d.feed(b"\x80", len(data) + 1)  # the next record's start


def _wrong_samples(frames: list, truth: set) -> list:
    return [(f.sequence, i) for f in frames for i in np.flatnonzero(f.valid)
            if (int(i), f.position[i].tobytes(), f.orientation[i].tobytes()) not in truth]


@st.composite
def spaced_faults(draw, n_records: int, record_len: int):
    """Drops/inserts in distinct records at least 3 apart, away from both ends."""
    slots = draw(st.lists(st.integers(1, (n_records - 3) // 3), min_size=1, max_size=6,
                          unique=True))
    faults = []
    for slot in sorted(slots):
        record = 3 * slot
        kind = draw(st.sampled_from(["drop", "insert"]))
        offset = draw(st.integers(0, record_len - 1))
        value = draw(st.integers(0, 255))
        faults.append((record, kind, offset, value))
    return faults


def _damage(records: list[bytes], faults) -> bytes:
    out = [bytearray(r) for r in records]
    for record, kind, offset, value in faults:
        if kind == "drop":
            del out[record][offset]
        else:
            out[record].insert(offset, value)
    return b"".join(bytes(r) for r in out)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(group=st.booleans(), data=st.data(), cuts=st.lists(st.integers(0, 5000), max_size=12))
def test_drops_and_inserts_never_give_a_wrong_sample_and_are_counted(group, data, cuts):
    records = GROUP_RECORDS if group else SOLO_RECORDS
    truth = GROUP_TRUTH if group else SOLO_TRUTH
    faults = data.draw(spaced_faults(len(records), len(records[0])))
    d = _decoder(group)
    frames = _feed_in_chunks(d, _damage(records, faults), cuts)
    assert _wrong_samples(frames, truth) == []
    assert d.faults["lost_sync"] == len(faults)
    # resync within the next record: at most the damaged record and, when a phasing
    # byte was lost, the one before it are missing
    valid = sum(int(f.valid.sum()) for f in frames)
    assert valid >= len(records) - 2 * len(faults)


def _flip_is_visible(record: bytes, offset: int, mask: int, group: bool) -> bool:
    """Whether framing or plausibility can see this flip of a pos-quat record."""
    if mask == 0x80:
        return True  # a phasing bit set where it must be clear, or cleared on byte 0
    if group and offset == len(record) - 1:
        return (record[offset] ^ mask) not in ADDRESSES
    if 6 <= offset < 14:  # a quaternion byte
        flipped = bytearray(record)
        flipped[offset] ^= mask
        raw = np.frombuffer(bytes(flipped[6:14]), dtype=np.uint8).astype(np.int32)
        w = (((raw[1::2] & 0x7F) << 9) | ((raw[0::2] & 0x7F) << 2)).astype(np.uint16)
        q = w.view(np.int16) / 32768
        return abs(np.linalg.norm(q) - 1) > QUATERNION_NORM_TOLERANCE
    return False  # a position bit: no decoder can tell (the speed check may)


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_flips_are_rejected_wherever_framing_or_plausibility_can_see_them(data):
    records = GROUP_RECORDS
    slots = data.draw(st.lists(st.integers(1, (len(records) - 3) // 3), min_size=1,
                               max_size=6, unique=True))
    damaged = [bytearray(r) for r in records]
    visible = 0
    framing = 0
    touched: set[int] = set()
    for slot in slots:
        r = 3 * slot
        offset = data.draw(st.integers(0, 14))
        mask = 1 << data.draw(st.integers(0, 7))
        if _flip_is_visible(records[r], offset, mask, True):
            visible += 1
            framing += mask == 0x80
        damaged[r][offset] ^= mask
        touched.add(r)
    d = _decoder(True)
    frames = d.feed(b"".join(bytes(x) for x in damaged) + b"\x80", 0)
    counted = d.faults["lost_sync"] + d.faults["quaternion_norm"] + d.faults["bad_address"]
    assert counted == visible
    assert d.faults["lost_sync"] == framing
    wrong = _wrong_samples(frames, GROUP_TRUTH)
    assert len(wrong) <= len(touched) - visible


@pytest.mark.parametrize("seed", range(4))
def test_fault_injector_rates_on_a_long_stream(seed):
    stream = b"".join(GROUP_RECORDS) * 20
    injector = FaultInjector(drop_rate=0.002, insert_rate=0.002, seed=seed)
    damaged, events = injector.inject(stream)
    d = _decoder(True)
    frames = _feed_in_chunks(d, damaged, list(range(0, len(damaged), 97)))
    # Random faults can hit one record twice; a drop and an insert (or two inserts) in
    # one record can restore its length, and then only plausibility can see them (4.).
    per_record = Counter(e.input_offset // len(GROUP_RECORDS[0]) for e in events)
    doubly_hit = sum(n >= 2 for n in per_record.values())
    assert len(_wrong_samples(frames, GROUP_TRUTH)) <= doubly_hit
    injected = sum(e.kind in ("drop", "insert") for e in events)
    assert injected > 10
    # faults closer than three records can share one broken run
    assert 0.6 * injected <= d.faults["lost_sync"] <= injected
    assert sum(int(f.valid.sum()) for f in frames) >= len(GROUP_RECORDS) * 20 - 2 * injected


def test_lost_phasing_byte_merges_two_records_and_the_next_one_decodes():
    records = SOLO_RECORDS[:4]
    damaged = records[0] + records[1][1:] + records[2] + records[3]
    d = _decoder(False)
    frames = d.feed(damaged + b"\x80", 0)
    assert len(frames) == 2  # records 0 and 1 lost together, 2 and 3 decode
    assert _wrong_samples(frames, SOLO_TRUTH) == []
    assert d.faults["lost_sync"] == 1


def test_live_stream_through_the_fault_injector_gives_only_true_readings():
    """Simulator -> FaultInjector -> pty -> Device: every valid reading is the truth."""
    import queue

    from mocapd.drivers.device import Device, DeviceState
    from mocapd.drivers.flock.driver import FlockDriver
    from mocapd.simulators.flock import FlockSimulator

    # Drops only: a flip in a low bit of a word is invisible to any decoder (claim 3), and
    # an insert plus a drop (or two inserts) in one record can restore its length (4.).
    # Lost bytes alone never make a record-long span (that would take 15 in a row).
    injector = FaultInjector(drop_rate=0.002, seed=3)
    sim = FlockSimulator(birds=3, ert=True, autoconfig_s=0.05).start()
    frames: queue.SimpleQueue = queue.SimpleQueue()
    driver = FlockDriver("flock", {"birds": 3, "ert": True, "point_wait_s": 0.05,
                                   "autoconfig_wait_s": 0.15, "status_wait_s": 0.05,
                                   "command_wait_s": 0.0})
    device = Device(driver, {"port": sim.path}, frames.put, watchdog_s=5.0, backoff=(0.2,))
    try:
        device.start()
        assert device.wait_for_state(DeviceState.STREAMING, 60.0)
        sim.server.faults = injector  # damage the stream only, not the handshake
        # a stretch of damaged stream: enough frames, and some drops among them
        assert wait_until(lambda: frames.qsize() >= 60 and injector.counts["drop"] > 0
                          and device.stats().faults.get("lost_sync", 0) > 0, 60.0)
    finally:
        device.stop(3.0)
        sim.stop()
    got = []
    while not frames.empty():
        got.append(frames.get())
    truth = sim.device.source.sample(0.0)
    step = 144 * IN * 4 / 32768
    readings = 0
    for f in got:
        for i in np.flatnonzero(f.valid):
            readings += 1
            assert np.abs(f.position[i] - truth.position[i]).max() <= step
            q, t = f.orientation[i], truth.orientation[i]
            assert min(np.abs(q - t).max(), np.abs(q + t).max()) <= 2e-3
    faults = device.stats().faults
    injected = injector.counts["drop"]
    assert readings > 100 and injected > 0
    assert 0 < faults.get("lost_sync", 0) <= injected
    assert device.stats().resets == 0
