"""The Flock decoder's compiled clean read (``mocapd.jit``) decodes bit for bit as its
numpy path.

With JIT on, a feed whose buffer holds at most one record's start goes to
``_read_kernel`` first: a clean read (whole quaternion records of birds in address
order) is framed, decoded into the frames' rows and placed in that one call, and the
records the general path frames are decoded in place by the same kernel; a quaternion out
of tolerance, damage or a record out of order sends the read to the numpy path, which
decodes every other read too and the whole decoder when ``MOCAPD_JIT=0``. Two decoders,
one with the kernel and one without, decode the same streams side by side: clean and
damaged, garbage records among them, split into whole records (the daemon's reads), half
frames and random byte counts, and streams of more records than the address cycle holds
in one read. Every frame (every field, bit for bit), every fault count and log line, and
``buffered`` and ``bytes_to_frame`` agree after every read. The kernel itself gives
numpy's norm, normalisation and conjugate bit for bit on millions of random words."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from support.python_process import run_python
from test_flock_codec_equivalence import BUTTONS, _FaultLog

from mocapd import jit
from mocapd.drivers.flock import codec
from mocapd.drivers.flock.commands import FORMATS, record_length
from mocapd.drivers.frame import SensorFrame
from mocapd.faults import FaultCounter
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.flock import encode_record

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed")

STREAMS = 200


class _StillClock:
    """``time`` stand-in: the same ``monotonic_ns`` for both decoders' frames."""

    @staticmethod
    def monotonic_ns() -> int:
        return 7


class _CountedKernel:
    """The compiled kernel, its calls and answers counted: ``(feed, answer)``, ``feed``
    whether it was the feed's framing call (``count < 0``) rather than ``_decode``'s."""

    def __init__(self, kernel: object) -> None:
        self.kernel = kernel
        self.answers: list[tuple[bool, int]] = []

    def __call__(self, *args: object) -> int:
        answer = self.kernel(*args)
        self.answers.append((args[1] < 0, answer))
        return answer


def _random_quaternion(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _settings(rng: np.random.Generator) -> dict:
    """Decoder keyword arguments: mostly quaternion records on the kernel's path."""
    kwargs: dict = {
        "record_format": "pos-quat" if rng.random() < 0.7 else "quaternion",
        "scale_in": float(rng.choice([36, 72, 144])),
        "conjugate": bool(rng.random() < 0.3),
        "confirm_tail": [None, True, False][int(rng.integers(3))],
        "baudrate": float(rng.choice([38400, 115200])),
    }
    if rng.random() < 0.08:
        kwargs["buttons"] = True  # never a clean read
    if rng.random() < 0.08:
        kwargs["max_speed"] = float(rng.choice([0.5, 5.0]))  # no run decoded in place
    if rng.random() < 0.05:
        kwargs["quaternion_tolerance"] = 1.5  # a zero quaternion passes: no kernel
    elif rng.random() < 0.2:
        kwargs["quaternion_tolerance"] = float(rng.choice([1e-4, 2e-3, 0.3]))
    if rng.random() < 0.8:
        birds = int(rng.integers(1, 13))
        first = int(rng.integers(1, 3))
        kwargs["addresses"] = list(range(first, first + birds))
    return kwargs


def _stream(rng: np.random.Generator, kwargs: dict) -> bytes:
    """Records of random poses, some garbage with framing intact (norms far off, zero
    quaternions), some birds missing; then, for most streams, damage."""
    fmt = FORMATS[kwargs["record_format"]]
    addresses = kwargs.get("addresses")
    buttons = kwargs.get("buttons", False)
    garbage = float(rng.choice([0.0, 0.01, 0.05]))
    out = bytearray()
    position = rng.uniform(-0.5, 0.5, size=(len(addresses or [0]), 3))
    for _ in range(int(rng.integers(5, 60))):
        for i, address in enumerate(addresses or [None]):
            if rng.random() < 0.03:
                continue  # a bird missing from this frame
            position[i] += rng.normal(scale=0.05, size=3)
            button = int(rng.choice(BUTTONS)) if buttons else None
            if rng.random() < garbage:
                data = rng.integers(0, 128, size=fmt.data_bytes, dtype=np.uint8)
                if rng.random() < 0.3:
                    data[6 if fmt.position else 0:] = 0
                data[0] |= 0x80
                tail = ([button] if button is not None else []) + (
                    [address] if address is not None else [])
                out += data.tobytes() + bytes(tail)
                continue
            out += encode_record(fmt.command, np.clip(position[i], -0.9, 0.9),
                                 _random_quaternion(rng), scale_in=kwargs["scale_in"],
                                 button=button, address=address)
    if rng.random() < 0.5:
        rate = float(rng.choice([0.0005, 0.002, 0.01]))
        injector = FaultInjector(drop_rate=rate, insert_rate=rate, flip_rate=rate,
                                 seed=int(rng.integers(1 << 30)))
        out, _ = injector.inject(bytes(out))
    return bytes(out)


def _reads(rng: np.random.Generator, data: bytes, kwargs: dict) -> list[tuple[bytes, int]]:
    """Splits of ``data`` with receive times: whole records (one to two frames' worth,
    the daemon's two reads a frame among them), random byte counts, or a mix."""
    length = record_length(FORMATS[kwargs["record_format"]],
                           group="addresses" in kwargs, buttons=kwargs.get("buttons", False))
    birds = len(kwargs.get("addresses", [0]))
    mode = int(rng.integers(3))
    reads = []
    t = int(rng.integers(1, 10**9))
    k = 0
    while k < len(data):
        if mode == 0 or (mode == 2 and rng.random() < 0.5):
            records = int(rng.choice([(birds + 1) // 2, birds // 2 or 1, birds,
                                      rng.integers(1, 2 * birds + 1)]))
            size = records * length
        else:
            size = int(rng.choice([rng.integers(0, 4), rng.integers(1, 40),
                                   rng.integers(1, 400)]))
        t += int(rng.integers(0, 5_000_000))
        reads.append((data[k:k + size], 0 if rng.random() < 0.01 else t))
        k += size
    return reads


def _same_array(a: object, b: object, what: str) -> None:
    if a is None or b is None:
        assert a is None and b is None, what
        return
    assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), what
    assert a.dtype == b.dtype and a.shape == b.shape, what
    assert a.tobytes() == b.tobytes(), what


def _same_frame(a: SensorFrame, b: SensorFrame, what: str) -> None:
    for name in ("device", "sequence", "received_ns", "decoded_ns", "device_time",
                 "has_position"):
        assert getattr(a, name) == getattr(b, name), f"{name} {what}"
    for name in ("position", "orientation", "valid", "sample_ns"):
        _same_array(getattr(a, name), getattr(b, name), f"{name} {what}")
    assert a.extras.keys() == b.extras.keys()
    for key in a.extras:
        _same_array(a.extras[key], b.extras[key], f"extras[{key}] {what}")


def _pair(kwargs: dict, monkeypatch: pytest.MonkeyPatch
          ) -> tuple[codec.FlockDecoder, _FaultLog, codec.FlockDecoder, _FaultLog]:
    """(decoder with the kernel, its log, decoder on the numpy path, its log)."""
    logs = _FaultLog(), _FaultLog()
    monkeypatch.delenv(jit.ENV, raising=False)
    compiled = codec.FlockDecoder(
        "flock", faults=FaultCounter("flock", logs[0], log_interval_s=0.0), **kwargs)
    monkeypatch.setenv(jit.ENV, "0")
    numpy_path = codec.FlockDecoder(
        "flock", faults=FaultCounter("flock", logs[1], log_interval_s=0.0), **kwargs)
    monkeypatch.delenv(jit.ENV)
    assert numpy_path._kernel is None
    return compiled, logs[0], numpy_path, logs[1]


def _decode_side_by_side(seed: int, monkeypatch: pytest.MonkeyPatch
                         ) -> list[tuple[bool, int]]:
    """Decode stream ``seed`` with and without the kernel, asserting they agree; the
    kernel's answers."""
    monkeypatch.setattr(codec, "time", _StillClock())
    rng = np.random.default_rng(seed)
    kwargs = _settings(rng)
    reads = _reads(rng, _stream(rng, kwargs), kwargs)
    resets = set(rng.integers(0, len(reads) + 1, size=int(rng.integers(0, 2))).tolist())
    compiled, log, numpy_path, numpy_log = _pair(kwargs, monkeypatch)
    kernel_expected = FORMATS[kwargs["record_format"]].orientation == "quaternion" and \
        kwargs.get("quaternion_tolerance", 0.0) < 1.0
    assert (compiled._kernel is not None) == kernel_expected
    counted = None
    if compiled._kernel is not None:
        counted = compiled._kernel = _CountedKernel(compiled._kernel)
    handed: list[tuple[SensorFrame, bytes, bytes, bytes]] = []
    for k, (chunk, received_ns) in enumerate(reads):
        if k in resets:
            compiled.reset()
            numpy_path.reset()
        got = compiled.feed(chunk, received_ns)
        want = numpy_path.feed(chunk, received_ns)
        assert len(got) == len(want), f"stream {seed} read {k}"
        for g, w in zip(got, want, strict=True):
            _same_frame(g, w, f"stream {seed} read {k}")
            handed.append((g, g.position.tobytes(), g.orientation.tobytes(),
                           g.valid.tobytes()))
        assert compiled.faults.snapshot() == numpy_path.faults.snapshot(), f"read {k}"
        assert log.lines == numpy_log.lines, f"read {k}"
        assert compiled.buffered == numpy_path.buffered
        assert compiled.bytes_to_frame() == numpy_path.bytes_to_frame()
    compiled.reset()
    numpy_path.reset()
    assert compiled.faults.snapshot() == numpy_path.faults.snapshot()
    assert log.lines == numpy_log.lines
    for frame, position, orientation, valid in handed:  # never written again
        assert (frame.position.tobytes(), frame.orientation.tobytes(),
                frame.valid.tobytes()) == (position, orientation, valid)
    return [] if counted is None else counted.answers


@pytest.mark.parametrize("seed", range(STREAMS))
def test_the_kernel_decodes_as_the_numpy_path(seed, monkeypatch) -> None:
    _decode_side_by_side(seed, monkeypatch)


def test_the_streams_reach_the_kernel_and_its_fallback(monkeypatch) -> None:
    """The streams above run the kernel on most clean reads, from the feed (framed,
    decoded and placed in the call) and from ``_decode`` (the records of reads the
    general path framed), and some reads carry a quaternion out of tolerance or are not
    clean (the kernel hands them to the numpy path)."""
    answers: list[tuple[bool, int]] = []
    for seed in range(STREAMS):
        answers += _decode_side_by_side(seed, monkeypatch)
    feed = [a for f, a in answers if f]
    decode = [a for f, a in answers if not f]
    assert sum(a > 0 for a in feed) > 1500
    assert feed.count(0) > 50
    assert feed.count(-1) > 500
    assert sum(a >= 0 for a in decode) > 200
    assert decode.count(-1) > 100


def _numpy_clean_read(data: bytes, n_rec: int, length: int, positions: bool,
                      table: np.ndarray, tolerance: float, conjugate: bool
                      ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """The numpy path's values of a clean read: positions, unit quaternions, whether each
    norm is within the tolerance."""
    strides = (length, 2)
    o = 0
    position = None
    if positions:
        position = table.take(np.ndarray((n_rec, 3), "<u2", data, 0, strides), mode="clip")
        o = 3
    q = codec._UNIT.take(np.ndarray((n_rec, 4), "<u2", data, 2 * o, strides), mode="clip")
    norm = np.sqrt(np.add.reduce(q * q, axis=1, keepdims=True))
    within = np.abs(norm[:, 0] - 1.0) <= tolerance
    q /= norm
    if conjugate:
        q[:, 1:] *= -1.0
    return position, q, within


@pytest.mark.parametrize("positions", [True, False])
@pytest.mark.parametrize("conjugate", [False, True])
def test_the_kernel_gives_numpys_norm_bit_for_bit(positions, conjugate, monkeypatch) -> None:
    """On random words (any byte pairs: most norms far from 1, all within a tolerance of
    0.9999) the kernel writes what the numpy formulation gives, bit for bit; a read with a
    norm out of tolerance it answers -1 and writes nothing."""
    monkeypatch.delenv(jit.ENV, raising=False)
    kernel = codec._read_kernel.compiled()
    assert kernel is not None
    rng = np.random.default_rng(int(positions) + 2 * int(conjugate))
    length = 15 if positions else 9
    table = codec._WORDS * (72.0 * 0.0254 / 32768.0)
    n_rec = 250_000  # a million quaternion words
    cfg = _cfg(length, positions, conjugate, n_rec + 3)
    records = rng.integers(0, 256, size=(n_rec, length), dtype=np.uint8)
    _, _, within = _numpy_clean_read(records.tobytes(), n_rec, length, positions, table,
                                     0.9999, conjugate)
    n_rec = int(within.sum())
    data = records[within].tobytes()
    position, quaternion, within = _numpy_clean_read(data, n_rec, length, positions, table,
                                                     0.9999, conjugate)
    assert within.all()
    block_pos = np.full((n_rec + 3, 3), np.nan)
    block_quat = np.zeros((n_rec + 3, 4))
    block_valid = np.zeros(n_rec + 3, dtype=bool)
    assert kernel(data, n_rec, 0, 2, cfg, table, codec._UNIT, block_pos, block_quat,
                  block_valid, 0.9999) == n_rec
    rows = slice(2, 2 + n_rec)
    assert block_quat[rows].tobytes() == quaternion.tobytes()
    assert block_valid[rows].all() and not block_valid[:2].any()
    if positions:
        assert block_pos[rows].tobytes() == position.tobytes()
    else:
        assert np.isnan(block_pos).all()
    assert not block_valid[2 + n_rec:].any()
    # one record out of tolerance among them: nothing written
    far = bytearray(data[:length * 5])
    o = 6 if positions else 0
    far[3 * length + o:3 * length + o + 8] = bytes(8)  # a zero quaternion
    block_quat = np.zeros((8, 4))
    block_valid = np.zeros(8, dtype=bool)
    assert kernel(bytes(far), 5, 0, 0, cfg, table, codec._UNIT, block_pos[:8].copy(),
                  block_quat, block_valid, 0.9999) == -1
    assert not block_quat.any() and not block_valid.any()

    # unit quaternions as the device sends them, at the codec's tolerance
    data = b"".join(encode_record(0x5C, np.zeros(3), _random_quaternion(rng), scale_in=36.0)
                    for _ in range(20_000))
    _, quaternion, within = _numpy_clean_read(data, 20_000, 8, False, table,
                                              codec.QUATERNION_NORM_TOLERANCE, conjugate)
    assert within.all()
    block_quat = np.zeros((20_000, 4))
    assert kernel(data, 20_000, 0, 0, _cfg(8, False, conjugate, 20_000), table, codec._UNIT,
                  block_pos, block_quat, np.zeros(20_000, dtype=bool),
                  codec.QUATERNION_NORM_TOLERANCE) == 20_000
    assert block_quat.tobytes() == quaternion.tobytes()


def _cfg(length: int, positions: bool, conjugate: bool, rows: int) -> np.ndarray:
    """The kernel's layout vector of a stand-alone decoder with blocks of ``rows``."""
    return np.array([length, positions, conjugate, False, True, 1, 0, rows], dtype=np.int64)


def test_the_switch_is_read_where_a_decoder_is_built(monkeypatch) -> None:
    monkeypatch.setenv(jit.ENV, "0")
    assert codec.FlockDecoder(addresses=[1, 2])._kernel is None
    monkeypatch.setenv(jit.ENV, "1")
    assert codec.FlockDecoder(addresses=[1, 2])._kernel is not None
    assert codec.FlockDecoder(record_format="quaternion")._kernel is not None
    # no quaternions, or a tolerance that lets a zero quaternion through: numpy only
    assert codec.FlockDecoder(record_format="pos-matrix")._kernel is None
    assert codec.FlockDecoder(quaternion_tolerance=1.5)._kernel is None


_PROBE = """
import sys
import numpy as np
from mocapd.drivers.flock import codec
from mocapd.simulators.flock import encode_record
decoder = codec.FlockDecoder(addresses=[1, 2, 3])
data = b"".join(encode_record(0x5D, np.zeros(3), np.array([1.0, 0, 0, 0]), scale_in=36.0,
                                address=a)
                for a in (1, 2, 3))
frames = decoder.feed(data, 10**9)
print(decoder._kernel is not None, "numba" in sys.modules, len(frames),
      bool(frames[0].valid.all()))
"""


def test_a_process_with_the_switch_off_decodes_with_numpy_and_never_imports_numba() -> None:
    assert run_python(_PROBE, **{jit.ENV: "0"}) == "False False 1 True"


def test_a_process_with_the_switch_on_decodes_with_the_kernel() -> None:
    assert run_python(_PROBE) == "True True 1 True"


def test_a_read_longer_than_the_address_cycle_decodes_as_the_numpy_path(monkeypatch) -> None:
    """An offline decode's reads can hold more records than ``_cycle``: such a read goes
    to the general path with and without the kernel; a clean stream in reads of every
    size up to that gives the same frames."""
    monkeypatch.setattr(codec, "time", _StillClock())
    rng = np.random.default_rng(7)
    kwargs = {"addresses": list(range(1, 13))}
    data = b"".join(encode_record(0x5D, rng.uniform(-0.5, 0.5, 3), _random_quaternion(rng),
                                  scale_in=36.0, address=a)
                    for _ in range(150) for a in range(1, 13))
    compiled, log, numpy_path, numpy_log = _pair(kwargs, monkeypatch)
    k = 0
    for size in (len(data) - 180 * 5, 7, 180 * 3 + 11, 180, 1000):
        chunk = data[k:k + size]
        k += size
        got, want = compiled.feed(chunk, 10**9 + k), numpy_path.feed(chunk, 10**9 + k)
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            _same_frame(g, w, f"size {size}")
        assert compiled.faults.snapshot() == numpy_path.faults.snapshot()
        assert compiled.buffered == numpy_path.buffered
        assert compiled.bytes_to_frame() == numpy_path.bytes_to_frame()
    assert log.lines == numpy_log.lines
