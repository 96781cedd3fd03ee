"""Wire-fault soak: how many bad readings reach frames, and postures, per device family.

For each family the warm-up motion plays through its simulator in-process on a virtual
clock (``tests/drivers/test_fault_properties_streams.py``), its stream is damaged with
drops, inserts and flips at ``RATE`` each per byte under several seeds, and decoded
twice:

- **before**: the model's decoder alone, live mocap without its rotation limit (what
  mocapd published before the plausibility stage);
- **after**: through the plausibility stage, live mocap with its 45 degree limit.

Figures per family and seed: published readings; wrong ones (matching no true record);
of those, beyond the plausibility bounds of the truth (the gross ones: a misframed
record, a wrong position of tens of centimetres), in one data word, other (several
words each one bit off: ``flips``; the rest: ``misframed``); readings
rejected as implausible; the largest posture DOF change between two postures against
the motion's own. JSON to ``benchmarks/results/latest/fault_soak.json``, a table on
stdout (docs/plausibility.md#measured quotes it).

``python benchmarks/bench_fault_soak.py [--seconds 30] [--seeds 3] [--rate 1e-3]``
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from _results import result_path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "drivers"))
sys.path.insert(0, str(ROOT / "tests"))

import test_fault_properties_streams as fp  # noqa: E402


def run(family: str, seconds: float, seeds: int, rate: float) -> list[dict[str, Any]]:
    stream = fp.clean_stream(family, seconds)
    clean = fp.clean_frames(family, seconds)
    period = fp.frame_period(clean[stream.devices[0].name])
    motion = fp.motion_step(stream, period)
    out = []
    for seed in range(seeds):
        row: dict[str, Any] = {"family": family, "seed": seed, "seconds": seconds,
                               "rate": rate, "bytes": stream.byte_count,
                               "motion_step_deg": float(np.degrees(motion))}
        for stage, checked, limit in (("before", False, 0.0), ("after", True, None)):
            total = fp.Verdict()
            faults: dict[str, int] = {}
            frames = {}
            for d in stream.devices:
                chunks, injected = fp.damage(d, rate, seed)
                got, counted = fp.decode(d, chunks, checked=checked)
                v = fp.judge(got, clean[d.name], unit=fp.POSITION_WORD_UNIT.get(family))
                for key in ("readings", "wrong", "one_word", "other", "flips", "misframed",
                            "beyond"):
                    setattr(total, key, getattr(total, key) + getattr(v, key))
                total.worst_m = max(total.worst_m, v.worst_m)
                total.worst_deg = max(total.worst_deg, v.worst_deg)
                for kind, n in counted.items():
                    faults[kind] = faults.get(kind, 0) + n
                row["injected"] = row.get("injected", 0) + sum(injected.values())
                frames[d.name] = got
            postures, action = fp.solve(stream, frames, max_joint_step=limit)
            row[stage] = {
                "readings": total.readings, "wrong": total.wrong, "beyond": total.beyond,
                "one_word": total.one_word, "other": total.other, "flips": total.flips,
                "misframed": total.misframed,
                "implausible": faults.get("implausible", 0),
                "refused_joints": int(action.solver.refused),
                "worst_wrong_m": total.worst_m, "worst_wrong_deg": total.worst_deg,
                "max_posture_step_deg": float(np.degrees(fp.dof_jumps(postures).max())),
            }
        row["injected"] //= 2
        out.append(row)
        b, a = row["before"], row["after"]
        print(f"{family:<10} seed {seed}: wrong {b['wrong']:>4} -> {a['wrong']:>4}  beyond "
              f"{b['beyond']:>3} -> {a['beyond']:>3}  other {b['other']:>3} -> "
              f"{a['other']:>3} (flips {a['flips']}, misframed {b['misframed']} -> "
              f"{a['misframed']})  one-word left {a['one_word']:>4}  rejected "
              f"{a['implausible']:>3}  refused {a['refused_joints']:>2}  posture step "
              f"{b['max_posture_step_deg']:6.1f} -> {a['max_posture_step_deg']:5.1f} deg "
              f"(motion {row['motion_step_deg']:.1f})", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="motion per stream")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--rate", type=float, default=1e-3,
                        help="drop, insert and flip rate each, per byte")
    parser.add_argument("--families", default=",".join(fp.FAMILIES))
    args = parser.parse_args(argv)
    logging.disable(logging.WARNING)  # the counted faults' log lines
    start = time.monotonic()
    rows = []
    for family in args.families.split(","):
        rows += run(family, args.seconds, args.seeds, args.rate)
    path = result_path("fault_soak")
    path.write_text(json.dumps({"rows": rows, "wall_s": time.monotonic() - start},
                               indent=1))
    print(f"figures: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
