"""Many agents on one core: 100 agents at 120 Hz, 1000 at 30 Hz.

Each agent runs the four actions of ``bench_agent.py`` (oscillate, breathing added, nod,
spin on the location) on the 128-DOF humanoid. A frame updates every agent once, two
ways: one ``Agent.update`` per agent, and ``update_agents`` (the same frames, the
forward kinematics of all agents as one batch). Per agent-frame CPU time of this thread
(``time.thread_time``: on a shared machine the wall clock counts other processes'
turns), median and best over the frames, and the share of one core the crowd takes at
its rate (``per agent-frame x agents x rate``). ``--cold``: each frame after a sleep of
one frame interval, as at the crowd's real rate (caches evicted between frames).
Writes ``benchmarks/results/latest/many_agents.json``.
Run: ``.venv/bin/python benchmarks/bench_many_agents.py [--frames N] [--cold]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from typing import Any

import numpy as np
from _results import result_path
from bench_agent import make_agent

from mocapd.animation.agent import Agent

try:
    from mocapd.animation.agent import update_agents
except ImportError:  # a checkout from before the batch API: per agent only
    update_agents = None
from mocapd.models.humanoid import build_humanoid

RESULTS = result_path("many_agents")
#: (agents, frame rate in Hz)
CROWDS = ((100, 120.0), (1000, 30.0))


def _frames_cpu_us(agents: list[Agent], rate: float, frames: int, batched: bool,
                   t: float, cold: bool = False) -> tuple[list[float], float]:
    """Per agent-frame CPU microseconds of each frame, and the clock after them;
    ``cold``: a sleep of one frame interval before each."""
    out = []
    for _ in range(frames):
        t += 1.0 / rate
        if cold:
            time.sleep(1.0 / rate)
        start = time.thread_time_ns()
        if batched:
            update_agents(agents, t)
        else:
            for agent in agents:
                agent.update(t)
        out.append((time.thread_time_ns() - start) / 1e3 / len(agents))
    return out, t


def _crowd(count: int, rate: float, frames: int, cold: bool = False) -> dict[str, Any]:
    skeleton = build_humanoid()
    agents = [make_agent(f"a{i}", skeleton) for i in range(count)]
    t = 0.0
    _, t = _frames_cpu_us(agents, rate, 3, False, t)   # warm up both paths
    batched = update_agents is not None
    if batched:
        _, t = _frames_cpu_us(agents, rate, 3, True, t)
    one, batch = [], []
    for _ in range(frames):  # interleaved, so that both see the same load
        sample, t = _frames_cpu_us(agents, rate, 1, False, t, cold)
        one += sample
        if batched:
            sample, t = _frames_cpu_us(agents, rate, 1, True, t, cold)
            batch += sample
    result: dict[str, Any] = {"agents": count, "rate_hz": rate, "frames": frames,
                              "cold": cold}
    for key, samples in (("per_agent", one), ("batched", batch)):
        if not samples:
            continue
        median = statistics.median(samples)
        result[key] = {
            "agent_frame_cpu_median_us": round(median, 1),
            "agent_frame_cpu_best_us": round(min(samples), 1),
            "core_share_median": round(median * count * rate / 1e6, 3),
        }
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames per crowd and path")
    parser.add_argument("--cold", action="store_true",
                        help="sleep one frame interval before each frame")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()[0]
    crowds = [_crowd(count, rate, max(2, args.frames if count <= 100 else args.frames // 4),
                     args.cold)
              for count, rate in CROWDS]
    result = {
        "benchmark": "many agents, 4 actions each + FK, 128-DOF humanoid",
        "timer": "time.thread_time (CPU time of the benchmark thread)",
        "crowds": crowds,
        "load_average_1min": {"before": round(load_before, 2),
                              "after": round(os.getloadavg()[0], 2)},
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
