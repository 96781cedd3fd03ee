"""Actions fed by device frames: what the daemon, its config and its control server see.

An action that takes device frames (the live-mocap action, or a plugin's) inherits
:class:`FrameConsumer` beside its action base class. The daemon then routes the frames of
the devices it names to :meth:`FrameConsumer.feed`, evaluates the agent on the frames of
its first device, offers it to the ``calibrate`` control op when it
:attr:`~FrameConsumer.needs_calibration`, and holds a configured start until it is
calibrated. None of them looks at an action's kind name.

A frame is anything shaped like ``mocapd.drivers.frame.SensorFrame`` (:class:`DeviceFrame`
names the fields the daemon itself reads); this module does not import the drivers.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

from mocapd.animation.action import ActionStateError

#: the parameter a frame consumer names its devices in (``str_list``, fixed at creation)
DEVICES_PARAM = "devices"


class DeviceFrame(Protocol):
    """The fields of a device frame that the daemon reads (``SensorFrame`` has them)."""

    device: str
    received_ns: int
    decoded_ns: int


@dataclass(frozen=True)
class CalibrationProgress:
    """Where a calibration in progress stands (for status messages and progress bars)."""

    state: str            # "waiting" (sensors missing or moving), "collecting", "done"
    progress: float       # 0..1
    reason: str = ""      # why it waits


class FrameConsumer(ABC):
    """Mixin of an action that reads device frames.

    The action declares a ``devices`` parameter (:data:`DEVICES_PARAM`, a ``str_list``
    fixed at creation) and exposes the validated names as :attr:`devices`; the first one
    triggers the agent's evaluation. An action whose :attr:`needs_calibration` is true
    implements the calibration methods and refuses to start until :attr:`calibrated`.
    """

    #: whether the action needs a calibration before it can start
    needs_calibration: ClassVar[bool] = False

    #: the devices whose frames this action reads, in priority order
    devices: list[str]

    @abstractmethod
    def feed(self, frame: Any) -> None:
        """A new frame from one of :attr:`devices` (frames of other devices are ignored)."""

    @property
    def solved_ns(self) -> int | None:
        """``time.monotonic_ns()`` when the last frame was turned into DOF values."""
        return None

    # -- calibration (only for needs_calibration = True) -----------------------------------

    @property
    def calibrated(self) -> bool:
        """Whether the action can start (always, when it needs no calibration)."""
        return not self.needs_calibration

    def calibrate(self, *, window_s: float) -> Any:
        """Begin a calibration over the next frames (``window_s`` of stillness)."""
        raise ActionStateError(f"action '{self._consumer_name}' takes no calibration")

    def calibration_progress(self) -> CalibrationProgress | None:
        """The calibration in progress, or None when none was begun."""
        return None

    def load_calibration(self, path: str | Path) -> None:
        """Use the calibration saved in ``path`` (ValueError / OSError when unusable)."""
        raise ActionStateError(f"action '{self._consumer_name}' takes no calibration")

    def save_calibration(self, path: str | Path) -> None:
        """Write the current calibration to ``path`` (atomically)."""
        raise ActionStateError(f"action '{self._consumer_name}' takes no calibration")

    @property
    def _consumer_name(self) -> str:
        return str(getattr(self, "name", type(self).__name__))


def is_frame_consumer(action_class: type) -> bool:
    """Whether actions of ``action_class`` read device frames."""
    return isinstance(action_class, type) and issubclass(action_class, FrameConsumer)
