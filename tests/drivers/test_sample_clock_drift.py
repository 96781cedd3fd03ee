"""Device clocks that drift against the host's (drivers.sample_clock): the lower
envelope's slope is estimated, so sample times stay on the true sampling times however
long the run and however late most readings are read. Bytes of the LIBERTY and FASTRAK
cases come from the simulators' encoders, decoded by the real decoders."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.drivers.fastrak.codec import FastrakDecoder
from mocapd.drivers.liberty.codec import LibertyDecoder
from mocapd.drivers.sample_clock import SampleClock
from mocapd.simulators.fastrak import FastrakDevice
from mocapd.simulators.liberty import LibertyDevice

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
T0 = 10**12
PROMPT_NS = 200_000


def _delays(rng: np.random.Generator, n: int, prompt_every: int = 7) -> np.ndarray:
    """Host read delays: most reads 0.2..30 ms late, one in ``prompt_every`` prompt."""
    delays = rng.uniform(0.2e6, 30e6, n)
    delays[::prompt_every] = PROMPT_NS
    return delays


@pytest.mark.parametrize("ppm", [100.0, -100.0, 30.0])
def test_the_drift_is_estimated_and_the_stamps_follow_it(ppm):
    period = 1e9 / 120
    n = 120 * 60
    rng = np.random.default_rng(5)
    device = np.arange(n) * round(period)
    true = T0 + device * (1 + ppm * 1e-6)
    upper = np.round(true + _delays(rng, n)).astype(np.int64)
    errors = {}
    for drift in (True, False):
        clock = SampleClock(drift=drift)
        stamps = np.array([clock.stamp(int(d), int(u)) for d, u in zip(device, upper,
                                                                        strict=True)])
        errors[drift] = stamps - true
        if drift:
            assert clock.skew == pytest.approx(ppm * 1e-6, abs=2e-6)
    late = errors[True][120 * 10:]  # after 10 s
    # every stamp within the prompt reads' delay of the truth, give or take 10 us
    assert late.min() > -10_000 and late.max() < PROMPT_NS + 10_000
    # the offset alone lags by the drift over its window when the offset grows: the
    # window's oldest prompt reading stamps the newest up to 100 us early
    if ppm > 50:
        assert errors[False][120 * 10:].min() < PROMPT_NS - 50_000


def test_a_late_second_does_not_tilt_the_drift():
    """Every reading of two seconds read 40 ms late (a stalled host): the drift fit
    keeps to the lower bins, the stamps recover at the next prompt reading."""
    period = 1e9 / 100
    n = 100 * 40
    rng = np.random.default_rng(8)
    device = np.arange(n) * round(period)
    true = T0 + device * (1 + 50e-6)
    delays = _delays(rng, n)
    delays[1500:1700] = 40e6
    clock = SampleClock()
    stamps = np.array([clock.stamp(int(d), int(u)) for d, u in
                       zip(device, np.round(true + delays).astype(np.int64), strict=True)])
    assert clock.skew == pytest.approx(50e-6, abs=3e-6)
    late = (stamps - true)[1800:]
    assert late.min() > -10_000 and late.max() < PROMPT_NS + 10_000


def test_a_device_clock_reset_restarts_the_offset_and_keeps_the_drift():
    clock = SampleClock()
    period = 10_000_000
    for k in range(1000):
        clock.stamp(k * period, round(T0 + k * period * (1 + 80e-6)) + PROMPT_NS)
    assert clock.skew == pytest.approx(80e-6, abs=1e-6)
    # the device restarts its clock at 0, 5 s later on the host
    base = T0 + 1000 * period * (1 + 80e-6) + 5e9
    got = clock.stamp(0, round(base) + PROMPT_NS)
    assert clock.restarts == 1 and got == round(base) + PROMPT_NS
    assert clock.skew == pytest.approx(80e-6, abs=1e-6)
    clock.reset()
    assert clock.skew == 0.0


def _liberty_residuals(ppm: float, drift: bool, seconds: float = 30.0) -> np.ndarray:
    items = (2, 7, 8, 9, 0)
    decoder = LibertyDecoder("lib", stations=2, items=items, frame_rate_hz=240.0)
    decoder.sample_clock.drift = drift
    period = 1e9 / 240
    n = int(240 * seconds)
    rng = np.random.default_rng(2)
    delays = _delays(rng, n, prompt_every=11)
    record = len(LibertyDevice.encode_record(b"LY", 1, ord("C"), {
        "position": np.zeros(3), "quaternion": IDENTITY, "timestamp": 0,
        "frame_count": 0}, items))
    wire_ns = 2 * record * 10 * 1e9 / 115200
    frames = []
    for k in range(n):
        values = {"position": np.zeros(3), "quaternion": IDENTITY,
                  "timestamp": int(k * 1000 / 240) % 2**32, "frame_count": k}
        data = b"".join(LibertyDevice.encode_record(b"LY", st, ord("C"), values, items)
                        for st in (1, 2))
        true = T0 + k * period * (1 + ppm * 1e-6)
        frames += decoder.feed(data, round(true + wire_ns + delays[k]))
    frames += decoder.flush()
    stamps = np.array([f.sample_ns[0] for f in frames], dtype=np.float64)
    true = T0 + np.arange(len(stamps)) * period * (1 + ppm * 1e-6)
    return stamps - true


def test_liberty_frame_counts_on_a_drifting_clock():
    """A LIBERTY whose crystal runs 100 ppm fast, read late most of the time for half a
    minute: the frames' sample times stay within the prompt reads' delay of the truth
    (printed: the residual with and without the drift estimate)."""
    with_drift = _liberty_residuals(100.0, True)[240 * 10:]
    without = _liberty_residuals(100.0, False)[240 * 10:]
    print(f"LIBERTY 100 ppm, residual - prompt delay (us): drift estimated "
          f"{(with_drift.min() - PROMPT_NS) / 1e3:.1f}..{(with_drift.max() - PROMPT_NS) / 1e3:.1f}"
          f", offset only {(without.min() - PROMPT_NS) / 1e3:.1f}.."
          f"{(without.max() - PROMPT_NS) / 1e3:.1f}")
    assert with_drift.min() > PROMPT_NS - 20_000 and with_drift.max() < PROMPT_NS + 20_000
    assert without.min() < PROMPT_NS - 50_000


def test_fastrak_cycles_on_a_drifting_clock():
    """A FASTRAK (stations in turn, 120 Hz cycles counted modulo the stations) 60 ppm
    slow, read in bursts: its stations' sample times keep to the truth."""
    decoder = FastrakDecoder("ft", stations=4, baudrate=115200)
    record = FastrakDevice.encode_record(1, b" ", np.array([10.0, 0.0, 0.0]), IDENTITY,
                                         (2, 11, 0), True)
    wire_ns = len(record) * 10 * 1e9 / 115200
    cycle = 1e9 / 120 * (1 - 60e-6)
    rng = np.random.default_rng(4)
    frames = []
    k = 0
    while k < 120 * 40:
        n = int(rng.integers(1, 5))
        data = b"".join(FastrakDevice.encode_record(1 + (k + i) % 4, b" ",
                                                    np.array([10.0, 0.0, 0.0]), IDENTITY,
                                                    (2, 11, 0), True) for i in range(n))
        k += n
        late = PROMPT_NS if rng.random() < 0.2 else rng.uniform(0.2e6, 8e6)
        frames += decoder.feed(data, round(T0 + (k - 1) * cycle + wire_ns + late))
    stamps = np.concatenate([f.sample_ns[f.valid] for f in frames]).astype(np.float64)
    true = T0 + np.arange(len(stamps)) * cycle
    residual = (stamps - true)[120 * 10:]
    print(f"FASTRAK -60 ppm, residual - prompt delay (us): "
          f"{(residual.min() - PROMPT_NS) / 1e3:.1f}..{(residual.max() - PROMPT_NS) / 1e3:.1f}")
    assert decoder.sample_clock.skew == pytest.approx(-60e-6, abs=5e-6)
    assert residual.min() > -20_000 and residual.max() < PROMPT_NS + 20_000


def test_xsens_sample_times_on_a_drifting_clock():
    """An MTi (SampleTimeFine in microseconds, its own crystal) 100 ppm fast at 100 Hz,
    its CAN messages read late most of the time: each sample's time keeps to the truth."""
    import can

    from mocapd.drivers.xsens.codec import XsensCanDecoder, XsensCanLayout

    decoder = XsensCanDecoder("mti", XsensCanLayout(sensors=1, base_id=0, id_stride=0,
                                                    id_map="xsens"))
    rng = np.random.default_rng(6)
    n = 100 * 30
    delays = _delays(rng, n)
    period = 10_000_000
    frames = []
    for k in range(n):
        true = T0 + k * period * (1 + 100e-6)
        time_us = (k * 10_000) % 2**32
        messages = [(0x005, time_us.to_bytes(4, "big")), (0x011, bytes.fromhex("00000003")),
                    (0x021, bytes.fromhex("76420000000030FC"))]
        for i, (can_id, data) in enumerate(messages):
            msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
            frames += decoder.feed(msg, round(true + delays[k]) + i * 100_000)
    frames += decoder.flush()
    stamps = np.array([f.sample_ns[0] for f in frames], dtype=np.float64)
    true = T0 + np.arange(len(stamps)) * period * (1 + 100e-6)
    residual = (stamps - true)[100 * 10:]
    print(f"Xsens 100 ppm, residual - prompt delay (us): "
          f"{(residual.min() - PROMPT_NS) / 1e3:.1f}..{(residual.max() - PROMPT_NS) / 1e3:.1f}")
    assert len(stamps) >= n - 1
    assert residual.min() > PROMPT_NS - 20_000 and residual.max() < PROMPT_NS + 20_000
