"""Stream decoder of Flock of Birds records: bytes in, validated ``SensorFrame``s out.

Framing (docs/devices/flock.md#flock-framing): every bird record starts with the only byte whose MSB
(the phasing bit) is set. A record is accepted only when

- it is exactly ``2 * words + buttons + group`` bytes from its phasing byte to the next
  phasing byte (so no byte of it has the MSB set, and none was lost or added), and
- the byte after it, when it has arrived, is the next record's phasing byte.

A record that ends the data received so far is accepted at once in group mode (its
address byte, checked against the configured bird, confirms the length); a stand-alone
record is held until the next byte arrives (``confirm_tail``), so that a byte inserted
into it can never pass. Anything else is a framing fault: the bytes up to the next
phasing byte are discarded, the decoder resumes with that byte (the leftover is kept,
as IGSTK does, not flushed as VRPN does), and one ``lost_sync`` is counted per run of
consecutive broken records. A lone phasing byte also voids the record that follows it:
a stray phasing byte right after a record's first byte would otherwise pass as that
record with a wrong first byte.

Plausibility on records whose framing is intact (a flipped bit inside a word):
quaternions whose norm is off by more than the 14-bit quantisation allows, matrices
that are not rotations within the same bound, elevations beyond +-90 degrees and,
optionally, positions that moved faster than ``max_speed``. Such a sensor is
``valid=False`` in its frame; the other sensors still count.

Fault kinds counted in ``faults``: ``lost_sync``, ``discarded_bytes`` (n = bytes),
``bad_address``, ``bad_button``, ``quaternion_norm``, ``matrix_not_rotation``,
``elevation_range``, ``jump``, ``missing_bird`` (n = birds absent from an emitted frame).
"""

from __future__ import annotations

import bisect
import logging
import re
import time
from collections.abc import Sequence

import numpy as np

from mocapd import jit
from mocapd.drivers.flock.commands import (
    FORMATS,
    INCH,
    WORD_FULL_SCALE,
    RecordFormat,
    record_length,
)
from mocapd.drivers.flock.words import WORD_STEP, word_table
from mocapd.drivers.frame import SensorFrame
from mocapd.faults import FaultCounter
from mocapd.rotations import (
    EPS,
    matrix_to_quat,
    quat_normalize,
    zyx_euler_to_quat,
)

log = logging.getLogger(__name__)

#: Largest error of one transmitted unit-range component: the device drops the 2 LSBs
#: of a 16-bit word (< 4 counts) after its own rounding (< 1 count): < 4/32768 = 2^-13.
COMPONENT_ERROR = WORD_STEP / WORD_FULL_SCALE
#: | |q| - 1 | <= |e| <= sqrt(4) * 2^-13 for a quaternion whose 4 components are each off
#: by less than 2^-13 (w = 1 itself is not encodable: it is sent as 0x7FFC, 1.2e-4 low).
QUATERNION_NORM_TOLERANCE = 2.0 * COMPONENT_ERROR
#: |(M M^T - I)_ij| <= |c_i||e_j| + |e_i||c_j| + |e_i||e_j| with |e| <= sqrt(3) * 2^-13.
MATRIX_TOLERANCE = 2.0 * np.sqrt(3.0) * COMPONENT_ERROR + 3.0 * COMPONENT_ERROR**2
#: Elevation (Yang) is defined on +-90 degrees: 16384 counts.
ELEVATION_LIMIT = 16384
_BUTTON_VALUES = np.array([0x00, 0x10, 0x30, 0x70])
_BUTTONS = frozenset(_BUTTON_VALUES.tolist())
#: a byte with the phasing bit: the first byte of a record
_PHASING_BYTE = re.compile(rb"[\x80-\xff]")
#: the value of each byte pair (indexed by the pair as a little-endian uint16), as a word
#: and as a unit-range value (matrix elements, quaternion components)
_WORDS = word_table()
_UNIT = _WORDS / WORD_FULL_SCALE
#: frames whose arrays are allocated together
_BLOCK_FRAMES = 16
#: word tables of position scales in use (one per scale, shared by decoders)
_POSITION_TABLES: dict[float, np.ndarray] = {}


#: the decoder's layout as the read kernel takes it (an int64 vector): these entries, then
#: the configured birds' FBB addresses in sensor order
_CFG_LENGTH, _CFG_POSITIONS, _CFG_CONJUGATE, _CFG_GROUP, _CFG_CONFIRM, _CFG_SENSORS, \
    _CFG_CYCLE, _CFG_BLOCK_ROWS, _CFG_ADDRESSES = range(9)


# One signature, compiled (or loaded) where the first decoder is built: a read never
# compiles. ``data`` is the records' bytes (Python bytes).
@jit.njit("intp(Bytes(uint8, 1, 'C', readonly=True), intp, intp, intp, int64[::1],"
          " float64[::1], float64[::1], float64[:, ::1], float64[:, ::1], boolean[::1],"
          " float64)")
def _read_kernel(data: bytes, count: int, first: int, base: int, cfg: np.ndarray,
                 position_table: np.ndarray, unit: np.ndarray, block_pos: np.ndarray,
                 block_quat: np.ndarray, block_valid: np.ndarray, tolerance: float) -> int:
    """Quaternion records decoded into rows ``base..`` of the blocks, their valid flags
    set; how many, or -1 when the read is not one it takes (nothing is written then).

    ``count >= 0``: :meth:`FlockDecoder._decode`'s direct run of ``count`` whole records
    packed in ``data``; -1 when a quaternion's norm is off 1 by more than ``tolerance``
    (the numpy path decodes the read and counts it).

    ``count < 0``: the whole of :meth:`FlockDecoder.feed`'s clean read of the buffer
    ``data`` (the bird due next has index ``first``): the phasing bit on the bytes at
    offsets 0, L, 2L... and on no other byte (the ``_clean`` regex's full match), the
    records it takes (the whole ones, less one that ends the data when ``confirm_tail``),
    in group mode their address bytes those of the birds in order from ``first`` (the
    compare with ``_cycle``), their rows within the block and every quaternion within
    the tolerance; else -1 (the decoder's general path takes the read).

    The values are :meth:`FlockDecoder._decode`'s numpy path's, bit for bit: the same
    table lookups, the norm as numpy reduces 4 contiguous values (``((q0^2 + q1^2) +
    q2^2) + q3^2``, then its square root), the division by it and the conjugation as
    ``* -1.0``.
    """
    length = cfg[_CFG_LENGTH]
    if count >= 0:
        n_rec = count
    else:
        n = len(data)
        at = 0
        while at < n:  # a record's phasing byte, then no phasing bit to its end
            if data[at] < 128:
                return -1
            end = at + length if at + length < n else n
            for i in range(at + 1, end):
                if data[i] >= 128:
                    return -1
            at += length
        n_rec = n // length
        if n_rec * length == n and cfg[_CFG_CONFIRM]:
            n_rec -= 1
        if n_rec <= 0:
            return 0
        if cfg[_CFG_GROUP]:
            if first + n_rec > cfg[_CFG_CYCLE]:
                return -1
            sensors = cfg[_CFG_SENSORS]
            bird = first
            for r in range(n_rec):
                if data[r * length + length - 1] != cfg[_CFG_ADDRESSES + bird]:
                    return -1
                bird += 1
                if bird == sensors:
                    bird = 0
        if base + n_rec > cfg[_CFG_BLOCK_ROWS]:
            return -1
    positions = cfg[_CFG_POSITIONS] != 0
    o = 6 if positions else 0
    for r in range(n_rec):  # every norm before any row is written
        j = r * length + o
        q0 = unit[data[j] | (data[j + 1] << 8)]
        q1 = unit[data[j + 2] | (data[j + 3] << 8)]
        q2 = unit[data[j + 4] | (data[j + 5] << 8)]
        q3 = unit[data[j + 6] | (data[j + 7] << 8)]
        if not abs(np.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3) - 1.0) <= tolerance:
            return -1
    conjugate = cfg[_CFG_CONJUGATE] != 0
    for r in range(n_rec):
        at = r * length
        row = base + r
        if positions:
            for k in range(3):
                j = at + 2 * k
                block_pos[row, k] = position_table[data[j] | (data[j + 1] << 8)]
        j = at + o
        q0 = unit[data[j] | (data[j + 1] << 8)]
        q1 = unit[data[j + 2] | (data[j + 3] << 8)]
        q2 = unit[data[j + 4] | (data[j + 5] << 8)]
        q3 = unit[data[j + 6] | (data[j + 7] << 8)]
        norm = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        block_quat[row, 0] = q0 / norm
        if conjugate:
            block_quat[row, 1] = (q1 / norm) * -1.0
            block_quat[row, 2] = (q2 / norm) * -1.0
            block_quat[row, 3] = (q3 / norm) * -1.0
        else:
            block_quat[row, 1] = q1 / norm
            block_quat[row, 2] = q2 / norm
            block_quat[row, 3] = q3 / norm
        block_valid[row] = True
    return n_rec


class FlockDecoder:
    """Streaming decoder of one Flock port: ``feed(data, received_ns) -> list[SensorFrame]``.

    Args:
        name: device name put in the frames.
        record_format: a key of ``commands.FORMATS`` (``"pos-quat"``, ``"pos-angles"``...).
        addresses: group mode: the FBB addresses of the configured birds, in sensor order
            (sensor i is ``addresses[i]``; records carry their address byte). None:
            stand-alone or one port per bird (no address byte, one sensor).
        scale_in: position full scale in inches (36, 72 or 144 with an ERT).
        buttons: button mode on (one button byte after the data words).
        conjugate: conjugate quaternion records (for a site whose quaternions prove to be
            the inverse of the manual's definition;
            docs/devices/flock.md#flock-orientation-sense).
        max_speed: reject positions that moved faster than this (m/s); None: off.
        measurement_period_s: the shortest time between two readings of one bird, used
            by the speed check when several records arrive in one read.
        quaternion_tolerance: allowed | |q| - 1 |; default from the quantisation.
        confirm_tail: hold a record that ends the received data until the next byte
            shows it is whole; default True stand-alone, False in group mode.
        faults: counter to use (a new one when None).
        baudrate: the line rate (how long a record takes on the wire).

    Sample times: in group mode the flock measures every bird at once and sends the
    frame when its UART is free, with no time stamp; a frame's ``sample_ns`` (the same
    for every bird) is the latest time it can have been measured: its first record's
    receive time less that record's time on the wire, or its last record's receive time
    less the time of all its records on the wire, whichever is earlier.
    """

    def __init__(self, name: str = "flock", *, record_format: str = "pos-quat",
                 addresses: Sequence[int] | None = None, scale_in: float = 36.0,
                 buttons: bool = False, conjugate: bool = False,
                 max_speed: float | None = None, measurement_period_s: float = 1 / 103.3,
                 quaternion_tolerance: float = QUATERNION_NORM_TOLERANCE,
                 confirm_tail: bool | None = None, faults: FaultCounter | None = None,
                 baudrate: float = 115200.0) -> None:
        if record_format not in FORMATS:
            raise ValueError(f"unknown record format {record_format!r}; "
                             f"one of {', '.join(FORMATS)}")
        self.name = name
        self.format: RecordFormat = FORMATS[record_format]
        self.group = addresses is not None
        self.addresses = list(addresses) if addresses is not None else []
        if self.group:
            if not self.addresses:
                raise ValueError("group mode needs at least one bird address")
            if sorted(set(self.addresses)) != self.addresses or not (
                    self.addresses[0] >= 1 and self.addresses[-1] <= 126):
                raise ValueError(f"bird addresses must increase within 1..126: {addresses}")
        self.sensors = len(self.addresses) if self.group else 1
        self.buttons = bool(buttons)
        self.record_length = record_length(self.format, group=self.group, buttons=self.buttons)
        self.position_scale = float(scale_in) * INCH / WORD_FULL_SCALE
        self.conjugate = bool(conjugate)
        self.max_speed = max_speed
        self.measurement_period_s = float(measurement_period_s)
        self.quaternion_tolerance = float(quaternion_tolerance)
        self.confirm_tail = (not self.group) if confirm_tail is None else bool(confirm_tail)
        self._confirm = int(self.confirm_tail)
        #: ``_span`` with no record of the frame placed
        self._full_span = self.sensors * self.record_length + self._confirm
        self.faults = faults or FaultCounter(name)
        self.record_wire_ns = round(self.record_length * 10 * 1e9 / float(baudrate))
        self._index_of = np.full(256, -1, dtype=np.int64)
        for i, a in enumerate(self.addresses):
            self._index_of[a] = i
        if self.position_scale not in _POSITION_TABLES:
            _POSITION_TABLES[self.position_scale] = _WORDS * self.position_scale
        self._position_table = _POSITION_TABLES[self.position_scale]
        length = self.record_length
        # A buffer of whole records at offsets 0, L, 2L... and at most the start of one
        # more: the usual read, framed without a search for phasing bytes.
        self._clean = re.compile(
            rb"(?:[\x80-\xff][\x00-\x7f]{%d})*(?:[\x80-\xff][\x00-\x7f]{0,%d})?"
            % (length - 1, length - 2))
        # The address bytes of consecutive records of birds in order, from any bird on,
        # over more records than one read can hold (None: stand-alone, no address byte).
        self._cycle = (bytes(self.addresses) * (2 + 16384 // (length * self.sensors))
                       if self.group else None)
        # A quaternion whose norm is within the tolerance of 1 is not zero: no zero check.
        self._norm_bound_nonzero = 1.0 - self.quaternion_tolerance > EPS
        # The compiled form of a clean read of quaternion records decoded in place (None:
        # the numpy path; mocapd.jit), built with the decoder, not per read.
        self._kernel = _read_kernel.compiled() if (
            self.format.orientation == "quaternion" and self._norm_bound_nonzero) else None
        # The frames' position, orientation and valid arrays are rows of blocks of
        # _BLOCK_FRAMES frames (one allocation each per block; a read that completes a
        # frame and starts the next is decoded into both in one step).
        self._block_rows = _BLOCK_FRAMES * self.sensors
        self._cfg = np.array([length, self.format.position, self.conjugate, self.group,
                              self.confirm_tail, self.sensors,
                              len(self._cycle) if self._cycle is not None else 0,
                              self._block_rows, *self.addresses], dtype=np.int64)
        # With the kernel, a feed whose buffer holds at most one record's start and whose
        # records need no other check (no button byte, no speed check) goes to it first:
        # its framing, decoding and placing in one call (_read_kernel).
        self._fast = self._kernel is not None and not self.buttons and not (
            self.max_speed is not None and self.format.position)
        self._has_position = self.format.position
        self._identity = np.zeros((self._block_rows, 4))
        self._identity[:, 0] = 1.0
        self._no_position = np.full((self._block_rows, 3), np.nan)
        self._row = self._block_rows  # no block yet
        self._ones_ns = np.ones(self.sensors, dtype=np.int64)
        self._buf = bytearray()
        # (end offset in _buf, received_ns) of each fed chunk still buffered: a record
        # held back keeps the receive time of its own last byte
        self._chunks: list[tuple[int, int]] = []
        self._in_bad_run = False
        self._after_lone_start = False
        self._sequence = 0
        # Records framed but not decoded yet: a frame's records are decoded together when
        # its last one arrives (or the next frame's first), not one read at a time.
        # ``_pending`` holds runs of whole records, ``_pending_ns`` a time per record;
        # ``_pending_run``: they are of birds in address order from the one after the
        # last placed, with valid addresses (stand-alone: any records).
        self._pending: list[bytes] = []
        self._pending_ns: list[int] = []
        self._pending_n = 0
        self._pending_run = True
        #: records the kernel's feed placed that the numpy path would still hold pending
        #: (its half-frame rule counts them: the numpy path decodes, and counts faults,
        #: when the records held are half a frame)
        self._held = 0
        #: the bird index the assembly will have placed last once the pending records
        #: are decoded (``_last_index`` when none is pending)
        self._expected_last = -1
        self._last_position = np.full((self.sensors, 3), np.nan)
        self._last_ns = np.zeros(self.sensors, dtype=np.int64)
        #: the bytes of the records a frame still needs, plus the confirming byte: what
        #: :attr:`to_frame` is once the buffer is taken off (kept with ``_expected_last``)
        self._span = 0
        #: ``len(_buf)`` as the last ``feed`` or ``reset`` left it
        self._buffered = 0
        #: what :meth:`bytes_to_frame` returns, kept up to date by every ``feed`` and
        #: ``reset`` (a stream host reads it after each read without a call)
        self.to_frame = 1
        self._new_frame()
        self._keep_to_frame()

    # -- public -------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget buffered bytes and the frame being assembled (after a device reset)."""
        self._buf.clear()
        self._chunks.clear()
        self._in_bad_run = False
        self._after_lone_start = False
        if self._pending:  # a frame cut short: its records' faults still count
            self._decode_pending()
        self._held = 0
        self._expected_last = -1
        self._last_position[:] = np.nan
        self._new_frame()
        self._keep_to_frame()

    @property
    def buffered(self) -> int:
        """Bytes kept for the next ``feed`` (an incomplete or unconfirmed record)."""
        return len(self._buf)

    def feed(self, data: bytes, received_ns: int) -> list[SensorFrame]:
        """Decode ``data`` (any split of the stream) received at host time ``received_ns``."""
        buf = self._buf
        length = self.record_length
        if data:
            was = self._buffered  # len(buf), kept by every exit (one call less)
            buf += data
            n = was + len(data)
            received_ns = int(received_ns)
            if was and n < length and data.isascii():
                # The buffer holds one record's start (framing leaves nothing else) and
                # no phasing byte came: nothing can complete or break before more bytes.
                self._chunks.append((n, received_ns))
                self._buffered = n  # _keep_to_frame, inline (the hot exits)
                need = self._span - n
                self.to_frame = need if need > 1 else 1
                return []
            if self._fast and was < length and received_ns and not self._pending and \
                    not self._after_lone_start:
                # The usual read with the kernel: at most a record's start was buffered,
                # so every record taken ends in this chunk and has its receive time. The
                # records are framed, decoded and placed at once (not held as pending:
                # their quaternions are within the tolerance, so no fault is counted
                # whenever they are decoded); -1: the general path below takes the read.
                lo = self._last_index + 1
                taken = self._kernel(bytes(buf), -1, lo, self._row + lo, self._cfg,
                                     self._position_table, _UNIT, self._block_pos,
                                     self._block_quat, self._block_valid,
                                     self.quaternion_tolerance)
                if taken >= 0:
                    if not taken:
                        self._chunks.append((n, received_ns))
                        self._buffered = n
                        need = self._span - n
                        self.to_frame = need if need > 1 else 1
                        return []
                    consumed = taken * length
                    del buf[:consumed]
                    self._buffered = n - consumed
                    self._chunks = [(n - consumed, received_ns)] if n > consumed else []
                    self._in_bad_run = False
                    # _assemble_run's placing, the values in place already
                    sensors = self.sensors
                    frames: list[SensorFrame] = []
                    while True:
                        hi = lo + taken
                        if hi > sensors:
                            hi = sensors
                        if not self._frame_ns:
                            self._first_ns = received_ns
                        self._frame_ns = received_ns
                        self._filled |= (1 << hi) - (1 << lo)
                        self._placed += hi - lo
                        if hi < sensors:  # within the frame being assembled (group)
                            self._last_index = self._expected_last = hi - 1
                            if not frames:  # the numpy path's half-frame rule
                                held = self._held + hi - lo
                                self._held = held if 2 * held < sensors else 0
                            span = self._span = (sensors - hi) * length + self._confirm
                            need = span - n + consumed
                            self.to_frame = need if need > 1 else 1
                            return frames
                        self._held = 0
                        frames.append(self._emit())
                        taken -= sensors - lo
                        if not taken:
                            self._expected_last = -1
                            span = self._span = self._full_span
                            need = span - n + consumed
                            self.to_frame = need if need > 1 else 1
                            return frames
                        lo = 0
            self._chunks.append((n, received_ns))
        else:
            n = len(buf)
            if not n:
                return []
        snapshot = bytes(buf)
        complete = None
        if not self._after_lone_start and not self.buttons and \
                self._clean.fullmatch(snapshot) is not None:
            # The usual read: whole records at offsets 0, L, 2L... and at most the start
            # of one more. Their framing is known; they are taken as _frame and _track
            # would take them when their birds are in address order (button bytes are
            # checked record by record: the general path).
            taken = n // length
            if taken * length == n and self.confirm_tail:
                taken -= 1  # the last record waits for the next byte
            if not taken:
                self._keep_to_frame()
                return []
            expected = self._expected_last
            first = expected + 1
            # In address order the last record is also the bird due next, so the general
            # path's check of a record ending the read (_tail_is_next) holds.
            if not self.group or snapshot[length - 1:taken * length:length] == \
                    self._cycle[first:first + taken]:
                consumed = taken * length
                chunks = self._chunks
                if len(chunks) == 1 or chunks[-2][0] < length:
                    self._pending_ns += [chunks[-1][1]] * taken
                else:  # the chunk holding each record's last byte gives its receive time
                    ends = [end for end, _ in chunks]
                    times = [ns for _, ns in chunks]
                    self._pending_ns += [times[bisect.bisect_left(ends, end)]
                                         for end in range(length, consumed + 1, length)]
                self._pending.append(snapshot if consumed == n else snapshot[:consumed])
                self._pending_n += taken
                self._in_bad_run = False
                del self._buf[:consumed]
                rest = n - consumed
                if not rest:
                    chunks.clear()
                elif len(chunks) == 1 or chunks[-2][0] <= consumed:
                    self._chunks = [(rest, chunks[-1][1])]
                else:
                    self._chunks = [(end - consumed, ns) for end, ns in chunks
                                    if end > consumed]
                sensors = self.sensors
                last = expected + taken
                complete = last >= sensors - 1
                if complete:
                    last %= sensors
                    if last == sensors - 1:
                        last = -1
                self._expected_last = last
        if complete is None:
            complete = self._feed_framed(snapshot)
        # Records of a frame still being received are decoded with its last, or now if
        # they are half of it or more (then the read that completes the frame, the one
        # its latency waits for, decodes only the rest).
        if not complete and 2 * (self._pending_n + self._held) < self.sensors:
            self._keep_to_frame()
            return []
        # _decode_pending, inline
        pending = self._pending
        frames = self._decode(pending[0] if len(pending) == 1 else b"".join(pending),
                              self._pending_n, self._pending_ns, self._pending_run)
        self._pending = []
        self._pending_ns = []
        self._pending_n = 0
        self._held = 0
        self._pending_run = True
        self._expected_last = self._last_index
        self._keep_to_frame()
        return frames if complete else []

    def _feed_framed(self, snapshot: bytes) -> bool:
        """Frame the buffer by its phasing bytes (any damage) and take its good records;
        whether they complete a frame."""
        ends = [end for end, _ in self._chunks]
        times = [ns for _, ns in self._chunks]
        starts = self._frame(snapshot)
        if not starts:
            return False
        length = self.record_length
        complete = False
        self._pending_run = False
        for s in starts:
            # the chunk holding the record's last byte gives its receive time
            self._pending.append(snapshot[s:s + length])
            self._pending_ns.append(times[bisect.bisect_left(ends, s + length)])
            complete = self._track(snapshot, s) or complete
        self._pending_n += len(starts)
        return complete

    def _decode_pending(self) -> list[SensorFrame]:
        """Decode the records framed so far (their faults counted) and assemble them."""
        pending = self._pending
        data = pending[0] if len(pending) == 1 else b"".join(pending)
        frames = self._decode(data, self._pending_n, self._pending_ns, self._pending_run)
        self._pending = []
        self._pending_ns = []
        self._pending_n = 0
        self._held = 0
        self._pending_run = True
        self._expected_last = self._last_index
        return frames

    def _track(self, data: bytes, start: int) -> bool:
        """Follow the record at ``start`` through the address order as :meth:`_assemble`
        will (``_expected_last``: the bird index it will have last placed); whether it
        completes a frame, i.e. whether the records pending must be decoded now."""
        if not self.group:
            return True  # every stand-alone record is a frame
        end = start + self.record_length
        i = int(self._index_of[data[end - 1]])
        if i < 0 or (self.buttons and data[start + self.format.data_bytes] not in _BUTTONS):
            return False  # dropped by the decoding (counted there)
        emits = i <= self._expected_last or i == self.sensors - 1
        self._expected_last = -1 if i == self.sensors - 1 else i
        return emits

    # -- framing ------------------------------------------------------------------------

    def _frame(self, arr: bytes) -> list[int]:
        """Start offsets of the well-framed records in ``arr`` (the buffer's bytes); trims
        the buffer."""
        n = len(arr)
        length = self.record_length
        starts = [m.start() for m in _PHASING_BYTE.finditer(arr)]
        good: list[int] = []
        consumed = 0
        first = starts[0] if starts else n
        if first:
            self._broken(first)
            consumed = first
        last = len(starts) - 1
        for k, s in enumerate(starts):
            if k < last:
                span = starts[k + 1] - s
            else:
                span = n - s
                if span < length or (span == length and self.confirm_tail):
                    break  # incomplete, or whole but not yet confirmed by the next byte
                if span == length and self.group and not self._tail_is_next(arr, s, good):
                    # A record ending the read is taken unconfirmed only when its address
                    # is the bird expected next; else (an inserted byte can make a false
                    # record end with another bird's address) wait for the next byte.
                    break
            if span == length and not self._after_lone_start:
                good.append(s)
                self._in_bad_run = False
            else:
                self._broken(span)
            # A lone phasing byte followed by a record-long span is either a stray byte
            # before a good record or a stray phasing byte that took the place of a
            # record's first byte (its X word would be wrong): the two cannot be told
            # apart, so that record is dropped too.
            self._after_lone_start = span == 1
            consumed = s + span
        del self._buf[:consumed]
        self._chunks = [(end - consumed, ns) for end, ns in self._chunks if end > consumed]
        return good

    def _tail_is_next(self, arr: bytes, start: int, good: list[int]) -> bool:
        """Whether the record at ``start`` carries the address of the bird due next."""
        previous = self._expected_last
        for g in reversed(good):   # the last record before it with a known address
            index = int(self._index_of[arr[g + self.record_length - 1]])
            if index >= 0:
                previous = index
                break
        expected = previous + 1 if 0 <= previous < self.sensors - 1 else 0
        return int(self._index_of[arr[start + self.record_length - 1]]) == expected

    def _broken(self, nbytes: int) -> None:
        self.faults.count("discarded_bytes", f"{nbytes} bytes", n=nbytes)
        if not self._in_bad_run:
            self._in_bad_run = True
            self.faults.count("lost_sync", f"{nbytes} bytes out of record framing")

    # -- values -------------------------------------------------------------------------

    def _decode(self, data: bytes, n_rec: int, record_ns: list[int],
                run: bool) -> list[SensorFrame]:
        """Decode ``n_rec`` whole records packed in ``data`` (``run``: birds in address
        order from the one after the last placed, all addresses valid, no button byte
        checked) and assemble them into frames."""
        fmt = self.format
        length = self.record_length
        # A run (the usual read) is decoded straight into the arrays of the frames it
        # goes to: rows of the block that holds the frame being assembled and the next.
        lo = self._last_index + 1
        hi = lo + n_rec
        base = self._row + lo
        end = base + n_rec
        runs = run and not (self.max_speed is not None and fmt.position) and \
            0 not in record_ns
        direct = runs and end <= self._block_rows
        kernel = self._kernel
        # With JIT on a direct run is one kernel call that puts the values and valid flags
        # in place; when it finds a quaternion out of tolerance (rare) the numpy path
        # decodes the read again and counts it.
        if not (direct and kernel is not None and kernel(
                data, n_rec, 0, base, self._cfg, self._position_table, _UNIT,
                self._block_pos, self._block_quat, self._block_valid,
                self.quaternion_tolerance) >= 0):
            # Words k..k+m-1 of each record are the byte pairs viewed as little-endian uint16
            # (np.ndarray(shape, dtype, buffer, offset, strides)): the word tables' indices.
            strides = (length, 2)
            keep = index = button = None
            if not run:
                records = np.frombuffer(data, dtype=np.uint8).reshape(n_rec, length)
                keep = np.ones(n_rec, dtype=bool)
                if self.group:
                    index = self._index_of[records[:, -1]]
                    bad = index < 0
                    if bad.any():
                        self.faults.count("bad_address",
                                          f"address bytes {records[bad, -1].tolist()}",
                                          n=int(bad.sum()))
                        keep &= ~bad
                if self.buttons:
                    button = records[:, fmt.data_bytes].astype(np.int64)
                    bad = ~np.isin(button, _BUTTON_VALUES)
                    if bad.any():
                        self.faults.count("bad_button", f"button bytes {button[bad].tolist()}",
                                          n=int(bad.sum()))
                        keep &= ~bad

            # plausible: None when every record is
            plausible = position = orientation = None
            o = 0
            if fmt.position:
                position = self._position_table.take(
                    np.ndarray((n_rec, 3), "<u2", data, 0, strides),
                    out=self._block_pos[base:end] if direct else None, mode="clip")
                o = 3
            if fmt.orientation == "quaternion":
                q = _UNIT.take(np.ndarray((n_rec, 4), "<u2", data, 2 * o, strides),
                               out=self._block_quat[base:end] if direct else None, mode="clip")
                norm = np.sqrt(np.add.reduce(q * q, axis=1, keepdims=True))  # as np.linalg.norm
                if self._norm_bound_nonzero and \
                        np.abs(norm - 1.0).max() <= self.quaternion_tolerance:
                    q /= norm
                else:
                    plausible = self._reject(
                        np.abs(norm[:, 0] - 1.0) > self.quaternion_tolerance, keep,
                        "quaternion_norm")
                    # what quat_normalize gives, without its checks unless a norm is zero
                    if (norm > EPS).all():
                        q /= norm
                    else:
                        q[...] = quat_normalize(q)
                if self.conjugate:
                    q[:, 1:] *= -1.0  # quat_conjugate, in place
                orientation = q
            elif fmt.orientation == "matrix":
                # Words are M11, M21, M31, M12... of the manual's M (transmitter -> sensor);
                # read row-major they are M^T, the sensor's orientation in the tracker frame.
                rot = _UNIT.take(np.ndarray((n_rec, 9), "<u2", data, 2 * o, strides),
                                 mode="clip").reshape(n_rec, 3, 3)
                err = np.abs(rot @ rot.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
                off = (err > MATRIX_TOLERANCE) | (np.linalg.det(rot) <= 0)
                plausible = self._reject(off, keep, "matrix_not_rotation")
                orientation = matrix_to_quat(rot)
            elif fmt.orientation == "angles":
                words = _WORDS.take(np.ndarray((n_rec, 3), "<u2", data, 2 * o, strides),
                                    mode="clip")
                plausible = self._reject(np.abs(words[:, 1]) > ELEVATION_LIMIT, keep,
                                         "elevation_range")
                orientation = angles_to_quat(words * (np.pi / WORD_FULL_SCALE))
            if not direct:
                if runs:
                    return self._assemble_run(n_rec, plausible, position, orientation,
                                              record_ns)
                if index is None:  # birds in order from the one after the last placed
                    indices = [(lo + r) % self.sensors for r in range(n_rec)]
                else:
                    indices = index.tolist()
                return self._assemble(indices, None if keep is None else keep.tolist(),
                                      plausible, position, orientation, button, record_ns)
            # _assemble_run with the values in place already
            if orientation is not None and fmt.orientation != "quaternion":
                self._block_quat[base:end] = orientation
            self._block_valid[base:end] = True if plausible is None else plausible
        sensors = self.sensors
        if hi < sensors:  # within the frame being assembled
            if not self._frame_ns:
                self._first_ns = record_ns[0]
            self._frame_ns = record_ns[-1]
            self._filled |= (1 << hi) - (1 << lo)
            self._placed += n_rec
            self._last_index = hi - 1
            return []
        frames: list[SensorFrame] = []
        a = 0
        while a < n_rec:
            lo = self._last_index + 1
            b = a + sensors - lo
            if b > n_rec:
                b = n_rec
            hi = lo + b - a
            if not self._frame_ns:
                self._first_ns = record_ns[a]
            self._frame_ns = record_ns[b - 1]
            self._filled |= (1 << hi) - (1 << lo)
            self._placed += b - a
            self._last_index = hi - 1
            if hi == sensors:
                frames.append(self._emit())
            a = b
        return frames

    def _reject(self, off: np.ndarray, keep: np.ndarray | None, kind: str) -> np.ndarray | None:
        """Count the kept records ``off`` marks; the records' plausibility (None: all)."""
        mask = off if keep is None else off & keep
        if not mask.any():
            return None
        n = int(mask.sum())
        self.faults.count(kind, f"{n} sensor readings rejected", n=n)
        return ~mask

    # -- frames -------------------------------------------------------------------------

    def _new_frame(self) -> None:
        n = self.sensors
        row = self._row + n
        if row + n > self._block_rows:
            row = self._new_block()
        self._row = row
        self._pos = self._block_pos[row:row + n]
        self._quat = self._block_quat[row:row + n]
        self._valid = self._block_valid[row:row + n]
        self._filled = 0  # bit i: bird i placed
        self._placed = 0
        if self.buttons:
            self._button = np.zeros(n, dtype=np.int64)
        self._last_index = -1
        self._frame_ns = 0
        self._first_ns = 0

    def _new_block(self) -> int:
        """Allocate the next block of frames' arrays; the row of its first frame."""
        self._block_pos = self._no_position.copy()
        self._block_quat = self._identity.copy()
        self._block_valid = np.zeros(self._block_rows, dtype=bool)
        return 0

    def _assemble_run(self, n_rec: int, plausible: np.ndarray | None,
                      position: np.ndarray | None, orientation: np.ndarray | None,
                      times: list[int]) -> list[SensorFrame]:
        """:meth:`_assemble` of records of birds in address order from the one after the
        last placed, all kept, no speed check, no zero receive time: the frames they
        complete, each frame's share placed with slices."""
        frames: list[SensorFrame] = []
        sensors = self.sensors
        a = 0
        while a < n_rec:
            lo = self._last_index + 1
            b = a + sensors - lo
            if b > n_rec:
                b = n_rec
            hi = lo + b - a
            if not self._frame_ns:
                self._first_ns = times[a]
            self._frame_ns = times[b - 1]
            if position is not None:
                self._pos[lo:hi] = position[a:b]
            if orientation is not None:
                self._quat[lo:hi] = orientation[a:b]
            self._valid[lo:hi] = True if plausible is None else plausible[a:b]
            self._filled |= (1 << hi) - (1 << lo)
            self._placed += b - a
            self._last_index = hi - 1
            if hi == sensors:
                frames.append(self._emit())
            a = b
        return frames

    def _assemble(self, indices: list[int], keep: list[bool] | None,
                  plausible: np.ndarray | None, position: np.ndarray | None,
                  orientation: np.ndarray | None, button: np.ndarray | None,
                  times: list[int]) -> list[SensorFrame]:
        """Group records into frames by address order (see docs/devices/flock.md).

        The records are followed one by one (frame boundaries, receive times, the speed
        check); their values are placed into the frame being assembled in one step per
        run of records of one frame (their bird indices increase within a run)."""
        frames: list[SensorFrame] = []
        last_bird = self.sensors - 1
        plausible_ = [True] * len(indices) if plausible is None else plausible.tolist()
        check_speed = self.max_speed is not None and self.format.position
        rows: list[int] = []
        birds: list[int] = []
        oks: list[bool] = []
        kept = range(len(indices)) if keep is None else [r for r, k in enumerate(keep) if k]
        for r in kept:
            i = indices[r]
            received_ns = times[r]
            if i <= self._last_index:  # a new frame starts before the old one completed
                self._place(rows, birds, oks, position, orientation, button)
                frames.append(self._emit())
            ok = plausible_[r]
            if ok and check_speed:
                ok = self._speed_ok(i, position[r], received_ns)
            rows.append(r)
            birds.append(i)
            oks.append(ok)
            self._last_index = i
            if not self._frame_ns:
                self._first_ns = received_ns
            self._frame_ns = received_ns
            if i == last_bird:
                self._place(rows, birds, oks, position, orientation, button)
                frames.append(self._emit())
        self._place(rows, birds, oks, position, orientation, button)
        return frames

    def _place(self, rows: list[int], birds: list[int], oks: list[bool],
               position: np.ndarray | None, orientation: np.ndarray | None,
               button: np.ndarray | None) -> None:
        """Put records ``rows`` (of distinct birds ``birds``) into the frame being
        assembled; empties the three lists."""
        if not rows:
            return
        count = len(rows)
        if birds[-1] - birds[0] == count - 1 and rows[-1] - rows[0] == count - 1:
            # consecutive birds from consecutive records (the usual frame): slices
            at: slice | list[int] = slice(birds[0], birds[-1] + 1)
            of: slice | list[int] = slice(rows[0], rows[-1] + 1)
        else:
            at, of = birds, rows
        if position is not None:
            self._pos[at] = position[of]
        if orientation is not None:
            self._quat[at] = orientation[of]
        self._valid[at] = oks
        for i in birds:
            self._filled |= 1 << i
        self._placed += count
        if button is not None:
            self._button[at] = button[of]
        rows.clear()
        birds.clear()
        oks.clear()

    def _speed_ok(self, i: int, p: np.ndarray, received_ns: int) -> bool:
        last = self._last_position[i]
        if not np.isnan(last[0]):
            dt = max((received_ns - int(self._last_ns[i])) * 1e-9, self.measurement_period_s)
            slack = 2.0 * np.sqrt(3.0) * WORD_STEP * self.position_scale
            distance = float(np.linalg.norm(p - last))
            if distance > self.max_speed * dt + slack:
                self.faults.count("jump", f"sensor {i} moved {distance:.3f} m in {dt:.3f} s")
                return False
        self._last_position[i] = p
        self._last_ns[i] = received_ns
        return True

    def bytes_to_frame(self) -> int:
        """The fewest bytes still to come before the next ``feed`` can complete a frame
        (every configured bird's record, as the address order expects them; 1 at least).
        A port reader may wait for that many (``HostedStream``): fewer cannot complete
        one, as long as no byte was lost. The same as :attr:`to_frame`."""
        return self.to_frame

    def _keep_to_frame(self) -> None:
        """Set :attr:`to_frame` (and ``_span``) from the buffer and the bird due next."""
        records = self.sensors - 1 - self._expected_last if self.group else 1
        span = self._span = records * self.record_length + self._confirm
        n = self._buffered = len(self._buf)
        wanted = span - n
        self.to_frame = wanted if wanted > 1 else 1

    def _emit(self) -> SensorFrame:
        placed = self._placed
        first_ns = self._first_ns
        sample_ns = None
        if first_ns > 0:
            # The latest time the frame can have been measured: before its first record
            # went out, which is at least one record's time on the wire before that
            # record was received and, the records following one another on the line, at
            # least all its records' time before its last one was (the tighter of the
            # two: a read that brings the whole frame at once stamps every record with
            # its end).
            wire = self.record_wire_ns
            first = first_ns - wire
            last = self._frame_ns - placed * wire
            sample_ns = self._ones_ns * (first if first < last else last)
        n = self.sensors
        if placed != n:
            absent = [a for i, a in enumerate(self.addresses) if not self._filled >> i & 1]
            self.faults.count("missing_bird", f"no record from address {absent}",
                              n=n - placed)
        # The frame's arrays are its own rows of the blocks, never written again; valid
        # is set only where a record was placed. (SensorFrame's fields in order.)
        frame = SensorFrame(self.name, self._sequence, self._pos, self._quat, self._valid,
                            self._frame_ns, time.monotonic_ns(), None, self._has_position,
                            {"buttons": self._button} if self.buttons else {}, sample_ns)
        self._sequence += 1
        # _new_frame, inline (a call less a frame)
        row = self._row + n
        if row + n > self._block_rows:
            row = self._new_block()
        self._row = row
        end = row + n
        self._pos = self._block_pos[row:end]
        self._quat = self._block_quat[row:end]
        self._valid = self._block_valid[row:end]
        self._filled = 0
        self._placed = 0
        if self.buttons:
            self._button = np.zeros(n, dtype=np.int64)
        self._last_index = -1
        self._frame_ns = 0
        self._first_ns = 0
        return frame


def angles_to_quat(zyx: np.ndarray) -> np.ndarray:
    """(R, 3) azimuth, elevation, roll (radians, rotations about Z, Y, X) to quaternions.

    The sensor's orientation is Rz(azimuth) Ry(elevation) Rx(roll), the transpose of the
    manual's matrix M, so all record formats decode to the same rotation.
    """
    return zyx_euler_to_quat(zyx)
