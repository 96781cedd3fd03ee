"""SMPTE timecode: frame numbers <-> ``HH:MM:SS:FF`` labels, and times -> frame numbers.

A leaf module (standard library only): pure functions over a :class:`Rate`.

A frame number counts every frame since ``00:00:00:00`` at the rate's real frame rate
(30000/1001 frames per second at 29.97). A label counts ``nominal`` frames per labelled
second (30 at 29.97). At a drop-frame rate (29.97 DF, 59.94 DF) the labels skip the
first ``nominal // 15`` frame numbers of every minute (``;00`` and ``;01`` at 29.97,
``;00`` to ``;03`` at 59.94) except every tenth minute, so that a label stays within
about 86 ms a day of the clock; drop-frame labels are written with ``;`` before the
frames (``00:01:00;02``). Non-drop labels at 29.97 fall behind the clock by 3.6 s an
hour. Labels wrap at 24 hours; frame numbers do not (:func:`to_timecode` wraps them).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

__all__ = [
    "RATES",
    "Rate",
    "TimecodeClock",
    "frame_at_ns",
    "frame_start_ns",
    "frames_per_day",
    "from_timecode",
    "label_fields",
    "label_frame",
    "parse_rate",
    "parse_timecode",
    "time_of_day_ns",
    "to_timecode",
]

NS_PER_S = 1_000_000_000
SECONDS_PER_DAY = 86_400


@dataclass(frozen=True, slots=True)
class Rate:
    """A timecode rate: ``nominal`` labelled frames per second, a real rate of
    ``numerator / denominator`` frames per second, drop-frame labels or not."""

    name: str
    nominal: int
    numerator: int
    denominator: int = 1
    drop: bool = False

    @property
    def fps(self) -> float:
        """Real frames per second."""
        return self.numerator / self.denominator

    @property
    def dropped(self) -> int:
        """Labels skipped at the start of each minute not divisible by ten (0: none)."""
        return self.nominal // 15 if self.drop else 0


#: The rates a timecode may have, by the name :func:`parse_rate` accepts.
RATES: dict[str, Rate] = {r.name: r for r in (
    Rate("23.976", 24, 24000, 1001),
    Rate("24", 24, 24),
    Rate("25", 25, 25),
    Rate("29.97df", 30, 30000, 1001, drop=True),
    Rate("29.97ndf", 30, 30000, 1001),
    Rate("30", 30, 30),
    Rate("48", 48, 48),
    Rate("50", 50, 50),
    Rate("59.94df", 60, 60000, 1001, drop=True),
    Rate("59.94ndf", 60, 60000, 1001),
    Rate("60", 60, 60),
)}

_ALIASES = {"29.97 df": "29.97df", "29.97-df": "29.97df", "59.94 df": "59.94df",
            "59.94-df": "59.94df", "29.97 ndf": "29.97ndf", "59.94 ndf": "59.94ndf",
            "23.98": "23.976"}
_LABEL = re.compile(r"^(\d{2}):(\d{2}):(\d{2})([:;.])(\d{2})$")


def parse_rate(value: str | int | float) -> Rate:
    """The :class:`Rate` named by ``value`` (``24``, ``"29.97df"``, ``60``...).

    ValueError naming the accepted rates otherwise; a bare 29.97 or 59.94 is refused as
    ambiguous (say ``df`` or ``ndf``)."""
    if isinstance(value, bool) or not isinstance(value, str | int | float):
        raise ValueError(f"a timecode rate is a name or a number, not {value!r}")
    if isinstance(value, str):
        text = value.strip().lower()
    elif float(value).is_integer():
        text = str(int(value))
    else:
        text = f"{value:g}"
    text = _ALIASES.get(text, text)
    if text in RATES:
        return RATES[text]
    if text in ("29.97", "59.94"):
        raise ValueError(f"timecode rate {value!r} is ambiguous: say {text}df (drop-frame) "
                         f"or {text}ndf (non-drop)")
    raise ValueError(f"unknown timecode rate {value!r} (known: {', '.join(RATES)})")


def frames_per_day(rate: Rate) -> int:
    """Frame numbers in 24 hours of labels (2,589,408 at 29.97 DF, 2,592,000 at 30)."""
    per_ten_minutes = rate.nominal * 600 - 9 * rate.dropped
    return 144 * per_ten_minutes


def label_fields(frame: Any, rate: Rate) -> tuple[Any, Any, Any, Any]:
    """``(hours, minutes, seconds, frames)`` of the label of frame number ``frame``
    (wrapped at 24 hours). Integer arithmetic only: ``frame`` may be an int or a numpy
    integer array (then four arrays)."""
    frame = frame % frames_per_day(rate)
    drop = rate.dropped
    if drop:
        per_minute = rate.nominal * 60 - drop
        per_ten = rate.nominal * 600 - 9 * drop
        tens, rest = divmod(frame, per_ten)
        # The first minute of each ten keeps every label; the nine after skip ``drop``.
        later = (rest - rate.nominal * 60) // per_minute + 1  # 0 or -1 in the first
        frame = frame + 9 * drop * tens + drop * ((later + abs(later)) // 2)
    seconds, ff = divmod(frame, rate.nominal)
    minutes, ss = divmod(seconds, 60)
    hh, mm = divmod(minutes, 60)
    return hh, mm, ss, ff


def label_frame(hh: Any, mm: Any, ss: Any, ff: Any, rate: Rate) -> Any:
    """The frame number of the label ``hh:mm:ss:ff`` (fields in range, not a skipped
    label: :func:`from_timecode` checks); ints or numpy integer arrays."""
    minutes = 60 * hh + mm
    return (minutes * 60 + ss) * rate.nominal + ff - rate.dropped * (minutes - minutes // 10)


def to_timecode(frame: int, rate: Rate) -> str:
    """The label of frame number ``frame`` (wrapped at 24 hours; negative counts back
    from midnight), ``;`` before the frames at a drop-frame rate."""
    hh, mm, ss, ff = label_fields(int(frame), rate)
    return f"{hh:02d}:{mm:02d}:{ss:02d}{';' if rate.drop else ':'}{ff:02d}"


def parse_timecode(text: str) -> tuple[int, int, int, int]:
    """``(hours, minutes, seconds, frames)`` of ``HH:MM:SS:FF`` (``;`` or ``.`` before
    the frames allowed); ValueError for anything else."""
    m = _LABEL.match(text.strip()) if isinstance(text, str) else None
    if m is None:
        raise ValueError(f"expected a timecode HH:MM:SS:FF, got {text!r}")
    return int(m.group(1)), int(m.group(2)), int(m.group(3)), int(m.group(5))


def from_timecode(text: str, rate: Rate) -> int:
    """The frame number of label ``text`` at ``rate``; ValueError for a malformed label,
    a field out of range, or a label drop-frame counting skips."""
    hh, mm, ss, ff = parse_timecode(text)
    if hh > 23 or mm > 59 or ss > 59 or ff >= rate.nominal:
        raise ValueError(f"timecode {text!r} out of range (hours < 24, minutes and seconds "
                         f"< 60, frames < {rate.nominal})")
    drop = rate.dropped
    if drop and ss == 0 and ff < drop and mm % 10:
        raise ValueError(f"timecode {text!r} does not exist at {rate.name} (drop-frame "
                         f"skips frames 0..{drop - 1} of minutes not divisible by ten)")
    return label_frame(hh, mm, ss, ff, rate)


def frame_at_ns(ns: int, rate: Rate) -> int:
    """The frame that ``ns`` nanoseconds after frame 0 fall in (floor; exact integers)."""
    return (int(ns) * rate.numerator) // (rate.denominator * NS_PER_S)


def frame_start_ns(frame: int, rate: Rate) -> int:
    """Nanoseconds from frame 0 to the start of ``frame`` (rounded up, so that
    ``frame_at_ns(frame_start_ns(n)) == n``)."""
    return -((-int(frame) * rate.denominator * NS_PER_S) // rate.numerator)


def time_of_day_ns(wall_ns: int, utc_offset_s: int = 0) -> int:
    """Nanoseconds since midnight of the wall-clock time ``wall_ns`` (ns since the Unix
    epoch) in a time zone ``utc_offset_s`` east of UTC."""
    return (int(wall_ns) + int(utc_offset_s) * NS_PER_S) % (SECONDS_PER_DAY * NS_PER_S)


class TimecodeClock:
    """Frame numbers of times on a monotonic clock: ``start_frame`` begins at
    ``anchor_ns``, and then one frame per ``1 / rate.fps`` seconds (``advance="time"``),
    or one frame per :meth:`stamp` of each ``key`` (``advance="posture"``: the n-th
    posture of an agent is ``start_frame + n``, for streams published at the timecode
    rate). Frame numbers never go below 0. No clock is read here: the caller passes the
    times."""

    ADVANCES = ("time", "posture")

    def __init__(self, rate: Rate, start_frame: int, anchor_ns: int,
                 advance: str = "time") -> None:
        if advance not in self.ADVANCES:
            raise ValueError(f"advance must be one of {', '.join(self.ADVANCES)}, "
                             f"got {advance!r}")
        self.rate = rate
        self.start_frame = int(start_frame)
        self.anchor_ns = int(anchor_ns)
        self.advance = advance
        self._counts: dict[str, int] = {}

    def frame_at(self, monotonic_ns: int) -> int:
        """The frame number the time ``monotonic_ns`` falls in."""
        return max(0, self.start_frame + frame_at_ns(monotonic_ns - self.anchor_ns, self.rate))

    def stamp(self, key: str, monotonic_ns: int) -> tuple[str, int]:
        """``(label, frame number)`` of the next posture of ``key`` at ``monotonic_ns``."""
        if self.advance == "posture":
            n = self._counts.get(key, 0)
            self._counts[key] = n + 1
            frame = self.start_frame + n
        else:
            frame = self.frame_at(monotonic_ns)
        return to_timecode(frame, self.rate), frame
