"""The Flock decoder's per-frame fast path decodes exactly as the decoder before it.

``reference_flock_codec`` is a frozen copy of ``mocapd.drivers.flock.codec`` (with the
``words`` function it used) before the fast path (issue 12). Both decode the same
streams side by side: every record format, group and stand-alone, button mode, the
speed check, conjugation, a tolerance that lets a zero quaternion through, streams
damaged by dropped, inserted and flipped bytes, garbage records, random read splits
(empty reads and zero receive times among them) and resets. Every frame (every field,
bit for bit; ``decoded_ns`` from a counting clock), every fault count and fault log line,
and the decoders' ``buffered`` and ``bytes_to_frame`` must be identical after every read,
and no frame handed out may change afterwards.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import reference_flock_codec as ref

from mocapd.drivers.flock import codec as new
from mocapd.drivers.flock.commands import FORMATS
from mocapd.drivers.frame import SensorFrame
from mocapd.faults import FaultCounter
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.flock import encode_record

STREAMS = 300
BUTTONS = (0x00, 0x10, 0x30, 0x70)


class _FaultLog:
    """Logger stand-in: keeps every fault line (with the counter's rate limit off)."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def warning(self, message: str, *args: object) -> None:
        self.lines.append(message % args)


class _CountingClock:
    """``time`` stand-in: ``monotonic_ns`` counts its calls."""

    def __init__(self) -> None:
        self.calls = 0

    def monotonic_ns(self) -> int:
        self.calls += 1
        return self.calls


def _random_quaternion(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _settings(rng: np.random.Generator) -> dict:
    """Decoder keyword arguments of one random configuration."""
    group = rng.random() < 0.75
    kwargs: dict = {
        "record_format": str(rng.choice(list(FORMATS))),
        "scale_in": float(rng.choice([36, 72, 144])),
        "buttons": bool(rng.random() < 0.25),
        "conjugate": bool(rng.random() < 0.2),
        "max_speed": None if rng.random() < 0.7 else float(rng.choice([0.5, 5.0, 50.0])),
        "confirm_tail": [None, True, False][int(rng.integers(3))],
        "baudrate": float(rng.choice([38400, 115200])),
    }
    if rng.random() < 0.1:
        kwargs["quaternion_tolerance"] = 1.5  # a zero quaternion passes: the EPS path
    if group:
        birds = int(rng.integers(1, 13))
        first = int(rng.integers(1, 3))
        kwargs["addresses"] = list(range(first, first + birds))
    return kwargs


def _stream(rng: np.random.Generator, kwargs: dict) -> bytes:
    """Records of random poses (some garbage records among them), then damage."""
    fmt = FORMATS[kwargs["record_format"]]
    addresses = kwargs.get("addresses")
    frames = int(rng.integers(5, 40))
    out = bytearray()
    position = rng.uniform(-0.5, 0.5, size=(len(addresses or [0]), 3))
    for _ in range(frames):
        for i, address in enumerate(addresses or [None]):
            if rng.random() < 0.1:
                continue  # a bird missing from this frame
            position[i] += rng.normal(scale=0.05, size=3)
            button = int(rng.choice(BUTTONS)) if kwargs["buttons"] else None
            if rng.random() < 0.03:
                # garbage with framing intact: any words, maybe a zero quaternion
                data = rng.integers(0, 128, size=fmt.data_bytes, dtype=np.uint8)
                if rng.random() < 0.5:
                    data[6 if fmt.position else 0:] = 0
                data[0] |= 0x80
                tail = ([button] if button is not None else []) + (
                    [int(rng.integers(0, 128))] if address is not None else [])
                out += data.tobytes() + bytes(tail)
                continue
            out += encode_record(fmt.command, np.clip(position[i], -0.9, 0.9),
                                 _random_quaternion(rng), scale_in=kwargs["scale_in"],
                                 button=button, address=address)
    if rng.random() < 0.7:
        rate = float(rng.choice([0.0005, 0.002, 0.01]))
        injector = FaultInjector(drop_rate=rate, insert_rate=rate, flip_rate=rate,
                                 seed=int(rng.integers(1 << 30)))
        out, _ = injector.inject(bytes(out))
    return bytes(out)


def _reads(rng: np.random.Generator, data: bytes) -> list[tuple[bytes, int]]:
    """Random splits of ``data`` with receive times (sometimes all zero, sometimes equal
    for several reads), and empty reads."""
    reads = []
    zero_times = rng.random() < 0.1
    t = int(rng.integers(1, 10**9))
    k = 0
    while k < len(data):
        size = int(rng.choice([rng.integers(0, 4), rng.integers(1, 40),
                               rng.integers(1, 400)]))
        if rng.random() > 0.3:
            t += int(rng.integers(0, 5_000_000))
        reads.append((data[k:k + size], 0 if zero_times else t))
        k += size
    return reads


def _frozen(frame: SensorFrame) -> SensorFrame:
    return copy.deepcopy(frame)


def _assert_same_array(a: object, b: object, what: str) -> None:
    if a is None or b is None:
        assert a is None and b is None, what
        return
    assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), what
    assert a.dtype == b.dtype and a.shape == b.shape, what
    assert a.tobytes() == b.tobytes(), what


def _assert_same_frame(a: SensorFrame, b: SensorFrame) -> None:
    for name in ("device", "sequence", "received_ns", "decoded_ns", "device_time",
                 "has_position"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("position", "orientation", "valid", "sample_ns"):
        _assert_same_array(getattr(a, name), getattr(b, name), name)
    assert a.extras.keys() == b.extras.keys()
    for key in a.extras:
        _assert_same_array(a.extras[key], b.extras[key], f"extras[{key}]")


@pytest.mark.parametrize("seed", range(STREAMS))
def test_fast_path_decodes_as_the_frozen_decoder(seed, monkeypatch):
    monkeypatch.setattr(new, "time", _CountingClock())
    monkeypatch.setattr(ref, "time", _CountingClock())
    rng = np.random.default_rng(seed)
    kwargs = _settings(rng)
    data = _stream(rng, kwargs)
    reads = _reads(rng, data)
    resets = set(rng.integers(0, len(reads) + 1, size=int(rng.integers(0, 3))).tolist())
    log, reference_log = _FaultLog(), _FaultLog()
    decoder = new.FlockDecoder(
        "flock", faults=FaultCounter("flock", log, log_interval_s=0.0), **kwargs)
    reference = ref.FlockDecoder(
        "flock", faults=FaultCounter("flock", reference_log, log_interval_s=0.0), **kwargs)
    handed: list[tuple[SensorFrame, SensorFrame]] = []
    for k, (chunk, received_ns) in enumerate(reads):
        if k in resets:
            decoder.reset()
            reference.reset()
        got = decoder.feed(chunk, received_ns)
        want = reference.feed(chunk, received_ns)
        assert len(got) == len(want), f"read {k}"
        for g, w in zip(got, want, strict=True):
            _assert_same_frame(g, w)
            handed.append((g, _frozen(g)))
        assert decoder.faults.snapshot() == reference.faults.snapshot(), f"read {k}"
        assert log.lines == reference_log.lines, f"read {k}"
        assert decoder.buffered == reference.buffered
        # the kept count (to_frame, what bytes_to_frame returns) and buffer length
        assert decoder.bytes_to_frame() == decoder.to_frame == reference.bytes_to_frame()
        assert decoder._buffered == decoder.buffered
    decoder.reset()
    reference.reset()
    assert decoder.to_frame == reference.bytes_to_frame()
    assert decoder.faults.snapshot() == reference.faults.snapshot()
    assert log.lines == reference_log.lines
    for frame, at_emission in handed:
        _assert_same_frame(frame, at_emission)


def test_the_streams_reach_every_path():
    """The random streams above decode records in every format and count every fault
    kind the codec has (so the equivalence covers the general paths too)."""
    kinds: set[str] = set()
    formats: set[str] = set()
    for seed in range(STREAMS):
        rng = np.random.default_rng(seed)
        kwargs = _settings(rng)
        data = _stream(rng, kwargs)
        decoder = new.FlockDecoder("flock", **kwargs)
        frames = []
        for chunk, received_ns in _reads(rng, data):
            frames += decoder.feed(chunk, received_ns)
        if any(f.valid.any() for f in frames):
            formats.add(kwargs["record_format"])
        kinds |= set(decoder.faults.snapshot())
    assert formats == set(FORMATS)
    assert kinds >= {"lost_sync", "discarded_bytes", "bad_address", "bad_button",
                     "quaternion_norm", "matrix_not_rotation", "elevation_range", "jump",
                     "missing_bird"}
