"""SMPTE timecode arithmetic (mocapd.timecode), checked against the labels themselves:
a day of labels is enumerated field by field (skipping what drop-frame skips) and every
frame number of the day must be the index of its label, both ways, at every rate."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd import timecode as tc

DROP_FRAME = ("29.97df", "59.94df")


def day_of_labels(rate: tc.Rate) -> np.ndarray:
    """Every label of a day in order, (n, 4) hours, minutes, seconds, frames: the
    definition (drop-frame skips frames 0..dropped-1 of each minute not divisible by
    ten), not the arithmetic under test."""
    hh, mm, ss, ff = np.meshgrid(np.arange(24), np.arange(60), np.arange(60),
                                 np.arange(rate.nominal), indexing="ij")
    labels = np.stack([hh.ravel(), mm.ravel(), ss.ravel(), ff.ravel()], axis=1)
    if rate.drop:
        skipped = (labels[:, 2] == 0) & (labels[:, 3] < rate.dropped) & (labels[:, 1] % 10 != 0)
        labels = labels[~skipped]
    return labels


@pytest.mark.parametrize("name", list(tc.RATES))
def test_every_frame_of_a_day_is_its_label_both_ways(name):
    rate = tc.RATES[name]
    labels = day_of_labels(rate)
    assert len(labels) == tc.frames_per_day(rate)
    frames = np.arange(len(labels), dtype=np.int64)
    fields = np.stack(tc.label_fields(frames, rate), axis=1)
    np.testing.assert_array_equal(fields, labels)
    back = tc.label_frame(*labels.T.astype(np.int64), rate)
    np.testing.assert_array_equal(back, frames)
    # The text forms over the day, every 997th frame (a prime: every field value comes
    # round), and the scalar arithmetic agrees with the array one.
    for f in range(0, len(labels), 997):
        text = tc.to_timecode(f, rate)
        h, m, s, fr = labels[f]
        sep = ";" if rate.drop else ":"
        assert text == f"{h:02d}:{m:02d}:{s:02d}{sep}{fr:02d}"
        assert tc.from_timecode(text, rate) == f


def test_frames_per_day():
    assert tc.frames_per_day(tc.RATES["29.97df"]) == 2_589_408
    assert tc.frames_per_day(tc.RATES["59.94df"]) == 5_178_816
    assert tc.frames_per_day(tc.RATES["30"]) == 2_592_000
    assert tc.frames_per_day(tc.RATES["29.97ndf"]) == 2_592_000
    assert tc.frames_per_day(tc.RATES["25"]) == 2_160_000


@pytest.mark.parametrize(("before", "after"), [
    ("00:00:59;29", "00:01:00;02"),
    ("00:09:59;29", "00:10:00;00"),
    ("00:10:59;29", "00:11:00;02"),
    ("00:19:59;29", "00:20:00;00"),
    ("00:59:59;29", "01:00:00;00"),
    ("23:59:59;29", "00:00:00;00"),
])
def test_drop_frame_boundaries_at_29_97(before, after):
    rate = tc.RATES["29.97df"]
    frame = tc.from_timecode(before, rate)
    assert tc.to_timecode(frame + 1, rate) == after


def test_drop_frame_boundaries_at_59_94():
    rate = tc.RATES["59.94df"]
    assert tc.to_timecode(tc.from_timecode("00:00:59;59", rate) + 1, rate) == "00:01:00;04"
    assert tc.to_timecode(tc.from_timecode("00:09:59;59", rate) + 1, rate) == "00:10:00;00"


def test_known_drop_frame_numbers():
    rate = tc.RATES["29.97df"]
    assert tc.from_timecode("00:01:00;02", rate) == 1800
    assert tc.from_timecode("00:10:00;00", rate) == 17982
    assert tc.from_timecode("01:00:00;00", rate) == 107892
    assert tc.to_timecode(107892, rate) == "01:00:00;00"


def test_skipped_and_malformed_labels_are_refused():
    df = tc.RATES["29.97df"]
    for text in ("00:01:00;00", "00:01:00;01", "12:59:00;01"):
        with pytest.raises(ValueError, match="does not exist"):
            tc.from_timecode(text, df)
    assert tc.from_timecode("00:10:00;00", df) == 17982  # every tenth minute keeps them
    assert tc.from_timecode("00:01:00:00", tc.RATES["30"]) == 1800
    for text in ("24:00:00:00", "00:60:00:00", "00:00:60:00", "00:00:00:30"):
        with pytest.raises(ValueError, match="out of range"):
            tc.from_timecode(text, tc.RATES["30"])
    with pytest.raises(ValueError, match="out of range"):
        tc.from_timecode("00:00:00:25", tc.RATES["25"])
    for text in ("1:00:00:00", "00:00:00", "aa:bb:cc:dd", "00-00-00-00", ""):
        with pytest.raises(ValueError, match="expected a timecode"):
            tc.from_timecode(text, tc.RATES["30"])


def test_labels_wrap_at_midnight_frame_numbers_do_not():
    rate = tc.RATES["25"]
    day = tc.frames_per_day(rate)
    assert tc.to_timecode(day, rate) == "00:00:00:00"
    assert tc.to_timecode(day + 26, rate) == "00:00:01:01"
    assert tc.to_timecode(-1, rate) == "23:59:59:24"


@pytest.mark.parametrize(("value", "name"), [
    (24, "24"), (25.0, "25"), ("30", "30"), (" 29.97DF ", "29.97df"), ("29.97 df", "29.97df"),
    ("59.94df", "59.94df"), (48, "48"), (50, "50"), (60, "60"), ("29.97ndf", "29.97ndf"),
    (23.976, "23.976"),
])
def test_rate_names(value, name):
    assert tc.parse_rate(value).name == name


def test_bad_rates_are_refused_clearly():
    with pytest.raises(ValueError, match=r"ambiguous: say 29\.97df"):
        tc.parse_rate(29.97)
    with pytest.raises(ValueError, match=r"ambiguous: say 59\.94df"):
        tc.parse_rate("59.94")
    with pytest.raises(ValueError, match="unknown timecode rate"):
        tc.parse_rate(31)
    with pytest.raises(ValueError, match="a name or a number"):
        tc.parse_rate(True)


@pytest.mark.parametrize("name", list(tc.RATES))
def test_times_fall_in_their_frames(name):
    rate = tc.RATES[name]
    for frame in (0, 1, 2, 999, 1000, 1001, 30_000, 10**7):
        start = tc.frame_start_ns(frame, rate)
        assert tc.frame_at_ns(start, rate) == frame
        assert tc.frame_at_ns(start - 1, rate) == frame - 1
    # An hour of real time is an hour of frames at the real rate.
    assert tc.frame_at_ns(3600 * tc.NS_PER_S, rate) == int(3600 * rate.fps)


def test_drop_frame_labels_keep_to_the_clock():
    """An hour of 29.97 frames is labelled one hour (drop-frame's point), within a frame;
    non-drop labels fall 3.6 s behind."""
    hour = tc.frame_at_ns(3600 * tc.NS_PER_S, tc.RATES["29.97df"])
    assert tc.to_timecode(hour, tc.RATES["29.97df"]) in ("00:59:59;29", "01:00:00;00")
    assert tc.to_timecode(hour, tc.RATES["29.97ndf"]).startswith("00:59:56")
