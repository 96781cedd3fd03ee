"""CURVE: ``mocapd keys`` files, a CURVE control server and PUB socket, refused strangers."""

from __future__ import annotations

import os
import stat
import threading

import numpy as np
import pytest
import zmq
import zmq.auth

from mocapd.cli.main import main
from mocapd.protocol import codec
from mocapd.protocol.control import make_reply, parse_request
from mocapd.protocol.control_client import ControlClient, ControlTimeout
from mocapd.protocol.schema import PostureMessage, Stamps
from mocapd.protocol.security import (
    KeyFileError,
    check_bind,
    configure_server,
    is_loopback_endpoint,
    load_client_keys,
    load_server_keys,
    make_keys,
    start_authenticator,
)
from mocapd.protocol.subscriber import Subscriber


@pytest.fixture
def ctx():
    context = zmq.Context()
    yield context
    context.destroy(linger=0)


@pytest.fixture
def keydir(tmp_path, capsys):
    assert main(["keys", "--dir", str(tmp_path / "keys")]) == 0
    out = capsys.readouterr().out
    assert str(tmp_path / "keys" / "server.key_secret") in out
    return tmp_path / "keys"


class CurveServer:
    """A CURVE ROUTER answering every request with ``{"pong": op}``, ZAP-restricted to keydir."""

    def __init__(self, ctx: zmq.Context, keydir) -> None:
        self.auth = start_authenticator(ctx, keydir / "authorized_clients")
        self.sock = ctx.socket(zmq.ROUTER)
        self.sock.linger = 0
        configure_server(self.sock, load_server_keys(keydir))
        self.endpoint = f"tcp://127.0.0.1:{self.sock.bind_to_random_port('tcp://127.0.0.1')}"
        self.answered = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.sock.poll(50):
                identity, _, frame = self.sock.recv_multipart()
                request = parse_request(frame)
                self.answered += 1
                reply = make_reply(request.id, {"pong": request.op})
                self.sock.send_multipart([identity, b"", reply])

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.sock.close(linger=0)
        self.auth.stop()


@pytest.fixture
def server(ctx, keydir):
    srv = CurveServer(ctx, keydir)
    yield srv
    srv.stop()


def test_keys_command_writes_certificates(keydir):
    for name in ("server", "client"):
        secret = keydir / f"{name}.key_secret"
        assert stat.S_IMODE(os.stat(secret).st_mode) == 0o600
        public, secret_key = zmq.auth.load_certificate(secret)  # ZeroMQ's own reader
        assert len(public) == 40 and len(secret_key) == 40
        assert zmq.auth.load_certificate(keydir / f"{name}.key") == (public, None)
    assert (keydir / "authorized_clients" / "client.key").read_bytes() == (
        keydir / "client.key").read_bytes()
    # Never overwrites silently.
    assert main(["keys", "--dir", str(keydir)]) == 1
    assert main(["keys", "--dir", str(keydir), "--force"]) == 0


def test_client_with_the_keys_talks_to_a_curve_server(ctx, keydir, server):
    with ControlClient(server.endpoint, timeout=2.0, curve=keydir, context=ctx) as client:
        assert client.request("list_devices") == {"pong": "list_devices"}
        assert client.request("status") == {"pong": "status"}
    assert server.answered == 2


def test_clients_without_the_right_keys_get_nothing_through(ctx, keydir, server, tmp_path):
    others = make_keys(tmp_path / "others")
    plain = ControlClient(server.endpoint, timeout=0.3, context=ctx)
    # Knows the server's key, but its own key is not authorised.
    stranger = ControlClient(server.endpoint, timeout=0.3, context=ctx,
                             curve=load_client_keys(others.directory, keydir / "server.key"))
    # Authorised key pair, but trusts another server key (a man in the middle would).
    fooled = ControlClient(server.endpoint, timeout=0.3, context=ctx,
                           curve=load_client_keys(keydir, others.server_public))
    try:
        for client in (plain, stranger, fooled):
            with pytest.raises(ControlTimeout):
                client.request("status")
    finally:
        for client in (plain, stranger, fooled):
            client.close()
    assert server.answered == 0


def test_curve_pub_sub(ctx, keydir):
    pub = ctx.socket(zmq.XPUB)
    pub.linger = 0
    configure_server(pub, load_server_keys(keydir))
    endpoint = f"tcp://127.0.0.1:{pub.bind_to_random_port('tcp://127.0.0.1')}"
    try:
        with Subscriber(endpoint, agents=["alice"], topics=["posture"], curve=keydir,
                        context=ctx) as sub:
            assert pub.poll(2000) and pub.recv() == b"\x01posture.alice\0"
            pub.send(codec.encode(PostureMessage(
                agent="alice", seq=1, skeleton_version=0, dof=np.zeros(3),
                gm_position=np.zeros(3), gm_quaternion=np.array([1.0, 0, 0, 0]),
                stamps=Stamps())))
            msg = sub.recv(2.0)
        assert msg is not None and msg.seq == 1
    finally:
        pub.close(linger=0)


def test_bind_rule_and_key_errors(keydir, tmp_path):
    assert is_loopback_endpoint("tcp://127.0.0.1:7700")
    assert is_loopback_endpoint("tcp://[::1]:7700") and is_loopback_endpoint("ipc:///tmp/x")
    assert not is_loopback_endpoint("tcp://*:7700")
    assert not is_loopback_endpoint("tcp://192.168.1.5:7700")
    check_bind("tcp://127.0.0.1:7700", None)
    with pytest.raises(ValueError, match="CURVE"):
        check_bind("tcp://0.0.0.0:7700", None)
    check_bind("tcp://0.0.0.0:7700", load_server_keys(keydir))

    with pytest.raises(KeyFileError, match="missing"):
        load_server_keys(tmp_path / "missing")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "server.key_secret").write_text('curve\n    public-key = "short"\n'
                                               '    secret-key = "short"\n')
    with pytest.raises(KeyFileError, match="40-character"):
        load_server_keys(broken)
    public_only = tmp_path / "public_only"
    public_only.mkdir()
    (public_only / "server.key_secret").write_bytes((keydir / "server.key").read_bytes())
    with pytest.raises(KeyFileError, match="no secret-key"):
        load_server_keys(public_only)
    keys = load_client_keys(keydir)
    assert keys.secret.decode() not in repr(keys)  # secrets stay out of logs
