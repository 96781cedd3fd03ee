"""Recordings asked for over control go under the configured recordings directory only,
named, never pathed, within a cap on concurrent recordings and on disk use; each refusal
is a structured error and nothing is written outside."""

from __future__ import annotations

import os
from pathlib import Path

import msgpack
import pytest
import zmq
from support import wait_until

from mocapd.daemon.config import load_config, parse_config
from mocapd.daemon.recording_store import MIB, RecordingStore, default_recordings_dir
from mocapd.daemon.service import Service
from mocapd.protocol import ControlClient, ControlError
from mocapd.tomlsource import TomlError

DAEMON = """
[daemon]
control = "tcp://127.0.0.1:*"
publish = "tcp://127.0.0.1:*"
rate = 100.0
{extra}
"""
AGENTS = "".join(f"""
[[agents]]
name = "{name}"
[[agents.actions]]
kind = "nod"
name = "nod"
start = true
""" for name in ("alice", "bob", "carol"))


def test_the_recordings_keys_and_their_defaults(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    d = parse_config(DAEMON.format(extra="") + AGENTS).daemon
    assert d.recordings_dir == tmp_path / "data" / "mocapd" / "recordings"
    assert d.recordings_dir == default_recordings_dir()
    assert (d.max_recordings, d.recordings_max_mb) == (4, 10240)
    path = tmp_path / "rig.toml"
    path.write_text(DAEMON.format(extra='recordings_dir = "takes"\nmax_recordings = 9\n'
                                        "recordings_max_mb = 5") + AGENTS)
    d = load_config(path).daemon
    assert d.recordings_dir == tmp_path.resolve() / "takes"  # relative to the config file
    assert (d.max_recordings, d.recordings_max_mb) == (9, 5)


@pytest.mark.parametrize("extra, key", [
    ("max_recordings = 0", "daemon.max_recordings"),
    ("max_recordings = 2.5", "daemon.max_recordings"),
    ("recordings_max_mb = 0", "daemon.recordings_max_mb"),
    ('recordings_dir = ""', "daemon.recordings_dir"),
])
def test_bad_recordings_keys_are_located_errors(extra, key):
    with pytest.raises(TomlError) as info:
        parse_config(DAEMON.format(extra=extra) + AGENTS)
    assert info.value.key == key


@pytest.fixture
def rig(tmp_path):
    extra = f'recordings_dir = "{tmp_path / "recordings"}"\nmax_recordings = 2\n' \
            "recordings_max_mb = 1"
    service = Service(parse_config(DAEMON.format(extra=extra) + AGENTS)).start()
    client = ControlClient(service.endpoints["control"], timeout=30.0)
    yield service, client, tmp_path
    client.close()
    service.stop()


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("name", ["../../etc/x", "~/x.postures", "/tmp/x.postures",
                                  "sub/x.postures", "..", ".x"])
def test_paths_are_refused_and_nothing_is_written(rig, name, monkeypatch):
    service, _, tmp = rig
    monkeypatch.chdir(tmp)
    before = _files(tmp)
    # past the client's own check, as any client could send it
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.linger = 0
    sock.connect(service.endpoints["control"])
    try:
        sock.send_multipart([b"", msgpack.packb({"op": "start_recording", "id": 1,
                                                 "agent": "alice", "path": name})])
        assert sock.poll(30000)
        reply = msgpack.unpackb(sock.recv_multipart()[1], raw=False)
    finally:
        sock.close()
    assert reply["ok"] is False
    assert reply["error"]["code"] == "bad_argument" and reply["error"]["field"] == "path"
    assert _files(tmp) == before


def test_recordings_go_in_the_directory_within_the_concurrent_cap(rig):
    service, client, tmp = rig
    directory = tmp / "recordings"
    first = client.start_recording("a.postures", agent="alice")
    assert first["path"] == str(directory / "a.postures") and first["name"] == "a.postures"
    assert (directory.stat().st_mode & 0o777) == 0o700
    client.start_recording("b.postures", agent="bob")
    with pytest.raises(ControlError) as info:
        client.start_recording("c.postures", agent="carol")
    assert info.value.code == "limit" and "max_recordings = 2" in info.value.message
    assert not (directory / "c.postures").exists()
    with pytest.raises(ControlError) as info:
        client.start_recording("a.postures", agent="alice")
    assert info.value.code == "conflict"
    assert client.stop_recording(agent="bob", path="b.postures")["name"] == "b.postures"
    client.start_recording("c.postures", agent="carol")  # a slot is free again
    counters = client.status()
    assert counters is not None
    refused = service.call(lambda: service.loop.recording_store.counters())
    assert refused["refused_concurrent"] == 1
    with pytest.raises(ControlError) as info:
        client.stop_recording(agent="alice", path="../a.postures")
    assert info.value.code == "bad_argument"
    client.stop_recording(agent="alice")
    client.stop_recording(agent="carol")
    with pytest.raises(ControlError) as info:
        client.start_recording("a.postures", agent="alice")
    assert info.value.code == "failed" and "exists" in info.value.message


def test_a_full_directory_refuses_new_recordings(rig):
    _, client, tmp = rig
    directory = tmp / "recordings"
    directory.mkdir()
    (directory / "old.postures").write_bytes(b"\0" * MIB)  # the cap is 1 MiB
    with pytest.raises(ControlError) as info:
        client.start_recording("new.postures", agent="alice")
    assert info.value.code == "limit" and "recordings_max_mb" in info.value.message
    assert not (directory / "new.postures").exists()
    os.remove(directory / "old.postures")
    client.start_recording("new.postures", agent="alice")
    client.stop_recording(agent="alice")


def test_a_recording_that_outgrows_the_cap_is_stopped(rig):
    service, client, tmp = rig
    directory = tmp / "recordings"
    client.start_recording("grows.postures", agent="alice")
    # the directory outgrows its cap while the recording runs (another file grows)
    (directory / "filler").write_bytes(b"\0" * (MIB + 1))
    assert wait_until(lambda: service.call(
        lambda: service.loop.recording_store.stopped_at_cap) == 1, 30.0)
    assert service.call(lambda: service.loop.publisher.recordings.get("alice")) == []
    with pytest.raises(ControlError) as info:
        client.stop_recording(agent="alice")
    assert info.value.code == "not_found"
    assert (directory / "grows.postures").stat().st_size > 0


def test_recording_files_are_private_whatever_the_umask(rig):
    """A recording in an existing, readable folder is still the daemon user's only."""
    _, client, tmp = rig
    directory = tmp / "recordings"
    directory.mkdir(mode=0o755)
    old = os.umask(0o000)
    try:
        client.start_recording("open.postures", agent="alice")
    finally:
        os.umask(old)
    client.stop_recording(agent="alice")
    assert ((directory / "open.postures").stat().st_mode & 0o777) == 0o600


def test_recording_files_are_created_private(rig, monkeypatch):
    """Private from their creation, not only once made so: with the later chmod switched
    off and umask 000, the new file still has no group or other permissions, and the
    daemon's umask is as it was."""
    _, client, tmp = rig
    directory = tmp / "recordings"
    directory.mkdir(mode=0o755)
    monkeypatch.setattr(RecordingStore, "make_private", staticmethod(lambda path: None))
    old = os.umask(0o000)
    try:
        client.start_recording("created.postures", agent="alice")
        assert os.umask(0o000) == 0o000
    finally:
        os.umask(old)
    client.stop_recording(agent="alice")
    assert ((directory / "created.postures").stat().st_mode & 0o777) == 0o600


def test_a_recordings_dir_anyone_may_write_in_is_refused(rig, tmp_path):
    """As key folders are: located by ``--check`` (when the folder exists), and a
    structured ``failed`` at ``start_recording`` (when it became so later), nothing
    written."""
    open_dir = tmp_path / "open"
    open_dir.mkdir()
    open_dir.chmod(0o777)
    path = tmp_path / "rig.toml"
    path.write_text(DAEMON.format(extra=f'recordings_dir = "{open_dir}"') + AGENTS)
    with pytest.raises(TomlError) as info:
        load_config(path)
    assert info.value.key == "daemon.recordings_dir"
    assert "writable by everyone" in str(info.value)
    open_dir.chmod(0o1777)                     # sticky or not: anyone may plant names
    with pytest.raises(TomlError):
        load_config(path)

    _, client, tmp = rig
    directory = tmp / "recordings"
    directory.mkdir(mode=0o700)
    directory.chmod(0o777)
    with pytest.raises(ControlError) as err:
        client.start_recording("late.postures", agent="alice")
    assert err.value.code == "failed" and "writable by everyone" in err.value.message
    assert list(directory.iterdir()) == []
    directory.chmod(0o700)
    client.start_recording("late.postures", agent="alice")
    client.stop_recording(agent="alice")
