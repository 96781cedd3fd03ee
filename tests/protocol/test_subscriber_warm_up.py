"""``Subscriber``'s warm-up: while ``recv`` waits, shortly before a posture stream's next
posture is due, it decodes the stream's last frame again and drops it, so that the next
one decodes on warm caches. It must change nothing a client sees: the same messages,
counters and receive timeouts' outcome as without it.

On a virtual clock and a socket whose frames arrive at set virtual times (the transport is
not the point: when the warm-up runs is); then once over real ZeroMQ sockets on loopback.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
import pytest
import zmq
from test_posture_decoder import _posture
from test_subscriber_receive import _message

from mocapd.protocol import Subscriber
from mocapd.protocol.posture_encoder import PostureEncoder
from mocapd.protocol.subscriber import WARM_UP_LEAD_S, WARM_UP_MAX_INTERVAL_S

#: a tracker's pace: one posture every 1/64 s
PERIOD = 1 / 64
#: the first posture a warm-up precedes: the first is read by the general decoder (which
#: learns the layout), the second through the decoder's template, the third is the first
#: that ``recv`` reads itself (when the warm-up starts to follow the stream), the fourth
#: gives the interval
FIRST = 4


class _Clock:
    """A monotonic clock that moves only when the socket below waits."""

    def __init__(self) -> None:
        self.now = 100.0

    def monotonic(self) -> float:
        return self.now


class _PacedSocket:
    """One SUB socket's ``poll``, ``recv`` and ``rcvtimeo`` (the members ``Subscriber``
    uses) over frames that arrive at set times of ``clock``: a wait moves the clock to
    the next arrival, or to the end of its timeout (ms; -1: forever) if that is sooner.
    ``polls``: ``(timeout asked, clock when it returned, whether a frame was there)``."""

    def __init__(self, clock: _Clock, arrivals: list[tuple[float, bytes]]) -> None:
        self.clock = clock
        self.arrivals = list(arrivals)
        self.rcvtimeo = -1
        self.polls: list[tuple[int, float, bool]] = []

    def _wait(self, timeout_ms: int | None) -> bool:
        limit = math.inf if timeout_ms is None or timeout_ms < 0 else (
            self.clock.now + timeout_ms / 1000)
        at = self.arrivals[0][0] if self.arrivals else math.inf
        if at <= limit:
            self.clock.now = max(self.clock.now, at)
            return True
        assert limit < math.inf, "waiting forever with no frame to come"
        self.clock.now = limit
        return False

    def poll(self, timeout: int | None = None, flags: int = zmq.POLLIN) -> int:
        came = self._wait(timeout)
        self.polls.append((timeout, self.clock.now, came))
        return zmq.POLLIN if came else 0

    def recv(self, copy: bool = True) -> bytes:
        if not self._wait(self.rcvtimeo):
            raise zmq.Again()
        return self.arrivals.pop(0)[1]


def _frames(n: int, seed: int = 3) -> list[bytes]:
    """``n`` posture frames of one agent, as the daemon packs them (every stamp, joints,
    two actions)."""
    rng = np.random.default_rng(seed)
    encoder = PostureEncoder("alice")
    return [encoder.encode(_posture(rng, seq, joints=True, version=1)) for seq in range(n)]


def _subscriber(clock: _Clock, arrivals: list[tuple[float, bytes]], warm_up: bool
                ) -> Subscriber:
    sub = Subscriber("tcp://127.0.0.1:1", agents=["alice"], topics=("posture",),
                     warm_up=warm_up)
    # (the real socket stays in _sockets: closed with the subscriber)
    sub._single = sub.paced = _PacedSocket(clock, arrivals)  # type: ignore[attr-defined]
    return sub


def _run(arrivals: list[tuple[float, bytes]], warm_up: bool, monkeypatch: Any,
         timeout: float | None = None) -> tuple[list[Any], Subscriber]:
    """Receive every frame of ``arrivals`` with ``recv(timeout)`` (then ``recv(0)``); each
    call returns within its timeout."""
    clock = _Clock()
    arrivals = [(clock.now + at, frame) for at, frame in arrivals]
    monkeypatch.setattr(time, "monotonic", clock.monotonic)
    sub = _subscriber(clock, arrivals, warm_up)
    got: list[Any] = []
    while sub._single.arrivals:
        began = clock.now
        got.append(sub.recv(timeout))
        assert timeout is None or clock.now - began <= timeout + 1e-9
    got.append(sub.recv(0))
    return got, sub


def _same_as_without(arrivals: list[tuple[float, bytes]], monkeypatch: Any,
                     timeout: float | None = None) -> Subscriber:
    """Receive ``arrivals`` with and without the warm-up: the same messages, None at the
    same places, the same counters; the subscriber that warmed up."""
    mine, warm = _run(arrivals, True, monkeypatch, timeout)
    theirs, cold = _run(arrivals, False, monkeypatch, timeout)
    try:
        assert [_message(m) for m in mine] == [_message(m) for m in theirs]
        for counter in ("received", "gaps", "restarts", "errors"):
            assert getattr(warm, counter) == getattr(cold, counter), counter
        assert (warm.decoder.fast, warm.decoder.general) == (cold.decoder.fast,
                                                             cold.decoder.general)
        assert cold.warmed == 0 and cold.paced.polls == []
    finally:
        cold.close()
        warm.close()
    return warm


def test_each_posture_of_a_paced_stream_is_preceded_by_a_warm_up_just_before_it_is_due(
        monkeypatch):
    frames = _frames(40)
    arrivals = [(i * PERIOD, frame) for i, frame in enumerate(frames)]
    sub = _same_as_without(arrivals, monkeypatch)
    assert sub.warmed == len(frames) - FIRST
    warm_ups = [at for _, at, came in sub.paced.polls if not came]
    assert len(warm_ups) == sub.warmed
    due = [100.0 + i * PERIOD for i in range(FIRST, len(frames))]
    for at, next_due in zip(warm_ups, due, strict=True):
        # (the poll's millisecond timeout: up to 1 ms earlier than the lead)
        assert WARM_UP_LEAD_S - 1e-9 <= next_due - at <= WARM_UP_LEAD_S + 0.001 + 1e-9


def test_a_posture_that_comes_early_is_received_at_once_without_a_warm_up(monkeypatch):
    frames = _frames(12)
    times = [i * PERIOD for i in range(10)] + [9 * PERIOD + 0.004, 9 * PERIOD + 0.005]
    sub = _same_as_without(list(zip(times, frames, strict=True)), monkeypatch)
    # none before the two that came 4 and 1 ms after the one before them
    assert sub.warmed == 10 - FIRST
    assert sub.paced.polls[-1][2], "the early posture ended the wait for the warm-up"


@pytest.mark.parametrize("timeout", [0.001, 0.005, 0.014, 0.5])
def test_the_callers_timeout_is_kept_and_the_warm_up_runs_in_the_call_that_reaches_it(
        monkeypatch, timeout):
    """A client polling with short timeouts (postures 1/64 s apart): every call returns
    within its timeout, with the same messages and Nones as without the warm-up, which
    runs once per posture in the call whose timeout reaches its time."""
    frames = _frames(10)
    arrivals = [(i * PERIOD, frame) for i, frame in enumerate(frames)]
    sub = _same_as_without(arrivals, monkeypatch, timeout=timeout)
    assert sub.warmed == len(frames) - FIRST


def test_fast_streams_and_pauses_get_no_warm_up(monkeypatch):
    """Postures closer than twice the lead keep the caches warm by themselves; after a
    pause longer than a stream's interval can be, the interval is measured anew."""
    frames = _frames(30)
    fast = [(i * 2 * WARM_UP_LEAD_S * 0.9, frame) for i, frame in enumerate(frames[:10])]
    assert _same_as_without(fast, monkeypatch).warmed == 0
    paused = [(i * PERIOD + (WARM_UP_MAX_INTERVAL_S + 1.0 if i >= 5 else 0.0), frame)
              for i, frame in enumerate(frames[:12])]
    # warm-ups before postures 4 and 5 (a pause is not known before its end), none
    # before 6 (the interval measured anew from 5 and 6), then before 7-11
    assert _same_as_without(paused, monkeypatch).warmed == 2 + 5


def test_a_warm_up_leaves_the_next_message_its_own_arrays(monkeypatch):
    frames = _frames(6)
    got, sub = _run([(i * PERIOD, frame) for i, frame in enumerate(frames)], True,
                    monkeypatch)
    try:
        assert sub.warmed == 6 - FIRST
        messages = [m for m in got if m is not None]
        assert [m.seq for m in messages] == list(range(6))
        assert len({id(m.dof) for m in messages}) == 6
        assert all(m.dof.flags.writeable and m.dof.dtype == np.float64 for m in messages)
    finally:
        sub.close()


def test_over_zeromq_every_posture_comes_as_without_a_warm_up(wait_until):
    """Real sockets on loopback: a publisher paced as a tracker; a subscriber with the
    warm-up and one without get the same messages; the one warmed up, at most once
    before each posture from the fourth on (a receiver descheduled past a posture's
    warm-up time, as on a loaded machine, skips it; the exact schedule: the tests above,
    on a virtual clock)."""
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.linger = 0
    endpoint = f"tcp://127.0.0.1:{pub.bind_to_random_port('tcp://127.0.0.1')}"
    rng = np.random.default_rng(8)
    probe = PostureEncoder("probe")
    subs = [Subscriber(endpoint, agents=["alice", "probe"], topics=("posture",),
                       keep_all=True, context=ctx, warm_up=w) for w in (True, False)]
    received: list[list[Any]] = [[], []]
    try:
        def connected() -> bool:
            pub.send(probe.encode(_posture(rng, 0, agent="probe")))
            return all(s.recv(0.01) is not None for s in subs)

        assert wait_until(connected, timeout=30), "both subscribers connected"
        for sub in subs:
            while sub.recv(0.05) is not None:
                pass
        frames = _frames(30)
        done = threading.Event()

        def receive(i: int) -> None:
            while len(received[i]) < len(frames):
                msg = subs[i].recv(10.0)
                assert msg is not None, "a posture in 10 s"
                if msg.name == "alice":
                    received[i].append(msg)
            if all(len(r) == len(frames) for r in received):
                done.set()

        threads = [threading.Thread(target=receive, args=(i,)) for i in (0, 1)]
        for t in threads:
            t.start()
        last = time.monotonic()
        for frame in frames:
            # (the stimulus's pace: a tracker's, not a synchronisation)
            time.sleep(max(0.0, last + PERIOD - time.monotonic()))
            last = time.monotonic()
            pub.send(frame)
        for t in threads:
            t.join(timeout=60)
        assert done.is_set()
        assert [_message(m) for m in received[0]] == [_message(m) for m in received[1]]
        assert [m.seq for m in received[0]] == list(range(len(frames)))
        assert 0 < subs[0].warmed <= len(frames) - FIRST and subs[1].warmed == 0
        assert subs[0].gaps == subs[1].gaps and not subs[0].errors
    finally:
        for sub in subs:
            sub.close()
        pub.close(linger=0)
        ctx.term()


def test_latest_only_subscribers_have_no_warm_up():
    sub = Subscriber("tcp://127.0.0.1:1", agents=["alice"], conflate=True)
    try:
        assert sub._single is None and sub.recv(0.01) is None and sub.warmed == 0
    finally:
        sub.close()
