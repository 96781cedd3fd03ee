"""Flock of Birds command bytes, CHANGE/EXAMINE parameters, record formats and hemispheres.

Plain data from docs/devices/flock.md (#flock-commands to #flock-hemisphere). The driver
builds its commands from these tables; the codec reads record sizes and word meanings
from :data:`FORMATS`.
"""

from __future__ import annotations

from dataclasses import dataclass

# -- command bytes (docs/devices/flock.md#flock-commands) --------------------------------
POINT = 0x42  # 'B': one record (one per bird in group mode); also stops STREAM
STREAM = 0x40  # '@'
STREAM_STOP = 0x3F  # '?' (cgkit/toon); VRPN and IGSTK stop with POINT instead
CHANGE_VALUE = 0x50  # 'P' param, data (LSB first, no phasing bits)
EXAMINE_VALUE = 0x4F  # 'O' param
HEMISPHERE = 0x4C  # 'L' axis, sign
BUTTON_MODE = 0x4D  # 'M' 0/1
BUTTON_READ = 0x4E  # 'N'
RUN = 0x46  # 'F'
SLEEP = 0x47  # 'G'
FBB_RESET = 0x2F  # '/'
RS232_TO_FBB = 0xF0  # + address 1..15 (normal addressing)

# -- CHANGE/EXAMINE parameter numbers (docs/devices/flock.md#flock-parameters) ------------
PARAM_BIRD_STATUS = 0
PARAM_SOFTWARE_REVISION = 1
PARAM_CRYSTAL_SPEED = 2
PARAM_POSITION_SCALING = 3
PARAM_MEASUREMENT_RATE_COUNT = 6
PARAM_MEASUREMENT_RATE = 7
PARAM_ERROR_CODE = 10
PARAM_GROUP_MODE = 35
PARAM_FLOCK_STATUS = 36
PARAM_AUTO_CONFIG = 50

#: reply length of EXAMINE for the parameters the driver reads (normal addressing)
EXAMINE_REPLY_LENGTH = {
    PARAM_BIRD_STATUS: 2,
    PARAM_SOFTWARE_REVISION: 2,
    PARAM_CRYSTAL_SPEED: 2,
    PARAM_POSITION_SCALING: 2,
    PARAM_MEASUREMENT_RATE_COUNT: 2,
    PARAM_MEASUREMENT_RATE: 2,
    PARAM_ERROR_CODE: 1,
    PARAM_GROUP_MODE: 1,
    PARAM_FLOCK_STATUS: 14,
}

# flock-system-status bits of one unit (EXAMINE 36)
UNIT_ACCESSIBLE = 0x80
UNIT_RUNNING = 0x40
UNIT_HAS_RECEIVER = 0x20
UNIT_IS_ERC = 0x10

# bird-status word bits (EXAMINE 0)
STATUS_ERROR = 0x2000
STATUS_SLEEPING = 0x0020

#: Addresses 1..14 in normal addressing; one of them is the transmitter/ERT unit at most.
MAX_UNITS = 14

INCH = 0.0254  # metres
WORD_FULL_SCALE = 32768.0


@dataclass(frozen=True, slots=True)
class RecordFormat:
    """One output record format: its command byte and the meaning of its words."""

    name: str  #: the CLI / config value (``"pos-quat"``)
    command: int  #: the command byte that selects it
    words: int  #: 16-bit words per record (2 bytes each on the wire)
    position: bool  #: starts with X, Y, Z
    orientation: str | None  #: ``"angles"``, ``"matrix"``, ``"quaternion"`` or None

    @property
    def data_bytes(self) -> int:
        return 2 * self.words


#: docs/devices/flock.md#flock-record-formats; word order: X, Y, Z first when present, then
#: angles (Zang, Yang, Xang), matrix (column by column) or quaternion (q0 scalar first).
FORMATS: dict[str, RecordFormat] = {
    f.name: f
    for f in (
        RecordFormat("position", 0x56, 3, True, None),
        RecordFormat("angles", 0x57, 3, False, "angles"),
        RecordFormat("matrix", 0x58, 9, False, "matrix"),
        RecordFormat("pos-angles", 0x59, 6, True, "angles"),
        RecordFormat("pos-matrix", 0x5A, 12, True, "matrix"),
        RecordFormat("quaternion", 0x5C, 4, False, "quaternion"),
        RecordFormat("pos-quat", 0x5D, 7, True, "quaternion"),
    )
}

#: HEMISPHERE axis and sign bytes (docs/devices/flock.md#flock-hemisphere)
HEMISPHERES: dict[str, tuple[int, int]] = {
    "forward": (0x00, 0x00),
    "aft": (0x00, 0x01),
    "upper": (0x0C, 0x01),
    "lower": (0x0C, 0x00),
    "left": (0x06, 0x01),
    "right": (0x06, 0x00),
}

#: full scale of position words in inches
SCALES_IN = (36, 72, 144)


def record_length(fmt: RecordFormat, *, group: bool, buttons: bool) -> int:
    """Bytes per bird record: 2 per word, +1 button byte, +1 group address byte."""
    return fmt.data_bytes + int(buttons) + int(group)


def to_fbb(address: int) -> int:
    """The RS232-TO-FBB prefix byte routing the next command to ``address`` (1..14)."""
    if not 1 <= address <= MAX_UNITS:
        raise ValueError(f"FBB address {address} outside 1..{MAX_UNITS}")
    return RS232_TO_FBB + address


def receiver_addresses(birds: int, ert: bool) -> list[int]:
    """FBB addresses of the receivers: 1..N, or 2..N+1 with an ERT at address 1."""
    first = 2 if ert else 1
    return list(range(first, first + birds))


def measurement_rate_hz(crystal_mhz: float, count: int) -> float:
    """Measurement rate from EXAMINE 2 and 6, the way VRPN computes it
    (docs/devices/flock.md#flock-parameters)."""
    if crystal_mhz <= 0:
        raise ValueError("crystal speed must be positive")
    return 1000.0 / (4.0 * (count * (8.0 / crystal_mhz) / 1000.0) + 0.3)
