"""``mocapd ctl``: the daemon's control API from the shell (through ``ControlClient``).

Exit codes scripts can rely on: 0 the daemon answered with success, 1 the daemon
answered with an error (printed with its code), 2 bad usage (including arguments the
protocol refuses, checked before anything is sent), 3 no answer within the timeout (or
an unusable reply).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from mocapd.cli._common import (
    MocapdParser,
    endpoint,
    non_negative_float,
    plain_text,
    positive_float,
    weight,
)

COMMAND = "ctl"
HELP = "send control requests to a running daemon (start/stop/modify actions, status...)"
DESCRIPTION = """\
Send one control request to a running daemon and print the result: human-readable by
default, the reply's result as JSON with --json.

  mocapd ctl status
  mocapd ctl list agents|devices|actions [--agent A]
  mocapd ctl start AGENT ACTION [--kind K] [--param NAME=VALUE ...] [--weight W]
                   [--duration S] [--priority P] [--mode blended|added]
  mocapd ctl stop AGENT ACTION [--duration S]
  mocapd ctl modify AGENT ACTION [--param NAME=VALUE ...] [--weight W] [--duration S]
  mocapd ctl calibrate AGENT
  mocapd ctl record start (--device D | --agent A) NAME
  mocapd ctl record stop (--device D | --agent A) [NAME]
  mocapd ctl skeleton AGENT

A --param value is read as JSON when it parses (1.5, true, [1, 2], "text"), else as a
string. Errors print as "mocapd ctl: error [code] message".

exit codes: 0 success, 1 the daemon answered with an error, 2 bad usage,
3 no answer within --timeout."""

EXIT_OK = 0
EXIT_DAEMON_ERROR = 1
EXIT_USAGE = 2
EXIT_NO_ANSWER = 3


def _connection_options(parser: argparse.ArgumentParser, defaults: bool) -> None:
    """--endpoint, --timeout, --curve, --json; on the requests without defaults, so that
    they may come before or after the request word."""
    def d(value: Any) -> Any:
        return value if defaults else argparse.SUPPRESS

    parser.add_argument("--endpoint", type=endpoint, default=d("tcp://127.0.0.1:7700"),
                        metavar="EP",
                        help="the daemon's control endpoint (default tcp://127.0.0.1:7700)")
    parser.add_argument("--timeout", type=positive_float, default=d(2.0),
                        help="seconds to wait for the reply (default 2)")
    parser.add_argument("--curve", default=d(None), metavar="DIR",
                        help="CURVE key folder (mocapd keys) for a daemon off loopback")
    parser.add_argument("--json", action="store_true", default=d(False),
                        help="print the result as JSON")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    _connection_options(parser, defaults=True)
    common = argparse.ArgumentParser(add_help=False)
    _connection_options(common, defaults=False)
    ops = parser.add_subparsers(dest="ctl_command", metavar="REQUEST",
                                parser_class=MocapdParser)
    ops.required = True
    add = ops.add_parser

    def add_op(name: str, **kwargs: Any) -> argparse.ArgumentParser:
        return add(name, parents=[common], **kwargs)

    add_op("status", help="the daemon's status (devices, agents, loop)")

    p = add_op("list", help="list devices, agents or actions")
    p.add_argument("what", choices=("devices", "agents", "actions"))
    p.add_argument("--agent", default=None, help="(actions) the agent whose actions to list")

    p = add_op("start", help="create (with --kind) and start an action")
    _agent_action(p)
    p.add_argument("--kind", default=None, help="action kind, to create the action")
    _params(p)
    p.add_argument("--weight", type=weight, default=None, help="desired weight in [0, 1]")
    p.add_argument("--duration", type=non_negative_float, default=None, help="fade-in seconds")
    p.add_argument("--priority", type=int, default=None, help="priority (int32)")
    p.add_argument("--mode", choices=("blended", "added"), default=None)
    p.add_argument("--location", choices=("default", "offset", "dynamic"), default=None,
                   help="location mode of an action that drives the location")
    p.add_argument("--root", default=None, metavar="NODE",
                   help="motion-flow root the action asks for (joint, segment or node)")
    p.add_argument("--after", default=None, metavar="ACTION",
                   help="stop ACTION now; this one follows it (with a buffer if needed)")
    p.add_argument("--buffer", choices=("auto", "action", "frame", "off"), default=None,
                   help="buffer between --after and this action (default auto)")

    p = add_op("attach", help="carry an agent by a node of another")
    p.add_argument("agent", help="the agent carried")
    p.add_argument("to", help="the agent carrying it")
    p.add_argument("node", help="the carrier's joint, segment or node")

    p = add_op("detach", help="let a carried agent go where it is")
    p.add_argument("agent")

    p = add_op("floor", help="floor contact for an agent, or off")
    p.add_argument("agent")
    p.add_argument("mode", choices=("touch", "no_penetration", "off"))

    p = add_op("stop", help="fade an action out")
    _agent_action(p)
    p.add_argument("--duration", type=non_negative_float, default=None, help="fade-out seconds")

    p = add_op("modify", help="change an action's parameters and/or weight")
    _agent_action(p)
    _params(p)
    p.add_argument("--weight", type=weight, default=None, help="new desired weight in [0, 1]")
    p.add_argument("--duration", type=non_negative_float, default=None, help="transition seconds")

    p = add_op("calibrate", help="take the current readings as the rest posture")
    p.add_argument("agent")

    p = add_op("record", help="start or stop a recording in the daemon")
    steps = p.add_subparsers(dest="action", metavar="start|stop")
    steps.required = True
    for step, path_help in (("start", "recording name: the file the daemon writes in its "
                                      "recordings_dir (a name, not a path)"),
                            ("stop", "which recording, if several run (optional)")):
        q = steps.add_parser(step, parents=[common], help=f"{step} a recording")
        target = q.add_mutually_exclusive_group(required=True)
        target.add_argument("--device", default=None, help="record this device's raw traffic")
        target.add_argument("--agent", default=None, help="record this agent's postures")
        q.add_argument("path", nargs=None if step == "start" else "?", default=None,
                       metavar="NAME", help=path_help)

    p = add_op("skeleton", help="an agent's skeleton (summary, or --json)")
    p.add_argument("agent")


def _agent_action(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("agent")
    parser.add_argument("action", help="action name")


def _params(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="action parameter (repeatable); VALUE as JSON or a string")
    parser.add_argument("--params", default=None, metavar="JSON",
                        help="action parameters as one JSON object")


def parse_params(pairs: list[str], as_json: str | None) -> dict[str, Any] | None:
    """The params map of ``--params`` and ``--param`` options (ValueError if malformed)."""
    params: dict[str, Any] = {}
    if as_json is not None:
        try:
            loaded = json.loads(as_json)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--params is not JSON: {exc}") from None
        if not isinstance(loaded, dict):
            raise ValueError("--params must be a JSON object")
        params.update(loaded)
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--param {pair!r} is not NAME=VALUE")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        params[name.strip()] = value
    return params or None


def request_of(args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """The control op and its arguments for the parsed command line (ValueError: usage)."""
    command = args.ctl_command
    if command == "status":
        return "status", {}
    if command == "list":
        if args.what == "actions":
            return "list_actions", {"agent": args.agent}
        if args.agent is not None:
            raise ValueError(f"--agent applies to 'list actions', not 'list {args.what}'")
        return f"list_{args.what}", {}
    if command == "start":
        return "start_action", {
            "agent": args.agent, "action": args.action, "kind": args.kind,
            "params": parse_params(args.param, args.params), "weight": args.weight,
            "duration": args.duration, "priority": args.priority, "mode": args.mode,
            "location": args.location, "root": args.root, "after": args.after,
            "buffer": args.buffer}
    if command == "attach":
        return "attach", {"agent": args.agent, "to": args.to, "node": args.node}
    if command == "detach":
        return "detach", {"agent": args.agent}
    if command == "floor":
        return "set_floor", {"agent": args.agent, "mode": args.mode}
    if command == "stop":
        return "stop_action", {"agent": args.agent, "action": args.action,
                               "duration": args.duration}
    if command == "modify":
        return "modify_action", {
            "agent": args.agent, "action": args.action,
            "params": parse_params(args.param, args.params), "weight": args.weight,
            "duration": args.duration}
    if command == "calibrate":
        return "calibrate", {"agent": args.agent}
    if command == "record":
        op = "start_recording" if args.action == "start" else "stop_recording"
        return op, {"device": args.device, "agent": args.agent, "path": args.path}
    if command == "skeleton":
        return "get_skeleton", {"agent": args.agent}
    raise ValueError(f"unknown request {command!r}")


def run(args: argparse.Namespace) -> int:
    import zmq

    from mocapd.protocol import ControlClient, ControlError, ControlTimeout, ProtocolError
    from mocapd.protocol.control import validate_args

    try:
        op, op_args = request_of(args)
        given = {k: v for k, v in op_args.items() if v is not None}
        validate_args(op, given)
    except ValueError as exc:
        return _error(str(exc), EXIT_USAGE)
    except ControlError as exc:
        return _error(_describe(exc), EXIT_USAGE)
    if not args.timeout > 0:
        return _error("--timeout must be positive", EXIT_USAGE)
    try:
        client = ControlClient(args.endpoint, timeout=args.timeout, curve=args.curve)
    except (OSError, ValueError, zmq.ZMQError) as exc:
        return _error(f"cannot connect to {args.endpoint}: {exc}", EXIT_USAGE)
    with client:
        try:
            result = client.request(op, **given)
        except ControlTimeout as exc:
            return _error(str(exc), EXIT_NO_ANSWER)
        except ControlError as exc:
            return _error(_describe(exc), EXIT_DAEMON_ERROR)
    try:
        text = _render(op, result, args.json)
    except (ProtocolError, KeyError, TypeError, ValueError) as exc:
        return _error(f"the daemon's reply to {op} is not valid: {exc}", EXIT_NO_ANSWER)
    print(text)
    return EXIT_OK


def _describe(exc: Any) -> str:
    text = f"[{exc.code}] {exc.message}"
    if exc.field:
        text += f" (field: {exc.field})"
    return text


def _error(message: str, code: int) -> int:
    hint = " (see mocapd ctl --help)" if code == EXIT_USAGE else ""
    print(f"mocapd ctl: error {plain_text(message)}{hint}", file=sys.stderr)
    return code


# ---------------------------------------------------------------------------- output


def _plain(value: Any) -> Any:
    """A JSON-able copy: arrays to lists, bytes to float32 lists are not guessed (hex)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.hex()
    return value


def skeleton_summary(message: Any) -> dict[str, Any]:
    """The JSON-able description of a SkeletonMessage (arrays as lists)."""
    return {
        "agent": message.agent, "skeleton_name": message.skeleton_name,
        "skeleton_version": message.skeleton_version, "n_nodes": message.n_nodes,
        "n_dof": message.n_dof, "gm_node": message.gm_node,
        "node_names": message.node_names, "parents": message.parents.tolist(),
        "dof_names": message.dof_names,
        "dof_limits": np.round(message.dof_limits.astype(float), 6).tolist(),
        "rest_dof": np.round(message.rest_dof.astype(float), 6).tolist(),
        "joints": [{"name": j.name, "dofs": np.asarray(j.dofs).tolist(), "node": j.node,
                    "body_part": j.body_part} for j in message.joints],
        "body_parts": {k: np.asarray(v).tolist() for k, v in message.body_parts.items()},
    }


def _render(op: str, result: Any, as_json: bool) -> str:
    from mocapd.protocol import SkeletonMessage, StatusMessage

    if op == "get_skeleton":
        skeleton = SkeletonMessage.from_payload(result)
        if as_json:
            return json.dumps(skeleton_summary(skeleton))
        parts = ", ".join(f"{k}({len(v)})" for k, v in skeleton.body_parts.items())
        return (f"{skeleton.agent}: {skeleton.skeleton_name} version "
                f"{skeleton.skeleton_version}, {skeleton.n_nodes} nodes, {skeleton.n_dof} DOF, "
                f"{len(skeleton.joints)} joints\nbody parts: {parts or '-'}")
    if op == "status":
        status = StatusMessage.from_payload(result)
        if as_json:
            return json.dumps(_plain(result))
        return format_status(status, result)
    if as_json:
        return json.dumps(_plain(result))
    if op == "list_agents":
        return "\n".join(
            f"{a['name']}: skeleton version {a.get('skeleton_version')}, {a.get('n_dof')} DOF, "
            f"actions: {_actions_text(a.get('actions') or [])}" for a in result) or "(no agents)"
    if op == "list_devices":
        return "\n".join(_device_text(d) for d in result) or "(no devices)"
    if op == "list_actions":
        lines = [f"action {_action_text(a)}" for a in result.get("actions") or []]
        for kind in result.get("kinds") or []:
            params = ", ".join(p.get("name", "?") for p in kind.get("parameters") or [])
            lines.append(f"kind {kind.get('kind')} ({kind.get('mode', '')}): "
                         f"{plain_text(str(kind.get('description', '')))} [{params}]")
        return "\n".join(lines) or "(nothing)"
    if op in ("start_action", "stop_action", "modify_action") and isinstance(result, dict):
        return _action_text(result)
    if op == "calibrate" and isinstance(result, dict) and "state" in result:
        return _calibration_text(result)
    if op in ("start_recording", "stop_recording") and isinstance(result, dict) \
            and "path" in result:
        return _recording_text(op, result)
    return json.dumps(_plain(result))


def _calibration_text(c: dict[str, Any]) -> str:
    """A calibration's progress as one line (``calibration of live: collecting 50%``)."""
    progress = c.get("progress")
    percent = f" {100 * progress:.0f}%" if isinstance(progress, int | float) else ""
    reason = f" ({c['reason']})" if c.get("reason") else ""
    return f"calibration of {c.get('action')}: {c.get('state')}{percent}{reason}"


def _recording_text(op: str, r: dict[str, Any]) -> str:
    """A started or stopped recording as one line: what is recorded, where, how much."""
    words = ["recording" if op == "start_recording" else "recorded"]
    words += [f"{k} {r[k]}" for k in ("agent", "device") if r.get(k)]
    count = next((f", {r[k]} {k}" for k in ("postures", "frames") if k in r), "")
    return f"{' '.join(words)} to {r['path']}{count}"


def _action_text(a: dict[str, Any]) -> str:
    weight = a.get("weight")
    weight_text = f"{weight:.2f}" if isinstance(weight, int | float) else "?"
    return (f"{a.get('name')} ({a.get('kind')}): {a.get('state')}, weight {weight_text}, "
            f"priority {a.get('priority', 0)}, {a.get('mode', 'blended')}")


def _actions_text(actions: list[dict[str, Any]]) -> str:
    return "; ".join(_action_text(a) for a in actions) or "none"


def _device_text(d: dict[str, Any]) -> str:
    faults = ", ".join(f"{k}={v}" for k, v in sorted((d.get("faults") or {}).items())) or "none"
    rate = d.get("rate_hz") or 0.0
    return (f"{d.get('name')} ({d.get('model')}): {d.get('state')}, {rate:.1f} frames/s, "
            f"{d.get('frames')} frames, faults: {faults}")


def format_status(status: Any, payload: dict[str, Any] | None = None) -> str:
    """A StatusMessage as a few human-readable lines; ``payload`` (the raw map) adds the
    daemon's optional per-agent fields (calibration progress, actions waiting for it)."""
    extras = {a.get("name"): a for a in (payload or {}).get("agents", [])
              if isinstance(a, dict)}
    d = status.daemon
    lines = [f"daemon: up {d.uptime_s:.1f} s, loop {d.loop_rate_hz:.1f}/s, dropped {d.dropped}, "
             f"late {d.late}, warm-ups {d.warm_ups}, published "
             f"{', '.join(f'{k} {v}' for k, v in d.published.items()) or '-'}"]
    for dev in status.devices:
        faults = ", ".join(f"{k}={v}" for k, v in sorted(dev.faults.items())) or "none"
        lines.append(f"device {dev.name} ({dev.model}): {dev.state}, {dev.rate_hz:.1f} frames/s, "
                     f"{dev.frames} frames, faults: {faults}")
    for agent in status.agents:
        actions = "; ".join(f"{a.name} ({a.kind}): {a.state}, weight {a.weight:.2f}, "
                            f"priority {a.priority}, {a.mode}" for a in agent.actions) or "none"
        lines.append(f"agent {agent.name}: {actions}")
        extra = extras.get(agent.name, {})
        calibration = extra.get("calibration")
        if isinstance(calibration, dict):
            lines.append(f"  {_calibration_text(calibration)}")
        waiting = extra.get("waiting_for_calibration")
        if waiting:
            lines.append(f"  waiting for a calibration: {', '.join(map(str, waiting))}")
    return "\n".join(lines)
