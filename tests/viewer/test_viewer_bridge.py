"""The viewer's bridge without a browser: a WebSocket client through aiohttp gets the
cached skeletons first, then the postures, the same bytes as a direct subscriber of the
daemon; a client that reads nothing does not stall another; bad frames go nowhere; a
posture of an unknown skeleton version makes the bridge ask the daemon again."""

from __future__ import annotations

import asyncio
import socket
import textwrap

import pytest
import zmq
from support import wait_until
from viewer_harness import FakeDaemon, WsReader, posture_frame, split, until

from mocapd.daemon.config import parse_config
from mocapd.daemon.service import Service
from mocapd.protocol import decode
from mocapd.viewer.server import ViewerServer, parse_http


def _ws_url(server: ViewerServer) -> str:
    return server.url.replace("http://", "ws://") + "ws"


@pytest.fixture(scope="module")
def daemon():
    """The real daemon: a humanoid breathing and a box, no device."""
    config = parse_config(textwrap.dedent("""
        [daemon]
        control = "tcp://127.0.0.1:*"
        publish = "tcp://127.0.0.1:*"
        rate = 50.0
        status_interval = 0.2

        [[agents]]
        name = "alice"
        [[agents.actions]]
        kind = "breathing"
        name = "breath"
        start = true
        mode = "added"

        [[agents]]
        name = "crate"
        [agents.skeleton]
        type = "object"
        object = "box"
        """))
    with Service(config) as service:
        yield service


def test_a_late_browser_gets_the_skeletons_then_the_daemons_frames_unchanged(daemon):
    endpoint = daemon.endpoints["publish"]
    direct: dict[tuple[str, int], bytes] = {}
    context = zmq.Context()
    sub = context.socket(zmq.SUB)
    sub.linger = 0
    sub.rcvhwm = 1_000_000
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(endpoint)

    def drain() -> None:
        while sub.poll(0):
            frame = sub.recv()
            topic, _ = split(frame)
            direct[(topic, decode(frame).message.seq)] = frame

    def direct_has_skeletons() -> bool:
        drain()
        return {t for t, _ in direct} >= {"skeleton.alice", "skeleton.crate"}

    # The direct subscriber joins first, so it sees every frame the bridge will get.
    assert wait_until(direct_has_skeletons, 30.0)
    with ViewerServer(endpoint, port=0) as server:
        assert wait_until(lambda: server.call(lambda: sorted(server.bridge.skeletons))
                          == ["alice", "crate"], 30.0)

        async def browse() -> WsReader:
            async with WsReader(_ws_url(server)) as reader:
                def enough() -> bool:
                    postures = [split(f)[0] for f in reader.of_kind("posture")]
                    return (postures.count("posture.alice") >= 20
                            and postures.count("posture.crate") >= 20
                            and len(reader.of_kind("status")) >= 2)
                assert await until(enough, 30.0), [split(f)[0] for f in reader.frames[:10]]
                return reader

        reader = asyncio.run(browse())
    assert reader.texts and '"type": "hello"' in reader.texts[0]
    # The cached skeletons first, before any posture (the browser joined late).
    first = [split(f)[0] for f in reader.frames[:2]]
    assert sorted(first) == ["skeleton.alice", "skeleton.crate"]
    assert wait_until(lambda: (drain(), len(direct))[1] > 0 and all(
        (split(f)[0], decode(f).message.seq) in direct for f in reader.frames), 10.0)
    sub.close(linger=0)
    context.term()
    for frame in reader.frames:  # unchanged bytes
        assert frame == direct[(split(frame)[0], decode(frame).message.seq)]
    for agent in ("alice", "crate"):
        seqs = [decode(f).message.seq for f in reader.of_kind("posture")
                if split(f)[0] == f"posture.{agent}"]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def _slow_client(url: str) -> socket.socket:
    """A WebSocket client that completes the handshake and then never reads."""
    host, port = parse_http(url.split("//", 1)[1].split("/", 1)[0])
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect((host, port))
    s.sendall((f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
               "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
               "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    reply = b""
    while b"\r\n\r\n" not in reply:
        reply += s.recv(1)
    assert reply.startswith(b"HTTP/1.1 101"), reply
    return s


def test_a_browser_that_reads_nothing_stalls_neither_the_bridge_nor_another():
    daemon = FakeDaemon(period=0.001, max_seconds=120.0, with_joints=True, record=False)
    slow = None
    try:
        with ViewerServer(daemon.endpoint, port=0) as server:
            assert wait_until(lambda: server.call(lambda: "alice" in server.bridge.skeletons),
                              30.0)
            slow = _slow_client(server.url)
            assert wait_until(lambda: server.call(lambda: len(server.bridge.clients)) == 1)
            slow_box = server.call(lambda: server.bridge.clients[0])

            async def browse() -> tuple[int, int]:
                async with WsReader(_ws_url(server)) as fast:
                    # The slow one's buffers are full: its outbox only replaces frames.
                    assert await until(lambda: slow_box.superseded >= 300, 60.0), \
                        slow_box.superseded
                    got = len(fast.of_kind("posture"))
                    assert await until(lambda: len(fast.of_kind("posture")) >= got + 300,
                                       60.0)
                    seqs = [decode(f).message.seq for f in fast.of_kind("posture")]
                    assert seqs == sorted(seqs)
                    return got, len(fast.of_kind("posture"))

            before, after = asyncio.run(browse())
            assert after >= before + 300
            # What waits for the slow browser is one frame per topic, not a backlog.
            assert server.call(lambda: len(slow_box)) <= 3
    finally:
        if slow is not None:
            slow.close()
        daemon.close()


def test_bad_frames_are_counted_and_go_to_no_browser():
    daemon = FakeDaemon(period=0.02)
    try:
        with ViewerServer(daemon.endpoint, port=0) as server:
            assert wait_until(lambda: server.call(lambda: "alice" in server.bridge.skeletons),
                              30.0)

            async def browse() -> WsReader:
                async with WsReader(_ws_url(server)) as reader:
                    alice = posture_frame("alice", 1, daemon.skeleton.n_dof)
                    daemon.extra += [b"posture.alice\0\xc1 not msgpack",
                                     b"posture.no.such\0" + split(alice)[1],
                                     b"posture.bob\0" + split(alice)[1]]
                    assert await until(lambda: sum(server.bridge.errors.values()) >= 3, 20.0)
                    n = len(reader.frames)
                    assert await until(lambda: len(reader.frames) >= n + 5, 20.0)
                    return reader

            reader = asyncio.run(browse())
            errors = server.call(lambda: dict(server.bridge.errors))
    finally:
        daemon.close()
    assert errors.get("topic") == 1 and errors.get("payload") == 1 and errors.get("agent") == 1
    for frame in reader.frames:
        decode(frame)  # every frame the browser got is valid
        assert not split(frame)[0].endswith("bob")


def test_a_posture_of_another_skeleton_version_makes_the_bridge_ask_again():
    daemon = FakeDaemon(period=0.02)
    try:
        with ViewerServer(daemon.endpoint, port=0) as server:
            def cached_version() -> int | None:
                entry = server.call(lambda: server.bridge.skeletons.get("alice"))
                return None if entry is None else entry[0]

            assert wait_until(lambda: cached_version() == daemon.skeleton_version, 30.0)
            asked = len(daemon.subscriptions)
            # The skeleton changes and its message is lost: only the postures tell.
            daemon.skeleton_version += 1
            daemon.posture_version = daemon.skeleton_version
            assert wait_until(lambda: cached_version() == daemon.skeleton_version, 30.0)
            assert b"skeleton.alice\0" in daemon.subscriptions[asked:]
            assert server.call(lambda: server.bridge.skeleton_asks["alice"]) >= 1
    finally:
        daemon.close()


def test_a_page_of_another_site_is_refused_the_stream():
    daemon = FakeDaemon(period=0.05)
    try:
        with ViewerServer(daemon.endpoint, port=0) as server:
            async def connect(origin: str) -> int | None:
                try:
                    async with WsReader(_ws_url(server), {"Origin": origin}) as reader:
                        assert await until(lambda: reader.texts, 10.0)
                        return 101
                except Exception as exc:  # aiohttp's handshake error carries the status
                    return getattr(exc, "status", None)

            assert asyncio.run(connect("http://evil.example")) == 403
            assert asyncio.run(connect(server.url.rstrip("/"))) == 101
            assert server.call(lambda: server.refused) == 1
    finally:
        daemon.close()


def test_http_addresses():
    assert parse_http("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_http("8081") == ("127.0.0.1", 8081)
    assert parse_http(":0") == ("127.0.0.1", 0)
    assert parse_http("[::1]:9000") == ("::1", 9000)
    assert parse_http("0.0.0.0:8080") == ("0.0.0.0", 8080)
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_http("localhost:http")
