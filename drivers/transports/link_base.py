"""The life cycle every link shares: closed/cancelled checks, idempotent close,
``is_open``, ``with`` support and ``repr``. Each link keeps its own I/O and its own
mapping of library errors onto ``LinkError`` kinds."""

from __future__ import annotations

import logging
from typing import Any, ClassVar, Self

from mocapd.drivers.transports.errors import LinkClosed


class LinkBase:
    """Base of ``SerialLink``, ``CanLink`` and ``HidLink``.

    A subclass sets ``_closed`` (False when open) and ``_cancelled`` (a flag set by
    ``cancel``), and defines ``_close_handle`` (closing the library's handle; errors of
    the kinds in ``close_errors`` are logged at debug and ignored).
    """

    close_errors: ClassVar[tuple[type[BaseException], ...]] = (OSError,)
    name: str
    _closed: bool
    _cancelled: Any

    @property
    def label(self) -> str:
        """What error messages call this link (its name; ``SerialLink``: the port)."""
        return self.name

    def _close_handle(self) -> None:
        raise NotImplementedError

    def _is_cancelled(self) -> bool:
        return bool(self._cancelled)

    def cancel(self) -> None:
        """From another thread: make the next operation raise ``LinkClosed`` (a pending
        read ends at its timeout)."""
        self._cancelled = True

    def close(self) -> None:
        """Close the link (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._close_handle()
        except self.close_errors as exc:
            logging.getLogger(type(self).__module__).debug(
                "%s: error on close ignored: %s", self.label, exc)

    @property
    def is_open(self) -> bool:
        return not self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise LinkClosed(f"{self.label}: link is closed")
        if self._is_cancelled():
            raise LinkClosed(f"{self.label}: link cancelled")

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"{type(self).__name__}({self.label!r}, {state})"

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
