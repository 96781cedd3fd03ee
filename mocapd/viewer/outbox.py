"""``Outbox``: the frames waiting for one browser, newest per topic.

A browser that reads slowly must neither stall the bridge nor the other browsers, and
must see the present when it catches up, not a backlog. So each browser has an outbox
that holds at most one frame per topic (``posture.<agent>``, ``sensors.<device>``,
``status``, ``skeleton.<agent>``, and the bridge's own ``bridge`` report, which is
text): a newer frame replaces the waiting one (counted in
``superseded``). The sender takes everything at once, skeletons first, so that a posture
never reaches a browser before the skeleton it belongs to.
"""

from __future__ import annotations

import asyncio

__all__ = ["Outbox"]

_SKELETON = "skeleton."


class Outbox:
    """Latest-only queue of one client (asyncio; used from the event loop's thread only)."""

    def __init__(self) -> None:
        self._pending: dict[str, bytes | str] = {}
        self._ready = asyncio.Event()
        self._closed = False
        #: frames put
        self.put_count = 0
        #: frames replaced by a newer one of the same topic before they were sent
        self.superseded = 0

    def __len__(self) -> int:
        return len(self._pending)

    def put(self, topic: str, frame: bytes | str) -> None:
        """Queue ``frame`` (of ``topic``), replacing a waiting frame of the same topic."""
        if self._closed:
            return
        self.put_count += 1
        if topic in self._pending:
            self.superseded += 1
        self._pending[topic] = frame
        self._ready.set()

    async def take(self) -> list[bytes | str]:
        """Every waiting frame (skeletons first, then in arrival order); waits for one.

        Returns an empty list once the outbox is closed.
        """
        while not self._pending and not self._closed:
            self._ready.clear()
            await self._ready.wait()
        pending, self._pending = self._pending, {}
        self._ready.clear()
        first = [f for t, f in pending.items() if t.startswith(_SKELETON)]
        return first + [f for t, f in pending.items() if not t.startswith(_SKELETON)]

    def close(self) -> None:
        """Drop what waits and wake the sender (``take`` returns ``[]`` from now on)."""
        self._closed = True
        self._pending.clear()
        self._ready.set()
