"""Forward kinematics of a :class:`~mocapd.animation.skeleton.Skeleton`, vectorised.

``local(node) = local_offsets[node] @ R(axis, dof)`` for a 1-DOF node,
``local_offsets[node] @ gm`` for the Global Motion node and ``local_offsets[node]`` for the
others; ``global(node) = global(parent) @ local(node)`` (parents before children, the
paper's default motion flow).

One posture (and batches of fewer than ``LEVELS_MIN_BATCH``) is composed by pointer
jumping over the tree: every node holds the product of the transforms between an
ancestor pointer and itself, and each round multiplies in the ancestor's product and
doubles the pointer (a sentinel identity node after the last node is every finished
node's pointer, so each round is one gather and one product). A tree of depth D needs
ceil(log2 D) rounds instead of D dependent levels: five for the humanoid, where level
by level costs several times more for one posture (per-call costs dominate). When
every local transform is affine the nodes are the innermost axis ((4, 4, nodes): each
round one einsum of the top three rows over rows of all nodes), and
:class:`KinematicState` keeps those arrays between frames. Larger batches go level by
level (one product per node: the arithmetic dominates there), with the frames
innermost when the postures are affine.

With JIT on (:mod:`mocapd.jit`; ``MOCAPD_JIT=0`` turns it off) :class:`KinematicState`'s
affine single-posture update is one compiled call instead (``_affine_update_kernel``:
the DOF entries into the same node-minor locals, then the globals parents first), on the
same preallocated arrays, so that every reader is unchanged. Its transforms equal the
numpy path's to rounding (1e-12), not bit for bit.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mocapd import jit
from mocapd.animation.skeleton import Skeleton
from mocapd.numpy_direct import einsum as _einsum
from mocapd.rotations import rigid_inverse

__all__ = ["FkPlan", "KinematicState", "fk_plan", "forward_kinematics", "local_transforms",
           "update_states"]


@dataclass(frozen=True)
class FkPlan:
    """Per-skeleton constants of the FK evaluation (built once per skeleton, cached)."""

    n_nodes: int
    dof_nodes: np.ndarray        # (n_dof,) node of each DOF
    skew: np.ndarray             # (n_dof, 3, 3) cross-product matrix K of each axis
    skew2: np.ndarray            # (n_dof, 3, 3) K @ K
    offsets: np.ndarray          # (n_nodes + 1, 4, 4) local offsets + identity sentinel
    dof_offset_rot: np.ndarray | None  # (n_dof, 3, 3) offset rotations, None if all identity
    gm_node: int
    rounds: tuple[np.ndarray, ...]  # per round, the ancestor pointer of every node
    # Fast path when every axis is a signed coordinate axis and no DOF node's offset
    # rotates: the four varying entries of each rotation are scattered straight into
    # the flat local array (c, c, sign*s, -sign*s).
    coord_index: np.ndarray | None  # (4 * n_dof,) flat indices into (n_nodes+1)*16
    gm_offset_identity: bool        # the GM node's local is gm itself
    levels: tuple[tuple[np.ndarray, np.ndarray], ...]  # (nodes at depth d, their parents)
    # Affine fast path of one posture (every offset's last row is (0, 0, 0, 1) and the
    # coordinate-axis layout applies): every local transform node-minor ("structure of
    # arrays", (4, 4, n_nodes + 1)), so that each pointer-jumping round is one gather and
    # one einsum over contiguous rows (see _compose_affine).
    affine_offsets: np.ndarray | None = None  # (4, 4, n_nodes + 1)
    affine_index: np.ndarray | None = None    # coord_index in that layout
    # The same offsets node-major, (n_nodes + 1, 4, 4), for batches of affine postures
    # (see _batch_affine_rows); None where the affine path does not apply.
    node_major_offsets: np.ndarray | None = None


#: the plan of each live skeleton (a skeleton is immutable, so its plan never changes)
_PLANS: weakref.WeakKeyDictionary[Skeleton, FkPlan] = weakref.WeakKeyDictionary()


def fk_plan(skeleton: Skeleton) -> FkPlan:
    """The (cached) :class:`FkPlan` of ``skeleton``."""
    plan = _PLANS.get(skeleton)
    if plan is not None:
        return plan
    n = skeleton.n_nodes
    axes = skeleton.dof_axes
    x, y, z = axes[:, 0], axes[:, 1], axes[:, 2]
    zero = np.zeros_like(x)
    skew = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(-1, 3, 3)
    offsets = np.concatenate([skeleton.local_offsets, np.eye(4)[None]], axis=0)
    dof_nodes = skeleton.dof_node.astype(np.intp)
    rot = skeleton.local_offsets[dof_nodes, :3, :3]
    identity = bool(np.allclose(rot, np.eye(3), atol=0.0, rtol=0.0)) if len(dof_nodes) else True
    anc = np.where(skeleton.parents < 0, n, skeleton.parents).astype(np.intp)
    anc = np.append(anc, n)
    rounds = []
    while np.any(anc[:n] != n):
        rounds.append(anc.copy())
        anc = anc[anc]
    coord_index = coordinate_axis_layout(axes, dof_nodes) if identity else None
    gm_offset_identity = skeleton.gm_node < 0 or bool(
        np.array_equal(skeleton.local_offsets[skeleton.gm_node], np.eye(4)))
    depth = np.zeros(n, dtype=np.intp)
    for i in range(1, n):  # parents first, so one pass suffices
        depth[i] = depth[skeleton.parents[i]] + 1
    levels = tuple(
        (np.nonzero(depth == d)[0], skeleton.parents[depth == d].astype(np.intp))
        for d in range(1, int(depth.max(initial=0)) + 1)
    )
    affine = coord_index is not None and bool(
        np.array_equal(offsets[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (n + 1, 4))))
    affine_offsets = affine_index = None
    if affine:
        affine_offsets = np.ascontiguousarray(offsets.transpose(1, 2, 0))
        # flat (node, row, col) -> (row, col, node)
        affine_index = ((coord_index % 16) * (n + 1) + coord_index // 16).astype(np.intp)
    plan = FkPlan(
        n_nodes=n,
        dof_nodes=dof_nodes,
        skew=skew,
        skew2=skew @ skew,
        offsets=offsets,
        dof_offset_rot=None if identity else rot.copy(),
        gm_node=skeleton.gm_node,
        rounds=tuple(rounds),
        coord_index=coord_index,
        gm_offset_identity=gm_offset_identity,
        levels=levels,
        affine_offsets=affine_offsets if gm_offset_identity else None,
        affine_index=affine_index if gm_offset_identity else None,
        node_major_offsets=offsets if affine and gm_offset_identity and skeleton.gm_node >= 0
        else None,
    )
    _PLANS[skeleton] = plan
    return plan


def coordinate_axis_layout(axes: np.ndarray, slots: np.ndarray) -> np.ndarray | None:
    """Flat indices where (cos, cos, sin, -sin) of each DOF's rotation go in stacked
    (4, 4) transforms (DOF ``i`` in transform ``slots[i]``), or None if an axis is not a
    signed coordinate axis (or there is none)."""
    if not len(axes):
        return None
    dof_nodes = np.asarray(slots)
    rows = np.arange(len(axes))
    letter = np.argmax(np.abs(axes), axis=1)
    if not np.allclose(np.abs(axes[rows, letter]), 1.0, atol=0, rtol=0):
        return None
    negative = axes[rows, letter] < 0
    # For rotation about axis a (b, c the other two in cyclic order):
    # R[b,b] = R[c,c] = cos, R[c,b] = sin, R[b,c] = -sin; about -a, sin changes sign,
    # which is the same as swapping the two sine places.
    b = (letter + 1) % 3
    c = (letter + 2) % 3
    base = dof_nodes * 16
    plus, minus = base + 4 * c + b, base + 4 * b + c
    plus, minus = np.where(negative, minus, plus), np.where(negative, plus, minus)
    return np.concatenate([base + 5 * b, base + 5 * c, plus, minus]).astype(np.intp)


def _dof_rotations(plan: FkPlan, dof: np.ndarray) -> np.ndarray:
    """(..., n_dof, 3, 3) rotations R = I + sin K + (1 - cos) K^2 (Rodrigues)."""
    s = np.sin(dof)[..., None, None]
    c = np.cos(dof)[..., None, None]
    r = s * plan.skew + (1.0 - c) * plan.skew2
    r[..., 0, 0] += 1.0
    r[..., 1, 1] += 1.0
    r[..., 2, 2] += 1.0
    if plan.dof_offset_rot is not None:
        r = plan.dof_offset_rot @ r
    return r


def _locals_with_sentinel(plan: FkPlan, dof: np.ndarray, gm: np.ndarray | None) -> np.ndarray:
    batch = dof.shape[:-1]
    if not batch and plan.coord_index is not None:
        # One posture (the per-frame case): no broadcasting, no Ellipsis indexing.
        local = plan.offsets.copy()
        s = np.sin(dof)
        c = np.cos(dof)
        local.reshape(-1)[plan.coord_index] = np.concatenate((c, c, s, -s))
        if gm is not None and plan.gm_node >= 0:
            local[plan.gm_node] = gm if plan.gm_offset_identity else (
                plan.offsets[plan.gm_node] @ gm)
        return local
    local = np.empty(batch + plan.offsets.shape)
    local[...] = plan.offsets
    if plan.coord_index is not None:
        s = np.sin(dof)
        c = np.cos(dof)
        flat = local.reshape(batch + (-1,))
        flat[..., plan.coord_index] = np.concatenate((c, c, s, -s), axis=-1)
    elif plan.dof_nodes.size:
        local[..., plan.dof_nodes, :3, :3] = _dof_rotations(plan, dof)
    if gm is not None and plan.gm_node >= 0:
        local[..., plan.gm_node, :, :] = gm if plan.gm_offset_identity else (
            plan.offsets[plan.gm_node] @ gm)
    return local


def _check(skeleton: Skeleton, dof: np.ndarray, gm: np.ndarray | None) -> tuple[np.ndarray, ...]:
    dof = np.asarray(dof, dtype=np.float64)
    if dof.ndim == 0 or dof.shape[-1] != skeleton.n_dof:
        raise ValueError(f"{skeleton.name}: dof must end with {skeleton.n_dof}, got {dof.shape}")
    if gm is None:
        return dof, None
    gm = np.asarray(gm, dtype=np.float64)
    if dof.ndim == 1 and gm.shape == (4, 4):
        return dof, gm
    if gm.shape[-2:] != (4, 4):
        raise ValueError(f"{skeleton.name}: gm must be (..., 4, 4), got {gm.shape}")
    shape = np.broadcast_shapes(dof.shape[:-1], gm.shape[:-2])
    dof = np.broadcast_to(dof, shape + dof.shape[-1:])
    gm = np.broadcast_to(gm, shape + (4, 4))
    return dof, gm


def local_transforms(skeleton: Skeleton, dof: np.ndarray, gm: np.ndarray | None = None
                     ) -> np.ndarray:
    """Local transforms (..., n_nodes, 4, 4) of every node for DOF values (..., n_dof).

    The GM node's local transform includes ``gm`` when given, else it is its offset.
    """
    plan = fk_plan(skeleton)
    dof, gm = _check(skeleton, dof, gm)
    return _locals_with_sentinel(plan, dof, gm)[..., : plan.n_nodes, :, :]


def _affine_fast(plan: FkPlan, dof: np.ndarray, gm: np.ndarray | None) -> bool:
    """Whether one posture can take the affine path (:func:`_affine_locals`)."""
    return (plan.affine_offsets is not None and dof.ndim == 1 and gm is not None
            and gm.ndim == 2 and plan.gm_node >= 0
            and gm[3, 0] == 0.0 and gm[3, 1] == 0.0 and gm[3, 2] == 0.0 and gm[3, 3] == 1.0)


def _affine_locals(plan: FkPlan, dof: np.ndarray, gm: np.ndarray) -> np.ndarray:
    """Every local transform of one posture, node-minor, (4, 4, n_nodes + 1)."""
    local = plan.affine_offsets.copy()
    s = np.sin(dof)
    c = np.cos(dof)
    local.reshape(-1)[plan.affine_index] = np.concatenate((c, c, s, -s))
    local[:3, :, plan.gm_node] = gm[:3]
    return local


def _affine_buffers(plan: FkPlan) -> tuple[np.ndarray, np.ndarray]:
    """Two work arrays for :func:`_compose_affine` (last rows (0, 0, 0, 1) already)."""
    return plan.affine_offsets.copy(), plan.affine_offsets.copy()


def _compose_affine(plan: FkPlan, local: np.ndarray,
                    buffers: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Global transforms (4, 4, n_nodes + 1) from affine locals, pointer jumping.

    The last rows stay (0, 0, 0, 1): each round writes only the top three rows of the
    product (48 products per node instead of 64, on rows of all nodes at once), into
    ``buffers`` in turn (their last rows are never written).
    """
    g = local
    for k, ancestors in enumerate(plan.rounds):
        h = buffers[k & 1]
        np.einsum("ijn,jkn->ikn", g[:3].take(ancestors, axis=2), g, out=h[:3])
        g = h
    return g


#: any float64 array of that dimension (writable or not, any layout: read only)
_ANY_F8_1D = "Array(float64, 1, 'A', readonly=True)"
_ANY_F8_2D = "Array(float64, 2, 'A', readonly=True)"


# One signature, compiled (or loaded) when the kernel is built: a state built on a
# skeleton's read-only rest posture and fed fresh arrays never compiles in the loop.
@jit.njit(f"void({_ANY_F8_1D}, {_ANY_F8_2D}, intp[::1], intp, intp[::1], float64[:, :, ::1],"
          " float64[:, :, ::1])")
def _affine_update_kernel(dof: np.ndarray, gm: np.ndarray, index: np.ndarray, gm_node: int,
                          parents: np.ndarray, rows: np.ndarray, out: np.ndarray) -> None:
    """One affine posture's locals and globals, node-minor (4, 4, n_nodes + 1), in place.

    The compiled form of :class:`KinematicState`'s affine path (see :mod:`mocapd.jit`):
    the DOF entries (cos, cos, sin, -sin at ``index``, the plan's ``affine_index``) and
    the GM node's top rows into the locals ``rows``, then the top three rows of every
    node's global into ``out``, parents first (``global(parent) @ local(node)``); the last
    rows of both stay (0, 0, 0, 1), the sentinel column is not written. Equal to the numpy
    path to rounding (1e-12), not bit for bit: the numpy path composes by pointer jumping
    (other products in another order) and takes numpy's sine and cosine.
    """
    affine_fk(dof, gm, index, gm_node, parents, rows, out)


# A helper (no signature): compiled for its caller's argument types into its caller, the
# agent's frame kernels too (which run it on their posture without a call of their own).
@jit.njit()
def affine_fk(dof: np.ndarray, gm: np.ndarray, index: np.ndarray, gm_node: int,
              parents: np.ndarray, rows: np.ndarray, out: np.ndarray) -> None:
    """The statements of :func:`_affine_update_kernel` (its arguments, its results to
    the bit): for the kernels that run the forward kinematics after other work."""
    n_dof = dof.shape[0]
    flat = rows.reshape(-1)
    for k in range(n_dof):
        c = np.cos(dof[k])
        s = np.sin(dof[k])
        flat[index[k]] = c
        flat[index[n_dof + k]] = c
        flat[index[2 * n_dof + k]] = s
        flat[index[3 * n_dof + k]] = -s
    for r in range(3):
        for col in range(4):
            rows[r, col, gm_node] = gm[r, col]
    for i in range(parents.shape[0]):
        p = parents[i]
        if p < 0:
            for r in range(3):
                for col in range(4):
                    out[r, col, i] = rows[r, col, i]
            continue
        for r in range(3):
            g0 = out[r, 0, p]
            g1 = out[r, 1, p]
            g2 = out[r, 2, p]
            g3 = out[r, 3, p]
            for col in range(4):
                out[r, col, i] = (g0 * rows[0, col, i] + g1 * rows[1, col, i]
                                  + g2 * rows[2, col, i] + g3 * rows[3, col, i])


def _square(plan: FkPlan, rows: np.ndarray) -> np.ndarray:
    """(n_nodes, 4, 4) transforms from the affine (node-minor) layout."""
    return np.ascontiguousarray(rows[:, :, : plan.n_nodes].transpose(2, 0, 1))


def _compose(plan: FkPlan, local: np.ndarray) -> np.ndarray:
    """Global transforms from locals (with the identity sentinel last), pointer jumping."""
    g = local
    if g.ndim == 3:  # one posture: the method skips np.take's Python-level dispatch
        for ancestors in plan.rounds:
            g = np.matmul(g.take(ancestors, axis=0), g)
        return g
    for ancestors in plan.rounds:
        g = np.take(g, ancestors, axis=-3) @ g
    return g


def _batch_fk_levels(plan: FkPlan, dof: np.ndarray, gm: np.ndarray) -> np.ndarray:
    """Global transforms (F, n_nodes, 4, 4) of a batch, composed depth level by level.

    For large batches the arithmetic, not the number of numpy calls, dominates: levels do
    one product per node where pointer jumping does about log2(depth). The arrays are
    node-major (node, frame, 4, 4) so that each level's gather and matmul read contiguous
    blocks; the result is a frame-major view of them.
    """
    batch = dof.shape[:-1]
    dof = dof.reshape(-1, dof.shape[-1])
    gm = gm.reshape(-1, 4, 4)
    frames = dof.shape[0]
    g = np.empty((plan.offsets.shape[0], frames, 4, 4))
    g[...] = plan.offsets[:, None]
    if plan.coord_index is not None:
        s = np.sin(dof)
        c = np.cos(dof)
        flat = g.reshape(g.shape[0], frames, 16)
        values = np.concatenate((c, c, s, -s), axis=-1).T
        flat[plan.coord_index // 16, :, plan.coord_index % 16] = values
    elif plan.dof_nodes.size:
        g[plan.dof_nodes, :, :3, :3] = np.moveaxis(_dof_rotations(plan, dof), 1, 0)
    if plan.gm_node >= 0:
        g[plan.gm_node] = plan.offsets[plan.gm_node] @ gm
    for nodes, parents in plan.levels:
        g[nodes] = g[parents] @ g[nodes]
    out = np.moveaxis(g[: plan.n_nodes], 1, 0)
    return out.reshape(batch + out.shape[1:])


_F64 = np.dtype(np.float64)
_AFFINE_ROW = [0.0, 0.0, 0.0, 1.0]

def _batch_affine_rows(plan: FkPlan, dof: np.ndarray, gm: np.ndarray) -> np.ndarray:
    """Global transforms of a batch of affine postures, node-major with the frames
    innermost: (n_nodes + 1, 4, 4, F) (the last node the identity sentinel).

    Depth level by level, in place (a level reads its parents, finished, and its own
    locals, not yet overwritten): one product per node. With the frames innermost each
    level's einsum runs over rows of F values, and only the top three rows are
    computed (the last rows stay (0, 0, 0, 1)): about 9 us per posture where the
    (node, frame, 4, 4) stack of 4x4 matmuls costs about 16.
    """
    frames = dof.shape[0]
    g = np.empty(plan.node_major_offsets.shape + (frames,))
    g[...] = plan.node_major_offsets[..., None]
    s = np.sin(dof)
    c = np.cos(dof)
    g.reshape(-1, frames)[plan.coord_index] = np.concatenate((c, c, s, -s), axis=1).T
    g[plan.gm_node, :3] = gm[:, :3].transpose(1, 2, 0)
    for nodes, parents in plan.levels:
        g[nodes, :3] = _einsum("kijf,kjlf->kilf", g[parents, :3], g[nodes])
    return g


def _batch_is_affine(plan: FkPlan, dof: np.ndarray, gm: np.ndarray) -> bool:
    """Whether a batch (F, n_dof), (F, 4, 4) can take :func:`_batch_affine_rows`."""
    return (plan.node_major_offsets is not None and dof.ndim == 2 and gm.ndim == 3
            and gm.shape[0] == dof.shape[0] and bool((gm[:, 3] == _AFFINE_ROW).all()))


# Batches at least this large are composed by levels (measured crossover, see docs).
LEVELS_MIN_BATCH = 8


def forward_kinematics(skeleton: Skeleton, dof: np.ndarray, gm: np.ndarray) -> np.ndarray:
    """Global (world) transforms of every node.

    ``dof`` (n_dof,) with ``gm`` (4, 4) gives (n_nodes, 4, 4); a batch ``dof`` (F, n_dof)
    with ``gm`` (F, 4, 4) (or one shared (4, 4)) gives (F, n_nodes, 4, 4).
    """
    plan = fk_plan(skeleton)
    dof, gm = _check(skeleton, dof, gm)
    if _affine_fast(plan, dof, gm):
        return _square(plan, _compose_affine(plan, _affine_locals(plan, dof, gm),
                                             _affine_buffers(plan)))
    if dof.ndim > 1 and int(np.prod(dof.shape[:-1])) >= LEVELS_MIN_BATCH:
        flat_dof = dof.reshape(-1, dof.shape[-1])
        flat_gm = gm.reshape(-1, 4, 4)
        if _batch_is_affine(plan, flat_dof, flat_gm):
            rows = _batch_affine_rows(plan, flat_dof, flat_gm)
            out = np.moveaxis(rows[: plan.n_nodes], -1, 0)
            return out.reshape(dof.shape[:-1] + out.shape[1:])
        return _batch_fk_levels(plan, dof, gm)
    local = _locals_with_sentinel(plan, dof, gm)
    return _compose(plan, local)[..., : plan.n_nodes, :, :]


class KinematicState:
    """The paper's DIT: direct and inverse, local and global transforms of every node.

    ``update(dof, gm)`` recomputes the direct transforms; the inverses are computed on
    first use after an update. Arrays returned are views of internal state: do not write.
    An affine posture runs the compiled kernel when JIT was on where the state was built
    (:mod:`mocapd.jit`): the transforms then equal the numpy path's to 1e-12, not bit for
    bit (the DOF and GM held are the same either way).
    """

    def __init__(self, skeleton: Skeleton, posture_dof: np.ndarray | None = None,
                 gm: np.ndarray | None = None) -> None:
        self.skeleton = skeleton
        self._plan = plan = fk_plan(skeleton)
        self._local: np.ndarray | None = np.empty((skeleton.n_nodes, 4, 4))
        self._local_rows: np.ndarray | None = None
        self._global: np.ndarray | None = np.empty((skeleton.n_nodes, 4, 4))
        #: the affine path's result, node-minor (4, 4, n_nodes + 1); ``_global`` is
        #: made from it on first read
        self._global_rows: np.ndarray | None = None
        # joint_positions' view of the rows array ``_joints_of`` (made once per array)
        self._joints_of: np.ndarray | None = None
        self._joints_view: np.ndarray | None = None
        # a fresh copy of the rows' node positions, made with them (_take_posture)
        self._fresh_joints: np.ndarray | None = None
        self._local_inv: np.ndarray | None = None
        self._global_inv: np.ndarray | None = None
        # The affine path's preallocated arrays: the locals (only the DOF entries and
        # the GM node's rows change from frame to frame, the rest stay the offsets), the
        # two work arrays of the rounds (last rows (0, 0, 0, 1), never written) and the
        # gathered ancestors.
        self._rows = self._rows_flat = self._work = self._gathered = None
        self._kernel = None
        if plan.affine_offsets is not None and plan.gm_node >= 0:
            self._rows = plan.affine_offsets.copy()
            self._rows_flat = self._rows.reshape(-1)
            self._work = _affine_buffers(plan)
            self._gathered = np.empty((3,) + plan.affine_offsets.shape[1:])
            self._rows_top = self._rows[:3]
            self._work_tops = (self._work[0][:3], self._work[1][:3])
            self._gm_rows = self._rows[:3, :, plan.gm_node]
            # per round: the ancestor pointers, where the product goes (the top rows of
            # a work array), and that work array and its top rows (the next round's input)
            self._schedule = tuple(
                (ancestors, self._work_tops[k & 1], self._work[k & 1], self._work_tops[k & 1])
                for k, ancestors in enumerate(plan.rounds))
            # the entries of the DOF rotations, (cos, cos, sin, -sin) as affine_index
            # lists them, written by the ufuncs in place
            n_dof = len(plan.dof_nodes)
            self._trig = np.empty(4 * n_dof)
            self._trig_parts = tuple(self._trig[i * n_dof:(i + 1) * n_dof] for i in range(4))
            # The compiled form of this path (mocapd.jit; None when JIT is off): one call
            # for the DOF entries, the GM rows and the composition (parents first), the
            # globals into the first work array.
            self._kernel = _affine_update_kernel.compiled()
            self._parents = skeleton.parents.astype(np.intp)
            self._gm_node = int(plan.gm_node)
        self.update(skeleton.rest_dof if posture_dof is None else posture_dof,
                    skeleton.rest_gm if gm is None else gm)

    def update(self, dof: np.ndarray, gm: np.ndarray, copy: bool = True) -> None:
        """Set the posture: DOF values (n_dof,) radians and the GM matrix (4, 4).

        ``copy=False``: the state may keep ``dof`` and ``gm`` themselves (as ``dof`` and
        ``gm``) instead of copies; the caller must not write them afterwards.
        """
        rows = self._rows
        plan = self._plan
        if not (rows is not None and type(dof) is np.ndarray and type(gm) is np.ndarray
                and dof.dtype == _F64 and gm.dtype == _F64
                and dof.shape == plan.dof_nodes.shape and gm.shape == (4, 4)
                and gm[3].tolist() == _AFFINE_ROW):
            dof, gm = _check(self.skeleton, dof, gm)
            if dof.ndim != 1:
                raise ValueError("KinematicState holds one posture: dof must be (n_dof,)")
            if rows is None or not _affine_fast(plan, dof, gm):
                local = _locals_with_sentinel(plan, dof, gm)
                n = plan.n_nodes
                self._local = local[:n]
                self._local_rows = None
                self._global = _compose(plan, local)[:n]
                self._global_rows = None
                self._fresh_joints = None
                self._local_inv = None
                self._global_inv = None
                self.dof = dof.copy()
                self.gm = gm.copy()
                return
        # An affine posture (float64, gm's last row (0, 0, 0, 1)): on the preallocated
        # arrays, with no allocation but the copies of the inputs.
        kernel = self._kernel
        if kernel is not None:
            g = self._work[0]
            kernel(dof, gm, plan.affine_index, self._gm_node, self._parents, rows, g)
        else:
            # _compose_affine on the preallocated arrays and their top-rows views
            cos, cos_again, sin, minus_sin = self._trig_parts
            np.cos(dof, cos)
            cos_again[:] = cos
            np.sin(dof, sin)
            np.negative(sin, minus_sin)
            self._rows_flat[plan.affine_index] = self._trig
            self._gm_rows[...] = gm[:3]
            g, top = rows, self._rows_top
            gathered = self._gathered
            for ancestors, product, work, work_top in self._schedule:
                # mode="clip" (the pointers are in range): with "raise" take buffers its out
                _einsum("ijn,jkn->ikn", top.take(ancestors, axis=2, out=gathered, mode="clip"),
                        g, out=product)
                g, top = work, work_top
        self._local_rows = rows
        self._local = None   # made from the rows on first read
        self._global_rows = g
        self._global = None  # likewise
        self._fresh_joints = None
        self._local_inv = None
        self._global_inv = None
        if copy:
            self.dof = dof.copy()
            self.gm = gm.copy()
        else:
            self.dof = dof
            self.gm = gm

    def _take_posture(self, dof: np.ndarray, gm: np.ndarray,
                      joints: np.ndarray | None = None) -> None:
        """Take ``(dof, gm)`` (kept, not copied) as the posture whose locals and globals
        were just written into the affine path's arrays by another compiled call (the
        agent's frame kernel, with this state's ``_kernel`` statements); ``joints``: a
        fresh array of those globals' node positions that call wrote too, if any (the
        next :meth:`joint_positions` hands it out instead of a copy)."""
        self._fresh_joints = joints
        self._local_rows = self._rows
        self._local = None
        self._global_rows = self._work[0]
        self._global = None
        self._local_inv = None
        self._global_inv = None
        self.dof = dof
        self.gm = gm

    def _set_batch_result(self, dof: np.ndarray, gm: np.ndarray, global_: np.ndarray) -> None:
        """Take one posture of a batch evaluated by :func:`update_states`."""
        self._local = None
        self._local_rows = None
        self._global = global_
        self._global_rows = None
        self._fresh_joints = None
        self._local_inv = None
        self._global_inv = None
        self.dof = dof
        self.gm = gm

    @property
    def local(self) -> np.ndarray:
        """(n_nodes, 4, 4) parent <- node transforms."""
        if self._local is None:
            if self._local_rows is not None:
                self._local = _square(self._plan, self._local_rows)
            else:  # set by update_states: the locals were not kept
                self._local = local_transforms(self.skeleton, self.dof, self.gm)
        return self._local

    @property
    def global_(self) -> np.ndarray:
        """(n_nodes, 4, 4) world <- node transforms (``global`` is a Python keyword)."""
        if self._global is None:
            self._global = _square(self._plan, self._global_rows)
        return self._global

    @property
    def local_inverse(self) -> np.ndarray:
        """(n_nodes, 4, 4) node <- parent transforms (computed on demand)."""
        if self._local_inv is None:
            self._local_inv = _general_or_rigid_inverse(self.local)
        return self._local_inv

    @property
    def global_inverse(self) -> np.ndarray:
        """(n_nodes, 4, 4) node <- world transforms (computed on demand)."""
        if self._global_inv is None:
            self._global_inv = _general_or_rigid_inverse(self.global_)
        return self._global_inv

    def node_global(self, node: int | str) -> np.ndarray:
        """(4, 4) world <- node transform of one node (index or name)."""
        i = self.skeleton.node_index(node) if isinstance(node, str) else int(node)
        if self._global is None:  # one node from the rows, without the whole square array
            return self._global_rows[:, :, : self._plan.n_nodes][:, :, i].copy()
        return self._global[i]

    def node_local(self, node: int | str) -> np.ndarray:
        """(4, 4) parent <- node transform of one node (index or name)."""
        i = self.skeleton.node_index(node) if isinstance(node, str) else int(node)
        return self.local[i]

    def joint_positions(self) -> np.ndarray:
        """(n_nodes, 3) world positions of every node origin."""
        if self._global is None:  # straight from the rows (what the daemon publishes)
            joints = self._fresh_joints
            if joints is not None:  # a copy already made (by the agent's frame kernel)
                self._fresh_joints = None  # handed out once, as a copy would be
                return joints
            rows = self._global_rows
            if rows is not self._joints_of:  # (the rows are one of a few arrays)
                self._joints_view = rows[:3, 3, : self._plan.n_nodes].T
                self._joints_of = rows
            return self._joints_view.copy()
        return self._global[:, :3, 3]


def update_states(states: Sequence[KinematicState], dof: np.ndarray, gm: np.ndarray,
                  copy: bool = True) -> None:
    """Set the postures of several states of one skeleton with one batch FK.

    ``dof`` (N, n_dof) and ``gm`` (N, 4, 4), row ``i`` for ``states[i]``; afterwards
    each state holds what ``states[i].update(dof[i], gm[i])`` gives (to rounding, 1e-12:
    the batch composes level by level). For many agents sharing a skeleton this costs a
    fraction of N single updates: the numpy calls are those of one posture.
    ``copy=False``: float64 ``dof`` and ``gm`` are not copied first (the states keep
    views of them; the caller must not write them afterwards).
    """
    if not states:
        return
    skeleton = states[0].skeleton
    if any(state.skeleton is not skeleton for state in states):
        raise ValueError("update_states: every state must have the same skeleton")
    dof = np.array(dof, dtype=np.float64, copy=True if copy else None)
    gm = np.array(gm, dtype=np.float64, copy=True if copy else None)
    if dof.shape != (len(states), skeleton.n_dof) or gm.shape != (len(states), 4, 4):
        raise ValueError(f"update_states: dof must be ({len(states)}, {skeleton.n_dof}) and gm "
                         f"({len(states)}, 4, 4), got {dof.shape} and {gm.shape}")
    if len(states) < LEVELS_MIN_BATCH or states[0]._kernel is not None:
        # few states, or compiled single updates (one call each: cheaper than the
        # batch's numpy calls per level and its per-state views)
        for state, d, g in zip(states, dof, gm, strict=True):
            state.update(d, g, copy=False)  # d, g: rows of the (copied or fresh) arrays
        return
    # Each state's transforms are a view of the batch (node-major inside: a contiguous
    # copy per agent would cost as much as the batch FK itself).
    plan = fk_plan(skeleton)
    if _batch_is_affine(plan, dof, gm):
        rows = _batch_affine_rows(plan, dof, gm)[: plan.n_nodes]
        for state, d, g, i in zip(states, dof, gm, range(len(states)), strict=True):
            # _set_batch_result, inlined (one Python call less per state)
            state._local = state._local_rows = state._global_rows = None
            state._fresh_joints = None
            state._local_inv = state._global_inv = None
            state._global = rows[..., i]
            state.dof = d
            state.gm = g
        return
    globals_ = forward_kinematics(skeleton, dof, gm)
    for state, d, g, world in zip(states, dof, gm, globals_, strict=True):
        state._set_batch_result(d, g, world)


def _general_or_rigid_inverse(m: np.ndarray) -> np.ndarray:
    """Rigid inverse when every transform is rigid (the normal case), else np.linalg.inv."""
    r = m[..., :3, :3]
    rigid = np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-9) and np.allclose(
        m[..., 3, :], [0.0, 0.0, 0.0, 1.0])
    return rigid_inverse(m) if rigid else np.linalg.inv(m)
