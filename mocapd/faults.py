"""Counted, logged faults of a device stream (bad framing, implausible values...)."""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter


class FaultCounter:
    """Counts faults by kind and logs them, rate-limited so a storm cannot flood the log.

    Kinds are short snake_case names documented per codec in ``docs/devices.md``
    (``lost_sync``, ``bad_phasing``, ``bad_address``, ``quaternion_norm``, ``jump``...).
    Thread-safe: a reader thread counts while the daemon thread reads a snapshot.
    """

    def __init__(self, device: str, logger: logging.Logger | None = None,
                 log_interval_s: float = 1.0) -> None:
        self.device = device
        self._counts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._log = logger or logging.getLogger("mocapd.faults")
        self._log_interval_s = log_interval_s
        self._last_log: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()

    def count(self, kind: str, detail: str = "", n: int = 1) -> None:
        """Record ``n`` faults of ``kind``; ``detail`` goes to the log line."""
        now = time.monotonic()
        with self._lock:
            self._counts[kind] += n
            last = self._last_log.get(kind, -1e9)
            if now - last < self._log_interval_s:
                self._suppressed[kind] += n
                return
            suppressed = self._suppressed.pop(kind, 0)
            self._last_log[kind] = now
        more = f" (+{suppressed} more since last report)" if suppressed else ""
        self._log.warning("%s: %s%s%s", self.device, kind, f": {detail}" if detail else "", more)

    def snapshot(self) -> dict[str, int]:
        """A copy of the counts by kind."""
        with self._lock:
            return dict(self._counts)

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def __getitem__(self, kind: str) -> int:
        with self._lock:
            return self._counts.get(kind, 0)
