"""A frozen copy of the agent's frame as it was before the frame fast paths of issue 12
(``mocapd/animation/agent.py`` at 24faea7), for the equivalence tests
(``tests/animation/test_frame_equivalence.py``).

:class:`ReferenceAgent` is an :class:`~mocapd.animation.agent.Agent` whose frame (execute,
contributions, blend, add, corrections) is that code, unchanged; its forward kinematics
is :class:`reference_kinematics.ReferenceKinematicState` (the frozen
``KinematicState.update``). :func:`reference_update_agents` is the frozen batch update,
:func:`reference_advance` the frozen ``Action.advance`` (of ``mocapd/animation/action.py``
at 24faea7; an action whose class has it as ``advance`` runs the frame of that commit).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
from reference_kinematics import ReferenceKinematicState, reference_update_states

from mocapd.animation.action import ADDED, Action, ActionState
from mocapd.animation.agent import Agent
from mocapd.animation.blending import (
    blend_values,
    mix_weights,
    one_level_values_held,
    one_level_weights,
    priority_levels,
)
from mocapd.animation.gm_blending import blend_gm
from mocapd.animation.location import DEFAULT as DEFAULT_LOCATION
from mocapd.animation.skeleton import Posture, Skeleton
from mocapd.animation.weights import WeightTrajectory

log = logging.getLogger("mocapd.animation.agent")

_sum = np.add.reduce  # ndarray.sum without its Python wrapper

try:  # the clip ufunc itself, without np.clip's Python wrapper
    from numpy._core.umath import clip as _clip
except ImportError:  # pragma: no cover - another numpy layout
    _clip = np.clip

# The GM rotation is a product of rotations: round-off drift away from orthonormal
# grows by ~1e-16 per frame, so one Newton step every so many frames is plenty.
_RENORMALISE_EVERY = 64

_STARTING, _ACTIVE, _STOPPING = ActionState.STARTING, ActionState.ACTIVE, ActionState.STOPPING
_action_log = logging.getLogger("mocapd.animation.action")


def reference_advance(self: Action, t: float) -> bool | None:
    """:meth:`execute` without keeping the last good values: ``None`` when the
    action does not contribute to this frame, else whether its generator ran.

    The agent calls this, tests all its actions' values for finiteness at once and
    then gives each action whose generator ran its last good values
    (:meth:`keep_good`).
    """
    state = self.state
    # identity tests: a StrEnum member's hash is a Python-level call
    if state is not _STARTING and state is not _ACTIVE and state is not _STOPPING:
        return None
    trajectory = self.scope.trajectory
    trajectory.value(t)
    if not trajectory.in_transition():
        if state is _STOPPING:
            self.state = ActionState.STOPPED
            self.activated_at = None
            self._aborted = False
            self.scope.clear_effective()
            _action_log.debug("action %s: stopped", self.name)
            return None
        self.state = _ACTIVE
    if self._aborted:
        return False  # fading out on the values of the last good frame
    if self._needs_activation:
        self._needs_activation = False
        # The generator's time origin is the start's own time when it was given (a
        # scenario command between two frames), else this first frame.
        at = self._activation_time
        self.activated_at = t if at is None or at > t else at
        self.on_activate(self.activated_at)
    self.generate(t)
    state = self.state
    if state is _STARTING or state is _ACTIVE or state is _STOPPING:
        return True
    self._remember_good()  # its generator ran, though it no longer contributes
    return None


class _Layout:
    """Where each blended scope goes, in the scopes' concatenated vectors and in the
    dense (actions x slots) matrices (used when there are several priority levels).

    Row and column index arrays for one gather/scatter of all scopes at once, each
    scope's start in the concatenated vector, and what stays the same while the set of
    blended actions does not change: the dense buffers (only the scopes' own entries are
    written each frame, the rest stay zero), the priority levels, the location movers.
    Slot ``n_dof`` is the location.
    """

    def __init__(self, key: tuple, blended: list[Action], n: int) -> None:
        self.key = key
        self.priority = np.array([a.priority for a in blended], dtype=int)
        self.levels = priority_levels(self.priority)
        self.movers = [i for i, a in enumerate(blended) if a.scope.drives_location]
        self.mover_cols = np.array(self.movers, dtype=np.intp)
        self.tracks = [blended[i].location_track for i in self.movers]
        own_cols = [np.append(a.scope.dof, n) if a.scope.drives_location else a.scope.dof
                    for a in blended]
        self.own_rows, self.own_cols, self.own_starts = self._indices(own_cols)
        self.value_rows, self.value_cols, _ = self._indices([a.scope.dof for a in blended])
        #: the blended actions' weight trajectories (set by the agent), and whether
        #: they are all plain :class:`WeightTrajectory` (whose ``generation`` counts
        #: every change of what they hand out)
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
        #: value and held entries, free share of the location)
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

    __slots__ = ("added", "added_spans", "added_start", "blended", "generations", "gm_end",
                 "gm_start", "movers", "spans", "value_size")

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
        #: per added action, the generation of the weights last written into its
        #: scope's effective weights (None: not written, or not counted)
        self.generations: list[int | None] = [None] * len(added)


class _Frame:
    """One frame's contributors and their gathered outputs (see
    :meth:`Agent._contributions`)."""

    __slots__ = ("everything", "gms", "offsets")

    def __init__(self, offsets: _Offsets, everything: np.ndarray,
                 gms: np.ndarray | None) -> None:
        self.offsets = offsets
        self.everything = everything
        self.gms = gms


class ReferenceAgent(Agent):
    """The agent with the frame of 24faea7 (see the module doc); the actions it is given
    advance as :func:`reference_advance` (each gets a subclass of its class with it)."""

    def add_action(self, action: Action) -> Action:
        cls = type(action)
        if cls.advance is not reference_advance:
            action.__class__ = type(f"Reference{cls.__name__}", (cls,),
                                    {"advance": reference_advance, "__slots__": ()})
        return super().add_action(action)

    def __init__(self, name: str, skeleton: Skeleton, kinematics=None) -> None:
        super().__init__(name, skeleton,
                         ReferenceKinematicState if kinematics is None else kinematics)
        self._layout = None
        self._offsets = None

    def _execute(self, t: float) -> tuple[list[Action], list[Action]]:
        """Run every running action; a failing one is counted, stopped and left out.

        Returns the contributing actions and those of them whose generator ran (whose
        output becomes their last good values if it is finite).
        """
        contributing = []
        fresh = []
        for action in self.actions.values():
            try:
                ran = action.advance(t)
            except Exception as exc:  # a plugin's bug must not take the agent down
                self.faults.count("action_failed", f"{action.name}: {exc!r}; action stopped")
                log.debug("action %s failed", action.name, exc_info=True)
                action.abort(t)
                if action.running:  # it fades out on its last good values, from now
                    contributing.append(action)
                continue
            if ran is not None:
                contributing.append(action)
                if ran:
                    fresh.append(action)
        return contributing, fresh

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
        # the trajectory too: the layout keeps them (a scope's may be replaced)
        key = tuple([(a, a.priority, a.scope, a.scope.trajectory) for a in blended])
        if self._layout is None or self._layout.key != key:
            self._layout = _Layout(key, blended, self.skeleton.n_dof)
            self._layout.trajectories = [a.scope.trajectory for a in blended]
            self._layout.counted = all(type(tr) is WeightTrajectory
                                       for tr in self._layout.trajectories)
        return self._layout

    def update(self, t: float) -> Posture:
        """Compute the posture at time ``t`` (seconds, monotonic) and return it.

        The returned posture is also kept as ``self.posture`` and is what the actions see
        next frame; it must not be modified (``copy()`` it to keep one).
        """
        posture = self._frame(t)
        self.kinematics.update(posture.dof, posture.gm)
        return posture

    def _frame(self, t: float) -> Posture:
        """:meth:`update` but the forward kinematics (what :func:`update_agents` batches)."""
        t = self._clock(t)
        frame = self._contributions(*self._execute(t))
        base, base_gm = self._blend(frame)
        out = self._add(base, frame)
        posture = self._correct(Posture(out, base_gm.copy()))
        self.posture = posture
        self._view_dof[:] = posture.dof
        self._view_gm[:] = posture.gm
        return posture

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

    def _contributions(self, contributing: list[Action], fresh: list[Action]) -> _Frame:
        """This frame's blended and added actions with finite output and their outputs.

        Everything the frame reads (the blended values, the held DOF, the locations,
        the added values) is gathered into one vector, tested for finiteness once (its
        sum: any NaN or infinity makes it non-finite; an overflow only sends the frame
        through the per-action search, which then finds nothing). The finite output of
        each action whose generator ran becomes its last good values (a view of that
        vector, which nobody writes). The per-action search runs only on a failure.
        """
        blended = [a for a in contributing if a.mode != ADDED]
        added = [a for a in contributing if a.mode == ADDED] if len(blended) < len(
            contributing) else []
        everything = self._gather(blended, added)
        if not math.isfinite(_sum(everything)):
            for action in fresh:  # each finite output is still its action's last good
                action._remember_good()
            fresh = []
            blended = self._drop_non_finite(blended)
            added = self._drop_non_finite(added)
            everything = self._gather(blended, added)
        offsets = self._offsets
        if offsets is None or offsets.blended != blended or offsets.added != added:
            offsets = self._offsets = _Offsets(blended, added, self.skeleton.n_dof)
        if len(fresh) == len(contributing):
            for action, start, end in offsets.spans:
                action._last_good = everything[start:end]  # Action.keep_good, inlined
        else:
            for action, start, end in offsets.spans:
                if action in fresh:
                    action.keep_good(everything[start:end])
        # Each location through its action's location mode (paper 4.1), against where
        # the agent was last frame; in the default mode the gathered copy as it is.
        movers = offsets.movers
        gms = None
        if movers:
            for a in movers:
                if a.location.mode != DEFAULT_LOCATION:
                    gms = np.array([a.location.apply(a.scope.gm, self._blend_gm)
                                    for a in movers])
                    break
            else:
                gms = everything[offsets.gm_start:offsets.gm_end].reshape(-1, 4, 4)
        return _Frame(offsets, everything, gms)

    def _gather(self, blended: list[Action], added: list[Action]) -> np.ndarray:
        """One vector: blended values, held DOF, locations (flat), added values."""
        pieces = [a.scope.values for a in blended]
        pieces.append(self._held_dof)
        for a in blended:
            if a.scope.drives_location:
                pieces.append(a.scope.gm.reshape(16))
        for a in added:
            pieces.append(a.scope.values)
        return np.concatenate(pieces)

    def _blend(self, frame: _Frame) -> tuple[np.ndarray, np.ndarray]:
        """Equation 1 (blended mode) on the DOF and the GM blend; writes effective weights."""
        n = self.skeleton.n_dof
        blended = frame.offsets.blended
        layout = self._layout_for(blended)
        if blended and len(layout.levels) == 1:
            # The weights half changes only when an own weight or presence does (the
            # trajectories count those changes); the effective weights written into the
            # scopes stay those of the cached weights.
            trajectories = layout.trajectories
            cached = layout.weights
            if layout.counted:
                key: list = [tr.generation for tr in trajectories]
                stale = cached is None or cached[0] != key
            else:  # a subclass may hand out new arrays without counting: their identities
                key = [tr.current for tr in trajectories] + [tr.presence for tr in trajectories]
                stale = cached is None or any(a is not b for a, b in zip(key, cached[0],
                                                                         strict=True))
            if stale:
                flat, free = one_level_weights(
                    np.concatenate([tr.current for tr in trajectories]),
                    np.concatenate([tr.presence for tr in trajectories]),
                    layout.own_cols, n)
                driven = free[:n] == 0.0
                all_driven = bool(driven.all())
                # Equation 1 as one weighted sum: each DOF's blended terms in action
                # order, then its held value times the free share (added last, which
                # is the reference's free * held + sum, to the bit).
                cached = layout.weights = (
                    key, flat[layout.location_pos], all_driven, driven,
                    np.concatenate((flat[layout.value_pos], free[:n])), free[n])
                for scope, start, end, moves in layout.spans:
                    scope.effective[:] = flat[start:end]
                    scope.gm_effective = float(flat[end]) if moves else 0.0
            _, location_weights, all_driven, driven, weights, free_location = cached
            base = one_level_values_held(weights, layout.held_cols, frame.everything, n)
        else:
            values = frame.everything[: frame.offsets.value_size]
            if blended:
                trajectories = [a.scope.trajectory for a in blended]
                own_flat = np.concatenate([tr.current for tr in trajectories])
                presence_flat = np.concatenate([tr.presence for tr in trajectories])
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
            for scope, start, end, moves in layout.spans:
                scope.effective[:] = flat[start:end]
                scope.gm_effective = float(flat[end]) if moves else 0.0
        base_gm = self._held_gm
        if frame.gms is not None:
            base_gm = blend_gm(
                self._held_gm,
                frame.gms,
                location_weights,
                layout.tracks,
                renormalise=self.frames % _RENORMALISE_EVERY == 0,
            )
        # What the remainder keeps from now on: the value of each fully driven slot.
        if all_driven:
            self._held_dof = base
        else:
            np.copyto(self._held_dof, base, where=driven)
        if free_location == 0.0:
            self._held_gm = base_gm
        self._blend_gm = base_gm
        return base, base_gm

    def _add(self, base: np.ndarray, frame: _Frame) -> np.ndarray:
        """Equation 1's added mode on top of ``base``, then the DOF limits."""
        out = base.copy() if base is self._held_dof else base
        offsets = frame.offsets
        if offsets.added:
            everything = frame.everything
            generations = offsets.generations
            for i, (action, start, end) in enumerate(offsets.added_spans):
                # not mixed with anything: own weight = effective weight (written again
                # only when the trajectory's weights change)
                scope = action.scope
                effective = scope.effective
                trajectory = scope.trajectory
                if type(trajectory) is not WeightTrajectory:
                    effective[:] = trajectory.current[: end - start]
                elif generations[i] != trajectory.generation:
                    effective[:] = trajectory.current[: end - start]
                    generations[i] = trajectory.generation
                out[scope.dof] += effective * everything[start:end]
        return _clip(out, self._lower, self._upper, out=out)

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

    # -- reporting -----------------------------------------------------------------------


def reference_update_agents(agents: Sequence[Agent], t: float) -> list[Posture]:
    """Update every agent at time ``t``, in order; returns their postures.

    Each agent's frame is what :meth:`Agent.update` computes; the forward kinematics of
    the agents that share a skeleton (with the default :class:`ReferenceKinematicState`) runs as
    one batch (:func:`mocapd.animation.kinematics.update_states`), which for many
    agents costs a fraction of one FK per agent. An agent with a correction that reads
    another agent's kinematics of this frame (``Correction.reads_other_agents``: one
    carried by another, :mod:`mocapd.animation.attachment`) gets the agents before it
    their FK first, as in a sequence of updates. The postures
    are those of ``[agent.update(t) for agent in agents]`` and the kinematic states
    equal theirs to rounding (1e-12).
    """
    postures: list[Posture] = []
    pending: list[int] = []
    for agent in agents:
        if pending and any(getattr(c, "reads_other_agents", False)
                           for c in agent.corrections):
            _batch_kinematics(agents, postures, pending)
            pending = []
        postures.append(agent._frame(t))
        pending.append(len(postures) - 1)
    _batch_kinematics(agents, postures, pending)
    return postures


def _batch_kinematics(agents: Sequence[Agent], postures: list[Posture],
                      members: list[int]) -> None:
    """Forward kinematics of ``agents[i]`` for ``i`` in ``members``, batched by skeleton."""
    groups: dict[int, list[int]] = {}
    for i in members:
        agent = agents[i]
        if type(agent.kinematics) is ReferenceKinematicState:
            groups.setdefault(id(agent.skeleton), []).append(i)
        else:
            agent.kinematics.update(postures[i].dof, postures[i].gm)
    for group in groups.values():
        reference_update_states([agents[i].kinematics for i in group],
                      np.array([postures[i].dof for i in group]),
                      np.array([postures[i].gm for i in group]))

