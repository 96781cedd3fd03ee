"""The agent: a skeleton, its actions and the meta-controller that mixes them (paper 3.2-3.4).

Each frame, :meth:`Agent.update` executes the running actions (each writes its own
scope), resolves their weights by priority (:func:`mocapd.animation.blending.mix_weights`), blends
the DOF with Equation 1 and the location with :func:`mocapd.animation.gm_blending.blend_gm`, runs
the corrections (an ordered list of :class:`Correction`, empty by default), and updates
the forward kinematics. Only the agent writes postures; actions read them through a
read-only :class:`~mocapd.animation.action.PostureView`.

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
from typing import Any

import numpy as np

from mocapd.animation import plugins
from mocapd.animation.action import (
    ADDED,
    Action,
    ActionConflictError,
    ActionParameterError,
    ActionStateError,
    PostureView,
)
from mocapd.animation.attachment import Attached
from mocapd.animation.blending import (
    blend_values,
    mix_weights,
    one_level_values,
    one_level_weights,
    priority_levels,
)
from mocapd.animation.correction import Correction
from mocapd.animation.gm_blending import blend_gm
from mocapd.animation.kinematics import KinematicState, update_states
from mocapd.animation.motion_flow import MotionFlow
from mocapd.animation.skeleton import Posture, Skeleton
from mocapd.faults import FaultCounter

log = logging.getLogger(__name__)

# The GM rotation is a product of rotations: round-off drift away from orthonormal
# grows by ~1e-16 per frame, so one Newton step every so many frames is plenty.
_RENORMALISE_EVERY = 64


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
        #: the one-level weights while the trajectories' arrays stay the same: (those
        #: arrays, flat, free, flat of the DOF entries, location weights, all driven)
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
        self._layout: _Layout | None = None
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
        # What actions see: the last published posture, read-only.
        self._view_dof = np.array(rest.dof, dtype=float)
        self._view_gm = np.array(rest.gm, dtype=float)
        self.view = PostureView(self._view_dof, self._view_gm)
        limits = np.asarray(skeleton.dof_limits, dtype=float)
        self._lower = limits[:, 0].copy()
        self._upper = limits[:, 1].copy()
        self.kinematics = kinematics(skeleton)
        self.kinematics.update(self.posture.dof, self.posture.gm)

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

    def _execute(self, t: float) -> list[Action]:
        """Run every running action; a failing one is counted, stopped and left out."""
        contributing = []
        for action in self.actions.values():
            if not action.running:
                continue
            try:
                if action.execute(t):
                    contributing.append(action)
            except Exception as exc:  # a plugin's bug must not take the agent down
                self.faults.count("action_failed", f"{action.name}: {exc!r}; action stopped")
                log.debug("action %s failed", action.name, exc_info=True)
                action.abort(t)
                if action.running:  # it fades out on its last good values, from now
                    contributing.append(action)
        return contributing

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
        key = tuple([(a, a.priority, a.scope) for a in blended])
        if self._layout is None or self._layout.key != key:
            self._layout = _Layout(key, blended, self.skeleton.n_dof)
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
        blended, added, blended_values, gms = self._contributions(self._execute(t))
        base, base_gm = self._blend(blended, blended_values, gms)
        out = self._add(base, added)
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

    def _contributions(
        self, contributing: list[Action]
    ) -> tuple[list[Action], list[Action], np.ndarray | None, np.ndarray | None]:
        """Blended and added actions with finite output, the blended values gathered
        into one vector and the location contributions stacked (None when empty).

        One finiteness test over everything (on the vectors the blend gathers anyway);
        the per-action search only runs on a failure.
        """
        blended = [a for a in contributing if a.mode != ADDED]
        added = [a for a in contributing if a.mode == ADDED]
        for attempt in range(2):
            gm_list = [a.scope.gm for a in blended if a.scope.drives_location]
            # Blended values first (the blend's vector is a view of them), then the
            # locations and the added values: one concatenation, one test.
            pieces = [a.scope.values for a in blended]
            size = sum(len(p) for p in pieces)
            pieces += [g.ravel() for g in gm_list] + [a.scope.values for a in added]
            everything = np.concatenate(pieces) if pieces else np.zeros(0)
            values = everything[:size] if blended else None
            if attempt or np.isfinite(everything).all():
                break
            blended = self._drop_non_finite(blended)
            added = self._drop_non_finite(added)
        # Each location through its action's location mode (paper 4.1), against where
        # the agent was last frame.
        movers = [a for a in blended if a.scope.drives_location]
        gms = np.array([a.location.apply(a.scope.gm, self._blend_gm) for a in movers]) \
            if movers else None
        return blended, added, values, gms

    def _blend(
        self, blended: list[Action], blended_values: np.ndarray | None, gms: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Equation 1 (blended mode) on the DOF and the GM blend; writes effective weights."""
        n = self.skeleton.n_dof
        layout = self._layout_for(blended)
        if blended:
            trajectories = [a.scope.trajectory for a in blended]
            weights = [tr.current for tr in trajectories] + [tr.presence for tr in trajectories]
        if blended and len(layout.levels) == 1:
            # The weights half changes only when an own weight or presence does: the
            # trajectories hand out the same arrays while they hold still.
            cached = layout.weights
            if cached is None or any(a is not b for a, b in zip(weights, cached[0],
                                                                 strict=True)):
                half = len(blended)
                flat, free = one_level_weights(np.concatenate(weights[:half]),
                                               np.concatenate(weights[half:]),
                                               layout.own_cols, n)
                cached = layout.weights = (weights, flat, free, flat[layout.value_pos],
                                           flat[layout.location_pos],
                                           bool((free[:n] == 0.0).all()))
            _, flat, free, value_weights, location_weights, all_driven = cached
            base = one_level_values(value_weights, layout.value_cols, blended_values,
                                    self._held_dof, free)
        else:
            all_driven = None
            if blended:
                own_flat = np.concatenate(weights[: len(blended)])
                presence_flat = np.concatenate(weights[len(blended):])
            # Own weights and values, dense over (actions x slots), slot n the location:
            # one scatter of every scope into the layout's buffers.
            own = layout.own
            presence = layout.presence
            values = layout.values
            if blended:
                own[layout.own_rows, layout.own_cols] = own_flat
                presence[layout.own_rows, layout.own_cols] = presence_flat
                values[layout.value_rows, layout.value_cols] = blended_values
            effective, free = mix_weights(own, presence, layout.priority, layout.levels)
            base = blend_values(self._held_dof, values, effective[:, :n], free[:n])
            flat = effective[layout.own_rows, layout.own_cols]
            location_weights = effective[layout.mover_cols, n]
        base_gm = self._held_gm
        if gms is not None:
            base_gm = blend_gm(
                self._held_gm,
                gms,
                location_weights,
                layout.tracks,
                renormalise=self.frames % _RENORMALISE_EVERY == 0,
            )
        # What the remainder keeps from now on: the value of each fully driven slot.
        if all_driven is None:
            all_driven = bool((free[:n] == 0.0).all())
        if all_driven:
            self._held_dof = base
        else:
            np.copyto(self._held_dof, base, where=free[:n] == 0.0)
        if free[n] == 0.0:
            self._held_gm = base_gm
        self._blend_gm = base_gm
        for scope, start, end, moves in layout.spans:
            scope.effective[:] = flat[start:end]
            scope.gm_effective = float(flat[end]) if moves else 0.0
        return base, base_gm

    def _add(self, base: np.ndarray, added: list[Action]) -> np.ndarray:
        """Equation 1's added mode on top of ``base``, then the DOF limits."""
        out = base.copy()
        for action in added:  # not mixed with anything: own weight = effective weight
            scope = action.scope
            scope.effective[:] = scope.trajectory.current[: scope.size]
            out[scope.dof] += scope.effective * scope.values
        return np.minimum(np.maximum(out, self._lower, out=out), self._upper, out=out)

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

    def effective_weights(self) -> dict[str, float]:
        """Per action, its largest effective weight over its scope (0 when not running).

        The largest, because an action taken over on some parts still fully controls
        the others; ``part_weights`` gives the detail.
        """
        out = {}
        for name, action in self.actions.items():
            scope = action.scope
            w = float(scope.effective.max()) if scope.size else 0.0
            if scope.drives_location:
                w = max(w, scope.gm_effective)
            out[name] = w if action.running else 0.0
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
    agents costs a fraction of one FK per agent. An agent carried by another
    (:mod:`mocapd.animation.attachment`) reads its carrier's kinematics of this frame,
    so the agents before it get theirs first, as in a sequence of updates. The postures
    are those of ``[agent.update(t) for agent in agents]`` and the kinematic states
    equal theirs to rounding (1e-12).
    """
    postures: list[Posture] = []
    pending: list[int] = []
    for agent in agents:
        if pending and any(isinstance(c, Attached) and c.attached for c in agent.corrections):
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
        if type(agent.kinematics) is KinematicState:
            groups.setdefault(id(agent.skeleton), []).append(i)
        else:
            agent.kinematics.update(postures[i].dof, postures[i].gm)
    for group in groups.values():
        update_states([agents[i].kinematics for i in group],
                      np.array([postures[i].dof for i in group]),
                      np.array([postures[i].gm for i in group]))
