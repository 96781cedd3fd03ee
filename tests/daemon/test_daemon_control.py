"""The control server: every op against a daemon running a simulated 12-bird flock, and
bad requests answered with structured errors while publishing continues."""

from __future__ import annotations

import threading
import time

import msgpack
import pytest
import zmq
from support import wait_until

from mocapd.daemon.config import parse_config
from mocapd.daemon.publisher import read_posture_recording
from mocapd.daemon.service import Service
from mocapd.drivers.capture import open_capture
from mocapd.protocol import ControlClient, ControlError, StatusMessage, Subscriber
from mocapd.protocol.control import MAX_REQUEST_SIZE
from mocapd.protocol.skeleton_message import SkeletonMessage
from mocapd.simulators.flock import FlockSimulator

FAST = """point_wait_s = 0.05
autoconfig_wait_s = 0.15
status_wait_s = 0.05
command_wait_s = 0.0
"""


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("control")
    sim = FlockSimulator(birds=12, autoconfig_s=0.05).start()
    config = parse_config(f"""
        [daemon]
        control = "tcp://127.0.0.1:*"
        publish = "tcp://127.0.0.1:*"
        rate = 50.0
        status_interval = 0.25
        calibration_window = 0.3
        recordings_dir = "{tmp / 'recordings'}"

        [[devices]]
        name = "flock"
        model = "flock"
        [devices.link]
        port = "{sim.path}"
        [devices.settings]
        birds = 12
        {FAST}
        [[agents]]
        name = "alice"
        calibration = "{tmp / 'alice-cal.json'}"
        [[agents.actions]]
        kind = "live-mocap"
        name = "live"
        start = true
        duration = 0.0
        [agents.actions.params]
        tracker_axes = ["+z", "-x", "-y"]
        """.replace("\n        ", "\n"))
    service = Service(config).start()
    client = ControlClient(service.endpoints["control"], timeout=30.0)
    device = service.device("flock")
    from mocapd.drivers.device import DeviceState

    assert device.wait_for_state(DeviceState.STREAMING, 60.0), device.stats()
    assert wait_until(lambda: device.stats().frames >= 30, 60.0), device.stats()
    yield service, client, sim, tmp
    client.close()
    service.stop()
    sim.stop()


def test_list_devices(rig):
    _, client, _, _ = rig
    devices = client.list_devices()
    assert [d["name"] for d in devices] == ["flock"]
    d = devices[0]
    assert d["model"] == "flock" and d["state"] == "streaming" and d["frames"] > 0
    # frames of the last second, and how old the newest is (both depend on the load)
    assert d["rate_hz"] > 0 and d["last_frame_age_s"] >= 0


def test_list_agents_and_actions(rig):
    _, client, _, _ = rig
    agents = client.list_agents()
    assert [a["name"] for a in agents] == ["alice"]
    assert agents[0]["n_dof"] == 128 and agents[0]["skeleton_version"] == 1
    assert [a["name"] for a in agents[0]["actions"]] == ["live"]
    listing = client.list_actions("alice")
    assert [a["name"] for a in listing["actions"]] == ["live"]
    kinds = {k["kind"]: k for k in listing["kinds"]}
    assert {"breathing", "live-mocap", "nod", "oscillate", "spin"} <= set(kinds)
    rate = next(p for p in kinds["breathing"]["parameters"] if p["name"] == "rate")
    assert rate["min"] == 0.02 and rate["max"] == 2.0 and rate["type"] == "float"
    assert kinds["breathing"]["mode"] == "added"
    assert client.list_actions()["actions"] == []


def test_start_modify_stop_an_action(rig):
    service, client, _, _ = rig
    entry = client.start_action("alice", "breath", kind="breathing", params={"rate": 0.5},
                                weight=0.8, duration=0.1, mode="added")
    assert entry["name"] == "breath" and entry["kind"] == "breathing"
    assert entry["mode"] == "added" and entry["desired_weight"] == 0.8
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        deadline = time.monotonic() + 60.0
        seen = None
        while time.monotonic() < deadline:
            msg = sub.recv(0.5)
            if msg and msg.kind == "posture" and any(a.name == "breath" and a.state == "active"
                                                    for a in msg.actions):
                seen = msg
                break
    assert seen is not None
    with pytest.raises(ControlError) as info:
        client.start_action("alice", "breath")
    assert info.value.code == "conflict" and "already" in info.value.message
    entry = client.modify_action("alice", "breath", weight=0.3, params={"depth": 0.1})
    assert entry["desired_weight"] == 0.3
    assert service.call(lambda: service.agent("alice").action("breath").params["depth"]) == 0.1
    # a bad parameter changes nothing, not even the weight given with it
    with pytest.raises(ControlError) as info:
        client.modify_action("alice", "breath", weight=0.9, params={"depth": 5.0})
    assert info.value.code == "bad_argument" and info.value.field == "params.depth"
    assert service.call(lambda: service.agent("alice").action("breath").weight) == 0.3
    entry = client.stop_action("alice", "breath", duration=0.1)
    assert entry["state"] == "stopping"
    with pytest.raises(ControlError) as info:
        client.modify_action("alice", "breath", weight=0.5)
    assert info.value.code == "conflict"


@pytest.mark.parametrize("kwargs, code, field", [
    ({"agent": "bob", "action": "x", "kind": "nod"}, "not_found", None),
    ({"agent": "alice", "action": "ghost"}, "not_found", None),
    ({"agent": "alice", "action": "x", "kind": "dance"}, "bad_argument", "kind"),
    ({"agent": "alice", "action": "x", "kind": "breathing", "params": {"rate": 9.0}},
     "bad_argument", "params.rate"),
    ({"agent": "alice", "action": "x", "kind": "breathing", "params": {"tempo": 1}},
     "bad_argument", "params.tempo"),
    ({"agent": "alice", "action": "x", "kind": "breathing", "mode": "blended"},
     "bad_argument", "params"),
    ({"agent": "alice", "action": "x", "kind": "breathing", "weight": 0.5, "duration": -1.0},
     "bad_argument", "duration"),
    ({"agent": "alice", "action": "live", "kind": "nod"}, "bad_argument", "kind"),
])
def test_start_action_errors_change_nothing(rig, kwargs, code, field):
    service, client, _, _ = rig
    before = sorted(service.call(lambda: list(service.agent("alice").actions)))
    with pytest.raises(ControlError) as info:
        client.start_action(**kwargs)
    assert info.value.code == code
    if field:
        assert info.value.field == field
    assert sorted(service.call(lambda: list(service.agent("alice").actions))) == before


def test_an_action_starts_in_its_own_default_mode_unless_one_is_asked(rig):
    _, client, _, _ = rig
    entry = client.start_action("alice", "breath2", kind="breathing", duration=0.0)
    assert entry["mode"] == "added"
    client.stop_action("alice", "breath2", duration=0.0)


def test_conflicting_start_is_refused_then_allowed_with_priority(rig):
    service, client, _, _ = rig
    client.start_action("alice", "nod1", kind="nod", duration=0.0)
    with pytest.raises(ControlError) as info:
        client.start_action("alice", "nod2", kind="nod")
    assert info.value.code == "conflict" and "nod1" in info.value.message
    assert "nod2" not in service.call(lambda: list(service.agent("alice").actions))
    entry = client.start_action("alice", "nod2", kind="nod", priority=5)
    assert entry["priority"] == 5
    client.stop_action("alice", "nod1", duration=0.0)
    client.stop_action("alice", "nod2", duration=0.0)

    def stopped() -> bool:
        actions = service.call(lambda: service.agent("alice").actions, 30.0)
        return all(actions[n].state.value == "stopped" for n in ("nod1", "nod2")
                   if n in actions)

    assert wait_until(stopped)  # the next evaluation carries the stops out
    client.start_action("alice", "nod1", duration=0.0)
    # a refused start of an existing action with params leaves its params as they were
    with pytest.raises(ControlError) as info:
        client.start_action("alice", "nod2", params={"amplitude": 0.1})
    assert info.value.code == "conflict"
    assert service.call(lambda: service.agent("alice").action("nod2").params["amplitude"]) \
        == 0.25
    client.stop_action("alice", "nod1", duration=0.0)


def test_calibrate_progress_in_status_then_the_live_action_starts(rig):
    service, client, _, tmp = rig
    reply = client.calibrate("alice")
    assert reply["action"] == "live" and reply["state"] == "waiting"
    assert reply["window_s"] == 0.3 and reply["save_to"] == str(tmp / "alice-cal.json")
    states = []

    def calibrated() -> bool:
        entry = client.request("status")["agents"][0]
        states.append(entry.get("calibration", {}).get("state"))
        return states[-1] == "done"

    assert wait_until(calibrated, 60.0, interval=0.02), states
    assert "collecting" in states
    assert (tmp / "alice-cal.json").exists()
    # the next daemon with this config loads the saved calibration and starts at once
    restarted = Service(service.config)
    try:
        rt = restarted.agents["alice"]
        assert rt.consumers["live"].calibration is not None and not rt.pending_starts
        assert rt.agent.action("live").state.value == "starting"
    finally:
        restarted.stop()
    def live():
        return next(a for a in client.status().agents[0].actions if a.name == "live")

    assert wait_until(lambda: live().state == "active", 60.0), live()
    assert live().weight == 1.0


def test_get_skeleton_replies_and_republishes(rig):
    service, client, _, _ = rig
    with Subscriber(service.endpoints["publish"], agents=["alice"],
                    topics=("skeleton",)) as sub:
        first = sub.recv(2.0)  # the late-joiner republish
        assert first is not None and first.kind == "skeleton"
        skeleton = client.get_skeleton("alice")
        assert isinstance(skeleton, SkeletonMessage) and skeleton.n_dof == 128
        again = sub.recv(2.0)
        assert again is not None and again.kind == "skeleton" and again.seq == first.seq + 1
    with pytest.raises(ControlError) as info:
        client.get_skeleton("nobody")
    assert info.value.code == "not_found"


def _records(path) -> list:
    """The capture's records so far (none while its header is not written yet)."""
    try:
        return open_capture(path).records()
    except Exception:
        return []


def test_device_recording_start_and_stop(rig):
    service, client, _, tmp = rig
    path = tmp / "recordings" / "flock.mcr"
    frames = service.device("flock").stats().frames
    assert client.start_recording("flock.mcr", device="flock")["path"] == str(path)
    assert (path.stat().st_mode & 0o777) == 0o600  # whatever the umask
    with pytest.raises(ControlError) as info:
        client.start_recording("other.mcr", device="flock")
    assert info.value.code == "conflict"
    assert wait_until(lambda: service.device("flock").stats().frames >= frames + 20, 60.0)
    assert client.stop_recording(device="flock")["path"] == str(path)
    # the writer closes after the reader thread's last write
    assert wait_until(lambda: len(_records(path)) > 10, 30.0)
    assert open_capture(path).header.device_model == "flock"
    with pytest.raises(ControlError) as info:
        client.stop_recording(device="flock")
    assert info.value.code == "not_found"
    with pytest.raises(ControlError) as info:
        client.start_recording("flock.mcr", device="flock")  # exists: never overwritten
    assert info.value.code == "failed"
    with pytest.raises(ControlError) as info:
        client.start_recording("x.mcr", device="nodev")
    assert info.value.code == "not_found"


def test_agent_posture_recording(rig):
    service, client, _, tmp = rig
    path = tmp / "recordings" / "alice.postures"
    with Subscriber(service.endpoints["publish"], agents=["alice"],
                    topics=("posture",)) as sub:
        assert sub.recv(30.0) is not None
        assert client.start_recording("alice.postures", agent="alice")["path"] == str(path)
        seen = []

        def published() -> bool:
            if (msg := sub.recv(0.5)) is not None:
                seen.append(msg)
            return len(seen) >= 10

        assert wait_until(published, 60.0)
    result = client.stop_recording(agent="alice")
    assert result["postures"] > 5
    header, postures = read_posture_recording(path)
    assert header["agent"] == "alice" and header["skeleton"]["n_dof"] == 128
    assert len(postures) == result["postures"]
    seqs = [p.seq for p in postures]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_status_op(rig):
    _, client, _, _ = rig
    status = client.status()
    assert isinstance(status, StatusMessage)
    assert status.devices[0].name == "flock" and status.devices[0].state == "streaming"
    assert status.daemon.published["posture"] > 0 and status.daemon.uptime_s > 0


def test_req_clients_are_answered_too(rig):
    service, _, _, _ = rig
    ctx = zmq.Context.instance()
    req = ctx.socket(zmq.REQ)
    req.linger = 0
    req.connect(service.endpoints["control"])
    try:
        req.send(msgpack.packb({"op": "list_agents", "id": "r1"}))
        assert req.poll(3000)
        reply = msgpack.unpackb(req.recv())
        assert reply["id"] == "r1" and reply["ok"] and reply["result"][0]["name"] == "alice"
    finally:
        req.close()


BAD_REQUESTS = [
    (b"\xc1\xff garbage", "bad_request", None),
    (msgpack.packb([1, 2, 3]), "bad_request", None),
    (msgpack.packb({"id": 1}), "bad_request", None),
    (msgpack.packb({"op": 7, "id": 1}), "bad_request", None),
    (msgpack.packb({"op": "fly", "id": 1}), "unknown_op", None),
    (msgpack.packb({"op": "start_action", "id": 1, "agent": "alice", "action": "b",
                    "weight": "heavy"}), "bad_argument", "weight"),
    (msgpack.packb({"op": "start_action", "id": 1, "agent": "alice", "action": "b",
                    "weight": 3.0}), "bad_argument", "weight"),
    (msgpack.packb({"op": "stop_action", "id": 1, "agent": "alice"}), "bad_argument",
     "action"),
    (msgpack.packb({"op": "status", "id": 1, "verbose": True}), "bad_argument", "verbose"),
    (msgpack.packb({"op": "calibrate", "id": 1, "agent": "no such"}), "bad_argument",
     "agent"),
    (msgpack.packb({"op": "start_recording", "id": 1, "path": "x"}), "bad_argument",
     "device"),
    (msgpack.packb({"op": "start_recording", "id": 1, "path": "../x", "agent": "alice"}),
     "bad_argument", "path"),
    (b"\x00" * (MAX_REQUEST_SIZE + 1), "too_large", None),
    (msgpack.packb({"op": "status", "id": 1, "pad": "x" * (2 * MAX_REQUEST_SIZE)}),
     "too_large", None),
]


def test_bad_requests_get_errors_while_publishing_continues(rig):
    service, _, _, _ = rig
    ctx = zmq.Context.instance()
    dealer = ctx.socket(zmq.DEALER)
    dealer.linger = 0
    dealer.connect(service.endpoints["control"])
    sub = Subscriber(service.endpoints["publish"], agents=["alice"], topics=("posture",))
    received: list[int] = []
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            msg = sub.recv(0.2)
            if msg is not None:
                received.append(msg.seq)

    listener = threading.Thread(target=listen)
    listener.start()
    try:
        assert wait_until(lambda: len(received) > 5, 60.0)  # subscribed and flowing
        before = len(received)
        actions_before = service.call(lambda: sorted(service.agent("alice").actions))
        errors_before = service.call(lambda: sum(service.loop.control.errors.values()))
        for _ in range(3):
            for raw, code, field in BAD_REQUESTS:
                dealer.send_multipart([b"", raw])
                assert dealer.poll(3000), code
                empty, frame = dealer.recv_multipart()
                reply = msgpack.unpackb(frame, raw=False)
                assert empty == b"" and reply["ok"] is False
                assert reply["error"]["code"] == code, (raw[:40], reply)
                if field:
                    assert reply["error"]["field"] == field
                assert isinstance(reply["error"]["message"], str)
        # postures kept flowing, and every one of them arrived (how many per second a
        # machine manages is a figure of make bench)
        assert wait_until(lambda: len(received) > before + 20, 60.0)
        assert received == list(range(received[0], received[0] + len(received)))
        assert service.call(lambda: sorted(service.agent("alice").actions)) == actions_before
        errors = service.call(lambda: sum(service.loop.control.errors.values()))
        assert errors - errors_before == 3 * len(BAD_REQUESTS)  # every one counted
    finally:
        stop.set()
        listener.join()
        sub.close()
        dealer.close()
    assert received == list(range(received[0], received[0] + len(received)))
    # a reply to the id of the request, when the request had one
    client = ControlClient(service.endpoints["control"])
    try:
        assert client.request("list_devices")[0]["name"] == "flock"
    finally:
        client.close()


def test_curve_keys_let_only_authorised_clients_in(tmp_path):
    from mocapd.protocol.security import make_keys

    make_keys(tmp_path / "keys")
    config = parse_config(f"""
[daemon]
control = "tcp://127.0.0.1:*"
publish = "tcp://127.0.0.1:*"
curve_keys = "{tmp_path / 'keys'}"
[[agents]]
name = "alice"
[[agents.actions]]
kind = "nod"
start = true
""")
    with Service(config) as service:
        ep = service.endpoints
        with ControlClient(ep["control"], curve=tmp_path / "keys", timeout=3.0) as client:
            assert client.list_agents()[0]["name"] == "alice"
        with Subscriber(ep["publish"], agents=["alice"], curve=tmp_path / "keys") as sub:
            assert sub.recv(3.0) is not None
        with ControlClient(ep["control"], timeout=0.5) as plain, pytest.raises(TimeoutError):
            plain.list_agents()
        with Subscriber(ep["publish"], agents=["alice"]) as plain_sub:
            assert plain_sub.recv(0.5) is None
