"""Makes the bundled captures in ``mocapd/data/captures`` (run by hand, results committed).

For each device family: the warm-up motion of ``mocapd.evaluation.motions`` (standing still
in the reference posture first, for calibration) is played by the virtual performer
through the family's simulated rig; the real driver connects, does its handshake and
streams, and the recorder keeps both directions of the traffic with host time stamps.
The header says how the performer was set up (placement, transmitter pose, motion), so
a replay can be calibrated and compared like the live rig.

    python tools/make_captures.py [--seconds 20] [--out DIR] [FAMILY ...]
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from mocapd.drivers.capture import CaptureHeader, Recorder
from mocapd.drivers.device import Device, DeviceState
from mocapd.drivers.registry import get_driver
from mocapd.evaluation.ground_truth import TRANSMITTER_AXES, TRANSMITTER_ORIGIN, rig_performer
from mocapd.evaluation.motions import warm_up
from mocapd.evaluation.rigs import FAMILIES, default_placement, start_rig
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.placement import load_profile
from mocapd.models.humanoid import build_humanoid
from mocapd.simulators.source import TrackSource

DEFAULT_OUT = Path(__file__).resolve().parent.parent / "data" / "captures"
STILL_S = 3.0
SEED = 7


def capture_family(family: str, seconds: float, out: Path) -> list[Path]:
    """Record ``family`` playing the warm-up; returns the files written."""
    skeleton = build_humanoid()
    placement = default_placement(family)
    segments = load_profile(placement).segments
    times, dof, gm = warm_up(skeleton, seconds=seconds, still=STILL_S,
                             still_trunk=family == "hydra")
    pos, quat = segment_poses(skeleton, dof, gm, segments)
    performer = rig_performer(TrackSource(times, pos, quat, loop=False), len(segments),
                              seed=SEED, position_noise_mm=0.3, orientation_noise_deg=0.05)
    rig = start_rig(family, performer)
    devices, recorders, paths = [], [], []
    try:
        for d in rig.devices:
            cls = get_driver(d.model)
            suffix = ".log.gz" if cls.transport_kind == "can" else ".mcr.gz"
            path = out / f"{d.name}{suffix}"
            path.unlink(missing_ok=True)
            settings = dict(d.settings)
            if cls.transport_kind == "serial":
                settings["baudrate"] = d.link["baudrate"]
            elif cls.transport_kind == "can":   # a replay serves the bus at this rate
                settings["bitrate"] = d.link["bitrate"]
            header = CaptureHeader.new(
                d.model, cls.transport_kind, settings, sensor_count=len(d.sensors),
                performer={"motion": "warm_up", "seconds": seconds, "still_s": STILL_S,
                           "placement": placement, "sensors": d.sensors,
                           "tracker_axes": list(TRANSMITTER_AXES),
                           "tracker_origin": list(TRANSMITTER_ORIGIN), "mount_seed": SEED,
                           "noise": {"position_mm": 0.3, "orientation_deg": 0.05}},
                notes=rig.notes)
            recorder = Recorder(path, header)
            recorders.append(recorder)
            paths.append(path)
            devices.append(Device(cls(d.name, d.settings), d.link, lambda frame: None,
                                  link_wrapper=recorder))
        for device in devices:
            device.start()
        for device in devices:
            if not device.wait_for_state(DeviceState.STREAMING, 60.0):
                raise RuntimeError(f"{device.name} did not stream: {device.stats()}")
        rig.clock.arm()
        end = times[-1] + 0.5
        while max((d.log.times or [0.0])[-1] for d in rig.devices) < end - 0.5:
            time.sleep(0.2)
        frames = sum(device.stats().frames for device in devices)
    finally:
        for device in devices:
            device.stop()
        for recorder in recorders:
            recorder.close()
        rig.stop()
    for path in paths:
        print(f"{path.name}: {path.stat().st_size / 1024:.0f} KiB", file=sys.stderr)
    print(f"{family}: {frames} frames over {seconds + STILL_S:.0f} s", file=sys.stderr)
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("families", nargs="*", default=list(FAMILIES), choices=FAMILIES)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    args.out.mkdir(parents=True, exist_ok=True)
    for family in args.families:
        capture_family(family, args.seconds, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
