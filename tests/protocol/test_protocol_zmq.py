"""Subscriber and ControlClient against real ZeroMQ sockets on loopback."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
import zmq
from support import wait_until

from mocapd.protocol import codec, schema, topics
from mocapd.protocol.control import (
    ControlError,
    ErrorCode,
    error_reply,
    make_error,
    make_reply,
    parse_request,
)
from mocapd.protocol.control_client import ControlClient, ControlTimeout
from mocapd.protocol.schema import (
    ActionInfo,
    DaemonStatus,
    PostureMessage,
    Stamps,
    StatusMessage,
)
from mocapd.protocol.skeleton_message import JointInfo, SkeletonMessage
from mocapd.protocol.subscriber import Subscriber

RECV_TIMEOUT = 30.0


def posture(agent: str = "alice", seq: int = 0, version: int = 1, n_dof: int = 2) -> bytes:
    dof = np.linspace(-1.0, 1.0, n_dof) + seq * 1e-3
    return codec.encode(PostureMessage(
        agent=agent, seq=seq, skeleton_version=version, dof=dof,
        gm_position=np.array([0.0, 1.0, 2.0]), gm_quaternion=np.array([0.0, 1.0, 0.0, 0.0]),
        joints=np.zeros((4, 3)), actions=[ActionInfo("nod", "nod", "active", 0.5)],
        stamps=Stamps(publish_ns=time.monotonic_ns(), publish_wall_ns=time.time_ns()),
    ))


def skeleton(agent: str = "alice", version: int = 1, seq: int = 0) -> SkeletonMessage:
    return SkeletonMessage(
        agent=agent, seq=seq, skeleton_version=version, skeleton_name="arm",
        node_names=["gm", "shoulder", "elbow", "hand"], parents=np.array([-1, 0, 1, 2]),
        node_types=np.array([2, 1, 1, 0]), node_dof=np.array([-1, 0, 1, -1]),
        offsets=np.tile(np.eye(4), (4, 1, 1)), gm_node=0,
        dof_names=["shoulder_flexion", "elbow_flexion"], dof_nodes=np.array([1, 2]),
        dof_axes=np.array([[1.0, 0, 0], [1.0, 0, 0]]), dof_limits=np.array([[-1.0, 3], [0, 2.5]]),
        rest_dof=np.zeros(2), joints=[JointInfo("elbow", np.array([1]), 2, "L_ARM")],
        body_parts={"L_ARM": np.array([1])}, segments={"forearm": 2},
    )


@pytest.fixture
def ctx():
    context = zmq.Context()
    yield context
    context.destroy(linger=0)


class Publisher:
    """An XPUB (a PUB that also tells us when subscriptions arrive) on a random port."""

    def __init__(self, ctx: zmq.Context) -> None:
        self.sock = ctx.socket(zmq.XPUB)
        self.sock.linger = 0
        self.sock.setsockopt(zmq.XPUB_VERBOSE, 1)
        self.endpoint = f"tcp://127.0.0.1:{self.sock.bind_to_random_port('tcp://127.0.0.1')}"

    def send(self, frame: bytes) -> None:
        self.sock.send(frame)


@pytest.fixture
def pub(ctx):
    publisher = Publisher(ctx)
    yield publisher
    publisher.sock.close(linger=0)


def wait_subscriptions(pub: Publisher, count: int) -> list[bytes]:
    """Block until ``count`` subscription messages reached the publisher (no slow-joiner loss)."""
    got = []
    while len(got) < count:
        assert pub.sock.poll(int(RECV_TIMEOUT * 1000)), f"only {got} subscriptions arrived"
        frame = pub.sock.recv()
        if frame[:1] == b"\x01":
            got.append(frame[1:])
    return got


def recv_all(sub: Subscriber, until_seq: int, topic: str) -> list:
    out = []
    while True:
        msg = sub.recv(timeout=RECV_TIMEOUT)
        assert msg is not None, f"timed out; received {[(m.topic, m.seq) for m in out]}"
        out.append(msg)
        if msg.topic == topic and msg.seq == until_seq:
            return out


# --------------------------------------------------------------------------- Subscriber


def test_postures_arrive_as_numpy_arrays(ctx, pub):
    with Subscriber(pub.endpoint, agents=["alice"], context=ctx) as sub:
        assert sorted(wait_subscriptions(pub, 2)) == [b"posture.alice\0", b"skeleton.alice\0"]
        for seq in range(5):
            pub.send(posture(seq=seq))
        msgs = recv_all(sub, 4, "posture.alice")
    assert [m.seq for m in msgs] == [0, 1, 2, 3, 4]
    m = msgs[-1]
    assert m.kind == "posture" and m.name == "alice"
    assert m.dof.dtype == np.float64 and m.dof.shape == (2,)
    np.testing.assert_allclose(m.dof, [-0.996, 1.004], atol=1e-6)
    assert m.gm.shape == (4, 4)
    # Quaternion (0, 1, 0, 0): half a turn about X.
    np.testing.assert_allclose(m.gm, [[1, 0, 0, 0], [0, -1, 0, 1], [0, 0, -1, 2], [0, 0, 0, 1]],
                               atol=1e-6)
    assert m.joints.shape == (4, 3) and m.actions[0].weight == 0.5
    assert 0 <= m.age_ns < 5e9 and m.wall_age_ns is not None
    assert sub.received["posture.alice"] == 5 and sub.gaps["posture.alice"] == 0


def test_float32_dof_on_request(ctx, pub):
    with Subscriber(pub.endpoint, agents=["alice"], context=ctx, dtype=np.float32) as sub:
        wait_subscriptions(pub, 2)
        pub.send(posture(seq=0))
        msg = sub.recv(RECV_TIMEOUT)
    assert msg.dof.dtype == np.float32 and msg.gm.dtype == np.float64


def test_filter_by_agent_is_exact(ctx, pub):
    with Subscriber(pub.endpoint, agents=["alice"], context=ctx) as sub:
        wait_subscriptions(pub, 2)
        for seq in range(3):
            pub.send(posture("bob", seq))
            pub.send(posture("alice2", seq))  # shares the prefix "alice"
            pub.send(posture("alice", seq))
        msgs = recv_all(sub, 2, "posture.alice")
        assert sub.recv(timeout=0.1) is None
    assert {m.name for m in msgs} == {"alice"} and len(msgs) == 3


def test_every_agent_when_no_filter(ctx, pub):
    with Subscriber(pub.endpoint, context=ctx) as sub:
        assert sorted(wait_subscriptions(pub, 2)) == [b"posture.", b"skeleton."]
        pub.send(posture("bob", 0))
        pub.send(posture("alice", 0))
        names = [sub.recv(RECV_TIMEOUT).name, sub.recv(RECV_TIMEOUT).name]
    assert names == ["bob", "alice"]


def test_sequence_gaps_and_restarts_are_counted(ctx, pub):
    with Subscriber(pub.endpoint, agents=["alice"], context=ctx) as sub:
        wait_subscriptions(pub, 2)
        for seq in (0, 1, 2, 5, 6, 10):
            pub.send(posture(seq=seq))
        recv_all(sub, 10, "posture.alice")
        assert sub.gaps["posture.alice"] == 2 + 3
        assert sub.received["posture.alice"] == 6
        pub.send(posture(seq=0))  # the daemon restarted
        pub.send(posture(seq=1))
        recv_all(sub, 1, "posture.alice")
    assert sub.restarts["posture.alice"] == 1 and sub.gaps["posture.alice"] == 5


def test_bad_frames_are_counted_and_skipped(ctx, pub):
    with Subscriber(pub.endpoint, agents=["alice"], context=ctx) as sub:
        wait_subscriptions(pub, 2)
        pub.send(b"posture.alice\0\xc1 not msgpack")
        good = posture(seq=3)
        version = b"\xa1v\x92\x01" + bytes([schema.SCHEMA_MINOR])
        pub.send(good.replace(version, b"\xa1v\x92\x09\x00"))  # major version 9
        pub.send(good)
        msg = sub.recv(RECV_TIMEOUT)
    assert msg.seq == 3
    assert sub.errors == {"payload": 1, "v": 1}


def test_skeleton_cache_follows_the_version(ctx, pub):
    with Subscriber(pub.endpoint, agents=["alice"], context=ctx) as sub:
        wait_subscriptions(pub, 2)
        pub.send(codec.encode(skeleton(version=1)))
        pub.send(posture(seq=0, version=1))
        msgs = recv_all(sub, 0, "posture.alice")
        assert msgs[0].kind == "skeleton" and msgs[-1].skeleton.skeleton_version == 1
        assert msgs[-1].skeleton.dof_names == ["shoulder_flexion", "elbow_flexion"]

        pub.send(posture(seq=1, version=2))  # skeleton changed, its message not yet here
        stale = sub.recv(RECV_TIMEOUT)
        assert stale.skeleton is None and sub.skeleton("alice").skeleton_version == 1

        pub.send(codec.encode(skeleton(version=2, seq=1)))
        pub.send(posture(seq=2, version=2))
        fresh = recv_all(sub, 2, "posture.alice")[-1]
        assert fresh.skeleton.skeleton_version == 2


def test_late_joiner_gets_the_skeleton_republished_on_subscription(ctx, pub):
    """The daemon pattern of docs/protocol.md 4.2: an XPUB answers skeleton subscriptions."""
    agents = ["alice", "bob"]
    with Subscriber(pub.endpoint, agents=["alice"], context=ctx) as sub:
        for prefix in wait_subscriptions(pub, 2):
            for agent in topics.matching_names(prefix, "skeleton", agents):
                pub.send(codec.encode(skeleton(agent, version=4)))
        pub.send(posture(seq=0, version=4))
        msgs = recv_all(sub, 0, "posture.alice")
    assert [m.topic for m in msgs] == ["skeleton.alice", "posture.alice"]
    assert msgs[-1].skeleton.skeleton_version == 4


def test_posture_inconsistent_with_its_skeleton_is_dropped(ctx, pub):
    with Subscriber(pub.endpoint, agents=["alice"], context=ctx) as sub:
        wait_subscriptions(pub, 2)
        pub.send(codec.encode(skeleton(version=1)))
        pub.send(posture(seq=0, version=1, n_dof=5))  # skeleton says 2 DOF
        pub.send(posture(seq=1, version=1))
        msgs = recv_all(sub, 1, "posture.alice")
    assert [m.kind for m in msgs] == ["skeleton", "posture"] and sub.errors["n_dof"] == 1


def test_conflated_subscriber_gets_only_the_newest(ctx, pub):
    with Subscriber(pub.endpoint, agents=["alice"], conflate=True, context=ctx) as latest, \
            Subscriber.recorder(pub.endpoint, agents=["alice"], context=ctx) as keep:
        wait_subscriptions(pub, 4)
        pub.send(codec.encode(skeleton(version=1)))
        for seq in range(300):
            pub.send(posture(seq=seq))
        everything = recv_all(keep, 299, "posture.alice")  # the burst has been delivered
        got = recv_all(latest, 299, "posture.alice")
    # The skeleton travels on its own keep-all socket: never conflated away. Of the 300
    # postures the latest-only socket keeps the newest (one more at most if it was read
    # while the burst was still arriving).
    kinds = [(m.kind, m.seq) for m in got]
    assert kinds[0] == ("skeleton", 0) and kinds[-1] == ("posture", 299), kinds
    assert len(kinds) <= 3, kinds
    assert got[-1].skeleton is not None
    assert [m.seq for m in everything if m.kind == "posture"] == list(range(300))
    assert keep.gaps["posture.alice"] == 0


def test_conflated_streams_of_two_agents_do_not_evict_each_other(ctx, pub):
    with Subscriber(pub.endpoint, agents=["alice", "bob"], topics=["posture"], conflate=True,
                    context=ctx) as sub, \
            Subscriber.recorder(pub.endpoint, agents=["bob"], topics=["posture"],
                                context=ctx) as keep:
        wait_subscriptions(pub, 3)
        for seq in range(50):
            pub.send(posture("alice", seq))
            pub.send(posture("bob", seq))
        recv_all(keep, 49, "posture.bob")  # the burst has been delivered
        got: dict[str, list[int]] = {}
        deadline = time.monotonic() + RECV_TIMEOUT
        while any(got.get(name, [None])[-1] != 49 for name in ("alice", "bob")):
            assert time.monotonic() < deadline, got
            if (msg := sub.recv(timeout=0.5)) is not None:
                got.setdefault(msg.name, []).append(msg.seq)
    # each agent's newest, neither evicted by the other's (one more at most if a socket
    # was read while the burst was still arriving)
    assert all(seqs[-1] == 49 and len(seqs) <= 2 for seqs in got.values()), got


def test_status_and_sensors_topics(ctx, pub):
    status = StatusMessage(seq=1, devices=[], agents=[],
                           daemon=DaemonStatus(uptime_s=1.0, loop_rate_hz=100.0))
    with Subscriber(pub.endpoint, topics=["status", "sensors.flock"], context=ctx) as sub:
        assert sorted(wait_subscriptions(pub, 2)) == [b"sensors.flock\0", b"status\0"]
        pub.send(posture(seq=0))  # not subscribed
        pub.send(codec.encode(status))
        msg = sub.recv(RECV_TIMEOUT)
    assert msg.kind == "status" and msg.body == status and msg.dof is None


def test_iteration_and_close(ctx, pub):
    sub = Subscriber(pub.endpoint, agents=["alice"], context=ctx)
    wait_subscriptions(pub, 2)
    for seq in range(3):
        pub.send(posture(seq=seq))
    seen = []
    for msg in sub:
        seen.append(msg.seq)
        if msg.seq == 2:
            sub.close()
    assert seen == [0, 1, 2]
    with pytest.raises(RuntimeError):
        sub.recv(0)


def test_recv_times_out_with_none(ctx, pub):
    with Subscriber(pub.endpoint, context=ctx) as sub:
        start = time.monotonic()
        assert sub.recv(timeout=0.15) is None
        # it waited its timeout, and came back (a loaded machine may take longer)
        assert 0.1 < time.monotonic() - start < 30.0


# --------------------------------------------------------------------------- ControlClient


class FakeDaemon:
    """A ROUTER control server in a thread; ``handler(request) -> reply bytes | None``."""

    def __init__(self, ctx: zmq.Context, handler: Callable, setup: Callable | None = None):
        self.ctx = ctx
        self.handler = handler
        self.setup = setup
        self.requests: list = []
        #: delayed replies sent so far
        self.late_replies = 0
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        assert self._ready.wait(5)

    def _run(self) -> None:
        sock = self.ctx.socket(zmq.ROUTER)
        sock.linger = 0
        if self.setup:
            self.setup(sock)
        self.endpoint = f"tcp://127.0.0.1:{sock.bind_to_random_port('tcp://127.0.0.1')}"
        self._ready.set()
        delayed = []
        while not self._stop.is_set():
            if sock.poll(50):
                identity, _, frame = sock.recv_multipart()
                try:
                    request = parse_request(frame)
                except ControlError as exc:
                    sock.send_multipart([identity, b"", error_reply(exc)])
                    continue
                self.requests.append(request)
                reply = self.handler(request)
                if isinstance(reply, tuple):  # (delay_s, reply)
                    delayed.append((time.monotonic() + reply[0], identity, reply[1]))
                elif reply is not None:
                    sock.send_multipart([identity, b"", reply])
            for item in [d for d in delayed if d[0] <= time.monotonic()]:
                delayed.remove(item)
                sock.send_multipart([item[1], b"", item[2]])
                self.late_replies += 1
        sock.close(linger=0)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def daemon_handler(request):
    if request.op == "status":
        return make_reply(request.id, StatusMessage(
            seq=3, devices=[], agents=[], daemon=DaemonStatus(2.0, 99.0)).to_payload())
    if request.op == "get_skeleton":
        if request.args["agent"] != "alice":
            return make_error(request.id, ErrorCode.NOT_FOUND, "no agent")
        return make_reply(request.id, skeleton(version=3).to_payload())
    if request.op == "start_action":
        if request.args["agent"] == "slow":
            return (0.5, make_reply(request.id, {"late": True}))
        if request.args["agent"] == "silent":
            return None
        return make_reply(request.id, {"name": request.args["action"],
                                       "weight": request.args["weight"]})
    if request.op == "calibrate":
        return make_error(request.id, ErrorCode.NOT_FOUND, f"no agent {request.args['agent']!r}")
    return make_error(request.id, ErrorCode.FAILED, "not in this test")


@pytest.fixture
def daemon(ctx):
    server = FakeDaemon(ctx, daemon_handler)
    yield server
    server.stop()


def test_control_client_ops_and_errors(ctx, daemon):
    with ControlClient(daemon.endpoint, timeout=2.0, context=ctx) as client:
        status = client.status()
        assert isinstance(status, StatusMessage) and status.daemon.loop_rate_hz == 99.0
        assert client.start_action("alice", "nod", kind="nod", weight=0.4) == {
            "name": "nod", "weight": 0.4}
        with pytest.raises(ControlError) as err:
            client.calibrate("zed")
        assert err.value.code == "not_found" and "zed" in err.value.message
        assert client.get_skeleton("alice").skeleton_version == 3
        sent = len(daemon.requests)
        with pytest.raises(ControlError) as err:  # refused locally, same error as the daemon's
            client.start_action("alice", "nod", weight=2.0)
        assert err.value.code == "bad_argument" and err.value.field == "weight"
        assert len(daemon.requests) == sent
    assert [r.op for r in daemon.requests] == ["status", "start_action", "calibrate",
                                               "get_skeleton"]
    assert daemon.requests[1].args["duration"] == 0.5  # defaults filled in by the server side


def test_timeout_leaves_the_client_usable(ctx, daemon):
    with ControlClient(daemon.endpoint, timeout=0.2, context=ctx) as client:
        with pytest.raises(ControlTimeout):
            client.start_action("silent", "nod")
        with pytest.raises(ControlTimeout):
            client.start_action("slow", "nod")  # its reply comes after the timeout
        assert wait_until(lambda: daemon.late_replies == 1)  # the late reply was sent
        assert client.request("start_action", timeout=30.0, agent="alice", action="walk",
                              weight=1.0) == {"name": "walk", "weight": 1.0}
        assert client.request("status", timeout=30.0)["seq"] == 3


def test_nobody_listening_gives_timeout(ctx):
    probe = ctx.socket(zmq.ROUTER)
    port = probe.bind_to_random_port("tcp://127.0.0.1")
    probe.close(linger=0)  # a free port with nothing behind it
    with ControlClient(f"tcp://127.0.0.1:{port}", timeout=0.2, context=ctx) as client:
        start = time.monotonic()
        with pytest.raises(ControlTimeout):
            client.list_devices()
        assert time.monotonic() - start < 30.0  # a timeout, not a hang
        with pytest.raises(ControlTimeout):
            client.list_agents()


def test_subscriber_fetches_a_stale_skeleton_through_control(ctx, pub, daemon):
    with ControlClient(daemon.endpoint, timeout=2.0, context=ctx) as client, \
            Subscriber(pub.endpoint, agents=["alice"], context=ctx, control=client) as sub:
        wait_subscriptions(pub, 2)
        pub.send(posture(seq=0, version=3))
        msg = sub.recv(RECV_TIMEOUT)
        assert msg.skeleton is not None and msg.skeleton.skeleton_version == 3
        pub.send(posture(seq=1, version=3))
        assert sub.recv(RECV_TIMEOUT).skeleton.skeleton_version == 3
    assert [r.op for r in daemon.requests] == ["get_skeleton"]  # asked once, then cached


def test_malformed_reply_is_dropped_not_raised(ctx):
    def garbage(request):
        return b"\xc1 definitely not msgpack"

    server = FakeDaemon(ctx, garbage)
    try:
        # the timeout is what the client waits in vain after dropping the garbage reply:
        # long enough for a loaded machine to deliver that reply first
        with ControlClient(server.endpoint, timeout=2.0, context=ctx) as client:
            with pytest.raises(ControlTimeout):
                client.status()
            assert client.bad_replies == 1
    finally:
        server.stop()


def test_a_plain_req_client_is_served_too(ctx, daemon):
    """docs/protocol.md 6.1: REQ adds the empty delimiter, the ROUTER sees the same envelope."""
    from mocapd.protocol.control import make_request, parse_reply

    req = ctx.socket(zmq.REQ)
    req.linger = 0
    req.connect(daemon.endpoint)
    try:
        req.send(make_request("status", "req-1"))
        assert req.poll(int(RECV_TIMEOUT * 1000))
        reply = parse_reply(req.recv())
    finally:
        req.close(linger=0)
    assert reply.ok and reply.id == "req-1" and reply.result["seq"] == 3
