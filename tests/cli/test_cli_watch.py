"""``mocapd watch``: rates, per-stage latency, gaps and device state from a live stream,
against a small publisher on loopback built from ``mocapd.protocol`` and against the
real daemon service."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zmq

from mocapd.cli.main import main
from mocapd.cli.watch import WatchStats, format_report
from mocapd.protocol import encode
from mocapd.protocol.schema import (
    ActionInfo,
    DaemonStatus,
    DeviceStatus,
    PostureMessage,
    Stamps,
    StatusMessage,
)

PERIOD_S = 0.01
SKIP_EVERY = 25  # every 25th sequence number is never sent: a gap of one


class StampedPublisher:
    """PUB on a free port: postures of ``alice`` every 10 ms with stage stamps 0.1, 0.2,
    0.3 and 0.4 ms apart, one sequence number in 25 skipped, a status every 0.25 s."""

    def __init__(self) -> None:
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.PUB)
        self.socket.linger = 0
        self.socket.bind("tcp://127.0.0.1:0")
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        status_seq = 0
        next_status = 0.0
        while not self._stop.wait(PERIOD_S):
            seq += 1
            if seq % SKIP_EVERY == 0:
                continue
            base = time.monotonic_ns()
            stamps = Stamps(receive_ns=base - 1_000_000, decode_ns=base - 900_000,
                            solve_ns=base - 700_000, blend_ns=base - 400_000, publish_ns=base,
                            publish_wall_ns=time.time_ns())
            posture = PostureMessage(
                agent="alice", seq=seq, skeleton_version=1, dof=np.zeros(4, np.float32),
                gm_position=np.zeros(3, np.float32),
                gm_quaternion=np.array([1, 0, 0, 0], np.float32),
                actions=[ActionInfo("live", "live-mocap", "active", 1.0)], stamps=stamps)
            self.socket.send(encode(posture))
            if seq % 50 == 1:  # a broken frame now and then: counted, not shown
                self.socket.send(b"posture.alice\0\xc1 not msgpack")
            if time.monotonic() >= next_status:
                next_status = time.monotonic() + 0.25
                status_seq += 1
                status = StatusMessage(
                    seq=status_seq,
                    devices=[DeviceStatus("flock", "flock", "streaming", 100.0, seq,
                                          {"lost_sync": 3}, 0.01)],
                    agents=[], daemon=DaemonStatus(uptime_s=1.0, loop_rate_hz=100.0))
                self.socket.send(encode(status))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.socket.close(linger=0)
        self.context.term()


@pytest.fixture
def publisher():
    p = StampedPublisher()
    yield p
    p.close()


def test_json_reports_rates_stage_latencies_gaps_and_devices(publisher, capsys):
    rc = main(["watch", "--endpoint", publisher.endpoint, "--json", "--seconds", "2.2",
               "--interval", "0.5"])
    assert rc == 0
    reports = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(reports) >= 4
    full = [r for r in reports[1:-1] if "alice" in r["agents"]]  # whole intervals
    assert full
    for r in full:
        alice = r["agents"]["alice"]
        # 96 postures/s sent; a loaded machine delivers fewer, never more.
        assert 0.0 < alice["rate_hz"] <= 110.0
        lat = alice["latency_ms"]
        assert lat["receive_decode"]["median"] == pytest.approx(0.1, abs=1e-3)
        assert lat["decode_solve"]["median"] == pytest.approx(0.2, abs=1e-3)
        assert lat["solve_blend"]["median"] == pytest.approx(0.3, abs=1e-3)
        assert lat["blend_publish"]["p99"] == pytest.approx(0.4, abs=1e-3)
        assert 0.0 <= lat["age"]["median"] < 100.0
        assert lat["receive_to_subscriber"]["median"] >= 1.0
        assert alice["actions"] == [{"name": "live", "kind": "live-mocap", "state": "active",
                                     "weight": 1.0}]
        assert r["devices"]["flock"]["state"] == "streaming"
        assert r["devices"]["flock"]["faults"] == {"lost_sync": 3}
    assert reports[-1]["errors"].get("payload", 0) >= 2
    last = reports[-1]["agents"]["alice"]
    assert sum(r["agents"]["alice"]["gaps"] for r in reports
               if "alice" in r["agents"]) == last["gaps_total"]
    # One missing sequence number per 24 delivered ones.
    assert abs(last["gaps_total"] - last["postures_total"] / (SKIP_EVERY - 1)) <= 1.5
    assert last["gaps_total"] >= 2


def test_text_view(publisher, capsys):
    assert main(["watch", "--endpoint", publisher.endpoint, "--seconds", "1.2"]) == 0
    out = capsys.readouterr().out
    assert "agent alice:" in out and "postures/s" in out
    assert "receive->decode 0.10/0.10" in out
    assert "device flock (flock): streaming" in out


def test_agent_filter_and_nothing_received(publisher, capsys):
    assert main(["watch", "--endpoint", publisher.endpoint, "--agent", "bob", "--json",
                 "--seconds", "0.6"]) == 0  # status messages still arrive
    reports = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert all(not r["agents"] for r in reports)
    with zmq.Context() as context, context.socket(zmq.PUB) as silent:
        port = silent.bind_to_random_port("tcp://127.0.0.1")
        assert main(["watch", "--endpoint", f"tcp://127.0.0.1:{port}", "--seconds",
                     "0.4"]) == 1
    assert "no message received" in capsys.readouterr().err


def test_bad_usage_exits_2(capsys):
    for argv in (["--endpoint", "nonsense"], ["--interval", "0"]):
        with pytest.raises(SystemExit) as exit_:
            main(["watch", *argv, "--seconds", "0.1"])
        assert exit_.value.code == 2
    assert main(["watch", "--agent", "no.dots", "--seconds", "0.1"]) == 2


def test_a_bare_host_and_port_suggests_tcp(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["watch", "--endpoint", "localhost:7701", "--seconds", "0.1"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "did you mean tcp://localhost:7701?" in err and len(err.strip().splitlines()) == 1


def test_stats_count_restarts_and_keep_the_window_separate():
    stats = WatchStats(now=0.0)

    class Msg:
        def __init__(self, seq: int) -> None:
            self.body = PostureMessage(
                agent="a", seq=seq, skeleton_version=1, dof=np.zeros(1, np.float32),
                gm_position=np.zeros(3, np.float32),
                gm_quaternion=np.array([1, 0, 0, 0], np.float32))
            self.received_ns = 0

    for seq in (1, 2, 5, 6, 1, 2):
        stats.add(Msg(seq))
    first = stats.report(now=2.0)["agents"]["a"]
    assert (first["postures"], first["gaps"], first["restarts"]) == (6, 2, 1)
    assert first["rate_hz"] == 3.0
    assert first["latency_ms"]["age"] is None  # no stamps: no latency, not zero
    second = stats.report(now=3.0)["agents"]["a"]
    assert (second["postures"], second["gaps"], second["gaps_total"]) == (0, 0, 2)
    assert "agent a: 0.0 postures/s" in format_report(stats.report(now=4.0))


def test_against_the_real_daemon_service(capsys):
    from mocapd.daemon.config import ActionConfig, AgentConfig, Config, DaemonSettings
    from mocapd.daemon.service import Service

    config = Config(
        daemon=DaemonSettings(control="tcp://127.0.0.1:0", publish="tcp://127.0.0.1:0",
                              rate=40.0, status_interval=0.5),
        agents=[AgentConfig(name="alice", actions=[
            ActionConfig(kind="breathing", name="breath", start=True, mode="added")])])
    with Service(config) as service:
        rc = main(["watch", "--endpoint", service.endpoints["publish"], "--json",
                   "--seconds", "2.1", "--interval", "1"])
    assert rc == 0
    reports = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    alice = reports[1]["agents"]["alice"]
    assert 0.0 < alice["rate_hz"] <= 45.0  # 40 Hz configured: fewer when loaded, not more
    assert alice["gaps"] == 0
    assert alice["latency_ms"]["blend_publish"]["n"] == alice["postures"]
    assert alice["latency_ms"]["receive_decode"] is None  # no device feeds this agent
    assert alice["actions"][0]["name"] == "breath"
    assert reports[1]["daemon"]["loop_rate_hz"] > 0
