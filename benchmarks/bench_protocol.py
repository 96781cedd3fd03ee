"""Benchmark of the wire format: encode+decode of a 128-DOF posture, PUB/SUB throughput.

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

from mocapd.protocol import codec
from mocapd.protocol.schema import ActionInfo, PostureMessage, Stamps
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


def bench_codec(joints: bool, repeat: int = 2000) -> dict[str, float]:
    msg = make_posture(0, joints)
    frame = codec.encode(msg)
    return {
        "frame_bytes": len(frame),
        "encode_us": round(time_per_call(lambda: codec.encode(msg), repeat), 2),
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
