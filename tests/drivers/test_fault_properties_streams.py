"""Long streams of a moving performer per device family, damaged byte by byte, decoded by
the real decoders through the plausibility stage, and solved by live mocap.

The machinery of the wire-fault properties (``test_fault_properties.py``) and of the
soak (``benchmarks/bench_fault_soak.py``), with the checks that hold on an undamaged
stream: the plausibility stage and the solver's rotation limit reject nothing of a real
performer's motion.

A family's clean stream is what its simulator sends while the warm-up motion
(``mocapd.evaluation.motions.warm_up``) plays, captured in-process on a virtual clock
(``mocapd.evaluation.rigs.in_process_rig``) as the chunks the host decoder was fed:
serial reads (Flock, FASTRAK, LIBERTY), CAN messages (Xsens), HID reports (Hydra).
Damage (``FaultInjector.inject``, drop / insert / flip per byte) goes into the bytes of
every chunk: a serial stream as one byte stream; a CAN message's data field or a HID
report each on its own (a drop or an insert changes its length, which the decoder sees).
"""

from __future__ import annotations

import functools
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from mocapd.animation.agent import Agent
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.plausibility import PlausibilityLimits
from mocapd.drivers.registry import get_driver
from mocapd.evaluation.ground_truth import (
    TRANSMITTER_AXES,
    TRANSMITTER_ORIGIN,
    _device_profile,
    rig_performer,
)
from mocapd.evaluation.motions import warm_up
from mocapd.evaluation.rigs import Rig, _BusMessage, default_placement, in_process_rig
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.placement import load_profile
from mocapd.models.humanoid import build_humanoid
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.source import TrackSource

FAMILIES = ("flock", "fastrak", "liberty", "xsens-can", "hydra")
#: Virtual time between two host reads (as ``mocapd.evaluation.ground_truth``).
STEP_S = 0.002
STILL_S = 1.0


@dataclass
class DeviceStream:
    """One device's clean stream: the chunks its decoder was fed, and their times."""

    name: str
    model: str
    settings: dict[str, Any]
    kind: str                                  # "serial", "can" or "hid"
    chunks: list[Any] = field(default_factory=list)
    times_ns: list[int] = field(default_factory=list)


@dataclass
class FamilyStream:
    family: str
    rig: Rig
    devices: list[DeviceStream]
    times: np.ndarray                          # the motion: frame times, DOF, GM
    dof: np.ndarray
    gm: np.ndarray
    seconds: float

    @property
    def byte_count(self) -> int:
        total = 0
        for d in self.devices:
            for c in d.chunks:
                total += len(c) if isinstance(c, bytes) else len(c.data) if c else 0
        return total


def _decoder_of(driver: Any) -> Any:
    decoder = getattr(driver, "decoder", None)
    return decoder if decoder is not None else driver._decoder


#: Seconds of motion in the tests' streams (the soak plays longer ones).
SECONDS = 5.0


def clean_stream(family: str, seconds: float = SECONDS) -> FamilyStream:
    """The family's undamaged stream of ``seconds`` of warm-up after a still second (made
    once per process)."""
    return _clean_stream(family, float(seconds))


@functools.cache
def _clean_stream(family: str, seconds: float) -> FamilyStream:
    skeleton = build_humanoid()
    times, dof, gm = warm_up(skeleton, seconds=seconds, still=STILL_S,
                             still_trunk=family == "hydra")
    profile = load_profile(default_placement(family))
    seg_pos, seg_quat = segment_poses(skeleton, dof, gm, profile.segments)
    track = TrackSource(times, seg_pos, seg_quat, loop=False)
    performer = rig_performer(track, len(profile.segments), seed=1)
    rig = in_process_rig(family, performer)
    devices = []
    for d in rig.devices:
        stream = DeviceStream(d.name, d.model, dict(d.settings),
                              get_driver(d.model).transport_kind)
        decoder = _decoder_of(d.driver)
        feed = decoder.feed

        def recording_feed(chunk: Any, received_ns: int, _s=stream, _feed=feed):
            _s.chunks.append(chunk)
            _s.times_ns.append(int(received_ns))
            return _feed(chunk, received_ns)

        decoder.feed = recording_feed
        if hasattr(decoder, "poll"):
            poll = decoder.poll

            def recording_poll(now_ns: int, _s=stream, _poll=poll):
                _s.chunks.append(None)
                _s.times_ns.append(int(now_ns))
                return _poll(now_ns)

            decoder.poll = recording_poll
        devices.append(stream)
    clock = rig.step_clock
    clock.go_virtual()
    rig.clock.arm()
    end = float(times[-1])
    while max((len(d.log.times) and d.log.times[-1]) for d in rig.devices) < end:
        clock.advance(STEP_S)
        for d in rig.devices:
            d.read()
    return FamilyStream(family, rig, devices, times, dof, gm, seconds)


# -- damage and decoding -----------------------------------------------------------------

def damage(stream: DeviceStream, rate: float, seed: int) -> tuple[list[Any], Counter[str]]:
    """The chunks with drops, inserts and flips at ``rate`` each per byte."""
    injector = FaultInjector(drop_rate=rate, insert_rate=rate, flip_rate=rate, seed=seed,
                             max_logged=0)
    out: list[Any] = []
    for chunk in stream.chunks:
        if chunk is None:
            out.append(None)
        elif isinstance(chunk, bytes):
            out.append(injector.inject(chunk)[0])
        elif stream.kind == "can":
            data = injector.inject(bytes(chunk.data))[0]
            out.append(_BusMessage(chunk.arbitration_id, data, len(data),
                                   chunk.is_extended_id, chunk.is_remote_frame,
                                   chunk.timestamp))
        else:
            out.append(injector.inject(bytes(chunk))[0])
    return out, injector.counts


def decode(stream: DeviceStream, chunks: list[Any], *, checked: bool) -> tuple[
        list[SensorFrame], dict[str, int]]:
    """Frames of ``chunks`` by the model's offline decoder (through the plausibility
    stage when ``checked``) and its fault counts."""
    cls = get_driver(stream.model)
    decoder = (cls.checked_decoder if checked else cls.decoder_for)(stream.name,
                                                                    stream.settings)
    frames: list[SensorFrame] = []
    for chunk, t in zip(chunks, stream.times_ns, strict=True):
        if chunk is None:
            frames += decoder.poll(t)
        else:
            frames += decoder.feed(chunk, t)
    for frame in frames:
        frame.device = stream.name
    return frames, decoder.faults.snapshot()


# -- comparing with the truth ------------------------------------------------------------

@dataclass
class Verdict:
    """Published readings of a damaged stream against the clean stream's."""

    readings: int = 0
    wrong: int = 0          # match no true record
    one_word: int = 0       # of those: wrong in one position word, or the orientation only
    other: int = 0          # of those: anything else (flips + misframed)
    flips: int = 0          # of the other: several words, each position word one bit off
    misframed: int = 0      # of the other: the rest (shifted bytes, another record's words)
    beyond: int = 0         # of those: farther from the truth than the checks allow
    worst_m: float = 0.0    # the largest position error of a wrong reading
    worst_deg: float = 0.0
    samples: list[str] = field(default_factory=list)


def truth_index(frames: list[SensorFrame]) -> dict[tuple[int, bytes, bytes], int]:
    """Every true reading (sensor, position bytes, orientation bytes) -> its receive time."""
    out = {}
    for f in frames:
        pos = f.position if f.has_position else np.zeros_like(f.position)
        for i in np.flatnonzero(f.valid):
            out[(int(i), pos[i].tobytes(), f.orientation[i].tobytes())] = f.received_ns
    return out


#: The unit of a family's position words where they are float32 (the Polhemus binary
#: formats, inches by default): the judge tells one-bit flips of them from other damage.
POSITION_WORD_UNIT = {"fastrak": 0.0254, "liberty": 0.0254}


def _one_bit_off(a: np.ndarray, b: np.ndarray, unit: float) -> np.ndarray:
    """Per element: whether float32 words ``a / unit`` and ``b / unit`` differ in one bit."""
    xa = np.asarray(a / unit, dtype=np.float32).view(np.uint32)
    xb = np.asarray(b / unit, dtype=np.float32).view(np.uint32)
    x = xa ^ xb
    return (x != 0) & ((x & (x - np.uint32(1))) == 0)


def judge(frames: list[SensorFrame], clean: list[SensorFrame], *,
          unit: float | None = None) -> Verdict:
    """Every published reading of ``frames`` against the true ones (``clean``).

    ``unit``: the family's float32 position word unit (:data:`POSITION_WORD_UNIT`):
    a reading wrong in several words counts as ``flips`` when each wrong position word
    is one bit off the nearest true record's (the orientation, normalised, as one word
    besides), else as ``misframed``; without it every such reading is ``misframed``."""
    truth = truth_index(clean)
    period = frame_period(clean)
    by_sensor: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for i in range(clean[0].sensor_count):
        rows = [(f.received_ns, f.position[i], f.orientation[i]) for f in clean if f.valid[i]]
        by_sensor[i] = (np.array([r[0] for r in rows], dtype=np.int64),
                        np.array([r[1] for r in rows]), np.array([r[2] for r in rows]))
    v = Verdict()
    limits = PlausibilityLimits()
    last_ns = np.full(clean[0].sensor_count, -1, dtype=np.int64)
    for f in frames:
        pos = f.position if f.has_position else np.zeros_like(f.position)
        for i in np.flatnonzero(f.valid):
            v.readings += 1
            # the stage's own clock: never less than a frame period (frames of one read)
            dt = max((f.received_ns - last_ns[i]) / 1e9, period) if last_ns[i] >= 0 else 1.0
            last_ns[i] = f.received_ns
            if (int(i), pos[i].tobytes(), f.orientation[i].tobytes()) in truth:
                continue
            v.wrong += 1
            t, tp, tq = by_sensor[int(i)]
            near = np.flatnonzero(np.abs(t - f.received_ns) <= 60_000_000)
            if near.size == 0:
                v.other += 1
                v.misframed += 1
                continue
            turn = 2 * np.degrees(np.arccos(np.minimum(
                np.abs(tq[near] @ f.orientation[i]), 1.0)))
            if f.has_position:
                dist = np.linalg.norm(tp[near] - f.position[i], axis=1)
                same_pos_axes = (tp[near] == f.position[i]).sum(axis=1)
            else:
                dist = np.zeros(near.size)
                same_pos_axes = np.full(near.size, 3)
            same_quat = (tq[near] == f.orientation[i]).all(axis=1)
            # one wrong position word (the orientation exact, two axes exact), or the
            # orientation alone (its words are normalised together: which one is wrong
            # cannot be told)
            one = (same_quat & (same_pos_axes >= 2)) | (same_pos_axes == 3)
            k = int(np.argmin(dist + turn / 10.0 + np.where(one, 0.0, 1e3)))
            v.worst_m = max(v.worst_m, float(dist[k]))
            v.worst_deg = max(v.worst_deg, float(turn[k]))
            # What the plausibility stage lets through since this sensor's last reading
            # (the reading before may itself have been wrong by as much: twice that).
            bound_m = 2 * (limits.speed * dt + limits.position_slack)
            bound_deg = 2 * np.degrees(limits.turn_rate * dt + limits.turn_slack)
            if dist[k] > bound_m or turn[k] > bound_deg:
                v.beyond += 1
                if len(v.samples) < 5:
                    v.samples.append(f"beyond: sensor {i} at {f.received_ns / 1e9:.3f} s: "
                                     f"{dist[k] * 100:.1f} cm, {turn[k]:.1f} deg off after "
                                     f"{dt * 1000:.0f} ms")
            if one[k]:
                v.one_word += 1
            else:
                v.other += 1
                differ = tp[near[k]] != f.position[i]
                if unit is not None and _one_bit_off(
                        tp[near[k]][differ], f.position[i][differ], unit).all():
                    v.flips += 1
                    continue
                v.misframed += 1
                if len(v.samples) < 5:
                    v.samples.append(f"sensor {i} at {f.received_ns / 1e9:.3f} s: "
                                     f"{dist[k] * 100:.1f} cm, {turn[k]:.1f} deg off")
    return v


# -- live mocap over the frames ----------------------------------------------------------

def _action(stream: FamilyStream, max_joint_step: float | None) -> tuple[Agent, Any]:
    skeleton = build_humanoid()
    rig = stream.rig
    profile = load_profile(default_placement(stream.family))
    agent = Agent("performer", skeleton)
    params: dict[str, Any] = dict(
        profile=_device_profile(rig, profile), devices=[d.name for d in rig.devices],
        tracker_axes=TRANSMITTER_AXES, tracker_origin=TRANSMITTER_ORIGIN,
        drive_location=True, stale=10.0, shares=rig.shares)
    if max_joint_step is not None:
        params["max_joint_step"] = max_joint_step
    return agent, agent.create_action("live-mocap", "live", **params)


def _merged(frames_by_device: dict[str, list[SensorFrame]]) -> list[SensorFrame]:
    return sorted((f for fs in frames_by_device.values() for f in fs),
                  key=lambda f: f.received_ns)


def clean_frames(family: str, seconds: float = SECONDS) -> dict[str, list[SensorFrame]]:
    """Per device, the frames of the undamaged stream (no plausibility stage)."""
    return _clean_frames(family, float(seconds))


@functools.cache
def _clean_frames(family: str, seconds: float) -> dict[str, list[SensorFrame]]:
    stream = clean_stream(family, seconds)
    return {d.name: decode(d, d.chunks, checked=False)[0] for d in stream.devices}


@functools.cache
def calibration(family: str, seconds: float) -> Any:
    """The calibration of live mocap on the clean stream's still start."""
    stream = clean_stream(family, seconds)
    _, action = _action(stream, None)
    rest = np.asarray(stream.gm[0, :3, 3], float) if stream.rig.has_position else None
    calibrator = action.calibrate(window_s=0.5, still_deg=0.5, still_mm=3.0,
                                  rest_location=rest)
    for frame in _merged(clean_frames(family, seconds)):
        action.feed(frame)
        if calibrator.result is not None:
            return calibrator.result
    raise AssertionError(f"{family}: calibration never completed")


def solve(stream: FamilyStream, frames_by_device: dict[str, list[SensorFrame]], *,
          max_joint_step: float | None = None) -> tuple[np.ndarray, Any]:
    """Posture DOF (P, n_dof) of live mocap over the frames on their own (virtual)
    clock, from the end of the still start (calibrated on the clean stream); and the
    action."""
    agent, action = _action(stream, max_joint_step)
    action.set_calibration(calibration(stream.family, stream.seconds))
    agent.start("live", duration=0.0)
    first = stream.rig.devices[0].name
    begin = stream.devices[0].times_ns[0] + int(STILL_S * 1e9)
    postures = []
    last = None
    for frame in _merged(frames_by_device):
        action.feed(frame)
        if frame.device != first or frame.received_ns < begin:
            continue
        t = frame.received_ns / 1e9
        if last is not None and t <= last:
            continue
        last = t
        postures.append(np.array(agent.update(t).dof))
    return np.array(postures), action


def dof_jumps(postures: np.ndarray) -> np.ndarray:
    """(P - 1,) the largest DOF change between consecutive postures, radians (wrapped)."""
    step = np.diff(postures, axis=0)
    step = (step + np.pi) % (2 * np.pi) - np.pi
    return np.abs(step).max(axis=1)


def motion_step(stream: FamilyStream, frame_period_s: float) -> float:
    """The motion's own largest DOF change in ``frame_period_s``, radians."""
    times, dof = stream.times, stream.dof
    lag = max(1, round(frame_period_s / (times[1] - times[0])))
    return float(np.abs(dof[lag:] - dof[:-lag]).max())


def frame_period(frames: list[SensorFrame]) -> float:
    t = np.array([f.received_ns for f in frames], dtype=np.int64)
    return float((t[-1] - t[0]) / max(len(t) - 1, 1) / 1e9)


# -- the undamaged streams -----------------------------------------------------------------

@pytest.mark.parametrize("family", FAMILIES)
def test_a_real_performer_is_never_rejected(family: str) -> None:
    """Undamaged: the plausibility stage rejects nothing of the warm-up, the frames equal
    the unchecked decoder's, and live mocap refuses no joint rotation."""
    stream = clean_stream(family)
    by_device = {}
    for d in stream.devices:
        raw, _ = decode(d, d.chunks, checked=False)
        frames, faults = decode(d, d.chunks, checked=True)
        assert faults.get("implausible", 0) == 0, (d.name, faults)
        assert [f.valid.tolist() for f in frames] == [f.valid.tolist() for f in raw]
        by_device[d.name] = frames
    postures, action = solve(stream, by_device)
    assert action.solver.refused == 0
    assert len(postures) > 100


def test_the_rig_is_the_same_in_every_run() -> None:
    """The in-process rig runs on a virtual clock from power-on, the drivers' handshakes
    included: two rigs give the same chunks at the same times (the undamaged posture
    allowance of the properties does not move between runs)."""
    first = _clean_stream.__wrapped__("fastrak", 1.0)
    second = _clean_stream.__wrapped__("fastrak", 1.0)
    assert len(first.devices) == 3                       # three units, handshaken in turn
    for a, b in zip(first.devices, second.devices, strict=True):
        assert a.times_ns == b.times_ns
        assert a.chunks == b.chunks
        assert sum(len(c) for c in a.chunks if c) > 1000


@pytest.mark.parametrize("family", ("xsens-can", "hydra"))
def test_every_rig_reads_through_the_plausibility_stage(family: str) -> None:
    """The CAN and HID rigs' frames pass the driver's plausibility stage, as the daemon's
    (its ``read_frames``) do: the stage has measured the stream's frame period."""
    stream = clean_stream(family)
    for d in stream.rig.devices:
        stage = d.driver.plausibility
        period = frame_period(clean_frames(family)[d.name])
        assert stage.period == pytest.approx(period, rel=0.2)
        assert stage.rejected == 0
