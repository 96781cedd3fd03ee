"""The plausibility stage every driver's frames pass (docs/plausibility.md)."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from mocapd.daemon.config import parse_config
from mocapd.drivers import registry
from mocapd.drivers.device_driver import DeviceDriver
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.plausibility import (
    DEFAULT_SPEED,
    DEFAULT_TURN_RATE,
    PlausibilityFilter,
    PlausibilityLimits,
)
from mocapd.drivers.settings import SettingError
from mocapd.faults import FaultCounter
from mocapd.rotations import rotvec_to_quat
from mocapd.tomlsource import TomlError

PERIOD_NS = 10_000_000  # 100 Hz


def frame(pos, quat=None, valid=None, t_ns=0, has_position=True) -> SensorFrame:
    pos = np.atleast_2d(np.asarray(pos, dtype=float))
    n = len(pos)
    if quat is None:
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    return SensorFrame("d", 0, pos, np.atleast_2d(np.asarray(quat, float)),
                       np.ones(n, bool) if valid is None else np.asarray(valid, bool),
                       t_ns, has_position=has_position)


def stage(**limits) -> PlausibilityFilter:
    return PlausibilityFilter(PlausibilityLimits(**limits), FaultCounter("d"), "d")


def test_first_reading_is_accepted_a_lone_outlier_is_rejected_counted_and_held():
    f = stage()
    first = frame([[3.0, 2.0, 1.0]], t_ns=0)           # wherever it is: warm-up
    assert f.check(first) == 0 and first.valid.all()
    for k in range(1, 5):
        assert f.check(frame([[3.0 + 0.01 * k, 2.0, 1.0]], t_ns=k * PERIOD_NS)) == 0
    spike = frame([[3.5, 2.0, 1.0]], t_ns=5 * PERIOD_NS)  # 0.46 m in 10 ms
    assert f.check(spike) == 1
    assert not spike.valid[0]                           # the sensor holds, as if lost
    assert f.faults["implausible"] == 1
    back = frame([[3.05, 2.0, 1.0]], t_ns=6 * PERIOD_NS)
    assert f.check(back) == 0 and back.valid[0]


def test_a_turn_faster_than_a_wrist_is_rejected_and_only_for_that_sensor():
    f = stage()
    q0 = np.tile([1.0, 0, 0, 0], (3, 1))
    f.check(frame(np.zeros((3, 3)), q0, t_ns=0))
    q = q0.copy()
    q[1] = rotvec_to_quat(np.array([0.0, 0.0, np.radians(90.0)]))  # 90 deg in 10 ms
    q[2] = rotvec_to_quat(np.array([0.0, np.radians(15.0), 0.0]))  # 15 deg: 26 rad/s
    fr = frame(np.zeros((3, 3)), q, t_ns=PERIOD_NS)
    assert f.check(fr) == 1
    assert fr.valid.tolist() == [True, False, True]


def test_a_sustained_new_pose_is_accepted_after_confirm_readings():
    f = stage(confirm=3)
    f.check(frame([[0.0, 0.0, 0.0]], t_ns=0))
    f.check(frame([[0.0, 0.0, 0.0]], t_ns=PERIOD_NS))
    got = []
    for k in range(2, 7):  # the sensor really sits 1 m away from now on
        fr = frame([[1.0, 0.0, 0.0]], t_ns=k * PERIOD_NS)
        f.check(fr)
        got.append(bool(fr.valid[0]))
    assert got == [False, False, True, True, True]
    assert f.faults["implausible"] == 2


def test_two_different_outliers_do_not_confirm_each_other():
    f = stage(confirm=2)
    f.check(frame([[0.0, 0.0, 0.0]], t_ns=0))
    a = frame([[1.0, 0.0, 0.0]], t_ns=PERIOD_NS)
    b = frame([[-1.0, 0.0, 0.0]], t_ns=2 * PERIOD_NS)
    f.check(a)
    f.check(b)
    assert not a.valid[0] and not b.valid[0]


def test_the_first_reading_after_a_gap_is_accepted():
    f = stage(gap=0.25)
    f.check(frame([[0.0, 0.0, 0.0]], t_ns=0))
    lost = frame([[0.0, 0.0, 0.0]], valid=[False], t_ns=PERIOD_NS)
    f.check(lost)
    far = frame([[2.0, 0.0, 0.0]], t_ns=300_000_000)  # unseen 0.3 s, moved 2 m
    assert f.check(far) == 0 and far.valid[0]


def test_human_motion_at_its_peaks_passes_at_every_device_rate_and_delivery():
    """A hand at 10 m/s turning at 30 rad/s: nothing rejected at 20-250 Hz, also when a
    loaded host reads several frames at once (they share one receive time)."""
    for rate in (20.0, 30.0, 64.0, 100.0, 120.0, 240.0, 250.0):
        for burst in (1, 4):
            f = stage()
            period = 1.0 / rate
            for k in range(int(rate * 2)):
                t = k * period
                # a hand sweeping a 0.4 m circle at 10 m/s (25 rad/s about its centre)
                angle = 25.0 * t
                pos = [[0.4 * np.cos(angle), 0.4 * np.sin(angle), 1.0]]
                quat = rotvec_to_quat(np.array([[0.0, 0.0, 30.0 * t]]))
                received = int((k // burst + 1) * burst * period * 1e9)  # read in bursts
                fr = frame(pos, quat, t_ns=received)
                assert f.check(fr) == 0, (rate, burst, k)


def test_orientation_only_frames_are_checked_on_orientation_alone():
    f = stage()
    nan = np.full((2, 3), np.nan)
    q = np.tile([1.0, 0, 0, 0], (2, 1))
    f.check(frame(nan, q, t_ns=0, has_position=False))
    q2 = q.copy()
    q2[0] = rotvec_to_quat(np.array([np.pi * 0.9, 0, 0]))
    fr = frame(nan, q2, t_ns=PERIOD_NS, has_position=False)
    assert f.check(fr) == 1 and fr.valid.tolist() == [False, True]


def test_per_sensor_limits_and_off():
    f = stage(speed=(20.0, 1.0))
    f.check(frame([[0, 0, 0], [0, 0, 0]], t_ns=0))
    fr = frame([[0.1, 0, 0], [0.1, 0, 0]], t_ns=PERIOD_NS)  # 10 m/s for both
    assert f.check(fr) == 1 and fr.valid.tolist() == [True, False]
    off = stage(enabled=False)
    off.check(frame([[0, 0, 0]], t_ns=0))
    jump = frame([[9, 0, 0]], t_ns=PERIOD_NS)
    assert off.check(jump) == 0 and jump.valid[0]
    with pytest.raises(ValueError, match="2 values for 3 sensors"):
        stage(speed=(1.0, 2.0)).check(frame(np.zeros((3, 3))))


def test_a_per_sensor_list_of_the_wrong_length_is_located_in_the_config():
    text = textwrap.dedent(CONFIG) + "plausible_turn_rate = [30, 30, 30]\n"
    with pytest.raises(TomlError) as info:
        parse_config(text, "rig.toml")
    assert info.value.key == "devices[0].settings.plausible_turn_rate"
    assert "3 values for 2 sensors" in info.value.message


def test_defaults_derive_from_human_peaks_with_a_margin():
    assert DEFAULT_SPEED == 15.0 and DEFAULT_TURN_RATE == 45.0


# -- every driver, its settings, the config --------------------------------------------

def test_every_registered_driver_reads_through_the_stage():
    for model, cls in registry.driver_classes().items():
        assert getattr(cls.read_frames, "_plausibility_checked", False), model
        names = {f.name for f in cls.settings_type.fields()} if cls.settings_type else set()
        assert {"plausibility", "plausible_speed", "plausible_turn_rate"} <= names, model


class _Fake(DeviceDriver):
    model = "fake"
    transport_kind = "serial"

    def __init__(self, name, settings, frames):
        super().__init__(name, settings)
        self.queue = list(frames)

    @property
    def sensor_count(self):
        return 1

    def initialise(self, link):
        pass

    def start_streaming(self, link):
        pass

    def read_frames(self, link, timeout):
        return [self.queue.pop(0)] if self.queue else []

    def shutdown(self, link):
        pass


class _Sub(_Fake):
    def read_frames(self, link, timeout):  # checked once, not twice
        return super().read_frames(link, timeout)


@pytest.mark.parametrize("cls", [_Fake, _Sub])
def test_a_driver_subclass_frames_are_checked_once_and_counted_in_its_faults(cls):
    frames = [frame([[0.01 * k, 0, 0]], t_ns=k * PERIOD_NS) for k in range(5)]
    frames.insert(3, frame([[0.8, 0, 0]], t_ns=int(2.5 * PERIOD_NS)))
    driver = cls("fake", {}, frames)
    got = []
    while out := driver.read_frames(None, 0.0):
        got += out
    assert [bool(f.valid[0]) for f in got] == [True, True, True, False, True, True]
    assert driver.faults.snapshot() == {"implausible": 1}


def test_checked_decoder_filters_offline_and_counts_in_the_decoders_faults():
    from mocapd.drivers.hydra.codec import HydraDecoder
    from mocapd.drivers.hydra.driver import HydraDriver
    from mocapd.simulators.hydra import encode_report

    dec = HydraDriver.checked_decoder("h", {"max_speed": 0.0})
    q = np.tile([1.0, 0, 0, 0], (2, 1))
    out = []
    for k, x in enumerate([0.0, 0.001, 0.5, 0.002]):
        pos = np.array([[x, 0.1, -0.2], [0.2, 0.1, -0.2]])
        out += dec.feed(encode_report(pos, q), k * 4_000_000)
    assert [bool(f.valid[0]) for f in out] == [True, True, False, True]
    assert dec.faults["implausible"] == 1
    assert isinstance(dec.decoder, HydraDecoder) and dec.max_speed == 0.0


CONFIG = """
[[devices]]
name = "c"
model = "flock"
[devices.link]
port = "/dev/ttyS2"
[devices.settings]
birds = 2
"""


@pytest.mark.parametrize(("line", "message"), [
    ("plausible_speed = -1", "must be > 0"),
    ("plausible_speed = nan", "finite"),
    ("plausible_speed = [15, true]", "numbers only"),
    ("plausible_gap = nan", "finite"),
    ("plausible_confirm = 1", "must be >= 2"),
    ("plausibility = 1", "true or false"),
    ("plausible_flip_check = 1", "true or false"),
    ("plausible_flip_turn = 200", "must be <= 180"),
    ("plausible_flip_jump = -0.1", "must be >= 0"),
])
def test_a_bad_plausibility_setting_is_located_in_the_config(line, message):
    text = textwrap.dedent(CONFIG) + line + "\n"
    with pytest.raises(TomlError) as info:
        parse_config(text, "rig.toml")
    key = line.split(" = ")[0]
    assert info.value.key == f"devices[0].settings.{key}"
    assert message in info.value.message
    assert info.value.line == text.splitlines().index(line) + 1


def test_plausibility_settings_from_the_config_reach_the_driver():
    text = textwrap.dedent(CONFIG) + ("plausible_speed = [20.0, 5.0]\nplausible_turn_rate = 30"
                                      "\nplausible_turn_slack = 5\nplausible_confirm = 4\n")
    config = parse_config(text, "rig.toml")
    cls = registry.get_driver("flock")
    limits = cls(config.devices[0].name, config.devices[0].settings).plausibility.limits
    assert limits.speed == (20.0, 5.0) and limits.turn_rate == 30.0
    assert limits.confirm == 4 and limits.turn_slack == pytest.approx(np.radians(5.0))
    assert limits.flip_check and limits.flip_turn == pytest.approx(np.radians(20.0))
    text += "plausible_flip_check = false\nplausible_flip_turn = 30\nplausible_flip_jump = 0.1\n"
    config = parse_config(text, "rig.toml")
    limits = cls(config.devices[0].name, config.devices[0].settings).plausibility.limits
    assert not limits.flip_check and limits.flip_jump == 0.1
    assert limits.flip_turn == pytest.approx(np.radians(30.0))
    with pytest.raises(SettingError, match="plausible_gap"):
        cls("f", {"plausible_gap": 0.0})


def test_nan_is_refused_by_the_settings_whatever_the_source():
    cls = registry.get_driver("fastrak").settings_type
    with pytest.raises(SettingError, match="plausible_gap: must be a number, not NaN"):
        cls.from_mapping({"plausible_gap": float("nan")})
    with pytest.raises(SettingError, match="plausible_turn_rate: must be > 0"):
        cls.from_mapping({"plausible_turn_rate": "nan"})


def test_a_still_sensor_is_held_to_what_an_acceleration_allows():
    """Still, a sensor may only start moving as fast as a body accelerates: a 20 degree
    turn or a 12 cm jump in one 64 Hz frame is rejected, though a sensor already turning
    or moving fast could do it."""
    period = int(1e9 / 64)
    turned = rotvec_to_quat(np.array([[0.0, 0.0, np.radians(20)]]))
    for pos, quat in (([[0.0, 0.0, 0.0]], turned), ([[0.12, 0.0, 0.0]], None)):
        still = stage()
        for k in range(5):
            still.check(frame([[0.0, 0.0, 0.0]], t_ns=k * period))
        assert still.check(frame(pos, quat, t_ns=5 * period)) == 1
    moving = stage()
    for k in range(6):  # 8 m/s, 20 rad/s: 12.5 cm and 18 degrees a frame
        q = rotvec_to_quat(np.array([[0.0, 0.0, 20.0 * k / 64]]))
        assert moving.check(frame([[0.125 * k, 0.0, 0.0]], q, t_ns=k * period)) == 0


def test_after_lost_readings_a_far_reading_needs_confirmation():
    """The limits grow for three frame periods at most while a sensor is held: a wrong
    reading after a few lost ones does not pass because its limit grew."""
    f = stage(confirm=3)
    for k in range(20):  # 100 Hz: the stream's period is measured
        f.check(frame([[0.0, 0.0, 0.0]], t_ns=k * PERIOD_NS))
    for k in range(20, 28):  # 80 ms lost: within the gap, beyond three periods
        f.check(frame([[0.0, 0.0, 0.0]], valid=[False], t_ns=k * PERIOD_NS))
    far = frame([[0.8, 0.0, 0.0]], t_ns=28 * PERIOD_NS)  # 15 m/s * 90 ms would allow it
    assert f.check(far) == 1
    got = []
    for k in range(29, 32):  # the sensor really is there now
        fr = frame([[0.8, 0.0, 0.0]], t_ns=k * PERIOD_NS)
        f.check(fr)
        got.append(bool(fr.valid[0]))
    assert got == [False, True, True]


class _SpikySource:
    """Two still sensors; every 40th sample, sensor 0 reads 0.5 m off (a reading no
    decoder can tell from a true one)."""

    sensor_count = 2

    def __init__(self) -> None:
        self.samples = 0

    def sample(self, t):
        from mocapd.simulators.source import SensorSample

        self.samples += 1
        pos = np.array([[0.5, 0.2, 0.3], [0.6, -0.2, 0.3]])
        if self.samples % 40 == 0:
            pos[0, 0] += 0.5
        return SensorSample(pos, np.tile([1.0, 0, 0, 0], (2, 1)), np.ones(2, bool))


def test_a_live_device_holds_the_spikes_and_its_stats_count_them():
    """Flock simulator -> pty -> Device: no spike reaches a frame as valid, and the
    device's faults (what the status topic shows) count them as implausible."""
    import queue

    from support import wait_until

    from mocapd.drivers.device import Device, DeviceState
    from mocapd.drivers.flock.driver import SHORT_WAITS, FlockDriver
    from mocapd.simulators.flock import FlockSimulator

    sim = FlockSimulator(birds=2, ert=True, source=_SpikySource(), autoconfig_s=0.05).start()
    frames: queue.SimpleQueue = queue.SimpleQueue()
    driver = FlockDriver("flock", {"birds": 2, "ert": True, **SHORT_WAITS})
    device = Device(driver, {"port": sim.path}, frames.put, watchdog_s=5.0, backoff=(0.2,))
    try:
        device.start()
        assert device.wait_for_state(DeviceState.STREAMING, 60.0)
        assert wait_until(lambda: device.stats().faults.get("implausible", 0) >= 3, 60.0)
    finally:
        device.stop(3.0)
        sim.stop()
    got = []
    while not frames.empty():
        got.append(frames.get())
    valid = [f.position[0] for f in got if f.valid[0]]
    assert len(valid) > 50
    assert max(abs(p[0] - 0.5) for p in valid) < 0.01   # every spike held
    assert sum(not f.valid[0] for f in got) >= 3            # held: invalid in its frame


FASTRAK_PERIOD_NS = 33_333_333  # 30 Hz per station: the stage allows a still sensor ~66 deg


def _about_x(deg: float) -> np.ndarray:
    return rotvec_to_quat(np.array([[np.radians(deg), 0.0, 0.0]]))


def _flip_stream(flip_check: bool):
    """A sensor turning slowly at 30 Hz; reading 10 has one quaternion word's sign
    flipped (the norm kept: no decoder can see it). Returns the stage and the flags."""
    f = stage(flip_check=flip_check)
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    base = np.array([0.9, 0.2, 0.35, -0.15])
    base /= np.linalg.norm(base)
    flags = []
    for k in range(16):
        step = rotvec_to_quat((axis * np.radians(1.5) * k)[None])[0]  # 45 deg/s
        w1, v1, w2, v2 = step[0], step[1:], base[0], base[1:]
        q = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])
        if k == 10:
            q = q * np.array([1.0, -1.0, 1.0, 1.0])  # x's sign bit flipped
        fr = frame([[0.3, -0.2, 1.0]], q[None], t_ns=k * FASTRAK_PERIOD_NS)
        f.check(fr)
        flags.append(bool(fr.valid[0]))
    return f, flags


def test_a_sign_flipped_quaternion_word_is_held_and_the_next_true_reading_accepted():
    _, flags_off = _flip_stream(flip_check=False)
    # without the test the flipped reading (a 25 deg turn the motion never made) passes
    assert all(flags_off)
    f, flags = _flip_stream(flip_check=True)
    assert flags[10] is False                        # held, as if lost
    assert all(flags[:10]) and all(flags[11:])       # the next true reading is accepted
    assert f.faults["implausible"] == 1 and f.rejected == 1


def test_a_sign_flipped_position_word_is_held():
    f = stage()
    for k in range(8):
        y = -0.04 if k != 5 else 0.04                 # 8 cm: within a still sensor's 24
        fr = frame([[0.3 + 0.001 * k, y, 1.0]], t_ns=k * FASTRAK_PERIOD_NS)
        f.check(fr)
        assert fr.valid[0] == (k != 5), k
    assert f.faults["implausible"] == 1


def test_a_real_turn_that_looks_like_a_sign_flip_is_accepted_a_reading_later():
    """A sensor still at +25 deg about x starts turning at -60 deg a frame (1800 deg/s)
    and keeps on: its first reading, -35 deg, is exactly the still pose with the x
    word's sign flipped, so it is held; the turn is not lost: every reading after it is
    accepted, and the stage keeps following the turn."""
    f = stage()
    flags = []
    angles = [25.0] * 6 + [25.0 - 60.0 * k for k in range(1, 10)]
    for k, deg in enumerate(angles):
        fr = frame([[0.0, 0.0, 1.0]], _about_x(deg), t_ns=k * FASTRAK_PERIOD_NS)
        f.check(fr)
        flags.append(bool(fr.valid[0]))
    assert all(flags[:6])
    assert flags[6] is False                         # -35 deg: suspected, held
    assert all(flags[7:])                            # the turn itself is accepted
    assert f.rejected == 1
    # the same turn without the suspicion test: nothing held
    g = stage(flip_check=False)
    for k, deg in enumerate(angles):
        fr = frame([[0.0, 0.0, 1.0]], _about_x(deg), t_ns=k * FASTRAK_PERIOD_NS)
        assert g.check(fr) == 0


def test_a_sustained_turn_held_as_a_flip_is_accepted_after_confirmation():
    """A turn whose readings keep looking like flips of the held pose (a tight limit
    after a still sensor keeps them all suspect) is accepted after ``confirm``."""
    f = stage(angular_acceleration=200.0)             # a still sensor may turn ~8 deg
    flags = []
    angles = [25.0] * 6 + [-35.0 - 0.5 * k for k in range(8)]   # moved, stays there
    for k, deg in enumerate(angles):
        fr = frame([[0.0, 0.0, 1.0]], _about_x(deg), t_ns=k * FASTRAK_PERIOD_NS)
        f.check(fr)
        flags.append(bool(fr.valid[0]))
    assert flags[6:9] == [False, False, True]        # confirmed by the third reading
    assert all(flags[9:])


def test_flip_settings_from_a_mapping():
    lim = PlausibilityLimits.from_settings({"plausible_flip_turn": 30.0,
                                            "plausible_flip_jump": 0.1,
                                            "plausible_flip_check": False})
    assert lim.flip_turn == pytest.approx(np.radians(30.0))
    assert lim.flip_jump == 0.1 and lim.flip_check is False
    assert PlausibilityLimits.from_settings({}).flip_check is True
