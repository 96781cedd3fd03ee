"""``mocapd ctl``: requests built from the command line, replies and errors mapped to exit
codes (0 ok, 1 daemon error, 2 usage, 3 no answer), against a ROUTER on loopback built
from ``mocapd.protocol.control`` and against the real daemon service."""

from __future__ import annotations

import json
import re
import threading
from typing import Any

import pytest
import zmq
from support import REPO

from mocapd.cli.main import main
from mocapd.protocol.control import ControlError, ErrorCode, handle_request
from mocapd.protocol.schema import (
    ActionStatus,
    AgentStatus,
    DaemonStatus,
    DeviceStatus,
    StatusMessage,
)


def _status_payload() -> dict[str, Any]:
    return StatusMessage(
        seq=0,
        devices=[DeviceStatus("flock", "flock", "streaming", 99.5, 1234, {"lost_sync": 2}, 0.01)],
        agents=[AgentStatus("alice", [ActionStatus("live", "live-mocap", "active", 1.0, 0,
                                                   "blended")])],
        daemon=DaemonStatus(uptime_s=12.5, loop_rate_hz=99.0, published={"posture": 1200}),
    ).to_payload()


class FakeDaemon:
    """A ROUTER on a free loopback port answering through ``handle_request``.

    ``requests`` keeps every parsed request (op and arguments with defaults); the handler
    answers by op, raises ``not_found`` / ``conflict`` for the agent names ``ghost`` /
    ``busy``, never answers ``list_devices`` when ``silent`` is set, and answers
    ``status`` with a broken map when ``broken_status`` is set.
    """

    def __init__(self) -> None:
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.ROUTER)
        self.socket.linger = 0
        self.socket.bind("tcp://127.0.0.1:0")
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.requests: list[tuple[str, dict[str, Any]]] = []
        self.silent = False
        self.broken_status = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _handler(self, request: Any) -> Any:
        self.requests.append((request.op, dict(request.args)))
        agent = request.args.get("agent")
        if agent == "ghost":
            raise ControlError(ErrorCode.NOT_FOUND, "no agent 'ghost'")
        if agent == "busy":
            raise ControlError(ErrorCode.CONFLICT, "L_U_ARM held by 'wave' (priority 5)")
        if request.op == "status":
            if self.broken_status:
                return {"v": [1, 0]}
            payload = _status_payload()
            payload["agents"][0]["calibration"] = {"action": "live", "state": "collecting",
                                                   "progress": 0.5, "reason": "hold still"}
            payload["agents"][0]["waiting_for_calibration"] = ["live"]
            return payload
        if request.op == "list_devices":
            return _status_payload()["devices"]
        if request.op in ("start_action", "stop_action", "modify_action"):
            return {"name": request.args["action"], "kind": request.args.get("kind") or "x",
                    "state": "starting", "weight": 0.0, "priority": 0, "mode": "blended"}
        if request.op == "start_recording":
            return {"path": request.args["path"]}
        if request.op == "stop_recording":
            return {"path": "/rec/take", "name": "take", "agent": "alice", "postures": 459}
        if request.op == "calibrate":
            return {"action": "live", "state": "waiting", "progress": 0.0,
                    "reason": "no samples yet", "window_s": 1.0, "devices": ["flock"]}
        if request.op == "list_actions":
            return {"actions": [], "kinds": [
                {"kind": "nod", "mode": "blended", "parameters": [{"name": "count"}],
                 "description": "Nods ``count`` times, then stops over :attr:`release` s."}]}
        return {}

    def _serve(self) -> None:
        while not self._stop.is_set():
            if not self.socket.poll(50):
                continue
            identity, empty, raw = self.socket.recv_multipart()
            reply = handle_request(raw, self._handler)
            if self.silent and self.requests and self.requests[-1][0] == "list_devices":
                continue
            self.socket.send_multipart([identity, empty, reply])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.socket.close(linger=0)
        self.context.term()


@pytest.fixture
def daemon():
    d = FakeDaemon()
    yield d
    d.close()


def ctl(daemon: FakeDaemon, *argv: str) -> int:
    return main(["ctl", "--endpoint", daemon.endpoint, "--timeout", "1", *argv])


def test_status_prints_devices_and_agents_and_json(daemon, capsys):
    assert ctl(daemon, "status") == 0
    out = capsys.readouterr().out
    assert "device flock (flock): streaming, 99.5 frames/s, 1234 frames, faults: lost_sync=2" in out
    assert "agent alice: live (live-mocap): active, weight 1.00" in out
    assert "calibration of live: collecting 50% (hold still)" in out
    assert "waiting for a calibration: live" in out
    # Options may also come after the request word.
    assert main(["ctl", "status", "--endpoint", daemon.endpoint, "--json"]) == 0
    parsed = json.loads(capsys.readouterr().out)
    assert parsed["devices"][0]["frames"] == 1234
    assert parsed["daemon"]["loop_rate_hz"] == 99.0


def test_replies_print_as_plain_lines_not_json_or_markup(daemon, capsys):
    """calibrate, record stop and list actions print sentences; a kind's description
    (the action's docstring) loses its reStructuredText markup; the published counts of
    status are words, not a Python dict."""
    assert ctl(daemon, "calibrate", "alice") == 0
    assert capsys.readouterr().out == "calibration of live: waiting 0% (no samples yet)\n"
    assert ctl(daemon, "record", "stop", "--agent", "alice") == 0
    assert capsys.readouterr().out == "recorded agent alice to /rec/take, 459 postures\n"
    assert ctl(daemon, "list", "actions", "--agent", "alice") == 0
    out = capsys.readouterr().out
    assert "kind nod (blended): Nods count times, then stops over release s. [count]" in out
    assert ctl(daemon, "status") == 0
    out = capsys.readouterr().out
    assert "published posture 1200" in out and "{" not in out


def test_start_sends_typed_params_and_defaults_left_to_the_daemon(daemon, capsys):
    rc = ctl(daemon, "start", "alice", "wave", "--kind", "keyframe", "--param", "clip=wave",
             "--param", "loop=true", "--param", "speed=1.5",
             "--params", '{"body_parts": ["L_U_ARM"]}', "--weight", "0.8", "--priority", "3")
    assert rc == 0
    op, args = daemon.requests[-1]
    assert op == "start_action"
    assert args["params"] == {"clip": "wave", "loop": True, "speed": 1.5, "body_parts": ["L_U_ARM"]}
    assert (args["weight"], args["priority"]) == (0.8, 3)
    # the daemon's defaults; no mode: the action's own default mode
    assert args["duration"] == 0.5 and args["mode"] is None
    assert "wave (keyframe): starting" in capsys.readouterr().out


@pytest.mark.parametrize("argv, op, expected", [
    (["stop", "alice", "breath", "--duration", "2"], "stop_action",
     {"agent": "alice", "action": "breath", "duration": 2.0}),
    (["modify", "alice", "breath", "--weight", "0.3"], "modify_action",
     {"agent": "alice", "action": "breath", "weight": 0.3}),
    (["calibrate", "alice"], "calibrate", {"agent": "alice"}),
    (["list", "actions", "--agent", "alice"], "list_actions", {"agent": "alice"}),
    (["list", "agents"], "list_agents", {}),
    (["record", "start", "--agent", "alice", "take.mcp"], "start_recording",
     {"agent": "alice", "path": "take.mcp"}),
    (["record", "stop", "--device", "flock"], "stop_recording", {"device": "flock"}),
])
def test_each_request_maps_to_its_op(daemon, capsys, argv, op, expected):
    assert ctl(daemon, *argv) == 0
    sent_op, args = daemon.requests[-1]
    assert sent_op == op
    for key, value in expected.items():
        assert args[key] == value


@pytest.mark.parametrize("agent, code", [("ghost", "not_found"), ("busy", "conflict")])
def test_daemon_errors_exit_1_with_their_code(daemon, capsys, agent, code):
    assert ctl(daemon, "start", agent, "wave", "--kind", "keyframe") == 1
    err = capsys.readouterr().err
    assert f"[{code}]" in err and "mocapd ctl: error" in err


@pytest.mark.parametrize("argv", [
    ["start", "alice", "wave", "--weight", "2"],          # outside [0, 1]
    ["start", "alice", "bad name", "--kind", "keyframe"],  # not a name
    ["modify", "alice", "breath"],                        # nothing to modify
    ["start", "alice", "w", "--param", "novalue"],         # not NAME=VALUE
    ["start", "alice", "w", "--params", "[1, 2]"],         # not an object
    ["list", "devices", "--agent", "alice"],              # --agent only for actions
    ["record", "start", "--agent", "alice", "../x.mcp"],   # a path, not a name
    ["record", "start", "--agent", "alice", "/tmp/x.mcp"],
])
def test_bad_arguments_exit_2_and_send_nothing(daemon, capsys, argv):
    try:
        code = ctl(daemon, *argv)
    except SystemExit as exc:  # refused by argparse (a checked number type)
        code = exc.code
    assert code == 2
    assert daemon.requests == []
    err = capsys.readouterr().err
    assert err.startswith("mocapd ctl") and ": error" in err and len(err.splitlines()) == 1


def test_argparse_usage_errors_exit_2(daemon, capsys):
    with pytest.raises(SystemExit) as exc:
        ctl(daemon, "frobnicate")
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        ctl(daemon, "record", "start", "--agent", "a", "--device", "d", "/tmp/x")
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        ctl(daemon, "record", "start", "--agent", "alice")  # no path
    assert exc.value.code == 2
    assert daemon.requests == []


def test_no_answer_exits_3(daemon, capsys):
    daemon.silent = True
    assert main(["ctl", "--endpoint", daemon.endpoint, "--timeout", "0.3", "list",
                 "devices"]) == 3
    assert "no reply" in capsys.readouterr().err
    # Nothing listening at all is the same.
    with zmq.Context() as context, context.socket(zmq.ROUTER) as probe:
        port = probe.bind_to_random_port("tcp://127.0.0.1")
    assert main(["ctl", "--endpoint", f"tcp://127.0.0.1:{port}", "--timeout", "0.3",
                 "status"]) == 3


def test_invalid_reply_exits_3(daemon, capsys):
    daemon.broken_status = True
    assert ctl(daemon, "status") == 3
    assert "not valid" in capsys.readouterr().err


def test_against_the_real_daemon_service(capsys):
    from mocapd.daemon.config import ActionConfig, AgentConfig, Config, DaemonSettings
    from mocapd.daemon.service import Service

    config = Config(
        daemon=DaemonSettings(control="tcp://127.0.0.1:0", publish="tcp://127.0.0.1:0",
                              rate=30.0),
        agents=[AgentConfig(name="alice", actions=[
            ActionConfig(kind="breathing", name="breath", start=True, mode="added")])])
    with Service(config) as service:
        endpoint = service.endpoints["control"]

        def run(*argv: str) -> int:
            return main(["ctl", "--endpoint", endpoint, *argv])

        assert run("start", "alice", "nod", "--kind", "nod", "--param", "count=0",
                   "--duration", "0.1") == 0
        assert "nod (nod): starting" in capsys.readouterr().out
        assert run("--json", "list", "actions", "--agent", "alice") == 0
        listed = json.loads(capsys.readouterr().out)
        assert {a["name"] for a in listed["actions"]} == {"breath", "nod"}
        assert "keyframe" in {k["kind"] for k in listed["kinds"]}
        assert run("stop", "alice", "nothere") == 1
        assert "[not_found]" in capsys.readouterr().err
        assert run("start", "alice", "x", "--kind", "nod", "--param", "amplitude=99") == 1
        assert "[bad_argument]" in capsys.readouterr().err
        assert run("--json", "skeleton", "alice") == 0
        skeleton = json.loads(capsys.readouterr().out)
        assert skeleton["n_dof"] == 128 and len(skeleton["dof_names"]) == 128


def _options(parser) -> set[str]:
    """Every long option of a parser and of its sub-parsers."""
    import argparse

    out: set[str] = set()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= _options(sub)
        else:
            out |= {s for s in action.option_strings if s.startswith("--") and s != "--help"}
    return out


def test_docs_cli_names_every_command_and_the_options_of_the_live_commands():
    import argparse

    from mocapd.cli.main import build_parser

    text = (REPO / "docs" / "cli.md").read_text()
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        assert f"### `mocapd {name}" in text, f"docs/cli.md has no section for {name}"
        if name in ("demo", "watch", "ctl", "record-bvh", "relay"):
            section = text.split(f"### `mocapd {name}", 1)[1].split("\n### ", 1)[0]
            missing = sorted(o for o in _options(parser)
                             if not re.search(rf"(?<![\w-]){re.escape(o)}(?![\w-])", section))
            assert not missing, f"docs/cli.md, mocapd {name}: {missing} not documented"
