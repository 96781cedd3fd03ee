"""Sensed segment orientations -> joint DOF values (the live-mocap conversion).

Every sensed segment has a *group*: the joints on the path from its nearest sensed
ancestor segment (or from the Global Motion frame when it has none) down to it. The
group's relative rotation ``R_rel = R_parent^T R_child`` is split over the group's
joints:

- joints with a share of 0 (redundant twists, clavicles, hip girdles by default) stay at
  their rest value;
- when one joint is left, it takes the whole relative rotation, decomposed onto its DOF
  axes (exact for 3 orthogonal axes, Tait-Bryan branch chosen to fit the limits; for
  fewer axes the rotation's components about the missing axes are dropped);
- when several are left (the spine, the neck: the paper's "multijoint"), the rotation
  vector of ``R_rel`` is split axis by axis among the joints that have that axis, and
  one joint of the group (the last of those with the most DOF) takes what the others'
  shares leave, so the sensed child segment ends up where its sensor says wherever the
  axes and limits allow.

All fitted joints of all groups are decomposed in one batch: no Python loop over joints
or sensors on the per-frame path.

Rotation limit (docs/live-mocap.md#rotation-limit): a joint whose DOF would turn by more
than ``max_step`` (radians) from one solved frame to the next is refused: it holds its
last published values and the refusal is counted (``refused``, ``refused_now``). The
same new values ``step_confirm`` distinct frames in a row, each within ``max_step`` of
the one before, are a real fast move (or a branch change of the decomposition) and are
published, so a joint is never held forever. A solve of the same input again (the loop
runs faster than the devices) neither counts nor confirms.

Held parents (docs/live-mocap.md#lost-sensors): a lost sensor's orientation is held, so
the groups hanging from it mix a parent of an earlier time with a fresh child. Near a
3-DOF joint's gimbal lock (the middle angle at +-90 degrees: a shoulder abducted to 90)
the first and third angles are determined only together, and that small mix swings them
against each other by tens of degrees. For those groups the decomposition stays
continuous with the last frame along the undetermined direction (a damped least-squares
step, ``_continue_gimbal``): the DOF move by at most about twice the held parent's own
error. Groups with fresh parents are decomposed exactly, except at the lock itself.

At the lock (docs/live-mocap.md#lost-sensors), within 10 ``lock_resolution`` of it, the
first and third angles' arctangents divide vanishing entries: the readings' rounding sets
their split, and exactly at the lock even exact readings give (0, 90, 0). There the one
determined combination a + sign(b) c is taken from entries that stay well conditioned
(``_lock_combination``) and split continuously with the last frame by the same damped
step with lambda = ``lock_resolution`` (the orientation kept to lambda / 2 times the
split's change). The step compares the split as one wrapped angle: both branches of the
decomposition meet at the lock, and are the same point on it.

Compiled solve (:mod:`mocapd.jit`; ``MOCAPD_JIT=0``: numpy throughout): the usual frame
is one call of a numba kernel, from the sensors' orientations to the output and the
rotation limit's step test (the targets' products, the split, the angles, the check,
the clamped first branch or the branch choice, the held parents' continuity). Its sums
run in its own order and its arc tangents are the C library's: the values are the
numpy path's within 1e-12 rad, the decisions the same. A frame where that could tip a
decision or lose the bound goes to the numpy path, before the kernel wrote anything it
keeps: a lock near, a middle angle within 0.06 degrees of +-90 (a joint of two DOF, or
``lock_resolution`` 0), a NaN sine with no held parent, an angle, a miss or a step
within 1e-11 of its threshold.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from mocapd import jit
from mocapd.animation.skeleton import NodeType, Skeleton
from mocapd.numpy_direct import clip, copyto

#: Joints that carry a rotation another joint of the same group can carry too; they stay
#: at rest unless a share is configured (see docs/live-mocap.md).
DEFAULT_ZERO_SHARE = ("pelvis", "clavicle", "arm_twist", "hip_girdle", "thigh_twist")

#: Largest DOF change of a joint between two solved frames, degrees: a fast joint turns
#: at about 30 rad/s (1700 deg/s), 29 degrees per frame at a 60 Hz posture rate; x 1.5.
DEFAULT_MAX_STEP_DEG = 45.0
#: Distinct frames in a row that confirm a joint's new values beyond the limit.
DEFAULT_STEP_CONFIRM = 3
#: the readings' orientation resolution assumed near a gimbal lock, radians (0.057 deg:
#: coarser than the trackers' own quantisation, 1e-4 rad and below; ``lock_resolution``)
DEFAULT_LOCK_RESOLUTION = 1e-3

_EYE = np.eye(3)
_FLOAT64 = np.dtype(np.float64)
#: np.where without its array-function dispatch (a Python call)
_where = getattr(np.where, "_implementation", np.where)
# ufunc reductions called directly: ndarray.any / all go through a Python wrapper
# that costs more than the work on a few dozen flags
_any = np.logical_or.reduce
_all = np.logical_and.reduce


class SolverError(ValueError):
    """A placement the solver cannot use (unknown segment, two sensors on one segment)."""


def _joint_of_node(skeleton: Skeleton) -> dict[int, int]:
    out = {}
    for j, joint in enumerate(skeleton.joints):
        for d in joint.dofs:
            out[int(skeleton.dof_node[d])] = j
    return out


def _basis(axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A proper rotation whose first k columns are ``axes`` (k, 3), and angle signs."""
    k = len(axes)
    flip = np.ones(k)
    a0 = axes[0]
    if k == 1:
        helper = _EYE[int(np.argmin(np.abs(a0)))]
        a1 = np.cross(a0, helper)
        a1 /= np.linalg.norm(a1)
        return np.stack([a0, a1, np.cross(a0, a1)], axis=1), flip
    a1 = axes[1]
    a2 = np.cross(a0, a1)
    if k == 3 and np.dot(a2, axes[2]) < 0:
        flip[2] = -1.0  # R(-a, t) = R(a, -t): fit the proper triple, negate the angle
    return np.stack([a0, a1, a2], axis=1), flip


class OrientationSolver:
    """Turns world orientations of sensed segments into DOF values.

    Args:
        skeleton: the agent's skeleton (every node frame's offset must be a pure
            translation, as in the humanoid, so a joint's rotation is the product of
            its DOF rotations).
        segments: the sensed segment names, in sensor order (one per sensor).
        shares: per joint name, its share of a multijoint group's rotation (default 1;
            the joints in :data:`DEFAULT_ZERO_SHARE` default to 0).
        location_segment: the segment whose orientation becomes the Global Motion
            rotation (its own joint stays at rest); None to leave the location alone.

    :meth:`solve` keeps the last frame's angles (branch continuity) and reuses work
    buffers made at construction: one solver serves one stream of frames, from one
    thread at a time.
    """

    def __init__(self, skeleton: Skeleton, segments: Sequence[str],
                 shares: Mapping[str, float] | None = None,
                 location_segment: str | None = "pelvis", *,
                 max_step: float | None = None,
                 step_confirm: int = DEFAULT_STEP_CONFIRM,
                 lock_resolution: float = DEFAULT_LOCK_RESOLUTION) -> None:
        self.skeleton = skeleton
        #: the readings' orientation resolution, radians: near a 3-DOF joint's gimbal
        #: lock the split of its first and third angles follows the last frame (module
        #: doc; 0: exact decomposition there too)
        self.lock_resolution = lock_resolution
        #: the rotation limit, radians per solved frame (None or 0: off; module doc)
        self.max_step = max_step
        if step_confirm < 2:
            raise SolverError(f"step_confirm must be >= 2; got {step_confirm}")
        self.step_confirm = int(step_confirm)
        #: joint refusals so far (one per joint and frame held)
        self.refused = 0
        self.segments = list(segments)
        if len(set(self.segments)) != len(self.segments):
            raise SolverError(f"two sensors on one segment: {self.segments}")
        rot = skeleton.local_offsets[:, :3, :3]
        if not np.allclose(rot, np.eye(3), atol=1e-12):
            raise SolverError(f"{skeleton.name}: node offsets must be pure translations")
        nodes = []
        for name in self.segments:
            try:
                nodes.append(skeleton.segment_node(name))
            except KeyError:
                known = ", ".join(sorted(skeleton.segments))
                raise SolverError(f"unknown segment {name!r}; known: {known}") from None
        self.nodes = np.array(nodes, dtype=np.intp)
        self.location_index = (self.segments.index(location_segment)
                               if location_segment in self.segments else -1)
        self.shares = dict(shares or {})
        self._build(self.shares)

    # -- construction --------------------------------------------------------------------

    def share_of(self, joint_name: str) -> float:
        """The share of a multijoint group's rotation that ``joint_name`` takes."""
        return self._share_of(joint_name, self.shares)

    def _share_of(self, joint_name: str, shares: Mapping[str, float]) -> float:
        if joint_name in shares:
            return float(shares[joint_name])
        base = joint_name[2:] if joint_name[:2] in ("l_", "r_") else joint_name
        if base in shares:
            return float(shares[base])
        return 0.0 if base in DEFAULT_ZERO_SHARE else 1.0

    def _build(self, shares: Mapping[str, float]) -> None:
        sk = self.skeleton
        joint_of = _joint_of_node(sk)
        sensed = {int(n): i for i, n in enumerate(self.nodes)}
        self.parent_index = np.full(len(self.nodes), -1, dtype=np.intp)
        groups: list[list[int]] = []      # per sensed segment: joint indices, chain order
        for i, node in enumerate(self.nodes):
            chain: list[int] = []
            n = int(node)
            while n >= 0 and sk.node_types[n] != NodeType.JOINT_6DOF:
                if n != node and n in sensed:
                    self.parent_index[i] = sensed[n]
                    break
                j = joint_of.get(n)
                if j is not None and (not chain or chain[-1] != j):
                    chain.append(j)
                n = int(sk.parents[n])
            groups.append(chain[::-1])
        self.group_joints = groups

        scope_dof: set[int] = set()
        for chain in groups:
            for j in chain:
                scope_dof.update(int(d) for d in sk.joints[j].dofs)
        # The location segment's own joint (the pelvis) stays at rest: GM takes its rotation.
        self.scope_dof = np.array(sorted(scope_dof), dtype=np.intp)
        slot_of = {int(d): s for s, d in enumerate(self.scope_dof)}
        self.rest_values = np.asarray(sk.rest_dof, dtype=float)[self.scope_dof].copy()

        self._build_fit(groups, shares, slot_of)
        # Per output slot, the fitted joint it belongs to (-1: a joint left at rest).
        fitted = sorted({int(j) for chain in groups for j in chain})
        self.step_joints = [sk.joints[j].name for j in fitted]
        compact = {j: k for k, j in enumerate(fitted)}
        self._slot_joint = np.full(len(self.scope_dof), len(fitted), dtype=np.intp)
        for j in fitted:
            for d in sk.joints[j].dofs:
                self._slot_joint[slot_of[int(d)]] = compact[j]
        self._reset_steps()
        # Which output slots each sensor's reading influences (its group and the groups
        # of the segments sensed just below it): held when that sensor is invalid.
        self.touch = np.zeros((len(self.nodes), len(self.scope_dof)), dtype=bool)
        for g, chain in enumerate(groups):
            cols = [slot_of[int(d)] for j in chain for d in sk.joints[j].dofs]
            self.touch[g, cols] = True
            if self.parent_index[g] >= 0:
                self.touch[self.parent_index[g], cols] = True
            elif self.location_index >= 0:
                self.touch[self.location_index, cols] = True

    # -- per frame -----------------------------------------------------------------------

    def relative_rotations(self, segment_rot: np.ndarray, gm_rot: np.ndarray) -> np.ndarray:
        """(S, 3, 3) rotation of each sensed segment relative to its group's parent frame.

        ``segment_rot`` (S, 3, 3) world orientations; ``gm_rot`` (3, 3) the Global Motion
        rotation used as the parent of groups with no sensed ancestor.
        """
        parents = np.concatenate([segment_rot, gm_rot[None]], axis=0)[self.parent_index]
        return np.swapaxes(parents, -1, -2) @ segment_rot

    def reset(self) -> None:
        """Forget the previous frame (branch continuity and the rotation limit start
        afresh)."""
        self._previous = None
        self._reset_steps()

    def _reset_steps(self) -> None:
        joints = len(self.step_joints)
        self._free: np.ndarray | None = None
        self._published: np.ndarray | None = None
        self._raw: np.ndarray | None = None
        # whether _raw is the compiled solve's (JIT on: the frames it leaves to the
        # numpy path, and the next after them, compare raw values of the two paths)
        self._raw_compiled = False
        self._run = np.zeros(joints + 1, dtype=np.int64)   # the last: joints at rest
        #: (joints,) bool: the joints the last solve refused (names: ``step_joints``)
        self.refused_now = np.zeros(joints, dtype=bool)
        self._quiet = True           # _run and refused_now are all zero
        self._cos_of: float | None = None     # the max_step of _cos_max_step
        self._cos_max_step = 1.0
        self._step = np.empty(len(self.scope_dof))

    @property
    def holding(self) -> bool:
        """False when the rotation limit holds no joint and counts no run (then
        ``refused_now`` is all False; True does not mean a joint was refused now)."""
        return not self._quiet

    def _within_limit(self, out: np.ndarray) -> np.ndarray:
        if not self._quiet:          # (the counters are reset once, not every frame)
            self._run[:] = 0
            self.refused_now[:] = False
            self._quiet = True
        self._published = self._raw
        return out

    def _limit_steps(self, out: np.ndarray) -> np.ndarray:
        """``out`` with the joints that turned beyond ``max_step`` held (module doc).

        ``out``: the raw values, kept as the reference (``_raw``; a buffer of the
        solver's that is neither ``_raw`` nor ``_published``: see solve)."""
        published, raw = self._published, self._raw
        self._raw = out
        other_path = self._raw_compiled
        self._raw_compiled = False
        if published is None or not self.max_step:
            self.refused_now[:] = False
            self._published = self._raw
            return out
        # (while nothing is held, the same input again gives the same decision anyway)
        if not self._quiet and raw is not None and (
                _same_values(out, raw) if other_path else bool(_all(np.equal(out, raw)))):
            # The same input again: the same decision as last time, not counted again.
            return self._published.copy()
        # |wrap(step)| > max_step as cos(step) < cos(max_step) (max_step < pi; none is
        # beyond pi): three calls instead of six.
        if self.max_step >= np.pi:
            return self._within_limit(out)
        if self.max_step != self._cos_of:
            self._cos_max_step = float(np.cos(self.max_step))
            self._cos_of = self.max_step
        step = np.subtract(out, published, out=self._step)
        np.cos(step, out=step)
        if self._free is None:
            # no slot over: the least cosine (NaN aside, as the comparison leaves them
            # out) not below the limit's
            if not np.fmin.reduce(step) < self._cos_max_step:
                if self._quiet:       # (_within_limit, the usual frame)
                    self._published = out
                    return out
                return self._within_limit(out)
            over = step < self._cos_max_step
        else:
            over = step < self._cos_max_step
            over &= ~self._free
            if not _any(over):
                if self._quiet:
                    self._published = out
                    return out
                return self._within_limit(out)
        return self._hold(out, published, raw, over)

    def _limit_steps_tested(self, out: np.ndarray) -> np.ndarray:
        """:meth:`_limit_steps` after the kernel's step test (``_solve_kernel``: the
        cosines in ``_step``, whether a slot not free turned beyond the limit in
        ``_steps_over``)."""
        published, raw = self._published, self._raw
        self._raw = out
        other_path = not self._raw_compiled
        self._raw_compiled = True
        if published is None or not self.max_step:
            self.refused_now[:] = False
            self._published = self._raw
            return out
        if not self._quiet and raw is not None and (
                _same_values(out, raw) if other_path else bool(_all(np.equal(out, raw)))):
            return self._published.copy()
        if self.max_step >= np.pi or not self._steps_over:
            if self._quiet:
                self._published = out
                return out
            return self._within_limit(out)
        over = np.less(self._step, self._cos_max_step)
        if self._free is not None:
            over &= ~self._free
        return self._hold(out, published, raw, over)

    def _hold(self, out: np.ndarray, published: np.ndarray, raw: np.ndarray | None,
              over: np.ndarray) -> np.ndarray:
        """:meth:`_limit_steps` where slots (``over``) turned beyond the limit: the
        joints held, their runs counted."""
        joints = len(self._run)
        self._quiet = False
        beyond = np.bincount(self._slot_joint[over], minlength=joints) > 0
        follows = np.zeros(joints, dtype=bool)
        if raw is not None:
            near = out - raw
            _wrap_inplace(near)
            jumpy = np.bincount(self._slot_joint, weights=np.abs(near) > self.max_step,
                                minlength=joints) > 0
            follows = ~jumpy
        run = np.where(beyond, np.where(follows & (self._run > 0), self._run + 1, 1), 0)
        hold = beyond & (run < self.step_confirm)
        self._run = np.where(hold, run, 0)
        hold[-1] = False
        self.refused_now = hold[:-1].copy()
        self.refused += int(hold.sum())
        result = np.where(hold[self._slot_joint], published, out)
        self._published = result
        return result.copy()

    def solve(self, segment_rot: np.ndarray, gm_rot: np.ndarray | None = None,
              free: np.ndarray | None = None,
              held: np.ndarray | None = None, *,
              out: np.ndarray | None = None) -> np.ndarray:
        """DOF values for ``scope_dof`` from the sensed segments' world orientations.

        When the location segment is sensed its orientation is the GM rotation (and the
        parent of the groups hanging from the GM frame); otherwise ``gm_rot`` is.
        ``free`` (bool per output slot) exempts slots from the rotation limit this frame:
        the caller holds them itself (a lost sensor's joints) or they come back from
        being held; their values become the reference as they are.
        ``held`` (bool per sensor): orientations held from an earlier frame (a lost
        sensor); the joints of the groups hanging from them are decomposed continuously
        with the last frame near their gimbal lock (module doc).
        ``out``: a float array (len(scope_dof),) to write the values into (returned);
        else they are returned in a new array.
        """
        self._free = free
        if held is None:
            self._gimbal_rows = None
        else:
            key = held.tobytes()                  # (the held set rarely changes)
            if key != self._held_key:
                self._held_sensors[:-1] = held
                parent = self._held_sensors[self._fit_parent_sensor]
                self._held_mask = parent & self._full
                self._held_rows = np.flatnonzero(self._held_mask)
                self._held_key = key
            self._gimbal_rows = self._held_rows if self._held_rows.size else None
        if segment_rot.__class__ is not np.ndarray or segment_rot.dtype is not _FLOAT64:
            segment_rot = np.asarray(segment_rot, dtype=float)
        if not self._n_fit:
            if out is None:
                return self.rest_values.copy()
            copyto(out, self.rest_values)
            return out
        k = 1 if self._previous is self._chosen_views[0] else 0
        self._buffer = k
        # The output's buffer: one that neither _raw nor _published is.
        raw_buffers = self._raw_buffers
        raw = raw_buffers[0]
        if raw is self._raw or raw is self._published:
            raw = raw_buffers[1]
            if raw is self._raw or raw is self._published:
                raw = raw_buffers[2]
        kernel = self._solve_kernel
        if kernel is not None:
            # the whole frame in one call (_solve_kernel); -1: the numpy path anew
            under_held = self._gimbal_rows is not None
            if not under_held and self._check_lam != self.lock_resolution:
                self._set_check_reach()
            previous = self._previous
            published = self._published
            # the rotation limit's step test (_limit_steps) in the same call
            max_step = self.max_step
            test = published is not None and bool(max_step) and max_step < np.pi
            if test and max_step != self._cos_of:
                self._cos_max_step = float(np.cos(max_step))
                self._cos_of = max_step
            # (the values also into ``out`` when it takes them: no copy after)
            dest = raw
            if out is not None:
                if out is not self._kernel_dest_of and out.__class__ is np.ndarray and \
                        out.dtype is _FLOAT64 and out.shape == raw.shape and \
                        out.flags.writeable:
                    self._kernel_dest_of = out
                if out is self._kernel_dest_of:
                    dest = out
            flags = 0 if previous is None else _KF_PREVIOUS
            if test:
                flags |= _KF_TEST
            if free is not None:
                flags |= _KF_FREE
            if under_held:
                flags |= _KF_HELD
            path = kernel(segment_rot, _EYE if gm_rot is None else gm_rot,
                          self._kernel_ints, self._kernel_floats, self._target_rows,
                          self._kernel_work, self._gy, self._value_buffers[k],
                          self._no_previous if previous is None else previous,
                          self._branch_chosen, self._branch_alt, self._check_d, raw, dest,
                          published if test else raw,
                          self._never_free if free is None else free,
                          self._cos_max_step, self._step, self._previous_alt,
                          self._held_mask if under_held else self._no_alt,
                          self.lock_resolution, flags)
            if path >= 0:
                self._steps_over = path >= 4
                path &= 3
                if path == 0:
                    self._previous = self._chosen_views[k]
                    self._previous_alt = self._no_alt
                elif path == 1:
                    self._previous = self._chosen_views[k]
                    self._previous_alt = self._cf_alt
                elif path == 2:
                    self._previous = self._branch_chosen
                    self._previous_alt = self._branch_alt
                else:
                    self._previous = self._branch_chosen
                    self._previous_alt = self._no_alt
                if test and self._quiet and not self._steps_over:
                    # _limit_steps_tested's usual frame (nothing held, no step over
                    # the limit) inline: one call fewer
                    self._raw = raw
                    self._raw_compiled = True
                    self._published = result = raw
                else:
                    result = self._limit_steps_tested(raw)
                if out is None:
                    return result.copy() if result is raw else result
                if result is not raw or dest is not out:
                    copyto(out, result)
                return out
        # Each fitted joint's target: its group's rotation relative to the group's parent.
        # (the gathers and products write into buffers and views made once:
        # _prepare_per_frame)
        if self.location_index >= 0:
            segment_rot.take(self._fit_pairs_loc, axis=0, out=self._pairs)
        else:
            frames = self._parent_frames
            frames[:-1] = segment_rot
            frames[-1] = _EYE if gm_rot is None else gm_rot
            frames.take(self._fit_pairs, axis=0, out=self._pairs)
        target = np.matmul(self._pairs_parent_t, self._pairs_child, out=self._target_fit)
        if self._multi.size:
            if self._split_plan is not None:
                self._split_in_place()
            else:
                self._split_multijoint(target)
        g = self._g
        if self._tb_take is not None:
            # Signed-permutation bases (every axis a +-x, y or z): the five entries of
            # basis^T target basis that the angles need are signed entries of target.
            self._target_rows.take(self._tb_take, out=g)
            np.multiply(g, self._tb_sign, out=g)
        else:
            local = np.matmul(np.matmul(self._basis_t, target), self._basis)
            np.multiply(local.reshape(self._n_fit, 9)[:, _TB_GATHER], _TB_SIGN, out=g)
        self._cur_target = target
        chosen = self._angles(g)
        if chosen is not self._chosen_views[k]:      # (the fast path wrote them there)
            self._chosen_views[k][...] = chosen
        # The output: the fitted angles and the rest values in one gather.
        self._value_buffers[k].take(self._out_take, out=raw)
        result = self._limit_steps(raw)
        if out is None:
            return result.copy() if result is raw else result
        copyto(out, result)
        return out

    def _split_in_place(self) -> None:
        """:meth:`_split_multijoint` on the target buffer when its first rows are the
        multijoint items, the sharing joints before the residual takers (as
        ``_build_fit`` orders them): the sharing joints' pieces are written over their
        rows, the takers' residuals over theirs, and the buffer's last row, the
        identity, stands for a missing neighbour. Every intermediate goes to a buffer or
        view made once (``_prepare_split``)."""
        # One product gives each sharing joint's unscaled own angles (its share of the
        # skew part w, in its basis), w and the trace less 1 (the target rows' constant
        # last column); then the rotation vector's scale angle / |w| (as _log: angle / s
        # -> 1/2 as s -> 0, w = 0 at s = 0).
        np.matmul(self._log_own, self._multi_column, out=self._log_g)
        s = np.matmul(self._log_w_row, self._log_w, out=self._log_ss)
        np.sqrt(s, out=s)
        s = self._log_s
        angle = np.arctan2(s, self._log_trace, out=self._log_angle)
        np.maximum(s, 1e-300, out=s)
        np.divide(angle, s, out=angle)
        own = np.multiply(self._log_unscaled, self._log_angle_column, out=self._own)
        np.cos(own, out=self._trig_cos)
        np.sin(own, out=self._trig_sin)
        # the products u_i v_j w_k (_trig_products) and the pieces they make
        np.multiply(self._trig_u, self._trig_v, out=self._trig_uv)
        np.multiply(self._trig_uv, self._trig_w, out=self._trig_uvw)
        np.matmul(self._trig_flat, self._split_coef, out=self._multi_out)
        # each taker's residual: before^T R_rel after^T, over its own row
        p = self._target.take(self._split_plan[2], axis=0, out=self._neighbours)
        np.matmul(p[0], p[1], out=self._around)   # before, then after, each taker
        residual = np.matmul(self._around_before_t, self._taker_rows,
                             out=self._residual_half)
        np.matmul(residual, self._around_after_t, out=self._taker_rows)

    def _split_multijoint(self, target: np.ndarray) -> None:
        """Replace the multijoint items' targets (their group's rotation) by their pieces.

        Multijoint groups: axis shares of the group's rotation vector; one joint of each
        group (its last one with the most DOF) takes what the others' shares leave:
        R_rel = before @ X @ after, so X = before^T R_rel after^T.
        """
        group_rel = target[self._multi_rows]      # may be a view: read before the write-back
        # Each sharing joint turns by its share about its own axes, in chain order, so
        # the piece is exactly what the joint can do and the residual stays exact.
        own = np.matmul(self._multi_own, _log(group_rel)[:, :, None])
        trig = self._multi_trig
        np.cos(own[:, :, 0], out=trig[:, :, 1])
        np.sin(own[:, :, 0], out=trig[:, :, 2])
        shared = np.matmul(_trig_products(trig), self._shared_coef).reshape(-1, 3, 3)
        pieces = self._pieces
        pieces[:-1] = shared
        p = pieces[self._taker_pieces]           # (2, 2 takers, 3, 3)
        around = np.matmul(p[0], p[1])           # before, then after, each taker
        t = len(self._takers)
        residual = np.matmul(np.matmul(around[:t].transpose(0, 2, 1), group_rel[self._takers]),
                             around[t:].transpose(0, 2, 1))
        pieces[self._takers] = residual
        target[self._multi_rows] = pieces[:-1]

    def _angles(self, g: np.ndarray) -> np.ndarray:
        """(n, 3) DOF angles of every fitted joint from the entries -r12, -r01, r22,
        r00, r02 of its local rotation r (``g``, (n, 5): the buffer ``_g``)."""
        n = self._n_fit
        np.arctan2(self._g_num, self._g_den, out=self._y_outer)
        clip(self._g_sin, -1.0, 1.0, out=self._sin_clip)
        np.arcsin(self._sin_clip_column, out=self._y_middle)
        # The usual frame in six calls: no held parent, no full joint near its lock
        # (|sin b| within the lock's threshold) and the first branch fits (below). Then
        # what follows gives the first branch, exactly. The check runs over the sine
        # beside the angles: (sin b, a, b, c, b) per joint, signs applied, against (its
        # threshold, the first-branch reaches; the second b, for _clamped_first, open).
        # Else, when no full joint is near its lock (nor a NaN sine), only the first
        # branch does not fit: straight to the branch choice.
        no_lock = False
        if self._gimbal_rows is None:
            if self._check_lam != self.lock_resolution:
                self._set_check_reach()
            k = self._buffer
            first = np.multiply(self._check, self._check_flip, out=self._check_rows[k])
            d = np.subtract(first, self._check_mid, out=self._check_d)
            np.abs(d, out=d)
            if _all(np.less_equal(d, self._check_reach, out=self._check_ok), axis=None):
                first = self._chosen_views[k]
                self._previous = first
                self._previous_alt = self._no_alt
                return first
            no_lock = bool(_all(self._check_ok_lock))
            # No lock near: the first branch (signs applied) and its |a - mid| are in
            # the fast check's buffers. A miss that only a clamp of the first branch
            # mends (a straight elbow's rounding past its limit) needs no branch choice.
            # (_clamped_first inline: one Python call less a frame)
            if no_lock and self._cf_bound is not None:
                np.subtract(self._check_d3, self._cf_h, out=self._cf_e)
                np.maximum(self._cf_e, 0.0, out=self._cf_p)
                np.matmul(self._cf_terms, self._cf_weights, out=self._cf_sums)
                if _all(np.greater(self._cf_sums, self._cf_bound, out=self._cf_ok),
                        axis=None):
                    first = self._chosen_views[k]
                    t = np.subtract(self._cf_centre, first, out=self._cf_t)
                    np.mod(t, _TWO_PI, out=t)
                    np.fmax(t, self._cf_low, out=t)
                    np.fmin(t, self._cf_high, out=t)
                    np.subtract(self._cf_centre, t, out=first)
                    self._previous = first
                    self._previous_alt = self._cf_alt
                    return first
        both = self._both
        angles = both[:n]
        angles[...] = self._y_angles
        if not no_lock:
            first = self._lock_and_first(g, angles)
            if first is not None:
                self._previous = first
                self._previous_alt = self._no_alt
                return first
            if self._cf_bound is not None:
                rows = self._check_rows[self._buffer]
                first = np.multiply(angles, self._flip, out=self._chosen_views[self._buffer])
                rows[:, 4] = rows[:, 2]
                d = np.subtract(rows[:, 1:], self._cf_mid, out=self._cf_d)
                np.abs(d, out=d)
                if self._clamped_first(first):
                    self._previous = first
                    self._previous_alt = self._cf_alt
                    return first
        # Both Tait-Bryan branches of every joint, signs fixed, clamped in one call; the
        # other branch wins for full 3-DOF joints when it fits the limits better (a
        # shoulder abducted past 90 degrees). The other branch is wrap(angles * (1, -1,
        # 1) + pi) = pi - mod(angles * (-1, 1, -1), 2 pi).
        alt = both[n:]
        np.multiply(angles, _NEG_ALT_SIGN, out=alt)
        np.mod(alt, _TWO_PI, out=alt)
        np.subtract(np.pi, alt, out=alt)
        both *= self._flip2
        if self._clamp_centre is not None:
            # _clamp of angles in [-pi, pi] for limits within [-pi, pi] (checked at
            # construction) in five calls: with t = mod(pi + centre - a, 2 pi), the
            # angle is inside its range when |pi - t| <= half the range; clamped = pi +
            # centre - clip(t, pi - half, pi + half) (the nearer limit around the
            # circle outside; a NaN angle goes to the upper limit, as in _clamp).
            clamped = self._clamp_t
            np.subtract(self._clamp_centre, both, out=clamped)
            np.mod(clamped, _TWO_PI, out=clamped)
            np.fmax(clamped, self._clamp_low, out=clamped)
            np.fmin(clamped, self._clamp_high, out=clamped)
            np.subtract(self._clamp_centre, clamped, out=clamped)
        else:
            clamped = _clamp(both, self._lo2, self._hi2, self._limit_gap)
        miss = np.subtract(clamped, both, out=self._miss_terms)
        np.abs(miss, out=miss)
        np.add.reduce(miss, axis=1, out=self._miss)
        miss_first = self._miss_first
        # The other branch counts for full 3-DOF joints only: + inf for the others.
        miss_alt = np.add(self._miss_alt, self._alt_penalty)
        use_alt = miss_alt + 1e-9 < miss_first
        gap = np.abs(miss_alt - miss_first)
        # Between branches that fit the limits equally, the one nearer the last frame's
        # angles: no flip to the other branch from one frame to the next.
        if self._previous is not None and float(np.fmin.reduce(gap)) <= 1e-9:
            tie = gap <= 1e-9
            jump = self._jump
            np.subtract(clamped.reshape(2, n, 3), self._previous, out=jump)
            _wrap_inplace(jump)
            np.abs(jump, out=jump)
            distance = np.add.reduce(jump, axis=2)
            tie &= distance[1] < distance[0]
            use_alt |= tie
        if clamped is self._clamp_t:
            chosen = _where(use_alt[:, None], self._clamp_alt, self._clamp_first)
        else:
            chosen = _where(use_alt[:, None], clamped[n:], clamped[:n])
        self._previous = chosen
        self._previous_alt = use_alt
        return chosen

    def _clamped_first(self, first: np.ndarray) -> bool:
        """Whether the branch choice (below in ``_angles``) would take the clamped first
        branch of every joint; then write it over ``first`` (n, 3), signs applied,
        exactly as the branch choice's clamp computes it. ``_cf_d`` holds |first - mid|
        and then |b + mid_b|.

        The branch choice takes the other branch of a full joint only when its miss is
        within 1e-9 of the first's or below (a tie between them also only then). Each
        branch's miss is the sum over the axes of the linear distance from the angle
        to the limit the clamp picks, at least the distance around the circle to the
        range: max(|v| - half, 0), v the angle's offset from mid wrapped to [-pi, pi].
        While |u| = |a - mid| < pi, v = u: the first branch's miss on that axis is
        max(|u| - half, 0) exactly; on the first and last axes the other branch's
        angle is a + pi, so its |v| = pi - |u| and its miss is at least max(pi - half
        - |u|, 0). On the middle axis the other angle is pi - b, offset pi - (b + mid)
        from mid, so its miss is at least max(pi - half - |b + mid|, 0) (also when
        |b + mid| > pi: then that is 0); b in [-pi/2, pi/2] with a middle range
        centred within pi/2 of 0 keeps |u| < pi there (other joints are not
        certified). On the first and last axes |u| < pi holds when the first
        branch's miss there, max(|u| - half, 0), stays below pi - half. So the first
        branch wins, beyond every tie, when (the other's lower bounds less the first's
        misses) exceeds ``_CF_MARGIN`` and each of those two misses stays below pi -
        half by it. Joints with fewer axes never take the other branch. A NaN fails the
        check (the branch choice handles it).
        """
        np.subtract(self._check_d3, self._cf_h, out=self._cf_e)
        np.maximum(self._cf_e, 0.0, out=self._cf_p)
        np.matmul(self._cf_terms, self._cf_weights, out=self._cf_sums)
        if not _all(np.greater(self._cf_sums, self._cf_bound, out=self._cf_ok), axis=None):
            return False
        # the five-call clamp of the branch choice, on the first branch's rows
        t = np.subtract(self._cf_centre, first, out=self._cf_t)
        np.mod(t, _TWO_PI, out=t)
        np.fmax(t, self._cf_low, out=t)
        np.fmin(t, self._cf_high, out=t)
        np.subtract(self._cf_centre, t, out=first)
        return True

    def _lock_and_first(self, g: np.ndarray, angles: np.ndarray) -> np.ndarray | None:
        """``angles`` near a lock (``_lock_combination``) and under held parents
        (``_continue_gimbal``) in place; then the first branch (signs applied) when it
        fits, else None."""
        if self._previous is not None:
            rows = self._gimbal_rows
            lam = self.lock_resolution
            near = None
            if lam > 0.0:
                full = self._full_rows
                at = np.greater(np.abs(g[full, 4]), 1.0 - 50.0 * lam * lam)  # eps < 10 lam
                if _any(at):
                    near = full[at]
                    self._lock_combination(near, g, angles)
            if rows is not None:
                self._continue_gimbal(g[rows, 4], angles, rows, _GIMBAL_LAMBDA2)
            if near is not None:
                if rows is not None:
                    near = near[~np.isin(near, rows)]
                if near.size:
                    self._continue_gimbal(g[near, 4], angles, near, lam * lam)
        # Every first-branch angle inside its limits, and the other branch of every
        # full joint certainly outside them (beyond 1e-9 on its first or last axis: see
        # _first_branch_fits): then the first branch is what the branch choice gives,
        # exactly.
        first = np.multiply(angles, self._flip)
        return first if self._first_branch_fits(first) else None

    def _set_check_reach(self) -> None:
        """The fast check's reaches (``_angles``) for the current ``lock_resolution``:
        a full joint's |sin b| at most 1 - 50 lambda^2 (not near its lock), the others'
        open; then the first branch's reaches."""
        lam = self.lock_resolution
        reach = self._check_reach
        reach[:, 1:4] = self._fit_reach
        reach[:, 0] = reach[:, 4] = np.inf
        if lam > 0.0:
            reach[self._full_rows, 0] = 1.0 - 50.0 * lam * lam
        self._check_lam = lam

    def _first_branch_fits(self, first: np.ndarray) -> bool:
        """Whether every fitted angle of the first branch (signs applied) lies within its
        limits and, for every full joint, the other branch misses its limits by more
        than 1e-9 on the narrower of its first and last axes, in four calls.

        There the other branch's angle is a + pi (a sign aside): for a inside [lo, hi]
        it lies pi - max(a - lo, hi - a) = pi - half - |a - mid| outside the range
        around the circle (its distance to the nearer limit, which the branch choice's
        miss is at least). So both hold when |a - mid| <= min(half, pi - half - 2e-9)
        on that axis and |a - mid| <= half on the others (axes a joint lacks: open).
        """
        d = np.subtract(first, self._fit_mid)
        np.abs(d, out=d)
        return bool(_all(np.less_equal(d, self._fit_reach), axis=None))

    def _lock_combination(self, rows: np.ndarray, g: np.ndarray, angles: np.ndarray
                          ) -> None:
        """Near the lock of ``rows`` the first and third angles' arctangents take ratios
        of entries that vanish there; their one determined combination a + sign(b) c is
        sign(b) atan2(r10, r11), well conditioned. Set it, moving both by half."""
        local = np.matmul(np.matmul(self._basis_t[rows], self._cur_target[rows]),
                          self._basis[rows])
        sign = np.where(g[rows, 4] < 0.0, -1.0, 1.0)
        phi = sign * np.arctan2(local[:, 1, 0], local[:, 1, 1])
        a = angles[rows, 0]
        c = angles[rows, 2]
        delta = (phi - (a + sign * c))[:, None]
        _wrap_inplace(delta)
        half = 0.5 * delta[:, 0]
        both = np.stack([a + half, c + sign * half], axis=1)
        _wrap_inplace(both)
        angles[rows, 0] = both[:, 0]
        angles[rows, 2] = both[:, 1]

    def _continue_gimbal(self, sin_b: np.ndarray, angles: np.ndarray,
                         rows: np.ndarray, lambda2: float) -> None:
        """Move the Tait-Bryan angles of ``rows`` (first branch, before the signs and
        limits) towards the last frame's along the direction the gimbal lock leaves
        undetermined (module doc: held parents).

        At b = +-pi/2 only a + sign(b) c is determined; moving a by e and c by
        -sign(b) e turns the rotation by about e * eps (eps = sqrt(2 - 2 |sin b|), the
        angle from the lock). The move minimises eps^2 (e - 0)^2 + lambda^2 (e - e_last)^2:
        e = w e_last with w = lambda^2 / (eps^2 + lambda^2). The orientation moves by at
        most about the held parent's own error; the DOF by at most twice as much
        instead of that error / eps.
        """
        previous = self._previous[rows] * self._flip[rows]        # without the signs
        alt = self._previous_alt[rows]
        if alt.any():                                              # back to the first branch
            previous[alt] = previous[alt] * _NEG_MIDDLE + _FROM_ALT
        s = np.minimum(np.maximum(sin_b, -1.0), 1.0)
        sign = np.where(s < 0.0, -1.0, 1.0)
        w = lambda2 / (2.0 * (1.0 - np.abs(s)) + lambda2)
        delta = previous[:, ::2] - angles[rows][:, ::2]
        _wrap_inplace(delta)
        # the undetermined direction's difference, wrapped as one angle: the other branch
        # (a + pi, pi - b, c + pi) of the same rotation is the same point on it
        free = (delta[:, 0] - sign * delta[:, 1])[:, None]
        _wrap_inplace(free)
        e = 0.5 * w * free[:, 0]
        moved = angles[rows]
        moved[:, 0] += e
        moved[:, 2] -= sign * e
        wrapped = moved[:, ::2].copy()
        _wrap_inplace(wrapped)
        moved[:, ::2] = wrapped
        angles[rows] = moved

    def _build_fit(self, groups: list[list[int]], shares: Mapping[str, float],
                   slot_of: dict[int, int]) -> None:
        """Per fitted joint: its group, basis, angle signs, limits, shares, output slots."""
        sk = self.skeleton
        # (group, joint, position in the group, takes the group's residual)
        items: list[tuple[int, int, int, bool]] = []
        for g, chain in enumerate(groups):
            if g == self.location_index:
                continue
            active = [j for j in chain if self._share_of(sk.joints[j].name, shares) > 0]
            if len(active) > 3:
                raise SolverError(
                    f"segment {self.segments[g]!r}: {len(active)} joints share one sensor "
                    "pair; at most 3 are supported (set some shares to 0)")
            sizes_here = [len(sk.joints[j].dofs) for j in active]
            rest_taker = max(range(len(active)), key=lambda p: (sizes_here[p], p),
                             default=0)
            for pos, j in enumerate(active):
                items.append((g, j, pos, pos == rest_taker))
        sizes = {g: sum(1 for it in items if it[0] == g) for g, *_ in items}
        # Rows: the multijoint groups' sharing joints, then their residual takers, then
        # the single joints (the split's pieces and residuals are then contiguous rows).
        items.sort(key=lambda it: 2 if sizes[it[0]] == 1 else 1 if it[3] else 0)
        n = len(items)
        self._n_fit = n
        self._group = np.array([it[0] for it in items], dtype=np.intp)
        self._multi = np.array([i for i, it in enumerate(items) if sizes[it[0]] > 1],
                               dtype=np.intp)
        self._basis = np.zeros((n, 3, 3))
        self._flip = np.ones((n, 3))
        self._limits = np.zeros((n, 3, 2))
        self._slots = np.zeros((n, 3), dtype=np.intp)
        self._mask = np.zeros((n, 3), dtype=bool)
        self._full = np.zeros(n, dtype=bool)
        share = np.zeros((n, 3, 3))
        axis_weight: dict[int, np.ndarray] = {}
        for g, j, _, _ in items:
            w = self._share_of(sk.joints[j].name, shares)
            axes = sk.dof_axes[sk.joints[j].dofs]
            axis_weight[g] = axis_weight.get(g, np.zeros(3)) + w * np.abs(axes).sum(axis=0)
        for i, (g, j, _, _) in enumerate(items):
            dofs = sk.joints[j].dofs
            axes = sk.dof_axes[dofs]
            k = len(dofs)
            basis, flip = _basis(axes)
            self._basis[i] = basis
            self._flip[i, :k] = flip
            self._limits[i, :k] = sk.dof_limits[dofs]
            self._limits[i, k:] = 0.0
            self._slots[i, :k] = [slot_of[int(d)] for d in dofs]
            self._mask[i, :k] = True
            self._full[i] = k == 3
            w = self._share_of(sk.joints[j].name, shares)
            total = np.maximum(axis_weight[g], 1e-12)
            share[i] = sum(w * np.outer(a, a) / float(np.abs(a) @ total) for a in axes)
        self._basis_t = np.swapaxes(self._basis, -1, -2).copy()
        self._previous: np.ndarray | None = None
        self._previous_alt = np.zeros(n, dtype=bool)
        # solve(held=): the full joints under held sensors (cached per held set)
        self._gimbal_rows: np.ndarray | None = None
        self._held_rows = np.zeros(0, dtype=np.intp)
        self._held_key: bytes | None = None
        self._flip2 = np.concatenate([self._flip, self._flip])
        self._lo2 = np.concatenate([self._limits[..., 0], self._limits[..., 0]])
        self._hi2 = np.concatenate([self._limits[..., 1], self._limits[..., 1]])
        self._out_slots = self._slots[self._mask]
        self._share = share
        self._multi_group = self._group[self._multi]
        self._multi_share = share[self._multi]
        self._multi_basis = self._basis[self._multi]
        self._multi_basis_t = self._basis_t[self._multi]
        # Per multijoint item: indices (into the multijoint pieces; len(multi) is the
        # identity) of the joints before and after it in its group, and whether it is
        # the group's residual taker.
        multi_pos = {int(i): m for m, i in enumerate(self._multi)}
        identity = len(self._multi)
        self._before = np.full((len(self._multi), 2), identity, dtype=np.intp)
        self._after = np.full((len(self._multi), 2), identity, dtype=np.intp)
        self._takes_rest = np.array([items[int(i)][3] for i in self._multi], dtype=bool)
        for m, i in enumerate(self._multi):
            g, _, pos, _ = items[int(i)]
            mates = sorted((items[x][2], multi_pos[x]) for x in range(n)
                           if items[x][0] == g and x != int(i))
            earlier = [k for p, k in mates if p < pos]
            later = [k for p, k in mates if p > pos]
            self._before[m, : len(earlier)] = earlier
            self._after[m, : len(later)] = later
        self._prepare_per_frame()

    def _prepare_per_frame(self) -> None:
        """Constant index arrays, matrices and buffers of the per-frame path."""
        n = self._n_fit
        s_count = len(self.nodes)
        fit_parent = self.parent_index[self._group]
        # Per fitted joint, the sensor its group hangs from (the location sensor for the
        # groups under the GM frame; the last entry, never held, when that is not sensed).
        self._fit_parent_sensor = np.where(
            fit_parent >= 0, fit_parent,
            self.location_index if self.location_index >= 0 else s_count)
        self._held_sensors = np.zeros(s_count + 1, dtype=bool)
        self._fit_pairs = np.concatenate([np.where(fit_parent < 0, s_count, fit_parent),
                                          self._group])
        self._fit_pairs_loc = np.concatenate([
            np.where(fit_parent < 0, self.location_index, fit_parent), self._group])
        self._parent_frames = np.empty((s_count + 1, 3, 3))
        m = len(self._multi)
        # own angles = basis^T (share @ log(R_rel)), one matrix per multijoint item.
        self._multi_own = np.einsum("nji,njk->nik", self._multi_basis, self._multi_share)
        self._multi_trig = np.ones((m, 3, 3))      # per angle: 1, cos, sin
        # Flattened R_rel -> (own angles before the scale, w, trace) per item.
        log_t = _LOG_MAP.T                              # (4, 9): w, trace
        self._log_own = np.concatenate([np.matmul(self._multi_own, log_t[:3]),
                                        np.broadcast_to(log_t, (m, 4, 9))], axis=1)
        # basis @ Rx Ry Rz @ basis^T as a linear map of the trigonometric products.
        self._shared_coef = np.einsum("krs,npr,nqs->nkpq", _XYZ_COEF.reshape(27, 3, 3),
                                      self._multi_basis, self._multi_basis).reshape(m, 27, 9)
        # The multijoint items' rows of the targets: a slice when contiguous (the usual
        # case: groups come first), cheaper than an index array.
        rows = self._multi
        contiguous = m > 0 and np.array_equal(rows, np.arange(rows[0], rows[0] + m))
        self._multi_rows = slice(int(rows[0]), int(rows[0]) + m) if contiguous else rows
        self._pieces = np.empty((m + 1, 3, 3))
        self._pieces[m] = _EYE
        takers = np.flatnonzero(self._takes_rest)
        self._takers = takers
        self._taker_pieces = np.stack([
            np.concatenate([self._before[takers, 0], self._after[takers, 0]]),
            np.concatenate([self._before[takers, 1], self._after[takers, 1]])])
        self._both = np.empty((2 * n, 3))
        self._alt_penalty = np.where(self._full, 0.0, np.inf)
        # _first_branch_fits: per angle the middle of its range and how far from it the
        # angle may be (half the range; on the margin axis of a full joint, the narrower
        # of its first and last, also the other branch's margin; axes a joint lacks open)
        lo, hi = self._limits[..., 0], self._limits[..., 1]
        self._fit_mid = np.where(self._mask, (lo + hi) / 2.0, 0.0)
        half = (hi - lo) / 2.0
        reach = np.where(self._mask, half, np.inf)
        axis = np.where(half[:, 2] < half[:, 0], 2, 0)
        rows = np.flatnonzero(self._full)
        self._full_rows = rows
        reach[rows, axis[rows]] = np.minimum(half[rows, axis[rows]],
                                             _ALT_MARGIN - half[rows, axis[rows]])
        self._fit_reach = reach
        self._no_alt = np.zeros(n, dtype=bool)
        # The targets, one row per fitted joint and the identity last, each row's 9
        # entries followed by a constant 1 (the log map's trace less 1 in one product).
        self._target_rows = np.zeros((n + 1, 10))
        self._target_rows[:, 9] = 1.0
        self._target = self._target_rows[:, :9].reshape(n + 1, 3, 3)    # a view
        self._target[n] = _EYE
        self._target_fit = self._target[:n]
        self._pairs = np.empty((2 * n, 3, 3))
        self._pairs_parent_t = self._pairs[:n].transpose(0, 2, 1)
        self._pairs_child = self._pairs[n:]
        # (n, 5) the Tait-Bryan entries, then |the middle angle's sine| beside the angles
        # (``_angles``): one (n, 8) buffer, the entries' last column shared
        self._gy = np.zeros((n, 9))
        self._g = self._gy[:, :5]
        self._g_num = self._gy[:, 0:2]
        self._g_den = self._gy[:, 2:4]
        self._g_sin = self._gy[:, 4]
        self._check = self._gy[:, 4:]
        self._y_angles = self._gy[:, 5:8]
        self._y_outer = self._gy[:, 5:8:2]
        self._y_middle = self._gy[:, 6::2]             # b, and again in the last column
        self._sin_clip = np.empty(n)
        self._sin_clip_column = self._sin_clip[:, None]
        # the fast check's |(sin b, a, b, c, b) - (0, mid, -mid_b)| (contiguous: the
        # fast check's calls are slower on a strided view)
        self._check_d = np.zeros((n, 5))
        self._cf_d = self._check_d[:, 1:]
        self._check_d3 = self._check_d[:, None, :]
        self._check_ok = np.empty((n, 5), dtype=bool)
        self._check_ok_lock = self._check_ok[:, 0]
        self._check_flip = np.concatenate([np.ones((n, 1)), self._flip, self._flip[:, 1:2]],
                                          axis=1)
        self._check_lam: float | None = None
        self._check_reach = np.empty((n, 5))
        # (the second b against -mid: |b + mid|, _clamped_first's other-branch bound)
        self._check_mid = np.concatenate([np.zeros((n, 1)), self._fit_mid,
                                          -self._fit_mid[:, 1:2]], axis=1)
        self._cf_mid = self._check_mid[:, 1:]
        # In-place split plan: multijoint items first (rows 0..m-1), their takers, and
        # the neighbours before / after each taker as target rows (n: the identity).
        self._split_plan = None
        if m and isinstance(self._multi_rows, slice) and self._multi_rows.start == 0 \
                and np.array_equal(takers, np.arange(m - len(takers), m)):
            to_row = np.append(self._multi, n)          # multijoint piece index -> row
            self._split_plan = (slice(0, m), self._multi[takers], to_row[self._taker_pieces])
            self._prepare_split(m, len(takers))
        # Output gather: (fitted angles (n, 3) flat, then the rest values) -> scope slots.
        take = 3 * n + np.arange(len(self.rest_values))
        flat = np.flatnonzero(self._mask.reshape(-1))
        take[self._out_slots] = flat
        # Double-buffered: each buffer holds the fast check's (sin b, a, b, c, b) rows
        # (``_angles`` writes them in place, the angles are columns 1..3), then the rest
        # values; a solve writes into the buffer the last frame's angles
        # (``_previous``) do not view.
        self._value_buffers = [np.concatenate([np.zeros(5 * n), self.rest_values])
                               for _ in range(2)]
        self._check_rows = [b[: 5 * n].reshape(n, 5) for b in self._value_buffers]
        self._chosen_views = [rows[:, 1:4] for rows in self._check_rows]
        self._out_take = np.where(take < 3 * n, 5 * (take // 3) + 1 + take % 3,
                                  take + 2 * n)
        self._buffer = 0
        # The raw values (the rotation limit's reference, ``_raw``): three buffers, a
        # solve writes into one that neither ``_raw`` nor ``_published`` is.
        self._raw_buffers = [np.empty(len(self.rest_values)) for _ in range(3)]
        self._jump = np.empty((2, n, 3))
        self._never = np.zeros(n, dtype=bool)
        self._limit_gap = np.empty((2, 2 * n, 3))
        # Signed-permutation bases: the five Tait-Bryan entries of basis^T target basis
        # as signed entries of target (flat indices into target, signs with the
        # numerators' negation).
        self._tb_take: np.ndarray | None = None
        self._tb_sign = np.empty((n, 5))
        perm = np.argmax(np.abs(self._basis), axis=1)             # (n, 3): column -> row
        sign = np.take_along_axis(self._basis, perm[:, None, :], axis=1)[:, 0, :]
        if n and np.array_equal(np.abs(sign), np.ones((n, 3))) and np.allclose(
                np.abs(self._basis).sum(axis=1), 1.0, atol=0.0):
            rows, cols = _TB_GATHER // 3, _TB_GATHER % 3
            pr, pc = perm[:, rows], perm[:, cols]                 # (n, 5)
            # (n, 5) indices into the flat (n + 1, 10) target rows
            self._tb_take = np.arange(n)[:, None] * 10 + pr * 3 + pc
            self._tb_sign = sign[:, rows] * sign[:, cols] * _TB_SIGN
        # The five-call clamp when every limit lies in [-pi, pi].
        lo, hi = self._lo2, self._hi2
        self._clamp_centre: np.ndarray | None = None
        if (lo >= -np.pi).all() and (hi <= np.pi).all() and (lo <= hi).all() \
                and (hi - lo < _TWO_PI).all():
            half = (hi - lo) / 2.0
            self._clamp_centre = np.pi + (lo + hi) / 2.0
            self._clamp_low = np.pi - half
            self._clamp_high = np.pi + half
            self._clamp_t = np.empty((2 * n, 3))
            self._clamp_first = self._clamp_t[:n]
            self._clamp_alt = self._clamp_t[n:]
        # _clamped_first: the first branch's clamp (the five-call clamp's first rows) and
        # the bound its |a - mid| (first and last axes) and misses must stay below
        self._cf_bound: np.ndarray | None = None
        if self._clamp_centre is not None:
            self._cf_centre = self._clamp_centre[:n]
            self._cf_low = self._clamp_low[:n]
            self._cf_high = self._clamp_high[:n]
            self._cf_t = np.empty((n, 3))
            half = (self._hi2[:n] - self._lo2[:n]) / 2.0
            mid = (self._hi2[:n] + self._lo2[:n]) / 2.0
            # per joint (n, 2, 2, 5): e = the fast check's |(sin b, a, b, c, b) - (0,
            # mid, -mid_b)| less (0, half, 0) (the first row) and less (0, pi - half_a,
            # 0, pi - half_c, pi - half_b) (the second), then p = max(e, 0); columns
            # without a term weigh nothing
            self._cf_terms = np.zeros((n, 20))
            parts = self._cf_terms.reshape(n, 2, 2, 5)
            self._cf_e, self._cf_p = parts[:, 0], parts[:, 1]
            self._cf_h = np.zeros((n, 2, 5))
            self._cf_h[:, 0, 1:4] = half
            self._cf_h[:, 1, 1:4] = np.pi - half
            self._cf_h[:, 1, [2, 4]] = self._cf_h[:, 1, [4, 2]]
            # (n, 3) sums: the other branch's per-axis misses at least (p - e of the
            # second rows) less the first's (p of the first rows); then the first's
            # misses on the first and the last axis alone, negated
            weights = np.zeros((2, 2, 5, 3))
            weights[1, 0, 1:4, 0] = -1.0
            weights[1, 1, [1, 3, 4], 0] = 1.0
            weights[0, 1, [1, 3, 4], 0] = -1.0
            weights[1, 0, 1, 1] = -1.0
            weights[1, 0, 3, 2] = -1.0
            self._cf_weights = weights.reshape(20, 3)
            self._cf_sums = np.empty((n, 3))
            self._cf_ok = np.empty((n, 3), dtype=bool)
            full = self._full
            bound = np.full((n, 3), -np.inf)
            bound[full, 0] = _CF_MARGIN
            bound[full, 1] = _CF_MARGIN - (np.pi - half[full, 0])
            bound[full, 2] = _CF_MARGIN - (np.pi - half[full, 2])
            # a middle range centred beyond +-(pi/2 - 1e-6) could put b pi or more from
            # its middle, where the linear miss is not the circular one: not certified
            bound[full & (np.abs(mid[:, 1]) >= np.pi / 2.0 - 1e-6), 0] = np.inf
            self._cf_bound = bound
        #: _previous_alt after a _clamped_first solve (all False; its own array, so a
        #: probe can tell the paths apart)
        self._cf_alt = np.zeros(n, dtype=bool)
        self._miss_terms = np.empty((2 * n, 3))
        self._miss = np.empty(2 * n)
        self._miss_first = self._miss[:n]
        self._miss_alt = self._miss[n:]
        self._prepare_kernels()

    def _prepare_kernels(self) -> None:
        """The compiled kernel of the per-frame path (``mocapd.jit``: ``_solve_kernel``)
        and its arguments; None where the numpy operations run (JIT off, or a layout
        the kernel does not take: bases other than signed permutations, limits beyond
        [-pi, pi], a multijoint split not in place)."""
        n = self._n_fit
        self._solve_kernel = None
        if not n or self._cf_bound is None or self._tb_take is None or (
                self._multi.size and self._split_plan is None):
            return
        kernel = _solve_kernel.compiled()
        if kernel is None:
            return
        if self.location_index >= 0:
            pairs, gm_index = self._fit_pairs_loc, -1     # (the pairs never name the GM)
        else:
            pairs, gm_index = self._fit_pairs, len(self.nodes)
        if self._split_plan is not None:
            log_own, split_coef = self._log_own, self._split_coef
            neighbours = self._split_plan[2]
        else:
            log_own, split_coef = np.zeros((0, 7, 10)), np.zeros((0, 27, 9))
            neighbours = np.zeros((2, 0), dtype=np.intp)
        consts = np.zeros((n, _K_WIDTH))
        consts[:, _K_FLIP5:_K_FLIP5 + 5] = self._check_flip
        consts[:, _K_MID5:_K_MID5 + 5] = self._check_mid
        consts[:, _K_CF_H:_K_CF_H + 10] = self._cf_h.reshape(n, 10)
        consts[:, _K_CF_BOUND:_K_CF_BOUND + 3] = self._cf_bound
        consts[:, _K_FLIP:_K_FLIP + 3] = self._flip
        for column, both in ((_K_CENTRE, self._clamp_centre), (_K_LOW, self._clamp_low),
                             (_K_HIGH, self._clamp_high)):
            consts[:, column:column + 3] = both[:n]
            consts[:, column + 3:column + 6] = both[n:]
        consts[:, _K_PENALTY] = self._alt_penalty
        consts[:, _K_FULL] = self._full
        consts[:, _K_FIT_MID:_K_FIT_MID + 3] = self._fit_mid
        consts[:, _K_FIT_REACH:_K_FIT_REACH + 3] = self._fit_reach
        # The set-up tables in two arguments (each argument of a kernel call costs
        # about 1 us on a cold frame): _solve_kernel takes its views at the offsets
        # the header's counts give (_kernel_tables).
        self._kernel_ints, self._kernel_floats = _kernel_tables(
            pairs, gm_index, neighbours, self._tb_take, self._out_take, log_own,
            split_coef, self._tb_sign, consts, self._cf_weights, self._check_reach)
        # (the fast check's reaches, set in place for each lock_resolution: a view of
        # the kernel's table from now on)
        self._check_reach = self._kernel_floats[-5 * n:].reshape(n, 5)
        self._check_lam = None
        # the work vector (_K_WORK + 9 per neighbour product), then the scratch rows
        # (n, 11)
        self._kernel_work = np.empty(_K_WORK + 9 * neighbours.shape[1] + 11 * n)
        # the branch choice's angles and winners (``_previous`` and ``_previous_alt``
        # after a branch choice of the kernel), its work rows, and the last frame's
        # angles before the first
        self._branch_chosen = np.zeros((n, 3))
        self._branch_alt = np.zeros(n, dtype=bool)
        self._no_previous = np.zeros((n, 3))
        self._never_free = np.zeros(len(self.rest_values), dtype=bool)
        self._steps_over = False
        #: the ``out`` array _solve_kernel may write the values into (float64, its
        #: length), checked once per array
        self._kernel_dest_of: np.ndarray | None = None
        self._solve_kernel = kernel


    def _prepare_split(self, m: int, t: int) -> None:
        """Buffers and views of :meth:`_split_in_place` (``m`` multijoint items, the
        target's first rows, the last ``t`` of them the takers)."""
        q = m - t                     # the sharing joints: rows 0 .. q - 1
        # the log map's product reads the rows' constant 1: the trace less 1 directly
        log_own = np.zeros((q, 7, 10))
        log_own[:, :, :9] = self._log_own[:q]
        log_own[:, 6, 9] = -1.0
        self._log_own = log_own
        self._multi_column = self._target_rows[:q].reshape(q, 10, 1)
        self._log_g = np.empty((q, 7, 1))
        self._log_w = self._log_g[:, 3:6]
        self._log_w_row = self._log_w.transpose(0, 2, 1)
        self._log_ss = np.empty((q, 1, 1))
        self._log_s = self._log_ss.reshape(q)
        self._log_trace = self._log_g[:, 6, 0]
        self._log_unscaled = self._log_g[:, :3, 0]
        self._log_angle = np.empty(q)
        self._log_angle_column = self._log_angle[:, None]
        self._own = np.empty((q, 3))
        trig = np.ones((q, 3, 3))                  # per angle: 1, cos, sin
        self._trig_cos = trig[:, :, 1]
        self._trig_sin = trig[:, :, 2]
        self._trig_u = trig[:, 0, :, None, None]
        self._trig_v = trig[:, 1, None, :, None]
        self._trig_w = trig[:, 2, None, None, :]
        self._trig_uv = np.empty((q, 3, 3, 1))
        self._trig_uvw = np.empty((q, 3, 3, 3))
        self._trig_flat = self._trig_uvw.reshape(q, 1, 27)
        self._split_coef = self._shared_coef[:q]
        self._multi_out = self._target_rows[:q, :9].reshape(q, 1, 9)
        self._taker_rows = self._target[q:m]
        self._neighbours = np.empty((2, 2 * t, 3, 3))
        self._around = np.empty((2 * t, 3, 3))
        self._around_before_t = self._around[:t].transpose(0, 2, 1)
        self._around_after_t = self._around[t:].transpose(0, 2, 1)
        self._residual_half = np.empty((t, 3, 3))

_NEG_ALT_SIGN = np.array([-1.0, 1.0, -1.0])
# The other Tait-Bryan branch (a + pi, pi - b, c + pi) back to the first one.
_NEG_MIDDLE = np.array([1.0, -1.0, 1.0])
_FROM_ALT = np.array([-np.pi, np.pi, -np.pi])
#: lambda^2 of the gimbal-lock continuity under a held parent: lambda = 0.25 rad, so a
#: held parent's error turns the DOF by at most twice as much (``_continue_gimbal``).
_GIMBAL_LAMBDA2 = 0.25 ** 2
_TWO_PI = 2.0 * np.pi
# Flattened 3x3 matrix -> the skew-symmetric part w = r[(2,1),(0,2),(1,0)] -
# r[(1,2),(2,0),(0,1)], and the trace.
_LOG_MAP = np.zeros((9, 4))
_LOG_MAP[[7, 2, 3], [0, 1, 2]] = 1.0
_LOG_MAP[[5, 6, 1], [0, 1, 2]] = -1.0
_LOG_MAP[[0, 4, 8], 3] = 1.0
# Flat indices for the Tait-Bryan angles: r12, r01 (negated numerators), r22, r00, r02.
_TB_GATHER = np.array([5, 1, 8, 0, 2])
_TB_SIGN = np.array([-1.0, -1.0, 1.0, 1.0, 1.0])
#: _first_branch_fits: the other branch misses by pi - reach > 1e-9 (with room for the
#: rounding of reach)
_ALT_MARGIN = np.pi - 2e-9
#: _clamped_first: the other branch misses by more than the first plus this (beyond the
#: branch choice's 1e-9, with room for the rounding of both misses)
_CF_MARGIN = 1e-8


def _xyz_coefficients() -> np.ndarray:
    """(27, 9): Rx(a) Ry(b) Rz(c), flattened, as a linear map of the products
    u_i v_j w_k with u = (1, cos a, sin a), v = (1, cos b, sin b), w = (1, cos c, sin c)."""
    coef = np.zeros((3, 3, 3, 9))
    one, cos, sin = 0, 1, 2
    terms = {  # entry: [(sign, a factor, b factor, c factor)]
        0: [(1, one, cos, cos)], 1: [(-1, one, cos, sin)], 2: [(1, one, sin, one)],
        3: [(1, cos, one, sin), (1, sin, sin, cos)],
        4: [(1, cos, one, cos), (-1, sin, sin, sin)],
        5: [(-1, sin, cos, one)],
        6: [(1, sin, one, sin), (-1, cos, sin, cos)],
        7: [(1, sin, one, cos), (1, cos, sin, sin)],
        8: [(1, cos, cos, one)],
    }
    for entry, products in terms.items():
        for sign, i, j, k in products:
            coef[i, j, k, entry] = sign
    return coef.reshape(27, 9)


_XYZ_COEF = _xyz_coefficients()


def _same_values(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether raw values of the compiled solve and of the numpy path are those of the
    same input (the rotation limit's "the same input again"): equal to
    ``_KERNEL_ATOL`` (no NaN, as np.equal has it)."""
    return bool(np.max(np.abs(a - b)) <= _KERNEL_ATOL)


def _wrap_inplace(a: np.ndarray) -> None:
    """Wrap angles to (-pi, pi] in place: pi - mod(pi - a, 2 pi)."""
    np.subtract(np.pi, a, out=a)
    np.mod(a, _TWO_PI, out=a)
    np.subtract(np.pi, a, out=a)


def _clamp(a: np.ndarray, lo: np.ndarray, hi: np.ndarray,
           gap: np.ndarray | None = None) -> np.ndarray:
    """Angles in (-pi, pi] brought into [lo, hi], outside values to the nearer limit
    around the circle (so -170 degrees meets a [0, 150] range as 150, not 0).

    ``gap``: an optional work buffer of shape (2,) + the broadcast shape.
    """
    if gap is None:
        gap = np.empty((2,) + np.broadcast_shapes(a.shape, lo.shape, hi.shape))
    np.subtract(lo, a, out=gap[0])
    np.subtract(a, hi, out=gap[1])
    inside = np.maximum(gap[0], gap[1]) <= 0.0     # lo <= a <= hi
    _wrap_inplace(gap)
    np.abs(gap, out=gap)
    return np.where(inside, a, np.where(gap[0] <= gap[1], lo, hi))


def _tait_bryan_xyz(r: np.ndarray, out: np.ndarray) -> None:
    """Angles (n, 3) into ``out`` with r = Rx(a) Ry(b) Rz(c), b in [-pi/2, pi/2]."""
    g = r.reshape(len(r), 9)[:, _TB_GATHER]
    np.arctan2(np.negative(g[:, :2]), g[:, 2:4], out=out[:, ::2])
    np.arcsin(np.minimum(np.maximum(g[:, 4], -1.0), 1.0), out=out[:, 1])


def _trig_products(trig: np.ndarray) -> np.ndarray:
    """(n, 1, 27) products u_i v_j w_k of the rows of ``trig`` (n, 3, 3)."""
    prod = trig[:, 0, :, None, None] * trig[:, 1, None, :, None] * trig[:, 2, None, None, :]
    return prod.reshape(len(trig), 1, 27)


def _log(r: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotations away from pi (joint rotations within limits)."""
    g = r.reshape(len(r), 9) @ _LOG_MAP            # w (skew part), trace
    w = g[:, :3]
    s = np.sqrt(np.einsum("ij,ij->i", w, w))
    angle = np.arctan2(s, g[:, 3] - 1.0)
    # angle / s -> 1/2 as s -> 0 (below 1e-12 the same to 1e-24 times w); s = 0: w = 0
    angle /= np.maximum(s, 1e-300)
    return w * angle[:, None]


# -- compiled kernel (mocapd.jit) ----------------------------------------------------------
#
# The whole usual solve in one call: the numpy path's operations in its order, but the
# matrix products as plain sums (numpy's go through BLAS or its own loops, summing in
# another order, maybe fused) and the arc tangents and arc sines of the C library (numpy
# has its own, vectorised ones): the values agree with the numpy path's to about 1e-14,
# not bit for bit (tests/mocap/test_solver_jit.py).

#: _solve_kernel's integer table: a header (its length, the sharing joints, the
#: neighbour products, the output slots, the GM's index), then the pairs, neighbours,
#: entries' indices and output gather
_KT_HEADER = 5
#: _solve_kernel's flags
_KF_PREVIOUS, _KF_TEST, _KF_FREE, _KF_HELD = 1, 2, 4, 8


def _kernel_tables(pairs: np.ndarray, gm_index: int, neighbours: np.ndarray,
                   entries_take: np.ndarray, take: np.ndarray, log_own: np.ndarray,
                   split_coef: np.ndarray, entries_sign: np.ndarray, consts: np.ndarray,
                   weights: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """_solve_kernel's set-up tables, made once per solver: the integer one (the header,
    ``_KT_HEADER`` entries, then ``pairs`` (2n), ``neighbours`` (2, t2), ``entries_take``
    (n, 5) and the output gather ``take``, flat) and the float one (``log_own`` (q, 7,
    10), ``split_coef`` (q, 27, 9), ``entries_sign`` (n, 5), ``consts`` (n, _K_WIDTH),
    ``weights`` (20, 3), ``reach`` (n, 5), flat)."""
    header = [_KT_HEADER, len(log_own), neighbours.shape[1], len(take), gm_index]
    ints = np.concatenate([np.array(header), pairs, neighbours.reshape(-1),
                           entries_take.reshape(-1), take]).astype(np.intp)
    floats = np.concatenate([log_own.reshape(-1), split_coef.reshape(-1),
                             entries_sign.reshape(-1), consts.reshape(-1),
                             weights.reshape(-1), reach.reshape(-1)]).astype(np.float64)
    return ints, floats


# Per fitted joint, the constants of _solve_kernel: column offsets into one (n, 52) row.
_K_FLIP5, _K_MID5, _K_CF_H, _K_CF_BOUND, _K_FLIP = 0, 5, 10, 20, 23
_K_CENTRE, _K_LOW, _K_HIGH, _K_PENALTY = 26, 32, 38, 44
_K_FULL, _K_FIT_MID, _K_FIT_REACH = 45, 46, 49
_K_WIDTH = 52
#: _solve_kernel's work vector: the products (27), the log map's row (7), a product's
#: half (9), then the takers' neighbour products (18 per taker)
_K_WORK = 43
#: |sin b| beyond which _solve_kernel leaves the frame to the numpy path (cos b < 1e-3,
#: b within 0.06 degrees of +-90): there the arc tangents of the first and third angles
#: and the arc sine turn the products' last-bit differences (1e-16) into more than
#: 1e-13, and at the lock itself into anything (a joint of 2 DOF, or a full joint with
#: ``lock_resolution`` 0 or below 1e-4, is decomposed exactly there)
_KERNEL_SIN_LIMIT = 1.0 - 5e-7
#: a decision of _solve_kernel this near its threshold (an angle on a limit to 1e-11
#: rad, a tie of the branches' misses, a step of max_step) is left to the numpy path:
#: the kernel's values differ from numpy's by up to about 1e-13 (the products' sums,
#: libm's arc tangents), which could tip it
_KERNEL_TIE = 1e-11
#: the compiled solve's values against the numpy path's: within this
_KERNEL_ATOL = 1e-12


@jit.njit("intp(Array(float64, 3, 'A', readonly=True), Array(float64, 2, 'A', readonly=True),"
          " intp[::1], float64[::1], float64[:, ::1], float64[::1], float64[:, ::1],"
          " float64[::1], Array(float64, 2, 'A', readonly=True), float64[:, ::1],"
          " boolean[::1], float64[:, ::1], float64[::1], Array(float64, 1, 'A'),"
          " Array(float64, 1, 'A', readonly=True), Array(boolean, 1, 'A', readonly=True),"
          " float64, float64[::1], Array(boolean, 1, 'A', readonly=True),"
          " Array(boolean, 1, 'A', readonly=True), float64, intp)")
def _solve_kernel(segment_rot: np.ndarray, gm_rot: np.ndarray, ints: np.ndarray,
                  floats: np.ndarray, target_rows: np.ndarray, work: np.ndarray,
                  gy: np.ndarray, values: np.ndarray, previous: np.ndarray,
                  chosen: np.ndarray, chosen_alt: np.ndarray, check_d: np.ndarray,
                  raw: np.ndarray, dest: np.ndarray, published: np.ndarray,
                  free: np.ndarray, cos_max_step: float, step: np.ndarray,
                  previous_alt: np.ndarray, held: np.ndarray, lock_resolution: float,
                  flags: int) -> int:
    """:meth:`OrientationSolver.solve` of a frame from the sensors' orientations to the
    output and the rotation limit's step test, in one call.

    The set-up tables are ``ints`` and ``floats`` (:func:`_kernel_tables`; the fast
    check's ``reach`` the last rows of ``floats``), the work vector and scratch rows
    ``work``; ``flags`` the bits ``_KF_PREVIOUS`` (``has_previous``: ``previous`` is the
    last frame's angles), ``_KF_TEST`` (``test_steps``), ``_KF_FREE`` (``has_free``) and
    ``_KF_HELD`` (``under_held``). The targets (``pairs``: per fitted joint its
    parent's and its group's sensor, the parent ``gm_index`` standing for ``gm_rot``)
    into ``target_rows``; the multijoint split (``_split_in_place``: the first
    ``log_own.shape[0]`` rows share, the next ``neighbours.shape[1] // 2`` take the
    residuals); the Tait-Bryan entries (``entries_take`` and ``entries_sign`` of
    signed-permutation bases) and angles (a, b, c, b) into ``gy`` (n, 9);
    then ``_angles``: with no held parent the usual frame's check, then the clamped first
    branch or the branch choice. Writes the fast check's rows (sin b, a, b, c, b), signs
    applied, into ``values`` (the value buffer, its angles replaced by the chosen ones)
    and their |offsets| into ``check_d``. ``under_held`` (``held``: the full joints under
    held parents): ``_lock_and_first`` instead of the check (the gimbal-lock continuity
    of those joints with the last frame's angles, ``previous`` and ``previous_alt``; then
    the first branch when it fits) and ``_angles``'s clamped first branch after it.
    Returns 0 (the usual frame), 1 (the clamped first branch), 2 (the branch choice: its
    angles also into ``chosen``, whether the other branch won into ``chosen_alt``), 3
    (under held parents, the first branch fits: also into ``chosen``), -1 (a full joint
    near its lock, or a NaN sine with no held parent: the numpy path solves the frame
    anew; this wrote only buffers the numpy path writes before it reads them). Unless
    -1, also the output gather (``take``) into ``raw`` and ``dest`` (``raw`` again, or the
    caller's output) and, with ``test_steps``, the
    rotation limit's step test (:meth:`OrientationSolver._limit_steps`): cos(raw -
    published) into ``step``, and 4 added to the answer when a slot not ``free`` (with
    ``has_free``) turned beyond ``cos_max_step``."""
    n = gy.shape[0]
    # the set-up tables' views (_kernel_tables' layout)
    q = ints[1]
    t2 = ints[2]
    slots = ints[3]
    gm_index = ints[4]
    off = _KT_HEADER
    pairs = ints[off:off + 2 * n]
    off += 2 * n
    neighbours = ints[off:off + 2 * t2].reshape(2, t2)
    off += 2 * t2
    entries_take = ints[off:off + 5 * n].reshape(n, 5)
    off += 5 * n
    take = ints[off:off + slots]
    off = 0
    log_own = floats[off:off + 70 * q].reshape(q, 7, 10)
    off += 70 * q
    split_coef = floats[off:off + 243 * q].reshape(q, 27, 9)
    off += 243 * q
    entries_sign = floats[off:off + 5 * n].reshape(n, 5)
    off += 5 * n
    consts = floats[off:off + _K_WIDTH * n].reshape(n, _K_WIDTH)
    off += _K_WIDTH * n
    weights = floats[off:off + 60].reshape(20, 3)
    off += 60
    reach = floats[off:off + 5 * n].reshape(n, 5)
    off = _K_WORK + 9 * t2
    scratch = work[off:off + 11 * n].reshape(n, 11)
    has_previous = (flags & _KF_PREVIOUS) != 0
    test_steps = (flags & _KF_TEST) != 0
    has_free = (flags & _KF_FREE) != 0
    under_held = (flags & _KF_HELD) != 0
    # each fitted joint's target: parent^T child
    for i in range(n):
        child = pairs[n + i]
        parent = pairs[i]
        for r in range(3):
            for col in range(3):
                if parent == gm_index:
                    acc = (gm_rot[0, r] * segment_rot[child, 0, col]
                           + gm_rot[1, r] * segment_rot[child, 1, col]
                           + gm_rot[2, r] * segment_rot[child, 2, col])
                else:
                    acc = (segment_rot[parent, 0, r] * segment_rot[child, 0, col]
                           + segment_rot[parent, 1, r] * segment_rot[child, 1, col]
                           + segment_rot[parent, 2, r] * segment_rot[child, 2, col])
                target_rows[i, 3 * r + col] = acc
    # the multijoint split: each sharing joint's piece over its row (the log map's
    # product with the row's constant 1, the rotation vector's scale angle / max(|w|,
    # 1e-300), the products u_i v_j w_k of (1, cos, sin) of its own angles, their map)
    q = log_own.shape[0]
    for i in range(q):
        for r in range(7):
            acc = 0.0
            for x in range(10):
                acc += log_own[i, r, x] * target_rows[i, x]
            work[27 + r] = acc
        s = math.sqrt(work[30] * work[30] + work[31] * work[31] + work[32] * work[32])
        angle = math.atan2(s, work[33])
        scale = s
        if not scale >= 1e-300:       # np.maximum: a NaN stays
            scale = scale if scale != scale else 1e-300
        a = angle / scale
        x0 = work[27] * a
        y0 = work[28] * a
        z0 = work[29] * a
        u1, u2 = math.cos(x0), math.sin(x0)
        v1, v2 = math.cos(y0), math.sin(y0)
        w1, w2 = math.cos(z0), math.sin(z0)
        for p in range(3):
            up = 1.0 if p == 0 else u1 if p == 1 else u2
            for r in range(3):
                uv = up * (1.0 if r == 0 else v1 if r == 1 else v2)
                base = 9 * p + 3 * r
                work[base] = uv
                work[base + 1] = uv * w1
                work[base + 2] = uv * w2
        for entry in range(9):
            acc = 0.0
            for x in range(27):
                acc += work[x] * split_coef[i, x, entry]
            target_rows[i, entry] = acc
    # each taker's residual before^T R_rel after^T over its row (its neighbours'
    # products first: before, then after, each taker)
    t2 = neighbours.shape[1]
    for j in range(t2):
        b0 = neighbours[0, j]
        b1 = neighbours[1, j]
        base = _K_WORK + 9 * j
        for r in range(3):
            for col in range(3):
                work[base + 3 * r + col] = (
                    target_rows[b0, 3 * r] * target_rows[b1, col]
                    + target_rows[b0, 3 * r + 1] * target_rows[b1, 3 + col]
                    + target_rows[b0, 3 * r + 2] * target_rows[b1, 6 + col])
    takers = t2 // 2
    for j in range(takers):
        row = q + j
        before = _K_WORK + 9 * j
        after = _K_WORK + 9 * (takers + j)
        for r in range(3):
            for col in range(3):
                work[34 + 3 * r + col] = (
                    work[before + r] * target_rows[row, col]
                    + work[before + 3 + r] * target_rows[row, 3 + col]
                    + work[before + 6 + r] * target_rows[row, 6 + col])
        for r in range(3):
            for col in range(3):
                target_rows[row, 3 * r + col] = (
                    work[34 + 3 * r] * work[after + 3 * col]
                    + work[34 + 3 * r + 1] * work[after + 3 * col + 1]
                    + work[34 + 3 * r + 2] * work[after + 3 * col + 2])
    # the Tait-Bryan entries -r12, -r01, r22, r00, r02 and the angles (a, b, c, b)
    flat = target_rows.reshape(-1)
    for i in range(n):
        for col in range(5):
            gy[i, col] = flat[entries_take[i, col]] * entries_sign[i, col]
        gy[i, 5] = math.atan2(gy[i, 0], gy[i, 2])
        gy[i, 7] = math.atan2(gy[i, 1], gy[i, 3])
        s = gy[i, 4]
        if s < -1.0:
            s = -1.0
        elif s > 1.0:
            s = 1.0
        middle = math.asin(s)
        gy[i, 6] = middle
        gy[i, 8] = middle
    for i in range(n):
        # (a NaN goes on: the check or the branch choice takes it as numpy's)
        if abs(gy[i, 4]) > _KERNEL_SIN_LIMIT:
            return -1                 # the angles' last bits would be the readings'
    usual = True
    no_lock = True
    # the angles (a, b, c) to choose from: scratch columns 7..9
    for i in range(n):
        for j in range(3):
            scratch[i, 7 + j] = gy[i, 5 + j]
    first_fits = False
    if under_held:
        usual = False
        if has_previous and lock_resolution > 0.0:
            at = 1.0 - 50.0 * lock_resolution * lock_resolution
            for i in range(n):
                if consts[i, _K_FULL] != 0.0 and abs(gy[i, 4]) > at:
                    return -1                   # (_lock_combination: numpy's atan2)
        if has_previous:
            # _continue_gimbal of the held rows, lambda^2 = _GIMBAL_LAMBDA2
            for i in range(n):
                if not held[i]:
                    continue
                p0 = previous[i, 0] * consts[i, _K_FLIP]
                p2 = previous[i, 2] * consts[i, _K_FLIP + 2]
                if previous_alt[i]:
                    p0 = p0 * 1.0 + -np.pi
                    p2 = p2 * 1.0 + -np.pi
                sb = gy[i, 4]
                if sb < -1.0:
                    sb = -1.0
                if sb > 1.0:
                    sb = 1.0
                sign = -1.0 if sb < 0.0 else 1.0
                w = _GIMBAL_LAMBDA2 / (2.0 * (1.0 - abs(sb)) + _GIMBAL_LAMBDA2)
                a = scratch[i, 7]
                c = scratch[i, 9]
                d0 = np.pi - (np.pi - (p0 - a)) % _TWO_PI
                d2 = np.pi - (np.pi - (p2 - c)) % _TWO_PI
                loose = np.pi - (np.pi - (d0 - sign * d2)) % _TWO_PI
                e = 0.5 * w * loose
                a = a + e
                c = c - sign * e
                scratch[i, 7] = np.pi - (np.pi - a) % _TWO_PI
                scratch[i, 9] = np.pi - (np.pi - c) % _TWO_PI
        # _first_branch_fits
        first_fits = True
        for i in range(n):
            for j in range(3):
                v = scratch[i, 7 + j] * consts[i, _K_FLIP + j]
                scratch[i, j] = v
                d = abs(v - consts[i, _K_FIT_MID + j])
                if abs(d - consts[i, _K_FIT_REACH + j]) < _KERNEL_TIE:
                    return -1
                if not d <= consts[i, _K_FIT_REACH + j]:
                    first_fits = False
        if not first_fits:
            # _angles: the first branch and its offsets for _clamped_first (the
            # offsets' first column stays the last check's, as there)
            for i in range(n):
                for j in range(3):
                    values[5 * i + 1 + j] = scratch[i, j]
                values[5 * i + 4] = scratch[i, 1]
                for j in range(1, 5):
                    check_d[i, j] = abs(values[5 * i + j] - consts[i, _K_MID5 + j])
    else:
        for i in range(n):
            for j in range(5):
                v = gy[i, 4 + j] * consts[i, _K_FLIP5 + j]
                values[5 * i + j] = v
                d = abs(v - consts[i, _K_MID5 + j])
                check_d[i, j] = d
                if abs(d - reach[i, j]) < _KERNEL_TIE:
                    return -1
                if not d <= reach[i, j]:
                    usual = False
                    if j == 0:
                        no_lock = False
        if not (usual or no_lock):
            return -1
    path = 0
    if first_fits:
        path = 3
        for i in range(n):
            for j in range(3):
                values[5 * i + 1 + j] = scratch[i, j]
    elif not usual:
        path = 2
        # the clamped first branch (_clamped_first): terms (e, then max(e, 0)) of the two
        # rows against the weights, in the product's order
        clamped_first = True
        for i in range(n):
            for col in range(3):
                acc = 0.0
                for x in range(20):
                    e = check_d[i, x % 5] - consts[i, _K_CF_H + x % 10]
                    if x >= 10 and e < 0.0:
                        e = 0.0
                    acc += e * weights[x, col]
                if abs(acc - consts[i, _K_CF_BOUND + col]) < _KERNEL_TIE:
                    return -1
                if not acc > consts[i, _K_CF_BOUND + col]:
                    clamped_first = False
        if clamped_first:
            for i in range(n):
                for j in range(3):
                    centre = consts[i, _K_CENTRE + j]
                    t = (centre - values[5 * i + 1 + j]) % _TWO_PI
                    low = consts[i, _K_LOW + j]
                    if not t >= low:
                        t = low
                    high = consts[i, _K_HIGH + j]
                    if not t <= high:
                        t = high
                    values[5 * i + 1 + j] = centre - t
            path = 1
        else:
            # the branch choice: both branches clamped (scratch columns 0..5), the
            # misses' gap (column 6)
            tie = False
            for i in range(n):
                miss_first = miss_alt = 0.0
                for b in range(2):
                    miss = 0.0
                    for j in range(3):
                        a = scratch[i, 7 + j]
                        if b == 1:
                            a = np.pi - (a * (1.0 if j == 1 else -1.0)) % _TWO_PI
                        a = a * consts[i, _K_FLIP + j]
                        centre = consts[i, _K_CENTRE + 3 * b + j]
                        t = (centre - a) % _TWO_PI
                        low = consts[i, _K_LOW + 3 * b + j]
                        if not t >= low:
                            t = low
                        high = consts[i, _K_HIGH + 3 * b + j]
                        if not t <= high:
                            t = high
                        clamped = centre - t
                        scratch[i, 3 * b + j] = clamped
                        m = abs(clamped - a)
                        miss = m if j == 0 else miss + m
                    if b == 0:
                        miss_first = miss
                    else:
                        miss_alt = miss
                miss_alt = miss_alt + consts[i, _K_PENALTY]
                gap = abs(miss_alt - miss_first)
                if abs(miss_alt + 1e-9 - miss_first) < _KERNEL_TIE or abs(
                        gap - 1e-9) < _KERNEL_TIE:
                    return -1
                # (whether the other branch wins: column 10)
                scratch[i, 10] = 1.0 if miss_alt + 1e-9 < miss_first else 0.0
                scratch[i, 6] = gap
                if gap <= 1e-9:
                    tie = True
            if has_previous and tie:
                for i in range(n):
                    if scratch[i, 6] <= 1e-9:
                        distance_first = 0.0
                        distance_alt = 0.0
                        for j in range(3):
                            d0 = scratch[i, j] - previous[i, j]
                            d0 = abs(np.pi - (np.pi - d0) % _TWO_PI)
                            d1 = scratch[i, 3 + j] - previous[i, j]
                            d1 = abs(np.pi - (np.pi - d1) % _TWO_PI)
                            distance_first = d0 if j == 0 else distance_first + d0
                            distance_alt = d1 if j == 0 else distance_alt + d1
                        if abs(distance_alt - distance_first) < _KERNEL_TIE:
                            return -1
                        if distance_alt < distance_first:
                            scratch[i, 10] = 1.0
            for i in range(n):
                b = 3 if scratch[i, 10] != 0.0 else 0
                for j in range(3):
                    values[5 * i + 1 + j] = scratch[i, b + j]
    for j in range(raw.shape[0]):
        raw[j] = values[take[j]]
    over = False
    if test_steps:
        for j in range(raw.shape[0]):
            c = math.cos(raw[j] - published[j])
            step[j] = c
            if not (has_free and free[j]):
                if abs(c - cos_max_step) < _KERNEL_TIE:
                    return -1
                if c < cos_max_step:
                    over = True
    for j in range(raw.shape[0]):
        dest[j] = raw[j]
    # the last frame's angles (``previous`` may be ``chosen``, ``previous_alt``
    # ``chosen_alt``): written last, once the frame is the kernel's
    if path >= 2:
        for i in range(n):
            for j in range(3):
                chosen[i, j] = values[5 * i + 1 + j]
            if path == 2:
                chosen_alt[i] = scratch[i, 10] != 0.0
    return path + 4 if over else path

