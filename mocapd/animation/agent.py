"""The agent: a skeleton, its actions and the meta-controller that mixes them (paper 3.2-3.4).

Each frame, :meth:`Agent.update` executes the running actions (each writes its own
scope), resolves their weights by priority (:func:`mocapd.animation.blending.mix_weights`), blends
the DOF with Equation 1 and the location with :func:`mocapd.animation.gm_blending.blend_gm`, runs
the corrections (an ordered list of :class:`Correction`, empty by default), and updates
the forward kinematics. Only the agent writes postures; actions read them through a
read-only :class:`~mocapd.animation.action.PostureView`.

With JIT on (:mod:`mocapd.jit`; ``MOCAPD_JIT=0`` turns it off) a frame whose blended
actions share one priority level ends in one compiled call (``_frame_kernel``: Equation 1
as one weighted sum, the remainder, the added actions, the limits, the actions' view and,
in :meth:`Agent.update` without corrections, the default state's forward kinematics),
with the numpy path's results to the bit. The usual frame of the daemon (one action,
the sole mover at full weight, nothing added, no corrections) is one compiled call
from where the action's values are (``_sole_frame_kernel``: their gather and
finiteness test too), its arrays taken from blocks made for many frames at once.

Commands (start, stop, modify) take effect at the next :meth:`Agent.update`: that frame
is the first of the transition and, for a start, the action's time origin.

Conflicts (3.3): on start, the action's body parts are intersected with those held by
the other running actions (starting or active, blended mode). By default an
intersection refuses the start (:class:`~mocapd.animation.action.ActionConflictError`); with a
priority higher than every holder's the action takes the parts over with a transition,
and the holders regain them when it ends. Stopping and added-mode actions hold nothing.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from itertools import chain
from operator import attrgetter, is_not
from typing import Any

import numpy as np

from mocapd import jit
from mocapd.animation import plugins
from mocapd.animation.action import (
    ADDED,
    Action,
    ActionConflictError,
    ActionParameterError,
    ActionStateError,
    PostureView,
)
from mocapd.animation.blending import (
    blend_values,
    mix_weights,
    one_level_values_held,
    one_level_weights,
    priority_levels,
)
from mocapd.animation.correction import Correction
from mocapd.animation.gm_blending import blend_gm
from mocapd.animation.kinematics import (
    LEVELS_MIN_BATCH,
    KinematicState,
    affine_fk,
    update_states,
)
from mocapd.animation.location import DEFAULT as DEFAULT_LOCATION
from mocapd.animation.motion_flow import MotionFlow
from mocapd.animation.skeleton import Posture, Skeleton
from mocapd.animation.weights import WeightTrajectory
from mocapd.faults import FaultCounter
from mocapd.numpy_direct import clip as _clip
from mocapd.numpy_direct import concatenate as _concatenate
from mocapd.numpy_direct import copyto as _copyto
from mocapd.numpy_direct import vdot as _vdot  # (the finiteness test: no FP warning)

log = logging.getLogger(__name__)

_max = np.maximum.reduce  # ndarray.max likewise

# The GM rotation is a product of rotations: round-off drift away from orthonormal
# grows by ~1e-16 per frame, so one Newton step every so many frames is plenty.
_RENORMALISE_EVERY = 64

# Per-frame reads of every action as C calls (map over a list), not comprehensions.
_VALUES = attrgetter("scope.values")
#: what a blend layout depends on besides the actions themselves
_LAYOUT_KEY = attrgetter("priority", "scope", "scope.trajectory")
_GENERATION = attrgetter("generation")
_WEIGHT_ARRAYS = attrgetter("current", "presence")
_EFFECTIVE = attrgetter("scope.effective")
_NO_INDEX = np.zeros(0, dtype=np.intp)
_NO_WEIGHTS = np.zeros(0)
_NO_ROWS = np.zeros((0, 0, 0))


class _NoScope:
    """Stands in for the second added action of a usual frame that has only one: no
    values, no weights."""

    values = effective = _NO_WEIGHTS


_NO_SCOPE = _NoScope()
#: the frame kernel's arguments of a frame without its forward kinematics
_NO_FK = (_NO_INDEX, 0, _NO_INDEX, _NO_ROWS, _NO_ROWS)
#: frames of arrays allocated at once for the usual frame (_Offsets.fresh_rows)
_FRESH_ROWS = 32
#: :func:`_sole_frame_kernel`'s bound on a posture's sum of squares: the posture
#: encoder's (``protocol.posture_encoder._SQUARES_MAX``, 1e76) less a margin far above
#: the rounding of any order of summation, so a posture below it passes that test
SQUARES_BELOW = 1e76 * (1.0 - 1e-6)


# One signature, compiled (or loaded) when an agent is built (mocapd.jit): the agent's
# own contiguous float64 / intp vectors, the location any matrix, the kinematic state's
# preallocated node-minor arrays.
@jit.njit("boolean(float64[::1], float64[::1], intp[::1], float64[::1], intp[::1],"
          " float64[::1], intp, float64[:, ::1], float64[::1], float64[::1], boolean,"
          " Array(float64, 2, 'A', readonly=True), float64[:, ::1], intp[::1], intp,"
          " intp[::1], float64[:, :, ::1], float64[:, :, ::1])")
def _frame_kernel(gathered: np.ndarray, weights: np.ndarray, cols: np.ndarray,
                  held: np.ndarray, added_dof: np.ndarray, added_weights: np.ndarray,
                  added_start: int, limits: np.ndarray, out: np.ndarray, view: np.ndarray,
                  write_view: bool, gm: np.ndarray, gm_out: np.ndarray, fk_index: np.ndarray,
                  gm_node: int, parents: np.ndarray, rows: np.ndarray,
                  globals_: np.ndarray) -> bool:
    """The rest of a one-level frame once its weights are known, and its forward
    kinematics, in one compiled call; whether it ran the forward kinematics.

    What :class:`Agent`'s numpy path does in several array operations, to the bit (the
    same products and sums in the same order, none contracted into a fused multiply-add):
    ``one_level_values_held(weights, cols, gathered, n)`` into ``out``;
    ``held[d] = out[d]`` where DOF ``d`` was fully driven (its free share, the weight of
    its held entry, among the last ``n`` of ``weights``, is 0); each added action's
    ``effective * values`` onto its DOF (``added_dof``, ``added_weights``, the values
    from ``gathered[added_start:]``), one action after the other; numpy's ``clip`` to
    ``limits`` (rows lower, upper: ``max`` then ``min``, a NaN kept as its comparisons
    keep it); the location ``gm`` copied into ``gm_out``; with ``write_view``, ``out``
    then ``gm`` (flat) into ``view``, the actions' view of the posture.

    Then, given ``parents`` (not empty) and an affine ``gm_out`` (last row exactly
    (0, 0, 0, 1)), the forward kinematics of ``(out, gm_out)`` into a
    :class:`KinematicState`'s arrays (``fk_index`` its plan's ``affine_index``,
    ``rows`` its locals, ``globals_`` its first work array): the statements of
    :func:`mocapd.animation.kinematics._affine_update_kernel`, so its results to the bit.
    """
    return _finish(gathered, weights, cols, held, added_dof, added_weights, added_start,
                   limits, out, view, write_view, gm, gm_out, fk_index, gm_node, parents,
                   rows, globals_)


# The helper of both frame kernels (no signature: compiled into each for its types).
@jit.njit()
def _finish(gathered: np.ndarray, weights: np.ndarray, cols: np.ndarray, held: np.ndarray,
            added_dof: np.ndarray, added_weights: np.ndarray, added_start: int,
            limits: np.ndarray, out: np.ndarray, view: np.ndarray, write_view: bool,
            gm: np.ndarray, gm_out: np.ndarray, fk_index: np.ndarray, gm_node: int,
            parents: np.ndarray, rows: np.ndarray, globals_: np.ndarray) -> bool:
    """:func:`_frame_kernel`'s statements (its arguments, its answer)."""
    n = out.shape[0]
    m = cols.shape[0]
    for d in range(n):
        out[d] = 0.0
    for i in range(m):
        out[cols[i]] += weights[i] * gathered[i]
    first_held = m - n
    for d in range(n):
        if weights[first_held + d] == 0.0:
            held[d] = out[d]
    for k in range(added_dof.shape[0]):
        out[added_dof[k]] += added_weights[k] * gathered[added_start + k]
    for d in range(n):
        x = out[d]
        if x == x:  # numpy's clip: NaN stays, else max(x, lower) then min(., upper)
            lo = limits[0, d]
            x = x if x > lo else lo
            if x == x:
                hi = limits[1, d]
                x = x if x < hi else hi
        out[d] = x
        if write_view:
            view[d] = x
    for r in range(4):
        for c in range(4):
            g = gm[r, c]
            gm_out[r, c] = g
            if write_view:
                view[n + 4 * r + c] = g
    if parents.shape[0] == 0 or not (gm_out[3, 0] == 0.0 and gm_out[3, 1] == 0.0
                                     and gm_out[3, 2] == 0.0 and gm_out[3, 3] == 1.0):
        return False
    affine_fk(out, gm_out, fk_index, gm_node, parents, rows, globals_)
    return True


_ANY_F8 = "Array(float64, 1, 'A', readonly=True)"


@jit.njit(f"intp({_ANY_F8}, float64[::1], Array(float64, 2, 'A', readonly=True),"
          f" {_ANY_F8}, {_ANY_F8}, {_ANY_F8}, {_ANY_F8}, intp[::1], float64[::1],"
          " float64[::1], float64[::1], intp[::1], float64[:, ::1], float64[::1],"
          " float64[::1], float64[:, ::1], intp[::1], intp, intp[::1], float64[:, :, ::1],"
          " float64[:, :, ::1], float64[:, ::1])")
def _sole_frame_kernel(values: np.ndarray, held: np.ndarray, gm: np.ndarray,
                       added_a: np.ndarray, effective_a: np.ndarray, added_b: np.ndarray,
                       effective_b: np.ndarray, added_dof: np.ndarray,
                       added_weights: np.ndarray, gathered: np.ndarray,
                       weights: np.ndarray, cols: np.ndarray, limits: np.ndarray,
                       out: np.ndarray, view: np.ndarray, gm_out: np.ndarray,
                       fk_index: np.ndarray, gm_node: int, parents: np.ndarray,
                       rows: np.ndarray, globals_: np.ndarray, joints: np.ndarray) -> int:
    """:class:`Agent`'s usual frame (one blended action, the sole mover, at most two
    added actions, no corrections) from where its inputs are: -1 (nothing written) if
    ``values``, ``held``, ``gm`` or an added action's values are not finite, -2 if the
    lengths do not match, else :func:`_frame_kernel`'s answer (1: the forward kinematics
    ran, else 0) plus 2 if the posture passes the posture encoder's bound
    (:data:`SQUARES_BELOW`).

    The added actions: ``added_a`` then ``added_b`` (empty when fewer), each with its
    effective weights (``effective_a``, ``effective_b``, their lengths); ``added_dof``
    their DOF one after the other, ``added_weights`` where their weights are copied in
    that order (what the agent's ``_added_weights`` makes).

    With the forward kinematics, the first ``joints.shape[0]`` nodes' positions (the
    globals' translations, what :meth:`KinematicState.joint_positions` gives) are
    copied into ``joints``. The bound: the sum of the squares of the DOF ``out`` and,
    with the forward kinematics, of ``joints``, below :data:`SQUARES_BELOW` (so not
    for a NaN or an infinity): then the encoder's own test on those arrays passes too.

    First what the agent's Python frame does before :func:`_frame_kernel`: the gather
    (``values``, ``held``, ``gm`` row by row, the added values, one after the other into
    ``gathered``) and its finiteness test (every value, where that frame tests their
    sum: the same frames pass, but for a sum that overflows, which the agent's search
    then finds finite). Then the statements of :func:`_frame_kernel` on ``gathered``
    with those added actions, the location ``gm`` (its copy in ``gathered`` has the same
    bits) and the view written, so its results to the bit.
    """
    k = values.shape[0]
    n = out.shape[0]
    la = added_a.shape[0]
    lb = added_b.shape[0]
    start = k + n + 16
    if (gathered.shape[0] != start + la + lb or held.shape[0] != n
            or cols.shape[0] != k + n or effective_a.shape[0] != la
            or effective_b.shape[0] != lb or added_dof.shape[0] != la + lb
            or added_weights.shape[0] != la + lb):
        return -2
    for i in range(k):
        x = values[i]
        if x - x != 0.0:  # NaN or infinity (x - x is NaN)
            return -1
    for d in range(n):
        x = held[d]
        if x - x != 0.0:
            return -1
    for r in range(4):
        for c in range(4):
            x = gm[r, c]
            if x - x != 0.0:
                return -1
    for i in range(la):
        x = added_a[i]
        if x - x != 0.0:
            return -1
    for i in range(lb):
        x = added_b[i]
        if x - x != 0.0:
            return -1
    for i in range(k):
        gathered[i] = values[i]
    for d in range(n):
        gathered[k + d] = held[d]
    for r in range(4):
        for c in range(4):
            gathered[k + n + 4 * r + c] = gm[r, c]
    for i in range(la):
        gathered[start + i] = added_a[i]
        added_weights[i] = effective_a[i]
    for i in range(lb):
        gathered[start + la + i] = added_b[i]
        added_weights[la + i] = effective_b[i]
    ran = _finish(gathered, weights, cols, held, added_dof, added_weights, start, limits,
                  out, view, True, gm, gm_out, fk_index, gm_node, parents, rows, globals_)
    squares = 0.0
    for d in range(n):
        x = out[d]
        squares += x * x
    if not ran:
        return 2 if squares < SQUARES_BELOW else 0
    for i in range(joints.shape[0]):
        for r in range(3):
            x = globals_[r, 3, i]
            joints[i, r] = x
            squares += x * x
    return 3 if squares < SQUARES_BELOW else 1


def _identity_selection(weights: np.ndarray, cols: np.ndarray, n: int) -> np.ndarray | None:
    """Where the weighted sum of Equation 1 only selects: for each of the ``n`` DOF, the
    one entry of weight 1 (the others weigh 0), else None.

    Then ``np.bincount(cols, weights * gathered, n)`` is ``gathered[selection] + 0.0``
    to the bit, for finite ``gathered``: ``1 * x`` is ``x``, each ``0 * y`` a signed
    zero, and a sum that starts at +0 is unchanged by zeros but for a -0 (made +0, as
    ``x + 0.0`` does).
    """
    one = weights == 1.0
    if not (one | (weights == 0.0)).all():
        return None
    chosen = cols[one]
    if not (np.bincount(chosen, minlength=n) == 1).all():
        return None
    selection = np.empty(n, dtype=np.intp)
    selection[chosen] = np.flatnonzero(one)
    return selection


class _Layout:
    """Where each blended scope goes, in the scopes' concatenated vectors and in the
    dense (actions x slots) matrices (used when there are several priority levels).

    Row and column index arrays for one gather/scatter of all scopes at once, each
    scope's start in the concatenated vector, and what stays the same while the set of
    blended actions does not change: the dense buffers (only the scopes' own entries are
    written each frame, the rest stay zero), the priority levels, the location movers.
    Slot ``n_dof`` is the location.
    """

    def __init__(self, key: list, blended: list[Action], n: int) -> None:
        #: the blended actions and, per action, what :data:`_LAYOUT_KEY` reads
        self.blended = list(blended)
        self.key = key
        self.priority = np.array([a.priority for a in blended], dtype=int)
        self.levels = priority_levels(self.priority)
        #: some blended action, all of one priority level (the vector form of Equation 1)
        self.one_level = bool(blended) and len(self.levels) == 1
        self.movers = [i for i, a in enumerate(blended) if a.scope.drives_location]
        self.sole_mover = len(self.movers) == 1
        self.mover_cols = np.array(self.movers, dtype=np.intp)
        self.tracks = [blended[i].location_track for i in self.movers]
        own_cols = [np.append(a.scope.dof, n) if a.scope.drives_location else a.scope.dof
                    for a in blended]
        self.own_rows, self.own_cols, self.own_starts = self._indices(own_cols)
        self.value_rows, self.value_cols, _ = self._indices([a.scope.dof for a in blended])
        #: the blended actions' weight trajectories (set by the agent), and whether
        #: their ``generation`` counts every change of what they hand out (all of them
        #: say so: :attr:`WeightTrajectory.counts_changes`)
        self.trajectories: list = []
        self.counted = False
        #: the slots of the blended values then of the held DOF (one weighted sum)
        self.held_cols = np.concatenate((self.value_cols, np.arange(n, dtype=np.intp)))
        self.own = np.zeros((len(blended), n + 1))
        self.presence = np.zeros((len(blended), n + 1))
        self.values = np.zeros((len(blended), n))
        # Positions in the concatenated own vector of the DOF entries and of the movers'
        # location entries (the last of each mover's span).
        value_pos = [np.arange(start, start + a.scope.size)
                     for a, start in zip(blended, self.own_starts, strict=True)]
        self.value_pos = np.concatenate(value_pos).astype(np.intp) if blended else (
            np.zeros(0, dtype=np.intp))
        self.location_pos = np.array([self.own_starts[i] + blended[i].scope.size
                                      for i in self.movers], dtype=np.intp)
        #: the one-level weights while the trajectories' generations stay the same:
        #: (those generations, location weights, all driven, driven DOF, weights of the
        #: value and held entries, free share of the location, the identity selection
        #: of those weights or None, whether one mover has the whole location)
        self.weights: tuple | None = None
        # (scope, start, end, drives location) of each blended action, for the write-back
        self.spans = [(a.scope, start, start + a.scope.size, a.scope.drives_location)
                      for a, start in zip(blended, self.own_starts, strict=True)]

    @staticmethod
    def _indices(cols: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, list[int]]:
        sizes = [len(c) for c in cols]
        rows = np.repeat(np.arange(len(cols)), sizes)
        flat = np.concatenate(cols).astype(np.intp) if cols else np.zeros(0, dtype=np.intp)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int).tolist() if cols else []
        return rows, flat, starts


class _Offsets:
    """Where each action's output lies in a frame's gathered vector (see
    :meth:`Agent._gather`), for one list of blended and one of added actions."""

    __slots__ = ("added", "added_dof", "added_index", "added_max", "added_scopes",
                 "added_size", "added_spans", "added_start", "added_weights", "blended",
                 "generations", "gm_end", "gm_start", "movers", "rows", "sole", "spans",
                 "value_size")

    def __init__(self, blended: list[Action], added: list[Action], n: int) -> None:
        self.blended = blended
        self.added = added
        #: (action, start, end) of each action's DOF values, blended then added
        self.spans: list[tuple[Action, int, int]] = []
        at = 0
        for a in blended:
            self.spans.append((a, at, at + a.scope.size))
            at += a.scope.size
        self.value_size = at
        self.movers = [a for a in blended if a.scope.drives_location]
        self.gm_start = at + n
        self.gm_end = self.gm_start + 16 * len(self.movers)
        at = self.added_start = self.gm_end
        for a in added:
            self.spans.append((a, at, at + a.scope.size))
            at += a.scope.size
        self.added_spans = self.spans[len(blended):]
        self.added_size = at - self.added_start
        #: the added actions' DOF one after the other (for the compiled frame)
        self.added_dof = (np.concatenate([a.scope.dof for a in added]).astype(np.intp)
                          if added else _NO_INDEX)
        #: per added action, the generation of the weights last written into its
        #: scope's effective weights (None: not written, or not counted)
        self.generations: list[int | None] = [None] * len(added)
        #: per added action, the largest of those weights (None: not known), the scope
        #: they were written into, and the action's place in :attr:`added`
        self.added_max: list[float | None] = [None] * len(added)
        self.added_scopes = [a.scope for a in added]
        self.added_index = {a: i for i, a in enumerate(added)}
        #: the usual frame's copy of the added actions' weights (its kernel writes it)
        self.added_weights = np.empty(self.added_size)
        #: the one blended action when it is also the sole mover and at most two are
        #: added (the daemon's usual frame: :func:`_sole_frame_kernel`), else None
        self.sole = (blended[0] if len(blended) == 1 and self.movers and len(added) <= 2
                     else None)
        #: that frame's fresh arrays, prepared by :meth:`fresh_rows` (see there)
        self.rows: list[tuple[np.ndarray, ...]] = []

    def fresh_rows(self, n: int, n_joints: int = 0) -> list[tuple[Any, ...]]:
        """:attr:`rows` refilled: per frame to come, the arrays of :attr:`sole`'s frame
        as (gathered vector, its values, its location (4, 4), DOF out, location out,
        joint positions out (``n_joints``, 3), the added actions' values (a tuple)).

        Each frame takes one row, never handed out again, so everything the frames keep
        (the posture, the action's last good values, the held location: views of the
        gathered vector, which nobody writes) stays as it was, as with arrays made per
        frame; one allocation serves :data:`_FRESH_ROWS` frames.
        """
        k = self.value_size
        width = k + n + 16 + self.added_size
        end = width + n + 16
        block = np.empty((_FRESH_ROWS, end + 3 * n_joints))
        # (rows, 4, 4) views of the locations: each row's (4, 4) without a reshape
        gms = block[:, k + n:k + n + 16].reshape(_FRESH_ROWS, 4, 4)
        gms_out = block[:, width + n:end].reshape(_FRESH_ROWS, 4, 4)
        joints = block[:, end:].reshape(_FRESH_ROWS, n_joints, 3)
        added = [block[:, start:stop] for _, start, stop in self.added_spans]
        added_rows = list(zip(*added, strict=True)) if added else [()] * _FRESH_ROWS
        rows = self.rows = list(zip(block[:, :width], block[:, :k], gms,
                                    block[:, width:width + n], gms_out, joints, added_rows,
                                    strict=True))
        return rows


class Agent:
    """An articulated (or rigid) object animated by its own actions.

    ``kinematics`` builds the forward-kinematics state from the skeleton (default
    :class:`mocapd.animation.kinematics.KinematicState`).
    """

    def __init__(
        self,
        name: str,
        skeleton: Skeleton,
        kinematics: Callable[[Skeleton], Any] | None = None,
    ) -> None:
        if kinematics is None:
            kinematics = KinematicState
        self.name = name
        self.skeleton = skeleton
        self.actions: dict[str, Action] = {}  # creation order = fixed GM product order
        self.corrections: list[Correction] = []
        self.faults = FaultCounter(f"agent {name}", logger=log)
        self.time: float | None = None
        self.frames = 0
        self._n_dof = skeleton.n_dof
        self._layout: _Layout | None = None
        self._offsets: _Offsets | None = None
        rest = skeleton.rest_posture()
        self.posture = rest.copy()
        # The blending state: per DOF (and the location), the blended value of the last
        # frame at which actions drove it fully, before added-mode contributions and
        # corrections. The share of a fade from or to nothing keeps it (Equation 1's
        # remainder), so a fade takes the time asked for at any frame rate.
        self._held_dof = np.array(rest.dof, dtype=float)
        self._held_gm = np.array(rest.gm, dtype=float)
        #: last frame's blended location (what the location modes adjust against)
        self._blend_gm = np.array(rest.gm, dtype=float)
        # What actions see: the last published posture, read-only (one vector: the DOF
        # then the GM, which the frame kernel writes).
        self._view = np.concatenate((np.asarray(rest.dof, dtype=float).reshape(-1),
                                     np.asarray(rest.gm, dtype=float).reshape(16)))
        self._view_dof = self._view[: self._n_dof]
        self._view_gm = self._view[self._n_dof:].reshape(4, 4)
        self.view = PostureView(self._view_dof, self._view_gm)
        #: the DOF limits, rows lower and upper
        self._limits = np.array(np.asarray(skeleton.dof_limits, dtype=float).T, order="C")
        self._lower = self._limits[0]
        self._upper = self._limits[1]
        self.kinematics = kinematics(skeleton)
        self.kinematics.update(self.posture.dof, self.posture.gm)
        # The default state takes the posture's arrays without copying them (the posture
        # must not be modified), while it is the agent's and no correction made them.
        self._owned_kinematics = (self.kinematics if type(self.kinematics) is KinematicState
                                  else None)
        # The compiled rest of a one-level frame and its forward kinematics (mocapd.jit;
        # None: the numpy path), and that kinematics' arguments (the default state's
        # compiled affine path only; else it updates itself).
        self._finish = _frame_kernel.compiled()
        #: the usual frame's kernel (:func:`_sole_frame_kernel`), with the frame kernel
        self._sole_kernel = _sole_frame_kernel.compiled() if self._finish is not None else None
        #: (frame, action, scope, its effective weight) of the last usual frame's sole
        #: action (what :meth:`effective_weights` reports for it while the frame is the last)
        self._sole_weight: tuple | None = None
        #: the other compiled frames' fresh (DOF, location) arrays (:meth:`_fresh_outputs`)
        self._outputs: list[tuple[np.ndarray, np.ndarray]] = []
        self._fk = _NO_FK
        #: the joint positions the usual frame's kernel copies with its forward
        #: kinematics (the state's nodes, if its kinematics computes them all)
        self._n_joints = 0
        state = self._owned_kinematics
        if self._finish is not None and state is not None and state._kernel is not None:
            self._fk = (state._plan.affine_index, state._gm_node, state._parents,
                        state._rows, state._work[0])
            if state._parents.shape[0] >= state._plan.n_nodes:
                self._n_joints = state._plan.n_nodes
        #: whether the last frame ran the forward kinematics too
        self._fk_done = False
        #: that frame's joint positions, if its kernel copied them (for the state)
        self._frame_joints: np.ndarray | None = None
        #: (frame, DOF, joint positions or None) of the last usual frame whose posture
        #: the kernel found below the encoder's bound (:data:`SQUARES_BELOW`): what the
        #: daemon tells the encoder for those very arrays of that frame, else None
        self.checked_posture: tuple[int, np.ndarray, np.ndarray | None] | None = None
        self._plain_frame = type(self)._frame is Agent._frame

    # -- actions -------------------------------------------------------------------------

    def add_action(self, action: Action) -> Action:
        """Hold ``action`` (made for this agent's skeleton) under its name."""
        if action.name in self.actions:
            raise ActionParameterError(f"agent '{self.name}' already has an action '{action.name}'")
        if action.skeleton is not self.skeleton:
            raise ActionParameterError(
                f"action '{action.name}' was made for another skeleton than agent '{self.name}'s"
            )
        action.bind(self.view)
        self.actions[action.name] = action
        return action

    def create_action(self, kind: str, name: str | None = None, **params: Any) -> Action:
        """Instantiate an action of plugin ``kind`` and add it (name defaults to the kind)."""
        if name is None:
            name, n = kind, 2
            while name in self.actions:
                name, n = f"{kind}-{n}", n + 1
        if name in self.actions:
            raise ActionParameterError(f"agent '{self.name}' already has an action '{name}'")
        return self.add_action(plugins.create_action(kind, name, self.skeleton, **params))

    def remove_action(self, name: str) -> None:
        """Forget an action that is not running."""
        action = self.action(name)
        if action.running:
            raise ActionStateError(f"action '{name}' is {action.state.value}; stop it first")
        del self.actions[name]

    def action(self, name: str) -> Action:
        """The action called ``name``; a clear error lists the known ones."""
        try:
            return self.actions[name]
        except (KeyError, TypeError):  # TypeError: an unhashable name from a client
            known = ", ".join(self.actions) or "none"
            raise ActionParameterError(
                f"agent '{self.name}' has no action '{name}' (actions: {known})"
            ) from None

    def active_actions(self) -> list[str]:
        """Names of the running actions (starting, active or stopping), in creation order."""
        return [a.name for a in self.actions.values() if a.running]

    # -- commands ------------------------------------------------------------------------

    def conflicts(self, action: Action, priority: int) -> tuple[dict[str, set[str]], bool]:
        """Parts of ``action`` held by others: ``({holder: parts}, takeover allowed)``."""
        held: dict[str, set[str]] = {}
        allowed = True
        wanted = action.conflict_parts
        for other in self.actions.values():
            if other is action or not other.holds_parts:
                continue
            common = wanted & other.conflict_parts
            if common:
                held[other.name] = set(common)
                if priority <= other.priority:
                    allowed = False
        return held, allowed

    def start(
        self,
        name: str,
        weight: float = 1.0,
        duration: float = 0.5,
        priority: int = 0,
        mode: str | None = None,
        t: float | None = None,
        location: str | None = None,
        root: str | None = None,
    ) -> None:
        """Start action ``name``, checking body-part conflicts (see the module doc).

        ``t``: when the start takes effect (the agent's clock, not before its last
        frame); ``None``: at the next frame. ``location``: the location mode of an
        action that drives the location (:mod:`mocapd.animation.location`). ``root``:
        the motion-flow root the action asks for (:mod:`mocapd.animation.motion_flow`;
        the agent adds that correction first in its list when it has none).
        """
        action = self.action(name)
        _, _, priority, effective_mode = action.check_start(weight, duration, priority, mode,
                                                            location, root)
        if effective_mode != ADDED:
            held, allowed = self.conflicts(action, priority)
            if held and not allowed:
                parts = set().union(*held.values())
                err = ActionConflictError(name, parts, held)
                self.faults.count("start_refused", str(err))
                raise err
            if held:
                log.info("agent %s: action %s (priority %d) takes over %s", self.name, name,
                         priority, {h: sorted(p) for h, p in held.items()})
        if root is not None and not any(isinstance(c, MotionFlow) for c in self.corrections):
            self.corrections.insert(0, MotionFlow(self.skeleton))
        action.start(weight=weight, duration=duration, priority=priority, mode=mode,
                     t=self._command_time(t), location=location, root=root)

    def stop(self, name: str, duration: float = 0.5, t: float | None = None) -> None:
        """Stop action ``name`` with a fade-out of ``duration`` seconds (from ``t``)."""
        self.action(name).stop(duration=duration, t=self._command_time(t))

    def modify(self, name: str, weight: float | None = None, duration: float | None = None,
               t: float | None = None, **params: Any) -> None:
        """Change the weight (with a transition from ``t``) and/or parameters of action
        ``name``."""
        self.action(name).modify(weight=weight, duration=duration, t=self._command_time(t),
                                 **params)

    def _command_time(self, t: float | None) -> float | None:
        """A command's time: not before the last frame (a transition cannot start in the
        past of what was already computed). The agent is first evaluated at that time
        (a posture not published by anyone), so that the transition starts from the
        posture of that moment, whatever the frame rate."""
        if t is None:
            return None
        t = float(t)
        if not math.isfinite(t):
            raise ActionParameterError(f"command time must be finite, got {t!r}")
        if self.time is None or t > self.time:
            self.update(t)
        return max(t, self.time)

    # -- the frame -----------------------------------------------------------------------

    def _failed(self, action: Action, t: float, exc: Exception, blended: list[Action],
                added: list[Action], held: list[Action]) -> None:
        """An action whose ``advance`` raised ``exc``: counted and stopped; while it fades
        out (on its last good values, from now) it is one of ``held`` and of ``added`` or
        ``blended``."""
        self.faults.count("action_failed", f"{action.name}: {exc!r}; action stopped")
        log.debug("action %s failed", action.name, exc_info=True)
        action.abort(t)
        if action.running:
            (added if action.mode == ADDED else blended).append(action)
            held.append(action)

    def _drop_non_finite(self, actions: list[Action]) -> list[Action]:
        """Actions whose output is not finite: their last finite DOF values stand in for
        this frame (no spike where others share the DOF), or, with none yet, they are
        left out of it. Counted either way."""
        kept = []
        for action in actions:
            scope = action.scope
            dof_ok = bool(np.isfinite(scope.values).all())
            gm_ok = not scope.drives_location or bool(np.isfinite(scope.gm).all())
            if dof_ok and gm_ok:
                kept.append(action)
                continue
            if gm_ok and action.hold_last_good():
                self.faults.count("non_finite_values",
                                  f"{action.name}: last finite values held for this frame")
                kept.append(action)
            else:
                self.faults.count("non_finite_values", f"{action.name}: frame left out")
                scope.clear_effective()
        return kept

    def _layout_for(self, blended: list[Action]) -> _Layout:
        """Index arrays of the dense matrices, rebuilt only when the contributors change."""
        layout = self._layout
        # the trajectory too: the layout keeps them (a scope's may be replaced)
        key = list(map(_LAYOUT_KEY, blended))
        if layout is None or layout.key != key or layout.blended != blended:
            layout = self._layout = _Layout(key, blended, self._n_dof)
            layout.trajectories = [a.scope.trajectory for a in blended]
            layout.counted = all(getattr(type(tr), "counts_changes", False)
                                 for tr in layout.trajectories)
        return layout

    def update(self, t: float, _batch: bool | None = None) -> Posture:
        """Compute the posture at time ``t`` (seconds, monotonic) and return it.

        The returned posture is also kept as ``self.posture`` and is what the actions see
        next frame; it must not be modified (``copy()`` it to keep one).

        ``_batch`` (:meth:`_frame`'s, not for callers): leave the forward kinematics to
        the caller (True: the frame kernel may run the default state's; ``_fk_done``).
        The frame is written out here rather than called (one function a frame fewer:
        each costs several microseconds on the daemon's cold caches).
        """
        kinematics = self.kinematics
        if _batch is None:
            if not self._plain_frame:  # a subclass's frame
                posture = self._frame(t)
                # (a subclass's frame may write the posture after the kernel's test)
                self.checked_posture = None
                if self._fk_done:
                    kinematics._take_posture(posture.dof, posture.gm)
                elif kinematics is self._owned_kinematics and not self.corrections:
                    kinematics.update(posture.dof, posture.gm, copy=False)
                else:
                    kinematics.update(posture.dof, posture.gm)
                return posture
            fk = kinematics is self._owned_kinematics
        else:
            fk = _batch
        if t.__class__ is not float:
            t = float(t)
        last = self.time
        if math.isfinite(t) and (last is None or t >= last):  # :meth:`_clock`, inlined
            self.time = t
            self.frames += 1
        else:
            t = self._clock(t)
        # Run every running action (a failing one counted, stopped, left out: _failed):
        # the contributors in blended and in added mode (each in creation order), and
        # those of them whose generator did not run (fading out on their last good
        # values; the others' output becomes their last good values if it is finite).
        blended = []
        added = []
        held = []
        for action in self.actions.values():
            try:
                ran = action.advance(t)
            except Exception as exc:  # a plugin's bug must not take the agent down
                self._failed(action, t, exc, blended, added, held)
                continue
            if ran is not None:
                if action.mode == ADDED:
                    added.append(action)
                else:
                    blended.append(action)
                if not ran:
                    held.append(action)
        # The contributors with finite output and their outputs. Everything the frame
        # reads (the blended values, the held DOF, the locations, the added values) is
        # gathered into one vector, tested for finiteness once (its sum of squares,
        # BLAS's dot: any NaN or infinity makes it non-finite, and +inf with -inf
        # raises no floating-point warning as a reduction's sum does; an overflow, a
        # value beyond 1e154, only sends the frame through the per-action search,
        # which then finds nothing). The finite output of each
        # action whose generator ran becomes its last good values (a view of that
        # vector, which nobody writes). The per-action search runs only on a failure.
        offsets = self._offsets  # _offsets_for, inlined
        if offsets is None or offsets.blended != blended or offsets.added != added:
            offsets = self._offsets = _Offsets(blended, added, self._n_dof)
        # The usual frame (one action, the sole mover at full weight in the default
        # location mode, at most two added, no corrections, not a renormalising frame,
        # its weights those of the last frame): _blend's one-level frame with the kernel,
        # written out here, the kernel gathering and testing the values where they are
        # (no numpy call and one function less a frame: each costs microseconds cold).
        # Anything else, or a NaN (the kernel then writes nothing), takes the path after.
        sole = offsets.sole
        layout = self._layout
        kernel = self._sole_kernel
        done = -3
        if (sole is not None and kernel is not None and not held and not self.corrections
                and self._finish is not None and self.frames % _RENORMALISE_EVERY
                and layout is not None and layout.blended == blended and layout.counted
                and sole.location.mode == DEFAULT_LOCATION
                and layout.key == list(map(_LAYOUT_KEY, blended))):
            # (generations, ..., weights 4, free location share 5, ..., sole full
            # location 7, sole action's effective weight 8): _Layout.weights
            cached = layout.weights
            if cached is not None and cached[7] and cached[0] == list(
                    map(_GENERATION, layout.trajectories)):
                rows = offsets.rows or offsets.fresh_rows(self._n_dof, self._n_joints)
                row = rows.pop()
                gathered, last_good, base_gm, base, gm, joints, added_good = row
                scope = sole.scope
                if added:
                    self._refresh_added(offsets)
                    first = added[0].scope
                    second = added[1].scope if len(added) == 2 else _NO_SCOPE
                    a, a_weights = first.values, first.effective
                    b, b_weights = second.values, second.effective
                else:
                    a = a_weights = b = b_weights = _NO_WEIGHTS
                try:
                    done = kernel(scope.values, self._held_dof, scope.gm, a, a_weights, b,
                                  b_weights, offsets.added_dof, offsets.added_weights,
                                  gathered, cached[4], layout.held_cols, self._limits, base,
                                  self._view, gm, *(self._fk if fk else _NO_FK), joints)
                except TypeError:  # an action's arrays of other types: the path after
                    done = -2
                if done < 0:
                    rows.append(row)  # not handed out
                else:
                    sole._last_good = last_good  # Action.keep_good, inlined
                    if added:
                        added[0]._last_good = added_good[0]
                        if len(added) == 2:
                            added[1]._last_good = added_good[1]
                    layout.tracks[0].rotvec = None  # as _blend does for a sole location
                    # (1: the kinematics ran, with the joints copied; 2: within the bound)
                    fk_done = self._fk_done = (done & 1) == 1
                    joints = self._frame_joints = joints if fk_done and self._n_joints else None
                    if done & 2:
                        self.checked_posture = (self.frames, base, joints)
                    if cached[5] == 0.0:
                        self._held_gm = base_gm
                    self._blend_gm = base_gm
                    self._sole_weight = (self.frames, sole, scope, cached[8], offsets)
        if done < 0:
            pieces = [*map(_VALUES, blended), self._held_dof]  # _gather, inlined
            movers = offsets.movers
            for a in movers:
                pieces.append(a.scope.gm.reshape(16))
            if added:
                pieces.extend(map(_VALUES, added))
            everything = _concatenate(pieces)
            if not math.isfinite(_vdot(everything, everything)):
                offsets, everything, held = self._finite_contributions(blended, added, held)
                movers = offsets.movers
            if not held:
                for action, start, end in offsets.spans:
                    action._last_good = everything[start:end]  # Action.keep_good, inlined
            else:
                for action, start, end in offsets.spans:
                    if action not in held:
                        action.keep_good(everything[start:end])
            # Each location through its action's location mode (paper 4.1), against
            # where the agent was last frame; in the default mode the gathered copy as
            # it is: (movers, 4, 4), None without a mover.
            gms = None
            if movers:
                for a in movers:
                    if a.location.mode != DEFAULT_LOCATION:
                        gms = np.array([a.location.apply(a.scope.gm, self._blend_gm)
                                        for a in movers])
                        break
                else:
                    gms = everything[offsets.gm_start:offsets.gm_end].reshape(-1, 4, 4)
            base, base_gm, gm = self._blend(offsets, everything, gms, fk)
        if gm is not None:  # the compiled frame: added, clipped, the view written
            posture = Posture(base, gm)
            if self.corrections:
                posture = self._correct(posture)
                self._view_dof[:] = posture.dof
                self._view_gm[:] = posture.gm
        else:
            out = base.copy() if base is self._held_dof else base
            if offsets.added:
                self._add(out, offsets, everything)
            _clip(out, self._lower, self._upper, out=out)
            posture = Posture(out, base_gm.copy())
            if self.corrections:
                posture = self._correct(posture)
            self._view_dof[:] = posture.dof
            self._view_gm[:] = posture.gm
        self.posture = posture
        if _batch is None:
            if self._fk_done:
                kinematics._take_posture(posture.dof, posture.gm, self._frame_joints)
            elif fk and not self.corrections:
                kinematics.update(posture.dof, posture.gm, copy=False)
            else:
                kinematics.update(posture.dof, posture.gm)
        return posture

    def _frame(self, t: float, fk: bool = False) -> Posture:
        """:meth:`update` but the forward kinematics (what :func:`update_agents` batches).

        ``fk``: the frame kernel may run the default state's forward kinematics too
        (``_fk_done`` says whether it did; the state then takes the posture).
        """
        return Agent.update(self, t, fk)

    def _clock(self, t: float) -> float:
        """The frame time: ``t``, or the last time if ``t`` is NaN or goes back (counted)."""
        t = float(t)
        if not math.isfinite(t) or (self.time is not None and t < self.time):
            # The daemon's clock is monotonic; anything else would run generators and
            # transitions backwards.
            self.faults.count("bad_time", f"update({t!r}) after {self.time!r}; time kept")
            t = self.time if self.time is not None else 0.0
        self.time = t
        self.frames += 1
        return t

    def _finite_contributions(self, blended: list[Action], added: list[Action],
                              held: list[Action]
                              ) -> tuple[_Offsets, np.ndarray, list[Action]]:
        """A frame whose gathered vector is not finite: each finite output is still its
        action's last good values, the non-finite ones are held or left out
        (:meth:`_drop_non_finite`); ``(offsets, everything, held)`` of what is left."""
        contributing = blended + added
        for action in contributing:  # each finite output is still its last good
            if action not in held:
                action._remember_good()
        # nothing else is kept this frame
        offsets = self._offsets_for(self._drop_non_finite(blended),
                                    self._drop_non_finite(added))
        return offsets, self._gather(offsets), contributing

    def _offsets_for(self, blended: list[Action], added: list[Action]) -> _Offsets:
        """The offsets of these contributors (kept while they stay the same)."""
        offsets = self._offsets
        if offsets is None or offsets.blended != blended or offsets.added != added:
            offsets = self._offsets = _Offsets(blended, added, self._n_dof)
        return offsets

    def _gather(self, offsets: _Offsets) -> np.ndarray:
        """One vector: blended values, held DOF, locations (flat), added values."""
        pieces = [*map(_VALUES, offsets.blended), self._held_dof]
        for a in offsets.movers:
            pieces.append(a.scope.gm.reshape(16))
        if offsets.added:
            pieces.extend(map(_VALUES, offsets.added))
        return _concatenate(pieces)

    def _blend(self, offsets: _Offsets, everything: np.ndarray, gms: np.ndarray | None,
               fk: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Equation 1 (blended mode) on the DOF and the GM blend; writes effective weights.

        ``(DOF, location, None)``; with the frame kernel (one priority level) the
        frame's posture instead, ``(DOF, location, its copy)``: the added actions, the
        limits and (without corrections) the actions' view already applied, and with
        ``fk`` (and no corrections) the forward kinematics if the kernel can
        (``_fk_done``).
        """
        n = self._n_dof
        self._fk_done = False
        self._frame_joints = None
        finish = None
        blended = offsets.blended
        layout = self._layout  # _layout_for, inlined
        if layout is None or layout.key != list(map(_LAYOUT_KEY, blended)) or (
                layout.blended != blended):
            layout = self._layout_for(blended)
        if layout.one_level:
            # The weights half changes only when an own weight or presence does (the
            # trajectories count those changes); the effective weights written into the
            # scopes stay those of the cached weights.
            trajectories = layout.trajectories
            cached = layout.weights
            if layout.counted:
                key: list = list(map(_GENERATION, trajectories))
                stale = cached is None or cached[0] != key
            else:  # a subclass may hand out new arrays without counting: their identities
                key = list(chain.from_iterable(map(_WEIGHT_ARRAYS, trajectories)))
                stale = cached is None or any(map(is_not, key, cached[0]))
            if stale:
                flat, free = one_level_weights(
                    _concatenate([tr.current for tr in trajectories]),
                    _concatenate([tr.presence for tr in trajectories]),
                    layout.own_cols, n)
                driven = free[:n] == 0.0
                all_driven = bool(driven.all())
                # Equation 1 as one weighted sum: each DOF's blended terms in action
                # order, then its held value times the free share (added last, which
                # is the reference's free * held + sum, to the bit).
                weights = _concatenate((flat[layout.value_pos], free[:n]))
                location_weights = flat[layout.location_pos]
                for scope, start, end, moves in layout.spans:
                    scope.effective[:] = flat[start:end]
                    scope.gm_effective = float(flat[end]) if moves else 0.0
                sole_weight = None
                if len(layout.spans) == 1:  # what effective_weights reports for it
                    scope = layout.spans[0][0]
                    effective = scope.effective
                    sole_weight = float(_max(effective)) if effective.size else 0.0
                    if scope.drives_location and scope.gm_effective > sole_weight:
                        sole_weight = scope.gm_effective
                cached = layout.weights = (
                    key, location_weights, all_driven, driven, weights, free[n],
                    _identity_selection(weights, layout.held_cols, n),
                    layout.sole_mover and bool(location_weights[0] == 1.0), sole_weight)
            (_, location_weights, all_driven, driven, weights, free_location, selection,
             sole_location, _) = cached
            finish = self._finish
            if finish is not None:
                base = None  # the kernel's, once the location is blended
            elif selection is not None:  # one action (or none) per DOF, at full weight
                base = everything[selection]
                base += 0.0  # what the weighted sum gives a -0 (see _identity_selection)
            else:
                base = one_level_values_held(weights, layout.held_cols, everything, n)
        else:
            values = everything[: offsets.value_size]
            if blended:
                trajectories = [a.scope.trajectory for a in blended]
                own_flat = _concatenate([tr.current for tr in trajectories])
                presence_flat = _concatenate([tr.presence for tr in trajectories])
            # Own weights and values, dense over (actions x slots), slot n the location:
            # one scatter of every scope into the layout's buffers.
            own = layout.own
            presence = layout.presence
            dense = layout.values
            if blended:
                own[layout.own_rows, layout.own_cols] = own_flat
                presence[layout.own_rows, layout.own_cols] = presence_flat
                dense[layout.value_rows, layout.value_cols] = values
            effective, free = mix_weights(own, presence, layout.priority, layout.levels)
            base = blend_values(self._held_dof, dense, effective[:, :n], free[:n])
            flat = effective[layout.own_rows, layout.own_cols]
            location_weights = effective[layout.mover_cols, n]
            driven = free[:n] == 0.0
            all_driven = bool(driven.all())
            free_location = free[n]
            sole_location = False
            for scope, start, end, moves in layout.spans:
                scope.effective[:] = flat[start:end]
                scope.gm_effective = float(flat[end]) if moves else 0.0
        base_gm = self._held_gm
        if gms is not None:
            if sole_location and self.frames % _RENORMALISE_EVERY:
                # blend_gm's case of a sole contribution at full weight, without its
                # copy: the contribution is a view of what nobody writes (the frame's
                # gathered vector, or the located copies)
                layout.tracks[0].rotvec = None
                base_gm = gms[0]
            else:
                base_gm = blend_gm(
                    self._held_gm,
                    gms,
                    location_weights,
                    layout.tracks,
                    renormalise=self.frames % _RENORMALISE_EVERY == 0,
                )
        gm = None
        if finish is not None:
            # Equation 1 as the weighted sum, the remainder's update, the added actions,
            # the limits and the copies in one call (the selection's result to the bit).
            if offsets.added:
                added_weights = self._added_weights(offsets)
                added_dof = offsets.added_dof
            else:
                added_weights, added_dof = _NO_WEIGHTS, _NO_INDEX
            outputs = self._outputs or self._fresh_outputs()
            base, gm = outputs.pop()
            plain = not self.corrections
            self._fk_done = finish(everything, weights, layout.held_cols, self._held_dof,
                                   added_dof, added_weights, offsets.added_start,
                                   self._limits, base, self._view, plain, base_gm, gm,
                                   *(self._fk if fk and plain else _NO_FK))
        # What the remainder keeps from now on: the value of each fully driven slot.
        elif all_driven:
            self._held_dof = base
        else:
            _copyto(self._held_dof, base, where=driven)
        if free_location == 0.0:
            self._held_gm = base_gm
        self._blend_gm = base_gm
        return base, base_gm, gm

    def _fresh_outputs(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """:attr:`_outputs` refilled: (DOF, location) arrays for :data:`_FRESH_ROWS`
        frames of the frame kernel, each handed out once (as if made per frame)."""
        n = self._n_dof
        block = np.empty((_FRESH_ROWS, n + 16))
        outputs = self._outputs = list(zip(block[:, :n],
                                           block[:, n:].reshape(_FRESH_ROWS, 4, 4),
                                           strict=True))
        return outputs

    @staticmethod
    def _refresh_added(offsets: _Offsets) -> None:
        """The added actions' effective weights written into their scopes (not mixed
        with anything: own weight = effective weight), anew only when their trajectory's
        weights change, and their largest (:attr:`_Offsets.added_max`, for
        :meth:`effective_weights`) when it is known without a numpy call a frame."""
        generations = offsets.generations
        for i, (action, start, end) in enumerate(offsets.added_spans):
            scope = action.scope
            trajectory = scope.trajectory
            if type(trajectory) is not WeightTrajectory and not getattr(
                    type(trajectory), "counts_changes", False):
                scope.effective[:] = trajectory.current[: end - start]
                offsets.added_max[i] = None  # (written every frame: not kept)
            elif generations[i] != trajectory.generation:
                effective = scope.effective
                effective[:] = trajectory.current[: end - start]
                generations[i] = trajectory.generation
                offsets.added_max[i] = float(_max(effective)) if effective.size else 0.0
                offsets.added_scopes[i] = scope

    def _added_weights(self, offsets: _Offsets) -> np.ndarray:
        """The added actions' effective weights one after the other (written into their
        scopes: :meth:`_refresh_added`)."""
        self._refresh_added(offsets)
        return _concatenate(list(map(_EFFECTIVE, offsets.added)))

    def _add(self, out: np.ndarray, offsets: _Offsets, everything: np.ndarray) -> None:
        """Equation 1's added mode on top of the blended ``out``, in place."""
        self._refresh_added(offsets)
        for action, start, end in offsets.added_spans:
            scope = action.scope
            out[scope.dof] += scope.effective * everything[start:end]

    def _correct(self, posture: Posture) -> Posture:
        """Run the corrections in order; a failing one is counted and skipped."""
        for correction in self.corrections:
            name = type(correction).__name__
            try:
                corrected = correction.apply(self, posture)
                ok = np.isfinite(corrected.dof).all() and np.isfinite(corrected.gm).all()
            except Exception as exc:  # a correction's bug must not take the agent down
                self.faults.count("correction_failed", f"{name}: {exc!r}; skipped")
                continue
            if not ok:
                self.faults.count("correction_failed", f"{name} gave non-finite values; skipped")
                continue
            posture = corrected
        return posture

    def rehearse(self) -> bool:
        """Run the last update again (the same time and frame number) and drop what it
        gives; whether it ran.

        What for: between two device frames the host runs other work, and the frame's
        code and data leave the caches; running the frame once shortly before the next
        is due brings them back (the daemon's ``warm_up``, docs/performance.md). Nothing
        a later update gives changes, nor what the agent shows until then: the time and
        frame number stay, and the frame is the usual one again on the same inputs (no
        fault: the usual frame is one that met none), to the same values.
        It runs only after an update that took the agent's usual frame (one compiled
        call: one blended action at full weight, up to two added), for an agent of the
        plain frame, without corrections, whose every action is
        :attr:`~mocapd.animation.action.Action.rehearsable`, and only if nothing was fed
        to it or changed in it since its last update (the caller's part: the daemon's
        loop rehearses only when it did nothing else since).
        """
        t = self.time
        sole = self._sole_weight
        # (only after the usual frame, the one compiled call: its second run at the same
        # frame number is that frame again; the general path's GM blend keeps a track's
        # rotation from frame to frame, and a second run would move it by rounding)
        if t is None or sole is None or sole[0] != self.frames or not self._plain_frame \
                or self.corrections:
            return False
        for action in self.actions.values():
            if not action.rehearsable:
                return False
        frames = self.frames
        self.frames = frames - 1  # (update counts it again: the same frame number)
        try:
            self.update(t)
        finally:
            self.frames = frames
        return True

    # -- reporting -----------------------------------------------------------------------

    def effective_weights(self) -> dict[str, float]:
        """Per action, its largest effective weight over its scope (0 when not running).

        The largest, because an action taken over on some parts still fully controls
        the others; ``part_weights`` gives the detail.
        """
        out = {}
        # After the usual frame, its action's weight as that frame's weights made it
        # (its effective weights are written only with those; no numpy call here).
        memo = self._sole_weight
        sole = memo[1] if memo is not None and memo[0] == self.frames else None
        offsets = memo[4] if sole is not None else None  # and its added actions' weights
        for name, action in self.actions.items():
            if not action.running:
                out[name] = 0.0
                continue
            scope = action.scope
            if action is sole and scope is memo[2]:
                out[name] = memo[3]
                continue
            i = None if offsets is None else offsets.added_index.get(action)
            if i is not None and offsets.added_max[i] is not None and \
                    scope is offsets.added_scopes[i]:
                w = offsets.added_max[i]  # (max(effective), kept as it was written)
            else:
                effective = scope.effective
                w = float(_max(effective)) if effective.size else 0.0
            if scope.drives_location and scope.gm_effective > w:  # max(w, gm_effective)
                w = scope.gm_effective
            out[name] = w
        return out

    def part_weights(self, name: str) -> dict[str, float]:
        """Effective weight of action ``name`` per body part (largest over the part's DOF)."""
        action = self.action(name)
        scope = action.scope
        parts = np.asarray(self.skeleton.part_of_dof)[scope.dof]
        names = self.skeleton.body_part_names
        out: dict[str, float] = {}
        for part_index in np.unique(parts):
            key = names[int(part_index)] if not isinstance(part_index, str) else part_index
            out[str(key)] = float(scope.effective[parts == part_index].max())
        if scope.drives_location:
            out["GM"] = scope.gm_effective
        return out

    def describe(self) -> dict[str, Any]:
        """A JSON-able summary of the agent's actions and their weights."""
        weights = self.effective_weights()
        return {
            "name": self.name,
            "time": self.time,
            "actions": {
                name: {**a.describe_state(), "effective_weight": weights[name]}
                for name, a in self.actions.items()
            },
        }


def update_agents(agents: Sequence[Agent], t: float) -> list[Posture]:
    """Update every agent at time ``t``, in order; returns their postures.

    Each agent's frame is what :meth:`Agent.update` computes; the forward kinematics of
    the agents that share a skeleton (with the default :class:`KinematicState`) runs as
    one batch (:func:`mocapd.animation.kinematics.update_states`), which for many
    agents costs a fraction of one FK per agent; an agent whose frame kernel
    (:mod:`mocapd.jit`) runs its FK is left out of the batch, its state then that of
    :meth:`Agent.update`. An agent with a correction that reads
    another agent's kinematics of this frame (``Correction.reads_other_agents``: one
    carried by another, :mod:`mocapd.animation.attachment`) gets the agents before it
    their FK first, as in a sequence of updates. The postures
    are those of ``[agent.update(t) for agent in agents]`` and the kinematic states
    equal theirs to rounding (1e-12).
    """
    postures: list[Posture] = []
    pending: list[int] = []
    for agent in agents:
        if pending and agent.corrections and any(getattr(c, "reads_other_agents", False)
                                                 for c in agent.corrections):
            _batch_kinematics(agents, postures, pending)
            pending = []
        if agent._plain_frame:
            kinematics = agent.kinematics
            posture = agent._frame(t, kinematics is agent._owned_kinematics)
            if agent._fk_done:  # the frame kernel ran its FK: as Agent.update does
                kinematics._take_posture(posture.dof, posture.gm, agent._frame_joints)
                postures.append(posture)
                continue
        else:
            posture = agent._frame(t)
            agent.checked_posture = None  # (as Agent.update: a subclass's frame)
        postures.append(posture)
        pending.append(len(postures) - 1)
    _batch_kinematics(agents, postures, pending)
    return postures


def _batch_kinematics(agents: Sequence[Agent], postures: list[Posture],
                      members: list[int]) -> None:
    """Forward kinematics of ``agents[i]`` for ``i`` in ``members``, batched by skeleton."""
    groups: dict[int, list[int]] = {}
    for i in members:
        agent = agents[i]
        if type(agent.kinematics) is KinematicState:
            groups.setdefault(id(agent.skeleton), []).append(i)
        else:
            agent.kinematics.update(postures[i].dof, postures[i].gm)
    for group in groups.values():
        if len(group) < LEVELS_MIN_BATCH:
            # what update_states does with so few: one update per state (here on the
            # postures' own arrays, kept without a copy as Agent.update does)
            for i in group:
                agent, posture = agents[i], postures[i]
                agent.kinematics.update(posture.dof, posture.gm,
                                        copy=bool(agent.corrections))
            continue
        # fresh arrays of this frame's postures: the states may keep views of them
        update_states([agents[i].kinematics for i in group],
                      np.array([postures[i].dof for i in group]),
                      np.array([postures[i].gm for i in group]), copy=False)
