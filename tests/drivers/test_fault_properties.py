"""Wire faults must not reach postures: every device family under random byte damage.

Per family (docs/plausibility.md#measured): a long stream of the warm-up motion (see
``test_fault_properties_streams``), damaged with drops, inserts and flips at 1e-3 each
per byte, decoded by the model's decoder through the plausibility stage, then solved by
live mocap on the stream's own virtual clock. Claims:

1. no published reading is farther from the true record of its time than the
   plausibility stage allows (twice its per-reading bound, since the reading before may
   be off by as much);
2. the wrong readings that remain are, all but a few, wrong in one data word: one
   position word, or the orientation alone (its words are normalised together). None
   is misframed (shifted bytes, another sensor's record); the rest are several flipped
   words of one record, each position word one bit off (two flips in one record), at
   most ``OTHER_PER_READING`` of the readings; each family's figures are printed;
3. no posture DOF changes between two postures by more than the motion's own largest
   change in a frame period (or the undamaged stream's largest posture change, when
   that is larger: the solver's branch choice) plus the family's margin (the excess
   measured over many seeds plus a small allowance). The rig is deterministic (virtual
   clock from power-on, handshake included), so the undamaged allowance is the same in
   every run.

Longer soaks with before/after figures: ``benchmarks/bench_fault_soak.py``.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_fault_properties_streams import (
    FAMILIES,
    POSITION_WORD_UNIT,
    Verdict,
    clean_frames,
    clean_stream,
    damage,
    decode,
    dof_jumps,
    frame_period,
    judge,
    motion_step,
    solve,
)

RATE = 1e-3
#: Posture margin over the allowed step (the motion's own change per frame, or the
#: undamaged stream's largest, whichever is larger), per family, degrees: the largest
#: excess measured over damage seeds 0-11 on the (deterministic) rig plus
#: ``MARGIN_ALLOWANCE_DEG`` (docs/plausibility.md#the-posture-margin). The flipped
#: orientation words that moved a FASTRAK shoulder by 57.7 degrees (seed 6) are held by
#: the plausibility stage's sign-flip test; the steps of true readings at a shoulder's
#: gimbal lock (FASTRAK seed 10: 60.1, Xsens seed 4 at 100 Hz: 37.0) by the solver's
#: continuous split there; the catch-up after a sensor lost for a frame or two by live
#: mocap carrying it on its recent motion (excess before: flock 6.8, FASTRAK 15.0,
#: LIBERTY 8.7, Xsens 4.4).
MARGIN_ALLOWANCE_DEG = 3.0
MEASURED_EXCESS_DEG = {"flock": 1.5, "fastrak": 6.4, "liberty": 6.1, "xsens-can": 3.1,
                       "hydra": 0.4}
#: Several-word flips per published reading (seen in long runs: up to 0.9e-4).
OTHER_PER_READING = 5e-4


@functools.cache
def _allowed_step(family: str) -> float:
    """The motion's own largest DOF change in a frame period, or the undamaged stream's
    largest posture change where that is larger, radians."""
    stream = clean_stream(family)
    frames = clean_frames(family)
    postures, _ = solve(stream, frames)
    period = frame_period(frames[stream.devices[0].name])
    return max(motion_step(stream, period), float(dof_jumps(postures).max()))


def _run(family: str, seed: int) -> tuple[Verdict, dict[str, int], float, float]:
    stream = clean_stream(family)
    total = Verdict()
    faults: dict[str, int] = {}
    by_device = {}
    for d in stream.devices:
        clean = clean_frames(family)[d.name]
        chunks, injected = damage(d, RATE, seed)
        frames, counted = decode(d, chunks, checked=True)
        v = judge(frames, clean, unit=POSITION_WORD_UNIT.get(family))
        for key in ("readings", "wrong", "one_word", "other", "flips", "misframed", "beyond"):
            setattr(total, key, getattr(total, key) + getattr(v, key))
        total.samples += v.samples
        for kind, n in counted.items():
            faults[kind] = faults.get(kind, 0) + n
        for kind, n in injected.items():
            faults[f"injected_{kind}"] = faults.get(f"injected_{kind}", 0) + n
        by_device[d.name] = frames
    postures, _ = solve(stream, by_device)
    return total, faults, float(np.degrees(dof_jumps(postures).max())), float(
        np.degrees(_allowed_step(family)))


@pytest.mark.parametrize("family", FAMILIES)
@settings(max_examples=2, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow,
                                 HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1))
def test_wire_faults_do_not_reach_postures(family, seed, capsys):
    v, faults, jump_deg, allowed_deg = _run(family, seed)
    with capsys.disabled():
        print(f"\n{family} seed {seed}: {v.readings} readings published, {v.wrong} wrong "
              f"({v.one_word} in one word, {v.flips} in several words each one bit off, "
              f"{v.misframed} misframed), {v.beyond} beyond the "
              f"bounds; {faults.get('implausible', 0)} rejected as implausible; largest "
              f"posture DOF change {jump_deg:.1f} deg (motion {allowed_deg:.1f} deg)")
    injected = sum(n for k, n in faults.items() if k.startswith("injected_"))
    assert injected > 100                      # the stream really was damaged
    assert v.readings > 1000
    assert v.beyond == 0, v.samples
    assert v.misframed == 0, v.samples
    assert v.other <= max(2, OTHER_PER_READING * v.readings), v.samples
    assert jump_deg <= allowed_deg + MEASURED_EXCESS_DEG[family] + MARGIN_ALLOWANCE_DEG
