"""Benchmark of the wire format: encode+decode of a 128-DOF posture, PUB/SUB throughput.

Also the daemon's side of one posture: ``Publisher.posture`` (quaternion, encoding,
``send`` to a loopback subscriber) in the publishing thread's CPU time, with the
per-agent template encoder (``mocapd.protocol.posture_encoder``, what the daemon runs)
and with the general ``codec.encode`` it replaced, alternated in the same run; the
encoders alone, hot and with the caches evicted before each call (a 64 Hz daemon runs
cold), for postures and 12-sensor frames; a Subscriber's decode of one posture with its
per-agent template decoder (``mocapd.protocol.posture_decoder``) and with the general
``codec.decode``, hot and cold (and of a 12-sensor frame); a Subscriber's wait for a
64 Hz posture with its blocking receive and with a poll then a receive. Each figure
carries the 1-minute load average.

Run: ``.venv/bin/python benchmarks/bench_protocol.py [--out FILE] [--messages N]``.
Prints a JSON object; with ``--out`` (default ``benchmarks/results/latest/protocol.json``)
also writes it there.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import threading
import time
from pathlib import Path

import numpy as np
import zmq
from _results import result_path

from mocapd.daemon.publisher import Publisher
from mocapd.protocol import codec
from mocapd.protocol.posture_encoder import PostureEncoder, SensorsEncoder
from mocapd.protocol.schema import ActionInfo, PostureMessage, SensorsMessage, Stamps
from mocapd.protocol.subscriber import Subscriber

N_DOF = 128
N_NODES = 142  # the humanoid's node count (joint positions included in the heavy variant)


def make_posture(seq: int, joints: bool) -> PostureMessage:
    rng = np.random.default_rng(seq)
    return PostureMessage(
        agent="alice", seq=seq, skeleton_version=1, dof=rng.uniform(-1, 1, N_DOF),
        gm_position=np.array([0.1, 0.9, 0.2]), gm_quaternion=np.array([1.0, 0, 0, 0]),
        joints=rng.uniform(-1, 1, (N_NODES, 3)) if joints else None,
        actions=[ActionInfo("mocap", "live_mocap", "active", 1.0),
                 ActionInfo("breathing", "breathing", "active", 0.3)],
        stamps=Stamps(sample_ns=1, receive_ns=2, decode_ns=3, solve_ns=4, blend_ns=5,
                      publish_ns=time.monotonic_ns(), publish_wall_ns=time.time_ns()),
    )


def time_per_call(fn, repeat: int) -> float:
    """Median over 5 runs of the mean microseconds per call."""
    runs = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(repeat):
            fn()
        runs.append((time.perf_counter() - start) / repeat * 1e6)
    return float(np.median(runs))


def bench_sensors_codec(repeat: int = 2000) -> dict[str, float]:
    msg = make_sensors(0)
    template = SensorsEncoder("flock")
    assert template.encode(msg) == codec.encode(msg)
    return {
        "load_1min": round(os.getloadavg()[0], 2),
        "encode_us": round(time_per_call(lambda: codec.encode(msg), repeat), 2),
        "template_encode_us": round(time_per_call(lambda: template.encode(msg), repeat), 2),
    }


def bench_codec(joints: bool, repeat: int = 2000) -> dict[str, float]:
    msg = make_posture(0, joints)
    frame = codec.encode(msg)
    template = PostureEncoder(msg.agent)
    assert template.encode(msg) == frame
    return {
        "frame_bytes": len(frame),
        "load_1min": round(os.getloadavg()[0], 2),
        "encode_us": round(time_per_call(lambda: codec.encode(msg), repeat), 2),
        "template_encode_us": round(time_per_call(lambda: template.encode(msg), repeat), 2),
        "decode_us": round(time_per_call(lambda: codec.decode(frame), repeat), 2),
        "encode_decode_us": round(
            time_per_call(lambda: codec.decode(codec.encode(msg)), repeat), 2
        ),
    }


def bench_pubsub(messages: int, joints: bool) -> dict[str, float]:
    """Messages/s from a PUB through tcp loopback into a keep-all Subscriber (full decode)."""
    ctx = zmq.Context()
    pub = ctx.socket(zmq.XPUB)
    pub.linger = 0
    pub.sndhwm = 0  # measure throughput, not the drop policy
    endpoint = f"tcp://127.0.0.1:{pub.bind_to_random_port('tcp://127.0.0.1')}"
    frames = [codec.encode(make_posture(i, joints)) for i in range(messages)]
    sub = Subscriber(endpoint, agents=["alice"], topics=["posture"], keep_all=True, rcvhwm=0,
                     context=ctx)
    pub.poll(5000)
    pub.recv()  # the subscription has arrived: nothing sent from now on is lost
    result: dict[str, float] = {}

    def consume() -> None:
        got = 0
        first = None
        while got < messages:
            msg = sub.recv(timeout=5.0)
            if msg is None:
                break
            first = first or time.perf_counter()
            got += 1
        result["received"] = got
        result["end"] = time.perf_counter()

    thread = threading.Thread(target=consume)
    thread.start()
    start = time.perf_counter()
    for frame in frames:
        pub.send(frame)
    send_end = time.perf_counter()
    thread.join(30)
    sub.close()
    pub.close(linger=0)
    ctx.term()
    elapsed = result["end"] - start
    return {
        "messages": messages,
        "received": int(result["received"]),
        "gaps": 0 if result["received"] == messages else messages - int(result["received"]),
        "send_rate_msg_s": round(messages / (send_end - start)),
        "end_to_end_rate_msg_s": round(result["received"] / elapsed),
    }


def cold_us_per_call(fn, calls: int = 400) -> float:
    """Median thread-CPU microseconds of one call with the caches evicted before it."""
    evict = np.zeros(_EVICT_BYTES // 8)
    spent = []
    for _ in range(calls):
        evict += 1.0
        start = time.thread_time_ns()
        fn()
        spent.append(time.thread_time_ns() - start)
    return float(np.median(spent)) / 1e3


def idle_us_per_call(fn, calls: int = 200) -> float:
    """Median thread-CPU microseconds of one call after sleeping 1/64 s before it, as a
    64 Hz subscriber or daemon does between postures: on a shared machine other
    processes take the caches (and the TLB) meanwhile, which evicting 8 MB from this
    thread does not reproduce (several times the figure of ``cold_us_per_call``)."""
    spent = []
    for _ in range(calls):
        time.sleep(1 / 64)
        start = time.thread_time_ns()
        fn()
        spent.append(time.thread_time_ns() - start)
    return float(np.median(spent)) / 1e3


def bench_encoders_cold(calls: int = 400) -> dict[str, float]:
    """General encoder vs template, cold: a 128-DOF posture (with and without joints) and
    a 12-sensor Flock frame."""
    posture, with_joints = make_posture(0, False), make_posture(0, True)
    sensors = make_sensors(0)
    encoders = {"posture": PostureEncoder("alice"), "sensors": SensorsEncoder("flock")}
    out: dict[str, float] = {"load_1min": round(os.getloadavg()[0], 2)}
    for name, msg, enc in (("posture_128dof", posture, encoders["posture"]),
                           ("posture_128dof_with_joints", with_joints, encoders["posture"]),
                           ("sensors_12", sensors, encoders["sensors"])):
        assert enc.encode(msg) == codec.encode(msg)
        out[f"{name}_general_us"] = round(cold_us_per_call(lambda m=msg: codec.encode(m),
                                                           calls), 2)
        out[f"{name}_template_us"] = round(cold_us_per_call(lambda m=msg, e=enc: e.encode(m),
                                                            calls), 2)
    return out


def _daemon_frames(count: int, joints: bool) -> list[bytes]:
    """Posture frames as the daemon publishes them: its template encoder, every stamp a
    host clock reading, sequence numbers past 65535 (a stream running for a while)."""
    encoder = PostureEncoder("alice")
    frames = []
    for i in range(count):
        msg = make_posture(70_000 + i, joints)
        now = time.monotonic_ns()
        msg.stamps = Stamps(sample_ns=now - 900, receive_ns=now - 800, decode_ns=now - 700,
                            solve_ns=now - 600, blend_ns=now - 500, publish_ns=now,
                            publish_wall_ns=time.time_ns())
        frames.append(encoder.encode(msg))
    return frames


class _Frames:
    """A socket with every frame already in (``zmq.Socket``'s ``recv`` and ``rcvtimeo``, as
    the Subscriber uses them): what its receive costs without the wait."""

    def __init__(self, frames: list[bytes]) -> None:
        self._next = iter(frames).__next__
        self.rcvtimeo = -1

    def recv(self, copy: bool = True) -> bytes:
        return self._next()


def bench_subscriber_decode(calls: int = 400) -> dict[str, float]:
    """A Subscriber's decode of one posture frame (``recv`` on a socket that has the frame
    at once: the frame to the Message it returns), and of one 12-sensor frame, with the
    per-topic template decoder it runs and with the general ``codec.decode`` it replaced:
    hot (mean of a loop), cold (caches evicted before each call) and idle (1/64 s asleep
    before each call, as at 64 Hz)."""
    out: dict[str, float] = {"load_1min": round(os.getloadavg()[0], 2)}
    sensors = SensorsEncoder("flock")
    for name, frames in (
            ("posture_128dof", _daemon_frames(256, False)),
            ("posture_128dof_with_joints", _daemon_frames(256, True)),
            ("sensors_12", [sensors.encode(make_sensors(70_000 + i)) for i in range(256)])):
        for variant in ("general", "template"):
            # (no warm-up: the decode itself is timed, cold and hot)
            sub = Subscriber("tcp://127.0.0.1:1", agents=["alice"],
                             topics=["posture", "sensors"], keep_all=True, warm_up=False)
            try:
                if variant == "general":
                    sub.decoder = _GeneralDecoder(sub.max_frame_size)
                sub._single = _Frames(frames * (3 + 5 * 2000 // len(frames) + calls))
                assert sub.recv(1.0) is not None
                out[f"{name}_{variant}_hot_us"] = round(
                    time_per_call(lambda s=sub: s.recv(1.0), 2000), 2)
                out[f"{name}_{variant}_cold_us"] = round(
                    cold_us_per_call(lambda s=sub: s.recv(1.0), calls), 2)
                out[f"{name}_{variant}_idle_us"] = round(
                    idle_us_per_call(lambda s=sub: s.recv(1.0), calls // 2), 2)
                if variant == "template":
                    assert sub.decoder.general == 1, "every frame but the first: template"
            finally:
                sub.close()
    return out


def bench_subscriber_wait(blocks: int = 3, per_block: int = 120) -> dict[str, object]:
    """A Subscriber waiting for postures at 64 Hz on loopback: the microseconds from the
    send to ``recv_frame`` returning the frame, with its single-socket blocking receive
    (a receive timeout) and with the poll then receive it replaced, ``blocks`` blocks of
    ``per_block`` postures each, alternated (the medians of the blocks)."""
    ctx = zmq.Context()
    pub = ctx.socket(zmq.XPUB)
    pub.linger = 0
    endpoint = f"tcp://127.0.0.1:{pub.bind_to_random_port('tcp://127.0.0.1')}"
    encoder = PostureEncoder("alice")
    sub = Subscriber(endpoint, agents=["alice"], topics=["posture"], keep_all=True, context=ctx)
    pub.poll(5000)
    pub.recv()  # subscribed
    runs: dict[str, list[float]] = {"blocking_recv": [], "poll_then_recv": []}
    loads = []
    try:
        for _ in range(blocks):
            loads.append(round(os.getloadavg()[0], 2))
            for name in runs:
                single = sub._sockets[0] if name == "blocking_recv" else None
                sub._single = single  # None: the poller path, as before
                got: list[int] = []

                def receive(got: list[int] = got) -> None:
                    while len(got) < per_block:
                        if sub.recv_frame(1.0) is None:
                            return
                        got.append(time.monotonic_ns())

                thread = threading.Thread(target=receive)
                thread.start()
                sent = []
                for i in range(per_block):
                    frame = encoder.encode(make_posture(i, False))
                    time.sleep(1 / 64)
                    sent.append(time.monotonic_ns())
                    pub.send(frame)
                thread.join(10)
                lat = np.array(got[10:]) - np.array(sent[10:len(got)])
                runs[name].append(float(np.median(lat)) / 1e3)
    finally:
        sub.close()
        pub.close(linger=0)
        ctx.term()
    return {
        "postures_per_block": per_block,
        "load_1min_per_block": loads,
        **{f"{name}_us_median_per_block": [round(x, 1) for x in v] for name, v in runs.items()},
        **{f"{name}_us_median": round(float(np.median(v)), 1) for name, v in runs.items()},
    }


class _GeneralDecoder:
    """What ``Subscriber`` decoded with before the template decoder: ``codec.decode``."""

    def __init__(self, max_size: int) -> None:
        self.max_size = max_size

    def decode(self, frame: bytes) -> codec.Decoded:
        return codec.decode(frame, self.max_size)


def make_sensors(seq: int, n: int = 12) -> SensorsMessage:
    rng = np.random.default_rng(seq)
    q = rng.normal(size=(n, 4))
    now = time.monotonic_ns()
    return SensorsMessage(
        device="flock", seq=seq, orientations=q / np.linalg.norm(q, axis=1, keepdims=True),
        valid=np.ones(n, bool), positions=rng.uniform(-1, 1, (n, 3)), device_time=seq / 64,
        stamps=Stamps(receive_ns=now - 100, decode_ns=now - 50, publish_ns=now,
                      publish_wall_ns=time.time_ns()))


class _GeneralEncoder:
    """What ``Publisher.posture`` encoded with before the template: ``codec.encode``."""

    def __init__(self, agent: str) -> None:
        self.topic = f"posture.{agent}"
        self.prefix = self.topic.encode() + b"\0"

    encode = staticmethod(codec.encode)

    @staticmethod
    def encode_live(*parts: object) -> None:
        """Never the template: ``Publisher.posture`` builds the message and encodes it."""
        return None


#: bytes written between two postures in the cold variant: more than the caches hold
_EVICT_BYTES = 8 << 20


def _publish_cpu_us(pub: Publisher, joints: bool, postures: int, cold: bool = False,
                    idle: bool = False) -> float:
    """Publishing-thread CPU microseconds per ``Publisher.posture`` call. ``cold``: the
    caches evicted before each call (the daemon publishes one posture per 64 Hz frame,
    between them other work), only the calls themselves timed; ``idle``: 1/64 s asleep
    before each call instead (see ``idle_us_per_call``)."""
    rng = np.random.default_rng(1)
    dofs = rng.uniform(-1, 1, (64, N_DOF))
    joint_sets = rng.uniform(-1, 1, (64, N_NODES, 3)) if joints else None
    gm = np.eye(4)
    gm[:3, 3] = [0.1, 0.9, 0.2]
    actions = [ActionInfo("mocap", "live_mocap", "active", 1.0),
               ActionInfo("breathing", "breathing", "active", 0.3)]
    evict = np.zeros(_EVICT_BYTES // 8) if cold or idle else None
    spent = 0
    start = time.thread_time_ns()
    for i in range(postures):
        if evict is not None:
            if idle:
                time.sleep(1 / 64)
            else:
                evict += 1.0
            start = time.thread_time_ns()
        now = time.monotonic_ns()
        stamps = Stamps(sample_ns=now - 5000, receive_ns=now - 4000, decode_ns=now - 3000,
                        solve_ns=now - 2000, blend_ns=now - 1000)
        pub.posture("alice", 1, dofs[i % 64], gm,
                    None if joint_sets is None else joint_sets[i % 64], actions, stamps)
        if evict is not None:
            spent += time.thread_time_ns() - start
    if evict is None:
        spent = time.thread_time_ns() - start
    return spent / postures / 1e3


def bench_publish(joints: bool, postures: int = 4000, pairs: int = 5,
                  cold: bool = False, idle: bool = False) -> dict[str, object]:
    """``Publisher.posture`` CPU per posture, general encoder vs template, ``pairs``
    alternating runs of ``postures`` each into a draining loopback subscriber."""
    ctx = zmq.Context()
    pub = Publisher.bind(ctx, "tcp://127.0.0.1:*", send_hwm=100000)
    endpoint = pub.socket.getsockopt_string(zmq.LAST_ENDPOINT)
    sub = ctx.socket(zmq.SUB)
    sub.linger = 0
    sub.subscribe(b"posture.alice")
    sub.connect(endpoint)
    deadline = time.monotonic() + 10
    while not pub.subscriptions() and time.monotonic() < deadline:
        time.sleep(0.01)
    stop = threading.Event()

    def drain() -> None:
        while not stop.is_set():
            if sub.poll(50):
                while sub.poll(0):
                    sub.recv()

    thread = threading.Thread(target=drain, daemon=True)
    thread.start()
    runs: dict[str, list[float]] = {"general": [], "template": []}
    loads = []
    try:
        for _ in range(pairs):
            loads.append(round(os.getloadavg()[0], 2))
            for name in ("general", "template"):
                pub._posture_encoders["alice"] = (
                    _GeneralEncoder("alice") if name == "general" else PostureEncoder("alice"))
                runs[name].append(_publish_cpu_us(pub, joints, postures, cold, idle))
    finally:
        stop.set()
        thread.join(5)
        sub.close(linger=0)
        pub.close()
        ctx.term()
    general, template = float(np.median(runs["general"])), float(np.median(runs["template"]))
    return {
        "postures_per_run": postures,
        "caches": ("1/64 s asleep before each posture" if idle
                   else "evicted before each posture" if cold else "hot"),
        "load_1min_per_pair": loads,
        "general_cpu_us_per_posture_runs": [round(x, 2) for x in runs["general"]],
        "template_cpu_us_per_posture_runs": [round(x, 2) for x in runs["template"]],
        "general_cpu_us_per_posture_median": round(general, 2),
        "template_cpu_us_per_posture_median": round(template, 2),
        "saved_us_per_posture": round(general - template, 2),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=20000)
    parser.add_argument("--out", type=Path, default=result_path("protocol"))
    args = parser.parse_args()
    report = {
        "benchmark": "protocol",
        "python": platform.python_version(),
        "zmq": zmq.zmq_version(),
        "cpus": os.cpu_count(),
        "posture_128dof": bench_codec(joints=False),
        "posture_128dof_with_joints": bench_codec(joints=True),
        "sensors_12": bench_sensors_codec(),
        "encoders_cold": bench_encoders_cold(),
        "subscriber_decode": bench_subscriber_decode(),
        "subscriber_wait": bench_subscriber_wait(),
        "publish_128dof": bench_publish(joints=False),
        "publish_128dof_with_joints": bench_publish(joints=True),
        "publish_128dof_cold": bench_publish(joints=False, postures=800, cold=True),
        "publish_128dof_with_joints_cold": bench_publish(joints=True, postures=800, cold=True),
        "publish_128dof_idle": bench_publish(joints=False, postures=200, pairs=3, idle=True),
        "pubsub_128dof": bench_pubsub(args.messages, joints=False),
        "pubsub_128dof_with_joints": bench_pubsub(args.messages, joints=True),
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
