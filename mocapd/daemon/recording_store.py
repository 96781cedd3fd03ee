"""Where recordings asked for over the control socket go, and how many and how much.

A client names a recording; it never gives a path. :class:`RecordingStore` turns the name
into a file of the configured recordings directory (``[daemon] recordings_dir``) and
refuses, each with a structured control error: a name that is not a plain file name
(``bad_argument``: separators, ``..``, ``~``, an absolute path; checked by
``mocapd.protocol.control.arg_recording_name`` and here again), one more recording
than ``max_recordings`` at once, or a start while the directory already holds
``recordings_max_mb`` (both ``limit``). A recording that makes the directory outgrow the
cap while it runs is stopped by the control server's watch (checked every
:data:`WATCH_INTERVAL_S`).

Permissions follow the rule of the key files (``mocapd.protocol.security``): the
directory is made 0700; a directory anyone may write in is refused (``mocapd run
--check`` when it exists, and every ``start_recording``: ``failed``), since anyone could
plant, replace or delete recordings there; each recording file is created 0600 whatever
the umask (:func:`private_files`) and made so again once written (:meth:`RecordingStore.
make_private`).
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from pathlib import Path

from mocapd.protocol.control import ControlError, ErrorCode, arg_recording_name

log = logging.getLogger(__name__)

#: seconds between two checks of the recordings directory's size while recordings run
WATCH_INTERVAL_S = 1.0
MIB = 1024 * 1024


def default_recordings_dir() -> Path:
    """``$XDG_DATA_HOME/mocapd/recordings`` (``~/.local/share/mocapd/recordings``)."""
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local",
                                                           "share")
    return Path(base) / "mocapd" / "recordings"


def directory_problem(directory: Path) -> str | None:
    """Why ``directory`` may not hold recordings (anyone may write in it), or None (also
    when it does not exist yet: it is made 0700 at the first recording)."""
    try:
        mode = directory.stat().st_mode & 0o777
    except OSError:
        return None
    if mode & 0o002:
        return (f"{directory} is writable by everyone (mode {mode:03o}): anyone could plant, "
                f"replace or delete recordings there; make it private (chmod 700 {directory})"
                " or choose another [daemon] recordings_dir")
    return None


@contextlib.contextmanager
def private_files() -> Iterator[None]:
    """Files created inside the block get no group or other permissions whatever the
    umask (the umask is 077 for the block: process-wide, so keep the block to the
    ``open`` of a recording file; other threads' files made meanwhile are only made
    more private)."""
    old = os.umask(0o077)
    try:
        yield
    finally:
        os.umask(old)


class RecordingStore:
    """The recordings directory and its caps (one per daemon, used by the loop thread)."""

    def __init__(self, directory: Path, max_recordings: int, max_mb: int) -> None:
        self.directory = Path(directory)
        self.max_recordings = max_recordings
        self.max_bytes = max_mb * MIB
        #: refusals by reason (``concurrent``, ``disk``), and recordings stopped at the cap
        self.refused: dict[str, int] = {"concurrent": 0, "disk": 0}
        self.stopped_at_cap = 0

    def path_for(self, name: str) -> Path:
        """The file for recording ``name`` (ControlError ``bad_argument`` for a non-name)."""
        arg_recording_name("path", name)
        path = self.directory / name
        if path.parent != self.directory or path.name != name:  # defence in depth
            raise ControlError(ErrorCode.BAD_ARGUMENT, f"path: {name!r} is not a file name",
                               field="path")
        return path

    def prepare(self, name: str, active: int) -> Path:
        """The file for a new recording ``name`` with ``active`` recordings running: the
        caps checked, the directory made (mode 0700) if needed and refused (``failed``)
        when anyone may write in it; the caller creates the recording file inside
        :func:`private_files` and calls :meth:`make_private` once it exists."""
        path = self.path_for(name)
        if active >= self.max_recordings:
            self.refused["concurrent"] += 1
            raise ControlError(ErrorCode.LIMIT, f"{active} recordings run already, the most "
                               f"at once ([daemon] max_recordings = {self.max_recordings})")
        used = self.disk_use()
        if used >= self.max_bytes:
            self.refused["disk"] += 1
            raise ControlError(ErrorCode.LIMIT, f"{self.directory} holds {used / MIB:.1f} MiB "
                               f"of recordings, the cap is {self.max_bytes // MIB} MiB "
                               "([daemon] recordings_max_mb): delete some first")
        try:
            self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        except OSError as exc:
            raise ControlError(ErrorCode.FAILED, f"cannot make the recordings directory "
                               f"{self.directory}: {exc}") from None
        if self.directory.is_symlink() or not self.directory.is_dir():
            raise ControlError(ErrorCode.FAILED, f"{self.directory} is not a directory")
        problem = directory_problem(self.directory)
        if problem:
            raise ControlError(ErrorCode.FAILED, problem)
        return path

    @staticmethod
    def make_private(path: Path) -> None:
        """A new recording file readable and writable by the daemon's user only (0600),
        whatever the umask: it holds what a client asked to keep, and the recordings
        directory may be an existing folder others can read."""
        try:
            os.chmod(path, 0o600)
        except OSError as exc:
            log.warning("cannot make %s private: %s", path, exc)

    def disk_use(self) -> int:
        """Bytes of the regular files directly in the recordings directory."""
        total = 0
        try:
            with os.scandir(self.directory) as entries:
                for entry in entries:
                    try:
                        if entry.is_file(follow_symlinks=False):
                            total += entry.stat(follow_symlinks=False).st_size
                    except OSError:
                        continue
        except FileNotFoundError:
            return 0
        return total

    def over_cap(self) -> bool:
        return self.disk_use() > self.max_bytes

    def counters(self) -> dict[str, int]:
        return {"refused_concurrent": self.refused["concurrent"],
                "refused_disk": self.refused["disk"], "stopped_at_cap": self.stopped_at_cap}
