"""Published postures -> a BVH file, written as they arrive.

:class:`PostureRecorder` takes the messages of one agent from a keep-all
:class:`~mocapd.protocol.Subscriber`: the first ``skeleton.<agent>`` message fixes the
BVH hierarchy (:func:`skeleton_from_message` turns it back into a
:class:`~mocapd.animation.skeleton.Skeleton`), every ``posture.<agent>`` message of that skeleton
version becomes one BVH frame. The frame time is ``--rate`` when given, else the rate
observed from the postures' stamps over sequence numbers (so lost postures do not bend
it).

Lost postures (a forward jump of the sequence number) are counted; the gap is filled by
repeating the last posture, up to ``max_fill`` frames, so that the file's time line
stays the stream's (BVH has one fixed frame time). A restarted publisher (sequence going
back) and postures of another skeleton version are counted and not filled in.

:class:`BvhStreamWriter` appends frames in chunks (every ``flush_interval_s``), with the
header's ``Frames:`` and ``Frame Time:`` fields padded to a fixed width and rewritten in
place after each chunk: the file on disk is a valid BVH after every flush, so a crash
loses at most the last chunk. The rows are produced by :func:`mocapd.io.bvh.write_bvh`
itself, so the recorder writes exactly what the offline writer would.
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mocapd.animation.skeleton import Geometry, Joint, Skeleton
from mocapd.io.bvh import write_bvh
from mocapd.io.retarget import write_bvh_target
from mocapd.protocol.schema import PostureMessage
from mocapd.protocol.skeleton_message import SkeletonMessage

__all__ = [
    "BvhStreamWriter",
    "PostureRecorder",
    "RecordingSummary",
    "skeleton_from_message",
]

log = logging.getLogger(__name__)

#: Body part given to DOF that the skeleton message leaves outside every part.
UNASSIGNED_PART = "unassigned"
#: Width of the padded ``Frames:`` and ``Frame Time:`` values in the header.
_COUNT_WIDTH = 12
_TIME_WIDTH = 24


def skeleton_from_message(message: SkeletonMessage) -> Skeleton:
    """The :class:`~mocapd.animation.skeleton.Skeleton` a skeleton message describes.

    Wire arrays are float32: axes are renormalised in float64; offsets, limits and rest
    values are taken as sent. Raises :class:`~mocapd.animation.skeleton.SkeletonError` if the
    description is not a valid skeleton.
    """
    axes = np.asarray(message.dof_axes, dtype=np.float64).reshape(-1, 3)
    norms = np.linalg.norm(axes, axis=1, keepdims=True)
    axes = axes / np.where(norms > 0, norms, 1.0)
    part_names = list(message.body_parts)
    part_of_dof = np.full(message.n_dof, -1, dtype=np.int32)
    for index, part in enumerate(part_names):
        part_of_dof[np.asarray(message.body_parts[part], dtype=np.int64)] = index
    if np.any(part_of_dof < 0):
        part_of_dof[part_of_dof < 0] = len(part_names)
        part_names.append(UNASSIGNED_PART)
    return Skeleton(
        name=message.skeleton_name,
        version=message.skeleton_version,
        node_names=message.node_names,
        parents=message.parents,
        node_types=message.node_types,
        local_offsets=np.asarray(message.offsets, dtype=np.float64),
        node_dof=message.node_dof,
        gm_node=message.gm_node,
        dof_names=message.dof_names,
        dof_axes=axes,
        dof_limits=np.asarray(message.dof_limits, dtype=np.float64),
        rest_dof=np.asarray(message.rest_dof, dtype=np.float64),
        joints=[Joint(j.name, np.asarray(j.dofs), int(j.node), j.body_part)
                for j in message.joints],
        body_part_names=part_names,
        part_of_dof=part_of_dof,
        segments=message.segments,
        geometries=[Geometry(g.name, g.shape, int(g.node), np.asarray(g.size, dtype=np.float64),
                             np.asarray(g.offset, dtype=np.float64))
                    for g in message.geometries],
    )


class BvhStreamWriter:
    """A BVH file written in chunks, valid on disk after every :meth:`flush`.

    ``frame_time`` may change until :meth:`close` (the header field is rewritten in
    place). Raises :class:`~mocapd.io.bvh.BvhError` at the first flush if the skeleton
    cannot be written as BVH, ``OSError`` if the file cannot be written.
    """

    def __init__(self, path: str | Path, skeleton: Skeleton, frame_time: float, *,
                 unit_scale: float = 100.0, precision: int = 8, target: Any = None) -> None:
        self.path = Path(path)
        #: a rig map (``mocapd.io.retarget``): the file is of that rig, not the skeleton's
        self.target = target
        self.skeleton = skeleton
        self.frame_time = float(frame_time)
        self.unit_scale = unit_scale
        self.precision = precision
        self.frames_written = 0
        self._dof: list[np.ndarray] = []
        self._gm: list[np.ndarray] = []
        self._file: Any = None
        self._count_pos = 0
        self._time_pos = 0

    @property
    def pending(self) -> int:
        """Frames added but not yet on disk."""
        return len(self._dof)

    def add(self, dof: np.ndarray, gm: np.ndarray) -> None:
        """Queue one frame: ``dof`` (n_dof,) radians, ``gm`` (4, 4)."""
        self._dof.append(np.asarray(dof, dtype=np.float64))
        self._gm.append(np.asarray(gm, dtype=np.float64))

    def _rows(self, dof: np.ndarray, gm: np.ndarray) -> tuple[list[str], list[str]]:
        """(hierarchy lines up to MOTION, frame rows) as :func:`write_bvh` writes them."""
        fd, tmp = tempfile.mkstemp(suffix=".bvh", prefix=".chunk-", dir=self.path.parent)
        os.close(fd)
        try:
            if self.target is not None:
                write_bvh_target(tmp, self.skeleton, dof, gm, self.frame_time, self.target,
                                 unit_scale=self.unit_scale, precision=self.precision)
            else:
                write_bvh(tmp, self.skeleton, dof, gm, self.frame_time,
                          unit_scale=self.unit_scale, precision=self.precision)
            lines = Path(tmp).read_text(encoding="utf-8").splitlines()
        finally:
            os.unlink(tmp)
        motion = lines.index("MOTION")
        return lines[:motion], lines[motion + 3:]

    def flush(self) -> None:
        """Append the queued frames and update the header's frame count and time."""
        if self._dof:
            header, rows = self._rows(np.stack(self._dof), np.stack(self._gm))
        elif self._file is None:  # no frame yet: the hierarchy alone
            header, _ = self._rows(self.skeleton.rest_dof[None], self.skeleton.rest_gm[None])
            rows = []
        else:
            header, rows = [], []
        if self._file is None:
            self._file = open(self.path, "wb")  # noqa: SIM115 (kept open until close)
            self._file.write(("\n".join(header) + "\nMOTION\nFrames: ").encode("utf-8"))
            self._count_pos = self._file.tell()
            self._file.write((" " * _COUNT_WIDTH + "\nFrame Time: ").encode("utf-8"))
            self._time_pos = self._file.tell()
            self._file.write((" " * _TIME_WIDTH + "\n").encode("utf-8"))
        if rows:
            self._file.write(("\n".join(rows) + "\n").encode("utf-8"))
        self.frames_written += len(rows)
        self._dof.clear()
        self._gm.clear()
        self._patch_header()

    def _patch_header(self) -> None:
        end = self._file.tell()
        count = f"{self.frames_written}".ljust(_COUNT_WIDTH)
        frame_time = f"{self.frame_time:.12g}".ljust(_TIME_WIDTH)
        self._file.seek(self._count_pos)
        self._file.write(count.encode("utf-8"))
        self._file.seek(self._time_pos)
        self._file.write(frame_time.encode("utf-8"))
        self._file.seek(end)
        self._file.flush()

    def close(self) -> None:
        """Write what is queued and close the file (a file is written even with no frame)."""
        if self._file is None or self._dof:
            self.flush()
        else:
            self._patch_header()
        self._file.close()


@dataclass(slots=True)
class RecordingSummary:
    """What a recording wrote and what it saw go wrong."""

    path: Path
    agent: str
    frames: int
    frame_time: float | None
    rate_source: str
    received: int
    gaps: int
    filled: int
    restarts: int
    skipped_before_skeleton: int
    skipped_other_skeleton: int
    skeleton_version: int | None
    #: sequence numbers of the first and last recorded postures (None: none recorded)
    first_seq: int | None = None
    last_seq: int | None = None
    #: SMPTE timecodes (label, frame number) of the first and last recorded postures
    #: that carried one, and their rate (None: the postures carried none)
    first_timecode: tuple[str, int] | None = None
    last_timecode: tuple[str, int] | None = None
    timecode_rate: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able map of the summary."""
        return {
            "path": str(self.path), "agent": self.agent, "frames": self.frames,
            "frame_time": self.frame_time, "rate_source": self.rate_source,
            "received": self.received, "gaps": self.gaps, "filled": self.filled,
            "restarts": self.restarts, "skipped_before_skeleton": self.skipped_before_skeleton,
            "skipped_other_skeleton": self.skipped_other_skeleton,
            "skeleton_version": self.skeleton_version,
            "first_seq": self.first_seq, "last_seq": self.last_seq,
            "first_timecode": _timecode_dict(self.first_timecode),
            "last_timecode": _timecode_dict(self.last_timecode),
            "timecode_rate": self.timecode_rate,
        }


def _timecode_dict(value: tuple[str, int] | None) -> dict[str, Any] | None:
    return None if value is None else {"timecode": value[0], "frame": value[1]}


class PostureRecorder:
    """Turns one agent's skeleton and posture messages into a BVH file (see module doc).

    ``rate``: frames per second of the file (None: observed). ``max_fill``: longest gap
    (in frames) filled by repeating the last posture. ``flush_interval_s``: seconds
    between two chunks written to disk (the rate estimate needs ``min_rate_frames``
    postures before the first one, unless ``rate`` is given).
    """

    def __init__(self, path: str | Path, agent: str, *, rate: float | None = None,
                 max_fill: int = 240, flush_interval_s: float = 1.0,
                 unit_scale: float = 100.0, min_rate_frames: int = 10,
                 target: Any = None) -> None:
        if rate is not None and not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate must be positive, got {rate}")
        self.path = Path(path)
        self.agent = agent
        self.rate = rate
        self.max_fill = max_fill
        self.flush_interval_s = flush_interval_s
        self.unit_scale = unit_scale
        self.min_rate_frames = min_rate_frames
        self.target = target  # a rig map, or None for the skeleton's own hierarchy
        self.skeleton_message: SkeletonMessage | None = None
        self.writer: BvhStreamWriter | None = None
        self.received = 0
        self.gaps = 0
        self.filled = 0
        self.restarts = 0
        self.skipped_before_skeleton = 0
        self.skipped_other_skeleton = 0
        self._last_seq: int | None = None
        self._first_recorded: int | None = None
        self._last_recorded: int | None = None
        self._first_timecode: tuple[str, int] | None = None
        self._last_timecode: tuple[str, int] | None = None
        self._timecode_rate: str | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        # Rate estimate: (seq, stamp ns) of the first posture since the last restart, and
        # of the newest one.
        self._first_stamp: tuple[int, int] | None = None
        self._last_stamp: tuple[int, int] | None = None
        self._stamp_source = "none"
        self._last_flush = time.monotonic()

    @property
    def frames(self) -> int:
        """Frames recorded so far (written or waiting for the next flush)."""
        return 0 if self.writer is None else self.writer.frames_written + self.writer.pending

    # ------------------------------------------------------------------ input

    def feed_skeleton(self, message: SkeletonMessage) -> None:
        """A ``skeleton.<agent>`` message: the first one fixes the file's hierarchy.

        Raises :class:`~mocapd.animation.skeleton.SkeletonError` or :class:`~mocapd.io.bvh.BvhError`
        (both ValueError) if the skeleton is invalid or cannot be written as BVH, OSError
        if the file cannot be written.
        """
        if message.agent != self.agent:
            return
        if self.skeleton_message is None:
            skeleton = skeleton_from_message(message)
            writer = BvhStreamWriter(self.path, skeleton, 1.0 / (self.rate or 100.0),
                                     unit_scale=self.unit_scale, target=self.target)
            writer.flush()  # the hierarchy now: a skeleton BVH cannot express fails here
            self.writer = writer
            self.skeleton_message = message
            log.info("recording %s (skeleton %s version %d, %d DOF) to %s", self.agent,
                     message.skeleton_name, message.skeleton_version, message.n_dof, self.path)
        elif message.skeleton_version != self.skeleton_message.skeleton_version:
            log.warning("%s: skeleton changed to version %d; the BVH keeps version %d, "
                        "postures of the new version are skipped", self.agent,
                        message.skeleton_version, self.skeleton_message.skeleton_version)

    def feed_posture(self, message: PostureMessage, received_ns: int | None = None) -> None:
        """A ``posture.<agent>`` message: one frame (plus the fill of a gap before it)."""
        if message.agent != self.agent:
            return
        self.received += 1
        seq = message.seq
        last_seq, self._last_seq = self._last_seq, seq
        if self.writer is None or self.skeleton_message is None:
            self.skipped_before_skeleton += 1
            return
        if message.skeleton_version != self.skeleton_message.skeleton_version:
            self.skipped_other_skeleton += 1
            return
        if last_seq is not None:
            if seq <= last_seq:
                self.restarts += 1
                self._first_stamp = None
                log.warning("%s: sequence went back from %d to %d (publisher restarted)",
                            self.agent, last_seq, seq)
            elif seq > last_seq + 1:
                lost = seq - last_seq - 1
                self.gaps += lost
                if self._last is not None and lost <= self.max_fill:
                    for _ in range(lost):
                        self.writer.add(*self._last)
                    self.filled += lost
                log.info("%s: %d postures lost before seq %d", self.agent, lost, seq)
        dof = np.asarray(message.dof, dtype=np.float64)
        gm = message.gm
        self.writer.add(dof, gm)
        self._last = (dof, gm)
        if self._first_recorded is None:
            self._first_recorded = seq
        self._last_recorded = seq
        if message.timecode is not None:
            self._last_timecode = (message.timecode, message.frame)
            self._first_timecode = self._first_timecode or self._last_timecode
            self._timecode_rate = message.timecode_rate
        self._note_stamp(seq, message, received_ns)
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval_s and self._rate_known():
            self._last_flush = now
            self._update_frame_time()
            self.writer.flush()

    def feed(self, message: Any) -> None:
        """A :class:`~mocapd.protocol.Message` from a Subscriber (other kinds are ignored).

        A posture's ``skeleton`` (the subscriber's cached skeleton of its version, also
        one it fetched over control) counts as that skeleton's message.
        """
        body = getattr(message, "body", message)
        if isinstance(body, SkeletonMessage):
            self.feed_skeleton(body)
        elif isinstance(body, PostureMessage):
            skeleton = getattr(message, "skeleton", None)
            if self.skeleton_message is None and isinstance(skeleton, SkeletonMessage):
                self.feed_skeleton(skeleton)
            self.feed_posture(body, getattr(message, "received_ns", None))

    # ------------------------------------------------------------------ rate

    def _note_stamp(self, seq: int, message: PostureMessage, received_ns: int | None) -> None:
        stamps = message.stamps
        for source in ("sample_ns", "publish_ns"):
            value = getattr(stamps, source)
            if value is not None:
                break
        else:
            source, value = "received_ns", received_ns
        if value is None:
            return
        if self._first_stamp is None or source != self._stamp_source:
            self._first_stamp = (seq, value)
            self._stamp_source = source
        self._last_stamp = (seq, value)

    def _rate_known(self) -> bool:
        if self.rate is not None:
            return True
        return (self._first_stamp is not None and self._last_stamp is not None
                and self._last_stamp[0] - self._first_stamp[0] >= self.min_rate_frames)

    def observed_frame_time(self) -> float | None:
        """Seconds per sequence step between the first and newest postures, if measurable."""
        if self._first_stamp is None or self._last_stamp is None:
            return None
        steps = self._last_stamp[0] - self._first_stamp[0]
        span = self._last_stamp[1] - self._first_stamp[1]
        if steps <= 0 or span <= 0:
            return None
        return span / steps / 1e9

    def _update_frame_time(self) -> None:
        if self.writer is None:
            return
        if self.rate is not None:
            self.writer.frame_time = 1.0 / self.rate
            return
        observed = self.observed_frame_time()
        if observed is not None:
            self.writer.frame_time = observed

    @property
    def rate_source(self) -> str:
        """Where the frame time comes from: ``option``, a stamp name, or ``default``."""
        if self.rate is not None:
            return "option"
        return self._stamp_source if self.observed_frame_time() is not None else "default"

    # ------------------------------------------------------------------ end

    def close(self) -> RecordingSummary:
        """Finish the file (if a skeleton arrived) and return the summary."""
        frame_time = None
        if self.writer is not None:
            self._update_frame_time()
            self.writer.close()
            frame_time = self.writer.frame_time
        version = None if self.skeleton_message is None else self.skeleton_message.skeleton_version
        return RecordingSummary(
            path=self.path, agent=self.agent,
            frames=0 if self.writer is None else self.writer.frames_written,
            frame_time=frame_time, rate_source=self.rate_source, received=self.received,
            gaps=self.gaps, filled=self.filled, restarts=self.restarts,
            skipped_before_skeleton=self.skipped_before_skeleton,
            skipped_other_skeleton=self.skipped_other_skeleton, skeleton_version=version,
            first_seq=self._first_recorded, last_seq=self._last_recorded,
            first_timecode=self._first_timecode, last_timecode=self._last_timecode,
            timecode_rate=self._timecode_rate,
        )
