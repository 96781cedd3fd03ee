"""Each reading's sample time (``SensorFrame.sample_ns``), as the drivers stamp it from
what the device tells or what its protocol implies. Bytes come from the simulators'
own encoders, fed to the real decoders."""

import numpy as np

from mocapd.drivers.fastrak.codec import FastrakDecoder
from mocapd.drivers.liberty.codec import LibertyDecoder
from mocapd.simulators.fastrak import FastrakDevice
from mocapd.simulators.liberty import LibertyDevice

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
CYCLE_NS = 1e9 / 120
T0 = 10**12


def _fastrak_record(station):
    return FastrakDevice.encode_record(station, b" ", np.array([10.0, 0.0, 0.0]), IDENTITY,
                                       (2, 11, 0), True)


def test_fastrak_stations_are_a_cycle_apart_however_the_host_reads_them():
    decoder = FastrakDecoder("ft", stations=4, baudrate=115200)
    length = len(_fastrak_record(1))
    wire_ns = length * 10 * 1e9 / 115200
    frames = []
    rng = np.random.default_rng(1)
    k = 0
    for _ in range(30):
        # A host that reads every 1 to 6 cycles: records arrive in bursts, all stamped
        # with the read's time.
        n = int(rng.integers(1, 7))
        data = b"".join(_fastrak_record(1 + (k + i) % 4) for i in range(n))
        k += n
        read_ns = round(T0 + (k - 1) * CYCLE_NS + wire_ns + rng.uniform(0, 3e6))
        frames += decoder.feed(data, read_ns)
    stamps = np.concatenate([f.sample_ns for f in frames])
    true = T0 + np.arange(len(stamps)) * CYCLE_NS
    late = stamps - true
    # Within a frame the stations are one cycle apart once the clock has seen a promptly
    # read record (until then a stamp is the record's latest possible time), up to the
    # clock's own corrections when a record comes with a smaller delay than any before.
    for f in frames[2:]:
        assert np.allclose(np.diff(f.sample_ns), CYCLE_NS, atol=1e5)
    # After the first promptly read record, every stamp is within a few ms of the truth.
    assert late.min() > -1e3 and late[8:].max() < 3.1e6


def test_fastrak_counts_the_cycles_a_missing_station_skips():
    decoder = FastrakDecoder("ft", stations=4)
    order = [1, 2, 3, 4, 1, 3, 4, 1, 2]   # station 2 of the second round was lost
    cycles = [0, 1, 2, 3, 4, 6, 7, 8, 9]
    stamps = []
    for st, c in zip(order, cycles, strict=True):
        for f in decoder.feed(_fastrak_record(st), round(T0 + c * CYCLE_NS + 3e5)):
            stamps.append(f.sample_ns[f.valid])
    second = stamps[1]          # stations 1, 3, 4 of the second round
    assert np.allclose(np.diff(second), [2 * CYCLE_NS, CYCLE_NS], atol=2)


def test_liberty_frames_are_stamped_from_the_frame_count():
    items = (2, 7, 8, 9, 0)
    decoder = LibertyDecoder("lib", stations=2, items=items, frame_rate_hz=240.0)
    period = 1e9 / 240
    frames = []
    for n in range(20):
        values = {"position": np.zeros(3), "quaternion": IDENTITY,
                  "timestamp": int(n * 1000 / 240), "frame_count": 1000 + n}
        data = b"".join(LibertyDevice.encode_record(b"LY", st, ord("C"), values, items)
                        for st in (1, 2))
        # Late reads (up to 20 ms), except every fifth.
        delay = 0.0 if n % 5 == 0 else 20e6 * ((n * 7) % 10) / 10
        frames += decoder.feed(data, round(T0 + n * period + 1e6 + delay))
    frames += decoder.flush()
    stamps = np.array([f.sample_ns for f in frames])
    assert (stamps[:, 0] == stamps[:, 1]).all()        # every station at once
    assert np.allclose(np.diff(stamps[:, 0]), period, atol=2)
