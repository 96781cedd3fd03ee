"""The loop's idle garbage collection (mocapd.daemon.idle_gc): automatic collection off
while a loop runs, cycles still collected at its idle points, everything back after."""

from __future__ import annotations

import gc
import random
import weakref

import pytest
from support import wait_until

from mocapd.daemon.config import AgentConfig, Config, DaemonSettings
from mocapd.daemon.idle_gc import IdleCollector
from mocapd.daemon.service import Service


class _Node:
    def __init__(self) -> None:
        self.other: _Node | None = None


def _cycle() -> weakref.ref:
    a, b = _Node(), _Node()
    a.other, b.other = b, a
    return weakref.ref(a)


def _cycles() -> list[weakref.ref]:
    """As many cycles as the youngest generation's threshold: its collection is due
    (the loop's own frames allocate and free alike, so they need not add to the count)."""
    return [_cycle() for _ in range(gc.get_threshold()[0])]


def test_cycles_wait_for_the_idle_point_and_are_collected_there() -> None:
    assert gc.isenabled()
    collector = IdleCollector()
    collector.thresholds = (1, 1, 1)  # a collection due at once
    with collector:
        assert not gc.isenabled()
        ref = _cycle()
        for _ in range(3 * gc.get_threshold()[0]):  # enough allocations to trigger one
            [[] for _ in range(3)]
        assert ref() is not None  # the automatic collector is off: nothing ran
        generations = [collector.collect() for _ in range(3)]
        assert ref() is None
        assert 0 <= max(generations) <= 2
    assert gc.isenabled()


def test_nothing_is_collected_before_a_threshold_is_passed() -> None:
    collector = IdleCollector()
    collector.thresholds = (10**9, 10**9, 10**9)
    with collector:
        ref = _cycle()
        assert collector.collect() == -1
        assert ref() is not None
    gc.collect()
    assert ref() is None


def test_nested_collectors_restore_the_collector_once_the_last_stops() -> None:
    outer, inner = IdleCollector(), IdleCollector()
    outer.start()
    inner.start()
    inner.stop()
    assert not gc.isenabled()  # the outer loop still runs
    outer.stop()
    outer.stop()  # a second stop changes nothing
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_a_collector_switched_off_before_the_loop_stays_off() -> None:
    gc.disable()
    try:
        collector = IdleCollector()
        collector.thresholds = (1, 1, 1)
        with collector:
            assert collector.collect() == -1
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_a_running_daemon_collects_its_cycles_between_iterations_and_restores_gc() -> None:
    daemon = DaemonSettings(control="tcp://127.0.0.1:*", publish="tcp://127.0.0.1:*",
                            rate=100.0, status_interval=0.2)
    service = Service(Config(daemon=daemon, agents=[AgentConfig(name="alice")])).start()
    try:
        assert service.call(gc.isenabled, 30.0) is False
        refs = service.call(_cycles, 30.0)  # garbage made in the loop
        assert wait_until(lambda: all(ref() is None for ref in refs), 60.0)
        assert sum(service.loop.collector.collections) > 0
    finally:
        service.stop()
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_the_limits_say_when_collect_would_collect(monkeypatch: pytest.MonkeyPatch) -> None:
    """The loop calls ``collect`` only when a count passes its limit (``limits``): over
    random thresholds (0: never) and counts, exactly when ``collect`` collects."""
    import mocapd.daemon.idle_gc as idle_gc

    rng = random.Random(11)
    collected: list[int] = []
    monkeypatch.setattr(idle_gc, "_was_enabled", True)
    monkeypatch.setattr(idle_gc.gc, "collect", collected.append)
    for _ in range(3000):
        collector = IdleCollector()
        collector.thresholds = tuple(rng.choice([0, 1, 10, 700, rng.randint(0, 50)])
                                     for _ in range(3))
        counts = tuple(rng.choice([0, 1, 10, 11, 700, 701, rng.randint(0, 800)])
                       for _ in range(3))
        monkeypatch.setattr(idle_gc.gc, "get_count", lambda counts=counts: counts)
        limits = collector.limits()
        assert limits is not None
        due = any(count > limit for count, limit in zip(counts, limits, strict=True))
        assert (collector.collect() != -1) == due
    monkeypatch.setattr(idle_gc, "_was_enabled", False)
    assert IdleCollector().limits() is None
