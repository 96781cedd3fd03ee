"""Scenario files: agents, their actions and a timeline of commands (TOML).

A scenario says which agents exist (the humanoid of some height, or an object), which
actions each one has (kind and creation parameters) and when commands are given
(start, stop, modify with weight, transition duration, priority, mode, parameters).
``docs/scenario.md`` is the format's description.

Checking happens in two steps, both before anything is rendered:

1. :func:`load_scenario` checks the file itself: TOML syntax, keys, types, action
   kinds (against the installed plugins), every action parameter (against the action's
   declared parameters, by creating the action), the timeline's order and references.
2. :func:`check_timeline` plays the timeline on fresh agents at the render rate without
   forward kinematics and reports every command the agents would refuse at that frame:
   a stop before a start, a weight change of an action that is not running, a body-part
   conflict (with the time and the parts). A refused command is an error, not a warning:
   what would be rendered is not what the file says.

Every error is a :class:`~mocapd.tomlsource.TomlError` with file, line and key; a
:class:`ScenarioError` gathers all of a file's errors.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from mocapd.animation import plugins
from mocapd.animation.action import MODES, ActionError, ActionStateError, SpecialisedAction
from mocapd.animation.agent import Agent
from mocapd.animation.attachment import AttachmentError, Scene
from mocapd.animation.buffer import BUFFER_STRATEGIES, Sequencer, plan_buffer
from mocapd.animation.floor_contact import FloorContact, read_floor_table
from mocapd.animation.location import LOCATION_MODES
from mocapd.animation.skeleton import Skeleton
from mocapd.faults import FaultCounter
from mocapd.models.humanoid import build_humanoid
from mocapd.models.objects import ObjectError, load_object
from mocapd.tomlsource import Section, TomlDocument, TomlError

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
DEFAULT_RATE = 120.0
COMMANDS = ("start", "stop", "modify", "attach", "detach")
#: commands about agents, not actions (paper 4.3)
LINK_COMMANDS = ("attach", "detach")
#: Seconds rendered after the last command's transition when the file gives no duration.
TAIL = 1.0
_COMMAND_KEYS = {
    "start": {"weight", "duration", "priority", "mode", "location", "root", "after",
              "buffer"},
    "stop": {"duration"},
    "modify": {"weight", "duration", "params"},
    "attach": {"to", "node"},
    "detach": set(),
}
_EPS = 1e-9
# Where a timeline check's throw-away agents log their faults: nowhere.
_SILENT = logging.getLogger("mocapd.scenario.script.check")
_SILENT.addHandler(logging.NullHandler())
_SILENT.propagate = False


class ScenarioError(ValueError):
    """A scenario with one or more located errors (``errors``, each a TomlError)."""

    def __init__(self, errors: Iterable[TomlError]) -> None:
        self.errors = list(errors)
        super().__init__("\n".join(str(e) for e in self.errors))


@dataclass
class ActionSpec:
    """One action of an agent: its name, plugin kind and creation parameters."""

    name: str
    kind: str
    params: dict[str, Any]
    path: tuple


@dataclass
class AgentSpec:
    """One agent: its skeleton (built once) and its actions, in creation order."""

    name: str
    skeleton: Skeleton
    actions: list[ActionSpec]
    path: tuple
    #: floor contact options (``[agents.floor]``), None for none
    floor: dict[str, Any] | None = None

    def build(self, kinematics: Any = None) -> Agent:
        """A fresh agent with every action created (parameters already checked)."""
        agent = Agent(self.name, self.skeleton, kinematics=kinematics)
        if self.floor is not None:
            agent.corrections.append(FloorContact(self.skeleton, **self.floor))
        for spec in self.actions:
            agent.create_action(spec.kind, spec.name, **spec.params)
        return agent


@dataclass
class Command:
    """One timeline entry: at ``time``, ``command`` on ``agent``'s action ``action``."""

    time: float
    agent: str
    action: str
    command: str
    weight: float | None = None
    duration: float | None = None
    priority: int = 0
    mode: str | None = None
    params: dict[str, Any] = field(default_factory=dict)
    location: str | None = None
    root: str | None = None
    #: attach: the carrying agent and its node
    to: str | None = None
    node: str | None = None
    #: start: the action this one follows (stopped at the same time) and the buffer
    #: strategy between them (paper 4.5)
    after: str | None = None
    buffer: str | None = None
    path: tuple = ()

    def frame(self, rate: float) -> int:
        """The frame at ``rate`` where the command takes effect (first at or after it)."""
        return max(0, math.ceil(self.time * rate - _EPS))

    def end(self) -> float:
        """When the command's transition is over."""
        return self.time + (self.duration if self.duration is not None else 0.5)


@dataclass
class Scenario:
    """A checked scenario file."""

    path: str
    description: str
    agents: list[AgentSpec]
    timeline: list[Command]
    duration: float
    rate: float
    document: TomlDocument

    def agent(self, name: str | None) -> AgentSpec:
        """The agent ``name`` (the first one for ``None``); KeyError lists the known."""
        if name is None:
            return self.agents[0]
        for spec in self.agents:
            if spec.name == name:
                return spec
        known = ", ".join(a.name for a in self.agents)
        raise KeyError(f"{self.path}: no agent {name!r} (agents: {known})")

    def error(self, path: tuple, message: str) -> TomlError:
        """A TomlError located at ``path`` of this scenario's file."""
        return self.document.error(path, message)


# ---------------------------------------------------------------------------- loading


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``mocapd/data/scenarios``."""
    folder = resources.files("mocapd.data") / "scenarios"
    return sorted(r.name.removesuffix(".toml") for r in folder.iterdir()
                  if r.name.endswith(".toml"))


def resolve_scenario(path_or_name: str | Path) -> Path:
    """An existing file, or a shipped scenario by name (``"demo"``)."""
    path = Path(path_or_name)
    if path.is_file():
        return path
    if path.suffix != ".toml" and path.parent == Path("."):
        resource = resources.files("mocapd.data") / "scenarios" / f"{path_or_name}.toml"
        if resource.is_file():
            with resources.as_file(resource) as real:
                return Path(real)
    raise TomlError(str(path_or_name), None, "",
                    f"no such file or shipped scenario (shipped: {', '.join(shipped_scenarios())})")


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Read and check a scenario file (or a shipped one by name).

    Raises :class:`ScenarioError` listing every error found, each with file, line, key.
    """
    try:
        doc = TomlDocument.load(resolve_scenario(path_or_name))
    except TomlError as exc:
        raise ScenarioError([exc]) from None
    return parse_scenario(doc)


def parse_scenario(doc: TomlDocument) -> Scenario:
    """Check a parsed document and build the :class:`Scenario` (see :func:`load_scenario`)."""
    reader = _Reader(doc)
    scenario = reader.read()
    if reader.errors:
        raise ScenarioError(reader.errors)
    assert scenario is not None
    return scenario


class _Reader:
    """Reads a scenario document, collecting located errors instead of stopping at one."""

    def __init__(self, doc: TomlDocument) -> None:
        self.doc = doc
        self.base = Path(doc.file).parent
        self.errors: list[TomlError] = []
        # Declared but broken (already reported): references to them are not errors.
        self.broken_agents: set[str] = set()
        self.broken_actions: set[tuple[str, str]] = set()

    def _try(self, fn: Any, *args: Any, default: Any = None) -> Any:
        try:
            return fn(*args)
        except TomlError as exc:
            self.errors.append(exc)
            return default

    def read(self) -> Scenario | None:
        root = self.doc.root()
        version = self._try(root.get, "version", int, FORMAT_VERSION, default=FORMAT_VERSION)
        if version != FORMAT_VERSION:
            self.errors.append(root.error("version", f"unsupported version {version}; this "
                                                     f"mocapd reads version {FORMAT_VERSION}"))
        description = self._try(root.get, "description", str, "", default="")
        duration = self._try(lambda: root.get("duration", float, None, minimum=0.0))
        if duration is not None and not math.isfinite(duration):
            self.errors.append(root.error("duration", "must be finite"))
            duration = None
        rate = self._try(lambda: root.get("rate", float, DEFAULT_RATE, minimum=1.0,
                                          maximum=10000.0), default=DEFAULT_RATE)
        if not math.isfinite(rate):
            self.errors.append(root.error("rate", "must be finite"))
            rate = DEFAULT_RATE
        agents = self._agents(root)
        timeline = self._timeline(root, agents, duration)
        self._try(root.reject_unknown)
        if self.errors:
            return None
        if duration is None:
            duration = max((c.end() for c in timeline), default=0.0) + TAIL
        return Scenario(self.doc.file, description, list(agents.values()), timeline,
                        float(duration), float(rate), self.doc)

    # -- agents and actions --------------------------------------------------------------

    def _agents(self, root: Section) -> dict[str, AgentSpec]:
        agents: dict[str, AgentSpec] = {}
        entries = self._try(lambda: list(root.sections("agents")), default=[])
        if not entries and not self.errors:
            self.errors.append(root.error("agents", "a scenario needs at least one "
                                                    "[[agents]] table"))
        for section in entries:
            name = self._try(lambda s=section: s.get("name", str))
            if name is not None and (not name or name in agents):
                self.errors.append(section.error(
                    "name", f"agent name {name!r} is empty or already used"))
                name = None
            skeleton = self._skeleton(section)
            actions = self._actions(section, skeleton, name or "")
            floor = self._floor(section, skeleton)
            self._try(lambda s=section: s.reject_unknown({"height"}))
            if name is not None and skeleton is not None:
                agents[name] = AgentSpec(name, skeleton, actions, section.path, floor)
            elif name is not None:
                self.broken_agents.add(name)
        return agents

    def _floor(self, section: Section, skeleton: Skeleton | None) -> dict[str, Any] | None:
        if not section.has("floor"):
            return None
        table = self._try(lambda: section.section("floor"))
        if table is None:
            return None
        options = self._try(lambda: read_floor_table(table))
        if options is None or skeleton is None:
            return None
        try:
            FloorContact(skeleton, **options)
        except ValueError as exc:
            self.errors.append(table.error(None, str(exc)))
            return None
        return options

    def _skeleton(self, section: Section) -> Skeleton | None:
        kind = self._try(lambda: section.get("skeleton", str, "humanoid"))
        if kind is None:
            return None
        if kind == "humanoid":
            height = self._try(lambda: section.get("height", float, 1.75, minimum=0.3,
                                                   maximum=3.0))
            return None if height is None else build_humanoid(height)
        if section.has("height"):
            self.errors.append(section.error("height", "only the humanoid has a height"))
        candidate = self.base / kind
        try:
            return load_object(candidate if candidate.is_file() else kind)
        except ObjectError as exc:
            self.errors.append(section.error("skeleton", f"{exc} (or use \"humanoid\")"))
            return None

    def _actions(self, agent: Section, skeleton: Skeleton | None,
                 agent_name: str) -> list[ActionSpec]:
        out: list[ActionSpec] = []
        names: set[str] = set()
        for section in self._try(lambda: list(agent.sections("actions")), default=[]):
            name = self._try(lambda s=section: s.get("name", str))
            kind = self._try(lambda s=section: s.get("kind", str))
            if name is not None and (not name or name in names):
                self.errors.append(section.error(
                    "name", f"action name {name!r} is empty or already used by this agent"))
                name = None
            if name is not None:
                names.add(name)
                self.broken_actions.add((agent_name, name))  # until it is created
            if kind is None:
                continue
            try:
                cls = plugins.action_class(kind)
            except plugins.UnknownActionKind as exc:
                self.errors.append(section.error("kind", str(exc)))
                continue
            params = self._params(section, cls, {"name", "kind"}, creating=True)
            if name is None or params is None or skeleton is None:
                continue
            try:  # creating it is the only complete check (files, body parts...)
                cls(name, skeleton, **params)
            except ActionError as exc:
                self.errors.append(section.error(_key_named(section, params, str(exc)),
                                                 str(exc)))
                continue
            self.broken_actions.discard((agent_name, name))
            out.append(ActionSpec(name, kind, params, section.path))
        return out

    def _params(self, section: Section, cls: type, reserved: set[str],
                creating: bool) -> dict[str, Any] | None:
        """The parameters of ``section`` (keys other than ``reserved``), each checked."""
        specs = cls.param_specs() if issubclass(cls, SpecialisedAction) else {}
        params: dict[str, Any] = {}
        ok = True
        for key, value in section.data.items():
            if key in reserved:
                continue
            spec = specs.get(key)
            if spec is None:
                known = ", ".join(specs) or "none"
                self.errors.append(section.error(
                    key, f"{cls.kind}: unknown parameter; known: {known}"))
                ok = False
                continue
            if not creating and not spec.runtime:
                self.errors.append(section.error(
                    key, f"{cls.kind}: parameter {key!r} is fixed at creation"))
                ok = False
                continue
            try:
                value = spec.validate(value)
            except ActionError as exc:
                self.errors.append(section.error(key, str(exc)))
                ok = False
                continue
            if key in getattr(cls, "PATH_PARAMS", ()) and value:
                candidate = self.base / value
                if candidate.exists():  # relative to the scenario file
                    value = str(candidate)
            params[key] = value
        return params if ok else None

    # -- timeline ------------------------------------------------------------------------

    def _timeline(self, root: Section, agents: dict[str, AgentSpec],
                  duration: float | None) -> list[Command]:
        out: list[Command] = []
        previous: float | None = None
        for section in self._try(lambda: list(root.sections("timeline")), default=[]):
            command = self._command(section, agents, duration, previous)
            if command is not None:
                previous = command.time
                out.append(command)
        return out

    def _command(self, s: Section, agents: dict[str, AgentSpec], duration: float | None,
                 previous: float | None) -> Command | None:
        before = len(self.errors)
        time = self._try(lambda: s.get("time", float, minimum=0.0))
        if time is not None:
            if not math.isfinite(time):
                self.errors.append(s.error("time", "must be finite"))
            elif previous is not None and time < previous:
                self.errors.append(s.error(
                    "time", f"{time:g} s is before the previous command's {previous:g} s: "
                            "the timeline must be in time order"))
            elif duration is not None and time > duration:
                self.errors.append(s.error(
                    "time", f"{time:g} s is after the scenario's duration {duration:g} s"))
        agent = self._command_agent(s, agents)
        command = self._try(lambda: s.get("command", str, choices=COMMANDS))
        if command in LINK_COMMANDS:
            return self._link_command(s, command, time, agent, agents, before)
        action_name = self._try(lambda: s.get("action", str))
        spec = None
        if agent is not None and action_name is not None:
            spec = next((a for a in agent.actions if a.name == action_name), None)
            if spec is None and (agent.name, action_name) not in self.broken_actions:
                known = ", ".join(a.name for a in agent.actions) or "none"
                self.errors.append(s.error("action", f"agent {agent.name!r} has no action "
                                                     f"{action_name!r} (actions: {known})"))
        if command is None:
            return None
        weight = self._try(lambda: s.get("weight", float, None, minimum=0.0, maximum=1.0))
        dur = self._try(lambda: s.get("duration", float, None, minimum=0.0))
        for key, value in (("weight", weight), ("duration", dur)):
            if value is not None and not math.isfinite(value):
                self.errors.append(s.error(key, "must be finite"))
        priority = self._try(lambda: s.get("priority", int, 0), default=0)
        mode = self._try(lambda: s.get("mode", str, None, choices=MODES))
        location = self._try(lambda: s.get("location", str, None, choices=LOCATION_MODES))
        root = self._try(lambda: s.get("root", str, None))
        after = self._try(lambda: s.get("after", str, None))
        buffer = self._try(lambda: s.get("buffer", str, None, choices=BUFFER_STRATEGIES))
        if after is not None and agent is not None and \
                all(a.name != after for a in agent.actions):
            self.errors.append(s.error("after", f"agent {agent.name!r} has no action "
                                                f"{after!r}"))
        if buffer is not None and after is None:
            self.errors.append(s.error("buffer", "a buffer goes between two actions: name "
                                                 "the one this start follows with 'after'"))
        if root is not None and agent is not None:
            try:
                agent.skeleton.resolve_node(root)
            except ValueError as exc:
                self.errors.append(s.error("root", str(exc)))
        params: dict[str, Any] = {}
        if command == "modify" and s.has("params"):
            table = self._try(lambda: s.section("params"))
            if table is not None and spec is not None:
                params = self._params(table, plugins.action_class(spec.kind), set(),
                                      creating=False) or {}
        allowed = _COMMAND_KEYS[command] | {"time", "agent", "action", "command"}
        for key in sorted(set(s.data) - allowed):
            self.errors.append(s.error(key, f"not a key of a {command} command (keys: "
                                            f"{', '.join(sorted(allowed))})"))
        if command == "modify" and weight is None and not s.has("params"):
            self.errors.append(s.error(None, "a modify command needs a weight or params"))
        if command == "modify" and dur is not None and weight is None:
            self.errors.append(s.error("duration", "a duration without a weight to move to"))
        if command == "start" and mode is not None and spec is not None:
            modes = plugins.action_class(spec.kind).modes
            if mode not in modes:
                self.errors.append(s.error("mode", f"{spec.kind} supports mode(s) "
                                                   f"{', '.join(modes)}, not {mode!r}"))
        if len(self.errors) > before or time is None or agent is None or spec is None:
            return None
        if command == "start" and weight is None:
            weight = 1.0
        return Command(time, agent.name, spec.name, command, weight, dur, priority, mode,
                       params, location=location, root=root, after=after,
                       buffer=buffer if after is None or buffer is not None else "auto",
                       path=s.path)

    def _link_command(self, s: Section, command: str, time: float | None,
                      agent: AgentSpec | None, agents: dict[str, AgentSpec],
                      before: int) -> Command | None:
        """An attach (``agent`` carried by ``to``'s ``node``) or a detach of ``agent``."""
        to = node = None
        if command == "attach":
            to = self._try(lambda: s.get("to", str))
            node = self._try(lambda: s.get("node", str))
            carrier = agents.get(to) if to is not None else None
            if to is not None and carrier is None:
                self.errors.append(s.error("to", f"no agent {to!r} (agents: "
                                                 f"{', '.join(agents)})"))
            elif carrier is not None and node is not None:
                try:
                    carrier.skeleton.resolve_node(node)
                except ValueError as exc:
                    self.errors.append(s.error("node", str(exc)))
        allowed = _COMMAND_KEYS[command] | {"time", "agent", "command"}
        for key in sorted(set(s.data) - allowed):
            self.errors.append(s.error(key, f"not a key of a {command} command (keys: "
                                            f"{', '.join(sorted(allowed))})"))
        if len(self.errors) > before or time is None or agent is None:
            return None
        return Command(time, agent.name, "", command, to=to, node=node, path=s.path)

    def _command_agent(self, s: Section, agents: dict[str, AgentSpec]) -> AgentSpec | None:
        if not s.has("agent"):
            if len(agents) == 1 and not self.broken_agents:
                return next(iter(agents.values()))
            if len(agents) + len(self.broken_agents) > 1:
                self.errors.append(s.error("agent", "required when there are several "
                                                    f"agents ({', '.join(agents)})"))
            return None
        name = self._try(lambda: s.get("agent", str))
        if name is not None and name not in agents and name not in self.broken_agents:
            self.errors.append(s.error("agent", f"no agent {name!r} (agents: "
                                                f"{', '.join(agents) or 'none'})"))
            return None
        return agents.get(name) if name is not None else None


def _key_named(section: Section, params: dict[str, Any], message: str) -> str | None:
    """The parameter key an action's creation error is about, if the message names it."""
    for key, value in params.items():
        if f"'{key}'" in message or (isinstance(value, str) and value and value in message):
            return key
    return None


# ---------------------------------------------------------------------------- playing


class NoKinematics:
    """A forward-kinematics stand-in that does nothing (for checking a timeline)."""

    def __init__(self, skeleton: Skeleton) -> None:
        self.skeleton = skeleton

    def update(self, dof: np.ndarray, gm: np.ndarray) -> None:
        """Nothing: the check needs postures, not node transforms."""


def frame_count(duration: float, rate: float) -> int:
    """Frames at ``rate`` from time 0 through ``duration`` (both ends included)."""
    return math.floor(duration * rate + _EPS) + 1


def play(
    scenario: Scenario,
    rate: float,
    duration: float | None = None,
    agents: Iterable[str] | None = None,
    kinematics: Any = None,
    on_refused: Any = None,
    quiet: bool = False,
) -> Iterator[tuple[int, float, dict[str, Agent]]]:
    """Step the scenario's agents frame by frame: yields ``(frame, time, agents)``.

    Frame ``k`` is at ``k / rate`` seconds; a command takes effect at its own time (its
    agent is evaluated at that time first, not yielded: ``Agent.start(t=...)``), so that
    its transition starts from the posture of that moment and the rendered curves agree
    at any rate. ``agents`` selects which agents to
    run (default all). A command an agent refuses calls ``on_refused(command, t, exc)``
    or, without it, raises :class:`ScenarioError` located at the command. ``quiet``
    keeps the agents' fault counts out of the log (a check reports them itself).
    """
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be positive, got {rate!r}")
    duration = scenario.duration if duration is None else duration
    linked = any(c.command in LINK_COMMANDS for c in scenario.timeline)
    # An agent carried by another needs its carrier: with attachments every agent runs.
    wanted = [scenario.agent(name) for name in agents] if agents is not None and not linked \
        else scenario.agents
    built = {spec.name: spec.build(kinematics) for spec in wanted}
    scene = Scene(built.values())
    sequencers = {name: Sequencer(agent) for name, agent in built.items()}
    if quiet:
        for agent in built.values():
            agent.faults = FaultCounter(f"agent {agent.name}", logger=_SILENT)
    commands = [c for c in scenario.timeline if c.agent in built]
    frames = [c.frame(rate) for c in commands]
    next_command = 0
    for k in range(frame_count(duration, rate)):
        t = k / rate
        while next_command < len(commands) and frames[next_command] <= k:
            command = commands[next_command]
            next_command += 1
            at = min(command.time, t)
            try:
                if command.command in LINK_COMMANDS:
                    _link(scene, command, at)
                elif command.after is not None:
                    _sequence(built[command.agent], sequencers[command.agent], command, at)
                else:
                    _apply(built[command.agent], command, at)
            except (ActionError, AttachmentError) as exc:
                if on_refused is None:
                    raise ScenarioError([_refusal(scenario, command, t, exc)]) from None
                on_refused(command, t, exc)
        for sequencer in sequencers.values():
            if sequencer.pending:
                sequencer.run_due(t)
        scene.update(t)
        yield k, t, built


def _sequence(agent: Agent, sequencer: Sequencer, command: Command, t: float) -> None:
    """A start that follows another action: A stops and B starts at ``t``, with a
    buffer between them when their direct transition would collide (paper 4.5)."""
    first = agent.action(command.after)
    if not first.running or first.activated_at is None:
        raise ActionStateError(f"action '{command.after}' is not running: there is nothing "
                               f"for '{command.action}' to follow")
    plan = plan_buffer(agent.skeleton, first, agent.action(command.action),
                       switch=t - first.activated_at,
                       transition=0.5 if command.duration is None else command.duration,
                       strategy=command.buffer or "auto")
    log.info("agent %s: %s after %s: %s", agent.name, command.action, command.after,
             plan.describe())
    plan.install(agent)
    sequencer.add(plan.commands(t, 1.0 if command.weight is None else command.weight))
    sequencer.run_due(t)


def _link(scene: Scene, command: Command, t: float) -> None:
    """An attach or a detach at ``t``: every agent is first brought to that time, so
    that the relative placement frozen is the one of that moment."""
    for name in scene.order():
        agent = scene.agents[name]
        if agent.time is None or agent.time < t:
            agent.update(t)
    if command.command == "attach":
        assert command.to is not None and command.node is not None
        scene.attach(command.to, command.node, command.agent)
    else:
        scene.detach(command.agent)


def _apply(agent: Agent, command: Command, t: float) -> None:
    if command.command == "start":
        agent.start(command.action, weight=command.weight,
                    duration=0.5 if command.duration is None else command.duration,
                    priority=command.priority, mode=command.mode, t=t,
                    location=command.location, root=command.root)
    elif command.command == "stop":
        agent.stop(command.action, duration=0.5 if command.duration is None
                   else command.duration, t=t)
    else:
        agent.modify(command.action, weight=command.weight, duration=command.duration,
                     t=t, **command.params)


def _refusal(scenario: Scenario, command: Command, t: float, exc: Exception) -> TomlError:
    what = command.action or command.agent
    return scenario.error(command.path, f"at t = {t:.4f} s ({command.command} "
                                        f"{what!r}): refused: {exc}")


def check_timeline(scenario: Scenario, rate: float, duration: float | None = None) -> None:
    """Play the timeline at ``rate`` (no forward kinematics) up to its last command.

    Raises :class:`ScenarioError` with every command the agents refuse, located at the
    command, with the time and the agent's reason (for a conflict: the parts and their
    holders).
    """
    duration = scenario.duration if duration is None else duration
    if scenario.timeline:  # up to the frame of the last command
        duration = min(duration, scenario.timeline[-1].frame(rate) / rate)
    refused: list[TomlError] = []

    def collect(command: Command, t: float, exc: Exception) -> None:
        refused.append(_refusal(scenario, command, t, exc))

    for _ in play(scenario, rate, duration, kinematics=NoKinematics, on_refused=collect,
                  quiet=True):
        pass
    if refused:
        raise ScenarioError(refused)
