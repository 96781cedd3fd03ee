"""Ground truth for live mocap: a known motion through a simulated rig, reconstructed.

:func:`evaluate` drives the simulators' virtual performer with a motion of the
humanoid, streams it through a device family's simulator and the real driver stack
(handshake and codec, stepped in-process on a virtual clock), calibrates a live-mocap
action on the still start of the motion, runs it on every frame and compares the result
with the motion itself:

- per joint of the skeleton, with its status (:data:`STATUSES`: sensed, shared,
  unobservable, uncovered), the RMS and largest angle error over its DOF, and how far
  the motion moves it; a warning for every DOF the motion moves that the placement
  cannot observe;
- per sensed segment, the world orientation error (covers the multijoint spine/neck);
- the global position error of the pelvis node (devices with positions);
- the per-frame errors (:class:`ErrorSeries`, for plots).

Each posture is compared with the motion at the time it stands for: the action's
``sample_time_ns`` (the time its sensors were aligned to, from the drivers' sample
stamps) less the median over the sensors of how late their stamps are (each stamp
against the sensor's true sample time, matched by content with what the simulators
logged). A delay common to every sensor (the line, a device that stamps nothing) is
latency, not reconstruction error, and is reported apart (``stamp_late_ms``); readings
of different times mixed in one posture, or stamps wrong relative to each other, are
errors. Past its last frame the motion holds that frame, as the simulated performer
does. The true sample times also give the skew between the sensors of a frame.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocapd.animation.agent import Agent
from mocapd.drivers.frame import SensorFrame
from mocapd.evaluation.rigs import Rig, in_process_rig
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.placement import PlacementProfile, SensorPlacement, load_profile
from mocapd.mocap.solver import OrientationSolver
from mocapd.rotations import (
    matrix_to_quat,
    matrix_to_rotvec,
    quat_conjugate,
    quat_multiply,
    quat_to_matrix,
    rotvec_to_matrix,
    rotvec_to_quat,
)
from mocapd.simulators.performer import SensorMount, VirtualPerformer, z_down_transmitter
from mocapd.simulators.source import TrackSource

log = logging.getLogger(__name__)

#: Where the transmitter sits for an evaluation: behind the performer, above the head,
#: Z down and X towards the performer's front (tracker axes +z,-x,-y in world terms).
TRANSMITTER_ORIGIN = (0.0, 2.0, -0.8)
TRANSMITTER_AXES = ("+z", "-x", "-y")


#: Statuses of a joint in a report: what the placement can tell of it.
#: ``sensed``: the only fitted joint of a sensor pair's group (determined exactly);
#: ``shared``: one of several fitted joints of a group (the multijoint split: only the
#: group's segment is a fair measure); ``unobservable``: in a sensed group but held at
#: rest (its rotation is carried by another joint of the group about the same axes:
#: clavicle, twists, hip girdle, the pelvis joint beside the Global Motion node);
#: ``uncovered``: on no path between sensed segments (left to other actions).
STATUSES = ("sensed", "shared", "unobservable", "uncovered")
#: A DOF the source motion moves by more than this (degrees from rest) counts as moved.
MOVED_DEG = 0.5


@dataclass
class JointError:
    """Angle errors of one joint (largest over its DOF per frame), in degrees.

    ``rms_deg`` / ``max_deg`` against the source motion at the posture's sample time;
    ``path_rms_deg`` / ``path_max_deg`` against the same solver fed with the true segment
    orientations at that time (what a perfect device path would give: it differs from
    the motion only where the solver splits a group otherwise than the motion).
    ``moved_deg``: how far the source motion moves the joint's DOF from rest.
    """

    name: str
    rms_deg: float
    max_deg: float
    status: str
    path_rms_deg: float = 0.0
    path_max_deg: float = 0.0
    moved_deg: float = 0.0

    @property
    def sensed(self) -> bool:
        """Determined by one sensor pair (the acceptance bounds apply)."""
        return self.status == "sensed"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "status": self.status, "sensed": self.sensed,
                "rms_deg": self.rms_deg, "max_deg": self.max_deg,
                "path_rms_deg": self.path_rms_deg, "path_max_deg": self.path_max_deg,
                "moved_deg": self.moved_deg}


@dataclass
class ErrorSeries:
    """Per-frame errors of a report (for plots): ``times`` (F,) the motion time each
    posture stands for, seconds; ``joints`` name -> (F,) degrees (every joint);
    ``segments`` name -> (F,) degrees; ``position_mm`` (F,) or None."""

    times: np.ndarray
    joints: dict[str, np.ndarray]
    segments: dict[str, np.ndarray]
    position_mm: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"times": np.round(self.times, 6).tolist(),
                "joints": {k: np.round(v, 4).tolist() for k, v in self.joints.items()},
                "segments": {k: np.round(v, 4).tolist() for k, v in self.segments.items()},
                "position_mm": (None if self.position_mm is None
                                else np.round(self.position_mm, 4).tolist())}


@dataclass
class EvaluationReport:
    family: str
    frames: int
    rate_hz: float
    joints: list[JointError]                         # every joint of the skeleton
    segments: dict[str, tuple[float, float]]        # name -> (rms_deg, max_deg)
    position_rms_mm: float | None
    position_max_mm: float | None
    noise: dict[str, float]
    faults: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    skew_ms: float = 0.0
    #: how late the drivers' sample stamps are against the true sample times, ms
    #: (median over sensors and frames), and how far apart the lateness of the sensors
    #: of one device frame is (95th percentile: what would misalign them)
    stamp_late_ms: float = 0.0
    stamp_spread_ms: float = 0.0
    align: str = "interpolate"
    warnings: list[str] = field(default_factory=list)
    series: ErrorSeries | None = None

    def joint(self, name: str) -> JointError:
        """The row of joint ``name``."""
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(name)

    def worst_sensed_rms_deg(self, path: bool = False) -> float:
        """The largest RMS error of a sensed joint (against the motion, or ``path``)."""
        return max((j.path_rms_deg if path else j.rms_deg for j in self.joints if j.sensed),
                   default=0.0)

    def to_dict(self, series: bool = False) -> dict[str, Any]:
        """Plain form for JSON (with ``series``: the per-frame errors too)."""
        out = {
            "family": self.family, "frames": self.frames, "rate_hz": self.rate_hz,
            "align": self.align,
            "joints": [j.to_dict() for j in self.joints],
            "segments": {k: {"rms_deg": v[0], "max_deg": v[1]}
                         for k, v in self.segments.items()},
            "position_rms_mm": self.position_rms_mm, "position_max_mm": self.position_max_mm,
            "noise": self.noise, "faults": self.faults, "notes": self.notes,
            "warnings": self.warnings, "skew_ms": self.skew_ms,
            "stamp_late_ms": self.stamp_late_ms, "stamp_spread_ms": self.stamp_spread_ms,
        }
        if series and self.series is not None:
            out["series"] = self.series.to_dict()
        return out

    def table(self) -> str:
        """The per-joint table ``mocapd eval-mocap`` prints: every joint with its status
        (joints the placement leaves out are listed, never dropped)."""
        lines = [f"{self.family}: {self.frames} frames at {self.rate_hz:.1f} Hz"
                 + (f", noise {self.noise}" if any(self.noise.values()) else ", no noise")
                 + f", sensors aligned: {self.align}",
                 f"{'joint':<20} {'rms deg':>9} {'max deg':>9} {'path rms':>9} "
                 f"{'path max':>9} {'moved':>7}  status"]
        for j in self.joints:
            lines.append(f"{j.name:<20} {j.rms_deg:9.3f} {j.max_deg:9.3f} "
                         f"{j.path_rms_deg:9.3f} {j.path_max_deg:9.3f} {j.moved_deg:7.1f}  "
                         f"{j.status}")
        lines.append(f"{'segment':<20} {'rms deg':>9} {'max deg':>9}")
        for name, (rms, mx) in self.segments.items():
            lines.append(f"{name:<20} {rms:9.3f} {mx:9.3f}")
        if self.position_rms_mm is not None:
            lines.append(f"global position: rms {self.position_rms_mm:.3f} mm, "
                         f"max {self.position_max_mm:.3f} mm")
        else:
            lines.append("global position: not measured (no pelvis sensor, or orientation-only "
                         "sensors)")
        if self.faults:
            lines.append("faults: " + ", ".join(f"{k} {v}" for k, v in self.faults.items()))
        lines.extend(self.notes)
        lines.extend(f"warning: {w}" for w in self.warnings)
        return "\n".join(lines)


def sensor_mounts(count: int, seed: int) -> list[SensorMount]:
    """Sensors strapped at arbitrary angles, a few centimetres off the segment axis."""
    rng = np.random.default_rng(seed)
    return [SensorMount(i, rotvec_to_quat(rng.normal(0.0, 0.8, 3)),
                        rng.uniform(-0.05, 0.05, 3)) for i in range(count)]


def rig_performer(segments: Any, count: int, *, seed: int, position_noise_mm: float = 0.0,
                  orientation_noise_deg: float = 0.0) -> VirtualPerformer:
    """The virtual performer of every simulated rig (evaluation, calibration, captures,
    ``mocapd sim --motion``): ``count`` sensors mounted by :func:`sensor_mounts` on the
    segment source ``segments``, read by a Z-down transmitter at
    :data:`TRANSMITTER_ORIGIN` (tracker axes :data:`TRANSMITTER_AXES` in world terms)."""
    p_wt, q_wt = z_down_transmitter(TRANSMITTER_ORIGIN)
    return VirtualPerformer(segments, sensor_mounts(count, seed), transmitter_position=p_wt,
                            transmitter_orientation=q_wt, position_noise_mm=position_noise_mm,
                            orientation_noise_deg=orientation_noise_deg, seed=seed)


#: Orientation steps finer than every device's quantisation and coarser than its noise-free
#: jitter (the Flock's 14-bit quaternions: ~0.014 degree), radians.
ORIENTATION_QUANTUM_RAD = float(np.radians(0.03))


class _SensorMatcher:
    """Finds, per sensor, the logged sample a frame's reading was encoded from.

    Devices sample their sensors at their own instants (a Fastrak takes its stations in
    turn). A frame's readings were measured shortly before its last byte arrived, so
    the candidates are the samples logged in the ``latency_s`` before the frame's host
    receive time; among them each sensor takes the one its reading agrees with best.
    """

    def __init__(self, log_times: np.ndarray, log_host_ns: np.ndarray, log_pos: np.ndarray,
                 log_quat: np.ndarray, latency_s: float = 0.15) -> None:
        self.times = log_times
        self.host_ns = log_host_ns
        self.pos = log_pos
        self.quat = log_quat
        self.latency_ns = int(latency_s * 1e9)

    def times_of(self, received_ns: int, frame_pos: np.ndarray | None,
                 frame_quat: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The true sample time of each sensor of the frame, and whether it is sure (one
        candidate only agrees with the reading: a still sensor's is not); None: no
        candidate."""
        start = int(np.searchsorted(self.host_ns, received_ns - self.latency_ns))
        stop = int(np.searchsorted(self.host_ns, received_ns, side="right"))
        if stop <= start:
            return None
        dots = np.abs(np.einsum("kni,ni->kn", self.quat[start:stop], frame_quat))
        score = 2.0 * np.arccos(np.minimum(dots, 1.0))          # radians
        tied = score <= score.min(axis=0) + ORIENTATION_QUANTUM_RAD
        if frame_pos is not None and np.isfinite(frame_pos).all():
            # Among the samples whose orientation agrees as well as the best one up to
            # the devices' orientation quantisation (~0.03 degree), the nearest in
            # position: a sensor that moves without turning is placed by its position,
            # and a coarse position (the Hydra's millimetres) cannot outvote orientation.
            near = score <= score.min(axis=0) + ORIENTATION_QUANTUM_RAD
            dist = np.linalg.norm(self.pos[start:stop] - frame_pos, axis=-1)
            score = np.where(near, dist, np.inf)
        # Ties (a still sensor) go to the newest candidate, the usual case of a device
        # that sends what it just measured.
        newest_first = np.argmin(score[::-1], axis=0)
        chosen = self.times[stop - 1 - newest_first]
        # Sure: no sample of another time agrees as well (a simulator that logs every
        # sensor apart logs one time many times).
        sure = ~np.any(tied & (self.times[start:stop, None] != chosen), axis=0)
        return chosen, sure


def evaluate(skeleton: Any, times: np.ndarray, dof: np.ndarray, gm: np.ndarray, *,
             family: str = "flock", placement: str | PlacementProfile = "default-12",
             position_noise_mm: float = 0.0, orientation_noise_deg: float = 0.0,
             seed: int = 1, calibration_s: float = 0.5, align: str = "interpolate",
             hold_s: float = 0.0, host_delay_s: float = 0.0,
             progress: Any = None) -> EvaluationReport:
    """Run ``dof``/``gm`` frames at ``times`` through ``family`` and compare (module doc).

    The motion must start with the performer still in the reference posture for at least
    ``calibration_s`` plus a few frames (``mocapd.evaluation.motions.warm_up`` does).
    ``align`` is the live-mocap action's alignment mode (``interpolate``, ``predict``,
    ``off``). ``hold_s``: how long to go on after the motion's last frame (the performer
    holds it, as the simulators do). ``host_delay_s``: a busy host, which reads its
    devices at random intervals of up to this long (seeded by ``seed``) and stamps what
    it reads with the read's time, CAN messages included.

    The simulators are stepped in-process on a virtual clock
    (:func:`~mocapd.evaluation.rigs.in_process_rig`): the figures are the same on a
    quiet and on a loaded machine. ``progress(done_s, total_s)`` is called as the motion
    plays.
    """
    profile = placement if isinstance(placement, PlacementProfile) else load_profile(placement)
    segments = profile.segments
    seg_pos, seg_quat = segment_poses(skeleton, dof, gm, segments)
    track = TrackSource(times, seg_pos, seg_quat, loop=False)
    performer = rig_performer(track, len(segments), seed=seed,
                              position_noise_mm=position_noise_mm,
                              orientation_noise_deg=orientation_noise_deg)
    rig, received, drivers = _play_in_process(family, performer, times, progress,
                                              max(0.0, float(hold_s)),
                                              max(0.0, float(host_delay_s)), seed)
    faults: dict[str, int] = {}
    for driver in drivers:
        for kind, n in driver.faults.snapshot().items():
            faults[kind] = faults.get(kind, 0) + n
    return _compare(skeleton, times, dof, gm, track, rig, profile, received, faults,
                    {"position_mm": position_noise_mm, "orientation_deg": orientation_noise_deg},
                    calibration_s, align)


#: Virtual time between two reads of the in-process devices (a host polling its ports
#: every 2 ms; the pty server batches bytes as finely).
STEP_S = 0.002


def _play_in_process(family: str, performer: VirtualPerformer, times: np.ndarray,
                     progress: Any, hold_s: float = 0.0, host_delay_s: float = 0.0,
                     seed: int = 1) -> tuple[Rig, list[SensorFrame], list[Any]]:
    """The motion (and ``hold_s`` of its last pose) through the family's in-process rig
    on a virtual clock, read every :data:`STEP_S` or, by a busy host, at random
    intervals of up to ``host_delay_s``."""
    rig = in_process_rig(family, performer, read_stamps=host_delay_s > 0)
    rng = np.random.default_rng(seed)
    clock = rig.step_clock
    assert clock is not None
    received: list[SensorFrame] = []
    clock.go_virtual()
    rig.clock.arm()
    end = float(times[-1]) + hold_s
    # Virtual time: a motion that does not play through in its length plus the devices'
    # start-up is a simulator bug, not a slow machine.
    limit = clock.now() + float(times[-1] - times[0]) + hold_s + 30.0
    steps = 0
    next_read = clock.now()
    while True:
        clock.advance(STEP_S)
        if clock.now() >= next_read:
            for d in rig.devices:
                assert d.read is not None
                received += d.read()
            next_read = clock.now() + float(rng.uniform(0.0, host_delay_s))
        newest = max((len(d.log.times) and d.log.times[-1]) for d in rig.devices)
        if newest >= end:
            break
        if clock.now() > limit:
            raise RuntimeError(f"{family}: the motion did not play through "
                               f"(simulated time {newest:.1f} of {end:.1f} s)")
        steps += 1
        if progress is not None and steps % 50 == 0:
            progress(newest, end)
    return rig, received, [d.driver for d in rig.devices]


def _device_profile(rig: Rig, profile: PlacementProfile) -> PlacementProfile:
    """The placement with each sensor bound to the rig device that carries it."""
    owner: dict[int, tuple[str, int]] = {}
    for d in rig.devices:
        for k, sensor in enumerate(d.sensors):
            owner[sensor] = (d.name, k)
    placed = [SensorPlacement(s.segment, owner[i][1], owner[i][0])
              for i, s in enumerate(profile.sensors)]
    return PlacementProfile(profile.name, tuple(placed), profile.description)


def _motion_offset_ns(rig: Rig) -> int:
    """Host (step clock) ns at the motion's time 0: the devices' sample logs hold both
    clocks for every sample measured since the motion started."""
    times, host_ns, _, _ = rig.devices[0].log.snapshot()
    playing = np.flatnonzero(times > 0)
    if not len(playing):
        raise RuntimeError(f"{rig.family}: no sample was measured while the motion played")
    k = int(playing[-1])
    return int(host_ns[k]) - round(float(times[k]) * 1e9)


def _to_motion_clock(frame: SensorFrame, offset_ns: int) -> None:
    """A frame's host stamps moved to the motion's clock (calibration windows, fades,
    staleness and the posture's sample time then follow the motion)."""
    frame.received_ns -= offset_ns
    if frame.sample_ns is not None:
        frame.sample_ns = np.asarray(frame.sample_ns, dtype=np.int64) - offset_ns


def _compare(skeleton: Any, times: np.ndarray, dof: np.ndarray, gm: np.ndarray,
             track: TrackSource, rig: Rig, profile: PlacementProfile,
             frames: list[SensorFrame], faults: dict[str, int],
             noise: dict[str, float], calibration_s: float,
             align: str = "interpolate") -> EvaluationReport:
    agent = Agent("performer", skeleton)
    action = agent.create_action(
        "live-mocap", "live", profile=_device_profile(rig, profile),
        devices=[d.name for d in rig.devices], tracker_axes=TRANSMITTER_AXES,
        tracker_origin=TRANSMITTER_ORIGIN, drive_location=True, stale=10.0,
        shares=rig.shares, align=align)
    # The same solver on the true segment orientations at the posture's time: what a
    # perfect device path would give.
    reference = OrientationSolver(skeleton, profile.segments, rig.shares, "pelvis")
    # The motion starts in the reference posture: that is where the pelvis node is.
    rest_location = np.asarray(gm[0, :3, 3], dtype=float) if rig.has_position else None
    # Still means still up to the sensor noise (a few standard deviations of it).
    calibrator = action.calibrate(
        window_s=calibration_s, still_deg=max(0.5, 6 * noise["orientation_deg"]),
        still_mm=max(3.0, 6 * noise["position_mm"]), rest_location=rest_location)
    matchers = {}
    rows = {}
    for d in rig.devices:
        matchers[d.name] = _SensorMatcher(*d.log.snapshot())
        rows[d.name] = np.array(d.sensors, dtype=np.intp)
    offset_ns = _motion_offset_ns(rig)
    sensor_time = np.zeros(len(profile.segments))
    sensor_late = np.full(len(profile.segments), np.nan)  # stamp - true sample time, s
    lates: list[float] = []
    spreads: list[float] = []
    statuses = joint_statuses(action)
    names = [j.name for j in skeleton.joints]
    dof_index = _joint_dof_index(skeleton)
    moved = _moved_deg(skeleton, dof, dof_index)
    rest_dof = np.asarray(skeleton.rest_dof, dtype=float)
    err_rows: list[np.ndarray] = []
    path_rows: list[np.ndarray] = []
    seg_rows: list[np.ndarray] = []
    pose_times: list[float] = []
    pos_err: list[float] = []
    nodes = np.array([skeleton.segment_node(s) for s in profile.segments])
    started = False
    first = rig.devices[0].name
    last_t = None
    skews: list[float] = []
    measures_location = rig.has_position and "pelvis" in profile.segments
    for frame in frames:
        matched = matchers[frame.device].times_of(
            frame.received_ns, frame.position if frame.has_position else None,
            frame.orientation)
        if matched is None:
            continue
        t_sensor, sure = matched
        sensor_time[rows[frame.device]] = t_sensor
        _to_motion_clock(frame, offset_ns)
        # A still sensor's true time is not known (any still sample matches), nor is
        # that of a sample measured before the motion started (all at its time 0): the
        # sensor's last sure lateness stands.
        sure &= (t_sensor > 0) & frame.valid
        r = rows[frame.device][sure]
        frame_late = (frame.sample_times_ns() * 1e-9 - t_sensor)[sure]
        sensor_late[r] = frame_late
        if frame_late.size > 1 and float(t_sensor.max()) > float(times[0]) + calibration_s:
            spreads.append(float(frame_late.max() - frame_late.min()))
        action.feed(frame)
        if frame.device != first:
            continue
        if not started:
            if calibrator.result is None:
                continue
            agent.start("live", duration=0.0)
            started = True
        t_now = frame.received_ns * 1e-9
        if last_t is not None and t_now <= last_t:
            continue
        last_t = t_now
        posture = agent.update(t_now)
        if action.sample_time_ns is None:
            continue
        known = sensor_late[np.isfinite(sensor_late)]
        late = float(np.median(known)) if known.size else 0.0
        t_pose = action.sample_time_ns * 1e-9 - late
        skews.append(float(sensor_time.max() - sensor_time.min()))
        if known.size:
            lates.append(late)
        truth = track.sample(t_pose).orientation
        ideal = rest_dof.copy()
        ideal[reference.scope_dof] = reference.solve(quat_to_matrix(truth))
        err_rows.append(_joint_errors(posture.dof, _at(times, dof, t_pose), dof_index))
        path_rows.append(_joint_errors(posture.dof, ideal, dof_index))
        got = matrix_to_quat(agent.kinematics.global_[nodes, :3, :3])
        rel = quat_multiply(quat_conjugate(truth), got)
        seg_rows.append(np.degrees(2 * np.arccos(np.clip(np.abs(rel[:, 0]), 0, 1))))
        if measures_location:
            true_pos = _at(times, gm[:, :3, 3], t_pose)
            pos_err.append(float(1000 * np.linalg.norm(posture.gm[:3, 3] - true_pos)))
        pose_times.append(t_pose)
    if not started:
        raise RuntimeError(f"{rig.family}: calibration never completed "
                           f"({calibrator.status.reason or calibrator.status.state})")
    count = len(pose_times)
    if not count:
        raise RuntimeError(f"{rig.family}: no posture was solved after the calibration")
    span = (last_t or 0.0) - float(times[0])
    err = np.array(err_rows)
    path = np.array(path_rows)
    seg = np.array(seg_rows)
    joints = [JointError(n, _rms(err[:, k]), float(err[:, k].max()), statuses[k],
                         _rms(path[:, k]), float(path[:, k].max()), float(moved[k]))
              for k, n in enumerate(names)]
    notes = list(rig.notes)
    skew = float(np.median(skews)) if skews else 0.0
    if skew > 1e-4:
        how = ("brought to one time before solving (interpolated between each sensor's "
               "readings)" if align == "interpolate" else
               "brought to the newest one's time (extrapolated)" if align == "predict" else
               "combined as they are (alignment off)")
        notes.append(f"sensors of one frame are sampled {1000 * skew:.1f} ms apart (median): "
                     f"{how}")
    if lates:
        notes.append(f"sample stamps: {1000 * float(np.median(lates)):.2f} ms after the true "
                     f"sample time (median, latency: not counted as error), "
                     f"{1000 * float(np.percentile(spreads, 95)) if spreads else 0.0:.2f} ms "
                     "apart between the sensors of a device frame (95th percentile)")
    series = ErrorSeries(
        np.array(pose_times), {n: err[:, k] for k, n in enumerate(names)},
        {n: seg[:, k] for k, n in enumerate(profile.segments)},
        np.array(pos_err) if pos_err else None)
    return EvaluationReport(
        family=rig.family, frames=count, rate_hz=count / span if span > 0 else 0.0,
        joints=joints,
        segments={n: (_rms(seg[:, k]), float(seg[:, k].max()))
                  for k, n in enumerate(profile.segments)},
        position_rms_mm=_rms(pos_err) if pos_err else None,
        position_max_mm=float(np.max(pos_err)) if pos_err else None,
        noise=noise, faults=faults, notes=notes, skew_ms=1000 * skew, align=align,
        stamp_late_ms=1000 * float(np.median(lates)) if lates else 0.0,
        stamp_spread_ms=1000 * float(np.percentile(spreads, 95)) if spreads else 0.0,
        warnings=_unobservable_warnings(action, joints, profile.name), series=series)


def _rms(values: Any) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def _at(times: np.ndarray, values: np.ndarray, t: float) -> np.ndarray:
    """``values`` (F, ...) linearly interpolated at time ``t``; before the first and
    after the last frame the motion holds that frame (as the simulators' performer does:
    ``TrackSource`` without ``loop``)."""
    t = min(max(t, float(times[0])), float(times[-1]))
    i = int(np.clip(np.searchsorted(times, t), 1, len(times) - 1))
    a = (t - times[i - 1]) / (times[i] - times[i - 1])
    return (1 - a) * values[i - 1] + a * values[i]


def _joint_dof_index(skeleton: Any) -> np.ndarray:
    """(J, D) each joint's DOF indices, padded with ``n_dof`` (a slot that is always 0)."""
    n_dof = len(skeleton.rest_dof)
    width = max((len(j.dofs) for j in skeleton.joints), default=1) or 1
    index = np.full((len(skeleton.joints), width), n_dof, dtype=np.intp)
    for k, j in enumerate(skeleton.joints):
        index[k, :len(j.dofs)] = j.dofs
    return index


def _joint_errors(got: np.ndarray, want: np.ndarray, dof_index: np.ndarray) -> np.ndarray:
    """(J,) per joint the largest DOF difference, degrees (angles wrapped)."""
    diff = np.abs((np.asarray(got) - want + np.pi) % (2 * np.pi) - np.pi)
    return np.degrees(np.append(diff, 0.0)[dof_index].max(axis=1))


def _moved_deg(skeleton: Any, dof: np.ndarray, dof_index: np.ndarray) -> np.ndarray:
    """(J,) how far the motion takes each joint's DOF from rest, degrees."""
    rest = np.asarray(skeleton.rest_dof, dtype=float)
    diff = np.abs((np.asarray(dof) - rest + np.pi) % (2 * np.pi) - np.pi).max(axis=0)
    return np.degrees(np.append(diff, 0.0)[dof_index].max(axis=1))


def joint_statuses(action: Any) -> list[str]:
    """Per joint of the skeleton its status for a live-mocap action (:data:`STATUSES`)."""
    solver = action.solver
    sk = action.skeleton
    out = ["uncovered"] * len(sk.joints)
    for g, chain in enumerate(solver.group_joints):
        fitted = [j for j in chain if solver.share_of(sk.joints[j].name) > 0]
        for j in chain:
            if j not in fitted:
                out[j] = "unobservable"
            elif len(fitted) == 1 and g != solver.location_index:
                out[j] = "sensed"
            else:
                out[j] = "shared"
    return out


def _unobservable_warnings(action: Any, joints: list[JointError], placement: str) -> list[str]:
    """What the motion moves that the placement cannot see, and what it does to the
    figures."""
    solver = action.solver
    sk = action.skeleton
    by_name = {j.name: j for j in joints}
    out = []
    for g, chain in enumerate(solver.group_joints):
        held = [sk.joints[j].name for j in chain
                if by_name[sk.joints[j].name].status == "unobservable"
                and by_name[sk.joints[j].name].moved_deg > MOVED_DEG]
        if not held:
            continue
        takers = [sk.joints[j].name for j in chain
                  if by_name[sk.joints[j].name].status in ("sensed", "shared")]
        if g == solver.location_index:
            takers.append("the Global Motion node")
        moved = ", ".join(f"{n} ({by_name[n].moved_deg:.1f} deg)" for n in held)
        out.append(f"the motion moves {moved}, which placement {placement!r} cannot observe: "
                   f"held at rest, their rotation goes to {', '.join(takers) or 'nothing'}, "
                   "whose errors include it")
    uncovered = [j.name for j in joints if j.status == "uncovered" and j.moved_deg > MOVED_DEG]
    if uncovered:
        out.append(f"the motion moves {len(uncovered)} joint(s) no sensor of placement "
                   f"{placement!r} covers (not reconstructed): {', '.join(uncovered)}")
    return out


def with_reference_start(skeleton: Any, times: np.ndarray, dof: np.ndarray, gm: np.ndarray,
                         still_s: float = 2.0, blend_s: float = 1.0
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A motion prefixed with ``still_s`` of the reference posture (standing where the
    motion starts, facing +Z) and a ``blend_s`` cubic transition into its first frame,
    so any clip can be calibrated on and evaluated."""
    times = np.asarray(times, dtype=float)
    dt = float(np.median(np.diff(times))) if len(times) > 1 else 1 / 120
    rest_dof = np.asarray(skeleton.rest_dof, dtype=float)
    rest_gm = np.array(skeleton.rest_gm, dtype=float)
    rest_gm[0, 3], rest_gm[2, 3] = gm[0, 0, 3], gm[0, 2, 3]
    n_still = round(still_s / dt)
    n_blend = round(blend_s / dt)
    s = np.linspace(0.0, 1.0, n_blend, endpoint=False)
    c = s * s * (3 - 2 * s)
    blend_dof = rest_dof + c[:, None] * (dof[0] - rest_dof)
    delta = matrix_to_rotvec(gm[0, :3, :3] @ rest_gm[:3, :3].T)
    blend_gm = np.tile(rest_gm, (n_blend, 1, 1))
    blend_gm[:, :3, :3] = rotvec_to_matrix(c[:, None] * delta) @ rest_gm[:3, :3]
    blend_gm[:, :3, 3] = rest_gm[:3, 3] + c[:, None] * (gm[0, :3, 3] - rest_gm[:3, 3])
    out_dof = np.concatenate([np.tile(rest_dof, (n_still, 1)), blend_dof, dof])
    out_gm = np.concatenate([np.tile(rest_gm, (n_still, 1, 1)), blend_gm, gm])
    out_t = np.arange(len(out_dof)) * dt
    return out_t, out_dof, out_gm
