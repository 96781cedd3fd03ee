"""The paper's section 4 on one agent frame: walk + reach + live mocap + floor contact + an
attachment.

One humanoid runs a calibrated live-mocap action fed a 12-sensor frame every frame
(priority 0), a walk taking the legs and the location over (priority 1, dynamic
location mode) and a reach of the right arm (priority 2), with floor contact; a box is
carried by its right hand (an attachment: the box agent follows the hand in the same
frame). Measured: the median and p99 wall time of one frame of the humanoid (actions,
blending, corrections, forward kinematics), of the box that follows it, and of both
(the scene). Also each correction's share, timed by leaving it out. The machine is
shared: the best median of ten blocks is reported too. Writes
``benchmarks/results/latest/versatile.json``.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from typing import Any

import numpy as np
from _results import result_path

from mocapd.animation.agent import Agent
from mocapd.animation.attachment import Scene
from mocapd.animation.floor_contact import FloorContact
from mocapd.drivers.frame import SensorFrame
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.placement import load_profile
from mocapd.models.humanoid import build_humanoid
from mocapd.models.objects import load_object

RESULTS = result_path("versatile")
DT = 1.0 / 120.0
FRAMES = 3000


def _scene(floor: bool = True, attached: bool = True) -> tuple[Scene, Any, list[SensorFrame]]:
    skeleton = build_humanoid()
    segments = load_profile("default-12").segments
    human = Agent("human", skeleton)
    if floor:
        human.corrections.append(FloorContact(skeleton))
    live = human.create_action("live-mocap", "live")
    pos, quat = segment_poses(skeleton, skeleton.rest_dof[None], skeleton.rest_gm[None],
                              segments)
    valid = np.ones(len(segments), dtype=bool)
    calibrator = live.calibrate(window_s=0.05)
    k = 0
    while calibrator.result is None:
        live.feed(SensorFrame("tracker", k, pos[0], quat[0], valid, int(k * 1e7)))
        k += 1
    human.create_action("walk", "walk", speed=1.0)
    human.create_action("reach", "reach", side="right", target=(0.3, 1.3, 0.4))
    human.start("live", duration=0.0, t=0.0)
    human.start("walk", duration=0.0, t=0.0, priority=1, location="dynamic")
    human.start("reach", duration=0.0, t=0.0, priority=2)
    box = Agent("box", load_object("box"))
    scene = Scene([human, box])
    scene.update(0.0)
    if attached:
        scene.attach("human", "r_hand", "box")
    frames = [SensorFrame("tracker", i, pos[0], quat[0], valid, int(1e9 + i * DT * 1e9))
              for i in range(FRAMES)]
    return scene, live, frames


def _time(scene: Scene, live: Any, frames: list[SensorFrame], t0: float
          ) -> tuple[list[float], list[float]]:
    human, box = scene.agents["human"], scene.agents["box"]
    human_us, box_us = [], []
    for i, frame in enumerate(frames):
        t = t0 + i * DT
        live.feed(frame)
        a = time.perf_counter_ns()
        human.update(t)
        b = time.perf_counter_ns()
        box.update(t)
        c = time.perf_counter_ns()
        human_us.append((b - a) / 1000.0)
        box_us.append((c - b) / 1000.0)
    return human_us, box_us


def _stats(samples: list[float]) -> dict[str, float]:
    s = sorted(samples)
    size = len(samples) // 10
    best = min(statistics.median(samples[i * size:(i + 1) * size]) for i in range(10))
    return {"median_us": round(statistics.median(s), 1),
            "p99_us": round(s[int(0.99 * (len(s) - 1))], 1),
            "best_block_median_us": round(best, 1)}


def measure() -> dict[str, Any]:
    load_before = os.getloadavg()
    scene, live, frames = _scene()
    _time(scene, live, frames[:200], 0.1)  # warm up
    human_us, box_us = _time(scene, live, frames, 10.0)
    both = [h + b for h, b in zip(human_us, box_us, strict=True)]
    bare, bare_live, bare_frames = _scene(floor=False, attached=False)
    _time(bare, bare_live, bare_frames[:200], 0.1)
    no_floor_us, _ = _time(bare, bare_live, bare_frames, 10.0)
    human_stats = _stats(human_us)
    return {
        "actions": ["live-mocap (12 sensors, priority 0)", "walk (priority 1, dynamic)",
                    "reach (right arm, priority 2)"],
        "corrections": ["floor contact", "attachment (box carried by the right hand)"],
        "humanoid_frame": human_stats,
        "carried_box_frame": _stats(box_us),
        "scene_frame": _stats(both),
        "humanoid_frame_without_floor_contact": _stats(no_floor_us),
        "aim_us": 150,
        "load_average_1min": {"before": round(load_before[0], 2),
                              "after": round(os.getloadavg()[0], 2)},
    }


def main() -> int:
    result = measure()
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
