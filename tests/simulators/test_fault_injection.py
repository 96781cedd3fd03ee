"""Fault injection: every injected fault is logged where the output shows it."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import serial
from support import wait_until
from support.tiny_device import TinyDevice, read_exactly

from mocapd.simulators.faults import FaultEvent, FaultInjector
from mocapd.simulators.pty_server import PtySerialServer


def rebuild(data: bytes, events: list[FaultEvent]) -> bytes:
    """The output implied by the event log alone."""
    by_input = {e.input_offset: e for e in events}
    out = bytearray()
    for i, b in enumerate(data):
        e = by_input.get(i)
        if e is None:
            out.append(b)
        elif e.kind == "drop":
            assert e.detail == b and e.output_offset == len(out)
        elif e.kind == "flip":
            assert e.output_offset == len(out)
            out.append(b ^ e.detail)
        elif e.kind == "insert":
            assert e.output_offset == len(out)
            out += bytes([e.detail, b])
    return bytes(out)


def test_offline_log_reproduces_the_output_exactly():
    data = np.random.default_rng(1).integers(0, 256, 20000).astype(np.uint8).tobytes()
    inj = FaultInjector(drop_rate=0.01, insert_rate=0.01, flip_rate=0.02, seed=7)
    out, events = inj.inject(data)
    assert rebuild(data, events) == out
    counts = inj.summary()
    for kind, rate in (("drop", 0.01), ("insert", 0.01), ("flip", 0.02)):
        expected = rate * len(data)
        assert abs(counts[kind] - expected) < 5 * np.sqrt(expected), (kind, counts)
    assert len(out) == len(data) - counts["drop"] + counts["insert"]
    assert all(e.kind != "flip" or bin(e.detail).count("1") == 1 for e in events)


def test_offsets_continue_across_calls_and_match_the_output():
    inj = FaultInjector(flip_rate=0.05, seed=3)
    chunks = [bytes(range(256)) for _ in range(8)]
    outs, events = [], []
    for c in chunks:
        out, ev = inj.inject(c)
        outs.append(out)
        events += ev
    sent, got = b"".join(chunks), b"".join(outs)
    diff = np.flatnonzero(np.frombuffer(sent, np.uint8) != np.frombuffer(got, np.uint8))
    assert diff.tolist() == [e.output_offset for e in events]
    assert inj.input_offset == inj.output_offset == len(sent)


def test_drops_only_and_inserts_only():
    data = bytes(range(256)) * 20
    out, events = FaultInjector(drop_rate=0.03, seed=5).inject(data)
    dropped = {e.input_offset for e in events}
    assert out == bytes(b for i, b in enumerate(data) if i not in dropped)
    out, events = FaultInjector(insert_rate=0.03, seed=5).inject(data)
    inserted = {e.output_offset for e in events}
    assert bytes(b for i, b in enumerate(out) if i not in inserted) == data
    assert [out[e.output_offset] for e in events] == [e.detail for e in events]


def test_same_seed_same_faults_and_no_faults_by_default():
    data = bytes(range(256)) * 10
    a = FaultInjector(drop_rate=0.02, flip_rate=0.02, seed=11).inject(data)
    b = FaultInjector(drop_rate=0.02, flip_rate=0.02, seed=11).inject(data)
    assert a == b
    clean = FaultInjector()
    assert clean.inject(data) == (data, [])
    with pytest.raises(ValueError):
        FaultInjector(drop_rate=0.7, flip_rate=0.5)


def test_stall_swallows_what_the_device_sends():
    inj = FaultInjector(seed=0)
    inj.stall(0.5, at=10.0)
    assert inj.process(b"abc", 9.9) == b"abc"
    assert inj.process(b"defg", 10.1) == b""
    assert inj.process(b"h", 10.6) == b"h"
    assert inj.summary() == {"stall": 1}
    (stall,) = inj.events
    assert (stall.input_offset, stall.output_offset, stall.swallowed) == (3, 3, 4)
    assert stall.detail == 500 and inj.stalled_bytes == 4


def expected_stream(first_counter: int, n: int) -> bytes:
    out = bytearray()
    k = 0
    while len(out) < n:
        c = (first_counter + k) % 65536
        out += b"\xaa" + c.to_bytes(2, "little") + bytes(range(13))
        k += 1
    return bytes(out[:n])


def test_flips_through_the_server_are_where_the_log_says():
    inj = FaultInjector(flip_rate=0.01, seed=42)
    with PtySerialServer(TinyDevice(rate_hz=500.0), faults=inj) as srv, \
            serial.serial_for_url(srv.path, timeout=0.2) as port:
        port.write(b"S")
        got = read_exactly(port, 16 * 150)
        port.write(b"s")
    assert len(got) == 16 * 150
    events = [e for e in inj.events if e.output_offset < len(got)]
    assert events and all(e.kind == "flip" for e in events)
    # The first record's counter is 1 unless a flip hit it; undo the logged flips and the
    # host's bytes are the device's exact stream.
    fixed = bytearray(got)
    for e in events:
        fixed[e.output_offset] ^= e.detail
    assert bytes(fixed) == expected_stream(1, len(got))
    diff = np.flatnonzero(np.frombuffer(got, np.uint8) !=
                          np.frombuffer(expected_stream(1, len(got)), np.uint8))
    assert diff.tolist() == [e.output_offset for e in events]


def test_stall_through_the_server_leaves_a_gap():
    inj = FaultInjector()
    with PtySerialServer(TinyDevice(rate_hz=200.0), faults=inj) as srv, \
            serial.serial_for_url(srv.path, timeout=0.02) as port:
        port.write(b"S")
        assert len(read_exactly(port, 64)) == 64
        stalled = inj.stalled_bytes
        at = time.monotonic()
        inj.stall(0.3, at=at)
        # the stall has begun once the server holds back a record; what the host has
        # not read of the stream before it is discarded
        assert wait_until(lambda: inj.stalled_bytes > stalled)
        port.reset_input_buffer()
        first = read_exactly(port, 1, timeout=30.0)
        gap = time.monotonic() - at
        port.write(b"s")
    # nothing until the stall is over (a loaded machine may add to it, never cut it)
    assert first and gap > 0.3 - 0.01
    assert inj.summary()["stall"] == 1 and inj.stalled_bytes > 0


def test_scheduled_unplug_and_replug_through_the_server():
    inj = FaultInjector()
    with PtySerialServer(TinyDevice(), faults=inj) as srv:
        port = serial.serial_for_url(srv.path, timeout=0.1)
        inj.unplug(at=time.monotonic() + 0.05, duration=1.0)
        assert wait_until(lambda: not os.path.exists(srv.path))
        with pytest.raises(serial.SerialException):
            port.read(1)
        port.close()
        assert wait_until(lambda: os.path.exists(srv.path))  # replugged by the schedule
        with serial.serial_for_url(srv.path, timeout=1.0) as port:
            port.write(b"?")
            assert read_exactly(port, 3) == b"OK\r"
    assert [e.kind for e in inj.events] == ["unplug", "replug"]
    assert srv.device.resets == 1
