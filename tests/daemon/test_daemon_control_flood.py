"""A control socket no client can choke: floods of every op against a daemon over loopback
ZeroMQ. What is checked holds on any machine (no rates, no latencies; those are in
``benchmarks/bench_control_flood.py``): on a stepped loop every iteration publishes its
postures while the flood is answered a budget's worth at a time; every request gets
exactly one reply (or a ``busy`` error); a client never has more than the bound waiting;
the skeleton is encoded once per change and republished at most once per interval;
malformed envelopes are refused, counted."""

from __future__ import annotations

import time

import msgpack
import pytest
import zmq
from support import wait_until

from mocapd.daemon.config import parse_config
from mocapd.daemon.control_server import MAX_QUEUED_PER_CLIENT
from mocapd.daemon.loop import CONTROL_SHARE, SKELETON_REPUBLISH_INTERVAL_S, DaemonLoop
from mocapd.daemon.service import Service
from mocapd.protocol import Subscriber
from mocapd.protocol.control import OPS

CONFIG = """
[daemon]
control = "tcp://127.0.0.1:*"
publish = "tcp://127.0.0.1:*"
rate = 100.0
status_interval = 0.2
recordings_dir = "{recordings}"
max_recordings = 2

[[agents]]
name = "alice"
[[agents.actions]]
kind = "nod"
name = "nod"
start = true
[[agents.actions]]
kind = "breathing"
name = "breath"
start = true

[[agents]]
name = "bob"
[[agents.actions]]
kind = "nod"
name = "nod"
start = true
"""

#: one request of every op (some fail: their error reply is the reply)
REQUESTS = {
    "list_devices": {},
    "list_agents": {},
    "list_actions": {"agent": "alice"},
    "start_action": {"agent": "bob", "action": "spin", "kind": "spin", "duration": 0.0},
    "attach": {"agent": "bob", "to": "alice", "node": "r_wrist"},
    "detach": {"agent": "bob"},
    "set_floor": {"agent": "alice", "mode": "touch"},
    "stop_action": {"agent": "bob", "action": "nod", "duration": 0.0},
    "modify_action": {"agent": "alice", "action": "breath", "weight": 0.5},
    "calibrate": {"agent": "alice"},
    "get_skeleton": {"agent": "alice"},
    "start_recording": {"agent": "bob", "path": "flood.postures"},
    "stop_recording": {"agent": "bob"},
    "status": {},
}


def _config(tmp_path):
    return parse_config(CONFIG.format(recordings=tmp_path / "recordings"))


def _dealer(endpoint: str) -> zmq.Socket:
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.linger = 0
    sock.connect(endpoint)
    return sock


def _request(op: str, request_id: int) -> list[bytes]:
    # an op added later floods with no arguments: its error replies are replies too
    return [b"", msgpack.packb({"op": op, "id": request_id, **REQUESTS.get(op, {})})]


def _reply(sock: zmq.Socket) -> dict:
    empty, frame = sock.recv_multipart(zmq.NOBLOCK)
    assert empty == b""
    return msgpack.unpackb(frame, raw=False)


class SteppedClock:
    """A clock that advances ``step`` seconds each time it is read: every read and every
    answer of the control server then costs about that much, whatever the machine."""

    def __init__(self, step: float) -> None:
        self.t = 0.0
        self.step = step

    def __call__(self) -> float:
        self.t += self.step
        return self.t


@pytest.fixture
def stepped(tmp_path):
    """A daemon loop driven by the test, one iteration at a time, on a virtual time line."""
    service = Service(_config(tmp_path))
    ctx = zmq.Context()
    loop = DaemonLoop(service.config, service.agents, service.devices, service.handover,
                      recordings=service.recordings)
    loop.bind(ctx)
    try:
        yield loop
    finally:
        loop.close()
        ctx.term()
        service.handover.close()


def test_on_a_stepped_loop_every_iteration_publishes_while_a_flood_is_answered(stepped):
    loop = stepped
    loop.control.clock = SteppedClock(0.0005)  # a request costs about 1 ms
    t = time.monotonic()
    for rt in loop.agents.values():
        rt.due = t
    loop.iterate(t, {})  # the first postures, and the skeletons with them
    t += loop.period
    encodes = loop.publisher.skeleton_encodes
    assert encodes == 2
    dealer = _dealer(loop.control_endpoint)
    total, sent, replies = 1000, 0, {}
    iterations = 0
    try:
        began = time.monotonic()
        while len(replies) < total:
            while sent < total:
                try:
                    dealer.send_multipart(_request("get_skeleton", sent), zmq.NOBLOCK)
                except zmq.Again:
                    break
                sent += 1
            postures = loop.publisher.published["posture"]
            served = loop.control.requests
            loop.iterate(t, {loop.control.socket: zmq.POLLIN})
            iterations += 1
            # both agents were due: both published, however many requests wait
            assert loop.publisher.published["posture"] == postures + 2
            # a budget's worth of work: 2 ms at 0.5 ms per request read or answered
            # (4, one more where the sum of the steps rounds below the deadline)
            assert loop.control.requests - served <= 5
            t += loop.period
            while True:
                try:
                    reply = _reply(dealer)
                except zmq.Again:
                    break
                assert reply["id"] not in replies  # exactly one reply per request
                replies[reply["id"]] = reply
            assert iterations < 100 * total, "the flood is not being answered"
        elapsed = time.monotonic() - began
    finally:
        dealer.close()
    assert sorted(replies) == list(range(total))
    # answered, or refused as busy when the client had its bound waiting
    ok = [r for r in replies.values() if r["ok"]]
    assert all(r["result"]["agent"] == "alice" for r in ok)
    assert all(r["error"]["code"] == "busy" for r in replies.values() if not r["ok"])
    assert len(ok) == loop.control.requests and total - len(ok) == loop.control.busy
    assert iterations >= total // 3  # spread over many iterations, each publishing
    # encoded once (before the flood), republished at most once per interval
    assert loop.publisher.skeleton_encodes == encodes
    skeletons = loop.publisher.published["skeleton"]
    assert skeletons <= 2 + 1 + elapsed / SKELETON_REPUBLISH_INTERVAL_S
    assert loop.control.queue_peak <= MAX_QUEUED_PER_CLIENT


def test_a_client_beyond_its_bound_gets_busy_and_nothing_is_executed(stepped):
    loop = stepped
    dealer = _dealer(loop.control_endpoint)
    total = MAX_QUEUED_PER_CLIENT + 136
    try:
        for i in range(total):
            dealer.send_multipart(_request("modify_action", i))
        # read everything without answering: the queue fills, the rest is refused
        assert wait_until(lambda: (loop.control._intake(float("inf")),
                                   loop.control.received)[1] >= total, 30.0)
        assert loop.control.pending == MAX_QUEUED_PER_CLIENT
        assert loop.control.busy == total - MAX_QUEUED_PER_CLIENT
        busy = {}
        assert wait_until(lambda: busy.update(
            (r["id"], r) for r in iter(lambda: _poll_reply(dealer), None)) or
            len(busy) >= total - MAX_QUEUED_PER_CLIENT, 30.0)
        assert all(r["error"]["code"] == "busy" and "64" in r["error"]["message"]
                   for r in busy.values())
        assert sorted(busy) == list(range(MAX_QUEUED_PER_CLIENT, total))
        while loop.control.pending:
            loop.control.serve(1.0)
        ok = {}
        assert wait_until(lambda: ok.update(
            (r["id"], r) for r in iter(lambda: _poll_reply(dealer), None)) or
            len(ok) >= MAX_QUEUED_PER_CLIENT, 30.0)
        assert sorted(ok) == list(range(MAX_QUEUED_PER_CLIENT))
        assert all(r["ok"] for r in ok.values())
        assert loop.control.queue_peak == MAX_QUEUED_PER_CLIENT
        assert loop.control.counters()["errors"] == {"busy": total - MAX_QUEUED_PER_CLIENT}
    finally:
        dealer.close()


def _poll_reply(sock: zmq.Socket) -> dict | None:
    try:
        return _reply(sock)
    except zmq.Again:
        return None


def test_clients_are_answered_in_turn(stepped):
    """A second client's request is answered before the first client's flood is through."""
    loop = stepped
    flooder, other = _dealer(loop.control_endpoint), _dealer(loop.control_endpoint)
    try:
        for i in range(50):
            flooder.send_multipart(_request("status", i))
        other.send_multipart(_request("list_agents", 1000))
        assert wait_until(lambda: (loop.control._intake(float("inf")),
                                   loop.control.received)[1] >= 51, 30.0)
        assert loop.control.serve(0.0) == 1  # one request per call
        assert loop.control.serve(0.0) == 1
        # its turn came second at the latest, not after the flooder's 50
        reply = {}
        assert wait_until(lambda: reply.update(_poll_reply(other) or {}) or reply, 30.0)
        assert reply["id"] == 1000 and reply["ok"]
        assert loop.control.pending == 49
    finally:
        flooder.close()
        other.close()


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    service = Service(_config(tmp_path_factory.mktemp("flood"))).start()
    yield service
    service.stop()


@pytest.mark.parametrize("op", list(OPS))
def test_a_flood_of_every_op_gets_one_reply_per_request_while_postures_flow(daemon, op):
    service = daemon
    total = 400
    with Subscriber(service.endpoints["publish"], agents=["alice"],
                    topics=("posture",)) as sub:
        before = sub.recv(30.0)
        assert before is not None
        dealer = _dealer(service.endpoints["control"])
        try:
            for i in range(total):  # pipelined: nothing read until all are sent
                dealer.send_multipart(_request(op, i))
            replies: dict[int, dict] = {}
            seqs = [before.seq]
            deadline = time.monotonic() + 120.0
            while len(replies) < total and time.monotonic() < deadline:
                if dealer.poll(50):
                    while (reply := _poll_reply(dealer)) is not None:
                        assert reply["id"] not in replies, "two replies to one request"
                        replies[reply["id"]] = reply
                while (msg := sub.recv(0.0)) is not None:
                    seqs.append(msg.seq)
            # A flood answered within one output period leaves the postures published
            # meanwhile on their way (a loaded machine's I/O threads lag): the next one is
            # awaited, so the sequence spans the whole flood.
            while len(seqs) < 2 and (msg := sub.recv(30.0)) is not None:
                seqs.append(msg.seq)
        finally:
            dealer.close()
        assert sorted(replies) == list(range(total))
        codes = {r["error"]["code"] for r in replies.values() if not r["ok"]}
        assert codes <= {"busy", "conflict", "not_found", "failed", "limit", "bad_argument"}, \
            codes
        # postures went on across the flood, none lost on the way
        assert len(seqs) > 1 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    control = service.call(lambda: service.loop.control.counters())
    assert control["queue_peak"] <= MAX_QUEUED_PER_CLIENT
    assert control["errors"].get("internal", 0) == 0
    busy_replies = sum(1 for r in replies.values() if not r["ok"]
                       and r["error"]["code"] == "busy")
    assert busy_replies <= control["busy"]


def test_get_skeleton_floods_encode_the_skeleton_once(daemon):
    service = daemon
    encodes = service.call(lambda: service.loop.publisher.skeleton_encodes)
    before = service.call(lambda: service.loop.publisher.published["skeleton"])
    dealer = _dealer(service.endpoints["control"])
    began = time.monotonic()
    try:
        got = 0
        for i in range(300):
            dealer.send_multipart(_request("get_skeleton", i))
        while got < 300:
            assert dealer.poll(30000)
            reply = _reply(dealer)
            got += 1
            assert reply["ok"] or reply["error"]["code"] == "busy"
    finally:
        dealer.close()
    elapsed = time.monotonic() - began
    assert service.call(lambda: service.loop.publisher.skeleton_encodes) == encodes
    published = service.call(lambda: service.loop.publisher.published["skeleton"]) - before
    assert published <= 1 + elapsed / SKELETON_REPUBLISH_INTERVAL_S + 1


@pytest.mark.parametrize("frames", [
    [b"a", b"b", b"request"],
    [b"", b"", b"request"],
    [b"nonempty", b"request"],
    [b"", b"x", b"y", b"z"],
])
def test_malformed_envelopes_are_refused_counted_and_nothing_runs(daemon, frames):
    service = daemon
    before = service.call(lambda: service.loop.control.counters())
    dealer = _dealer(service.endpoints["control"])
    request = msgpack.packb({"op": "stop_action", "id": 7, "agent": "alice",
                             "action": "breath"})
    try:
        dealer.send_multipart([f if f != b"request" else request for f in frames])
        assert dealer.poll(30000)
        reply_frames = dealer.recv_multipart()
    finally:
        dealer.close()
    assert reply_frames[0] == b"" and len(reply_frames) == 2
    reply = msgpack.unpackb(reply_frames[1], raw=False)
    assert reply["ok"] is False and reply["error"]["code"] == "bad_request"
    assert "envelope" in reply["error"]["message"]
    after = service.call(lambda: service.loop.control.counters())
    assert after["bad_envelopes"] == before["bad_envelopes"] + 1
    assert after["requests"] == before["requests"]  # nothing executed
    state = service.call(lambda: service.agent("alice").actions["breath"].state.value)
    assert state != "stopping"


def test_control_work_keeps_to_its_share_of_the_loop(stepped):
    """Out of credit (control took its share), the loop answers nothing and sleeps until
    the credit is back instead of spinning on the waiting requests."""
    loop = stepped
    dealer = _dealer(loop.control_endpoint)
    try:
        for i in range(10):
            dealer.send_multipart(_request("status", i))
        assert wait_until(lambda: (loop.control._intake(float("inf")),
                                   loop.control.received)[1] >= 10, 30.0)
        now = time.monotonic()
        loop._control_credit, loop._credit_at = -0.004, now  # 4 ms over: 8 ms to wait
        loop.iterate(now, {loop.control.socket: zmq.POLLIN})
        assert loop.control.requests == 0 and loop.control.pending == 10
        assert loop._timeout_ms(now) >= 1  # asleep, not spinning on the pending ones
        later = now + 0.004 / CONTROL_SHARE + 0.001
        loop._credit_at = now
        assert loop._control_wait(later) == 0.0
        loop.iterate(later, {})
        assert loop.control.requests >= 1  # its turn again
    finally:
        dealer.close()


def _arm(version: int):
    from mocapd.animation.skeleton import SkeletonBuilder

    b = SkeletonBuilder("arm", version=version)
    root = b.add_gm("global_motion")
    b.add_joint("elbow", root, [0.3, 0, 0], [("elbow_flexion", "+z", (0.0, 2.5))], "ARM")
    return b.build()


def test_the_skeleton_is_encoded_once_per_change(stepped):
    """However often it is published or asked for, a skeleton is built and packed once per
    version; a new version is packed once more, and what goes out is that version."""
    publisher = stepped.publisher
    skeleton = _arm(1)
    before = publisher.skeleton_encodes
    for _ in range(50):
        publisher.skeleton("arm", skeleton)
        payload = msgpack.unpackb(publisher.skeleton_payload("arm", skeleton), raw=False)
    assert publisher.skeleton_encodes == before + 1
    assert payload["skeleton_version"] == 1 and payload["agent"] == "arm"
    assert payload["seq"] == publisher.next_seq("skeleton.arm") - 1 == 49  # the last sent
    changed = _arm(2)  # the model changed
    for _ in range(20):
        payload = msgpack.unpackb(publisher.skeleton_payload("arm", changed), raw=False)
        publisher.skeleton("arm", changed)
    assert publisher.skeleton_encodes == before + 2
    assert payload["skeleton_version"] == 2 and payload["n_dof"] == 1


def test_a_flood_of_bad_requests_does_not_flood_the_log(stepped, caplog):
    loop = stepped
    dealer = _dealer(loop.control_endpoint)
    answered = 0
    began = time.monotonic()
    try:
        with caplog.at_level("INFO", logger="mocapd.daemon.control_server"):
            for batch in range(4):  # within the client's bound: no busy
                for i in range(50):
                    dealer.send_multipart([b"", msgpack.packb({"op": "no_such_op",
                                                               "id": 50 * batch + i})])
                deadline = time.monotonic() + 30.0
                while answered < 50 * (batch + 1) and time.monotonic() < deadline:
                    answered += loop.control.serve(1.0)
    finally:
        dealer.close()
    seconds = time.monotonic() - began
    assert answered == 200 and loop.control.errors["unknown_op"] == 200  # all counted
    refused = [r for r in caplog.records if "refused control request" in r.getMessage()]
    assert 1 <= len(refused) <= 10 * (2 + int(seconds))


class _ScriptedRouter:
    """A ROUTER as far as ``ControlServer`` uses it: scripted messages in, replies kept."""

    def __init__(self) -> None:
        self.incoming: list[list[bytes]] = []
        self.replies: list[list[bytes]] = []

    def recv_multipart(self, flags: int = 0, copy: bool = True) -> list[bytes]:
        if not self.incoming:
            raise zmq.Again()
        return self.incoming.pop(0)

    def send_multipart(self, parts: list[bytes], flags: int = 0) -> None:
        self.replies.append(parts)


def test_the_pending_count_is_the_requests_waiting_in_the_queues() -> None:
    """``pending`` is kept as requests are queued and answered (the loop reads it twice
    per iteration): it equals the requests waiting, through floods, busy refusals, bad
    envelopes and budgets that answer some of them."""
    import random

    from mocapd.daemon.control_server import ControlServer

    rng = random.Random(3)
    ticks = iter(range(10**9))
    router = _ScriptedRouter()
    server = ControlServer(router, loop=None, clock=lambda: next(ticks) * 1e-4)  # type: ignore[arg-type]
    clients = [b"c%d" % i for i in range(4)]
    for _ in range(300):
        for _ in range(rng.choice([0, 1, 5, 40, 100])):
            client = rng.choice(clients)
            router.incoming.append(rng.choice([
                [client, b"", b"\x80"], [client, b"not msgpack"], [client],
                [client, b"x", b"y"]]))
        server.serve(rng.choice([0.0, 0.0005, 0.002, 1.0]))
        assert server.pending == sum(len(q) for q in server._queues.values())
        assert server.pending <= len(clients) * MAX_QUEUED_PER_CLIENT
    assert server.busy and server.bad_envelopes and server.queue_peak == MAX_QUEUED_PER_CLIENT
    while server.pending:
        server.serve(1.0)
    assert not server._queues
    assert server.requests + server.busy + server.bad_envelopes + server.unaddressable \
        == server.received
