"""The Flock driver's stream reader (``DeviceDriver.stream_reader``) reads as
``read_frames(link, 0)`` does.

A stream host (the daemon loop, ``HostedStream``) reads a streaming port through the
callable the driver gives once; the Flock's does the read, the decode and the plausibility
stage in one function instead of ``read_frames`` and its plausibility wrapper. Two
drivers, one read each way, get the same reads of a damaged 12-bird stream: the same
frames, fault counts and ``bytes_to_frame`` after every read, a link without
``received_ns`` stamped at the read. A subclass that reads its own way keeps it.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.drivers.device_driver import DeviceDriver
from mocapd.drivers.flock import codec
from mocapd.drivers.flock import driver as driver_module
from mocapd.drivers.flock.driver import FlockDriver
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.flock import encode_record


class _StillClock:
    """``time`` stand-in: the same ``monotonic_ns`` for both drivers."""

    @staticmethod
    def monotonic_ns() -> int:
        return 7


class _ChunkLink:
    """A link handing out given chunks, one per read; ``received_ns`` stamped if
    ``stamps``."""

    def __init__(self, chunks: list[tuple[bytes, int]], stamps: bool) -> None:
        self.chunks = list(chunks)
        self.stamps = stamps
        self.timeouts: list[float] = []

    def read(self, size: int, timeout: float) -> bytes:
        self.timeouts.append(timeout)
        if not self.chunks:
            return b""
        data, ns = self.chunks.pop(0)
        if self.stamps:
            self.received_ns = ns
        return data[:size]


def _stream(seed: int) -> list[tuple[bytes, int]]:
    rng = np.random.default_rng(seed)
    out = bytearray()
    position = rng.uniform(-0.4, 0.4, size=(12, 3))
    for _ in range(60):
        for i in range(12):
            position[i] += rng.normal(scale=0.2 if rng.random() < 0.05 else 0.002, size=3)
            q = rng.normal(size=4)
            out += encode_record(0x5D, np.clip(position[i], -0.9, 0.9), q / np.linalg.norm(q),
                                 scale_in=36.0, address=i + 1)
    data, _ = FaultInjector(drop_rate=0.002, insert_rate=0.002, flip_rate=0.002,
                            seed=seed).inject(bytes(out))
    chunks = []
    k = 0
    t = 10**9
    while k < len(data):
        size = int(rng.choice([145, 35, rng.integers(0, 60), rng.integers(1, 400)]))
        t += int(rng.integers(0, 8_000_000))
        chunks.append((data[k:k + size], t))
        k += size
    return chunks


@pytest.mark.parametrize("stamps", [True, False])
@pytest.mark.parametrize("seed", range(12))
def test_the_stream_reader_reads_as_read_frames(seed, stamps, monkeypatch) -> None:
    monkeypatch.setattr(codec, "time", _StillClock())
    monkeypatch.setattr(driver_module, "time", _StillClock())
    chunks = _stream(seed)
    settings = {"birds": 12, "max_speed": 5.0 if seed % 3 == 0 else None}
    settings = {k: v for k, v in settings.items() if v is not None}
    settings["plausible_speed"] = 3.0
    read_way, host_way = FlockDriver("flock", settings), FlockDriver("flock", settings)
    read_link, host_link = _ChunkLink(chunks, stamps), _ChunkLink(chunks, stamps)
    reader = host_way.stream_reader(host_link)
    for k in range(len(chunks) + 2):  # and reads of nothing at the end
        want = read_way.read_frames(read_link, 0.0)
        got = reader()
        assert len(got) == len(want), f"read {k}"
        for g, w in zip(got, want, strict=True):
            for name in ("sequence", "received_ns", "decoded_ns", "has_position"):
                assert getattr(g, name) == getattr(w, name), name
            for name in ("position", "orientation", "valid", "sample_ns"):
                assert getattr(g, name).tobytes() == getattr(w, name).tobytes(), name
        assert host_way.faults.snapshot() == read_way.faults.snapshot(), f"read {k}"
        assert host_way.bytes_to_frame() == read_way.bytes_to_frame()
    assert host_link.timeouts == read_link.timeouts == [0.0] * (len(chunks) + 2)
    assert read_way.faults.snapshot().get("implausible", 0) > 0 or seed % 3


def test_a_subclass_that_reads_its_own_way_keeps_it() -> None:
    class Own(FlockDriver):
        def read_frames(self, link, timeout):
            return []

    driver = Own("flock", {"birds": 2})
    reader = driver.stream_reader(_ChunkLink([(b"\x80" * 30, 1)], True))
    assert reader.func.__func__ is Own.read_frames  # type: ignore[attr-defined]
    assert reader() == []
    assert type(driver).stream_reader is FlockDriver.stream_reader
    assert DeviceDriver.stream_reader is not FlockDriver.stream_reader


def test_bytes_to_frame_is_the_decoders() -> None:
    driver = FlockDriver("flock", {"birds": 3})
    assert driver.bytes_to_frame == driver.decoder.bytes_to_frame

    class Own(FlockDriver):
        def bytes_to_frame(self) -> int:
            return 7

    assert Own("flock", {"birds": 3}).bytes_to_frame() == 7
