"""Reaching with one arm: analytic inverse kinematics, and grasping a cylinder.

The arm (clavicle, shoulder, elbow, wrist of one side) is solved each frame for a
target position of the wrist in world coordinates:

1. the torso placement comes from the agent's current posture (the Global Motion node
   and the spine DOF up to the thorax), so the arm reaches from wherever the body is;
2. when the target is further than 90 % of the arm's length from the shoulder, the
   clavicle turns toward it, by ``clavicle_share`` of the turn that would aim it at the
   target once the target is 10 % beyond reach (a smooth step in between), within the
   clavicle's limits;
3. the shoulder and elbow come from the two-bone IK of the arm (the law of cosines for
   the elbow; the elbow points down, out and back, turned by ``swivel`` about the
   shoulder-target line), split onto the shoulder's flexion,
   abduction and medial rotation axes and clamped to their limits; a target out of
   reach gets the arm at full stretch pointing at it;
4. with an ``orientation`` (a world quaternion for the hand), the rest of the rotation
   goes to forearm pronation and the wrist's flexion and radial deviation (clamped);
   without one the hand stays in line with the forearm.

Grasping: ``grasp`` (0..1) closes the four fingers toward a fist and the thumb across
the palm. With ``object`` (the radius of a cylinder held across the palm, its axis
along the knuckles, against the palm at the level of the knuckles) each finger wraps
around it joint after joint: the knuckle bends until the middle joint meets the
cylinder's surface, the middle joint until the last one does, the last one until the
fingertip does, each no further than its share of the fist. At ``grasp = 1`` the
fingertips are on the surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from mocapd.actions._limb import (
    JointAngles,
    Rows,
    TwoBoneLimb,
    apply,
    apply_t,
    axis_matrix,
    mul,
    mul_tn,
    root_frame,
    rotate_by,
    turn_about,
)
from mocapd.animation.action import (
    BLENDED,
    ActionParameterError,
    Param,
    SpecialisedAction,
)
from mocapd.rotations import quat_to_matrix

__all__ = ["FINGERS", "ReachAction", "finger_curl"]

SIDES = ("left", "right")
FINGERS = ("index", "middle", "ring", "pinky")
#: The clavicle starts helping at this fraction of the arm's reach from the shoulder
#: and gives its full share at ``1 + (1 - CLAVICLE_FROM)`` of it.
CLAVICLE_FROM = 0.9
#: Where the elbow points (shoulder frame, left arm; x mirrored on the right).
ELBOW_POLE = (0.35, -1.0, -0.35)
#: The fist: knuckle, middle and last finger joint flexion (the base joint of the
#: metacarpal bends by half its range).
FIST = (math.radians(85.0), math.radians(100.0), math.radians(70.0))
#: Thumb closure at full grasp: (DOF suffix, angle).
THUMB = (("thumb_cmc_flexion", math.radians(35.0)), ("thumb_cmc_abduction", math.radians(45.0)),
         ("thumb_cmc_rotation", math.radians(30.0)), ("thumb_mcp_flexion", math.radians(40.0)),
         ("thumb_ip_flexion", math.radians(50.0)))
#: Half the palm's thickness, as a fraction of the body height (the hand box).
PALM_HALF = 0.01


@dataclass(frozen=True)
class _Finger:
    """A finger in its flexion plane: segment lengths from the base joint of the
    metacarpal, the DOF slots and the flexion limits."""

    lengths: tuple[float, float, float, float]  # metacarpal, three phalanges
    slots: tuple[int, int, int, int]            # cmc, mcp, pip, dip flexion (scope slots)
    cmc_max: float
    limits: tuple[float, float, float]          # mcp, pip, dip maximum flexion


def finger_curl(lengths: tuple[float, float, float, float], cmc: float,
                targets: tuple[float, float, float], centre: tuple[float, float] | None,
                radius: float) -> tuple[list[float], list[tuple[float, float]]]:
    """Flexion of one finger closing toward ``targets`` (mcp, pip, dip) around a circle.

    In the finger's flexion plane, with the base joint at the origin, the straight
    finger along -y and flexion turning it toward +x (the palm side): the metacarpal
    bends by ``cmc``, then each joint bends toward its target angle but stops where the
    point it carries (middle joint, last joint, fingertip) meets the circle of
    ``radius`` about ``centre`` (no circle: ``centre`` None). Returns the three joint
    angles and the four points (knuckle, middle, last, tip).
    """
    phi = cmc
    x, y = lengths[0] * math.sin(phi), -lengths[0] * math.cos(phi)
    points = [(x, y)]
    angles = []
    for length, target in zip(lengths[1:], targets, strict=True):
        turn = target
        if centre is not None:
            turn = min(turn, _contact(x, y, phi, length, centre, radius))
        phi += turn
        angles.append(turn)
        x, y = x + length * math.sin(phi), y - length * math.cos(phi)
        points.append((x, y))
    return angles, points


def _contact(x: float, y: float, phi: float, length: float, centre: tuple[float, float],
             radius: float) -> float:
    """How far a segment from (x, y) at direction ``phi`` turns until its end meets the
    circle (0 if it is already inside, inf if it never meets it)."""
    vx, vy = centre[0] - x, centre[1] - y
    d = math.hypot(vx, vy)
    if d < radius * (1.0 - 1e-9):
        return 0.0  # inside (a point on the surface goes on along it)
    cos_a = (length * length + d * d - radius * radius) / (2.0 * length * d)
    if cos_a > 1.0 or cos_a < -1.0:
        return math.inf
    alpha = math.acos(cos_a)
    towards = math.atan2(vx, -vy)  # the direction angle of the centre
    # wrap the centre's direction to the turn ahead
    while towards - alpha < phi - math.pi:
        towards += 2.0 * math.pi
    while towards - alpha > phi + math.pi:
        towards -= 2.0 * math.pi
    if towards - alpha >= phi:
        return towards - alpha - phi
    if towards + alpha >= phi:
        return 0.0  # the end is inside the circle already
    return math.inf


def geometry_radius(name: str) -> float:
    """The radius of an object model's cylinder, capsule or sphere ``MODEL.GEOMETRY``
    (``horizontal_bar.bar``), for a grasp around it."""
    from mocapd.models.objects import ObjectError, load_object

    model, _, geometry = name.partition(".")
    if not model or not geometry:
        raise ActionParameterError(
            f"parameter 'object_geometry' must be MODEL.GEOMETRY, got {name!r}")
    try:
        skeleton = load_object(model)
    except (ObjectError, OSError, ValueError) as exc:
        raise ActionParameterError(f"parameter 'object_geometry': {exc}") from None
    found = [g for g in skeleton.geometries if g.name == geometry]
    if not found or found[0].shape not in ("cylinder", "capsule", "sphere"):
        round_ones = [g.name for g in skeleton.geometries
                      if g.shape in ("cylinder", "capsule", "sphere")]
        raise ActionParameterError(
            f"parameter 'object_geometry': {model} has no round geometry {geometry!r} "
            f"(round ones: {', '.join(round_ones) or 'none'})")
    radius = float(found[0].size[0])
    if not 0.0 < radius <= 0.1:
        raise ActionParameterError(f"parameter 'object_geometry': {name} has a radius of "
                                   f"{radius} m, a hand closes around 0..0.1 m")
    return radius


class ReachAction(SpecialisedAction):
    """Reaches one arm's wrist to a world ``target`` by analytic IK; grasps with its hand.

    Two-bone IK of the arm within the joint limits, the clavicle helping when the
    target is beyond the arm's reach, an optional hand orientation, and a grasp that
    closes the fingers (around a cylinder of radius ``object`` when given).
    """

    kind: ClassVar[str] = "reach"
    modes: ClassVar[tuple[str, ...]] = (BLENDED,)
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("side", "str", "left", "which arm", choices=SIDES, runtime=False),
        Param("target", "vec3", (0.25, 1.2, 0.35), "where the wrist goes (world)",
              unit="m"),
        Param("orientation", "quat", None, "hand orientation in the world "
                   "[w, x, y, z], or none to keep the hand in line with the forearm"),
        Param("swivel", "float", 0.0, "turn of the elbow about the shoulder-wrist line "
              "from its default (down, out and back), right-handed about the line toward "
              "the wrist", -math.pi, math.pi, unit="rad"),
        Param("clavicle_share", "float", 0.5, "how much of the clavicle's turn toward a "
              "target beyond reach it makes", 0.0, 1.0),
        Param("grasp", "float", 0.0, "closure of the hand, 0 open, 1 a fist (or around "
              "the object)", 0.0, 1.0),
        Param("object", "float", 0.0, "radius of a cylinder held across the palm, 0 for "
              "none", 0.0, 0.1, unit="m"),
        Param("object_geometry", "str", "", "an object agent's geometry to close the hand "
              "around, as MODEL.GEOMETRY (e.g. horizontal_bar.bar): its radius sets 'object'"),
    )

    def __init__(self, name: str, skeleton: Any, **params: Any) -> None:
        super().__init__(name, skeleton, **params)
        if self.params["object_geometry"]:
            self.params["object"] = geometry_radius(self.params["object_geometry"])
        s = self._s
        pos = {int(d): k for k, d in enumerate(self.scope.dof)}
        # The torso chain: nodes from the root to the clavicle's parent, with their
        # offsets and DOF (the GM node takes the posture's matrix).
        parent, self._clav_offset = root_frame(skeleton, f"{s}_clavicle")
        chain = []
        node = parent
        while node >= 0:
            chain.append(node)
            node = int(skeleton.parents[node])
        chain.reverse()
        chain.append(-1)  # the clavicle's own offset from its parent, last
        self._chain = []
        for n in chain:
            offset = np.asarray(self._clav_offset if n < 0 else skeleton.local_offsets[n])
            turn = offset[:3, :3]
            self._chain.append((None if np.allclose(turn, np.eye(3)) else turn.tolist(),
                                tuple(float(v) for v in offset[:3, 3]),
                                -1 if n < 0 else int(skeleton.node_dof[n]),
                                n == skeleton.gm_node and n >= 0))
        # each DOF's axis: (coordinate index, sign), or (-1, the axis) for another one
        self._chain_axes: dict[int, tuple[int, Any]] = {}
        for n in chain:
            if n >= 0 and skeleton.node_dof[n] >= 0:
                v = np.asarray(skeleton.dof_axes[skeleton.node_dof[n]], dtype=float)
                k = int(np.argmax(np.abs(v)))
                self._chain_axes[int(skeleton.node_dof[n])] = (
                    (k, float(np.sign(v[k]))) if abs(abs(v[k]) - 1.0) < 1e-12
                    else (-1, tuple(float(x) for x in v)))
        self.limb = TwoBoneLimb(skeleton, f"{s}_shoulder", f"{s}_elbow", f"{s}_wrist")
        self.clavicle = JointAngles(skeleton, f"{s}_clavicle")
        self.hand = JointAngles(skeleton, [f"{s}_elbow_pronation", f"{s}_wrist_flexion",
                                           f"{s}_wrist_radial_deviation"])
        # The shoulder's root frame in the clavicle frame (translation only at rest).
        sp, s_off = root_frame(skeleton, f"{s}_shoulder")
        clav_node = int(skeleton.joint(f"{s}_clavicle").node)
        if sp != clav_node:
            raise ActionParameterError(f"reach: {s}_shoulder does not hang from the clavicle")
        self._shoulder_offset = tuple(float(v) for v in s_off[:3, 3])
        cx, cy, cz = self._shoulder_offset
        self._clavicle_length = math.sqrt(cx * cx + cy * cy + cz * cz)
        sign = 1.0 if s == "l" else -1.0
        self._sign = sign
        pole = np.array(ELBOW_POLE) * np.array([sign, 1.0, 1.0])
        self._pole = tuple(float(v) for v in pole / np.linalg.norm(pole))
        self._slots = {
            "clavicle": [pos[int(d)] for d in skeleton.joint(f"{s}_clavicle").dofs],
            "shoulder": [pos[int(d)] for d in skeleton.joint(f"{s}_shoulder").dofs],
            "elbow": pos[int(skeleton.dof_index(f"{s}_elbow_flexion"))],
            "hand": [pos[int(d)] for d in self.hand.dofs],
        }
        self._elbow_axis = tuple(float(v) for v in self.limb.hinge_axis)
        h = float(skeleton.extras.get("height", 1.75))
        self._fingers: list[_Finger] = []
        for finger in FINGERS:
            nodes = [int(skeleton.dof_node[skeleton.joint(f"{s}_{finger}_{j}").dofs[0]])
                     for j in ("cmc", "mcp", "pip", "dip")]
            tip = skeleton.node_index(f"{s}_{finger}_tip")
            lengths = tuple(float(-skeleton.local_offsets[n][1, 3]) for n in (*nodes[1:], tip))
            flex = [int(skeleton.dof_index(f"{s}_{finger}_{j}_flexion"))
                    for j in ("cmc", "mcp", "pip", "dip")]
            lim = skeleton.dof_limits
            self._fingers.append(_Finger(
                lengths,  # type: ignore[arg-type]
                tuple(pos[d] for d in flex),  # type: ignore[arg-type]
                0.5 * float(lim[flex[0], 1]),
                tuple(min(f, float(lim[d, 1])) for f, d in zip(FIST, flex[1:], strict=True)),
            ))
        self._palm = PALM_HALF * h
        self._thumb = [(pos[int(skeleton.dof_index(f"{s}_{n}"))],
                        min(a, float(skeleton.dof_limits[skeleton.dof_index(f"{s}_{n}"), 1])))
                       for n, a in THUMB]
        self._hand_values: dict[int, float] = {}
        self._out = [0.0] * self.scope.size
        self._state: dict[str, Any] = {"reachable": True, "limited": False, "error": 0.0}
        self._update_hand()
        self._set_orientation()

    # -- creation ------------------------------------------------------------------------

    @property
    def _s(self) -> str:
        return "l" if self.params["side"] == "left" else "r"

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        s = self._s
        needed = (f"{s}_clavicle", f"{s}_shoulder", f"{s}_elbow", f"{s}_wrist",
                  *(f"{s}_{f}_{j}" for f in FINGERS for j in ("cmc", "mcp", "pip", "dip")),
                  f"{s}_thumb_cmc", f"{s}_thumb_mcp", f"{s}_thumb_ip")
        missing = [j for j in needed if not skeleton.has_joint(j)]
        if missing:
            raise ActionParameterError(
                f"reach: {skeleton.name} has no humanoid arm and hand (no joint "
                f"{', '.join(missing[:4])}{'...' if len(missing) > 4 else ''})")
        side = s.upper()
        parts = {f"{side}_U_ARM", f"{side}_L_ARM", f"{side}_FIST", f"{side}_HAND"}
        dof = np.unique(np.concatenate([np.asarray(skeleton.body_parts[p]) for p in parts]))
        return parts, dof.astype(np.intp), False

    def on_params_changed(self, names: tuple[str, ...]) -> None:
        if "object_geometry" in names and self.params["object_geometry"]:
            self.params["object"] = geometry_radius(self.params["object_geometry"])
        if {"grasp", "object", "object_geometry"} & set(names):
            self._update_hand()
        if "orientation" in names:
            self._set_orientation()

    def _set_orientation(self) -> None:
        q = self.params["orientation"]
        self._orientation: Rows | None = (
            None if q is None else quat_to_matrix(np.asarray(q)).tolist())

    # -- the hand ------------------------------------------------------------------------

    def object_centre(self, finger: int) -> tuple[float, float]:
        """The grasped cylinder's axis in a finger's flexion plane (see finger_curl):
        against the palm, at the level of the knuckles."""
        return (self._palm + self.params["object"], -self._fingers[finger].lengths[0])

    def _update_hand(self) -> None:
        """Finger and thumb DOF for the current grasp and object (only on a change)."""
        g = self.params["grasp"]
        radius = self.params["object"]
        values: dict[int, float] = {}
        for k, f in enumerate(self._fingers):
            centre = self.object_centre(k) if radius > 0.0 else None
            cmc = g * f.cmc_max
            angles, _ = finger_curl(f.lengths, cmc, tuple(g * a for a in f.limits),
                                    centre, radius)
            values[f.slots[0]] = cmc
            for slot, angle in zip(f.slots[1:], angles, strict=True):
                values[slot] = angle
        thumb_share = 1.0 if radius <= 0.0 else max(0.2, 1.0 - radius / 0.05)
        for slot, angle in self._thumb:
            values[slot] = g * thumb_share * angle
        self._hand_values = values

    def fingertips(self) -> list[tuple[float, float]]:
        """Each finger's tip in its flexion plane (as ``finger_curl`` puts it) for the
        current grasp; compare with ``object_centre`` and the ``object`` radius."""
        out = []
        v = self._hand_values
        for f in self._fingers:
            angles = (v[f.slots[1]], v[f.slots[2]], v[f.slots[3]])
            _, points = finger_curl(f.lengths, v[f.slots[0]], angles, None, 0.0)
            out.append(points[-1])
        return out

    # -- the arm -------------------------------------------------------------------------

    def _torso(self) -> tuple[Rows, tuple[float, float, float]]:
        """World rotation and origin of the clavicle's root frame in the current posture
        (forward kinematics of the chain above it only)."""
        dof = self.posture.dof
        rot: Rows = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        x = y = z = 0.0
        for offset_rot, (ox, oy, oz), d, is_gm in self._chain:
            x, y, z = (x + rot[0][0] * ox + rot[0][1] * oy + rot[0][2] * oz,
                       y + rot[1][0] * ox + rot[1][1] * oy + rot[1][2] * oz,
                       z + rot[2][0] * ox + rot[2][1] * oy + rot[2][2] * oz)
            if offset_rot is not None:
                rot = mul(rot, offset_rot)
            if is_gm:
                gm = self.posture.gm
                gx, gy, gz = float(gm[0, 3]), float(gm[1, 3]), float(gm[2, 3])
                x, y, z = (x + rot[0][0] * gx + rot[0][1] * gy + rot[0][2] * gz,
                           y + rot[1][0] * gx + rot[1][1] * gy + rot[1][2] * gz,
                           z + rot[2][0] * gx + rot[2][1] * gy + rot[2][2] * gz)
                rot = mul(rot, gm[:3, :3].tolist())
            elif d >= 0:
                axis, sign = self._chain_axes[d]
                if axis < 0:
                    rot = mul(rot, axis_matrix(sign, float(dof[d])))  # type: ignore[arg-type]
                else:
                    turn_about(rot, axis, sign * float(dof[d]))
        return rot, (x, y, z)

    def generate(self, t: float) -> None:
        p = self.params
        rot, origin = self._torso()
        tx, ty, tz = p["target"]
        # the target in the clavicle's root frame
        target_c = apply_t(rot, (tx - origin[0], ty - origin[1], tz - origin[2]))
        out = self._out
        for i in range(len(out)):
            out[i] = 0.0

        # 2. the clavicle, when the target is far
        ox, oy, oz = self._shoulder_offset
        far = math.dist(target_c, (ox, oy, oz)) / self.limb.reach
        x = (far - CLAVICLE_FROM) / (2.0 * (1.0 - CLAVICLE_FROM))
        help_ = p["clavicle_share"] * (0.0 if x <= 0.0 else 1.0 if x >= 1.0
                                       else x * x * (3.0 - 2.0 * x))
        r_clav: Rows = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        clav_limited = False
        if help_ > 0.0:
            r_clav, clav_angles, clav_limited = self._aim_clavicle(target_c, help_)
            for slot, a in zip(self._slots["clavicle"], clav_angles, strict=True):
                out[slot] = a
        # 3. the arm from the shoulder's root frame
        sx, sy, sz = apply(r_clav, (ox, oy, oz))
        target_s = apply_t(r_clav, (target_c[0] - sx, target_c[1] - sy, target_c[2] - sz))
        r_sh, elbow, reached = self.limb.solve(target_s, self._pole, p["swivel"])
        angles, limited = self.limb.root_angles.angles(r_sh)
        if limited:
            r_sh = self.limb.root_angles.matrix(angles)
        for slot, a in zip(self._slots["shoulder"], angles, strict=True):
            out[slot] = a
        out[self._slots["elbow"]] = elbow
        # 4. the hand's orientation
        hand_limited = False
        want = self._orientation
        if want is not None:
            forearm = rotate_by(mul(mul(rot, r_clav), r_sh), self._elbow_axis, elbow)
            hand, hand_limited = self.hand.angles(mul_tn(forearm, want))
            for slot, a in zip(self._slots["hand"], hand, strict=True):
                out[slot] = a
        for slot, value in self._hand_values.items():
            out[slot] = value
        self.scope.values[:] = out
        # what the wrist actually reaches, when the solution was not exact
        error = 0.0
        if limited or not reached or clav_limited:
            end = apply(r_sh, tuple(float(v) for v in self.limb.end_point(elbow)))
            wrist_c = apply(r_clav, end)
            error = math.dist((wrist_c[0] + sx, wrist_c[1] + sy, wrist_c[2] + sz), target_c)
        self._state = {"reachable": bool(reached), "limited": bool(limited or hand_limited),
                       "error": error}

    def _aim_clavicle(self, target: tuple[float, float, float], share: float
                      ) -> tuple[Rows, list[float], bool]:
        """The clavicle turned by ``share`` of the rotation aiming it at ``target``."""
        ox, oy, oz = self._shoulder_offset
        n0 = self._clavicle_length
        tn = math.sqrt(target[0] ** 2 + target[1] ** 2 + target[2] ** 2)
        a = (ox / n0, oy / n0, oz / n0)
        b = (target[0] / tn, target[1] / tn, target[2] / tn)
        axis = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
        s = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
        c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
        if s < 1e-12:
            return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [0.0, 0.0, 0.0], False
        angle = share * math.atan2(s, c)
        r = axis_matrix((axis[0] / s, axis[1] / s, axis[2] / s), angle)
        angles, limited = self.clavicle.angles(r)
        if limited:
            r = self.clavicle.matrix(angles)
        return r, angles, limited

    def describe_state(self) -> dict[str, Any]:
        out = super().describe_state()
        out.update(self._state)
        return out
