"""Poses and damaged inputs for the solver's equivalence tests against its frozen copies.

``frames`` makes segment and GM rotations from a cycle of pose kinds (random poses,
small steps, DOF on or past their limits, near-lock shoulders and hips, arbitrary
orientations), with or without the readings' rounding; ``inputs`` adds held sensors,
free DOF and NaN readings to them. Each draws from the generator it is given in a fixed
order, so a seed gives a test the same poses every run.
"""

from collections.abc import Iterator, Sequence

import numpy as np

from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import Skeleton
from mocapd.mocap.solver import DEFAULT_ZERO_SHARE
from mocapd.rotations import rotvec_to_matrix

LOCK_DOF = ("l_shoulder_abduction", "r_shoulder_abduction", "l_hip_abduction")
KINDS = ("random", "step", "same", "on_limit", "past_limit", "arbitrary")

Frame = tuple[np.ndarray, np.ndarray]


def turns(rng: np.random.Generator, n: int, angle: float | tuple[float, float],
          log: bool = False) -> np.ndarray:
    """``n`` rotation matrices about random axes (normal draws): by ``angle`` (rad), or by
    an angle drawn uniformly from the range ``angle`` after the axes; with ``log`` the
    range is of the angle's decimal exponent."""
    v = rng.normal(size=(n, 3))
    if isinstance(angle, tuple):
        angle = rng.uniform(angle[0], angle[1], n)
        if log:
            angle = 10.0 ** angle
    v *= (angle / np.linalg.norm(v, axis=1))[:, None]
    return rotvec_to_matrix(v)


def frames(skeleton: Skeleton, nodes: np.ndarray, rng: np.random.Generator, n: int, *,
           cycle: Sequence[str], step: float, lock_at: Sequence[int],
           lock_exponents: tuple[float, float], exact_lock_every: int,
           rounding_every: int | None = None) -> list[Frame]:
    """``n`` frames of (segment rotations, GM rotation), frame ``k`` of kind
    ``cycle[k % len(cycle)]`` (one of ``KINDS``):

    - ``random``: DOF uniform within their limits;
    - ``step``: the last DOF plus normal steps of ``step`` rad, clipped to the limits;
    - ``same``: the last DOF;
    - ``on_limit``: random DOF, about 40 % of them on a limit;
    - ``past_limit``: random DOF, about 30 % of them past a limit by up to 1 rad;
    - ``arbitrary``: random rotations of up to 3 rad for the segments.

    The DOF the solver leaves at rest stay there. At the cycle's positions ``lock_at``
    the shoulders' and the left hip's abduction sit at pi/2 off by ``10 **``
    (uniform in ``lock_exponents``) either way, by 0 where ``k % exact_lock_every == 0``.
    The GM rotation is random every frame. With ``rounding_every``, a frame with
    ``k % rounding_every`` non-zero (not an arbitrary one) has the readings' rounding:
    about 1e-5 .. 1e-3 rad about a random axis per segment.
    """
    lim = skeleton.dof_limits
    lock = [skeleton.dof_index(name) for name in LOCK_DOF]
    # the joints the solver leaves at rest stay there: the lock is the fitted joint's
    rest = [int(d) for j in skeleton.joints for d in j.dofs
            if (j.name[2:] if j.name[:2] in ("l_", "r_") else j.name) in DEFAULT_ZERO_SHARE]
    dof = skeleton.rest_dof.copy()
    gm = skeleton.rest_gm.copy()
    out = []
    for k in range(n):
        kind = cycle[k % len(cycle)]
        if kind == "random":
            dof = rng.uniform(lim[:, 0], lim[:, 1])
        elif kind == "step":
            dof = np.clip(dof + rng.normal(0.0, step, len(dof)), lim[:, 0], lim[:, 1])
        elif kind == "on_limit":
            # (then the rounding puts them just past it)
            dof = rng.uniform(lim[:, 0], lim[:, 1])
            at = rng.random(len(dof)) < 0.4
            dof[at] = np.where(rng.random(at.sum()) < 0.5, lim[at, 0], lim[at, 1])
        elif kind == "past_limit":
            dof = rng.uniform(lim[:, 0], lim[:, 1])
            past = rng.random(len(dof)) < 0.3
            over = rng.uniform(0.0, 1.0, past.sum())
            dof[past] = np.where(rng.random(past.sum()) < 0.5, lim[past, 0] - over,
                                 lim[past, 1] + over)
        else:
            assert kind in KINDS, kind
        dof[rest] = skeleton.rest_dof[rest]
        if k % len(cycle) in lock_at:
            for d in lock:
                off = 0.0 if k % exact_lock_every == 0 else (
                    10.0 ** rng.uniform(*lock_exponents) * rng.choice([-1, 1]))
                dof[d] = np.pi / 2 + off
        gm[:3, :3] = rotvec_to_matrix(rng.normal(0.0, 1.0, 3))
        rot = forward_kinematics(skeleton, dof, gm)[nodes, :3, :3]
        if kind == "arbitrary":
            rot = turns(rng, len(nodes), (0.0, 3.0))
        elif rounding_every and k % rounding_every:
            rot = rot @ turns(rng, len(nodes), (-5.0, -3.0), log=True)
        out.append((rot, gm[:3, :3].copy()))
    return out


def inputs(frames: Sequence[Frame], rng: np.random.Generator, scope: int, *,
           held_every: int, nan_every: int
           ) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray | None,
                               np.ndarray | None]]:
    """``(k, segment rotations, GM rotation, free, held)`` for each frame: frames with
    ``k % held_every`` in 3, 4, 5 have a sensor (or two) held and about 30 % of the
    ``scope`` DOF free; one segment's reading is NaN where ``k % nan_every`` is
    ``nan_every - 1``."""
    for k, (rot, gm_rot) in enumerate(frames):
        held = None
        if k % held_every in (3, 4, 5):       # a sensor (or two) held for a while
            held = np.zeros(len(rot), dtype=bool)
            held[rng.choice(len(rot), 1 + k % 2, replace=False)] = True
        free = None if held is None else rng.random(scope) < 0.3
        if k % nan_every == nan_every - 1:
            rot = rot.copy()
            rot[rng.integers(len(rot))] = np.nan
        yield k, rot, gm_rot, free, held
