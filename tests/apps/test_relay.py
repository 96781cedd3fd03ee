"""``mocapd relay`` / ``mocapd.apps.relay.Relay``: two publishers fanned out to subscribers
through one XSUB/XPUB relay on loopback; subscriptions reach the publishers (late joiners
get the skeleton), filters hold, shutdown is clean."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zmq

from mocapd.apps.relay import Relay
from mocapd.cli.main import main
from mocapd.models.humanoid import build_humanoid
from mocapd.protocol import SkeletonMessage, Subscriber, encode, topics
from mocapd.protocol.schema import PostureMessage

SKELETON = build_humanoid()


class MiniDaemon:
    """An XPUB publishing postures of one agent every 10 ms, republishing its skeleton to
    every matching subscription (as the daemon does), recording the subscriptions."""

    def __init__(self, agent: str) -> None:
        self.agent = agent
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.XPUB)
        self.socket.setsockopt(zmq.XPUB_VERBOSE, 1)
        self.socket.linger = 0
        self.socket.bind("tcp://127.0.0.1:0")
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.subscriptions: list[bytes] = []
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        skeleton = SkeletonMessage.from_skeleton(SKELETON, self.agent)
        seq = 0
        next_posture = time.monotonic()
        while not self._stop.is_set():
            timeout = max(0.0, next_posture - time.monotonic())
            if self.socket.poll(int(timeout * 1000)):
                event = topics.parse_subscription(self.socket.recv())
                if event and event[0]:
                    self.subscriptions.append(event[1])
                    if topics.matching_names(event[1], "skeleton", [self.agent]):
                        skeleton.seq += 1
                        self.socket.send(encode(skeleton))
                continue
            next_posture += 0.01
            seq += 1
            self.socket.send(encode(PostureMessage(
                agent=self.agent, seq=seq, skeleton_version=SKELETON.version,
                dof=SKELETON.rest_dof.astype(np.float32), gm_position=np.zeros(3, np.float32),
                gm_quaternion=np.array([1, 0, 0, 0], np.float32))))
            self.sent += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.socket.close(linger=0)
        self.context.term()


@pytest.fixture
def daemons():
    pair = [MiniDaemon("alice"), MiniDaemon("bob")]
    yield pair
    for d in pair:
        d.close()


def _collect(sub: Subscriber, done, timeout: float = 60.0) -> dict[str, list]:
    """Messages by topic until ``done(them)`` (the deadline is for a loaded machine)."""
    out: dict[str, list] = {}
    deadline = time.monotonic() + timeout
    while not done(out):
        assert time.monotonic() < deadline, {k: len(v) for k, v in out.items()}
        message = sub.recv(timeout=0.1)
        if message is not None:
            out.setdefault(message.topic, []).append(message)
    return out


def _during(sub: Subscriber, seconds: float) -> dict[str, list]:
    """Messages by topic received during ``seconds`` (for what must not come)."""
    out: dict[str, list] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        message = sub.recv(timeout=0.1)
        if message is not None:
            out.setdefault(message.topic, []).append(message)
    return out


def _has(*topics: str, postures: int = 1):
    """A ``done`` for :func:`_collect`: each topic seen (postures ``postures`` times)."""
    return lambda out: all(len(out.get(t, ())) >= (postures if t.startswith("posture")
                                                    else 1) for t in topics)


def test_relay_forwards_two_publishers_to_subscribers(daemons):
    with Relay([d.endpoint for d in daemons], "tcp://127.0.0.1:0").start() as relay:
        with Subscriber(relay.endpoint) as everyone, \
                Subscriber(relay.endpoint, agents=["bob"]) as only_bob:
            got = _collect(everyone, _has("posture.alice", "posture.bob", "skeleton.alice",
                                          "skeleton.bob", postures=21))
            bob = _collect(only_bob, _has("posture.bob", "skeleton.bob"))
        assert len(got["posture.alice"]) > 20 and len(got["posture.bob"]) > 20
        # Each subscriber got each skeleton through the relay (its subscription went up).
        assert got["skeleton.alice"] and got["skeleton.bob"]
        assert everyone.skeleton("alice").n_dof == 128
        assert everyone.gaps["posture.alice"] == 0 and everyone.gaps["posture.bob"] == 0
        assert set(bob) == {"posture.bob", "skeleton.bob"}
        assert b"skeleton.bob\0" in daemons[0].subscriptions  # every filter goes upstream
        assert relay.running
        assert relay.stats.messages > 0 and relay.stats.subscriptions >= 4
    assert not relay.running
    assert relay.stats.messages > 0  # the last counters stay readable


def test_late_joiner_behind_the_relay_gets_the_skeleton(daemons):
    with Relay([daemons[0].endpoint], "tcp://127.0.0.1:0").start() as relay, \
            Subscriber(relay.endpoint, agents=["alice"]) as first:
        assert _collect(first, _has("skeleton.alice"))
        # Same filter again: only XPUB_VERBOSE passes it up, so the daemon resends.
        with Subscriber(relay.endpoint, agents=["alice"]) as late:
            assert _collect(late, _has("skeleton.alice"))


def test_relay_refuses_off_loopback_without_keys_and_needs_upstream():
    with pytest.raises(ValueError, match="CURVE"):
        Relay(["tcp://127.0.0.1:7701"], "tcp://*:7801")
    with pytest.raises(ValueError, match="upstream"):
        Relay([], "tcp://127.0.0.1:0")


def _relay_cli(daemons, seconds: float) -> tuple[int, dict[str, list]]:
    """``mocapd relay --seconds seconds`` on the two daemons in a thread, a subscriber on
    its XPUB until it had a posture of each or the relay stopped: (exit code, what the
    subscriber got)."""
    with zmq.Context() as context, context.socket(zmq.PUB) as probe:
        port = probe.bind_to_random_port("tcp://127.0.0.1")
    endpoint = f"tcp://127.0.0.1:{port}"
    result: dict[str, int] = {}
    thread = threading.Thread(target=lambda: result.setdefault("rc", main(
        ["relay", "--xsub", f"{daemons[0].endpoint},{daemons[1].endpoint}", "--xpub",
         endpoint, "--seconds", f"{seconds:g}"])))
    thread.start()
    got: dict[str, list] = {}
    try:
        with Subscriber(endpoint) as sub:  # connects whenever the relay binds
            both = _has("posture.alice", "posture.bob")
            deadline = time.monotonic() + seconds + 60.0  # for a loaded machine
            while not both(got) and thread.is_alive():
                assert time.monotonic() < deadline, {k: len(v) for k, v in got.items()}
                message = sub.recv(timeout=0.1)
                if message is not None:
                    got.setdefault(message.topic, []).append(message)
    finally:
        thread.join(60.0)
    return result["rc"], got


def test_relay_cli_runs_and_stops(daemons, capsys):
    # 2 s suffice on a quiet machine; where a loaded one had the relay stop before the
    # subscriber saw both agents, again for 8 s
    for seconds in (2.0, 8.0):
        rc, got = _relay_cli(daemons, seconds)
        assert rc == 0
        err = capsys.readouterr().err
        assert "mocapd relay: forwarded" in err
        if got.get("posture.alice") and got.get("posture.bob"):
            break
    assert got.get("posture.alice") and got.get("posture.bob")


def test_relay_cli_usage_errors(capsys):
    assert main(["relay", "--xsub", "tcp://127.0.0.1:7701", "--xpub", "tcp://*:7801"]) == 2
    assert "CURVE" in capsys.readouterr().err
    assert main(["relay", "--xsub", ",", "--xpub", "tcp://127.0.0.1:0"]) == 2
    with pytest.raises(SystemExit) as exit_:  # refused by the parser's endpoint type
        main(["relay", "--xsub", "tcp://127.0.0.1:7701", "--xpub", "bogus"])
    assert exit_.value.code == 2
    assert "'bogus' is not a ZeroMQ endpoint" in capsys.readouterr().err


def test_curve_relay_serves_only_authorised_clients(daemons, tmp_path):
    from mocapd.protocol.security import (
        AUTHORIZED_DIR,
        load_client_keys,
        load_server_keys,
        make_keys,
    )

    make_keys(tmp_path / "keys")
    stranger = make_keys(tmp_path / "stranger")  # a pair the relay does not know
    relay = Relay([daemons[0].endpoint], "tcp://127.0.0.1:0",
                  server_keys=load_server_keys(tmp_path / "keys"),
                  authorized_dir=str(tmp_path / "keys" / AUTHORIZED_DIR)).start()
    try:
        with Subscriber(relay.endpoint, agents=["alice"], curve=tmp_path / "keys") as ok, \
                Subscriber(relay.endpoint, agents=["alice"]) as plain, \
                Subscriber(relay.endpoint, agents=["alice"], curve=load_client_keys(
                    stranger.directory, tmp_path / "keys" / "server.key")) as unknown:
            assert _collect(ok, _has("posture.alice"))
            assert _during(plain, 0.2) == {}
            assert _during(unknown, 0.2) == {}
    finally:
        relay.stop()
