"""Actions: the generic motion-generator interface and its life cycle (paper 3.1-3.3).

An :class:`Action` is the "virtual" motion generator: it knows nothing of how motion is
made, only its life cycle (start, execute, stop), its weights and its scope::

    created --start--> starting (fading in) --> active --stop--> stopping (fading out)
       ^                                                              |
       +------------------------- stopped <---------------------------+

``start`` from *stopped* re-activates the action; ``start`` from *stopping* cancels the
stop and fades back in from the current weight. A :class:`SpecialisedAction` binds one
generator to that interface: it declares its body parts at creation, exposes the
generator's tuning parameters (:class:`Param`) and writes only into its own
:class:`~mocapd.animation.scope.Scope`. It sees the agent's current posture through a read-only
:class:`PostureView`; only the agent writes postures.
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from operator import attrgetter
from pathlib import PurePath
from typing import Any, ClassVar

import numpy as np

from mocapd.animation.gm_blending import LocationTrack
from mocapd.animation.location import DEFAULT as DEFAULT_LOCATION
from mocapd.animation.location import LOCATION_MODES, LocationAdjust
from mocapd.animation.scope import Scope
from mocapd.animation.weights import WeightTrajectory

log = logging.getLogger(__name__)

BLENDED = "blended"
ADDED = "added"
MODES = (BLENDED, ADDED)

#: The pseudo body part of the agent's location (the Global Motion node), used in
#: conflicts by actions that contribute a location.
LOCATION_PART = "GM"


class ActionState(StrEnum):
    """Where an action is in its life cycle."""

    CREATED = "created"
    STARTING = "starting"
    ACTIVE = "active"
    STOPPING = "stopping"
    STOPPED = "stopped"

    def __init__(self, value: str) -> None:
        #: whether an action in this state contributes to the frames (starting, active or
        #: stopping): a plain attribute, so that ``Action.running`` reads it without a
        #: Python-level call (a StrEnum member's hash, for a set test, is one)
        self.contributes = value in ("starting", "active", "stopping")


RUNNING_STATES = frozenset({ActionState.STARTING, ActionState.ACTIVE, ActionState.STOPPING})
_STARTING, _ACTIVE, _STOPPING = ActionState.STARTING, ActionState.ACTIVE, ActionState.STOPPING
_IN_TRANSITION = WeightTrajectory.in_transition


class ActionError(Exception):
    """Base class of the errors an action or an agent raises on a bad request."""


class ActionStateError(ActionError, RuntimeError):
    """The request does not fit the action's life-cycle state (stop before start...)."""


class ActionParameterError(ActionError, ValueError):
    """A weight, duration, mode or tuning parameter is invalid."""


class ActionConflictError(ActionError):
    """A start was refused: the action's body parts are held by other active actions."""

    def __init__(self, action: str, parts: Iterable[str], holders: Mapping[str, Iterable[str]]):
        self.action = action
        self.parts = sorted(set(parts))
        self.holders = {name: sorted(p) for name, p in holders.items()}
        held = "; ".join(f"{', '.join(p)} held by '{h}'" for h, p in self.holders.items())
        super().__init__(
            f"cannot start '{action}': body parts {', '.join(self.parts)} are in use ({held}); "
            "start it with a higher priority to take them over"
        )


class PostureView:
    """Read-only views of an agent's current posture (DOF vector and GM matrix).

    The views follow the agent's buffers: an action holding one sees every new frame.
    """

    __slots__ = ("dof", "gm")

    def __init__(self, dof: np.ndarray, gm: np.ndarray) -> None:
        self.dof = dof.view()
        self.dof.flags.writeable = False
        self.gm = gm.view()
        self.gm.flags.writeable = False


def _check_weight(weight: Any) -> float:
    try:
        w = float(weight)
    except (TypeError, ValueError):
        raise ActionParameterError(f"weight must be a number in [0, 1], got {weight!r}") from None
    if not 0.0 <= w <= 1.0:  # also refuses NaN
        raise ActionParameterError(f"weight must be in [0, 1], got {weight!r}")
    return w


def _check_duration(duration: Any) -> float:
    try:
        d = float(duration)
    except (TypeError, ValueError):
        raise ActionParameterError(
            f"duration must be a number of seconds, got {duration!r}"
        ) from None
    if not (d >= 0.0 and math.isfinite(d)):
        raise ActionParameterError(f"duration must be finite and >= 0 s, got {duration!r}")
    return d


class Action(ABC):
    """The generic action: life cycle, weights and scope, no motion of its own.

    Subclasses implement :meth:`generate`, which writes ``self.scope.values`` (and
    ``self.scope.gm`` when the action drives the location) for time ``t``.
    """

    #: entry-point name of the action kind (``"oscillate"``).
    kind: ClassVar[str] = "action"
    #: the mixing modes this action supports, and the one ``start`` uses by default.
    modes: ClassVar[tuple[str, ...]] = MODES
    default_mode: ClassVar[str] = BLENDED
    #: the location mode a start without one uses (an action may set its own)
    default_location: str = DEFAULT_LOCATION
    #: whether an agent may run this action's frame again at the same time, with nothing
    #: fed or changed between, without changing anything a later frame gives
    #: (:meth:`mocapd.animation.agent.Agent.rehearse`): only for actions whose frame is a
    #: function of the time and of what was fed, shown so by the rehearsal tests
    rehearsable: bool = False

    def __init__(
        self,
        name: str,
        skeleton: Any,
        parts: Iterable[str],
        dof: Sequence[int] | np.ndarray,
        drives_location: bool = False,
    ) -> None:
        if not isinstance(name, str) or not name:
            raise ActionParameterError(f"an action needs a non-empty name, got {name!r}")
        known = set(skeleton.body_parts)
        parts = frozenset(parts)
        unknown = sorted(parts - known)
        if unknown:
            raise ActionParameterError(
                f"action '{name}': unknown body parts {unknown}; known: {sorted(known)}"
            )
        dof = np.asarray(dof, dtype=np.intp)
        if dof.size and (dof.min() < 0 or dof.max() >= skeleton.n_dof):
            raise ActionParameterError(f"action '{name}': DOF index out of range")
        if dof.size:
            # Conflicts are decided on the declared parts: the DOF must lie within them.
            names = skeleton.body_part_names
            driven = {names[int(i)] for i in np.unique(np.asarray(skeleton.part_of_dof)[dof])}
            undeclared = sorted(driven - parts)
            if undeclared:
                raise ActionParameterError(
                    f"action '{name}': it drives DOF of {', '.join(undeclared)} but declares "
                    f"only {', '.join(sorted(parts)) or 'no body part'}")
        self.name = name
        self.skeleton = skeleton
        self.parts: frozenset[str] = parts
        self.scope = Scope(dof, drives_location=drives_location)
        self.location_track = LocationTrack()
        self.location = LocationAdjust()
        #: the motion-flow root this activation asks for (None: the default flow)
        self.flow_root: str | None = None
        self.state = ActionState.CREATED
        self.priority = 0
        self.mode = self.default_mode
        self.weight = 0.0
        self.activated_at: float | None = None
        self._needs_activation = False
        self._activation_time: float | None = None
        self._aborted = False
        self._last_good: np.ndarray | None = None
        rest = skeleton.rest_posture()
        self._posture = PostureView(np.asarray(rest.dof, dtype=float), np.asarray(rest.gm))

    # -- what the agent uses -------------------------------------------------------------

    @property
    def conflict_parts(self) -> frozenset[str]:
        """Body parts compared on activation (plus ``GM`` if it drives the location)."""
        if self.scope.drives_location:
            return self.parts | {LOCATION_PART}
        return self.parts

    @property
    def posture(self) -> PostureView:
        """The agent's current posture, read-only."""
        return self._posture

    def bind(self, view: PostureView) -> None:
        """Give the action its agent's read-only posture view (called by the agent)."""
        self._posture = view

    # A property whose getter is C (the daemon reads it several times a frame).
    running = property(attrgetter("state.contributes"),
                       doc="Whether the action is starting, active or stopping (it contributes).")

    @property
    def holds_parts(self) -> bool:
        """Whether the action holds its body parts against other starts.

        Starting and active blended actions do; a stopping action is releasing them and
        an added-mode action layers on top without owning anything.
        """
        return self.mode == BLENDED and self.state in (ActionState.STARTING, ActionState.ACTIVE)

    # -- life cycle ----------------------------------------------------------------------

    def check_start(
        self,
        weight: float = 1.0,
        duration: float = 0.5,
        priority: int = 0,
        mode: str | None = None,
        location: str | None = None,
        root: str | None = None,
    ) -> tuple[float, float, int, str]:
        """Validate a start request without acting: ``(weight, duration, priority, mode)``.

        Raises what :meth:`start` would raise for these arguments in the current state.
        """
        w = _check_weight(weight)
        d = _check_duration(duration)
        if location is not None:
            if location not in LOCATION_MODES:
                raise ActionParameterError(f"unknown location mode {location!r}; modes are "
                                           f"{', '.join(LOCATION_MODES)}")
            if location != DEFAULT_LOCATION and not self.scope.drives_location:
                raise ActionParameterError(
                    f"action '{self.name}' ({self.kind}) does not drive the location: "
                    f"location mode {location!r} has nothing to adjust")
        if root is not None:
            try:
                self.skeleton.resolve_node(root)
            except ValueError as exc:
                raise ActionParameterError(f"root: {exc}") from None
        mode = self.default_mode if mode is None else mode
        if mode not in MODES:
            raise ActionParameterError(f"unknown mode {mode!r}; modes are {', '.join(MODES)}")
        if mode not in self.modes:
            raise ActionParameterError(
                f"action '{self.name}' ({self.kind}) supports mode(s) {', '.join(self.modes)}, "
                f"not {mode!r}"
            )
        if isinstance(priority, bool) or not isinstance(priority, int | np.integer):
            raise ActionParameterError(f"priority must be an integer, got {priority!r}")
        if self.state in (ActionState.STARTING, ActionState.ACTIVE):
            raise ActionStateError(
                f"action '{self.name}' is already {self.state.value}; use modify() to change it"
            )
        if self.state == ActionState.STOPPING and mode != self.mode:
            raise ActionStateError(
                f"action '{self.name}' is stopping in {self.mode} mode; "
                "let it stop before restarting it in another mode"
            )
        return w, d, int(priority), mode

    def start(
        self,
        weight: float = 1.0,
        duration: float = 0.5,
        priority: int = 0,
        mode: str | None = None,
        t: float | None = None,
        location: str | None = None,
        root: str | None = None,
    ) -> None:
        """Activate: fade the weight in to ``weight`` over ``duration`` seconds.

        ``t`` is the agent's clock; ``None`` starts the transition at the next frame.
        ``location`` is the location mode (default ``"default"``; paper 4.1); ``root``
        the node (joint, segment or node name) the motion flows from while this action
        is the most recently activated one asking for a root (paper 4.2).
        Conflicts with other actions are the agent's business (``Agent.start``).
        """
        w, d, priority, mode = self.check_start(weight, duration, priority, mode, location,
                                                root)
        if self.state != ActionState.STOPPING or self._aborted:
            # A fresh activation; after a failure the generator starts over and the
            # weight fades in from nothing, not from where the release had got to.
            if self._aborted:
                self.scope.trajectory.reset(0.0)
            self.location_track.reset()
            self.location.reset(location or self.default_location)
            self.flow_root = root
            self._needs_activation = True
            self._activation_time = t
            self._aborted = False
        self.mode = mode
        self.priority = priority
        self.weight = w
        self.scope.trajectory.retarget(w, d, t)
        self.state = ActionState.STARTING
        log.debug("action %s: start weight=%.3f duration=%.3f priority=%d mode=%s",
                  self.name, w, d, self.priority, mode)

    def stop(self, duration: float = 0.5, t: float | None = None) -> None:
        """Deactivate: fade the weight out to 0 over ``duration`` seconds."""
        d = _check_duration(duration)
        if self.state in (ActionState.CREATED, ActionState.STOPPED):
            raise ActionStateError(
                f"action '{self.name}' is {self.state.value}: it cannot stop before it starts"
            )
        if self.state == ActionState.STOPPING:
            raise ActionStateError(f"action '{self.name}' is already stopping")
        self.scope.trajectory.retarget(0.0, d, t)
        self.state = ActionState.STOPPING
        log.debug("action %s: stop duration=%.3f", self.name, d)

    #: How long an aborted action takes to fade out (holding its last good values).
    ABORT_RELEASE_S: ClassVar[float] = 0.2

    def abort(self, t: float | None = None) -> None:
        """Stop after a failure (the agent does this to an action that raised).

        The generator is not run again; the scope keeps the values of the last frame
        that succeeded and the weight fades out over :attr:`ABORT_RELEASE_S`, so the
        DOF it drove go back to the other actions (or the held posture) without a jump.
        """
        if self._last_good is not None:
            self.scope.values[:] = self._last_good
        self._aborted = True
        if self.state in (ActionState.CREATED, ActionState.STOPPED):
            self.state = ActionState.STOPPED
            self.scope.clear_effective()
        else:
            self.scope.trajectory.retarget(0.0, self.ABORT_RELEASE_S, t)
            self.state = ActionState.STOPPING
        log.debug("action %s: aborted", self.name)

    def modify(
        self,
        weight: float | None = None,
        duration: float | None = None,
        t: float | None = None,
        **params: Any,
    ) -> None:
        """Change the desired weight (over ``duration`` s, default 0.5) or parameters.

        A weight change is only meaningful while the action is starting or active.
        """
        if weight is not None:
            w = _check_weight(weight)
            d = _check_duration(0.5 if duration is None else duration)
            if self.state not in (ActionState.STARTING, ActionState.ACTIVE):
                raise ActionStateError(
                    f"action '{self.name}' is {self.state.value}: its weight can only change "
                    "while it is starting or active"
                )
            self.weight = w
            self.scope.trajectory.retarget(w, d, t)
        elif duration is not None:
            raise ActionParameterError("duration given without a weight to move to")
        if params:
            self.set_params(**params)

    def set_params(self, **params: Any) -> None:
        """Change tuning parameters; the generic action has none."""
        raise ActionParameterError(
            f"action '{self.name}' ({self.kind}) has no parameters: {', '.join(sorted(params))}"
        )

    def execute(self, t: float) -> bool:
        """Advance the weights to ``t`` and, while running, run the generator.

        Returns whether the action contributes to this frame. Finite values are kept as
        the last good ones (what :meth:`hold_last_good` and :meth:`abort` put back).
        """
        ran = self.advance(t)
        if ran:
            self._remember_good()
        return ran is not None

    def advance(self, t: float) -> bool | None:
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
        # The trajectory's value(t) and in_transition() read in place where that is
        # what they do: a plain trajectory at rest has nothing to advance.
        if type(trajectory) is WeightTrajectory:
            if trajectory._pending is not None or trajectory._transitioning:
                trajectory.value(t)
            moving = trajectory._transitioning  # value(t) has taken any pending retarget
        else:
            trajectory.value(t)
            if type(trajectory).in_transition is _IN_TRANSITION:
                moving = trajectory._transitioning or trajectory._pending is not None
            else:
                moving = trajectory.in_transition()
        if not moving:
            if state is _STOPPING:
                self.state = ActionState.STOPPED
                self.activated_at = None
                self._aborted = False
                self.scope.clear_effective()
                log.debug("action %s: stopped", self.name)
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

    def _remember_good(self) -> None:
        """Keep the scope's values as the last good ones if they are finite."""
        values = self.scope.values
        if np.isfinite(values).all():
            # a new array: the last one may be a view the agent shares between actions
            self._last_good = values.copy()

    def keep_good(self, values: np.ndarray) -> None:
        """Take ``values`` (finite, this frame's output of the generator, not to be
        written by anyone) as the last good values (the agent calls this after its one
        finiteness test of every action's output)."""
        self._last_good = values

    def hold_last_good(self) -> bool:
        """Put back the values of the last frame whose output was finite (False if the
        action never had one). The agent does this to a frame of NaN or infinity."""
        if self._last_good is None:
            return False
        self.scope.values[:] = self._last_good
        return True

    def on_activate(self, t: float) -> None:  # noqa: B027 - optional hook
        """Called at the first frame of an activation (not when a stop is cancelled)."""

    @abstractmethod
    def generate(self, t: float) -> None:
        """Write this frame's values into ``self.scope`` (the action's only output)."""

    def describe_state(self) -> dict[str, Any]:
        """A JSON-able summary: kind, state, mode, priority, weights, parts."""
        return {
            "kind": self.kind,
            "state": self.state.value,
            "mode": self.mode,
            "priority": self.priority,
            "weight": self.weight,
            "parts": sorted(self.conflict_parts),
        }


_PARAM_KINDS = ("float", "int", "bool", "str", "str_list", "vec3", "quat")
_PATH_KINDS = ("", "file", "file_or_name")


@dataclass(frozen=True)
class Param:
    """One tuning parameter of a specialised action: type, range, default, doc.

    ``kind`` is ``float``, ``int``, ``bool``, ``str``, ``str_list`` (a list of names, or
    one comma-separated string), ``vec3`` (three finite numbers) or ``quat`` (a
    quaternion w, x, y, z, normalised; or none: ``None`` or an empty list). ``runtime=False``
    marks a parameter fixed at creation (it shapes the scope). ``path`` marks a ``str``
    naming a file, taken relative to the file that configures the action: ``"file"``
    always, ``"file_or_name"`` only when the value looks like a path (it has a suffix
    or a directory part; otherwise it is a shipped name such as a placement profile).
    """

    name: str
    kind: str
    default: Any
    doc: str = ""
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[str, ...] | None = None
    runtime: bool = True
    unit: str = ""
    path: str = ""

    def __post_init__(self) -> None:
        if self.kind not in _PARAM_KINDS:
            raise ValueError(f"parameter {self.name}: unknown kind {self.kind!r}")
        if self.path not in _PATH_KINDS:
            raise ValueError(f"parameter {self.name}: unknown path kind {self.path!r}")
        if self.path and self.kind != "str":
            raise ValueError(f"parameter {self.name}: only a str parameter can be a path")

    def names_file(self, value: Any) -> bool:
        """Whether ``value`` of this parameter is a file path (to resolve, to check)."""
        if not self.path or not isinstance(value, str) or not value:
            return False
        if self.path == "file":
            return True
        p = PurePath(value)
        return bool(p.suffix) or len(p.parts) > 1 or value.startswith("~")

    def validate(self, value: Any) -> Any:
        """The value converted to the parameter's type; raises ActionParameterError."""
        bad = ActionParameterError
        if self.kind in ("float", "int"):
            if isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise bad(f"parameter '{self.name}' must be a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise bad(f"parameter '{self.name}' must be finite, got {value!r}")
            if self.kind == "int":
                if float(value) != int(value):
                    raise bad(f"parameter '{self.name}' must be an integer, got {value!r}")
                value = int(value)
            else:
                value = float(value)
            if self.minimum is not None and value < self.minimum:
                raise bad(f"parameter '{self.name}' must be >= {self.minimum}, got {value!r}")
            if self.maximum is not None and value > self.maximum:
                raise bad(f"parameter '{self.name}' must be <= {self.maximum}, got {value!r}")
            return value
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise bad(f"parameter '{self.name}' must be true or false, got {value!r}")
            return value
        if self.kind == "str":
            if not isinstance(value, str):
                raise bad(f"parameter '{self.name}' must be a string, got {value!r}")
            if self.choices is not None and value not in self.choices:
                raise bad(
                    f"parameter '{self.name}' must be one of {', '.join(self.choices)}, "
                    f"got {value!r}"
                )
            return value
        if self.kind == "str_list":
            if isinstance(value, str):
                value = [v.strip() for v in value.split(",") if v.strip()]
            if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
                raise bad(f"parameter '{self.name}' must be a list of names, got {value!r}")
            return tuple(value)
        if self.kind == "quat":
            return self._quaternion(value)
        # vec3
        try:
            vec = np.asarray(value, dtype=float).reshape(3)
        except (TypeError, ValueError):
            raise bad(f"parameter '{self.name}' must be three numbers, got {value!r}") from None
        if not np.all(np.isfinite(vec)):
            raise bad(f"parameter '{self.name}' must be finite, got {value!r}")
        return tuple(float(v) for v in vec)

    def _quaternion(self, value: Any) -> tuple[float, ...] | None:
        if value is None or (isinstance(value, list | tuple) and len(value) == 0):
            return None
        try:
            q = np.asarray(value, dtype=float).reshape(4)
        except (TypeError, ValueError):
            raise ActionParameterError(
                f"parameter '{self.name}' must be a quaternion [w, x, y, z] or none, "
                f"got {value!r}") from None
        n = float(np.linalg.norm(q))
        if not np.all(np.isfinite(q)) or n < 1e-6:
            raise ActionParameterError(
                f"parameter '{self.name}' must be a non-zero finite quaternion, got {value!r}")
        return tuple(float(v) for v in q / n)

    def describe(self) -> dict[str, Any]:
        """A JSON-able description (for the CLI and the control API)."""
        out: dict[str, Any] = {
            "name": self.name,
            "type": self.kind,
            "default": list(self.default) if isinstance(self.default, tuple) else self.default,
            "runtime": self.runtime,
            "doc": self.doc,
        }
        if self.unit:
            out["unit"] = self.unit
        if self.minimum is not None:
            out["min"] = self.minimum
        if self.maximum is not None:
            out["max"] = self.maximum
        if self.choices is not None:
            out["choices"] = list(self.choices)
        if self.path:
            out["path"] = self.path
        return out


class SpecialisedAction(Action):
    """An action bound to one motion generator, with declared parameters and scope.

    Subclasses declare ``PARAMS`` and implement :meth:`build_scope` (from the validated
    parameters: which body parts, which DOF, whether the location is driven) and
    :meth:`generate`. ``self.params`` holds the current parameter values.
    """

    PARAMS: ClassVar[tuple[Param, ...]] = ()

    def __init__(self, name: str, skeleton: Any, **params: Any) -> None:
        self.params: dict[str, Any] = self.validate_params(params, creating=True)
        parts, dof, drives_location = self.build_scope(skeleton)
        super().__init__(name, skeleton, parts, dof, drives_location)

    @classmethod
    def param_specs(cls) -> dict[str, Param]:
        """The declared parameters by name."""
        return {p.name: p for p in cls.PARAMS}

    @classmethod
    def describe(cls) -> dict[str, Any]:
        """A JSON-able description of the action kind: doc, modes, parameters."""
        doc = (cls.__doc__ or "").strip().split("\n\n")[0]
        return {
            "kind": cls.kind,
            "doc": " ".join(doc.split()),
            "modes": list(cls.modes),
            "default_mode": cls.default_mode,
            "params": [p.describe() for p in cls.PARAMS],
        }

    @classmethod
    def validate_params(cls, params: Mapping[str, Any], creating: bool) -> dict[str, Any]:
        """Checked values: all parameters with defaults when ``creating``, else the given."""
        specs = cls.param_specs()
        unknown = sorted(set(params) - set(specs))
        if unknown:
            raise ActionParameterError(
                f"{cls.kind}: unknown parameter(s) {', '.join(unknown)}; "
                f"known: {', '.join(specs) or 'none'}"
            )
        out: dict[str, Any] = {}
        for name, spec in specs.items():
            if name in params:
                if not creating and not spec.runtime:
                    raise ActionParameterError(
                        f"{cls.kind}: parameter '{name}' is fixed at creation"
                    )
                out[name] = spec.validate(params[name])
            elif creating:
                out[name] = spec.validate(spec.default) if spec.default is not None else None
        return out

    def set_params(self, **params: Any) -> None:
        """Change runtime parameters (validated all together before any is applied)."""
        checked = self.validate_params(params, creating=False)
        self.params.update(checked)
        self.on_params_changed(tuple(checked))

    def on_params_changed(self, names: tuple[str, ...]) -> None:
        """Called after ``set_params`` with the names of the changed parameters."""

    @abstractmethod
    def build_scope(self, skeleton: Any) -> tuple[Iterable[str], np.ndarray, bool]:
        """``(body parts, DOF indices, drives location)`` from ``self.params``."""
