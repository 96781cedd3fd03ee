"""Plausibility of body-worn sensor readings: the stage every driver's frames pass.

A wire fault that a decoder cannot see (a flipped bit inside a data word, two faults in
one record whose lengths cancel) gives a reading that is well formed but wrong. On a
performer such a reading is usually impossible: the sensor would have moved or turned
faster than a human segment can. :class:`PlausibilityFilter` rejects those readings,
per sensor, with numpy over all sensors of a frame (docs/plausibility.md):

- a reading farther than ``speed * dt + position_slack`` from the sensor's last accepted
  position, or turned more than ``turn_rate * dt + turn_slack`` from its last accepted
  orientation, is rejected: counted as an ``implausible`` fault, and the sensor holds as
  for a lost one (its reading is marked invalid in the frame);
- warm-up: a sensor's first reading, and its first after ``gap`` seconds without any
  reading, is accepted as it is;
- a sustained new pose is not held forever: ``confirm`` rejected readings in a row that
  are plausible among themselves (each against the one before) are a sensor that really
  moved (or was moved while unseen); the last of them is accepted and becomes the new
  reference;
- a single-word sign flip: a flipped sign bit of one quaternion component keeps the
  norm (the decoder cannot see it) and may stay within the turn limit at low rates. A
  reading turned more than ``flip_turn`` plus twice what the sensor's turn rate over
  its last two readings predicts (``w * dt``) from the last accepted orientation is
  compared with the four quaternions that differ from it in one component's sign: if
  one of them is within ``flip_turn + w * dt`` of the last accepted orientation and
  less than half the reading's own turn, the reading is taken for a flipped one and
  rejected like a jump (the confirmation above accepts a real turn that looks like one
  a reading or two later). The same for positions with ``flip_jump`` and the speed
  (one axis negated). A sensor whose rates are not known (after a warm-up or a
  confirmed jump) is not tested; only readings beyond the thresholds pay for it.

With JIT on (:mod:`mocapd.jit`; ``MOCAPD_JIT=0`` turns it off) the usual frame's test
(``_check_steady``) is one compiled call (``_steady_kernel``) instead of its numpy
operations: the same decisions and state (the turn rates to the last bit of an arc
cosine: ``_steady_kernel``).

``dt`` is the time since the sensor's last accepted reading on the stream's own clock:
each frame advances it by the time between the frames' receive stamps, but by at least
the stream's measured frame period (frames decoded from one read share a receive time),
so it is never much shorter than the true sampling interval.

:class:`PlausibilitySettings` are the fields every driver's settings inherit
(``mocapd.drivers.settings.DriverSettings``), configurable per device in the daemon
config and on the command line.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mocapd import jit
from mocapd.drivers.frame import SensorFrame
from mocapd.faults import FaultCounter
from mocapd.numpy_direct import einsum as _einsum

#: what ``ndarray.all`` calls, without its Python layer
_all_of = np.logical_and.reduce
_BOOL = np.dtype(bool)
_FLOAT64 = np.dtype(np.float64)

#: Peak linear speed of a body segment, m/s: a fast hand (punch, throw) reaches about 10.
HUMAN_PEAK_SPEED = 10.0
#: Peak angular speed of a body segment, rad/s: a fast wrist reaches about 30.
HUMAN_PEAK_TURN_RATE = 30.0
#: Margin over the human peaks for the default limits (sports motion, timing jitter).
MARGIN = 1.5

DEFAULT_SPEED = HUMAN_PEAK_SPEED * MARGIN            # 15 m/s
DEFAULT_TURN_RATE = HUMAN_PEAK_TURN_RATE * MARGIN    # 45 rad/s
#: Noise and quantisation allowance on top of ``speed * dt``: every supported tracker's
#: static noise and position step stays below a few millimetres; 2 cm leaves room.
DEFAULT_POSITION_SLACK = 0.02
#: The same for orientation: 2 degrees.
DEFAULT_TURN_SLACK = float(np.radians(2.0))
#: Peak linear acceleration of a body segment, m/s^2: a hand starting a punch or a
#: throw reaches 100-200; x 2. With the sensor's speed over its last two readings this
#: bounds a jump far tighter than the speed alone when the sensor moves slowly.
DEFAULT_ACCELERATION = 400.0
#: Peak angular acceleration, rad/s^2: a wrist reaching 30 rad/s within 30 ms is about
#: 1000; x 2.
DEFAULT_ANGULAR_ACCELERATION = 2000.0
DEFAULT_CONFIRM = 3
DEFAULT_GAP = 0.25
#: A reading turned farther than this from its sensor's last accepted orientation is
#: tested for a single-word sign flip (module doc): above the per-frame turn of most
#: body motion at 30 Hz, below what a flip of a component of 0.2 or more does.
DEFAULT_FLIP_TURN = float(np.radians(20.0))
#: The same for positions, m: a sign flip of a position word moves it by twice the word.
DEFAULT_FLIP_JUMP = 0.05
#: The frame period assumed until a stream has shown its own (20 Hz: the slowest rate
#: a supported device streams at; lenient for the faster ones during their first read).
ASSUMED_PERIOD = 0.05
#: Frames over which a stream's frame period is measured.
PERIOD_WINDOW = 32
#: Frame periods the limits may grow by while a sensor is held (module doc).
HELD_FRAMES = 3
#: How late a read may deliver frames without the rates clock counting it as time: a
#: burst of frames read at once after such a delay were still sampled one period apart.
DELIVERY_ALLOWANCE = 0.1


def limit_value(value: Any) -> float | tuple[float, ...]:
    """A limit: one number for every sensor, or one per sensor (``[15, 15, 5]``,
    ``"15,15,5"``); each > 0."""
    if isinstance(value, str):
        parts = [p for p in value.replace(" ", "").split(",") if p]
        try:
            value = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"must be a number or a list of numbers; got {value!r}") from None
        if len(value) == 1:
            value = value[0]
    if isinstance(value, bool):
        raise TypeError(f"must be a number or a list of numbers, not bool {value!r}")
    if isinstance(value, int | float):
        out = float(value)
        if not out > 0 or not np.isfinite(out):
            raise ValueError(f"must be > 0 and finite; got {value!r}")
        return out
    if isinstance(value, list | tuple):
        if not value:
            raise ValueError("must not be an empty list")
        items = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise TypeError(f"must hold numbers only; got {v!r}")
            if not float(v) > 0 or not np.isfinite(float(v)):
                raise ValueError(f"every value must be > 0 and finite; got {v!r}")
            items.append(float(v))
        return tuple(items)
    raise TypeError(f"must be a number or a list of numbers, not {type(value).__name__}")


@dataclass(frozen=True, slots=True)
class PlausibilityLimits:
    """The limits of one device's plausibility stage (module doc)."""

    enabled: bool = True
    speed: float | tuple[float, ...] = DEFAULT_SPEED
    turn_rate: float | tuple[float, ...] = DEFAULT_TURN_RATE
    position_slack: float = DEFAULT_POSITION_SLACK
    turn_slack: float = DEFAULT_TURN_SLACK
    acceleration: float = DEFAULT_ACCELERATION
    angular_acceleration: float = DEFAULT_ANGULAR_ACCELERATION
    confirm: int = DEFAULT_CONFIRM
    gap: float = DEFAULT_GAP
    #: the single-word sign-flip test (module doc); off: the stage before it
    flip_check: bool = True
    flip_turn: float = DEFAULT_FLIP_TURN
    flip_jump: float = DEFAULT_FLIP_JUMP

    @classmethod
    def from_settings(cls, settings: Any) -> PlausibilityLimits:
        """The limits a driver's settings object (or a mapping of them) gives."""
        get = settings.get if isinstance(settings, Mapping) else (
            lambda key, default: getattr(settings, key, default))
        return cls(
            enabled=bool(get("plausibility", True)),
            speed=get("plausible_speed", DEFAULT_SPEED),
            turn_rate=get("plausible_turn_rate", DEFAULT_TURN_RATE),
            position_slack=float(get("plausible_position_slack", DEFAULT_POSITION_SLACK)),
            turn_slack=float(np.radians(get("plausible_turn_slack",
                                            np.degrees(DEFAULT_TURN_SLACK)))),
            acceleration=float(get("plausible_acceleration", DEFAULT_ACCELERATION)),
            angular_acceleration=float(get("plausible_angular_acceleration",
                                           DEFAULT_ANGULAR_ACCELERATION)),
            confirm=int(get("plausible_confirm", DEFAULT_CONFIRM)),
            gap=float(get("plausible_gap", DEFAULT_GAP)),
            flip_check=bool(get("plausible_flip_check", True)),
            flip_turn=float(np.radians(get("plausible_flip_turn",
                                           np.degrees(DEFAULT_FLIP_TURN)))),
            flip_jump=float(get("plausible_flip_jump", DEFAULT_FLIP_JUMP)),
        )


#: any float64 matrix (writable or not, any layout: read only)
_ANY_F8_2D = "Array(float64, 2, 'A', readonly=True)"
#: any boolean vector (a frame's valid flags), read only
_ANY_BOOL = "Array(boolean, 1, 'A', readonly=True)"


# One signature, compiled (or loaded) when a stage is built: a frame never compiles.
@jit.njit(f"intp({_ANY_F8_2D}, {_ANY_F8_2D}, intp, float64[:, ::1], float64[:, ::1],"
          f" float64[:, ::1], float64[:, ::1], float64[::1], boolean[::1], {_ANY_BOOL},"
          " float64, float64)")
def _steady_kernel(quat: np.ndarray, pos: np.ndarray, rows: int, ref_q: np.ndarray,
                   ref_p: np.ndarray, rates: np.ndarray, caps: np.ndarray,
                   limits: np.ndarray, mask: np.ndarray, valid: np.ndarray, since: float,
                   dt: float) -> int:
    """The usual frame's test and update (``PlausibilityFilter._check_steady``) in one
    call: 1 if every reading of a ``mask`` sensor is within its bound (then their rates
    and references are written, as the numpy path writes them), 0 if one is not (nothing
    written), -1 if ``quat`` is not (n, 4) or ``pos`` (``rows`` 2) not (n, 3) (nothing
    written: the numpy path decides such a frame), -2 if the frame's ``valid`` flags
    (n of them) are not ``mask`` (nothing written: not a steady frame), tested first.

    ``rows``: 2 with positions, 1 without (``pos`` is then not read). ``limits``: the
    half accelerations, the slacks and the sign-flip thresholds (inf: the test off), each
    (orientation, position). ``since``: the limits' time, ``dt``: the rates' (not yet
    clamped to 1e-6 s).

    The numpy path's arithmetic in its order (the dot product as ``einsum`` sums it:
    the components in pairs, (0 + 2) + (1 + 3), where they are contiguous, left to right
    where not; the jump's squares left to right; ``minimum`` passing NaN on), so every
    value but one is the numpy path's bit for bit. The one: the arc cosine of the turn,
    which numba takes from the C library and numpy from its own SIMD routines; they
    differ in the last bit for a few percent of arguments, so the turn rates equal the
    numpy path's to 1e-12 relative (1e-15 measured), not bit for bit, and a decision
    could differ only for a reading within a last bit of its bound.
    """
    n = ref_q.shape[0]
    for i in range(n):
        if valid[i] != mask[i]:
            return -2
    if (quat.shape[0] != n or quat.shape[1] != 4
            or (rows == 2 and (pos.shape[0] != n or pos.shape[1] != 3))):
        return -1
    if dt < 1e-6:
        dt = 1e-6
    paired = quat.strides[1] == 8  # einsum's order (docstring)
    # two passes over the sensors: the test (nothing written until every reading has
    # passed), then the same values again into the rates and references
    for write in range(2):
        for i in range(n):
            if not mask[i]:
                continue
            p0 = quat[i, 0] * ref_q[i, 0]
            p1 = quat[i, 1] * ref_q[i, 1]
            p2 = quat[i, 2] * ref_q[i, 2]
            p3 = quat[i, 3] * ref_q[i, 3]
            dot = abs((p0 + p2) + (p1 + p3) if paired else ((p0 + p1) + p2) + p3)
            if dot > 1.0:  # np.minimum(dot, 1.0): NaN stays NaN
                dot = 1.0
            turn = np.arccos(dot) * 2.0
            jump = 0.0
            if rows == 2:
                d0 = pos[i, 0] - ref_p[i, 0]
                d1 = pos[i, 1] - ref_p[i, 1]
                d2 = pos[i, 2] - ref_p[i, 2]
                jump = np.sqrt((d0 * d0 + d1 * d1) + d2 * d2)
            if write:
                rates[0, i] = turn / dt
                for k in range(4):
                    ref_q[i, k] = quat[i, k]
                if rows == 2:
                    rates[1, i] = jump / dt
                    for k in range(3):
                        ref_p[i, k] = pos[i, k]
                continue
            for r in range(rows):
                measure = turn if r == 0 else jump
                # np.minimum(caps, rates + half_acc * since) * since + slack, then
                # np.minimum with the sign-flip threshold (NaN passes on, as there)
                bound = rates[r, i] + limits[r] * since
                cap = caps[r, i]
                if cap < bound or cap != cap:
                    bound = cap
                bound = bound * since + limits[2 + r]
                flip = limits[4 + r]
                if flip < bound or flip != flip:
                    bound = flip
                if not measure <= bound:
                    return 0
    return 1


class PlausibilityFilter:
    """Rejects, in place, readings of a frame that no body-worn sensor can produce.

    Args:
        limits: the limits (module doc).
        faults: where rejected readings are counted (kind ``implausible``).
        name: the device, for error messages.
    """

    def __init__(self, limits: PlausibilityLimits, faults: FaultCounter,
                 name: str = "") -> None:
        self.limits = limits
        self.faults = faults
        self.name = name
        self.rejected = 0
        #: frames checked (limits enabled) that kept a valid reading: a stream host
        #: compares it before and after a read instead of testing the frames' flags
        self.valid_frames = 0
        self._n = -1
        # the usual frame's compiled form (mocapd.jit; None when JIT is off): built once
        # here, so that no frame imports numba or loads the kernel
        self._kernel = _steady_kernel.compiled() if limits.enabled else None
        if self._kernel is not None:
            # numba matches a call's argument types to the signature on their first
            # call in a process (17 ms for the first kind): here, for C-ordered arrays
            # (what decoders make), not on a stream's first usual frame
            q, p, v = np.empty((0, 4)), np.empty((0, 3)), np.empty(0, dtype=bool)
            self._kernel(q, p, 2, q, p, np.empty((2, 0)), np.empty((2, 0)), np.empty(6),
                         v, v, 0.0, 0.0)
        self.reset()

    def reset(self) -> None:
        """Forget every sensor and the stream's clock (a new session starts warm-up)."""
        self._n = -1
        self._t = 0.0
        self._rates_t = 0.0
        self._last_ns: int | None = None
        self._recent: deque[int] = deque(maxlen=PERIOD_WINDOW)
        #: ``len(_recent)``, and how many more appends may find a decrease of its
        #: stamps in it
        self._window = 0
        self._unsorted = 0
        #: the stream's frame period as measured, s
        self.period = ASSUMED_PERIOD
        # Every valid reading of the last frame was accepted (none rejected, so none
        # pending confirmation): the precondition of the fast path (``_check_steady``)
        # for a frame whose valid sensors are the same. While it holds, the times of
        # those sensors (``_mask``) are all ``_steady_t`` / ``_steady_rt``, and the
        # arrays ``_ref_t``, ``_ref_rt``, ``_seen_t`` hold them only once the fast path
        # is left (``_leave_steady``). The other sensors' state is not touched by a
        # frame in which they are invalid.
        self._steady = False
        self._steady_t = 0.0
        self._steady_rt = 0.0
        self._mask: np.ndarray | bool = True
        self._mask_col: np.ndarray | bool = True
        #: ``_mask`` as an array, for the kernel
        self._mask_arr = np.ones(0, dtype=bool)
        self._mask_bytes = b""

    def check_sensors(self, n: int) -> None:
        """Raise ``ValueError`` (``key: message``) if a per-sensor limit has not ``n``
        values."""
        for key in ("speed", "turn_rate"):
            value = getattr(self.limits, key)
            if isinstance(value, tuple) and len(value) != n:
                raise ValueError(f"plausible_{key}: {len(value)} values for {n} sensors "
                                 "(one value for all, or one per sensor)")

    def _size(self, n: int) -> None:
        lim = self.limits
        self._n = n
        self.check_sensors(n)
        self._steady = False
        # Row 0 orientation, row 1 position: both tests in one pass over (2, n) arrays.
        self._caps = np.empty((2, n))
        self._caps[0] = lim.turn_rate
        self._caps[1] = lim.speed
        self._turn_rate = self._caps[0]
        self._speed = self._caps[1]
        # speed and turn rate over the last two accepted readings (inf: not known yet)
        self._rates = np.full((2, n), np.inf)
        self._ref_w = self._rates[0]
        self._ref_v = self._rates[1]
        self._acc = np.array([[lim.angular_acceleration], [lim.acceleration]])
        self._slack = np.array([[lim.turn_slack], [lim.position_slack]])
        self._measure = np.empty((2, n))
        self._diff = np.empty((n, 3))
        # (measures, rates, caps, half accelerations, slacks): orientation and position
        # rows, or the orientation row alone (orientation-only devices). ``a / 2 * s`` is
        # ``a * s / 2`` bit for bit (halving is exact and commutes with the rounding).
        rows = (self._measure, self._rates, self._caps, self._acc / 2, self._slack)
        self._rows = {True: rows, False: tuple(a[:1] for a in rows)}
        # the fast path takes no reading beyond the sign-flip thresholds: those go the
        # general way, where the flip test runs
        flip = np.array([[lim.flip_turn], [lim.flip_jump]])
        self._flip_rows = {True: flip, False: flip[:1]} if lim.flip_check else None
        # the kernel's (half accelerations, slacks, sign-flip thresholds), each
        # (orientation, position); a threshold of inf is the test off (minimum(b, inf)
        # is b, NaN included)
        self._kernel_limits = np.concatenate(
            [(self._acc / 2)[:, 0], self._slack[:, 0],
             flip[:, 0] if lim.flip_check else np.full(2, np.inf)])
        self._every = np.ones(n, dtype=bool)
        self._have = np.zeros(n, dtype=bool)
        self._ref_t = np.zeros(n)
        self._ref_rt = np.zeros(n)
        self._ref_p = np.zeros((n, 3))
        self._ref_q = np.zeros((n, 4))
        self._seen_t = np.full(n, -np.inf)
        self._cand_n = np.zeros(n, dtype=np.int64)
        self._cand_t = np.zeros(n)
        self._cand_p = np.zeros((n, 3))
        self._cand_q = np.zeros((n, 4))

    def check(self, frame: SensorFrame) -> int:
        """Mark ``frame``'s implausible readings invalid; returns how many were rejected."""
        lim = self.limits
        if not lim.enabled:
            return 0
        n = frame.valid.shape[0]  # frame.sensor_count without its call
        if n != self._n:
            self._size(n)
        # The frame's two stream times, s: ``t`` for the limits (module doc: steps never
        # less than a frame period, a late read counts in full: lenient) and ``rt`` for
        # the rates of the last two readings (a frame period a frame unless the stream
        # paused longer than DELIVERY_ALLOWANCE: a late burst does not dilute them).
        # Inline, and max / min as comparisons: fewer calls a frame.
        received_ns = frame.received_ns
        if received_ns.__class__ is not int:
            received_ns = int(received_ns)
        recent = self._recent
        recent.append(received_ns)
        first = recent[0]
        span = received_ns - first
        # The frames of the window's first read were sampled before it: the span covers
        # the others. ``len(recent) - recent.count(first)``, without its two calls where
        # the window's stamps do not decrease (the usual stream) and its second differs
        # from its first: then the first is there once.
        last_ns = self._last_ns
        if last_ns is None:
            self._window = 1
            later = 0
        else:
            window = self._window
            if window < PERIOD_WINDOW:
                window = self._window = window + 1
            if received_ns < last_ns:
                self._unsorted = PERIOD_WINDOW  # appends until the decrease has left
            if self._unsorted:
                self._unsorted -= 1
                later = window - recent.count(first)
            elif recent[1] == first:
                later = window - recent.count(first)
            else:
                later = window - 1
        period = span / later / 1e9 if later > 0 and span > 0 else ASSUMED_PERIOD
        self.period = period
        now = received_ns / 1e9
        if last_ns is not None:
            step = (received_ns - last_ns) / 1e9
            t = self._t = self._t + (period if period > step else step)
            rt = self._rates_t + period
            late = now - DELIVERY_ALLOWANCE
            if late > rt:
                rt = late
            self._rates_t = rt
        else:
            t = self._t
            rt = self._rates_t = now
        self._last_ns = received_ns
        # (np.asarray only for arrays of another kind: for a decoder's frame, whose
        # arrays it would return as they are, it is a call a frame each)
        valid = frame.valid
        if valid.__class__ is not np.ndarray or valid.dtype is not _BOOL:
            valid = np.asarray(valid, dtype=bool)
        pos = frame.position
        if pos.__class__ is not np.ndarray or pos.dtype is not _FLOAT64:
            pos = np.asarray(pos, dtype=float)
        quat = frame.orientation
        if quat.__class__ is not np.ndarray or quat.dtype is not _FLOAT64:
            quat = np.asarray(quat, dtype=float)
        checked_pos = pos if frame.has_position and pos.shape == (n, 3) else None
        if self._steady:
            if t - self._steady_t <= lim.gap:
                kernel = self._kernel
                if kernel is None:
                    if valid.tobytes() == self._mask_bytes and \
                            self._check_steady(checked_pos, quat, t, rt):
                        self.valid_frames += 1  # the steady mask has a valid reading
                        return 0
                else:
                    # the mask compare and _check_steady in one compiled call (its times
                    # here)
                    since = t - self._steady_t
                    held = HELD_FRAMES * period
                    if held < since:
                        since = held
                    done = kernel(quat, quat if checked_pos is None else checked_pos,
                                  1 if checked_pos is None else 2, self._ref_q, self._ref_p,
                                  self._rates, self._caps, self._kernel_limits,
                                  self._mask_arr, valid, since, rt - self._steady_rt)
                    if done > 0:
                        self._steady_t = t
                        self._steady_rt = rt
                        self.valid_frames += 1
                        return 0
                    if done == -1 and self._check_steady(checked_pos, quat, t, rt):
                        self.valid_frames += 1
                        return 0
            self._leave_steady()
        return self._check_any(frame, valid, checked_pos, quat, t, rt)

    def _check_steady(self, pos: np.ndarray | None, quat: np.ndarray, t: float,
                      rt: float) -> bool:
        """The usual frame, the same sensors valid as in a frame that accepted all its
        readings: if every valid reading is within its limits, take them all as the new
        references and return True; else change nothing and return False
        (``_check_any`` decides).

        The same arithmetic as ``_near`` and ``_check_any`` (identical results), with
        the sensors' common times as scalars and both tests in one pass. The numpy path:
        with JIT on, :meth:`check` calls ``_steady_kernel`` instead (and this only for
        a frame of shapes the kernel declines)."""
        measure, rates, caps, half_acc, slack = self._rows[pos is not None]
        since = t - self._steady_t
        held = HELD_FRAMES * self.period
        if held < since:  # min(since, held)
            since = held
        turn = self._measure[0]
        _einsum("ni,ni->n", quat, self._ref_q, out=turn)
        np.abs(turn, out=turn)
        np.minimum(turn, 1.0, out=turn)
        np.arccos(turn, out=turn)
        np.multiply(turn, 2.0, out=turn)
        if pos is not None:
            diff = self._diff
            np.subtract(pos, self._ref_p, out=diff)
            np.multiply(diff, diff, out=diff)
            jump = self._measure[1]
            np.add.reduce(diff, axis=1, out=jump)
            np.sqrt(jump, out=jump)
        bound = rates + half_acc * since
        np.minimum(caps, bound, out=bound)
        bound *= since
        bound += slack
        if self._flip_rows is not None:
            # a reading beyond the sign-flip thresholds goes the general way, where
            # ``_flipped`` tests it (one op here: the usual reading is far below them)
            np.minimum(bound, self._flip_rows[pos is not None], out=bound)
        mask = self._mask
        if mask is True:
            if not _all_of(measure <= bound, None):
                return False
        elif not _all_of(measure <= bound, None, where=mask):
            return False
        dt = rt - self._steady_rt
        np.divide(measure, 1e-6 if dt < 1e-6 else dt, out=rates, where=mask)
        if mask is True:  # every sensor: a plain copy (np.copyto dispatches in Python)
            self._ref_q[...] = quat
            if pos is not None:
                self._ref_p[...] = pos
        else:
            np.copyto(self._ref_q, quat, where=self._mask_col)
            if pos is not None:
                np.copyto(self._ref_p, pos, where=self._mask_col)
        self._steady_t = t
        self._steady_rt = rt
        return True

    def _leave_steady(self) -> None:
        """Write the sensors' common times of the steady state into their arrays."""
        self._steady = False
        mask = self._mask
        if mask is True:
            self._ref_t.fill(self._steady_t)
            self._seen_t.fill(self._steady_t)
            self._ref_rt.fill(self._steady_rt)
        else:
            self._ref_t[mask] = self._steady_t
            self._seen_t[mask] = self._steady_t
            self._ref_rt[mask] = self._steady_rt

    def _check_any(self, frame: SensorFrame, valid: np.ndarray, pos: np.ndarray | None,
                   quat: np.ndarray, t: float, rt: float) -> int:
        """Any frame: warm-up, rejections, confirmations, lost readings."""
        lim = self.limits
        warm = ~self._have | (t - self._seen_t > lim.gap)
        # After lost or rejected readings the bound grows only up to HELD_FRAMES frame
        # periods: beyond, a reading far from the held pose needs the confirmation of
        # the readings that follow it (or the gap rule).
        since = np.minimum(t - self._ref_t, HELD_FRAMES * self.period)
        ok = self._near(pos, quat, self._ref_p, self._ref_q, since, self._ref_v,
                        self._ref_w)
        flipped = None
        if lim.flip_check:
            flipped = self._flipped(valid & ok & ~warm, pos, quat, since)
            if flipped is not None:
                ok &= ~flipped
        accept = valid & (warm | ok)
        suspect = valid & ~accept
        rejected = suspect
        if suspect.any():
            follows = (self._cand_n > 0) & self._near(
                pos, quat, self._cand_p, self._cand_q, t - self._cand_t)
            run = np.where(follows, self._cand_n + 1, 1)
            confirmed = suspect & (run >= lim.confirm)
            accept |= confirmed
            rejected = suspect & ~confirmed
            self._cand_n = np.where(rejected, run, np.where(accept, 0, self._cand_n))
            self._cand_t = np.where(rejected, t, self._cand_t)
            self._cand_q[rejected] = quat[rejected]
            if pos is not None:
                self._cand_p[rejected] = pos[rejected]
        else:
            self._cand_n[accept] = 0
        # The rates of the new reference: known when it follows a plausible reading,
        # unknown (inf) after a warm-up or a confirmed jump.
        dt = np.maximum(rt - self._ref_rt, 1e-6)
        steady = accept & ok & self._have & ~warm
        self._ref_w[...] = np.where(steady, _angle(quat, self._ref_q) / dt,
                                    np.where(accept, np.inf, self._ref_w))
        if pos is not None:
            self._ref_v[...] = np.where(steady, _distance(pos, self._ref_p) / dt,
                                        np.where(accept, np.inf, self._ref_v))
        self._have |= accept
        self._ref_t[accept] = t
        self._ref_rt[accept] = rt
        self._ref_q[accept] = quat[accept]
        if pos is not None:
            self._ref_p[accept] = pos[accept]
        self._seen_t[valid] = t
        # every valid reading accepted: nothing pending, the fast path may follow
        if accept.any() and (accept == valid).all():
            self._steady = True
            self._steady_t = t
            self._steady_rt = rt
            every = bool(accept.all())
            self._mask = True if every else accept
            self._mask_col = True if every else accept[:, None]
            self._mask_arr = self._every if every else accept
            self._mask_bytes = accept.tobytes()
        count = int(rejected.sum())
        if (valid & ~rejected).any() if count else valid.any():
            self.valid_frames += 1
        if count:
            frame.valid = valid & ~rejected
            self.rejected += count
            why = "moved or turned faster than a body can"
            if flipped is not None and (flipped & rejected).any():
                why += " or had one word's sign flipped"
            self.faults.count("implausible", f"sensor(s) {np.flatnonzero(rejected).tolist()} "
                              f"{why}", count)
        return count

    def _flipped(self, within: np.ndarray, pos: np.ndarray | None, quat: np.ndarray,
                 since: np.ndarray) -> np.ndarray | None:
        """Per sensor: whether its reading, within the limits (``within``), looks like
        its last accepted one with one word's sign flipped (module doc); None when no
        reading is beyond the thresholds."""
        lim = self.limits
        idx = np.flatnonzero(within)
        if not idx.size:
            return None
        q, ref_q, dt = quat[idx], self._ref_q[idx], since[idx]
        # what the sensor's own recent rate predicts (inf, not known: no test)
        expect = self._ref_w[idx] * dt
        turn = _angle(q, ref_q)
        far = turn > lim.flip_turn + 2.0 * expect
        jump = None
        if pos is not None:
            p, ref_p = pos[idx], self._ref_p[idx]
            expect_p = self._ref_v[idx] * dt
            jump = _distance(p, ref_p)
            far_p = jump > lim.flip_jump + 2.0 * expect_p
            far_any = far | far_p
        else:
            far_any = far
        if not far_any.any():
            return None
        out = np.zeros(within.shape, dtype=bool)
        if far.any():
            k = np.flatnonzero(far)
            # one component's sign flipped changes the dot product by 2 q_j r_j
            dot = np.einsum("ni,ni->n", q[k], ref_q[k])
            flips = np.abs(dot[:, None] - 2.0 * q[k] * ref_q[k])
            near = 2.0 * np.arccos(np.minimum(flips.max(axis=1), 1.0))
            hit = (near <= lim.flip_turn + expect[k]) & (near < turn[k] / 2)
            out[idx[k[hit]]] = True
        if jump is not None and far_p.any():
            k = np.flatnonzero(far_p)
            d = p[k] - ref_p[k]
            sq = np.add.reduce(d * d, axis=1)
            # one axis negated: d_j = p_j - r_j becomes -p_j - r_j = d_j - 2 p_j
            alt = d - 2.0 * p[k]
            near = np.sqrt(sq[:, None] - d * d + alt * alt).min(axis=1)
            hit = (near <= lim.flip_jump + expect_p[k]) & (near < jump[k] / 2)
            out[idx[k[hit]]] = True
        return out

    def _near(self, pos: np.ndarray | None, quat: np.ndarray, ref_p: np.ndarray,
              ref_q: np.ndarray, dt: np.ndarray, ref_v: np.ndarray | None = None,
              ref_w: np.ndarray | None = None) -> np.ndarray:
        """Per sensor: whether ``pos``/``quat`` is within the limits of ``ref`` after
        ``dt`` s, given the reference's speed and turn rate where known (NaN compares as
        not near)."""
        lim = self.limits
        rate = self._turn_rate
        if ref_w is not None:
            rate = np.minimum(rate, ref_w + lim.angular_acceleration * dt / 2)
        ok = _angle(quat, ref_q) <= rate * dt + lim.turn_slack
        if pos is not None:
            speed = self._speed
            if ref_v is not None:
                speed = np.minimum(speed, ref_v + lim.acceleration * dt / 2)
            ok &= _distance(pos, ref_p) <= speed * dt + lim.position_slack
        return ok

    def apply(self, frames: Sequence[SensorFrame]) -> Sequence[SensorFrame]:
        """:meth:`check` every frame, in order; returns ``frames``."""
        for frame in frames:
            self.check(frame)
        return frames


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) rotation angle between unit quaternions ``a`` and ``b`` (N, 4), radians."""
    dot = np.abs(np.einsum("ni,ni->n", a, b))
    return 2.0 * np.arccos(np.minimum(dot, 1.0))


def _distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) distance between points ``a`` and ``b`` (N, 3): ``np.linalg.norm(a - b,
    axis=1)``'s arithmetic without its wrapper (einsum sums in another order)."""
    d = a - b
    return np.sqrt(np.add.reduce(d * d, axis=1))


class CheckedDecoder:
    """A decoder whose every frame passes a :class:`PlausibilityFilter`.

    ``feed`` (and ``flush`` / ``poll`` where the decoder has them) return the decoder's
    frames after the filter; every other attribute is the decoder's own.
    """

    def __init__(self, decoder: Any, plausibility: PlausibilityFilter) -> None:
        object.__setattr__(self, "decoder", decoder)
        object.__setattr__(self, "plausibility", plausibility)

    def feed(self, chunk: Any, received_ns: int) -> list[SensorFrame]:
        return list(self.plausibility.apply(self.decoder.feed(chunk, received_ns)))

    def flush(self, *args: Any, **kwargs: Any) -> list[SensorFrame]:
        return list(self.plausibility.apply(self.decoder.flush(*args, **kwargs)))

    def poll(self, *args: Any, **kwargs: Any) -> list[SensorFrame]:
        return list(self.plausibility.apply(self.decoder.poll(*args, **kwargs)))

    def __getattr__(self, name: str) -> Any:
        return getattr(self.decoder, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self.decoder, name, value)


__all__ = ["CheckedDecoder", "PlausibilityFilter", "PlausibilityLimits", "limit_value"]
