"""``mocapd animate``: render a scenario file to BVH, JSON lines and a picture (the offline
demo)."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import numpy as np

from mocapd.animation.agent import Agent
from mocapd.animation.kinematics import forward_kinematics
from mocapd.cli._common import (
    WholeFiles,
    fail,
    figure_problem,
    new_output_problem,
    non_negative_float,
    positive_float,
    positive_int,
    target_rig,
)
from mocapd.io.bvh import BvhError, write_bvh
from mocapd.io.jsonl import PostureJsonlWriter
from mocapd.scenario.animate import Rendering, render
from mocapd.scenario.script import (
    Scenario,
    ScenarioError,
    check_timeline,
    frame_count,
    load_scenario,
)

COMMAND = "animate"
HELP = "render a scenario (agents, actions, timeline) to BVH and JSON lines"
DESCRIPTION = (
    "Render a scenario file: its agents' actions blended along its timeline of "
    "commands. Writes the chosen agent as BVH (--bvh, centimetres), as a skinned glTF "
    "2.0 binary (--gltf, .glb) and JSON lines "
    "(--jsonl: per frame the time, DOF vector, GM matrix and each action's weights) "
    "and as a picture (--png: stick-figure frames above each action's weight curve; "
    "needs matplotlib, pip install 'mocapd[plot]'). An existing output file is kept "
    "unless --overwrite is given; the outputs appear whole once the render is done (a "
    "render that fails leaves the old files). SCENARIO is a file or the name of a shipped scenario "
    "('demo'). The whole file and the timeline at the render rate are checked first: a "
    "bad scenario exits with code 2 and file:line: key: message lines, before anything "
    "is written."
)

#: Renders of more frames than this show progress on stderr.
_PROGRESS_FROM = 2000

#: Stick figures in a --png strip unless --png-frames says otherwise.
PNG_FRAMES = 8


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", metavar="SCENARIO",
                        help="scenario TOML file, or a shipped scenario name (demo)")
    parser.add_argument("--rate", type=positive_float, default=None,
                        help="frames per second (default: the scenario's rate, else 120)")
    parser.add_argument("--duration", type=non_negative_float, default=None, metavar="S",
                        help="seconds to render (default: the scenario's duration)")
    parser.add_argument("--agent", default=None, metavar="NAME",
                        help="the agent to write (default: the first one)")
    parser.add_argument("--bvh", type=Path, default=None, metavar="FILE",
                        help="write the agent's motion as BVH")
    parser.add_argument("--target", default=None, metavar="RIG",
                        help="write --bvh on this rig (mixamo, unity, unreal, cmu or a rig "
                             "map .toml; docs/outputs.md)")
    parser.add_argument("--gltf", type=Path, default=None, metavar="FILE",
                        help="write the agent's motion as a skinned glTF 2.0 binary (.glb; "
                             "docs/gltf.md)")
    parser.add_argument("--jsonl", type=Path, default=None, metavar="FILE",
                        help="write one JSON line per frame (time, DOF, GM, weights)")
    parser.add_argument("--png", type=Path, default=None, metavar="FILE",
                        help="draw the agent as a strip of stick figures above each action's "
                             "weight over time (.png, .svg or .pdf; needs matplotlib)")
    parser.add_argument("--png-frames", type=positive_int, default=PNG_FRAMES, metavar="N",
                        help=f"stick figures in the --png strip (default {PNG_FRAMES})")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace existing --bvh, --gltf, --jsonl and --png files")
    parser.add_argument("--check", action="store_true",
                        help="only check the scenario (file and timeline), render nothing")
    parser.add_argument("--quiet", action="store_true", help="no summary on stderr")


def _bad_number(value: float | None, name: str, minimum: float) -> str | None:
    if value is not None and not (math.isfinite(value) and value >= minimum):
        return f"--{name} must be a number >= {minimum:g}, got {value!r}"
    return None


class _Progress:
    """Progress on stderr: redrawn in place on a terminal, a line per quarter otherwise."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.tty = sys.stderr.isatty()
        self.shown = 0

    def __call__(self, done: int, total: int) -> None:
        pct = 100 * done // total
        if self.tty:
            if pct != self.shown:
                print(f"\r{self.label}: {done}/{total} frames ({pct}%)", end="",
                      file=sys.stderr, flush=True)
        elif pct // 25 > self.shown // 25 and pct < 100:
            print(f"{self.label}: {done}/{total} frames ({pct}%)", file=sys.stderr, flush=True)
        self.shown = pct

    def finish(self) -> None:
        if self.tty:
            print("\r\033[K", end="", file=sys.stderr, flush=True)


class StripRecorder:
    """What ``--png`` draws, taken from the agent as the render plays: every frame's
    effective weights (``Agent.effective_weights``) and the node positions of the
    ``frames`` chosen for the stick figures."""

    def __init__(self, frames: list[int]) -> None:
        self.frames = set(frames)
        self.times: list[float] = []
        self.weights: list[dict[str, float]] = []
        self.frame_times: list[float] = []
        self.points: list[np.ndarray] = []
        self.kinds: dict[str, str] = {}
        self.parents: np.ndarray | None = None

    def __call__(self, frame: int, t: float, agent: Agent) -> None:
        self.times.append(t)
        self.weights.append(agent.effective_weights())
        if frame in self.frames:
            posture = agent.posture
            world = forward_kinematics(agent.skeleton, posture.dof, posture.gm)
            self.frame_times.append(t)
            self.points.append(np.array(world[:, :3, 3]))
            self.parents = np.asarray(agent.skeleton.parents)
            self.kinds = {name: action.kind for name, action in agent.actions.items()}

    def curves(self) -> dict[str, np.ndarray]:
        """Per action (in the agent's order), its effective weight at every frame."""
        names = list(dict.fromkeys(n for row in self.weights for n in row))
        return {n: np.array([row.get(n, 0.0) for row in self.weights]) for n in names}

    def draw(self, path: Path, title: str) -> Path:
        from mocapd.plots.strip import action_strip_figure

        assert self.parents is not None, "no frame was recorded"
        return action_strip_figure(path, frame_times=np.array(self.frame_times),
                                   points=np.array(self.points), parents=self.parents,
                                   times=np.array(self.times), weights=self.curves(),
                                   kinds=self.kinds, title=title)


def strip_frames(n_frames: int, count: int) -> list[int]:
    """``count`` frame indices spread evenly from the first frame to the last."""
    return sorted({round(float(i)) for i in np.linspace(0, n_frames - 1, min(count, n_frames))})


def _summary(scenario: Scenario, result: Rendering, written: list[str]) -> str:
    lines = [f"animate: {scenario.path}: agent {result.agent!r} ({result.skeleton.name}), "
             f"{result.n_frames} frames at {result.rate:g} Hz, {result.duration:.3f} s of "
             f"motion, rendered in {result.seconds:.2f} s"]
    for name, span in result.spans.items():
        if span.first is None:
            lines.append(f"  {name} ({span.kind}): never contributed")
        else:
            lines.append(f"  {name} ({span.kind}): {span.first:.3f} s to {span.last:.3f} s, "
                         f"peak weight {span.peak:.2f}")
    if result.faults:
        lines.append("  faults: " + ", ".join(f"{k} {v}" for k, v in sorted(result.faults.items())))
    lines.append("  wrote " + (", ".join(written) if written
                               else "nothing (no --bvh/--gltf/--jsonl/--png)"))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    for problem in (_bad_number(args.rate, "rate", 1.0),
                    _bad_number(args.duration, "duration", 0.0)):
        if problem:
            return fail(problem, 2)
    try:
        scenario = load_scenario(args.scenario)
        spec = scenario.agent(args.agent)
    except ScenarioError as exc:
        print(exc, file=sys.stderr)
        return fail(f"bad scenario ({len(exc.errors)} error(s))", 2)
    except KeyError as exc:
        return fail(str(exc.args[0]), 2)
    rate = scenario.rate if args.rate is None else args.rate
    duration = scenario.duration if args.duration is None else args.duration
    if args.bvh is not None:
        try:  # a skeleton BVH cannot express is refused before rendering
            write_bvh(os.devnull, spec.skeleton, spec.skeleton.rest_dof,
                      spec.skeleton.rest_gm, 1.0 / rate)
        except BvhError as exc:
            return fail(f"--bvh: agent {spec.name!r}: {exc}", 2)
    if args.gltf is not None:
        from mocapd.io.retarget_bones import bones_available

        problem = bones_available(spec.skeleton)
        if problem:
            return fail(f"--gltf: agent {spec.name!r}: {problem}", 2)
    if args.target is not None and args.bvh is None:
        return fail("--target needs --bvh", 2)
    target, problem = target_rig(args.target)
    if problem:
        return fail(problem, 2)
    if target is not None:
        from mocapd.io.retarget import Retargeter

        try:
            Retargeter(spec.skeleton, target)
        except BvhError as exc:
            return fail(f"--target: {exc}", 2)
    if args.png_frames < 1:
        return fail(f"--png-frames must be >= 1, got {args.png_frames}", 2)
    outputs = (("--bvh", args.bvh), ("--gltf", args.gltf), ("--jsonl", args.jsonl),
               ("--png", args.png))
    for option, path in outputs:
        problem = None if path is None else new_output_problem(path, args.overwrite)
        if problem:
            return fail(f"{option}: {problem}", 2)
    problem = None if args.png is None else figure_problem("--png", args.png)
    if problem:
        return fail(problem, 2)
    if args.check:
        try:
            check_timeline(scenario, rate, duration)
        except ScenarioError as exc:
            print(exc, file=sys.stderr)
            return fail(f"bad scenario ({len(exc.errors)} error(s))", 2)
        if not args.quiet:
            print(f"animate: {scenario.path}: ok ({len(scenario.agents)} agent(s), "
                  f"{len(scenario.timeline)} command(s), {duration:g} s)", file=sys.stderr)
        return 0

    # Each output is written beside its file and moved over it once every one is done:
    # a render that fails (or Ctrl-C) leaves the old files, never a part of one.
    with WholeFiles() as files:
        parts = {option: files.part(path) for option, path in
                 (("--jsonl", args.jsonl), ("--bvh", args.bvh), ("--png", args.png))
                 if path is not None}
        writer: PostureJsonlWriter | None = None
        progress = None
        if not args.quiet and frame_count(duration, rate) > _PROGRESS_FROM:
            progress = _Progress(f"animate {spec.name}")

        strip = (StripRecorder(strip_frames(frame_count(duration, rate), args.png_frames))
                 if args.png is not None else None)

        def write_frame(frame: int, t: float, agent: Agent) -> None:
            nonlocal writer
            if strip is not None:
                strip(frame, t, agent)
            if args.jsonl is None:
                return
            if writer is None:  # opened at the first frame: nothing is written for a bad file
                writer = PostureJsonlWriter(parts["--jsonl"], agent, rate, str(scenario.path))
            writer.write_frame(frame, t, agent)

        try:
            result = render(scenario, rate, duration, spec.name,
                            on_frame=write_frame if args.jsonl or strip else None,
                            progress=progress,
                            keep_frames=args.bvh is not None or args.gltf is not None)
        except ScenarioError as exc:
            print(exc, file=sys.stderr)
            return fail(f"bad scenario ({len(exc.errors)} error(s))", 2)
        except OSError as exc:
            where = exc.filename if exc.filename not in (None, str(parts.get("--jsonl"))) \
                else args.jsonl
            return fail(f"cannot write {where}: {exc.strerror or exc}", 1)
        finally:
            if progress is not None:
                progress.finish()
            if writer is not None:
                writer.close()
        written = []
        if args.jsonl is not None:
            written.append(f"{args.jsonl} ({result.n_frames} lines + header)")
        if args.bvh is not None:
            try:
                if target is not None:
                    from mocapd.io.retarget import write_bvh_target

                    write_bvh_target(parts["--bvh"], result.skeleton, result.dof, result.gm,
                                     1.0 / rate, target)
                else:
                    write_bvh(parts["--bvh"], result.skeleton, result.dof, result.gm, 1.0 / rate)
            except OSError as exc:
                return fail(f"cannot write {args.bvh}: {exc.strerror or exc}", 1)
            written.append(f"{args.bvh} ({result.n_frames} frames)")
        if args.gltf is not None:
            from mocapd.io.gltf import write_gltf

            try:
                gltf = write_gltf(args.gltf, result.skeleton, result.dof, result.gm,
                                  result.times, name=result.agent,
                                  overwrite=args.overwrite)
            except OSError as exc:
                return fail(f"cannot write {args.gltf}: {exc.strerror or exc}", 1)
            except ValueError as exc:
                return fail(f"--gltf: {exc}", 1)
            written.append(f"{args.gltf} ({gltf.frames} frames, {gltf.bones} bones)")
        if strip is not None:
            try:
                strip.draw(parts["--png"], f"{Path(scenario.path).name}: agent "
                                           f"{result.agent!r}, {result.n_frames} frames at "
                                           f"{rate:g} Hz")
            except OSError as exc:
                return fail(f"cannot write {args.png}: {exc.strerror or exc}", 1)
            written.append(f"{args.png} ({len(strip.frame_times)} stick figures, "
                           f"{len(strip.curves())} weight curves)")
        try:
            files.commit()
        except OSError as exc:
            return fail(f"cannot write {exc.filename}: {exc.strerror or exc}", 1)
    if not args.quiet:
        print(_summary(scenario, result, written), file=sys.stderr)
    return 0
