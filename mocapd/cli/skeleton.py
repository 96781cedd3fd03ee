"""``mocapd skeleton``: print the humanoid (or an object) model."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from mocapd.animation.skeleton import Skeleton
from mocapd.cli._common import fail, positive_float

COMMAND = "skeleton"
HELP = "print the humanoid or an object model: body parts, joints, DOF, axes, limits"
DESCRIPTION = (
    "Print a skeleton model: body parts with their DOF counts, joints with parent and "
    "offset, every DOF with its axis and limits. Lengths in metres, angles in degrees "
    "(radians in --json)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true",
                        help="print the full machine-readable description instead of tables")
    parser.add_argument("--height", type=positive_float, default=1.75,
                        help="humanoid body height in metres (default 1.75)")
    parser.add_argument("--object", metavar="NAME|FILE",
                        help="an object agent instead of the humanoid: a shipped name "
                             "(box, balloon, horizontal_bar) or a TOML file")


def _axis_text(axis: np.ndarray) -> str:
    k = int(np.argmax(np.abs(axis)))
    if abs(abs(axis[k]) - 1.0) < 1e-12:
        return ("+" if axis[k] > 0 else "-") + "xyz"[k]
    return "[" + ", ".join(f"{v:.3f}" for v in axis) + "]"


def _vec(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:+.3f}" for x in v + 0.0) + ")"


def format_tables(skeleton: Skeleton) -> str:
    """The human-readable listing of a skeleton."""
    lines = [f"{skeleton.name} v{skeleton.version}: {skeleton.n_nodes} nodes, "
             f"{skeleton.n_dof} DOF, {len(skeleton.body_part_names)} body parts "
             "(metres, degrees; Y up, facing +Z, left at +X)"]
    if "height" in skeleton.extras:
        lines.append(f"height {skeleton.extras['height']:.3f} m, rest GM at "
                     f"{_vec(skeleton.rest_gm[:3, 3])}")
    if skeleton.body_part_names:
        lines += ["", "Body parts", f"  {'part':<10} {'DOF':>3}  joints"]
        for part in skeleton.body_part_names:
            names = [j.name for j in skeleton.joints if j.body_part == part]
            lines.append(f"  {part:<10} {skeleton.body_parts[part].size:>3}  {', '.join(names)}")
    joint_of_node = {}
    for j in skeleton.joints:
        joint_of_node[j.node] = j.name
    gm = skeleton.gm_node
    if gm >= 0:
        joint_of_node[gm] = skeleton.node_names[gm]
    lines += ["", "Joints and DOF",
              f"  {'joint / dof':<30} {'part':<8} {'parent':<18} {'axis':<5} "
              f"{'min':>7} {'max':>7} {'rest':>6}  offset"]
    for j in skeleton.joints:
        first = int(skeleton.dof_node[j.dofs[0]])
        parent = int(skeleton.parents[first])
        parent_name = joint_of_node.get(parent, skeleton.node_names[parent])
        lines.append(f"  {j.name:<30} {j.body_part:<8} {parent_name:<18} {'':<5} "
                     f"{'':>7} {'':>7} {'':>6}  {_vec(skeleton.local_offsets[first, :3, 3])}")
        for d in j.dofs:
            lo, hi = np.degrees(skeleton.dof_limits[d])
            rest = np.degrees(skeleton.rest_dof[d])
            lines.append(f"    {skeleton.dof_names[d]:<28} {'':<8} {'':<18} "
                         f"{_axis_text(skeleton.dof_axes[d]):<5} {lo:>7.1f} {hi:>7.1f} "
                         f"{rest:>6.1f}")
    others = [i for i in range(skeleton.n_nodes) if skeleton.node_dof[i] < 0]
    if others:
        lines += ["", "Other nodes", f"  {'node':<30} {'type':<10} {'parent':<18} offset"]
        for i in others:
            p = int(skeleton.parents[i])
            parent_name = "-" if p < 0 else joint_of_node.get(p, skeleton.node_names[p])
            kind = ["neutral", "1-dof", "6-dof (GM)", "geometry"][int(skeleton.node_types[i])]
            lines.append(f"  {skeleton.node_names[i]:<30} {kind:<10} {parent_name:<18} "
                         f"{_vec(skeleton.local_offsets[i, :3, 3])}")
    if skeleton.segments:
        lines += ["", "Segments (segment -> frame node)"]
        lines += [f"  {s:<14} {skeleton.node_names[n]}" for s, n in skeleton.segments.items()]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.object:
        from mocapd.models.objects import ObjectError, load_object

        try:
            skeleton = load_object(args.object)
        except ObjectError as exc:
            return fail(str(exc), 2)
    else:
        from mocapd.models.humanoid import build_humanoid

        try:
            skeleton = build_humanoid(args.height)
        except ValueError as exc:
            return fail(str(exc), 2)
    if args.json:
        json.dump(skeleton.to_description(), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(format_tables(skeleton))
    return 0
