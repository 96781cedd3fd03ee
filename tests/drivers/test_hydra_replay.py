"""Record a live Hydra session (mode switch included) and replay it through the hid double:
the replayed frames are the recorded reports' content."""

from __future__ import annotations

import queue
import time

import numpy as np

from mocapd.drivers.capture.format import CaptureHeader, Direction, HidKind, open_capture
from mocapd.drivers.capture.recorder import recording_wrapper
from mocapd.drivers.device import Device
from mocapd.drivers.hydra.driver import HydraDriver
from mocapd.simulators.hid_double import HidDouble
from mocapd.simulators.hydra import HydraSimulator
from mocapd.simulators.replay import HidReplayDevice
from mocapd.simulators.source import TrackSource

SETTINGS = {"initial_wait": 0.1, "mode_switch_wait": 1.0}


def run(hid_module, link: dict, n: int, wrapper=None) -> list:
    driver = HydraDriver("hydra", SETTINGS)
    frames: queue.Queue = queue.Queue()
    device = Device(driver, {**link, "hid_module": hid_module}, frames.put_nowait,
                    watchdog_s=1.0, backoff=(0.05,), link_wrapper=wrapper)
    device.start()
    got, deadline = [], time.monotonic() + 5.0
    try:
        while len(got) < n and time.monotonic() < deadline:
            try:
                got.append(frames.get(timeout=0.1))
            except queue.Empty:
                continue
    finally:
        device.stop()
    return got


def test_replay_of_a_recorded_session(tmp_path):
    times = np.linspace(0, 3, 301)
    pos = np.zeros((len(times), 2, 3))
    pos[:, 0, 0] = -0.2 + 1.0 * times  # 4 mm per report: every report distinct
    pos[:, 1, 0] = 0.2
    pos[:, :, 1] = 0.1
    q = np.zeros((len(times), 2, 4))
    q[..., 0] = 1.0
    sim = HydraSimulator(TrackSource(times, pos, q, loop=False), mode_switch_s=0.05).start()
    path = tmp_path / "hydra.mcr"
    header = CaptureHeader.new("hydra", "hid", {"vendor_id": 0x1532, "product_id": 0x0300,
                                                "path": "replay-hydra"}, sensor_count=2)
    recorder = recording_wrapper(path, header)
    live = run(sim.hid, {"vendor_id": 0x1532, "product_id": 0x0300}, 50, recorder)
    recorder.close()
    assert len(live) == 50

    reports = [r.payload for r in open_capture(path)
               if getattr(r, "kind", None) is HidKind.INPUT
               and r.direction is Direction.DEVICE_TO_HOST]
    assert {len(r) for r in reports} == {52}
    feature_sends = [r.payload for r in open_capture(path)
                     if getattr(r, "kind", None) is HidKind.FEATURE_SEND]
    assert feature_sends[0][9] == 0x03 and len(feature_sends[0]) == 91  # motion mode

    double = HidDouble()
    double.attach(HidReplayDevice(path))
    replayed = run(double, {"path": b"replay-hydra"}, 30)
    assert len(replayed) == 30
    # The live frames and the replayed ones decode the same reports: same positions in
    # the same order (the replay serves every recorded report once).
    live_x = [round(float(f.position[0, 0]), 4) for f in live]
    assert len(set(live_x)) == len(live_x)
    replay_x = [round(float(f.position[0, 0]), 4) for f in replayed]
    start = live_x.index(replay_x[0])
    assert replay_x == live_x[start:start + len(replay_x)]
    for f in replayed:
        assert f.valid.all()
