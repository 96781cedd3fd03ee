"""Buffer actions between two actions in sequence (paper section 4.5, Figure 16).

Two actions that are flawless on their own can collide when one follows the other: the
blend of the first one's last posture and the second one's first moves the limbs along
a path neither action was made for (the paper's "be attentive" then "what's the time":
the left hand goes through the body). :func:`plan_buffer` simulates the direct
transition on a scratch agent (fresh copies of both actions, the real blending, the
transition sampled at ``rate``) and asks the self-collision query
(:class:`~mocapd.animation.collision.SelfCollision`) for penetrations. When there is
one, it inserts one of the paper's two buffers and simulates again:

- ``"action"``: a buffer action between them, holding the rest posture on the body
  parts concerned (:class:`RestPoseAction`): A fades out while the rest pose fades in,
  then the rest pose fades out while B fades in. B starts one transition later.
- ``"frame"``: a rest-posture frame merged into the start of B (:class:`RestLeadIn`):
  B starts on time, holding the rest pose on the parts concerned while A fades out,
  then moves to its own first frame over a lead-in; its clock starts after that.

The *body parts concerned* are those that move the two colliding geometries relative
to each other (the DOF on the tree path between their nodes), among the parts A or B
drive. The returned :class:`BufferPlan` says what was done and the depths measured;
:meth:`BufferPlan.install` adds the buffer action to the real agent and
:meth:`BufferPlan.commands` gives the timeline to run (a :class:`Sequencer` runs it).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from mocapd.animation.action import (
    Action,
    ActionParameterError,
    Param,
    PostureView,
    SpecialisedAction,
)
from mocapd.animation.agent import Agent
from mocapd.animation.collision import SelfCollision
from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import Skeleton

__all__ = [
    "BUFFER_STRATEGIES",
    "BufferPlan",
    "PlannedCommand",
    "RestLeadIn",
    "RestPoseAction",
    "Sequencer",
    "TransitionCheck",
    "clone_action",
    "concerned_parts",
    "plan_buffer",
]

#: ``auto``: the rest action (the paper's simplest case) if it clears the collision,
#: else the merged rest frame; ``action``: always the rest action; ``frame``: always
#: the merged frame; ``off``: only measure the direct transition.
BUFFER_STRATEGIES = ("auto", "action", "frame", "off")


class RestPoseAction(SpecialisedAction):
    """Holds the skeleton's rest posture on some body parts (a buffer action, 4.5).

    Like a one-frame keyframe clip of the rest posture: absolute DOF values, no
    location. ``body_parts`` chooses the parts (default: every part).
    """

    kind: ClassVar[str] = "rest-pose"
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("body_parts", "str_list", (), "the parts held at rest (default: all)",
              runtime=False),
    )

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        parts = self.params["body_parts"] or tuple(skeleton.body_part_names)
        try:
            mask = skeleton.body_part_mask(list(parts))
        except ValueError as exc:
            raise ActionParameterError(f"rest-pose: {exc}") from None
        dof = np.nonzero(mask)[0]
        self._rest = np.asarray(skeleton.rest_dof, dtype=float)[dof].copy()
        return set(parts), dof, False

    def generate(self, t: float) -> None:
        self.scope.values[:] = self._rest


class RestLeadIn(Action):
    """Another action with a rest-posture frame merged into its start (4.5).

    For ``hold`` seconds after activation the DOF of ``parts`` hold their rest values,
    then over ``lead`` seconds they go to the inner action's first frame (linearly, as a
    keyframe interpolates between a rest frame and its first frame); meanwhile its other
    DOF hold that first frame. Then the inner action plays from its own start (its clock
    begins ``hold + lead`` after the activation).
    The inner action must be a fresh one that is not in any agent: this action runs its
    generator (its own life cycle is not used, so an inner clip's ``at_end = "stop"``
    does not stop the lead-in: stop it like any action). It takes the inner action's
    body parts, DOF and location.
    """

    kind: ClassVar[str] = "rest-lead-in"

    def __init__(self, name: str, inner: Action, lead: float, hold: float = 0.0,
                 parts: Iterable[str] | None = None) -> None:
        if inner.running:
            raise ActionParameterError(f"rest-lead-in: action '{inner.name}' is running; "
                                       "give a fresh copy")
        lead = float(lead)
        hold = float(hold)
        if not (math.isfinite(lead) and lead > 0.0):
            raise ActionParameterError(f"rest-lead-in: lead must be > 0 s, got {lead!r}")
        if not (math.isfinite(hold) and hold >= 0.0):
            raise ActionParameterError(f"rest-lead-in: hold must be >= 0 s, got {hold!r}")
        skeleton = inner.skeleton
        super().__init__(name, skeleton, inner.parts, inner.scope.dof,
                         inner.scope.drives_location)
        self.modes = inner.modes
        self.default_mode = inner.default_mode
        self.mode = inner.default_mode
        self.inner = inner
        self.lead = lead
        self.hold = hold
        chosen = inner.parts if parts is None else frozenset(parts)
        mask = skeleton.body_part_mask(sorted(chosen)) if chosen else np.zeros(
            skeleton.n_dof, dtype=bool)
        self._merged = mask[self.scope.dof]
        self.lead_parts = frozenset(chosen)
        self._rest = np.asarray(skeleton.rest_dof, dtype=float)[self.scope.dof]
        self._first = np.zeros(self.scope.size)
        self._first_gm: np.ndarray | None = None
        self._t0 = 0.0
        self._inner_started = False

    def bind(self, view: PostureView) -> None:
        super().bind(view)
        self.inner.bind(view)

    def set_params(self, **params: Any) -> None:
        """Change the inner action's runtime parameters."""
        self.inner.set_params(**params)

    def on_activate(self, t: float) -> None:
        self._t0 = t
        self._inner_started = False
        self.inner.on_activate(t)
        self.inner.generate(t)
        self._first = np.array(self.inner.scope.values, dtype=float)
        if self.scope.drives_location:
            self._first_gm = np.array(self.inner.scope.gm, dtype=float)

    def generate(self, t: float) -> None:
        tau = t - self._t0
        if tau < self.hold + self.lead:
            u = max(0.0, tau - self.hold) / self.lead
            values = self.scope.values
            values[:] = self._first
            merged = self._merged
            values[merged] = (1.0 - u) * self._rest[merged] + u * self._first[merged]
            if self._first_gm is not None:
                self.scope.gm[:] = self._first_gm
            return
        if not self._inner_started:
            self._inner_started = True
            self.inner.on_activate(self._t0 + self.hold + self.lead)
        self.inner.generate(t)
        self.scope.values[:] = self.inner.scope.values
        if self.scope.drives_location:
            self.scope.gm[:] = self.inner.scope.gm


def clone_action(action: Action, name: str | None = None) -> Action:
    """A fresh copy of a specialised action (same kind, same parameters)."""
    if not isinstance(action, SpecialisedAction):
        raise ActionParameterError(
            f"action '{action.name}' ({action.kind}) cannot be copied: buffer planning "
            "needs specialised actions (made from their parameters)")
    return type(action)(name or action.name, action.skeleton, **action.params)


def concerned_parts(skeleton: Skeleton, geometries: Iterable[tuple[str, str]],
                    among: Iterable[str]) -> tuple[str, ...]:
    """Body parts (of ``among``) whose DOF move each pair of geometries relative to each
    other: the 1-DOF nodes on the tree path between the two geometries' nodes."""
    node_of = {g.name: int(g.node) for g in skeleton.geometries}
    parents = skeleton.parents
    among = set(among)
    found: set[str] = set()
    for a, b in geometries:
        chain_a, chain_b = [], []
        i = node_of[a]
        while i >= 0:
            chain_a.append(i)
            i = int(parents[i])
        i = node_of[b]
        while i >= 0:
            chain_b.append(i)
            i = int(parents[i])
        common = set(chain_a) & set(chain_b)
        path = [n for n in chain_a + chain_b if n not in common]
        for node in path:
            d = int(skeleton.node_dof[node])
            if d >= 0:
                part = skeleton.body_part_names[int(skeleton.part_of_dof[d])]
                if part in among:
                    found.add(part)
    return tuple(p for p in skeleton.body_part_names if p in found)


@dataclass
class TransitionCheck:
    """The self-collision depths over one simulated transition.

    ``times`` (T,) seconds from the switch, ``depths`` (T,) the largest penetration
    depth over the pairs at each sample (metres, positive: overlap), ``max_depth`` their
    maximum, ``pairs`` the penetrating pairs ``(geometry, geometry, depth)`` deepest
    first.
    """

    times: np.ndarray
    depths: np.ndarray
    max_depth: float
    pairs: list[tuple[str, str, float]]

    @property
    def collides(self) -> bool:
        """Whether some pair penetrated."""
        return bool(self.pairs)


@dataclass(frozen=True)
class PlannedCommand:
    """One command of a plan: ``command`` ("start" or "stop") of ``action`` at ``time``."""

    time: float
    command: str
    action: str
    weight: float = 1.0
    duration: float = 0.5


@dataclass
class BufferPlan:
    """What :func:`plan_buffer` decided for A then B.

    ``buffer`` is ``"none"`` (the direct transition is clear, or the strategy is off),
    ``"action"`` (a rest-pose action between them) or ``"frame"`` (a rest frame merged
    into B's start). ``parts`` the body parts the buffer puts at rest, ``direct`` and
    ``buffered`` the checks of the direct and the chosen transition, ``delay`` how much
    later B's own motion begins than in the direct sequence (the rest action: B starts
    one transition later; the merged frame: B starts on time and its clip after the
    hold and the lead-in), ``tried`` the largest depth of each buffer tried,
    ``buffer_action`` the action
    :meth:`install` adds (None without a buffer), ``cleared`` whether the buffered
    transition is free of penetration.
    """

    first: str
    second: str
    transition: float
    buffer: str
    parts: tuple[str, ...]
    direct: TransitionCheck
    buffered: TransitionCheck | None = None
    delay: float = 0.0
    buffer_action: Action | None = None
    tried: dict[str, float] = field(default_factory=dict)

    @property
    def cleared(self) -> bool:
        """Whether the chosen sequence (buffered or direct) has no penetration."""
        check = self.buffered if self.buffered is not None else self.direct
        return not check.collides

    @property
    def second_name(self) -> str:
        """The action to start for B: B itself, or its rest lead-in."""
        if self.buffer == "frame" and self.buffer_action is not None:
            return self.buffer_action.name
        return self.second

    def install(self, agent: Agent) -> None:
        """Add the buffer action (if any) to ``agent`` (not yet there)."""
        if self.buffer_action is not None and self.buffer_action.name not in agent.actions:
            agent.add_action(self.buffer_action)

    def commands(self, at: float, weight: float = 1.0) -> list[PlannedCommand]:
        """The commands of the sequence, the switch from A at time ``at``."""
        d = self.transition
        if self.buffer == "action" and self.buffer_action is not None:
            rest = self.buffer_action.name
            return [PlannedCommand(at, "stop", self.first, duration=d),
                    PlannedCommand(at, "start", rest, weight, d),
                    PlannedCommand(at + self.delay, "stop", rest, duration=d),
                    PlannedCommand(at + self.delay, "start", self.second, weight, d)]
        return [PlannedCommand(at, "stop", self.first, duration=d),
                PlannedCommand(at, "start", self.second_name, weight, d)]

    def describe(self) -> dict[str, Any]:
        """A JSON-able summary (what was done and the depths, millimetres)."""
        out: dict[str, Any] = {
            "first": self.first,
            "second": self.second,
            "buffer": self.buffer,
            "parts": list(self.parts),
            "direct_max_depth_mm": 1000.0 * self.direct.max_depth,
            "direct_pairs": [[a, b, 1000.0 * d] for a, b, d in self.direct.pairs],
            "delay": self.delay,
            "cleared": self.cleared,
        }
        if self.buffered is not None:
            out["buffered_max_depth_mm"] = 1000.0 * self.buffered.max_depth
        if self.tried:
            out["tried_mm"] = {k: 1000.0 * v for k, v in self.tried.items()}
        return out


class Sequencer:
    """Runs planned commands on an agent when their time comes.

    Call :meth:`run_due` with the frame time before ``agent.update(t)``; each command
    runs at the first frame at or after its time.
    """

    def __init__(self, agent: Agent, commands: Iterable[PlannedCommand] = ()) -> None:
        self.agent = agent
        self.pending: list[PlannedCommand] = []
        self.add(commands)

    def add(self, commands: Iterable[PlannedCommand]) -> None:
        """Queue more commands (kept in time order, stops before starts at one time)."""
        self.pending.extend(commands)
        self.pending.sort(key=lambda c: (c.time, c.command != "stop"))

    def run_due(self, t: float) -> list[PlannedCommand]:
        """Run every command due at ``t``; returns them."""
        done = []
        while self.pending and self.pending[0].time <= t + 1e-9:
            c = self.pending.pop(0)
            at = min(c.time, t)  # each at its own time (the agent is brought there first)
            if c.command == "start":
                self.agent.start(c.action, weight=c.weight, duration=c.duration, t=at)
            else:
                self.agent.stop(c.action, duration=c.duration, t=at)
            done.append(c)
        return done


def _simulate(skeleton: Skeleton, first: Action, actions: list[Action],
              commands: list[PlannedCommand], switch: float, window: float, rate: float,
              query: SelfCollision, tolerance: float) -> TransitionCheck:
    """Play A from rest, then ``commands``; the collision depths over the window."""
    agent = Agent("buffer-check", skeleton, kinematics=_NoKinematics)
    for action in actions:
        agent.add_action(action)
    sequencer = Sequencer(agent, [PlannedCommand(0.0, "start", first.name, 1.0, 0.0),
                                  *commands])
    # Frames at the rate before the switch, then from the switch itself to the end of
    # the window (its last sample exactly there).
    before = [k / rate for k in range(math.ceil(switch * rate - 1e-9))]
    n_window = math.ceil(window * rate - 1e-9)
    samples = before + [switch + min(window, j / rate) for j in range(n_window + 1)]
    times = []
    dof = []
    gm = []
    for t in samples:
        sequencer.run_due(t)
        posture = agent.update(t)
        if t >= switch:
            times.append(t - switch)
            dof.append(posture.dof.copy())
            gm.append(posture.gm.copy())
    g = forward_kinematics(skeleton, np.array(dof), np.array(gm))
    depths = query.depths(g)
    per_frame = depths.max(axis=1) if depths.shape[1] else np.full(len(times), -np.inf)
    deepest = depths.max(axis=0) if depths.shape[1] else np.zeros(0)
    hits = np.nonzero(deepest > tolerance)[0]
    hits = hits[np.argsort(-deepest[hits])]
    pairs = [(*query.pair_names[i], float(deepest[i])) for i in hits]
    return TransitionCheck(np.array(times), per_frame, float(per_frame.max()), pairs)


class _NoKinematics:
    """The scratch agent needs postures only: the check composes them in one batch."""

    def __init__(self, skeleton: Skeleton) -> None:
        self.skeleton = skeleton

    def update(self, dof: np.ndarray, gm: np.ndarray) -> None:
        """Nothing."""


def plan_buffer(
    skeleton: Skeleton,
    first: Action,
    second: Action,
    *,
    switch: float | None = None,
    transition: float = 0.5,
    strategy: str = "auto",
    lead: float | None = None,
    hold: float | None = None,
    rate: float = 60.0,
    query: SelfCollision | None = None,
    tolerance: float = 0.0,
) -> BufferPlan:
    """Check A then B for self-collision and choose a buffer (see the module doc).

    ``first`` and ``second`` are specialised actions (they are copied, not run);
    ``switch`` is when A stops and B starts, seconds after A's start (default: A's
    ``duration``, the length of a keyframe clip); ``transition`` the fade of every
    command; ``hold`` and ``lead`` how long a merged rest frame holds the rest pose
    and then moves to B's first frame (both default to the transition, so that A fades
    out towards the rest pose before B's own motion begins);
    ``rate`` the sampling rate; ``query`` the collision query (default: every pair of
    the skeleton's geometries, :class:`~mocapd.animation.collision.SelfCollision`);
    ``tolerance`` the depth (metres) counted as a penetration.
    """
    if strategy not in BUFFER_STRATEGIES:
        raise ActionParameterError(f"buffer strategy must be one of "
                                   f"{', '.join(BUFFER_STRATEGIES)}, got {strategy!r}")
    if first.skeleton is not skeleton or second.skeleton is not skeleton:
        raise ActionParameterError("both actions must be made for this skeleton")
    if switch is None:
        switch = getattr(first, "duration", None)
        if switch is None:
            raise ActionParameterError(f"action '{first.name}' has no duration: give the "
                                       "switch time")
    switch = float(switch)
    transition = float(transition)
    if not (math.isfinite(switch) and switch >= 0.0):
        raise ActionParameterError(f"switch must be >= 0 s, got {switch!r}")
    if not (math.isfinite(transition) and transition > 0.0):
        raise ActionParameterError(f"transition must be > 0 s, got {transition!r}")
    if not (math.isfinite(rate) and rate > 0.0):
        raise ActionParameterError(f"rate must be > 0, got {rate!r}")
    lead = transition if lead is None else float(lead)
    hold = transition if hold is None else float(hold)
    query = SelfCollision(skeleton) if query is None else query
    d = transition
    a_name, b_name = first.name, second.name

    def check(actions: list[Action], commands: list[PlannedCommand],
              window: float) -> TransitionCheck:
        return _simulate(skeleton, actions[0], actions, commands, switch, window, rate,
                         query, tolerance)

    direct = check([clone_action(first), clone_action(second)],
                   [PlannedCommand(switch, "stop", a_name, duration=d),
                    PlannedCommand(switch, "start", b_name, 1.0, d)], d)
    plan = BufferPlan(a_name, b_name, d, "none", (), direct)
    if not direct.collides or strategy == "off":
        return plan
    among = first.parts | second.parts
    parts = concerned_parts(skeleton, [(a, b) for a, b, _ in direct.pairs], among)
    if not parts:
        parts = tuple(p for p in skeleton.body_part_names if p in among)
    plan.parts = parts
    rest_name = f"{a_name}-{b_name}-rest"
    lead_name = f"{b_name}-rest-lead-in"
    choices = ["action", "frame"] if strategy == "auto" else [strategy]
    for choice in choices:
        if choice == "frame":
            def merged() -> RestLeadIn:
                return RestLeadIn(lead_name, clone_action(second), lead, hold, parts)
            buffered = check([clone_action(first), merged()],
                             [PlannedCommand(switch, "stop", a_name, duration=d),
                              PlannedCommand(switch, "start", lead_name, 1.0, d)],
                             max(d, hold + lead))
            delay = hold + lead
            action: Action = merged()
        else:
            commands = [PlannedCommand(switch, "stop", a_name, duration=d),
                        PlannedCommand(switch, "start", rest_name, 1.0, d),
                        PlannedCommand(switch + d, "stop", rest_name, duration=d),
                        PlannedCommand(switch + d, "start", b_name, 1.0, d)]
            buffered = check([clone_action(first),
                              RestPoseAction(rest_name, skeleton, body_parts=list(parts)),
                              clone_action(second)], commands, 2 * d)
            delay = d
            action = RestPoseAction(rest_name, skeleton, body_parts=list(parts))
        plan.tried[choice] = buffered.max_depth
        plan.buffer, plan.buffered, plan.delay, plan.buffer_action = (
            choice, buffered, delay, action)
        if not buffered.collides:
            break
    return plan
