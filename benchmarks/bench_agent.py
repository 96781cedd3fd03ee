"""Agent update per frame: 4 active actions on the 128-DOF humanoid, with forward kinematics.

Measures the median wall time and CPU time of this thread (``time.thread_time``: on a
shared machine the wall clock also counts other processes' turns) of ``Agent.update``
(execute the actions, Equation-1 blending, GM blending, forward kinematics of the whole
humanoid) for one agent, the same without forward kinematics (to separate the
meta-controller's share), one agent playing one clip over the whole body and its
location at full weight (the daemon's usual frame: one live-mocap action), the same clip
with breathing and a nod added on top (the layered frame), and one frame
of 100 agents (one ``Agent.update`` each, and ``update_agents``: the FK batched, when that
exists). The machine is shared: the best
median of ten blocks of frames is reported too, as the figure least moved by other
processes. Cold figures: the single agent, the clip agent and the layered one with one
frame every
1/64 s (the daemon's rate, where caches are evicted between frames), CPU time per frame
(``--cold-frames N``, 0 skips them). Writes ``benchmarks/results/latest/agent.json``
and prints it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

from _results import result_path

from mocapd.animation.agent import Agent

try:
    from mocapd.animation.agent import update_agents
except ImportError:  # a checkout from before the batch API: per agent only
    update_agents = None
from mocapd.models.humanoid import build_humanoid

RESULTS = result_path("agent")
DT = 1.0 / 120.0
#: the cold figures' frame interval (a 64 Hz tracker)
COLD_DT = 1.0 / 64.0


class _NoKinematics:
    """Stands in for the kinematic state to time the meta-controller alone."""

    def __init__(self, skeleton: Any) -> None:
        pass

    def update(self, dof: Any, gm: Any) -> None:
        pass


def make_agent(name: str, skeleton: Any, kinematics: Any = None) -> Agent:
    agent = Agent(name, skeleton, kinematics=kinematics)
    agent.create_action("oscillate", "arm", parts=["L_U_ARM", "L_L_ARM"], amplitude=0.4)
    agent.create_action("breathing", "breath")
    agent.create_action("nod", "nod", count=0)
    agent.create_action("spin", "spin", speed=0.5)
    for name in ("arm", "nod", "spin", "breath"):
        agent.start(name, duration=0.0)
    agent.update(0.0)
    assert len(agent.active_actions()) == 4
    return agent


def make_clip_agent(name: str, skeleton: Any) -> Agent:
    """One keyframe action (the shipped ``sway`` clip, looped) driving every DOF and the
    location at full weight."""
    agent = Agent(name, skeleton)
    agent.create_action("keyframe", "clip", clip="sway", loop=True)
    agent.start("clip", duration=0.0)
    agent.update(0.0)
    return agent


def make_layered_clip_agent(name: str, skeleton: Any) -> Agent:
    """:func:`make_clip_agent` with breathing and an endless nod added on top (the
    daemon's layered frame: one mover and two added actions)."""
    agent = make_clip_agent(name, skeleton)
    agent.create_action("breathing", "breath")
    agent.create_action("nod", "nod", count=0)
    agent.start("breath", duration=0.0)
    agent.start("nod", duration=0.0, mode="added")
    agent.update(agent.time + DT)
    return agent


def time_frames(agents: list[Agent], frames: int, cpu: list[float] | None = None,
                batched: bool = False) -> list[float]:
    """Wall time in microseconds of each frame (all ``agents`` updated once); the CPU
    time of each goes to ``cpu`` when given. ``batched``: through ``update_agents``."""
    out = []
    t = max(agent.time or 0.0 for agent in agents)  # agent clocks only go forward
    for _ in range(frames):
        t += DT
        start = time.perf_counter_ns()
        start_cpu = time.thread_time_ns()
        if batched:
            update_agents(agents, t)
        else:
            for agent in agents:
                agent.update(t)
        if cpu is not None:
            cpu.append((time.thread_time_ns() - start_cpu) / 1000.0)
        out.append((time.perf_counter_ns() - start) / 1000.0)
    return out


def cold_frames_cpu(agent: Agent, frames: int) -> list[float]:
    """CPU microseconds of each of ``frames`` updates of ``agent``, one every
    :data:`COLD_DT` (slept between them: every frame runs with cold caches)."""
    out = []
    t = agent.time or 0.0
    for _ in range(frames):
        t += COLD_DT
        time.sleep(COLD_DT)
        start = time.thread_time_ns()
        agent.update(t)
        out.append((time.thread_time_ns() - start) / 1000.0)
    return out


def _best_block_median(samples: list[float], blocks: int = 10) -> float:
    """The smallest of the medians of ``blocks`` consecutive runs of samples."""
    size = len(samples) // blocks
    return round(min(statistics.median(samples[i * size:(i + 1) * size])
                     for i in range(blocks)), 1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cold-frames", type=int, default=300,
                        help="frames of each cold figure (one every 1/64 s; 0: none)")
    args = parser.parse_args(argv)
    skeleton = build_humanoid()
    one = make_agent("a0", skeleton)
    time_frames([one], 200)  # warm up
    single_cpu: list[float] = []
    single = time_frames([one], 3000, single_cpu)
    bare = make_agent("bare", skeleton, kinematics=_NoKinematics)
    time_frames([bare], 200)
    no_fk_cpu: list[float] = []
    no_fk = time_frames([bare], 3000, no_fk_cpu)
    clip = make_clip_agent("clip", skeleton)
    time_frames([clip], 200)
    clip_cpu: list[float] = []
    clip_frames = time_frames([clip], 3000, clip_cpu)
    layered = make_layered_clip_agent("layered", skeleton)
    time_frames([layered], 200)
    layered_cpu: list[float] = []
    layered_frames = time_frames([layered], 3000, layered_cpu)
    crowd = [make_agent(f"a{i}", skeleton) for i in range(100)]
    time_frames(crowd, 5)
    hundred_cpu: list[float] = []
    hundred = time_frames(crowd, 100, hundred_cpu)
    batched_cpu: list[float] = []
    if update_agents is not None:
        time_frames(crowd, 5, batched=True)
        time_frames(crowd, 100, batched_cpu, batched=True)
    cold = cold_frames_cpu(one, args.cold_frames) if args.cold_frames > 0 else []
    cold_clip = cold_frames_cpu(clip, args.cold_frames) if args.cold_frames > 0 else []
    cold_layered = (cold_frames_cpu(layered, args.cold_frames) if args.cold_frames > 0
                    else [])
    result = {
        "actions": ["oscillate (L_U_ARM + L_L_ARM)", "breathing (added)", "nod", "spin (GM)"],
        "dof": skeleton.n_dof,
        "nodes": skeleton.n_nodes,
        "agent_frame_median_us": round(statistics.median(single), 1),
        "agent_frame_p99_us": round(sorted(single)[int(0.99 * len(single))], 1),
        # the least disturbed figure on a shared machine: the best median of 10 blocks
        "agent_frame_best_block_median_us": _best_block_median(single),
        "agent_frame_without_fk_median_us": round(statistics.median(no_fk), 1),
        "agent_frame_without_fk_best_block_median_us": _best_block_median(no_fk),
        # one action over the whole body and the location, at full weight, with FK
        "one_clip_frame_median_us": round(statistics.median(clip_frames), 1),
        "one_clip_frame_best_block_median_us": _best_block_median(clip_frames),
        "one_clip_frame_cpu_best_us": round(min(clip_cpu), 1),
        # the same clip with breathing and a nod added on top
        "layered_clip_frame_median_us": round(statistics.median(layered_frames), 1),
        "layered_clip_frame_best_block_median_us": _best_block_median(layered_frames),
        "layered_clip_frame_cpu_best_us": round(min(layered_cpu), 1),
        "agents_100_frame_median_us": round(statistics.median(hundred), 1),
        "agents_100_per_agent_median_us": round(statistics.median(hundred) / 100, 1),
        # CPU time of this thread (what other processes' turns do not inflate)
        "agent_frame_cpu_median_us": round(statistics.median(single_cpu), 1),
        "agent_frame_cpu_best_block_median_us": _best_block_median(single_cpu),
        "agent_frame_cpu_best_us": round(min(single_cpu), 1),
        "agent_frame_without_fk_cpu_median_us": round(statistics.median(no_fk_cpu), 1),
        "agent_frame_without_fk_cpu_best_us": round(min(no_fk_cpu), 1),
        "agents_100_per_agent_cpu_median_us": round(statistics.median(hundred_cpu) / 100, 1),
        "agents_100_per_agent_cpu_best_us": round(min(hundred_cpu) / 100, 1),
        "agents_100_batched_per_agent_cpu_median_us": round(
            statistics.median(batched_cpu) / 100, 1) if batched_cpu else None,
        "agents_100_batched_per_agent_cpu_best_us": round(
            min(batched_cpu) / 100, 1) if batched_cpu else None,
        # one frame every 1/64 s (cold caches), CPU time; None with --cold-frames 0
        "agent_frame_cold_cpu_median_us": round(statistics.median(cold), 1) if cold else None,
        "agent_frame_cold_cpu_best_us": round(min(cold), 1) if cold else None,
        "one_clip_frame_cold_cpu_median_us": round(statistics.median(cold_clip), 1)
        if cold_clip else None,
        "one_clip_frame_cold_cpu_best_us": round(min(cold_clip), 1) if cold_clip else None,
        "layered_clip_frame_cold_cpu_median_us": round(statistics.median(cold_layered), 1)
        if cold_layered else None,
        "layered_clip_frame_cold_cpu_best_us": round(min(cold_layered), 1)
        if cold_layered else None,
        "frames": {"single": len(single), "one_clip": len(clip_frames),
                   "layered_clip": len(layered_frames),
                   "hundred": len(hundred), "cold": len(cold)},
        # the machine is shared: its load when the figures were taken
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
