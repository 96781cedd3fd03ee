"""The live-mocap specialised action: tracker sensors drive the humanoid (Molet 1999).

Frames from one or more devices are handed to :meth:`LiveMocapAction.feed` as they
arrive (the daemon's loop does it before updating the agent). Each frame, the action
brings every placed sensor's readings to one sample time
(:class:`~mocapd.mocap.time_alignment.TimeAligner`: interpolation between each sensor's
readings, by their ``sample_ns``), maps them to the world
(:class:`~mocapd.mocap.alignment.TrackerAlignment`), optionally smooths it (One Euro),
turns it into segment orientations with the calibration offsets, and solves the joint
DOF (:class:`~mocapd.mocap.solver.OrientationSolver`). The pelvis sensor places the
Global Motion node. A sensor that is invalid or stale holds its segment's last
orientation and its body parts fade out through the ordinary blending (and back in when
it returns); so does a sensor whose newest reading is older than the newest of all by
more than ``align_bound`` (it is never combined with fresh ones). A sensor whose
readings are missing for less than ``align_bound`` is instead carried on its recent
motion (``carry``: extrapolated from its recent readings to the frame's time;
docs/live-mocap.md#lost-sensors). The action cannot start before it is calibrated.

With JIT on (:mod:`mocapd.jit`; ``MOCAPD_JIT=0`` turns it off) the usual frame (one
whole device, every sensor valid at one time, no smoothing) is one compiled call up to
the solve (``_frame_kernel``): the frame into the readings and the aligner's history,
the alignment, the segment rotations and the placement, with the numpy path's results
(the rotations to a few units of the last place: ``_frame_kernel``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mocapd import jit
from mocapd.animation.action import (
    BLENDED,
    ActionParameterError,
    ActionStateError,
    Param,
    SpecialisedAction,
)
from mocapd.animation.frame_consumer import CalibrationProgress, FrameConsumer
from mocapd.drivers.frame import SensorFrame
from mocapd.mocap.alignment import TrackerAlignment
from mocapd.mocap.availability import AvailabilityTrajectory
from mocapd.mocap.calibration import (
    Calibration,
    CalibrationError,
    CalibrationStatus,
    Calibrator,
)
from mocapd.mocap.one_euro import OneEuroFilter
from mocapd.mocap.placement import DEFAULT_PROFILE, PlacementProfile, load_profile
from mocapd.mocap.solver import (
    DEFAULT_LOCK_RESOLUTION,
    DEFAULT_MAX_STEP_DEG,
    OrientationSolver,
    SolverError,
)
from mocapd.mocap.time_alignment import DEFAULT_BOUND_S, MODES, TimeAligner
from mocapd.numpy_direct import copyto
from mocapd.rotations import _IDENTITY_FLAT, _QUAT_PRODUCT_COEF

log = logging.getLogger(__name__)

LOCATION_SEGMENT = "pelvis"


def _quadratic_of(maps: np.ndarray) -> np.ndarray:
    """(S, 9, 16) for quaternion maps K (S, 4, 4): the rotation of p = K q, less the
    identity, as a linear map of q (x) q (``quat_to_matrix_batch``'s L times K (x) K)."""
    kron = np.einsum("sik,sjl->sijkl", maps, maps).reshape(len(maps), 16, 16)
    return np.matmul(_QUAT_PRODUCT_COEF.T, kron)

_INT64 = np.dtype(np.int64)
#: sample_ns of a frame that has none (_frame_kernel: every sensor at the frame's
#: receive time)
_NO_SAMPLES = np.zeros(0, dtype=np.int64)


#: _frame_kernel's modes (bits): take the frame into the readings and the aligner; the
#: frame up to the solve
_ADD = 1
_FRAME = 2
#: _frame_kernel's answer: the frame up to the solve was made (with the add's code)
_FRAME_DONE = 4

_ANY_F8_2D = "Array(float64, 2, 'A', readonly=True)"
_ANY_I8_1D = "Array(int64, 1, 'A', readonly=True)"
_ANY_B1_1D = "Array(boolean, 1, 'A', readonly=True)"


# One signature, loaded when the action is built: a frame never compiles.
@jit.njit(f"Tuple((intp, float64, float64, int64))(intp, {_ANY_F8_2D}, {_ANY_F8_2D},"
          f" {_ANY_B1_1D}, {_ANY_I8_1D}, float64, boolean, float64[:, ::1], boolean[::1],"
          " float64[:, :, ::1], float64, float64[:, ::1], float64[:, ::1],"
          " float64[:, :, ::1], float64[:, :, ::1], float64[::1], intp, float64[:, :])")
def _frame_kernel(mode: int, position: np.ndarray, orientation: np.ndarray,
                  valid: np.ndarray, sample_ns: np.ndarray, received_s: float,
                  has_position: bool, readings: np.ndarray, valid_out: np.ndarray,
                  history: np.ndarray, bound_s: float, out_pos: np.ndarray,
                  out_q: np.ndarray, quadratic: np.ndarray, held_rot: np.ndarray,
                  place: np.ndarray, location: int, gm: np.ndarray
                  ) -> tuple[int, float, float, int]:
    """The usual frame in one call, up to the solve.

    Returns (the answer, the add's uniform time and the oldest reading before it, the
    frame's sample time in ns): the times as Python floats and int, so that the caller
    converts nothing (each numpy call costs several us on a cold frame).

    ``mode & _ADD``: a frame of the device whose sensors 0..S-1 are the placement's rows
    (``position``, ``orientation``, ``valid``, ``sample_ns``; an empty ``sample_ns``:
    every sensor at ``received_s``), every sensor valid and newer than its last reading:
    its readings (NaN positions without ``has_position``) into ``readings`` (S, 7), True
    into ``valid_out``, the aligner's ``history`` shifted and the readings added as
    ``TimeAligner.add_readings`` / ``add_all_readings`` add them (the int64 times'
    product, NaN passed on by the reductions). The add's code is 1 when the sample
    times are one, newer than every sensor's last (then also that time and the oldest
    reading before it returned: the aligner's ``_uniform_s``, ``_uniform_before_s``), 2
    when each is newer than its own sensor's last; 0 for any other frame, or arrays of
    too few rows: then nothing is written (the numpy path takes the frame) and 0
    returned.

    ``mode & _FRAME`` (after an add of code 1 only if the time is at most ``bound_s``
    after the oldest reading before it): every sensor fresh at its newest reading
    (``TimeAligner._align_uniform`` with every sensor valid, into the aligner's
    ``out_pos``, ``out_q``), the segment rotations (``_segment_rotations``: I + the
    quadratic form of q (x) q, into ``held_rot``) and, with ``location`` >= 0 (the
    location sensor's row, its position known, a location offset), the Global Motion
    rotation and location (``_place``: into ``gm`` and ``place[15:18]``, the action's
    ``_loc``; ``place``: the alignment's rotation rows and translation, then the
    location offset); the answer then has ``_FRAME_DONE`` set, and the sample time in
    ns (``round``: half to even, as Python's) is the add's uniform time's, or without
    ``mode & _ADD`` ``received_s``'s (the aligner's uniform time then).

    The numpy path's arithmetic in its order, bit for bit (the quaternion's squared norm
    summed left to right as BLAS's dot does for four values; ``_place``'s Python sums),
    but for the quadratic form's 16 products: summed left to right here, by BLAS's
    matrix-vector kernel in its own order on the numpy path, so the rotations equal the
    numpy path's to a few units of the last place (1e-15; the joint angles to 1e-12).
    """
    s_count = held_rot.shape[0]
    last = history.shape[1] - 1
    code = 1
    first = oldest = 0.0
    if mode & _ADD:
        timed = sample_ns.shape[0] > 0
        if s_count == 0 or history.shape[0] != s_count or last < 1 or \
                readings.shape[0] != s_count or valid_out.shape[0] != s_count or \
                valid.shape[0] < s_count or orientation.shape[0] < s_count or \
                orientation.shape[1] != 4 or (timed and sample_ns.shape[0] < s_count) or \
                (has_position and (position.shape[0] < s_count or position.shape[1] != 3)):
            return 0, first, oldest, 0
        for i in range(s_count):
            if not valid[i]:
                return 0, first, oldest, 0
        first = sample_ns[0] * 1e-9 if timed else received_s
        newest = history[0, last, 0]          # np.maximum.reduce: NaN passed on
        same = True
        newer = True
        for i in range(s_count):
            before = history[i, last, 0]
            if before > newest or before != before:
                newest = before
            t = sample_ns[i] * 1e-9 if timed else received_s
            if t != first:
                same = False
            if not t > before:
                newer = False
        if same and first > newest:
            code = 1
        elif newer and timed:
            code = 2
        else:
            return 0, first, oldest, 0
        for i in range(s_count):
            for k in range(last):
                for c in range(8):
                    history[i, k, c] = history[i, k + 1, c]
            history[i, last, 0] = first if code == 1 else sample_ns[i] * 1e-9
            for c in range(3):
                v = position[i, c] if has_position else np.nan
                readings[i, c] = v
                history[i, last, 1 + c] = v
            for c in range(4):
                v = orientation[i, c]
                readings[i, 3 + c] = v
                history[i, last, 4 + c] = v
            valid_out[i] = True
        if code == 1:
            oldest = history[0, last - 1, 0]  # np.minimum.reduce: NaN passed on
            for i in range(1, s_count):
                t = history[i, last - 1, 0]
                if t < oldest or t != t:
                    oldest = t
        if not mode & _FRAME or code != 1 or not first - oldest <= bound_s:
            return code, first, oldest, 0
    elif not mode & _FRAME:
        return 0, first, oldest, 0
    else:
        first = received_s
    qq = np.empty(16)
    for s in range(s_count):
        for c in range(3):
            p_a = history[s, last - 1, 1 + c]
            out_pos[s, c] = p_a + (history[s, last, 1 + c] - p_a)
        q0 = history[s, last, 4]
        q1 = history[s, last, 5]
        q2 = history[s, last, 6]
        q3 = history[s, last, 7]
        norm = np.sqrt(((q0 * q0 + q1 * q1) + q2 * q2) + q3 * q3)
        out_q[s, 0] = q0 / norm
        out_q[s, 1] = q1 / norm
        out_q[s, 2] = q2 / norm
        out_q[s, 3] = q3 / norm
        for i in range(4):
            qi = out_q[s, i]
            for j in range(4):
                qq[4 * i + j] = qi * out_q[s, j]
        for r in range(9):
            acc = 0.0
            for c in range(16):
                acc += quadratic[s, r, c] * qq[c]
            held_rot[s, r // 3, r % 3] = acc + (1.0 if r % 4 == 0 else 0.0)
    if location >= 0:
        for r in range(3):
            for c in range(3):
                gm[r, c] = held_rot[location, r, c]
        x = out_pos[location, 0]
        y = out_pos[location, 1]
        z = out_pos[location, 2]
        x = 0.0 if x != x else x          # NaN: no position on that axis
        y = 0.0 if y != y else y
        z = 0.0 if z != z else z
        for r in range(3):
            world = ((place[3 * r] * x + place[3 * r + 1] * y) + place[3 * r + 2] * z) + \
                place[9 + r]
            rot = held_rot[location, r]
            v = world + ((rot[0] * place[12] + rot[1] * place[13]) + rot[2] * place[14])
            place[15 + r] = v
            gm[r, 3] = v
    return code | _FRAME_DONE, first, oldest, round(first * 1e9)


# ufunc reductions called directly: ndarray.any / all go through a Python wrapper
# that costs more than the work on a few dozen flags
_any = np.logical_or.reduce
_all = np.logical_and.reduce


class LiveMocapAction(SpecialisedAction, FrameConsumer):
    """Drives the body parts its sensors cover from live tracker readings.

    Scope: the body parts on the paths between sensed segments (default-12: pelvis,
    spine, neck, head, both arms down to the forearm, both legs down to the shank) and
    the location when the pelvis is sensed. Blended mode only (it gives absolute values).
    """

    kind: ClassVar[str] = "live-mocap"
    rehearsable = True  # (a frame at the same time, nothing fed: generate keeps it)
    needs_calibration: ClassVar[bool] = True
    modes: ClassVar[tuple[str, ...]] = (BLENDED,)
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("placement", "str", DEFAULT_PROFILE,
              "placement profile: a shipped name or a TOML file", runtime=False,
              path="file_or_name"),
        Param("devices", "str_list", ("tracker",),
              "devices feeding this action; sensors without a device use the first",
              runtime=False),
        Param("tracker_axes", "str_list", ("+x", "+y", "+z"),
              "the tracker's x, y, z axes in world terms, e.g. +z,-x,-y for a "
              "transmitter with Z down and X forward", runtime=False),
        Param("tracker_origin", "vec3", (0.0, 0.0, 0.0),
              "the transmitter's position in the world", runtime=False, unit="m"),
        Param("calibration", "str", "", "calibration file to load at creation",
              runtime=False, path="file"),
        Param("heading", "float", 0.0, "the performer's facing direction at calibration, "
              "about world Y (0 = +Z)", -np.pi, np.pi, unit="rad"),
        Param("drive_location", "bool", True,
              "place the agent from the pelvis sensor", runtime=False),
        Param("fade", "float", 0.3, "fade of the body parts of a lost sensor", 0.0, 10.0,
              unit="s"),
        Param("stale", "float", 0.25, "a sensor with no new reading for this long is lost",
              0.001, 60.0, unit="s"),
        Param("smoothing", "bool", False, "One Euro filter on every sensor"),
        Param("min_cutoff", "float", 1.5, "One Euro minimum cutoff (delay at rest is "
              "1/(2 pi min_cutoff))", 0.01, 100.0, unit="Hz"),
        Param("beta", "float", 0.5, "One Euro speed coefficient", 0.0, 100.0),
        Param("align", "str", "interpolate", "bring the sensors to one sample time "
              "before solving: interpolate (between each sensor's readings), predict "
              "(extrapolate to the newest reading) or off", choices=MODES),
        Param("max_joint_step", "float", DEFAULT_MAX_STEP_DEG, "a joint that would turn "
              "more than this between two postures holds (counted; 3 frames in a row "
              "confirm a real move; 0: off)", 0.0, 360.0, unit="deg"),
        Param("lock_resolution", "float", float(np.degrees(DEFAULT_LOCK_RESOLUTION)),
              "the readings' orientation resolution: near a shoulder's or hip's gimbal "
              "lock the split of its first and third angles follows the last posture "
              "(0: exact decomposition)", 0.0, 1.0, unit="deg"),
        Param("align_bound", "float", DEFAULT_BOUND_S, "a sensor whose newest reading is "
              "older than the newest of all by more than this is held and faded",
              0.001, 10.0, unit="s"),
        Param("carry", "bool", True, "a sensor whose readings are missing for less "
              "than align_bound is extrapolated on its recent motion instead of held "
              "(align interpolate or predict; off: held and faded at once)"),
    )

    def __init__(self, name: str, skeleton: Any, *, profile: PlacementProfile | None = None,
                 shares: dict[str, float] | None = None, **params: Any) -> None:
        self._profile_override = profile
        self._shares = shares
        super().__init__(name, skeleton, **params)
        p = self.params
        try:
            self.alignment = TrackerAlignment.from_axes(p["tracker_axes"], p["tracker_origin"])
        except ValueError as exc:
            raise ActionParameterError(f"{self.kind}: {exc}") from None
        n = self.scope.size
        self.scope.trajectory = AvailabilityTrajectory(
            n + (1 if self.scope.drives_location else 0), p["fade"])
        self._solver_slot = np.searchsorted(self.scope.dof, self.solver.scope_dof)
        self.scope.values[:] = np.asarray(skeleton.rest_dof, dtype=float)[self.scope.dof]
        # Sensor gathering: per device, the placement rows and the device's sensor indices.
        devices = list(p["devices"])
        self.devices = devices
        per_device: dict[str, tuple[list[int], list[int]]] = {}
        for row, s in enumerate(self.profile.sensors):
            dev = s.resolved_device(devices)
            if dev not in devices:
                raise ActionParameterError(
                    f"{self.kind}: placement {self.profile.name!r} uses device {dev!r}, "
                    f"not among this action's devices {devices}")
            rows, idx = per_device.setdefault(dev, ([], []))
            rows.append(row)
            idx.append(s.sensor)
        self._gather = {d: (np.array(r, dtype=np.intp), np.array(i, dtype=np.intp))
                        for d, (r, i) in per_device.items()}
        s_count = len(self.profile.sensors)
        # The device (if any) whose sensors 0..S-1 are the placement's rows in order.
        everything = np.arange(s_count)
        self._whole_device = next(
            (d for d, (r, i) in self._gather.items()
             if np.array_equal(r, everything) and np.array_equal(i, everything)), None)
        self._all_rows = everything
        self._frames: dict[str, SensorFrame] = {}
        self._last_frame: SensorFrame | None = None
        self._frame_seen_at: dict[str, float] = {}
        self._new_frame: set[str] = set()
        #: frames fed so far, and (time, frames fed) of the last frame made: a frame at
        #: that time again with nothing fed since is that one (see :meth:`generate`)
        self._fed = 0
        self._generated: tuple[float, int] | None = None
        #: one device feeds the action (the usual case: generate()'s shortcut)
        self._one_device = len(self._gather) == 1
        # The newest readings per placement row: position, then orientation (one
        # buffer: the aligner takes a whole device's in one copy).
        self._readings = np.zeros((s_count, 7))
        self._readings[:, 3] = 1.0
        self._position = self._readings[:, :3]
        self._orientation = self._readings[:, 3:]
        self._valid = np.zeros(s_count, dtype=bool)
        #: every entry of _valid is True (the last feed set them all so)
        self._fed_all = False
        self._all_valid_key = np.ones(s_count, dtype=bool).tobytes()
        self._has_position = np.zeros(s_count, dtype=bool)
        # the has_position the last whole-device feed set on every row (None: rows
        # set otherwise since)
        self._whole_has_position: bool | None = None
        self._held_rot = np.broadcast_to(np.eye(3), (s_count, 3, 3)).copy()
        self._held_loc: np.ndarray | None = None
        #: _place_row: _place's alignment rows, translation and location offset for
        #: _frame_kernel (15), then the location it writes (``_loc``, 3)
        self._place_row = np.zeros(18)
        self._loc = self._place_row[15:]
        self._offset_of: np.ndarray | None = None   # the location offset of _offset
        self._offset: list[float] = []
        self._rows_of: TrackerAlignment | None = None
        self._own_slots = self._own_slot_matrix()
        # Per set of valid sensors (cached: it rarely changes): the lost segments and
        # which solver values reach the scope (a lost sensor's own joints hold).
        self._valid_pattern = np.ones(s_count, dtype=bool).tobytes()
        self._lost: list[str] = []
        #: the sensors valid at the last solve, None when all were (the rotation limit)
        self._solved_valid: np.ndarray | None = None
        self._solved_pattern: bytes | None = None
        self._lost_free = np.zeros(len(self._solver_slot), dtype=bool)
        self._lost_mask = np.zeros(s_count, dtype=bool)
        self._write_values = np.arange(len(self._solver_slot))
        self._write_slots = self._solver_slot
        self._s2s = np.empty((s_count, 4, 4))
        self._s2s_offsets: np.ndarray | None = None
        self._s2s_alignment: TrackerAlignment | None = None
        self._offsets_map_cache = np.empty((s_count, 4, 4))
        self._quadratic = np.empty((s_count, 9, 16))
        self._quadratic_of: np.ndarray | None = None
        self._offsets_quadratic_cache = np.empty((s_count, 9, 16))
        self._offsets_quadratic_of: np.ndarray | None = None
        self._qq = np.empty((s_count, 4, 4))
        self._qq_column = self._qq.reshape(s_count, 16, 1)
        self._qq_of: np.ndarray | None = None
        self._qq_pair: tuple[np.ndarray, np.ndarray] | None = None
        self._held_rot_column = self._held_rot.reshape(s_count, 9, 1)
        self._held_rot_flat = self._held_rot.reshape(s_count, 9)
        self._rot = np.empty((s_count, 3, 3))      # the new rotations, some sensors lost
        self._rot_column = self._rot.reshape(s_count, 9, 1)
        self._rot_flat = self._rot.reshape(s_count, 9)
        self._location_rot = self._held_rot[max(self.solver.location_index, 0)]
        self._gm_of: np.ndarray | None = None          # the scope GM of _gm_rot, _gm_loc
        self._gm_rot = self._gm_loc = self._location_rot
        self._sensor_pos_of: np.ndarray | None = None  # the positions of _sensor_pos_row
        self._sensor_pos_row = self._loc
        # The solver's values reach the scope in order (the usual case): a slice.
        identity = np.array_equal(self._solver_slot, np.arange(len(self._solver_slot)))
        self._solver_dest = slice(0, len(self._solver_slot)) if identity \
            else self._solver_slot
        self._offsets_map_of: np.ndarray | None = None
        # the scope values' view the solver writes into (None: not a slice), and the
        # values array it is of
        self._solver_out: np.ndarray | None = None
        self._solver_out_of: np.ndarray | None = None
        self._pos_filter = OneEuroFilter(p["min_cutoff"], p["beta"])
        self._rot_filter = OneEuroFilter(p["min_cutoff"], p["beta"], quaternion=True)
        self.aligner = TimeAligner(s_count, mode=p["align"], bound_s=p["align_bound"],
                                   carry=p["carry"])
        self._aligned = self.aligner.align(self._valid)
        self._aligned_for: bytes | None = None
        # The usual frame's compiled form (mocapd.jit; None when JIT is off), loaded
        # here so that no frame loads it, and called once on empty arrays of a frame's
        # types (numba matches a kind of arguments to the signature on its first call).
        # With it, feed() leaves a whole device's frame (``_pending``) to generate(),
        # which takes it into the readings and the aligner and makes the frame up to the
        # solve in that one call; anything that reads them before takes it (_flush).
        self._frame_kernel = _frame_kernel.compiled()
        self._pending: SensorFrame | None = None
        #: the alignment and location offset _place_row is of
        self._place_of: tuple[TrackerAlignment, np.ndarray] | None = None
        if self._frame_kernel is not None:
            self._frame_kernel(_ADD | _FRAME, np.zeros((0, 3)), np.zeros((0, 4)),
                               np.zeros(0, dtype=bool), _NO_SAMPLES, 0.0, True,
                               np.zeros((0, 7)), np.zeros(0, dtype=bool),
                               np.zeros((0, 2, 8)), 0.0, np.zeros((0, 3)),
                               np.zeros((0, 4)), np.zeros((0, 9, 16)), np.zeros((0, 3, 3)),
                               self._place_row, -1, np.eye(4))
        #: the sample time (frames' clock, ns) the last solved posture stands for: the
        #: aligned time, or the newest reading's with ``align = "off"``
        self.sample_time_ns: int | None = None
        self.calibration: Calibration | None = None
        self.calibrator: Calibrator | None = None
        self.flags: dict[str, Any] = {}
        self.stamps: dict[str, int | None] = {"sample": None, "received": None,
                                               "decoded": None, "solved": None}
        if p["calibration"]:
            try:
                self.set_calibration(Calibration.load(p["calibration"]))
            except CalibrationError as exc:
                raise ActionParameterError(f"{self.kind}: {exc}") from None

    # -- scope ---------------------------------------------------------------------------

    def build_scope(self, skeleton: Any) -> tuple[Iterable[str], np.ndarray, bool]:
        p = self.params
        try:
            profile = self._profile_override or load_profile(p["placement"])
            profile.check(set(skeleton.segments))
        except ValueError as exc:
            raise ActionParameterError(f"{self.kind}: {exc}") from None
        self.profile = profile
        location = LOCATION_SEGMENT if p["drive_location"] else None
        try:
            self.solver = OrientationSolver(skeleton, profile.segments, self._shares, location,
                                            max_step=np.radians(p["max_joint_step"]),
                                            lock_resolution=np.radians(p["lock_resolution"]))
        except SolverError as exc:
            raise ActionParameterError(f"{self.kind}: {exc}") from None
        names = skeleton.body_part_names
        part_index = np.unique(np.asarray(skeleton.part_of_dof)[self.solver.scope_dof])
        parts = {names[int(i)] for i in part_index}
        dof = np.flatnonzero(skeleton.body_part_mask(parts))
        drives = self.solver.location_index >= 0
        return parts, dof, drives

    def _own_slot_matrix(self) -> np.ndarray:
        """(S, slots) which scope slots (and the location slot) each sensor drives itself."""
        solver = self.solver
        n = self.scope.size
        own = np.zeros((len(solver.segments), n + (1 if self.scope.drives_location else 0)),
                       dtype=bool)
        sk = self.skeleton
        for g, chain in enumerate(solver.group_joints):
            dofs = [int(d) for j in chain for d in sk.joints[j].dofs]
            own[g, np.searchsorted(self.scope.dof, dofs)] = True
        if self.scope.drives_location:
            own[solver.location_index, n] = True
        return own

    # -- input ---------------------------------------------------------------------------

    def feed(self, frame: SensorFrame) -> None:
        """A new frame from one of this action's devices (others are ignored)."""
        self._fed += 1
        pending = self._pending
        if pending is not None:
            self._new_frame.add(pending.device)   # (not seen by generate() yet)
            self._flush()
        device = frame.device
        # (the usual frame: generate() takes it; after a frame with a sensor lost, the
        # numpy path at once: the kernel would decline this one too, most likely)
        if device == self._whole_device and self._fed_all and \
                self._frame_kernel is not None and \
                (self.calibrator is None or self.calibrator.result is not None):
            self._pending = frame
            # (its device's seen time: generate() sets it from _pending, or it goes
            # into _new_frame when flushed before: one set.add and clear a frame fewer)
            self._frames[device] = frame
            self._last_frame = frame
            return
        elif not self._feed_now(frame):
            return
        self._frames[frame.device] = frame
        self._last_frame = frame
        self._new_frame.add(frame.device)
        if self.calibrator is not None and self.calibrator.result is None:
            self._calibration_sample(frame)

    def _feed_now(self, frame: SensorFrame) -> bool:
        """feed()'s readings into the action and the aligner on the numpy path; False
        for a frame of another device (ignored)."""
        gather = self._gather.get(frame.device)
        if gather is None:
            return False
        rows, idx = gather
        n = len(frame.valid)
        s_count = len(self._valid)
        if frame.device == self._whole_device and n >= s_count:
            self._feed_whole(frame, s_count, n == s_count)
        else:
            self._feed_rows(frame, rows, idx, n)
        return True

    def _flush(self) -> None:
        """Take the frame feed() left to generate() (``_pending``) into the readings and
        the aligner now: one ``_frame_kernel`` call, the numpy path for a frame it
        declines."""
        frame = self._pending
        assert frame is not None
        self._pending = None
        if not self._take(frame):
            self._feed_now(frame)

    def _take(self, frame: SensorFrame) -> int:
        """``_frame_kernel``'s add of the whole device's ``frame``, then :meth:`_added`;
        the kernel's answer (0: declined, nothing written; also for arrays of other
        types than a decoder's). (_usual_frame makes the same call with the frame.)"""
        aligner = self.aligner
        out = aligner._out
        sample = frame.sample_ns
        try:
            done, uniform, before, _ = self._frame_kernel(
                _ADD, frame.position, frame.orientation, frame.valid,
                _NO_SAMPLES if sample is None else sample, frame.received_ns * 1e-9,
                frame.has_position, self._readings, self._valid, aligner._history,
                aligner.bound_s, out.position, out.orientation, self._quadratic,
                self._held_rot, self._place_row, -1, self._place_row[None])
        except TypeError:
            return 0
        if done:
            self._added(frame, done, uniform, before)
        return done

    def _added(self, frame: SensorFrame, done: int, uniform: float, before: float) -> None:
        """What _feed_whole and add_readings set after ``_frame_kernel`` added
        ``frame`` (its answer ``done``, not 0; the add's uniform time and the oldest
        reading before it)."""
        has_position = frame.has_position
        if has_position is not self._whole_has_position:
            self._has_position[:] = has_position
            self._whole_has_position = has_position
        self._fed_all = True
        aligner = self.aligner
        if done & 3 == 1:
            aligner._uniform_s = uniform
            aligner._uniform_before_s = before
            aligner._uniform_rows = None
        else:
            aligner._uniform_s = None
        self._aligned_for = None

    def _feed_whole(self, frame: SensorFrame, s_count: int, exact: bool) -> None:
        """feed() of the device whose sensors 0..S-1 are the placement's rows 0..S-1 in
        order (the usual single-device case): slices instead of index arrays (none when
        the frame has exactly S sensors, ``exact``)."""
        if frame.has_position:
            self._position[:] = frame.position if exact else frame.position[:s_count]
        else:
            self._position[:] = np.nan
        self._orientation[:] = frame.orientation if exact else frame.orientation[:s_count]
        ok = frame.valid if exact else frame.valid[:s_count]
        self._valid[:] = ok
        if frame.has_position is not self._whole_has_position:
            self._has_position[:] = frame.has_position
            self._whole_has_position = frame.has_position
        if _all(ok):
            self._fed_all = True
            if frame.sample_ns is None:       # every sensor at the frame's time
                self.aligner.add_all_readings(frame.received_ns * 1e-9, self._readings)
            else:
                sample = frame.sample_ns          # (sample_times_ns() as it is, no call)
                if sample.__class__ is not np.ndarray or sample.dtype is not _INT64:
                    sample = frame.sample_times_ns()
                self.aligner.add_readings((sample if exact else sample[:s_count]) * 1e-9,
                                          self._readings)
            self._aligned_for = None
            return
        self._fed_all = False
        if _any(ok):
            r = np.flatnonzero(ok)
            self.aligner.add(r, frame.sample_times_ns()[r] * 1e-9, self._position[r],
                             self._orientation[r])
            self._aligned_for = None

    def _feed_rows(self, frame: SensorFrame, rows: np.ndarray, idx: np.ndarray,
                   n: int) -> None:
        """feed() through the device's placement rows and sensor indices."""
        self._fed_all = False
        inside = idx < n
        if _all(inside):  # the usual case: no subset to gather
            r, i = rows, idx
        else:
            self.flags["missing_sensors"] = sorted(int(i) for i in idx[~inside])
            r, i = rows[inside], idx[inside]
            self._valid[rows[~inside]] = False
        self._position[r] = frame.position[i] if frame.has_position else np.nan
        self._orientation[r] = frame.orientation[i]
        ok = frame.valid[i]
        self._valid[r] = ok
        self._has_position[r] = frame.has_position
        self._whole_has_position = None
        if _all(ok):
            self.aligner.add(r, frame.sample_times_ns()[i] * 1e-9, self._position[r],
                             self._orientation[r])
            self._aligned_for = None
        elif _any(ok):
            self.aligner.add(r[ok], frame.sample_times_ns()[i[ok]] * 1e-9,
                             self._position[r[ok]], self._orientation[r[ok]])
            self._aligned_for = None

    def _world(self, position: np.ndarray | None = None,
               orientation: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        position = self._position if position is None else position
        orientation = self._orientation if orientation is None else orientation
        pos = np.where(np.isnan(position), 0.0, position)
        return self.alignment.apply(pos, orientation)

    # -- calibration ---------------------------------------------------------------------

    def calibrate(self, *, window_s: float = 1.0, still_deg: float = 2.0,
                  still_mm: float = 10.0, rest_location: np.ndarray | None = None
                  ) -> Calibrator:
        """Begin a calibration: the next frames are collected until everything is still.

        ``rest_location``: the world position of the pelvis node in the reference
        posture (NaN x / z: straight above its sensor); default its rest height.
        """
        pending = self._pending
        if pending is not None:
            self._new_frame.add(pending.device)   # (not seen by generate() yet)
            self._flush()
        if rest_location is None:
            rest_location = np.array([np.nan, float(self.skeleton.rest_gm[1, 3]), np.nan])
        self.calibrator = Calibrator(
            self.profile.segments, window_s=window_s, still_deg=still_deg, still_mm=still_mm,
            heading=self.params["heading"],
            location_segment=LOCATION_SEGMENT if self.scope.drives_location else None,
            rest_location=rest_location, has_position=bool(self._has_position.any()
                                                           or not self._frames),
        )
        return self.calibrator

    def _calibration_sample(self, frame: SensorFrame) -> None:
        assert self.calibrator is not None
        if frame.device != self.devices[0] and len(self.devices) > 1:
            return  # one sample per frame of the first device
        pos, quat = self._world()
        self.calibrator.has_position = bool(self._has_position.all())
        status: CalibrationStatus = self.calibrator.add(
            frame.received_ns * 1e-9, pos, quat, self._valid)
        if status.state == "done" and self.calibrator.result is not None:
            self.set_calibration(self.calibrator.result)

    @property
    def calibrated(self) -> bool:
        return self.calibration is not None

    def calibration_progress(self) -> CalibrationProgress | None:
        if self.calibrator is None:
            return None
        status = self.calibrator.status
        return CalibrationProgress(status.state, float(status.progress), status.reason)

    def load_calibration(self, path: str | Path) -> None:
        self.set_calibration(Calibration.load(path))

    def save_calibration(self, path: str | Path) -> None:
        if self.calibration is None:
            raise ActionStateError(f"action '{self.name}' is not calibrated: nothing to save")
        self.calibration.save(path)

    #: ``stamps["solved"]`` (set with the stamps: the loop reads it every frame)
    solved_ns: int | None = None

    def set_calibration(self, calibration: Calibration) -> None:
        """Use ``calibration`` (its segments must match the placement's)."""
        if calibration.segments != self.profile.segments:
            raise CalibrationError(
                f"calibration is for segments {calibration.segments}, the placement "
                f"{self.profile.name!r} has {self.profile.segments}")
        self.calibration = calibration
        self._held_rot[:] = np.eye(3)
        self._generated = None
        log.info("action %s: calibrated (%d sensors, worst residual %.2f deg)", self.name,
                 len(calibration.segments),
                 float(np.max(calibration.angular_residual_deg, initial=0.0)))

    # -- life cycle ----------------------------------------------------------------------

    def start(self, *args: Any, **kwargs: Any) -> None:
        if self.calibration is None:
            raise ActionStateError(
                f"action '{self.name}' is not calibrated: calibrate it (the performer "
                "standing still in the reference posture) or load a calibration file")
        self.solver.reset()  # a new start publishes its first frame as it is
        self._solved_valid = None
        self._generated = None
        super().start(*args, **kwargs)

    def on_params_changed(self, names: tuple[str, ...]) -> None:
        p = self.params
        self._generated = None
        if "fade" in names:
            self.scope.trajectory.fade_s = p["fade"]
        if {"min_cutoff", "beta"} & set(names):
            self._pos_filter = OneEuroFilter(p["min_cutoff"], p["beta"])
            self._rot_filter = OneEuroFilter(p["min_cutoff"], p["beta"], quaternion=True)
        if "max_joint_step" in names:
            self.solver.max_step = float(np.radians(p["max_joint_step"]))
        if "lock_resolution" in names:
            self.solver.lock_resolution = float(np.radians(p["lock_resolution"]))
        if {"align", "align_bound", "carry"} & set(names):
            self.aligner.mode = p["align"]
            self.aligner.bound_s = p["align_bound"]
            self.aligner.carry = p["carry"]
            self._aligned_for = None

    @property
    def smoothing_delay_s(self) -> float:
        """Delay the One Euro filter adds at rest (0 when smoothing is off)."""
        return self._rot_filter.delay_s if self.params["smoothing"] else 0.0

    # -- the frame -----------------------------------------------------------------------

    def generate(self, t: float) -> None:
        cal = self.calibration
        if cal is None:
            return
        # The frame of the last call's time again with nothing fed, calibrated or set
        # since (an agent's rehearsal, Agent.rehearse, or a re-evaluation at the same
        # time): the values stand. (Solving the held readings again would align them
        # without extrapolation: another frame for the same time.)
        done = (t, self._fed)
        if done == self._generated:
            return
        self._generated = done
        if self._new_frame:
            for device in self._new_frame:
                self._frame_seen_at[device] = t
            self._new_frame.clear()
        pending = self._pending
        if pending is not None:
            # a whole device's new frame (seen now: feed() left it out of _new_frame):
            # the kernel takes it and makes the frame (that device not stale), else it
            # is taken first
            self._frame_seen_at[pending.device] = t
            if self._one_device and self._usual_frame(cal):
                return
            if self._pending is not None:
                self._flush()
        stale_after = self.params["stale"]
        # (a copy only when this frame changes it or keeps it: _solved_valid)
        valid = self._valid
        for device, (rows, _) in self._gather.items():
            seen = self._frame_seen_at.get(device)
            if seen is None or not t - seen <= stale_after:
                if valid is self._valid:
                    valid = valid.copy()
                valid[rows] = False
        if valid is self._valid and self._fed_all and self._frame_kernel is not None and \
                self._usual_frame(cal):
            return
        # The readings at one time, again only when readings or validity changed
        # (between frames the loop may run several times).
        if valid is self._valid and self._fed_all:     # (the usual frame)
            key = self._all_valid_key
            if self._aligned_for != key:
                self._aligned = self.aligner.align_all()
                self._aligned_for = key
        else:
            key = valid.tobytes()
            if self._aligned_for != key:
                self._aligned = self.aligner.align(valid)
                self._aligned_for = key
        aligned = self._aligned
        stale_any = aligned.any_stale
        if stale_any:
            valid = valid & ~aligned.stale
            pattern = valid.tobytes()
        else:
            pattern = self._aligned_for
        if aligned.any_carried:
            # missing for less than the bound: on their recent motion, not held
            valid = valid | aligned.carried
            pattern = valid.tobytes()
        if pattern != self._valid_pattern:
            self._new_valid_pattern(valid, pattern)
        all_valid = not self._lost
        if self.params["smoothing"]:
            pos, quat = self._world(aligned.position, aligned.orientation)
            pos = self._pos_filter(pos, t, valid)
            quat = self._rot_filter(quat, t, valid)
            # world quaternion -> segment rotation (``_segment_quadratic``)
            self._segment_rotations(quat, self._offsets_quadratic(cal), all_valid, valid)
        else:
            pos = None  # only the location sensor's position is needed: see _place
            # Tracker-frame quaternion q -> segment rotation in one product: the matrix
            # entries are a quadratic form of q per sensor (``_segment_quadratic``).
            # (the usual frame: _segment_quadratic's check inline, no call)
            quadratic = self._quadratic if cal.offsets is self._s2s_offsets and \
                self.alignment is self._s2s_alignment and self._s2s is self._quadratic_of \
                else self._segment_quadratic(cal)
            self._segment_rotations(aligned.orientation, quadratic, all_valid, valid)
        gm_rot = None if self.scope.drives_location else self.posture.gm[:3, :3]
        # The rotation limit leaves alone the joints of a sensor lost now (held below)
        # or in the last frame (back from being held).
        # (the same sensors lost as in the last frame: the set's cached slots)
        if all_valid and self._solved_valid is None:
            free = None
        elif self._solved_valid is not None and pattern == self._solved_pattern:
            free = self._lost_free
        else:
            unsure = ~valid if self._solved_valid is None else ~(valid & self._solved_valid)
            free = self._own_slots[unsure, : self.scope.size].any(axis=0)[self._solver_slot]
        if all_valid:
            self._solved_valid = None
        else:
            self._solved_valid = valid.copy() if valid is self._valid else valid
        self._solved_pattern = pattern
        # Groups under a held (lost) segment stay continuous at their gimbal lock; so do
        # a carried segment's own group and those under it (its orientation is an
        # estimate from earlier readings too).
        carried = self._carried_held(aligned.carried) if aligned.any_carried else None
        if all_valid:
            # the solver writes straight into the scope's values
            scope_values = self.scope.values
            if scope_values is not self._solver_out_of:
                self._solver_out = scope_values[self._solver_dest] \
                    if isinstance(self._solver_dest, slice) else None
                self._solver_out_of = scope_values
            if self._solver_out is not None:
                self.solver.solve(self._held_rot, gm_rot, free, carried,
                                  out=self._solver_out)
            else:
                scope_values[self._solver_dest] = self.solver.solve(self._held_rot, gm_rot,
                                                                    free, carried)
        else:
            held = self._lost_mask if carried is None else self._lost_mask | carried
            values = self.solver.solve(self._held_rot, gm_rot, free, held)
            # A lost sensor's joints hold their last values (its children still follow
            # it).
            self.scope.values[self._write_slots] = values[self._write_values]
        if self.scope.drives_location:
            self._place(pos, valid, aligned.position, all_valid)
        self.flags = {"lost_sensors": list(self._lost)} if self._lost else {}
        if stale_any:
            self.flags["stale_sensors"] = [self.profile.segments[i]
                                           for i in np.flatnonzero(aligned.stale)]
        # rotation limit (docs/live-mocap.md)
        if not self.solver._quiet and _any(self.solver.refused_now):   # (holding)
            self.flags["refused_joints"] = [self.solver.step_joints[j] for j in
                                            np.flatnonzero(self.solver.refused_now)]
        if aligned.target_s is not None:
            self.sample_time_ns = round(aligned.target_s * 1e9)
        self._stamp()

    def _usual_frame(self, cal: Calibration) -> bool:
        """The rest of :meth:`generate` for the usual frame with JIT on: every sensor
        valid, fed by one whole device at one time (the aligner's uniform case), none
        lost now or in the last frame, no smoothing, the calibration's maps made. The
        new frame left by feed() (if any: taken into the readings and the aligner), the
        alignment, segment rotations and placement in one ``_frame_kernel`` call, then
        the solve, flags and stamps as generate() makes them. False for any other frame
        (the new frame then taken, nothing else done): generate() goes on on the numpy
        path."""
        aligner = self.aligner
        out = aligner._out
        pending = self._pending
        if self._lost or self._solved_valid is not None or out.any_carried or \
                aligner.mode == "off" or self.params["smoothing"] or \
                cal.offsets is not self._s2s_offsets or \
                self.alignment is not self._s2s_alignment or \
                self._s2s is not self._quadratic_of:
            return False
        if pending is None:
            uniform = aligner._uniform_s
            if uniform is None or aligner._uniform_rows is not None or \
                    not uniform - aligner._uniform_before_s <= aligner.bound_s:
                return False
            has_position = self._whole_has_position
        else:
            has_position = pending.has_position
        scope = self.scope
        location = -1
        gm = self._held_rot[0]             # (not written: no location)
        if scope.drives_location and has_position and cal.location_offset is not None:
            offset = cal.location_offset
            place_of = self._place_of
            if place_of is None or place_of[0] is not self.alignment or \
                    place_of[1] is not offset:
                row = self._place_row
                row[:9] = self.alignment.rotation_matrix.ravel()
                row[9:12] = self.alignment.translation
                row[12:15] = offset
                self._place_of = (self.alignment, offset)
            location = self.solver.location_index
            gm = scope.gm
        if pending is not None:
            self._pending = None
            # (_take's call with the frame, inline: a Python call fewer a frame)
            sample = pending.sample_ns
            try:
                done, uniform, before, sample_ns = self._frame_kernel(
                    _ADD | _FRAME, pending.position, pending.orientation, pending.valid,
                    _NO_SAMPLES if sample is None else sample,
                    pending.received_ns * 1e-9, has_position, self._readings,
                    self._valid, aligner._history, aligner.bound_s, out.position,
                    out.orientation, self._quadratic, self._held_rot, self._place_row,
                    location, gm)
            except TypeError:
                done = 0
            if not done & _FRAME_DONE:
                if done:
                    self._added(pending, done, uniform, before)
                else:
                    self._feed_now(pending)
                return False
            # (_added of an add of code 1, _aligned_for set below)
            if has_position is not self._whole_has_position:
                self._has_position[:] = has_position
                self._whole_has_position = has_position
            self._fed_all = True
            aligner._uniform_s = uniform
            aligner._uniform_before_s = before
            aligner._uniform_rows = None
        else:
            readings = self._readings
            try:
                sample_ns = self._frame_kernel(
                    _FRAME, readings, readings, self._valid, _NO_SAMPLES, uniform, False,
                    readings, self._valid, aligner._history, 0.0, out.position,
                    out.orientation, self._quadratic, self._held_rot, self._place_row,
                    location, gm)[3]
            except TypeError:     # (a GM matrix of another type: the numpy path)
                return False
        # (what align_all leaves in the aligner's output)
        out.target_s = uniform
        out.any_stale = False
        if not aligner._out_all_fresh:
            out.fresh[:] = True
            out.stale[:] = False
            aligner._out_all_fresh = True
        self._aligned = out
        self._aligned_for = self._solved_pattern = self._all_valid_key
        gm_rot = None if scope.drives_location else self.posture.gm[:3, :3]
        scope_values = scope.values
        if scope_values is not self._solver_out_of:
            self._solver_out = scope_values[self._solver_dest] \
                if isinstance(self._solver_dest, slice) else None
            self._solver_out_of = scope_values
        solver = self.solver
        if self._solver_out is not None:
            solver.solve(self._held_rot, gm_rot, None, None, out=self._solver_out)
        else:
            scope_values[self._solver_dest] = solver.solve(self._held_rot, gm_rot, None,
                                                           None)
        if location >= 0:
            self._held_loc = self._loc
        elif scope.drives_location:
            self._place(None, self._valid, out.position, True)
        self.flags = {}
        if not solver._quiet and _any(solver.refused_now):   # (holding)
            self.flags["refused_joints"] = [solver.step_joints[j] for j in
                                            np.flatnonzero(solver.refused_now)]
        self.sample_time_ns = sample_ns        # (round(uniform * 1e9), the kernel's)
        newest = self._last_frame
        if self._one_device and newest is not None:
            # _stamp's one device, inline (a Python call fewer a frame; its only frames
            # are the last one's device's)
            self.stamps = {
                "sample": sample_ns or newest.received_ns,
                "received": newest.received_ns,
                "decoded": newest.decoded_ns or None,
                "solved": (solved := time.monotonic_ns()),
            }
            self.solved_ns = solved
        else:
            self._stamp()
        return True

    def _carried_held(self, carried: np.ndarray) -> np.ndarray:
        """The sensors the solver takes for held (its gimbal-lock continuity) when
        ``carried`` are: those and the ones their own groups hang from."""
        held = carried.copy()
        parents = self.solver.parent_index[carried]
        # (-1: under the GM frame, which the location sensor places when there is one)
        parents = np.where(parents >= 0, parents, self.solver.location_index)
        held[parents[parents >= 0]] = True
        return held

    def _new_valid_pattern(self, valid: np.ndarray, pattern: bytes) -> None:
        """Availability, held slots and lost names for a new set of valid sensors."""
        lost = ~valid
        n = self.scope.size
        keep = self._own_slots[lost, :n].any(axis=0)[self._solver_slot]
        self._lost_free = keep        # the rotation limit's free slots while this set holds
        self._lost_mask = lost
        self._write_values = np.flatnonzero(~keep)
        self._write_slots = self._solver_slot[self._write_values]
        self.scope.trajectory.set_available(~(self._own_slots[lost].any(axis=0)))
        self._lost = [self.profile.segments[i] for i in np.flatnonzero(lost)]
        self._valid_pattern = pattern

    def _sensor_to_segment(self, cal: Calibration) -> np.ndarray:
        """(S, 4, 4): tracker-frame sensor quaternion -> world segment quaternion.

        Made again when the calibration's offsets array or the alignment is replaced
        (both are replaced, never edited in place, by this action).
        """
        if cal.offsets is not self._s2s_offsets or self.alignment is not self._s2s_alignment:
            self._s2s = cal.sensor_to_segment(self.alignment.rotation)
            self._s2s_offsets = cal.offsets
            self._s2s_alignment = self.alignment
        return self._s2s

    def _segment_rotations(self, q: np.ndarray, quadratic: np.ndarray, all_valid: bool,
                           valid: np.ndarray) -> None:
        """The held rotations of the valid sensors from their quaternions ``q`` (S, 4)
        and a quadratic form (``_segment_quadratic``)."""
        if q is not self._qq_of:       # (the aligner's buffer, or the filter's output)
            self._qq_pair = (q[:, :, None], q[:, None, :])
            self._qq_of = q
        np.multiply(*self._qq_pair, out=self._qq)
        if all_valid:
            np.matmul(quadratic, self._qq_column, out=self._held_rot_column)
            self._held_rot_flat += _IDENTITY_FLAT
        else:
            np.matmul(quadratic, self._qq_column, out=self._rot_column)
            self._rot_flat += _IDENTITY_FLAT
            copyto(self._held_rot, self._rot, where=valid[:, None, None])

    def _offsets_quadratic(self, cal: Calibration) -> np.ndarray:
        """``_segment_quadratic`` for world-frame quaternions (the smoothed path)."""
        offsets = self._offsets_map(cal)
        if offsets is not self._offsets_quadratic_of:
            self._offsets_quadratic_cache = _quadratic_of(offsets)
            self._offsets_quadratic_of = offsets
        return self._offsets_quadratic_cache

    def _segment_quadratic(self, cal: Calibration) -> np.ndarray:
        """(S, 9, 16): the flattened segment rotation less the identity as a linear map
        of q (x) q, q the tracker-frame sensor quaternion: the rotation of the segment
        quaternion p = K q (K: :meth:`_sensor_to_segment`) is I + L (p (x) p) with L
        the map of ``quat_to_matrix_batch``, and p (x) p = (K (x) K)(q (x) q)."""
        if cal.offsets is self._s2s_offsets and self.alignment is self._s2s_alignment \
                and self._s2s is self._quadratic_of:
            return self._quadratic      # (the usual frame: one check, no call)
        s2s = self._sensor_to_segment(cal)
        if s2s is not self._quadratic_of:
            self._quadratic = _quadratic_of(s2s)
            self._quadratic_of = s2s
        return self._quadratic

    def _offsets_map(self, cal: Calibration) -> np.ndarray:
        """(S, 4, 4): world sensor quaternion -> world segment quaternion."""
        if cal.offsets is not self._offsets_map_of:
            self._offsets_map_cache = cal.sensor_to_segment()
            self._offsets_map_of = cal.offsets
        return self._offsets_map_cache

    def _place(self, pos: np.ndarray | None, valid: np.ndarray,
               sensor_pos: np.ndarray, all_valid: bool) -> None:
        """The Global Motion matrix from the pelvis sensor (``pos``: smoothed world
        positions, else None; ``sensor_pos``: the aligned tracker-frame positions;
        ``all_valid``: every sensor of ``valid`` is)."""
        cal = self.calibration
        i = self.solver.location_index
        gm = self.scope.gm
        if gm is not self._gm_of:              # (views of the scope's GM matrix)
            self._gm_rot, self._gm_loc, self._gm_of = gm[:3, :3], gm[:3, 3], gm
        rot = self._location_rot
        self._gm_rot[...] = rot
        has_position = self._whole_has_position
        if has_position is None:
            has_position = self._has_position[i]
        if (all_valid or valid[i]) and has_position and cal is not None \
                and cal.location_offset is not None:
            # Three-vectors on Python floats: cheaper than numpy's calls on them.
            if pos is None:
                if sensor_pos is not self._sensor_pos_of:   # (the aligner's buffer)
                    self._sensor_pos_row = sensor_pos[i]
                    self._sensor_pos_of = sensor_pos
                x, y, z = self._sensor_pos_row.tolist()
                x, y, z = (0.0 if x != x else x), (0.0 if y != y else y), \
                    (0.0 if z != z else z)        # NaN: no position on that axis
                (m0, m1, m2), (tx, ty, tz) = self._rows if self._rows_of is self.alignment \
                    else self._alignment_rows()
                px = m0[0] * x + m0[1] * y + m0[2] * z + tx
                py = m1[0] * x + m1[1] * y + m1[2] * z + ty
                pz = m2[0] * x + m2[1] * y + m2[2] * z + tz
            else:
                px, py, pz = pos[i].tolist()
            r0, r1, r2 = rot.tolist()
            if cal.location_offset is not self._offset_of:   # (replaced, never edited)
                self._offset = cal.location_offset.tolist()
                self._offset_of = cal.location_offset
            ox, oy, oz = self._offset
            loc = self._loc
            loc[0] = px + (r0[0] * ox + r0[1] * oy + r0[2] * oz)
            loc[1] = py + (r1[0] * ox + r1[1] * oy + r1[2] * oz)
            loc[2] = pz + (r2[0] * ox + r2[1] * oy + r2[2] * oz)
            self._held_loc = loc
        if self._held_loc is not None:
            self._gm_loc[...] = self._held_loc
        else:
            self._gm_loc[...] = self.posture.gm[:3, 3]

    def _alignment_rows(self) -> tuple[tuple[list[float], list[float], list[float]],
                                       list[float]]:
        """The tracker-to-world rotation's rows and translation as Python floats
        (again when the alignment is replaced)."""
        if self._rows_of is not self.alignment:
            self._rows = (tuple(self.alignment.rotation_matrix.tolist()),
                          self.alignment.translation.tolist())
            self._rows_of = self.alignment
        return self._rows

    def _stamp(self) -> None:
        frames = self._frames
        if len(frames) == 1:
            newest = self._last_frame         # (one device: its last frame)
        elif frames:
            newest = max(frames.values(), key=lambda f: f.received_ns)
        else:
            return
        self.stamps = {
            "sample": self.sample_time_ns or newest.received_ns,
            "received": newest.received_ns,
            "decoded": newest.decoded_ns or None,
            "solved": (solved := time.monotonic_ns()),
        }
        self.solved_ns = solved

    def describe_state(self) -> dict[str, Any]:
        out = super().describe_state()
        out["calibrated"] = self.calibration is not None
        out["sensors"] = len(self.profile.sensors)
        out["flags"] = dict(self.flags)
        out["smoothing_delay_s"] = self.smoothing_delay_s
        return out
