"""Sensors brought to one time before solving: interpolation between readings.

Sensors of one rig are measured at different instants: a FASTRAK takes its stations in
turn (a cycle apart, four cycles per round), several devices run on their own clocks,
and CAN nodes a busy host reads late arrive out of step. Joint angles computed from
readings of different times mix poses of different times: a shoulder between a thorax
read 30 ms ago and an upper arm read now is wrong by the arm's motion in 30 ms.

:class:`TimeAligner` keeps the last readings of every sensor with their sample times
(``SensorFrame.sample_ns``: each driver stamps them from the device's clock or from the
order its protocol samples in) and gives, for all sensors at once (numpy, no loop per
sensor):

- the *reference*: the newest reading of any valid sensor;
- the *fresh* sensors: valid ones whose newest reading is at most ``bound_s`` older than
  the reference. A sensor beyond the bound is not combined with the others: the caller
  holds its segment and fades its body parts, as for a lost sensor;
- the *target* time: ``interpolate`` (default) the oldest newest reading of the fresh
  sensors, so every fresh sensor has readings on both sides of it (or at it) and is
  interpolated between them (no guess, at most one sample period of added latency);
  ``predict`` the reference itself, the older sensors extrapolated from their last two
  readings (no added latency, errors grow with acceleration and noise);
- per sensor the reading at the target: positions linearly, orientations by normalised
  linear interpolation in one hemisphere (readings are a few degrees apart at most).
  Two readings further apart than ``bound_s`` are never blended: the newer one is
  taken as it is;
- with ``carry`` (``interpolate`` and ``predict``), the *carried* sensors: invalid in
  this frame (a reading lost or rejected) but with a newest reading at most ``bound_s``
  older than the reference, extrapolated to the target on their recent motion (taken
  over at least as long as the extrapolation, within the bound; interpolated where they
  have readings on both sides of it), so that a short gap follows the sensor's own
  motion instead of holding it. A sensor whose last motion differs from the one before
  it by more than a body accelerates (``CARRY_ACCELERATION``,
  ``CARRY_ANGULAR_ACCELERATION``: a wrong reading, a jump) is not carried.

With JIT on, the live-mocap action's compiled usual frame
(``mocapd.actions.live_mocap._frame_kernel``) writes this aligner's history, its output
and its uniform-time state itself, as :meth:`TimeAligner.add_readings` and
``_align_uniform`` write them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocapd.numpy_direct import copyto

#: Modes of :class:`TimeAligner` (``off``: the newest readings as they are).
MODES = ("interpolate", "predict", "off")
#: Default bound: a reading older than the newest one by more than this is stale.
DEFAULT_BOUND_S = 0.1
#: Readings kept per sensor (enough for a 240 Hz sensor beside a 30 Hz one).
DEFAULT_DEPTH = 16
#: A carried sensor's last motion may differ from the one before it by at most this
#: acceleration, m/s^2 and rad/s^2: a body's own peaks (a hand starting a punch, a wrist
#: reaching 30 rad/s in 30 ms; the plausibility stage allows twice as much).
CARRY_ACCELERATION = 200.0
CARRY_ANGULAR_ACCELERATION = 1000.0
# ufunc reductions called directly: ndarray.any / all go through a Python wrapper
# that costs more than the work on a few dozen flags
_any = np.logical_or.reduce
_all = np.logical_and.reduce


@dataclass
class AlignedReadings:
    """The readings of all sensors at one time (arrays owned by the aligner: copy to keep).

    ``target_s``: the common time, seconds on the frames' clock (None: no valid
    reading). ``position`` (S, 3) (NaN where the sensor has none), ``orientation``
    (S, 4), ``fresh`` (S,) the sensors brought to the target, ``stale`` (S,) valid
    sensors left out because their newest reading is older than the bound allows,
    ``carried`` (S,) invalid sensors brought to the target on their recent motion
    (``TimeAligner.carry``).
    """

    target_s: float | None
    position: np.ndarray
    orientation: np.ndarray
    fresh: np.ndarray
    stale: np.ndarray
    #: whether any sensor is stale (``stale.any()``, kept by the aligner)
    any_stale: bool = False
    carried: np.ndarray | None = None
    #: whether any sensor is carried (``carried.any()``)
    any_carried: bool = False


class TimeAligner:
    """Reading history of ``sensors`` sensors and their alignment (module doc).

    ``carry``: invalid sensors with a reading within ``bound_s`` of the reference are
    extrapolated to the target (``AlignedReadings.carried``); off, they are left out.
    """

    def __init__(self, sensors: int, *, mode: str = "interpolate",
                 bound_s: float = DEFAULT_BOUND_S, depth: int = DEFAULT_DEPTH,
                 carry: bool = False) -> None:
        if mode not in MODES:
            raise ValueError(f"alignment mode must be one of {', '.join(MODES)}, not {mode!r}")
        if not bound_s > 0:
            raise ValueError("bound_s must be > 0")
        if depth < 2:
            raise ValueError("depth must be >= 2")
        self.mode = mode
        self.bound_s = float(bound_s)
        self.carry = bool(carry)
        n = int(sensors)
        # Oldest first along axis 1; -inf marks an empty slot. One buffer per sensor and
        # slot: the time, the position, the orientation (a shift or a new reading of
        # every sensor is one copy); ``times``, ``positions``, ``orientations`` are views.
        self._history = np.empty((n, depth, 8))
        self.times = self._history[:, :, 0]
        self.positions = self._history[:, :, 1:4]
        self.orientations = self._history[:, :, 4:]
        self.times[:] = -np.inf
        self.positions[:] = np.nan
        self.orientations[:] = 0.0
        self.orientations[..., 0] = 1.0
        self._out = AlignedReadings(None, np.full((n, 3), np.nan), np.zeros((n, 4)),
                                    np.zeros(n, dtype=bool), np.zeros(n, dtype=bool))
        self._out.orientation[:, 0] = 1.0
        self._out.carried = np.zeros(n, dtype=bool)
        self._rows = np.arange(n)
        self._all_valid = np.ones(n, dtype=bool)
        self._n = n
        # Views and buffers of the every-sensor paths (add_readings, _align_uniform).
        self._older = self._history[:, :-1]
        self._newer = self._history[:, 1:]
        self._last_time = self.times[:, -1]
        self._before_time = self.times[:, -2]
        self._last_readings = self._history[:, -1, 1:]
        self._last_q = self.orientations[:, -1]
        self._last_q_row = self._last_q[:, None, :]
        self._last_q_column = self._last_q[:, :, None]
        self._p_a = self.positions[:, -2]
        self._p_b = self.positions[:, -1]
        self._p_step = np.empty((n, 3))
        self._norm = np.empty((n, 1, 1))
        self._norm_column = self._norm.reshape(n, 1)
        # The common case, kept by add(): the last add gave every sensor a new reading
        # of one time (a device that measures all its sensors at once). Then the target
        # is that time and each sensor's reading there is its newest: align() needs no
        # search. ``_uniform_s``: that time, else None; ``_uniform_before_s``: the
        # oldest of the readings just before it (their pairs' other ends).
        self._uniform_s: float | None = None
        self._uniform_rows: np.ndarray | None = None      # bool per sensor; None: all
        self._uniform_before_s = -np.inf
        self._out_all_fresh = False

    @property
    def sensor_count(self) -> int:
        return int(self.times.shape[0])

    def clear(self) -> None:
        """Forget every reading."""
        self.times[:] = -np.inf
        self._uniform_s = None

    def add(self, rows: np.ndarray, sample_s: np.ndarray, position: np.ndarray,
            orientation: np.ndarray) -> None:
        """New readings of sensors ``rows`` measured at ``sample_s`` (seconds).

        A reading not newer than the sensor's last one replaces it (a repeated frame).
        """
        rows = np.asarray(rows, dtype=np.intp)
        if rows.size == 0:
            return
        sample_s = np.asarray(sample_s, dtype=float)
        times = self.times
        first = float(sample_s[0])
        if rows.size == len(times):
            # every sensor once (the caller's rows are distinct)
            if first > float(np.maximum.reduce(times[:, -1])) and \
                    bool(_all(np.equal(sample_s, first))):
                copyto(self._older, self._newer)        # every row shifts
                times[rows, -1] = first
                self.positions[rows, -1] = position
                self.orientations[rows, -1] = orientation
                self._uniform_s = first
                self._uniform_rows = None
                self._uniform_before_s = float(np.minimum.reduce(times[:, -2]))
                return
            if not _any(sample_s <= times[rows, -1]):
                # every sensor newer, at its own time (a device that samples its sensors
                # in turn, e.g. a Flock in group mode): every row shifts, by slices
                self._uniform_s = None
                copyto(self._older, self._newer)        # every row shifts
                times[rows, -1] = sample_s
                self.positions[rows, -1] = position
                self.orientations[rows, -1] = orientation
                return
        elif first > float(np.maximum.reduce(times[rows, -1])) and \
                bool(_all(np.equal(sample_s, first))):
            # some sensors (the others lost): the same, those rows only
            self._history[rows, :-1] = self._history[rows, 1:]
            times[rows, -1] = first
            self.positions[rows, -1] = position
            self.orientations[rows, -1] = orientation
            self._uniform_s = first
            mask = np.zeros(len(times), dtype=bool)
            mask[rows] = True
            self._uniform_rows = mask
            self._uniform_before_s = float(np.minimum.reduce(times[rows, -2]))
            return
        self._uniform_s = None
        repeat = sample_s <= self.times[rows, -1]
        shift = rows[~repeat]
        if shift.size:
            self._history[shift, :-1] = self._history[shift, 1:]
        self.times[rows, -1] = np.maximum(sample_s, self.times[rows, -1])
        self.positions[rows, -1] = position
        self.orientations[rows, -1] = orientation

    def add_readings(self, sample_s: np.ndarray, readings: np.ndarray) -> None:
        """:meth:`add` of every sensor (rows 0..S-1) at ``sample_s`` (S,) seconds, with
        ``readings`` (S, 7): the position, then the orientation."""
        times = self._last_time
        samples = sample_s.tolist()
        first = samples[0]
        if first > float(np.maximum.reduce(times)) and samples.count(first) == self._n:
            # every sensor newer, all at one time: the shift and the readings in two copies
            # (a NaN first never gets here; a NaN elsewhere is not counted equal, as in
            # np.equal)
            copyto(self._older, self._newer)
            times[:] = first
            copyto(self._last_readings, readings)
            self._uniform_s = first
            self._uniform_rows = None
            self._uniform_before_s = float(np.minimum.reduce(self._before_time))
            return
        if _all(np.greater(sample_s, times)):
            # every sensor newer, at its own time (a device that samples its sensors in
            # turn, e.g. a Flock in group mode): the shift, the times and the readings
            self._uniform_s = None
            copyto(self._older, self._newer)
            copyto(times, sample_s)
            copyto(self._last_readings, readings)
            return
        self.add(self._rows, sample_s, readings[:, :3], readings[:, 3:])

    def add_all(self, sample_s: float, position: np.ndarray, orientation: np.ndarray
                ) -> None:
        """:meth:`add` of every sensor's new reading (``position`` (S, 3),
        ``orientation`` (S, 4)), all measured at ``sample_s``."""
        times = self.times
        if not sample_s > float(np.maximum.reduce(times[:, -1])):
            self.add(self._rows, np.full(len(times), float(sample_s)), position, orientation)
            return
        copyto(self._older, self._newer)
        times[:, -1] = sample_s
        self.positions[:, -1] = position
        self.orientations[:, -1] = orientation
        self._uniform_s = float(sample_s)
        self._uniform_rows = None
        self._uniform_before_s = float(np.minimum.reduce(times[:, -2]))

    def add_all_readings(self, sample_s: float, readings: np.ndarray) -> None:
        """:meth:`add_all` with the readings as one (S, 7) array (the position, then the
        orientation): one copy, through views made once."""
        times = self._last_time
        if not sample_s > float(np.maximum.reduce(times)):
            self.add(self._rows, np.full(len(times), float(sample_s)), readings[:, :3],
                     readings[:, 3:])
            return
        copyto(self._older, self._newer)
        times[:] = sample_s
        copyto(self._last_readings, readings)
        self._uniform_s = float(sample_s)
        self._uniform_rows = None
        self._uniform_before_s = float(np.minimum.reduce(self._before_time))

    def align_all(self) -> AlignedReadings:
        """:meth:`align` with every sensor valid."""
        uniform = self._uniform_s
        if uniform is not None and self._uniform_rows is None and \
                uniform - self._uniform_before_s <= self.bound_s:
            out = self._out
            if out.any_carried:          # (none is: every sensor is valid)
                out.carried[:] = False
                out.any_carried = False
            return self._align_uniform(uniform, None)
        return self.align(self._all_valid)

    def align(self, valid: np.ndarray) -> AlignedReadings:
        """The readings of the ``valid`` sensors brought to one time (module doc)."""
        valid = np.asarray(valid, dtype=bool)
        out = self._out
        if out.any_carried:
            out.carried[:] = False
            out.any_carried = False
        out = self._align(valid)
        if self.carry and out.target_s is not None and self.mode != "off" and \
                not _all(valid):
            self._carry(valid)
        return out

    def _carry(self, valid: np.ndarray) -> None:
        """Bring the invalid sensors with a reading within the bound of the reference
        to the target on their recent motion (``carry``; after an alignment)."""
        out = self._out
        newest = self._last_time
        # (no valid sensor, or none with a reading: no reference, nothing carried)
        reference = float(np.maximum.reduce(newest, where=valid, initial=-np.inf))
        if reference == -np.inf:
            return
        rows = np.flatnonzero(~valid & (reference - newest <= self.bound_s))
        if rows.size == 0:
            return
        target = out.target_s
        assert target is not None
        times = self.times[rows]
        # the pair around the target, the last two when every reading is before it
        a = np.add.reduce(times <= target, axis=1) - 1
        np.minimum(np.maximum(a, 0, out=a), times.shape[1] - 2, out=a)
        b = a + 1
        index = np.arange(rows.size)
        t_b = times[index, b]
        # Extrapolating (the target after the newest reading): the motion over at least
        # as long as the extrapolation, but within the bound, so that an error of the
        # last readings (noise, a wrong word left) grows at most twofold.
        ahead = np.maximum(target - t_b, 0.0)
        longer = np.add.reduce(times <= (t_b - ahead)[:, None], axis=1) - 1
        np.maximum(longer, np.add.reduce(times < (t_b - self.bound_s)[:, None], axis=1),
                   out=longer)
        a = np.where(ahead > 0.0, np.minimum(longer, a), a)
        t_a = times[index, a]
        gap = t_b - t_a
        usable = (gap > 0) & (gap <= self.bound_s)
        if not _any(usable):
            return
        rows, a, b, t_a, gap = rows[usable], a[usable], b[usable], t_a[usable], gap[usable]
        p_a = self.positions[rows, a]
        p_b = self.positions[rows, b]
        q_a = self.orientations[rows, a]
        q_b = self.orientations[rows, b]
        q_b *= np.sign(np.einsum("ij,ij->i", q_a, q_b) + 1e-300)[:, None]
        # The motion extrapolated must agree with the one before it (the pair as long,
        # just before): else a wrong reading (one the checks let through) or a jump
        # would be carried on, so the sensor is left out (held) instead.
        ahead = ahead[usable]
        a0 = np.maximum(2 * a - b, 0)
        t_a0 = self.times[rows, a0]
        gap0 = t_a - t_a0
        check = (ahead > 0.0) & (gap0 > 0) & (gap0 <= self.bound_s)
        if _any(check):
            q_a0 = self.orientations[rows, a0]
            q_a0 *= np.sign(np.einsum("ij,ij->i", q_a, q_a0) + 1e-300)[:, None]
            span = 0.5 * (gap + gap0)
            turn = (q_b - q_a) / gap[:, None] - (q_a - q_a0) / gap0[:, None]
            # (|dq/dt| is half the turn rate)
            spin = 2.0 * np.sqrt(np.einsum("ij,ij->i", turn, turn)) / span
            move = (p_b - p_a) / gap[:, None] - (p_a - self.positions[rows, a0]) / \
                gap0[:, None]
            accel = np.sqrt(np.einsum("ij,ij->i", move, move)) / span   # (NaN: passes)
            keep = ~(check & ((spin > CARRY_ANGULAR_ACCELERATION) |
                              (accel > CARRY_ACCELERATION)))
            if not _all(keep):
                if not _any(keep):
                    return
                rows, t_a, gap = rows[keep], t_a[keep], gap[keep]
                p_a, p_b, q_a, q_b = p_a[keep], p_b[keep], q_a[keep], q_b[keep]
        frac = np.maximum((target - t_a) / gap, 0.0)[:, None]   # beyond 1: extrapolated
        out.position[rows] = p_a + frac * (p_b - p_a)
        q = q_a + frac * (q_b - q_a)
        q /= np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
        out.orientation[rows] = q
        out.carried[rows] = True
        out.any_carried = True

    def _align(self, valid: np.ndarray) -> AlignedReadings:
        """align() before carrying."""
        out = self._out
        uniform = self._uniform_s
        if uniform is not None and uniform - self._uniform_before_s <= self.bound_s:
            if _all(valid):
                if self._uniform_rows is None:
                    return self._align_uniform(uniform, None)
            elif self._uniform_rows is None or not _any(valid > self._uniform_rows):
                return self._align_uniform(uniform, valid)
        self._out_all_fresh = False
        times = self.times
        newest = times[:, -1]
        has = valid & (newest > -np.inf)
        copyto(out.position, self.positions[:, -1])
        copyto(out.orientation, self.orientations[:, -1])
        if not _any(has):
            out.target_s = None
            out.fresh[:] = False
            out.stale[:] = False
            out.any_stale = False
            return out
        reference = float(newest[has].max())
        fresh = has & (reference - newest <= self.bound_s)
        out.fresh[:] = fresh
        np.logical_and(has, ~fresh, out=out.stale)
        out.any_stale = bool(_any(out.stale))
        if self.mode == "off":
            out.target_s = reference
            return out
        target = reference if self.mode == "predict" else float(newest[fresh].min())
        out.target_s = target
        depth = times.shape[1]
        # The pair around the target: the last reading at or before it and the next one
        # (the last two when every reading is before it: extrapolation).
        # (np.add.reduce and maximum/minimum: np.count_nonzero's and np.clip's Python
        # wrappers cost more than the work on a dozen rows)
        a = np.add.reduce(times <= target, axis=1) - 1
        np.minimum(np.maximum(a, 0, out=a), depth - 2, out=a)
        b = a + 1
        rows = self._rows
        t_a = times[rows, a]
        gap = times[rows, b] - t_a
        usable = fresh & (gap > 0) & (gap <= self.bound_s)  # t_a finite: gap is not
        if _all(usable):
            u: slice | np.ndarray = slice(None)
            frac = (target - t_a) / gap
        elif _any(usable):
            u = np.flatnonzero(usable)
            frac = (target - t_a[u]) / gap[u]
        else:
            return out
        frac = np.maximum(frac, 0.0)
        if self.mode == "interpolate":
            np.minimum(frac, 1.0, out=frac)
        frac = frac[:, None]
        ua, ub = a[u], b[u]
        ru = rows[u]
        p_a = self.positions[ru, ua]
        out.position[u] = p_a + frac * (self.positions[ru, ub] - p_a)
        q_a = self.orientations[ru, ua]
        q_b = self.orientations[ru, ub]
        q_b *= np.sign(np.einsum("ij,ij->i", q_a, q_b) + 1e-300)[:, None]
        q = q_a + frac * (q_b - q_a)
        q /= np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
        out.orientation[u] = q
        return out

    def _align_uniform(self, target: float, valid: np.ndarray | None) -> AlignedReadings:
        """align() when the last add gave every valid sensor (``valid``; None: all) a
        new reading of ``target``, less than the bound after the reading before it.

        The valid sensors are fresh, none is stale, the target is ``target`` in every
        mode, and each valid sensor's pair is its last two readings with the target at
        the newer one: the newest reading, the orientation normalised (``align``
        interpolates there with a fraction of 1: the same to rounding, and the same
        rotation whatever the quaternion's sign; ``off`` takes it as it is). The others
        keep their newest reading as it is.
        """
        out = self._out
        out.target_s = target
        out.any_stale = False
        if valid is None:
            if not self._out_all_fresh:
                out.fresh[:] = True
                out.stale[:] = False
                self._out_all_fresh = True
        else:
            copyto(out.fresh, valid)
            out.stale[:] = False
            self._out_all_fresh = False
        q = self._last_q
        if self.mode == "off":        # the newest readings as they are
            copyto(out.position, self._p_b)
            copyto(out.orientation, q)
            return out
        # p_a + 1 (p_b - p_a), as interpolated (NaN where either lacks a position)
        p_a, p_b = self._p_a, self._p_b
        step = np.subtract(p_b, p_a, out=self._p_step)
        if valid is None:
            np.add(p_a, step, out=out.position)
        else:
            copyto(out.position, p_b)
            copyto(out.position, p_a + step, where=valid[:, None])
        # |q| per sensor: (1, 4) @ (4, 1) products, into a buffer
        norm = np.matmul(self._last_q_row, self._last_q_column, out=self._norm)
        np.sqrt(norm, out=norm)
        norm = self._norm_column
        if valid is None:
            np.divide(q, norm, out=out.orientation)
        else:     # (an invalid reading may be all zeros: no division by zero)
            unit = np.divide(q, np.maximum(norm, 1e-300))
            copyto(out.orientation, q)
            copyto(out.orientation, unit, where=valid[:, None])
        return out
