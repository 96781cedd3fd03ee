"""Python's cyclic garbage collection moved to the loop's idle points.

Left automatic, a collection runs inside whichever allocation crosses the threshold,
often in the loop thread between a frame's decoding and its posture. The loop allocates
few long-lived objects, so that is rare (a probe of the daemon at 12 sensors x 64 Hz: 5
collections in the loop thread in about 10 s, 3 of them inside an iteration, 0.35 ms
mean, 0.9 ms max), but a full collection walks every object start-up made (50 000:
32-60 ms under load). While the loop runs, :class:`IdleCollector` switches the
automatic collector off, freezes what start-up made (``gc.freeze``: configuration,
skeletons, plans, modules; no longer walked by any collection), and the loop calls
:meth:`IdleCollector.collect` after each iteration, when the posture is out: the same
generations as the automatic collector would take (a generation is collected once its
count passes its threshold), at a time nobody waits for. Garbage made by other threads
waits at most until the loop's next iteration (its poll's timeout is bounded by the
status interval).
"""

from __future__ import annotations

import gc
import sys
import threading

_lock = threading.Lock()
#: collectors active in this process (tests may run several loops in one)
_active = 0
#: whether the automatic collector was on when the first of them started
_was_enabled = True


class IdleCollector:
    """Automatic collection off between :meth:`start` and :meth:`stop`; collections in
    :meth:`collect` instead (at the thresholds the interpreter has now)."""

    def __init__(self) -> None:
        self.thresholds = gc.get_threshold()
        self.collections = [0, 0, 0]
        self._started = False

    def start(self) -> None:
        """Freeze the objects alive now and switch the automatic collector off."""
        global _active, _was_enabled
        with _lock:
            if self._started:
                return
            self._started = True
            if _active == 0:
                _was_enabled = gc.isenabled()
                gc.collect()  # what start-up left as garbage is not frozen with the rest
                gc.freeze()
                gc.disable()
            _active += 1

    def stop(self) -> None:
        """Back to the automatic collector as it was (the last collector to stop)."""
        global _active
        with _lock:
            if not self._started:
                return
            self._started = False
            _active -= 1
            if _active == 0:
                gc.unfreeze()
                if _was_enabled:
                    gc.enable()

    def collect(self) -> int:
        """Collect the oldest generation whose count passed its threshold (the
        younger ones with it), as the automatic collector would; -1 if none is due."""
        if not _was_enabled:  # collection was off before the loop: it stays off
            return -1
        counts = gc.get_count()
        for generation in (2, 1, 0):
            threshold = self.thresholds[generation]
            if threshold and counts[generation] > threshold:
                gc.collect(generation)
                self.collections[generation] += 1
                return generation
        return -1

    def limits(self) -> tuple[int, int, int] | None:
        """The counts (as :func:`gc.get_count` gives them) past which :meth:`collect`
        collects something, by generation (a generation never collected: ``sys.maxsize``),
        for a caller that checks them before calling it; None if it never collects."""
        if not _was_enabled:
            return None
        return tuple(t if t else sys.maxsize for t in self.thresholds)  # type: ignore[return-value]

    def __enter__(self) -> IdleCollector:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


__all__ = ["IdleCollector"]
