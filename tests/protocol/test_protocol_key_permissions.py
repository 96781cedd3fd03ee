"""Key files, the authorised client keys included, are private whatever the umask, and a
key folder anyone may write in is refused (by ``mocapd keys`` and by the daemon's
authenticator)."""

from __future__ import annotations

import os
import stat

import pytest
import zmq

from mocapd.cli.main import main
from mocapd.protocol.security import (
    AUTHORIZED_DIR,
    KeyFileError,
    make_keys,
    start_authenticator,
)


@pytest.fixture
def open_umask():
    old = os.umask(0o000)
    try:
        yield
    finally:
        os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_keys_are_private_with_umask_000(tmp_path, open_umask):
    paths = make_keys(tmp_path / "new" / "keys")
    assert _mode(paths.directory) == 0o700 and _mode(paths.authorized_dir) == 0o700
    assert _mode(paths.server_secret) == 0o600 and _mode(paths.client_secret) == 0o600
    authorised = paths.authorized_dir / "client.key"
    assert _mode(authorised) == 0o600
    assert authorised.read_bytes() == paths.client_public.read_bytes()
    # public certificates stay readable, never writable by others
    assert _mode(paths.server_public) == 0o644
    # again with --force: still private
    make_keys(paths.directory, force=True)
    assert _mode(authorised) == 0o600 and _mode(paths.authorized_dir) == 0o700


def test_the_keys_command_with_umask_000(tmp_path, open_umask, capsys):
    assert main(["keys", "--dir", str(tmp_path / "k")]) == 0
    assert _mode(tmp_path / "k" / AUTHORIZED_DIR / "client.key") == 0o600
    assert "0700" in capsys.readouterr().out


@pytest.mark.parametrize("which", ["directory", "authorized"])
def test_a_world_writable_key_folder_is_refused(tmp_path, open_umask, capsys, which):
    directory = tmp_path / "keys"
    directory.mkdir(mode=0o700)
    target = directory
    if which == "authorized":
        target = directory / AUTHORIZED_DIR
        target.mkdir(mode=0o700)
    os.chmod(target, 0o777)
    with pytest.raises(KeyFileError, match="writable by everyone"):
        make_keys(directory)
    assert not (directory / "server.key_secret").exists()  # nothing written
    assert main(["keys", "--dir", str(directory)]) == 1
    err = capsys.readouterr().err
    assert "writable by everyone" in err and "chmod 700" in err
    os.chmod(target, 0o700)
    make_keys(directory)  # fixed by its owner: accepted


def test_the_daemon_refuses_an_authorised_folder_anyone_may_write(tmp_path):
    paths = make_keys(tmp_path / "keys")
    ctx = zmq.Context()
    try:
        os.chmod(paths.authorized_dir, 0o777)
        with pytest.raises(KeyFileError, match="writable by everyone"):
            start_authenticator(ctx, paths.authorized_dir)
        os.chmod(paths.authorized_dir, 0o700)
        os.chmod(paths.authorized_dir / "client.key", 0o666)
        with pytest.raises(KeyFileError, match=r"client\.key is writable by everyone"):
            start_authenticator(ctx, paths.authorized_dir)
        os.chmod(paths.authorized_dir / "client.key", 0o600)
        start_authenticator(ctx, paths.authorized_dir).stop()
    finally:
        ctx.term()
