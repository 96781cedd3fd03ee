"""The loop polls its sockets' descriptors (``zmq.FD``), whose readiness a socket's own
sends can take: a subscription or a request that arrives while the daemon publishes must
still be answered. Against a daemon publishing 240 postures a second over loopback (a
send every few milliseconds, so sends and arrivals meet), many new subscribers each get
their agent's skeleton, and requests sent one after the other are each answered."""

from __future__ import annotations

import time

import pytest
from support.moving_clip import moving_clip_config

from mocapd.daemon.config import parse_config
from mocapd.daemon.service import Service
from mocapd.protocol import ControlClient, Subscriber

pytestmark = pytest.mark.timeout(300)

#: how long one subscriber or request may wait (generous: a busy machine); the daemon
#: asks for subscriptions within SUBSCRIPTION_CHECK_S of a send, republishes a skeleton
#: at most every SKELETON_REPUBLISH_INTERVAL_S
DEADLINE_S = 20.0


def _skeleton_within(sub: Subscriber, deadline_s: float) -> bool:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        msg = sub.recv(timeout=0.2)
        if msg is not None and sub.skeleton("alice") is not None:
            return True
    return False


def test_new_subscribers_and_requests_are_answered_while_publishing_fast():
    config = parse_config(moving_clip_config(daemon="rate = 240.0").replace(
        "rate = 60.0\n", "", 1))
    with Service(config) as svc, ControlClient(svc.endpoints["control"], timeout=DEADLINE_S) \
            as ctl:
        for i in range(25):
            with Subscriber(svc.endpoints["publish"], agents=["alice"]) as sub:
                assert _skeleton_within(sub, DEADLINE_S), f"subscriber {i}: no skeleton"
            assert ctl.status().agents[0].name == "alice"
        for _ in range(100):
            assert ctl.status().daemon is not None
