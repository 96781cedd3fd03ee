"""A frozen copy of ``KinematicState.update`` and ``update_states`` as they were before
the frame fast paths of issue 12 (``mocapd/animation/kinematics.py`` at 24faea7), for the
equivalence tests (``tests/animation/test_frame_equivalence.py``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mocapd.animation.kinematics import (
    _AFFINE_ROW,
    _F64,
    LEVELS_MIN_BATCH,
    KinematicState,
    _affine_fast,
    _batch_affine_rows,
    _batch_is_affine,
    _check,
    _compose,
    _einsum,
    _locals_with_sentinel,
    fk_plan,
    forward_kinematics,
)


class ReferenceKinematicState(KinematicState):
    """:class:`KinematicState` with the update of 24faea7."""

    def update(self, dof: np.ndarray, gm: np.ndarray) -> None:
        """Set the posture: DOF values (n_dof,) radians and the GM matrix (4, 4)."""
        rows = self._rows
        if (rows is not None and type(dof) is np.ndarray and type(gm) is np.ndarray
                and dof.dtype == _F64 and gm.dtype == _F64
                and dof.shape == self._plan.dof_nodes.shape and gm.shape == (4, 4)
                and gm[3].tolist() == _AFFINE_ROW):
            self._update_affine(dof, gm)
            return
        dof, gm = _check(self.skeleton, dof, gm)
        if dof.ndim != 1:
            raise ValueError("KinematicState holds one posture: dof must be (n_dof,)")
        plan = self._plan
        if rows is not None and _affine_fast(plan, dof, gm):
            self._update_affine(dof, gm)
            return
        local = _locals_with_sentinel(plan, dof, gm)
        n = plan.n_nodes
        self._local = local[:n]
        self._local_rows = None
        self._global = _compose(plan, local)[:n]
        self._global_rows = None
        self._local_inv = None
        self._global_inv = None
        self.dof = dof.copy()
        self.gm = gm.copy()

    def _update_affine(self, dof: np.ndarray, gm: np.ndarray) -> None:
        """:meth:`update` of an affine posture (float64 arrays, ``gm``'s last row
        (0, 0, 0, 1)): :func:`_compose_affine` on the preallocated arrays (and their
        top-rows views, made once), with no allocation but the sines, the cosines and
        the copies of the inputs."""
        plan = self._plan
        s = np.sin(dof)
        c = np.cos(dof)
        self._rows_flat[plan.affine_index] = np.concatenate((c, c, s, -s))
        self._gm_rows[...] = gm[:3]
        g, top = self._rows, self._rows_top
        gathered = self._gathered
        work, tops = self._work, self._work_tops
        for k, ancestors in enumerate(plan.rounds):
            # mode="clip" (the pointers are in range): with "raise" take buffers its out
            _einsum("ijn,jkn->ikn", top.take(ancestors, axis=2, out=gathered, mode="clip"),
                    g, out=tops[k & 1])
            g, top = work[k & 1], tops[k & 1]
        self._local_rows = self._rows
        self._local = None   # made from the rows on first read
        self._global_rows = g
        self._global = None  # likewise
        self._local_inv = None
        self._global_inv = None
        self.dof = dof.copy()
        self.gm = gm.copy()

    def _set_batch_result(self, dof: np.ndarray, gm: np.ndarray, global_: np.ndarray) -> None:
        """Take one posture of a batch evaluated by :func:`update_states`."""
        self._local = None
        self._local_rows = None
        self._global = global_
        self._global_rows = None
        self._local_inv = None
        self._global_inv = None
        self.dof = dof
        self.gm = gm



def reference_update_states(states: Sequence[KinematicState], dof: np.ndarray,
                            gm: np.ndarray) -> None:
    """Set the postures of several states of one skeleton with one batch FK.

    ``dof`` (N, n_dof) and ``gm`` (N, 4, 4), row ``i`` for ``states[i]``; afterwards
    each state holds what ``states[i].update(dof[i], gm[i])`` gives (to rounding, 1e-12:
    the batch composes level by level). For many agents sharing a skeleton this costs a
    fraction of N single updates: the numpy calls are those of one posture.
    """
    if not states:
        return
    skeleton = states[0].skeleton
    if any(state.skeleton is not skeleton for state in states):
        raise ValueError("update_states: every state must have the same skeleton")
    dof = np.array(dof, dtype=np.float64)
    gm = np.array(gm, dtype=np.float64)
    if dof.shape != (len(states), skeleton.n_dof) or gm.shape != (len(states), 4, 4):
        raise ValueError(f"update_states: dof must be ({len(states)}, {skeleton.n_dof}) and gm "
                         f"({len(states)}, 4, 4), got {dof.shape} and {gm.shape}")
    if len(states) < LEVELS_MIN_BATCH:
        for state, d, g in zip(states, dof, gm, strict=True):
            state.update(d, g)
        return
    # Each state's transforms are a view of the batch (node-major inside: a contiguous
    # copy per agent would cost as much as the batch FK itself).
    plan = fk_plan(skeleton)
    if _batch_is_affine(plan, dof, gm):
        rows = _batch_affine_rows(plan, dof, gm)[: plan.n_nodes]
        for i, state in enumerate(states):
            state._set_batch_result(dof[i], gm[i], rows[..., i])
        return
    globals_ = forward_kinematics(skeleton, dof, gm)
    for state, d, g, world in zip(states, dof, gm, globals_, strict=True):
        state._set_batch_result(d, g, world)

