"""Ground truth for live mocap: a known motion through a simulated rig, reconstructed.

:func:`evaluate` drives the simulators' virtual performer with a motion of the
humanoid, streams it through a device family's simulator and the real driver stack
(handshake and codec, stepped in-process on a virtual clock), calibrates a live-mocap
action on the still start of the motion, runs it on every frame and compares the result
with the motion itself:

- per sensed joint (the joints a sensor pair determines alone: shoulders, elbows, hips,
  knees in the default placement), the RMS and largest angle error over its DOF;
- per sensed segment, the world orientation error (covers the multijoint spine/neck);
- the global position error of the pelvis node (devices with positions).

Frames are matched with what the sensors truly read by content (nearest logged sample,
moving forward only), so line and decoding delays do not count as reconstruction error.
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


@dataclass
class JointError:
    """Angle errors of one joint (largest over its DOF per frame), in degrees.

    ``rms_deg`` / ``max_deg`` against the source motion; ``path_rms_deg`` /
    ``path_max_deg`` against the same solver fed with the true readings at each sensor's
    sample time (equal for devices that sample all sensors at once).
    """

    name: str
    rms_deg: float
    max_deg: float
    sensed: bool            # determined by one sensor pair (the acceptance applies)
    path_rms_deg: float = 0.0
    path_max_deg: float = 0.0


@dataclass
class ErrorSeries:
    """The per-frame errors the report's figures sum up: ``times`` (F,) seconds of the
    compared frames; per joint name its (F,) error in degrees against the motion
    (``joints``) and against the solver on the true readings (``path``)."""

    times: np.ndarray
    joints: dict[str, np.ndarray]
    path: dict[str, np.ndarray]


@dataclass
class EvaluationReport:
    family: str
    frames: int
    rate_hz: float
    joints: list[JointError]
    segments: dict[str, tuple[float, float]]        # name -> (rms_deg, max_deg)
    position_rms_mm: float | None
    position_max_mm: float | None
    noise: dict[str, float]
    faults: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    skew_ms: float = 0.0
    #: the per-frame errors behind ``joints`` (not in :meth:`to_dict`)
    series: ErrorSeries | None = None

    def worst_sensed_rms_deg(self, path: bool = False) -> float:
        """The largest RMS error of a sensed joint (against the motion, or ``path``)."""
        return max((j.path_rms_deg if path else j.rms_deg for j in self.joints if j.sensed),
                   default=0.0)

    def to_dict(self) -> dict[str, Any]:
        return {
            "family": self.family, "frames": self.frames, "rate_hz": self.rate_hz,
            "joints": [j.__dict__ for j in self.joints],
            "segments": {k: {"rms_deg": v[0], "max_deg": v[1]}
                         for k, v in self.segments.items()},
            "position_rms_mm": self.position_rms_mm, "position_max_mm": self.position_max_mm,
            "noise": self.noise, "faults": self.faults, "notes": self.notes,
            "skew_ms": self.skew_ms,
        }

    def table(self) -> str:
        """The per-joint table ``mocapd eval-mocap`` prints."""
        lines = [f"{self.family}: {self.frames} frames at {self.rate_hz:.1f} Hz"
                 + (f", noise {self.noise}" if any(self.noise.values()) else ", no noise"),
                 f"{'joint':<20} {'rms deg':>9} {'max deg':>9} {'path rms':>9} "
                 f"{'path max':>9}  kind"]
        for j in self.joints:
            kind = "sensed" if j.sensed else "shared (multijoint)"
            lines.append(f"{j.name:<20} {j.rms_deg:9.3f} {j.max_deg:9.3f} "
                         f"{j.path_rms_deg:9.3f} {j.path_max_deg:9.3f}  {kind}")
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
                 frame_quat: np.ndarray) -> np.ndarray | None:
        """The true sample time of each sensor of the frame (None: no candidate)."""
        start = int(np.searchsorted(self.host_ns, received_ns - self.latency_ns))
        stop = int(np.searchsorted(self.host_ns, received_ns, side="right"))
        if stop <= start:
            return None
        dots = np.abs(np.einsum("kni,ni->kn", self.quat[start:stop], frame_quat))
        score = 2.0 * np.arccos(np.minimum(dots, 1.0))          # radians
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
        return self.times[stop - 1 - newest_first]


def evaluate(skeleton: Any, times: np.ndarray, dof: np.ndarray, gm: np.ndarray, *,
             family: str = "flock", placement: str | PlacementProfile = "default-12",
             position_noise_mm: float = 0.0, orientation_noise_deg: float = 0.0,
             seed: int = 1, calibration_s: float = 0.5,
             progress: Any = None) -> EvaluationReport:
    """Run ``dof``/``gm`` frames at ``times`` through ``family`` and compare (module doc).

    The motion must start with the performer still in the reference posture for at least
    ``calibration_s`` plus a few frames (``mocapd.evaluation.motions.warm_up`` does).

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
    rig, received, drivers = _play_in_process(family, performer, times, progress)
    faults: dict[str, int] = {}
    for driver in drivers:
        for kind, n in driver.faults.snapshot().items():
            faults[kind] = faults.get(kind, 0) + n
    return _compare(skeleton, times, dof, gm, track, rig, profile, received, faults,
                    {"position_mm": position_noise_mm, "orientation_deg": orientation_noise_deg},
                    calibration_s)


#: Virtual time between two reads of the in-process devices (a host polling its ports
#: every 2 ms; the pty server batches bytes as finely).
STEP_S = 0.002


def _play_in_process(family: str, performer: VirtualPerformer, times: np.ndarray,
                     progress: Any) -> tuple[Rig, list[SensorFrame], list[Any]]:
    """The motion through the family's in-process rig on a virtual clock."""
    rig = in_process_rig(family, performer)
    clock = rig.step_clock
    assert clock is not None
    received: list[SensorFrame] = []
    clock.go_virtual()
    rig.clock.arm()
    end = float(times[-1])
    # Virtual time: a motion that does not play through in its length plus the devices'
    # start-up is a simulator bug, not a slow machine.
    limit = clock.now() + float(times[-1] - times[0]) + 30.0
    steps = 0
    while True:
        clock.advance(STEP_S)
        for d in rig.devices:
            assert d.read is not None
            received += d.read()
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


def _compare(skeleton: Any, times: np.ndarray, dof: np.ndarray, gm: np.ndarray,
             track: TrackSource, rig: Rig, profile: PlacementProfile,
             frames: list[SensorFrame], faults: dict[str, int],
             noise: dict[str, float], calibration_s: float) -> EvaluationReport:
    agent = Agent("performer", skeleton)
    action = agent.create_action(
        "live-mocap", "live", profile=_device_profile(rig, profile),
        devices=[d.name for d in rig.devices], tracker_axes=TRANSMITTER_AXES,
        tracker_origin=TRANSMITTER_ORIGIN, drive_location=True, stale=10.0,
        shares=rig.shares)
    # The same solver on the true segment orientations (each at its sensor's own sample
    # time): what a perfect device path would give, skew between sensors included.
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
    sensor_time = np.zeros(len(profile.segments))
    sensed = _sensed_joints(action)
    compared = sensed + _shared_joints(action)
    names = [skeleton.joints[j].name for j in compared]
    joint_dofs = [skeleton.joints[j].dofs for j in compared]
    child_sensor = _child_sensor_of(action, compared)
    joint_err: dict[str, list[float]] = {n: [] for n in names}
    path_err: dict[str, list[float]] = {n: [] for n in names}
    seg_err: dict[str, list[float]] = {s: [] for s in profile.segments}
    pos_err: list[float] = []
    nodes = np.array([skeleton.segment_node(s) for s in profile.segments])
    started = False
    first = rig.devices[0].name
    count = 0
    last_t = None
    skews: list[float] = []
    frame_times: list[float] = []
    measures_location = rig.has_position and "pelvis" in profile.segments
    for frame in frames:
        t_sensor = matchers[frame.device].times_of(
            frame.received_ns, frame.position if frame.has_position else None,
            frame.orientation)
        if t_sensor is None:
            continue
        sensor_time[rows[frame.device]] = t_sensor
        # Frames carry host times; give the action the motion's clock instead so that
        # calibration windows and fades follow the motion.
        frame.received_ns = int(float(t_sensor.max()) * 1e9)
        action.feed(frame)
        if frame.device != first:
            continue
        if not started:
            if calibrator.result is None:
                continue
            agent.start("live", duration=0.0)
            started = True
        t_now = float(sensor_time.max())
        if last_t is not None and t_now <= last_t:
            continue
        last_t = t_now
        posture = agent.update(t_now)
        frame_times.append(t_now)
        skews.append(float(sensor_time.max() - sensor_time.min()))
        truth = np.array([track.sample(float(t)).orientation[i]
                          for i, t in enumerate(sensor_time)])
        truth_rot = quat_to_matrix(truth)
        ideal = np.asarray(skeleton.rest_dof, dtype=float).copy()
        ideal[reference.scope_dof] = reference.solve(truth_rot)
        for n, d, c in zip(names, joint_dofs, child_sensor, strict=True):
            true_dof = _interp(times, dof, float(sensor_time[c]))
            joint_err[n].append(float(np.degrees(np.abs(posture.dof[d] - true_dof[d]).max())))
            path_err[n].append(float(np.degrees(np.abs(posture.dof[d] - ideal[d]).max())))
        got = matrix_to_quat(agent.kinematics.global_[nodes, :3, :3])
        rel = quat_multiply(quat_conjugate(truth), got)
        ang = np.degrees(2 * np.arccos(np.clip(np.abs(rel[:, 0]), 0, 1)))
        for name, e in zip(profile.segments, ang, strict=True):
            seg_err[name].append(float(e))
        if measures_location:
            t_pelvis = float(sensor_time[profile.segments.index("pelvis")])
            true_pos = _interp(times, gm[:, :3, 3], t_pelvis)
            pos_err.append(float(1000 * np.linalg.norm(posture.gm[:3, 3] - true_pos)))
        count += 1
    if not started:
        raise RuntimeError(f"{rig.family}: calibration never completed "
                           f"({calibrator.status.reason or calibrator.status.state})")
    span = (last_t or 0.0) - float(times[0])
    sensed_names = {skeleton.joints[j].name for j in sensed}
    joints = [JointError(n, _rms(joint_err[n]), float(np.max(joint_err[n])), n in sensed_names,
                         _rms(path_err[n]), float(np.max(path_err[n])))
              for n in names if joint_err[n]]
    notes = list(rig.notes)
    skew = float(np.median(skews)) if skews else 0.0
    if skew > 1e-4:
        notes.append(f"sensors of one frame are sampled {1000 * skew:.1f} ms apart (median): "
                     "the 'path' columns compare with the same solver on the true readings "
                     "at each sensor's own time, the others with the motion")
    return EvaluationReport(
        family=rig.family, frames=count, rate_hz=count / span if span > 0 else 0.0,
        joints=joints,
        segments={n: (_rms(v), float(np.max(v))) for n, v in seg_err.items() if v},
        position_rms_mm=_rms(pos_err) if pos_err else None,
        position_max_mm=float(np.max(pos_err)) if pos_err else None,
        noise=noise, faults=faults, notes=notes, skew_ms=1000 * skew,
        series=ErrorSeries(np.array(frame_times),
                           {j.name: np.array(joint_err[j.name]) for j in joints},
                           {j.name: np.array(path_err[j.name]) for j in joints}))


def _rms(values: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def _interp(times: np.ndarray, values: np.ndarray, t: float) -> np.ndarray:
    """``values`` (F, ...) linearly interpolated at time ``t``."""
    i = int(np.clip(np.searchsorted(times, t), 1, len(times) - 1))
    a = (t - times[i - 1]) / (times[i] - times[i - 1])
    return (1 - a) * values[i - 1] + a * values[i]


def _child_sensor_of(action: Any, joints: list[int]) -> list[int]:
    """For each joint, the sensor whose group it belongs to (the child sensor)."""
    out = []
    for j in joints:
        for g, chain in enumerate(action.solver.group_joints):
            if j in chain:
                out.append(g)
                break
    return out


def _sensed_joints(action: Any) -> list[int]:
    """Joints that are the only fitted joint of their group (exactly determined)."""
    solver = action.solver
    out = []
    for g, chain in enumerate(solver.group_joints):
        if g == solver.location_index:
            continue
        fitted = [j for j in chain
                  if solver.share_of(action.skeleton.joints[j].name) > 0]
        if len(fitted) == 1:
            out.append(fitted[0])
    return out


def _shared_joints(action: Any) -> list[int]:
    solver = action.solver
    out = []
    for chain in solver.group_joints:
        fitted = [j for j in chain
                  if solver.share_of(action.skeleton.joints[j].name) > 0]
        if len(fitted) > 1:
            out.extend(fitted)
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
