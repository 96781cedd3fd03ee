"""Procedural walking with a speed regulator (paper 3.1 and 3.4: "a walk has a speed
regulator", the weight is for blending only).

The walk moves a *walking frame* W(t) over the floor: heading ``psi`` (rotation about
world Y) and floor position ``P`` (world x, z). The speed regulator brings the walking
speed ``v`` to the ``speed`` parameter at ``acceleration`` m/s^2 (a walk starts from a
standstill); the heading turns at ``turning`` rad/s. Between two parameter changes
every quantity is a closed-form function of the time since activation::

    v(tau)   = v_a + a tau  (until it reaches the speed), then the speed
    psi(tau) = psi_a + turning tau
    P(tau)   = P_a + integral of v(s) (sin psi(s), cos psi(s)) ds   (closed form)
    phase    : d phase / dt = cadence / 2 cycles per second, cadence = v / step_length
               steps per second, at least MIN_CADENCE (slower walks take shorter steps)

so the walk does not depend on the frame rate. A parameter change re-anchors these
formulas at the last frame's time, from the state reached there: no jump.

Feet: each leg is in stance for ``DUTY`` of a gait cycle (the left leg lands at phase 0,
the right at 0.5). A foot lands at the place its step leads to (``DUTY`` x step length
ahead of the walking frame, beside it at hip width, facing the heading), computed at
the exact landing time, and stays there until it lifts off: it lands on its heel, rolls
flat about the heel, then rolls over the ball of the foot (heel rise), the heel and the
ball never leaving the places they touched. In swing the ankle moves in the walking
frame from where it lifted off to where it lands, on a Hermite curve that leaves the
floor at ground speed, lifted by ``foot_lift``. At activation both feet stand beside
the walking frame at hip width (the humanoid's rest stance).

Body: the Global Motion node follows W(t) with a lateral sway over the stance foot and
a height chosen so that the planted ankles stay within reach (a smooth minimum over
the legs; a swinging leg only bounds how fast the pelvis leaves its lift-off height
and comes down to the height its landing needs): the pelvis bobs, lowest in double
support; the pelvis rotates, tilts and drops to the
swing side; each leg is solved by analytic two-bone IK (hip, knee; the knee points
where its foot faces) and the ankle gives the foot its heading and pitch; the arms
swing against the legs. Amplitudes shrink with the step length, so a standing walk
(speed 0) stands.
"""

from __future__ import annotations

import cmath
import math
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
)
from mocapd.animation.action import BLENDED, ActionParameterError, Param, SpecialisedAction
from mocapd.animation.kinematics import forward_kinematics
from mocapd.models.humanoid import foot_contact_points

__all__ = ["WalkAction", "WalkProfile"]

#: Fraction of a gait cycle a foot is on the floor.
DUTY = 0.6
#: Steps per second of the slowest walk: below ``step_length * MIN_CADENCE`` m/s the
#: steps shorten instead of slowing down further.
MIN_CADENCE = 1.0
#: How far the hip-ankle distance may go, as a fraction of the straight leg.
REACH = 0.997
#: Heel strike: a foot lands toes up by this angle on its heel and rolls down flat
#: about the heel (whose floor point stays put) over the first HEEL_STRIKE_END of the
#: stance.
HEEL_STRIKE = math.radians(12.0)
HEEL_STRIKE_END = 0.2
#: Heel rise at the end of stance: the foot rolls over the ball of the foot (the toe
#: joint, whose floor point stays put) by up to this angle at lift-off, starting at
#: this fraction of the stance.
HEEL_RISE = math.radians(35.0)
HEEL_RISE_START = 0.45
#: A planted foot turned further than this from the body's heading (a turn on the
#: spot) pivots on the ball of the foot instead of twisting the hip past its limit.
PIVOT = math.radians(35.0)
#: A change of the step length reaches the feet over this time (s).
STEP_CHANGE_S = 0.5
#: Smoothness (m) of the minimum over the two legs' reachable heights.
SOFTMIN = 0.03
#: How fast (m/s) the pelvis may have to go down or up because of a swinging leg: it
#: leaves the height its foot lifted off at, and comes down to the height its landing
#: will need, at most this fast.
SWING_RATE = 0.3
#: Pelvis amplitudes at the full step length (rad): rotation about the vertical,
#: drop to the swing side, anterior-posterior tilt (twice per cycle).
PELVIS_ROTATION = math.radians(5.0)
PELVIS_OBLIQUITY = math.radians(4.0)
PELVIS_TILT = math.radians(2.0)
#: Arms: abduction (clears the thighs), elbow flexion at rest and with the forward swing.
ARM_ABDUCTION = math.radians(6.0)
ELBOW_BASE = math.radians(12.0)
ELBOW_SWING = math.radians(25.0)

_LEGS = ("l", "r")
_X = (1.0, 0.0, 0.0)
_LEG_PHASE = (0.0, 0.5)


def _e0(x: float) -> complex:
    """Integral of exp(i x u) for u in [0, 1]."""
    if abs(x) < 1e-4:
        return complex(1.0 - x * x / 6.0, x / 2.0 - x ** 3 / 24.0)
    return (cmath.exp(1j * x) - 1.0) / (1j * x)


def _e1(x: float) -> complex:
    """Integral of u exp(i x u) for u in [0, 1]."""
    if abs(x) < 1e-4:
        return complex(0.5 - x * x / 8.0, x / 3.0 - x ** 3 / 30.0)
    ex = cmath.exp(1j * x)
    return ex / (1j * x) + (ex - 1.0) / (x * x)


class WalkProfile:
    """The walking frame and gait phase between two parameter changes (closed form).

    Anchored at time ``t0`` with speed ``v0``, heading ``psi0``, floor position ``p0``
    (complex ``z + i x``: the heading ``psi`` faces ``exp(i psi)``) and gait phase
    ``phase0`` (cycles); it brings the speed to ``speed`` at ``acceleration``, turns at
    ``turning`` and steps ``step`` metres at ``cadence = max(v / step, MIN_CADENCE)``.
    """

    def __init__(self, t0: float, v0: float, psi0: float, p0: complex, phase0: float,
                 speed: float, acceleration: float, turning: float, step: float,
                 step_from: float | None = None) -> None:
        self.t0, self.v0, self.psi0, self.p0, self.phase0 = t0, v0, psi0, p0, phase0
        self.speed, self.turning, self.step = speed, turning, step
        self.step_from = step if step_from is None else step_from
        dv = speed - v0
        self.accel = math.copysign(acceleration, dv) if dv else 0.0
        self.ramp = abs(dv) / acceleration if dv else 0.0
        self.knee = step * MIN_CADENCE  # the speed above which cadence grows
        # Phase pieces: (tau start, v start, slow) split where v crosses the knee.
        bounds = [0.0]
        if self.accel and (v0 - self.knee) * (speed - self.knee) < 0.0:
            bounds.append((self.knee - v0) / self.accel)
        if self.ramp > 0.0:
            bounds.append(self.ramp)
        self._pieces: list[tuple[float, float, float, bool, float]] = []
        phase = phase0
        for k, start in enumerate(bounds):
            end = bounds[k + 1] if k + 1 < len(bounds) else math.inf
            v_start = self.velocity(start)
            a = self.accel if start < self.ramp else 0.0
            mid = v_start + a * (0.5 * (end - start) if math.isfinite(end) else 0.0)
            slow = mid < self.knee if math.isfinite(end) else v_start < self.knee
            self._pieces.append((start, v_start, a, slow, phase))
            if math.isfinite(end):
                phase += self._advance(v_start, a, slow, end - start)

    def _advance(self, v: float, a: float, slow: bool, u: float) -> float:
        if slow:
            return 0.5 * MIN_CADENCE * u
        return (v * u + 0.5 * a * u * u) / (2.0 * self.step)

    def velocity(self, tau: float) -> float:
        """Walking speed (m/s) at ``tau`` s after the anchor."""
        if tau >= self.ramp:
            return self.speed
        return self.v0 + self.accel * tau

    def nominal_step(self, tau: float) -> float:
        """The step length parameter as the feet see it: a change moves there over
        STEP_CHANGE_S seconds (a smooth step), so that no foot target jumps."""
        if tau >= STEP_CHANGE_S or self.step_from == self.step:
            return self.step
        x = tau / STEP_CHANGE_S
        return self.step_from + (self.step - self.step_from) * x * x * (3.0 - 2.0 * x)

    def step_length(self, tau: float) -> float:
        """The length of the steps being taken at ``tau`` (shorter below the knee)."""
        return min(self.nominal_step(tau), self.velocity(tau) / MIN_CADENCE)

    def cadence(self, tau: float) -> float:
        """Steps per second at ``tau``."""
        return max(self.velocity(tau) / self.step, MIN_CADENCE)

    def heading(self, tau: float) -> float:
        """Heading (rad about world Y) at ``tau``."""
        return self.psi0 + self.turning * tau

    def position(self, tau: float) -> complex:
        """Floor position ``z + i x`` at ``tau``."""
        w = self.turning
        r = min(tau, self.ramp)
        p = self.p0
        if r > 0.0:
            p += cmath.exp(1j * self.psi0) * r * (self.v0 * _e0(w * r)
                                                  + self.accel * r * _e1(w * r))
        if tau > r:
            u = tau - r
            p += cmath.exp(1j * (self.psi0 + w * r)) * u * self.speed * _e0(w * u)
        return p

    def phase(self, tau: float) -> float:
        """Gait phase (cycles, unbounded) at ``tau``."""
        for k in range(len(self._pieces) - 1, -1, -1):
            start, v, a, slow, phase = self._pieces[k]
            if tau >= start or k == 0:
                return phase + self._advance(v, a, slow, tau - start)
        raise AssertionError("unreachable")

    def tau_of_phase(self, phase: float) -> float:
        """The time after the anchor at which the gait reaches ``phase`` (>= phase0)."""
        k = len(self._pieces) - 1
        while k > 0 and self._pieces[k][4] > phase:
            k -= 1
        start, v, a, slow, phase_start = self._pieces[k]
        x = phase - phase_start
        if slow:
            return start + x / (0.5 * MIN_CADENCE)
        d = 2.0 * self.step * x  # distance to walk: v u + a u^2 / 2 = d
        if abs(a) < 1e-12:
            return start + d / v
        disc = max(v * v + 2.0 * a * d, 0.0)
        return start + (math.sqrt(disc) - v) / a if a > 0 else start + 2.0 * d / (
            v + math.sqrt(disc))


def _yaw_of(gm: np.ndarray) -> float:
    forward = gm[:3, 2]
    if math.hypot(forward[0], forward[2]) > 1e-6:
        return math.atan2(float(forward[0]), float(forward[2]))
    return math.atan2(-float(gm[2, 0]), float(gm[0, 0]))


def _yaw_rows(psi: float) -> Rows:
    c, s = math.cos(psi), math.sin(psi)
    return [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]


class _Leg:
    """One leg's kinematic constants and its footstep state."""

    def __init__(self, skeleton: Any, side: str, pelvis_node: int) -> None:
        self.side = side
        self.sign = 1.0 if side == "l" else -1.0
        self.limb = TwoBoneLimb(skeleton, f"{side}_hip", f"{side}_knee", f"{side}_ankle")
        self.ankle = JointAngles(skeleton, f"{side}_ankle")
        parent, offset = root_frame(skeleton, f"{side}_hip")
        rest = skeleton.rest_posture()
        g = forward_kinematics(skeleton, rest.dof, rest.gm)
        # The hip's root frame origin in the pelvis frame (the girdle DOF stay at 0).
        hip = np.linalg.inv(g[pelvis_node])[:3, :] @ (g[parent] @ offset)[:, 3]
        self.hip = (float(hip[0]), float(hip[1]), float(hip[2]))
        ankle_node = int(skeleton.dof_node[skeleton.joint(f"{side}_ankle").dofs[0]])
        self.ankle_height = float(g[ankle_node][1, 3])  # above the floor at rest
        self.lateral = float(g[ankle_node][0, 3])  # the ankle's x at rest (hip width)
        self.knee_axis = tuple(float(v) for v in self.limb.hinge_axis)
        toes = skeleton.joint(f"{side}_toes")
        self.ball = float(skeleton.local_offsets[int(skeleton.dof_node[toes.dofs[0]])][2, 3])
        contacts = foot_contact_points(skeleton)[f"{side}_foot"]
        self.heel = -float(contacts["heel"][2])  # the heel's floor point behind the ankle
        # footstep state
        self.foot = 0j          # planted ankle floor position (z + i x)
        self.foot_yaw = 0.0     # planted foot heading
        self.swing_from = 0j    # where the swing started, in the walking frame (fwd + i lat)
        self.swing_yaw = 0.0    # foot yaw at that start, relative to the heading
        self.swing_s0 = 0.0     # swing fraction at that start
        self.swing_height = 0.0  # ankle height above its rest height at lift-off
        self.swing_pitch = 0.0  # foot pitch (heel up) at lift-off
        self.lift_time = 0.0    # when it lifted off
        self.lift_reach = 0.0   # the pelvis height its reach allowed then
        self.land_key: tuple[float, ...] | None = None  # what land_reach was made for
        self.land_reach = 0.0   # the pelvis height its next landing will allow
        self.next_event = 0.0   # gait phase (of this leg) of its next lift-off or landing
        self.in_swing = False
        self.rel = 0j           # last frame's ankle in the walking frame
        self.rel_yaw = 0.0


class WalkAction(SpecialisedAction):
    """Walks the humanoid at ``speed`` with ``step_length`` steps, turning at ``turning``.

    A procedural gait with a speed regulator: legs (hip, knee, ankle by analytic IK,
    stance feet planted on the floor), pelvis (rotation, obliquity, tilt, vertical bob,
    lateral sway), arm swing, and the absolute location of the agent (Global Motion
    node) integrated from where the agent stands and faces at activation.
    """

    kind: ClassVar[str] = "walk"
    modes: ClassVar[tuple[str, ...]] = (BLENDED,)
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("speed", "float", 1.2, "walking speed the regulator brings the walk to",
              0.0, 3.0, unit="m/s"),
        Param("step_length", "float", 0.6, "length of one step (heel to heel)", 0.1, 1.0,
              unit="m"),
        Param("turning", "float", 0.0, "turning rate, positive to the left (about +Y)",
              -3.0, 3.0, unit="rad/s"),
        Param("acceleration", "float", 1.0, "how fast the regulator changes the speed",
              0.05, 20.0, unit="m/s^2"),
        Param("arm_swing", "float", 0.35, "shoulder flexion amplitude of the arm swing",
              0.0, 1.0, unit="rad"),
        Param("foot_lift", "float", 0.06, "how high a swinging foot is lifted", 0.0, 0.3,
              unit="m"),
        Param("sway", "float", 0.02, "lateral sway of the pelvis over the stance foot",
              0.0, 0.1, unit="m"),
        Param("floor", "float", 0.0, "height of the floor the feet walk on (world y)",
              -1e3, 1e3, unit="m", runtime=False),
        Param("arms", "bool", True, "swing the arms (the walk then holds the arm parts)",
              runtime=False),
    )

    def __init__(self, name: str, skeleton: Any, **params: Any) -> None:
        super().__init__(name, skeleton, **params)
        pelvis = skeleton.joint("pelvis")
        self._pelvis_node = int(pelvis.node)
        self._legs = [_Leg(skeleton, side, self._pelvis_node) for side in _LEGS]
        self._pelvis_axes = [tuple(float(v) for v in skeleton.dof_axes[d]) for d in pelvis.dofs]
        pos = {int(d): k for k, d in enumerate(self.scope.dof)}

        def at(names: list[str]) -> list[int]:
            return [pos[int(skeleton.dof_index(n))] for n in names]

        self._pelvis_pos = at(["pelvis_tilt", "pelvis_obliquity", "pelvis_rotation"])
        self._hip_pos = [at([f"{s}_hip_flexion", f"{s}_hip_abduction",
                             f"{s}_hip_medial_rotation"]) for s in _LEGS]
        self._knee_pos = [at([f"{s}_knee_flexion"])[0] for s in _LEGS]
        self._toes_pos = [at([f"{s}_toes_flexion"])[0] for s in _LEGS]
        self._ankle_pos = [at([f"{s}_ankle_dorsiflexion", f"{s}_ankle_inversion",
                               f"{s}_ankle_adduction"]) for s in _LEGS]
        if self.params["arms"]:
            self._arm_pos = [at([f"{s}_shoulder_flexion", f"{s}_shoulder_abduction",
                                 f"{s}_elbow_flexion"]) for s in _LEGS]
        else:
            self._arm_pos = []
        self._out = [0.0] * self.scope.size
        self._profile: WalkProfile | None = None
        self._last_t: float | None = None

    # -- creation ------------------------------------------------------------------------

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        needed = ("pelvis", "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle")
        missing = [j for j in needed if not skeleton.has_joint(j)]
        if missing:
            raise ActionParameterError(
                f"walk: {skeleton.name} is not a humanoid (no joint {', '.join(missing)})")
        parts = {"PELVIS", "L_THIGH", "R_THIGH", "L_LEG", "R_LEG", "L_FOOT", "R_FOOT"}
        if self.params["arms"]:
            parts |= {"L_U_ARM", "R_U_ARM", "L_L_ARM", "R_L_ARM"}
        dof = np.unique(np.concatenate([np.asarray(skeleton.body_parts[p]) for p in parts]))
        return parts, dof.astype(np.intp), True

    # -- state ---------------------------------------------------------------------------

    @property
    def velocity(self) -> float:
        """The walking speed reached at the last frame (m/s)."""
        if self._profile is None or self._last_t is None:
            return 0.0
        return self._profile.velocity(self._last_t - self._profile.t0)

    @property
    def phase(self) -> float:
        """The gait phase at the last frame, in cycles (unbounded): the left foot lands
        at whole numbers, the right one half a cycle later; a walk starts at
        ``DUTY - 0.5`` (the right foot lifting off)."""
        if self._profile is None or self._last_t is None:
            return 0.0
        return self._profile.phase(self._last_t - self._profile.t0)

    def stance(self) -> tuple[bool, bool]:
        """Whether the left and right feet are planted (at the last frame)."""
        return tuple(not leg.in_swing for leg in self._legs)  # type: ignore[return-value]

    def footprints(self) -> list[tuple[float, float, float]]:
        """Each foot's planted ankle position on the floor ``(x, z, yaw)`` (last landing)."""
        return [(leg.foot.imag, leg.foot.real, leg.foot_yaw) for leg in self._legs]

    def describe_state(self) -> dict[str, Any]:
        out = super().describe_state()
        out.update({"velocity": self.velocity, "phase": self.phase,
                    "stance": list(self.stance())})
        return out

    # -- life cycle ----------------------------------------------------------------------

    def on_activate(self, t: float) -> None:
        gm = np.asarray(self.posture.gm, dtype=float)
        psi = _yaw_of(gm)
        p0 = complex(float(gm[2, 3]), float(gm[0, 3]))
        p = self.params
        # The right foot starts its first swing at once; the left one is in stance.
        self._profile = WalkProfile(t, 0.0, psi, p0, DUTY - 0.5, p["speed"],
                                    p["acceleration"], p["turning"], p["step_length"])
        forward = cmath.exp(1j * psi)
        for leg, offset in zip(self._legs, _LEG_PHASE, strict=True):
            leg.foot = p0 + forward * 1j * leg.lateral
            leg.foot_yaw = psi
            leg.in_swing = False
            leg.rel, leg.rel_yaw = 1j * leg.lateral, 0.0
            leg_phase = DUTY - 0.5 + offset
            cycle = math.floor(leg_phase)
            frac = leg_phase - cycle
            # the next event: a lift-off at DUTY, or a landing at the next cycle
            leg.next_event = cycle + (DUTY if frac < DUTY else 1.0)
            if frac >= DUTY:  # the leg is already swinging from where it stands
                leg.in_swing = True
                leg.swing_from, leg.swing_yaw, leg.swing_s0 = leg.rel, 0.0, 0.0
                leg.swing_height = leg.swing_pitch = 0.0
                leg.lift_time = t
                r_pelvis, sway, _ = self._pelvis(DUTY - 0.5, 0.0)
                leg.lift_reach = self._reach_height(leg, r_pelvis, sway, leg.rel,
                                                    p["floor"] + leg.ankle_height)
        self._last_t = t

    def on_params_changed(self, names: tuple[str, ...]) -> None:
        if self._profile is None or self._last_t is None:
            return
        motion = {"speed", "step_length", "turning", "acceleration"}
        if not motion & set(names):
            return
        old = self._profile
        tau = self._last_t - old.t0
        p = self.params
        self._profile = WalkProfile(self._last_t, old.velocity(tau), old.heading(tau),
                                    old.position(tau), old.phase(tau), p["speed"],
                                    p["acceleration"], p["turning"], p["step_length"],
                                    old.nominal_step(tau))
        if "turning" in names:
            # A swinging foot turns on from where it is to its new landing heading.
            for leg, offset in zip(self._legs, _LEG_PHASE, strict=True):
                if leg.in_swing:
                    frac = (old.phase(tau) + offset) % 1.0
                    leg.swing_from, leg.swing_yaw = leg.rel, leg.rel_yaw
                    leg.swing_s0 = min(max((frac - DUTY) / (1.0 - DUTY), 0.0), 1.0 - 1e-9)

    # -- the frame -----------------------------------------------------------------------

    @staticmethod
    def _rolled(leg: _Leg, pitch: float) -> tuple[float, float]:
        """Ankle (forward shift, height above the floor) of a foot pitched by ``pitch``
        (positive: heel up, rolling over the ball; negative: toes up, on the heel)
        whose contact point stays where it is when the foot is flat."""
        if pitch == 0.0:
            return 0.0, leg.ankle_height
        c, s = math.cos(pitch), math.sin(pitch)
        lever = leg.ball if pitch > 0.0 else -leg.heel
        return lever * (1.0 - c) + leg.ankle_height * s, leg.ankle_height * c + lever * s

    def _planted(self, leg: _Leg, frac: float, scale: float, psi: float
                 ) -> tuple[complex, float, float, float]:
        """A stance foot at gait fraction ``frac`` under a body heading ``psi``: (ankle
        floor position, ankle height above the floor, pitch, heading): on its heel
        first, flat, then on the ball of the foot; turned further than PIVOT from the
        body, it pivots on the ball of the foot."""
        yaw = min(max(leg.foot_yaw, psi - PIVOT), psi + PIVOT)
        ankle = leg.foot
        if yaw != leg.foot_yaw:  # the ball stays where it is, the heel swings round
            ankle = leg.foot + (cmath.exp(1j * leg.foot_yaw) - cmath.exp(1j * yaw)) * leg.ball
        sigma = frac / DUTY
        if sigma < HEEL_STRIKE_END:
            x = sigma / HEEL_STRIKE_END
            pitch = -scale * HEEL_STRIKE * (1.0 - x * x * (3.0 - 2.0 * x))
        else:
            x = min(max((sigma - HEEL_RISE_START) / (1.0 - HEEL_RISE_START), 0.0), 1.0)
            pitch = scale * HEEL_RISE * x * x * (3.0 - 2.0 * x)
        shift, height = self._rolled(leg, pitch)
        if shift == 0.0:
            return ankle, height, pitch, yaw
        return ankle + cmath.exp(1j * yaw) * shift, height, pitch, yaw

    def _pelvis(self, phase: float, scale: float
                ) -> tuple[Rows, float, tuple[float, float, float]]:
        """The pelvis rotation, the lateral sway and the pelvis DOF (tilt, obliquity,
        rotation) at a gait phase, for a step ``scale`` times the nominal one."""
        two_pi_phase = 2.0 * math.pi * phase  # the left leg lands at whole phases
        mid_left = two_pi_phase - math.pi * DUTY  # the middle of the left stance
        tilt = scale * PELVIS_TILT * math.sin(2.0 * two_pi_phase)
        obliquity = scale * PELVIS_OBLIQUITY * math.cos(mid_left)
        rotation = -scale * PELVIS_ROTATION * math.cos(two_pi_phase)
        pa = self._pelvis_axes
        r_pelvis = rotate_by(rotate_by(axis_matrix(pa[0], tilt), pa[1], obliquity), pa[2],
                             rotation)
        return (r_pelvis, scale * self.params["sway"] * math.cos(mid_left),
                (tilt, obliquity, rotation))

    @staticmethod
    def _reach_height(leg: _Leg, r_pelvis: Rows, sway: float, ankle: complex,
                      ankle_y: float) -> float:
        """The highest Global Motion height from which the leg reaches its ankle target
        (``ankle``: forward + i lateral in the walking frame; ``ankle_y``: world)."""
        ox, oy, oz = apply(r_pelvis, leg.hip)
        dh = abs(ankle - complex(oz, ox + sway))
        reach = REACH * leg.limb.reach
        return ankle_y + math.sqrt(max(reach * reach - dh * dh, 1e-8)) - oy

    @staticmethod
    def _turn_ahead(profile: WalkProfile, tau: float) -> float:
        """How far ahead of the heading a foot lands when turning: half the turn its
        stance will see, so that it stays within reach of the turning hips."""
        ahead = profile.turning * DUTY / profile.cadence(tau)
        return min(max(ahead, -PIVOT), PIVOT)

    def _events(self, profile: WalkProfile, phase: float) -> None:
        """Lift-offs and landings up to ``phase``, in time order, each at its exact time."""
        legs = self._legs
        while True:
            k = 0 if legs[0].next_event - _LEG_PHASE[0] <= legs[1].next_event - _LEG_PHASE[1] \
                else 1
            leg, offset = legs[k], _LEG_PHASE[k]
            event = leg.next_event
            if event - offset > phase:
                return
            tau = profile.tau_of_phase(event - offset)
            psi = profile.heading(tau)
            where = profile.position(tau)
            forward = cmath.exp(1j * psi)
            step = profile.step_length(tau)
            if leg.in_swing:  # a landing: plant the foot where the step leads
                leg.foot = where + forward * complex(DUTY * step, leg.lateral)
                leg.foot_yaw = psi + self._turn_ahead(profile, tau)
                leg.in_swing = False
                leg.next_event = event + DUTY
            else:  # a lift-off: the swing starts from the foot as the stance leaves it
                scale = step / profile.nominal_step(tau)
                ankle, height, pitch, yaw = self._planted(leg, DUTY, scale, psi)
                leg.swing_from = (ankle - where) / forward
                leg.swing_yaw = yaw - psi
                leg.swing_height = height - leg.ankle_height
                leg.swing_pitch = pitch
                leg.lift_time = profile.t0 + tau
                r_pelvis, sway, _ = self._pelvis(event - offset, scale)
                leg.lift_reach = self._reach_height(leg, r_pelvis, sway, leg.swing_from,
                                                    self.params["floor"] + height)
                leg.swing_s0 = 0.0
                leg.in_swing = True
                leg.next_event = math.floor(event) + 1.0

    def generate(self, t: float) -> None:
        profile = self._profile
        assert profile is not None
        self._last_t = t
        p = self.params
        tau = t - profile.t0
        phase = profile.phase(tau)
        self._events(profile, phase)
        psi = profile.heading(tau)
        where = profile.position(tau)
        forward = cmath.exp(1j * psi)
        step = profile.step_length(tau)
        scale = step / profile.nominal_step(tau)
        two_pi_phase = 2.0 * math.pi * phase  # the left leg lands at whole phases
        floor = p["floor"]

        # Pelvis DOF and the lateral sway toward the stance foot.
        r_pelvis, sway, (tilt, obliquity, rotation) = self._pelvis(phase, scale)
        body = where + forward * 1j * sway
        r_gm = _yaw_rows(psi)
        r_hips = mul(r_gm, r_pelvis)

        # Ankle targets: floor position, height, foot heading and pitch (heel up).
        targets = []
        lift = p["foot_lift"] * min(1.0, scale + abs(profile.turning))
        turn_ahead = self._turn_ahead(profile, tau)
        for leg, offset in zip(self._legs, _LEG_PHASE, strict=True):
            frac = (phase + offset) % 1.0
            if not leg.in_swing:
                ankle, height, pitch, yaw = self._planted(leg, min(frac, DUTY), scale, psi)
                leg.rel = (ankle - where) / forward
                leg.rel_yaw = yaw - psi
            else:
                s = min(max((frac - DUTY) / (1.0 - DUTY), 0.0), 1.0)
                s0 = leg.swing_s0
                u = (s - s0) / (1.0 - s0)
                strike = -scale * HEEL_STRIKE
                strike_shift, strike_height = self._rolled(leg, strike)
                land = complex(DUTY * step + strike_shift, leg.lateral)
                # Hermite in the walking frame: it leaves the floor at ground speed and
                # comes down with the body (reaching forward to the very end).
                tangent = -2.0 * step * (1.0 - DUTY) * (1.0 - s0) + 0j
                u2, u3 = u * u, u * u * u
                rel = ((2 * u3 - 3 * u2 + 1) * leg.swing_from + (u3 - 2 * u2 + u) * tangent
                       + (-2 * u3 + 3 * u2) * land)
                smooth = 3 * u2 - 2 * u3
                leg.rel = rel
                leg.rel_yaw = (1.0 - smooth) * leg.swing_yaw + smooth * turn_ahead
                ankle = where + forward * rel
                yaw = psi + leg.rel_yaw
                up = s * s * (3.0 - 2.0 * s)
                pitch = leg.swing_pitch * (1.0 - up) + strike * up
                height = (leg.ankle_height + leg.swing_height * (1.0 - up)
                          + (strike_height - leg.ankle_height) * up
                          + lift * 0.5 * (1.0 - math.cos(2.0 * math.pi * s)))
            targets.append((ankle, floor + height, yaw, pitch))

        # The height that keeps the planted ankles within reach (smooth minimum); a
        # swinging leg only bounds how fast the pelvis leaves its lift-off height and
        # comes down to the height its landing will need.
        heights = []
        hips = []
        cadence = profile.cadence(tau)
        for leg, offset, (_, ay, _, _) in zip(self._legs, _LEG_PHASE, targets, strict=True):
            hips.append(apply(r_hips, leg.hip))
            if not leg.in_swing:
                heights.append(self._reach_height(leg, r_pelvis, sway, leg.rel, ay))
                continue
            landing = leg.next_event - offset
            key = (landing, scale, step, floor)
            if leg.land_key != key:  # the same all through a steady step
                r_land, sway_land, _ = self._pelvis(landing, scale)
                strike_shift, strike_height = self._rolled(leg, -scale * HEEL_STRIKE)
                leg.land_key = key
                leg.land_reach = self._reach_height(
                    leg, r_land, sway_land, complex(DUTY * step + strike_shift, leg.lateral),
                    floor + strike_height)
            land = leg.land_reach
            to_land = (landing - phase) / (0.5 * cadence)
            heights.append(min(leg.lift_reach + SWING_RATE * (t - leg.lift_time),
                               land + SWING_RATE * to_land))
        a, b = heights
        y = min(a, b) - SOFTMIN * math.log1p(math.exp(-abs(a - b) / SOFTMIN))

        gm = self.scope.gm
        gm[:3, :3] = r_gm
        gm[0, 3], gm[1, 3], gm[2, 3] = body.imag, y, body.real
        out = self._out
        pp = self._pelvis_pos
        out[pp[0]], out[pp[1]], out[pp[2]] = tilt, obliquity, rotation

        for k, (leg, (ankle, ay, yaw, pitch), (ox, oy, oz)) in enumerate(
                zip(self._legs, targets, hips, strict=True)):
            d = apply_t(r_hips, (ankle.imag - body.imag - ox, ay - y - oy,
                                 ankle.real - body.real - oz))
            rot, knee, _ = leg.limb.solve(d, apply_t(r_hips, (math.sin(yaw), 0.0,
                                                              math.cos(yaw))))
            angles, clamped = leg.limb.root_angles.angles(rot)
            if clamped:
                rot = leg.limb.root_angles.matrix(angles)
            hp = self._hip_pos[k]
            out[hp[0]], out[hp[1]], out[hp[2]] = angles
            out[self._knee_pos[k]] = knee
            shank = rotate_by(mul(r_hips, rot), leg.knee_axis, knee)
            foot = _yaw_rows(yaw)
            if pitch:
                foot = rotate_by(foot, _X, pitch)
            ankle_angles, _ = leg.ankle.angles(mul_tn(shank, foot))
            ap = self._ankle_pos[k]
            out[ap[0]], out[ap[1]], out[ap[2]] = ankle_angles
            out[self._toes_pos[k]] = -pitch  # the toes stay on the floor

        if self._arm_pos:
            swing = scale * p["arm_swing"] * math.cos(two_pi_phase)
            for k, sign in enumerate((-1.0, 1.0)):  # the left arm goes back as the left leg lands
                flexion = sign * swing
                ap = self._arm_pos[k]
                out[ap[0]] = flexion
                out[ap[1]] = ARM_ABDUCTION
                forward_share = max(flexion, 0.0) / p["arm_swing"] if p["arm_swing"] else 0.0
                out[ap[2]] = ELBOW_BASE + ELBOW_SWING * forward_share
        self.scope.values[:] = out
