"""Keyframe playback: a BVH clip as an action (paper 3.1 keyframing, 4.1 location modes).

The clip is read once at creation (:mod:`mocapd.io.bvh`) and mapped onto the agent's
skeleton: a clip of this skeleton DOF by name, a foreign one only through a joint map.
Each frame the action writes **absolute** DOF values, interpolated linearly between the
two clip frames around the current clip time, and (optionally) a Global Motion
contribution interpolated by position lerp and rotation slerp.
"""

from __future__ import annotations

import logging
import math
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mocapd.actions.oscillate import parts_of
from mocapd.animation.action import (
    BLENDED,
    ActionParameterError,
    ActionState,
    Param,
    SpecialisedAction,
)
from mocapd.animation.location import floor_motion
from mocapd.io.bvh import BvhClip, BvhError, clip_to_posture_frames, load_joint_map, read_bvh
from mocapd.rotations import matrix_to_rotvec

log = logging.getLogger(__name__)

LOCATION_MODES = ("auto", "absolute", "offset", "dynamic", "off")
END_MODES = ("hold", "stop")
# A clip position this close to a frame is that frame (no interpolation round-off).
_ON_FRAME = 1e-9
_IDENTITY3 = np.eye(3)


def shipped_clips() -> list[str]:
    """Names of the clips shipped in ``mocapd/data/clips`` (without ``.bvh``)."""
    folder = resources.files("mocapd.data") / "clips"
    if not folder.is_dir():
        return []
    return sorted(r.name.removesuffix(".bvh") for r in folder.iterdir()
                  if r.name.endswith(".bvh"))


def resolve_clip(clip: str) -> Path:
    """The file of ``clip``: an existing path, or the name of a shipped clip."""
    path = Path(clip)
    if path.is_file():
        return path
    if path.suffix != ".bvh" and path.parent == Path("."):
        resource = resources.files("mocapd.data") / "clips" / f"{clip}.bvh"
        if resource.is_file():
            with resources.as_file(resource) as real:
                return Path(real)
    shipped = ", ".join(shipped_clips()) or "none"
    raise ActionParameterError(f"keyframe: no clip file {clip!r} (shipped clips: {shipped})")


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) vectors to (..., 3, 3) cross-product matrices."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


class KeyframeAction(SpecialisedAction):
    """Plays a BVH clip: absolute DOF values, looped or once, at any speed.

    The clip time starts at ``start_offset`` on activation and advances by ``speed``
    seconds per second (negative plays backwards); a speed change while playing bends
    the time line without a jump. The clip's time runs from its first frame (0) to its
    last ((F - 1) frame time): a looping clip wraps from its last frame to its first,
    so a seamless loop repeats its first pose as its last frame. Without ``loop`` the
    clip holds its end pose (``at_end = "hold"``) or stops itself over ``release`` s.

    Scope: the DOF of the skeleton joints the clip drives (those of a clip made for this
    skeleton, or the joint map's targets present in the clip), restricted to
    ``body_parts`` when given. Location: ``off`` contributes none; otherwise the clip's
    placement goes through the location mode of the start (paper 4.1,
    :mod:`mocapd.animation.location`), ``absolute`` (the default mode), ``offset`` or
    ``dynamic`` naming the mode a start without one uses; ``auto`` is ``absolute`` for
    a full-body clip and ``off`` when ``body_parts`` restricts it. A looping clip
    started in ``offset`` or ``dynamic`` mode carries its floor displacement over from
    lap to lap (an ``absolute`` one goes back to its recorded start each lap).
    """

    kind: ClassVar[str] = "keyframe"
    rehearsable = True  # (a function of the time: tests/animation/test_rehearse.py)
    modes: ClassVar[tuple[str, ...]] = (BLENDED,)
    #: Parameters that name files: a scenario resolves them relative to itself.
    PATH_PARAMS: ClassVar[tuple[str, ...]] = ("clip", "joint_map")
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("clip", "str", "", "BVH file, or the name of a shipped clip", runtime=False),
        Param("joint_map", "str", "", "joint map for a foreign skeleton: a shipped map name "
              "(cmu) or a TOML file; empty for a clip of this skeleton", runtime=False),
        Param("scale", "float", 0.01, "metres per clip length unit (0.01: centimetres)",
              1e-6, 1e3, runtime=False, unit="m"),
        Param("fit_height", "bool", True, "with a joint map, scale the root path to this "
              "skeleton's spine-base height", runtime=False),
        Param("body_parts", "str_list", (), "play only these body parts (default: all the "
              "clip drives)", runtime=False),
        Param("location", "str", "auto", "location mode", choices=LOCATION_MODES,
              runtime=False),
        Param("loop", "bool", False, "wrap from the last frame to the first"),
        Param("speed", "float", 1.0, "clip seconds per second (negative: backwards)",
              -10.0, 10.0),
        Param("start_offset", "float", 0.0, "clip time at activation", 0.0, 1e6, unit="s"),
        Param("at_end", "str", "hold", "without loop, at the clip's end: hold the last "
              "pose or stop", choices=END_MODES),
        Param("release", "float", 0.3, "fade-out when stopping at the end", 0.0, 10.0,
              unit="s"),
    )

    def __init__(self, name: str, skeleton: Any, **params: Any) -> None:
        super().__init__(name, skeleton, **params)
        self._position = 0.0  # clip time, unwrapped (laps counted through it)
        self._last_t: float | None = None
        self._ended = False

    # -- creation ------------------------------------------------------------------------

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        p = self.params
        if not p["clip"]:
            raise ActionParameterError("keyframe: parameter 'clip' is required "
                                       f"(a BVH file or one of: {', '.join(shipped_clips())})")
        path = resolve_clip(p["clip"])
        try:
            clip = read_bvh(path)
        except BvhError as exc:
            raise ActionParameterError(f"keyframe: {exc}") from None
        if clip.n_frames == 0:
            raise ActionParameterError(f"keyframe: {path}: the clip has no frames")
        joints, all_dof, all_gm = self._map_clip(clip, skeleton)
        driven = np.unique(np.concatenate(
            [np.asarray(skeleton.joint(j).dofs, dtype=np.intp) for j in joints]
            or [np.zeros(0, dtype=np.intp)]))
        if p["body_parts"]:
            mask = self._parts_mask(skeleton, p["body_parts"])
            driven = driven[mask[driven]]
            if driven.size == 0:
                raise ActionParameterError(
                    f"keyframe: {path}: the clip drives none of the body parts "
                    f"{', '.join(p['body_parts'])}")
        location = p["location"]
        if location == "auto":
            location = "off" if p["body_parts"] else "absolute"
        self.location_mode = location
        self.default_location = {"offset": "offset", "dynamic": "dynamic"}.get(
            location, "default")
        if driven.size == 0 and location == "off":
            raise ActionParameterError(f"keyframe: {path}: the clip drives no DOF of "
                                       f"{skeleton.name} and the location is off")
        self.clip_path = path
        self._load_frames(clip, all_dof, all_gm, driven)
        return parts_of(skeleton, driven) if driven.size else set(), driven, location != "off"

    def _map_clip(self, clip: BvhClip, skeleton: Any
                  ) -> tuple[list[str], np.ndarray, np.ndarray]:
        """The skeleton joints the clip drives, and the whole-body postures (dof, gm)."""
        p = self.params
        try:
            if not p["joint_map"]:
                dof, gm = clip_to_posture_frames(clip, skeleton, scale=p["scale"])
                joints = [n for n in clip.joint_names if skeleton.has_joint(n)]
            else:
                jmap = load_joint_map(p["joint_map"])
                dof, gm = clip_to_posture_frames(clip, skeleton, jmap, scale=p["scale"],
                                                 fit_height=p["fit_height"])
                present = set(clip.joint_names)
                joints = sorted({h for f, h in jmap.joints.items() if f in present})
        except BvhError as exc:
            raise ActionParameterError(f"keyframe: {exc}") from None
        return joints, dof, gm

    @staticmethod
    def _parts_mask(skeleton: Any, parts: tuple[str, ...]) -> np.ndarray:
        try:
            return skeleton.body_part_mask(list(parts))
        except ValueError as exc:
            raise ActionParameterError(f"keyframe: {exc}") from None

    def _load_frames(self, clip: BvhClip, dof: np.ndarray, gm: np.ndarray,
                     driven: np.ndarray) -> None:
        """Keep the scope's DOF frames and what the location interpolation needs."""
        self.frame_time = float(clip.frame_time)
        self.n_frames = clip.n_frames
        self._values = np.ascontiguousarray(dof[:, driven])
        gm = np.ascontiguousarray(gm)
        if not (np.isfinite(self._values).all() and np.isfinite(gm).all()):
            raise ActionParameterError(f"keyframe: {clip.path}: the mapped clip is not finite")
        self._gm = gm
        self._positions = gm[:, :3, 3].copy()
        # Slerp from frame i to i + 1 is R_i exp(a log(R_i^T R_(i+1))): per segment the
        # relative rotation's angle (<= pi: the short way) and its axis' K and K^2 for
        # Rodrigues' formula, so a frame costs two sines and one 3x3 product.
        rotations = gm[:, :3, :3]
        relative = matrix_to_rotvec(np.swapaxes(rotations[:-1], -1, -2) @ rotations[1:])
        angle = np.linalg.norm(relative, axis=-1)
        axis = relative / np.where(angle > 1e-12, angle, 1.0)[:, None]
        self._arc_angle = angle
        self._arc_k = _skew(axis)
        self._arc_k2 = self._arc_k @ self._arc_k
        # The floor displacement of one lap: last frame's floor placement from the first's.
        self._lap = floor_motion(gm[-1], gm[0])

    # -- time ----------------------------------------------------------------------------

    @property
    def duration(self) -> float:
        """The clip's length in seconds: (frames - 1) x frame time."""
        return (self.n_frames - 1) * self.frame_time

    @property
    def clip_time(self) -> float:
        """The clip time played at the last frame (within [0, duration])."""
        return self._lap_and_time(self._position)[1]

    def _lap_and_time(self, position: float) -> tuple[int, float]:
        """``(lap, time within the clip)`` of an unwrapped clip position."""
        length = self.duration
        if length <= 0.0:
            return 0, 0.0
        if not self.params["loop"]:
            return 0, min(max(position, 0.0), length)
        lap = math.floor(position / length)
        return lap, position - lap * length

    def _split(self, position: float) -> tuple[int, float]:
        """``(frame index, fraction to the next frame)`` of an unwrapped clip position."""
        _, local = self._lap_and_time(position)
        u = local / self.frame_time
        i = math.floor(u + _ON_FRAME)
        a = u - i
        last = self.n_frames - 1
        if i >= last:
            return last, 0.0
        return i, (0.0 if a < _ON_FRAME else a)

    # -- life cycle ----------------------------------------------------------------------

    def on_activate(self, t: float) -> None:
        self._position = self.params["start_offset"]
        self._last_t = t
        self._ended = False

    def _clip_gm(self, position: float) -> np.ndarray:
        """The clip's placement at an unwrapped position (within its lap)."""
        i, a = self._split(position)
        if a == 0.0:
            return self._gm[i].copy()
        theta = a * self._arc_angle[i]
        step = _IDENTITY3 + math.sin(theta) * self._arc_k[i] + \
            (1.0 - math.cos(theta)) * self._arc_k2[i]
        out = np.eye(4)
        out[:3, :3] = self._gm[i, :3, :3] @ step
        out[:3, 3] = (1.0 - a) * self._positions[i] + a * self._positions[i + 1]
        return out

    def generate(self, t: float) -> None:
        p = self.params
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        self._position += p["speed"] * dt
        self._check_end()
        i, a = self._split(self._position)
        values = self.scope.values
        if a == 0.0:
            values[:] = self._values[i]
        else:
            np.multiply(self._values[i], 1.0 - a, out=values)
            values += a * self._values[i + 1]
        if self.scope.drives_location:
            self.scope.gm[:] = self._location()

    def _check_end(self) -> None:
        p = self.params
        if p["loop"] or self._ended:
            return
        speed = p["speed"]
        if (speed > 0 and self._position >= self.duration) or (speed < 0 and self._position <= 0):
            self._ended = True
            if p["at_end"] == "stop" and self.state in (ActionState.STARTING,
                                                        ActionState.ACTIVE):
                self.stop(p["release"], t=self._last_t)

    def _location(self) -> np.ndarray:
        """This frame's placement: the clip's, with its laps' floor displacement carried
        over when the location mode adjusts it (offset, dynamic)."""
        clip_gm = self._clip_gm(self._position)
        if self.location.mode == "default":
            return clip_gm
        lap, _ = self._lap_and_time(self._position)
        return np.linalg.matrix_power(self._lap, lap) @ clip_gm

    def describe_state(self) -> dict[str, Any]:
        out = super().describe_state()
        out["clip_time"] = self.clip_time
        return out
