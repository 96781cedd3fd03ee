"""Postures carry an SMPTE timecode ([daemon.timecode]): configured rate and start (a
label or the time of day), one frame per frame of the rate on the posture's time or one
per posture; a recording keeps them, convert's summary and replay carry them through."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from support import free_port, wait_until

from mocapd import timecode as tc
from mocapd.daemon.config import (
    ActionConfig,
    AgentConfig,
    Config,
    DaemonSettings,
    TimecodeSettings,
    parse_config,
)
from mocapd.daemon.publisher import PostureRecording, read_posture_recording
from mocapd.daemon.service import Service
from mocapd.protocol import ControlClient, Subscriber
from mocapd.protocol.schema import PostureMessage, ProtocolError, Stamps
from mocapd.tomlsource import TomlError

SENSORS = 12
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])

DAEMON = """
[daemon]
control = "tcp://127.0.0.1:*"
publish = "tcp://127.0.0.1:*"
rate = 60.0
recordings_dir = "{recordings}"
{timecode}

[[agents]]
name = "alice"
[[agents.actions]]
kind = "nod"
name = "nod"
start = true
"""


def config(timecode: str, recordings: str = "/tmp/unused") -> str:
    return DAEMON.format(timecode=timecode, recordings=recordings)


# ---------------------------------------------------------------- configuration


def test_the_section_and_its_defaults():
    assert parse_config(config("")).daemon.timecode is None
    settings = parse_config(config("[daemon.timecode]")).daemon.timecode
    assert (settings.rate.name, settings.start, settings.advance) == ("30", "clock", "time")
    settings = parse_config(config('[daemon.timecode]\nrate = "59.94df"\n'
                                   'start = "10:00:00;00"\nadvance = "posture"')).daemon.timecode
    assert (settings.rate.name, settings.start, settings.advance) == (
        "59.94df", "10:00:00;00", "posture")
    assert parse_config(config("[daemon.timecode]\nrate = 25")).daemon.timecode.rate.nominal == 25


@pytest.mark.parametrize("body, key, words", [
    ("rate = 29.97", "daemon.timecode.rate", "ambiguous"),
    ("rate = 31", "daemon.timecode.rate", "unknown timecode rate"),
    ('start = "25:00:00:00"', "daemon.timecode.start", "out of range"),
    ('rate = "29.97df"\nstart = "00:01:00;00"', "daemon.timecode.start", "does not exist"),
    ('start = "noon"', "daemon.timecode.start", "expected a timecode"),
    ('advance = "sometimes"', "daemon.timecode.advance", "must be one of"),
    ("fps = 30", "daemon.timecode.fps", "unknown key"),
])
def test_bad_values_are_located_errors(body, key, words):
    with pytest.raises(TomlError) as info:
        parse_config(config("[daemon.timecode]\n" + body))
    assert info.value.key == key and words in str(info.value)


# ---------------------------------------------------------------- on a virtual clock


def test_time_of_day_start_follows_the_clock_frame_by_frame():
    rate = tc.RATES["30"]
    mono0 = 7_000_000_000
    # 13:45:10.5 UTC, one hour east of UTC: 14:45:10 and frame 15 local
    wall0 = ((13 * 60 + 45) * 60 + 10) * tc.NS_PER_S + tc.NS_PER_S // 2 + 19_000 * 86_400 * (
        tc.NS_PER_S)
    clock = TimecodeSettings(rate=rate, start="clock").clock(mono0, wall0, 3600)
    labels = [clock.stamp("a", mono0 + tc.frame_start_ns(i, rate))[0] for i in range(20)]
    assert labels[0] == "14:45:10:15" and labels[15] == "14:45:11:00"
    frames = [tc.from_timecode(x, rate) for x in labels]
    assert frames == list(range(frames[0], frames[0] + 20))
    utc = TimecodeSettings(rate=rate, start="utc").clock(mono0, wall0, 3600)
    assert utc.stamp("a", mono0)[0] == "13:45:10:15"
    # half a frame later is still the same frame; a time before the start counts back
    assert clock.stamp("a", mono0 + tc.frame_start_ns(1, rate) // 2)[0] == "14:45:10:15"
    assert clock.stamp("a", mono0 - 1)[0] == "14:45:10:14"


def test_drop_frame_time_mode_skips_the_labels_drop_frame_skips():
    rate = tc.RATES["29.97df"]
    clock = TimecodeSettings(rate=rate, start="00:00:59;27").clock(0, 0, 0)
    got = [clock.stamp("a", tc.frame_start_ns(i, rate) + 1000)[0] for i in range(5)]
    assert got == ["00:00:59;27", "00:00:59;28", "00:00:59;29", "00:01:00;02", "00:01:00;03"]
    clock = TimecodeSettings(rate=rate, start="00:09:59;29").clock(0, 0, 0)
    assert clock.stamp("a", tc.frame_start_ns(1, rate))[0] == "00:10:00;00"
    # a real hour on the clock is an hour of drop-frame labels, within a frame
    hour = clock.stamp("a", 3600 * tc.NS_PER_S)[0]
    assert hour in ("01:09:59;29", "01:10:00;00")


def test_posture_mode_counts_postures_per_agent():
    clock = TimecodeSettings(rate=tc.RATES["24"], start="01:00:00:00",
                             advance="posture").clock(0, 0, 0)
    assert [clock.stamp("a", 0)[0] for _ in range(3)] == [
        "01:00:00:00", "01:00:00:01", "01:00:00:02"]
    assert clock.stamp("b", 10**12) == ("01:00:00:00", 24 * 3600)


# ---------------------------------------------------------------- the wire


def test_the_posture_fields_round_trip_and_bad_ones_are_refused():
    message = PostureMessage("alice", 3, 0, np.zeros(4), np.zeros(3),
                             np.array([1.0, 0.0, 0.0, 0.0]), timecode="00:01:00;02",
                             frame=1800, timecode_rate="29.97df")
    payload = message.to_payload()
    back = PostureMessage.from_payload(payload)
    assert (back.timecode, back.frame, back.timecode_rate) == ("00:01:00;02", 1800, "29.97df")
    # a 1.0 reader's posture (no timecode) reads as before
    old = {k: v for k, v in payload.items() if k not in ("timecode", "frame", "timecode_rate")}
    assert PostureMessage.from_payload(old).timecode is None
    for key, value in (("timecode", "1:00:00:00"), ("timecode", 5), ("frame", -1),
                       ("frame", None), ("timecode_rate", 30)):
        with pytest.raises(ProtocolError) as info:
            PostureMessage.from_payload(dict(payload, **{key: value}))
        assert info.value.field == key
    with pytest.raises(ProtocolError, match="frame: missing"):
        PostureMessage("alice", 3, 0, np.zeros(4), np.zeros(3), np.array([1.0, 0, 0, 0]),
                       timecode="00:00:00:00", timecode_rate="30").to_payload()


# ---------------------------------------------------------------- a running daemon


def _collect(sub: Subscriber, n: int, timeout: float = 60.0) -> list[PostureMessage]:
    got: list[PostureMessage] = []

    def enough() -> bool:
        message = sub.recv(0.5)
        if message is not None and message.kind == "posture":
            got.append(message.body)
        return len(got) >= n
    assert wait_until(enough, timeout), len(got)
    return got


def test_a_daemon_stamps_one_frame_per_posture_and_a_recording_keeps_them(tmp_path):
    text = config('[daemon.timecode]\nrate = "30"\nstart = "01:00:00:00"\n'
                  'advance = "posture"', recordings=str(tmp_path))
    service = Service(parse_config(text)).start()
    client = ControlClient(service.endpoints["control"], timeout=30.0)
    try:
        with Subscriber(service.endpoints["publish"], agents=["alice"],
                        topics=("posture",)) as sub:
            _collect(sub, 1)
            client.start_recording("alice.postures", agent="alice")
            live = _collect(sub, 30)
        client.stop_recording(agent="alice")
    finally:
        client.close()
        service.stop()
    start = tc.from_timecode("01:00:00:00", tc.RATES["30"])
    # one frame per posture: the agent's first posture (seq 0) is the start label, the
    # n-th one frame n after it (messages lost on the way skip as many frames)
    for p in live:
        assert p.timecode_rate == "30"
        assert p.frame == start + p.seq
        assert p.timecode == tc.to_timecode(p.frame, tc.RATES["30"])
    assert live[-1].frame - live[0].frame >= 29
    _, recorded = read_posture_recording(tmp_path / "alice.postures")
    assert len(recorded) >= 10
    assert all(p.frame == start + p.seq for p in recorded)
    by_seq = {p.seq: p for p in live}
    common = [p for p in recorded if p.seq in by_seq]
    assert common and all(p.timecode == by_seq[p.seq].timecode for p in common)


def test_a_daemon_on_drop_frame_time_labels_the_posture_times(tmp_path):
    text = config('[daemon.timecode]\nrate = "29.97df"\nstart = "00:00:59;20"',
                  recordings=str(tmp_path))
    service = Service(parse_config(text)).start()
    try:
        with Subscriber(service.endpoints["publish"], agents=["alice"],
                        topics=("posture",)) as sub:
            got: list[PostureMessage] = []

            def past_the_minute() -> bool:
                message = sub.recv(0.5)
                if message is not None and message.kind == "posture":
                    got.append(message.body)
                return bool(got) and got[-1].frame >= 1805
            assert wait_until(past_the_minute, 60.0)
    finally:
        service.stop()
    rate = tc.RATES["29.97df"]
    frames = [p.frame for p in got]
    assert frames == sorted(frames) and frames[0] >= tc.from_timecode("00:00:59;20", rate)
    assert all(p.timecode == tc.to_timecode(p.frame, rate) for p in got)
    assert all(p.timecode_rate == "29.97df" for p in got)
    labels = {p.timecode for p in got}
    assert not labels & {"00:01:00;00", "00:01:00;01"}


# ---------------------------------------------------------------- convert and replay


def _recording(path, skeleton, frames: int = 40):
    from mocapd.protocol.skeleton_message import SkeletonMessage

    rate = tc.RATES["25"]
    rec = PostureRecording(path, "alice", SkeletonMessage.from_skeleton(skeleton, "alice")
                           .to_payload())
    t0 = 10**12
    for i in range(frames):
        frame = tc.from_timecode("10:00:00:00", rate) + i
        rec.write(PostureMessage(
            "alice", i, skeleton.version, np.array(skeleton.rest_dof, dtype=np.float32),
            np.array([0.01 * i, 0.9, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]),
            stamps=Stamps(publish_ns=t0 + i * 40_000_000),
            timecode=tc.to_timecode(frame, rate), frame=frame,
            timecode_rate="25").to_payload())
    rec.close()
    return path


def test_convert_and_replay_carry_the_timecodes(tmp_path):
    from mocapd.apps.replay import PostureRecordingFile, RecordingReplay, recording_to_bvh
    from mocapd.models.humanoid import build_humanoid

    rec = _recording(tmp_path / "take.postures", build_humanoid())
    summary = recording_to_bvh(PostureRecordingFile.open(rec), tmp_path / "take.bvh")
    assert summary.first_timecode == ("10:00:00:00", 900_000)
    assert summary.last_timecode == ("10:00:01:14", 900_039)
    assert summary.to_dict()["timecode_rate"] == "25"
    assert summary.to_dict()["last_timecode"] == {"timecode": "10:00:01:14", "frame": 900_039}
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    replay = RecordingReplay(PostureRecordingFile.open(rec), endpoint, speed=4.0).start()
    stop = threading.Event()
    with Subscriber(endpoint, topics=("posture", "skeleton")) as sub:
        thread = threading.Thread(target=replay.run, args=(stop,))
        thread.start()
        try:
            got = _collect(sub, 10)
        finally:
            stop.set()
            thread.join(30.0)
    for p in got:
        assert p.frame == 900_000 + p.seq and p.timecode_rate == "25"
        assert p.timecode == tc.to_timecode(p.frame, tc.RATES["25"])


# ---------------------------------------------------------------- device sample times


def _live_config(tmp_path) -> Config:
    from mocapd.mocap.calibration import Calibration
    from mocapd.mocap.placement import load_profile

    profile = load_profile("default-12")
    cal = Calibration(segments=profile.segments,
                      offsets=np.tile([1.0, 0.0, 0.0, 0.0], (SENSORS, 1)),
                      location_offset=np.zeros(3), pelvis_height=1.0)
    cal.save(tmp_path / "cal.json")
    live = ActionConfig(kind="live-mocap", name="live", start=True, duration=0.0,
                        params={"devices": ["sim"], "calibration": str(tmp_path / "cal.json"),
                                "stale": 60.0, "fade": 0.0})
    daemon = DaemonSettings(control="tcp://127.0.0.1:*", publish="tcp://127.0.0.1:*",
                            rate=5.0, timecode=TimecodeSettings(rate=tc.RATES["25"],
                                                                start="00:00:00:00"))
    return Config(daemon=daemon, agents=[AgentConfig(name="alice", actions=[live])])


def test_device_driven_postures_carry_their_sample_time_and_its_timecode(tmp_path):
    """Frames whose sensors were sampled one 25 fps frame apart (a virtual timeline of
    sample times, received whenever the machine delivers them): each posture stands for
    its frame's sample time (stamps.sample_ns, not the receive time) and its timecode is
    one frame after the previous one's."""
    from mocapd.drivers.frame import SensorFrame

    service = Service(_live_config(tmp_path)).start()
    period = 40_000_000  # one frame at 25 fps, exactly
    base = time.monotonic_ns()  # after the timecode began (the loop started)
    try:
        with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
            assert _collect(sub, 1)
            got: dict[int, PostureMessage] = {}
            for k in range(12):
                now = time.monotonic_ns()
                pos = np.zeros((SENSORS, 3))
                pos[:, 1] = np.linspace(0.2, 1.6, SENSORS)
                frame = SensorFrame(device="sim", sequence=k, position=pos,
                                    orientation=np.tile(IDENTITY, (SENSORS, 1)),
                                    valid=np.ones(SENSORS, dtype=bool), received_ns=now,
                                    decoded_ns=now,
                                    sample_ns=np.full(SENSORS, base + k * period))
                service.inject(frame)

                def arrived(now: int = now) -> bool:
                    message = sub.recv(0.5)
                    if message is not None and message.kind == "posture" and (
                            message.body.stamps.receive_ns == now):
                        got[now] = message.body
                    return now in got
                assert wait_until(arrived, 60.0)
    finally:
        service.stop()
    postures = list(got.values())
    assert [p.stamps.sample_ns for p in postures] == [base + k * period for k in range(12)]
    assert all(p.stamps.sample_ns != p.stamps.receive_ns for p in postures)
    frames = [p.frame for p in postures]
    assert frames == list(range(frames[0], frames[0] + 12))
    assert all(p.timecode == tc.to_timecode(p.frame, tc.RATES["25"]) for p in postures)
