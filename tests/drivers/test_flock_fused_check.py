"""The Flock decoder's feed with a plausibility stage (the hosted read's: the usual
frame decoded and its steady test run in one compiled call, ``_read_check_kernel``)
gives what the decoder and the stage gave one after the other.

The reference: the frozen decoder (``reference_flock_codec``) fed each read, then the
frozen stage (``reference_plausibility_steady``) checking each frame it returned, as
the Flock driver's stream reader did. Both sides take the same streams of a moving
performer's birds, damaged (dropped, inserted, flipped bytes), with birds missing,
readings that jumped or turned too fast (rejected), pauses longer than the stage's gap,
stamps that go back, resets, and random read splits (a frame's bytes in one read, two
frames in one, a frame over several). Every frame after the stage (bit for bit), every
fault count and log line, the stage's verdict counts and its state after every read must
be identical; with JIT on and with ``MOCAPD_JIT=0``.
"""

from __future__ import annotations

import numpy as np
import pytest
import reference_flock_codec as ref_codec
import reference_plausibility_steady as ref_stage
from test_flock_codec_equivalence import _assert_same_frame, _CountingClock, _FaultLog

from mocapd import jit
from mocapd.drivers import plausibility
from mocapd.drivers.flock import codec
from mocapd.faults import FaultCounter
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.flock import encode_record

STREAMS = 60
FRAME_NS = 15_625_000


def _stream(rng: np.random.Generator, birds: int, record: str,
            frames: int) -> tuple[bytes, list[int]]:
    """A moving performer's frames (some damage in the values), and the byte offset
    where each frame ends."""
    fmt = codec.FORMATS[record]
    position = rng.uniform(-0.4, 0.4, size=(birds, 3))
    axis = rng.normal(size=(birds, 3))
    angle = rng.uniform(0, np.pi, size=birds)
    out = bytearray()
    ends = []
    for _ in range(frames):
        for i in range(birds):
            if rng.random() < 0.01:
                continue  # a bird missing from this frame
            position[i] += rng.normal(scale=0.002, size=3)
            angle[i] += rng.normal(scale=0.01)
            p = position[i].copy()
            a = angle[i]
            if rng.random() < 0.01:
                p += 0.3  # a jump no body makes
            if rng.random() < 0.01:
                a += 1.5  # a turn no body makes
            u = axis[i] / np.linalg.norm(axis[i])
            q = np.concatenate([[np.cos(a / 2)], np.sin(a / 2) * u])
            if rng.random() < 0.005:
                q[1 + int(rng.integers(3))] *= -1.0  # one word's sign flipped
            out += encode_record(fmt.command, np.clip(p, -0.9, 0.9), q, scale_in=36.0,
                                 address=i + 1)
        ends.append(len(out))
    if rng.random() < 0.7:
        rate = float(rng.choice([0.0002, 0.001, 0.005]))
        injector = FaultInjector(drop_rate=rate, insert_rate=rate, flip_rate=rate,
                                 seed=int(rng.integers(1 << 30)))
        data, _ = injector.inject(bytes(out))
        return data, []
    return bytes(out), ends


def _reads(rng: np.random.Generator, data: bytes, ends: list[int],
           frame_bytes: int) -> list[tuple[bytes, int]]:
    """Splits of ``data`` as a hosted read takes them (mostly a frame's rest in one
    read), with receive times a frame period apart, pauses and stamps that go back."""
    reads = []
    t = int(rng.integers(1, 10**9))
    k = 0
    while k < len(data):
        pick = rng.random()
        if pick < 0.5:
            size = frame_bytes - k % frame_bytes if not ends else \
                next((e for e in ends if e > k), len(data)) - k
            if rng.random() < 0.5:  # a first read before the frame's end
                first = int(rng.integers(1, size + 1))
                reads.append((data[k:k + first], t))
                k += first
                size -= first
        elif pick < 0.6:
            size = 2 * frame_bytes + int(rng.integers(-3, 4))
        else:
            size = int(rng.choice([rng.integers(0, 4), rng.integers(1, 60),
                                   rng.integers(1, 400)]))
        step = FRAME_NS + int(rng.integers(-2_000_000, 2_000_000))
        if rng.random() < 0.01:
            step = 400_000_000  # longer than the gap
        elif rng.random() < 0.01:
            step = -30_000_000  # a stamp that goes back
        t += step
        reads.append((data[k:k + max(size, 0)], t))
        k += max(size, 0)
    return reads


def _same_stage(a: object, b: object, what: str) -> None:
    for name in ("valid_frames", "rejected", "period", "_t", "_rates_t", "_last_ns",
                 "_window", "_unsorted", "_steady", "_steady_t", "_steady_rt", "_n"):
        assert getattr(a, name) == getattr(b, name), f"{what}: {name}"
    assert list(a._recent) == list(b._recent), what
    if a._n > 0:
        for name in ("_ref_q", "_ref_p", "_rates", "_have", "_ref_t", "_ref_rt",
                     "_seen_t", "_cand_n", "_cand_t", "_cand_p", "_cand_q"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), \
                f"{what}: {name}"
        assert a._mask_bytes == b._mask_bytes, what


def _run(seed: int, monkeypatch: pytest.MonkeyPatch, verdicts: dict) -> None:
    monkeypatch.setattr(codec, "time", _CountingClock())
    monkeypatch.setattr(ref_codec, "time", _CountingClock())
    rng = np.random.default_rng(seed)
    birds = int(rng.integers(1, 13))
    record = str(rng.choice(["pos-quat", "quaternion"]))
    data, ends = _stream(rng, birds, record, int(rng.integers(20, 120)))
    kwargs = {"record_format": record, "addresses": list(range(1, birds + 1))}
    decoder = codec.FlockDecoder("d", **kwargs)
    frame_bytes = decoder.record_length * birds
    reads = _reads(rng, data, ends, frame_bytes)
    resets = set(rng.integers(0, len(reads) + 1, size=int(rng.integers(0, 2))).tolist())
    log, reference_log = _FaultLog(), _FaultLog()
    faults = FaultCounter("d", log, log_interval_s=0.0)
    reference_faults = FaultCounter("d", reference_log, log_interval_s=0.0)
    decoder = codec.FlockDecoder("d", faults=faults, **kwargs)
    reference = ref_codec.FlockDecoder("d", faults=reference_faults, **kwargs)
    stage = plausibility.PlausibilityFilter(plausibility.PlausibilityLimits(), faults, "d")
    # the current decoder and stage one after the other (numba's cache of the combined
    # kernel does not follow a change of the stage's kernel: this would see one)
    plain_faults = FaultCounter("d", _FaultLog(), log_interval_s=0.0)
    plain = codec.FlockDecoder("d", faults=plain_faults, **kwargs)
    plain_clock = _CountingClock()
    plain_stage = plausibility.PlausibilityFilter(plausibility.PlausibilityLimits(),
                                                  plain_faults, "d")
    reference_stage = ref_stage.PlausibilityFilter(ref_stage.PlausibilityLimits(),
                                                   reference_faults, "d")
    begin_fused, end_fused, undo_fused = stage.begin_fused, stage.end_fused, \
        stage.undo_fused

    def counted_begin(received_ns: int, n: int) -> object:
        began = begin_fused(received_ns, n)
        if began is not None:
            verdicts["began"] = verdicts.get("began", 0) + 1
        return began

    def counted_end(frame: object, done: int) -> int:
        verdicts[done] = verdicts.get(done, 0) + 1
        return end_fused(frame, done)

    def counted_undo() -> None:
        verdicts["undo"] = verdicts.get("undo", 0) + 1
        undo_fused()

    stage.begin_fused = counted_begin  # type: ignore[method-assign]
    stage.end_fused = counted_end  # type: ignore[method-assign]
    stage.undo_fused = counted_undo  # type: ignore[method-assign]
    for k, (chunk, received_ns) in enumerate(reads):
        if k in resets:
            decoder.reset()
            reference.reset()
            stage.reset()
            reference_stage.reset()
            plain.reset()
            plain_stage.reset()
        got = decoder.feed(chunk, received_ns, stage)
        want = reference.feed(chunk, received_ns)
        rejected = [reference_stage.check(frame) for frame in want]
        clock, codec.time = codec.time, plain_clock  # its own decoded_ns count
        alike = plain.feed(chunk, received_ns)
        codec.time = clock
        for frame in alike:
            plain_stage.check(frame)
        assert len(alike) == len(want), f"read {k}"
        for g, w in zip(alike, want, strict=True):
            _assert_same_frame(g, w)
        _same_stage(plain_stage, reference_stage, f"read {k}")
        assert len(got) == len(want), f"read {k}"
        for g, w in zip(got, want, strict=True):
            _assert_same_frame(g, w)
        assert faults.snapshot() == reference_faults.snapshot(), f"read {k}"
        assert log.lines == reference_log.lines, f"read {k}"
        assert stage.rejected == reference_stage.rejected, (f"read {k}", rejected)
        _same_stage(stage, reference_stage, f"read {k}")
        assert decoder.to_frame == reference.bytes_to_frame(), f"read {k}"


@pytest.mark.parametrize("jit_on", [True, False])
def test_the_fused_check_is_the_decoder_then_the_stage(jit_on, monkeypatch):
    if not jit_on:
        monkeypatch.setenv(jit.ENV, "0")
    else:
        monkeypatch.delenv(jit.ENV, raising=False)
    verdicts: dict = {}
    for seed in range(STREAMS):
        _run(seed, monkeypatch, verdicts)
    if jit_on and jit.enabled():
        # the fused call ran, and answered every way: accepted (no end_fused call for
        # a read of one frame), a reading beyond its bound, a frame with other sensors
        # valid; and was put back where none completed
        accepted = verdicts["began"] - verdicts.get("undo", 0) - verdicts.get(0, 0) - \
            verdicts.get(-2, 0) - verdicts.get(-1, 0)
        assert accepted > 1000, verdicts
        assert verdicts.get(0, 0) > 10, verdicts
        assert verdicts.get(-2, 0) > 10, verdicts
        assert verdicts.get("undo", 0) > 10, verdicts
    else:
        assert not verdicts
