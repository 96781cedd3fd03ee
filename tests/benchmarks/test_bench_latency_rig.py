"""The latency benchmark's performer rig: its calibration, computed from the simulator's
sensor mounting, is the one the performer's still start gives (segments at rest, the
pelvis node at its rest height above where the pelvis sensor stands), and its config
names that rig's transmitter."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from support import REPO

from mocapd.daemon.config import load_config
from mocapd.evaluation.ground_truth import TRANSMITTER_AXES, TRANSMITTER_ORIGIN
from mocapd.mocap.calibration import Calibration
from mocapd.rotations import quat_to_matrix

sys.path.insert(0, str(REPO / "benchmarks"))
import bench_latency


@pytest.mark.parametrize("t", [0.0, 0.7, 1.9])
def test_calibration_puts_the_still_start_at_rest(t: float) -> None:
    performer = bench_latency.performer_source()
    cal = bench_latency.performer_calibration()
    p_ws, q_ws, valid = performer.true_world_poses(t)
    assert np.all(valid)
    seg = cal.segment_orientations(q_ws)
    # unit quaternions at the identity, up to sign
    np.testing.assert_allclose(np.abs(seg[:, 0]), 1.0, atol=1e-9)
    node = p_ws[0] + quat_to_matrix(seg[0]) @ cal.location_offset
    np.testing.assert_allclose(node[[0, 2]], p_ws[0][[0, 2]], atol=1e-12)
    assert node[1] == pytest.approx(cal.pelvis_height, abs=1e-9)


def test_performer_moves_after_its_still_start() -> None:
    performer = bench_latency.performer_source()
    still = performer.true_world_poses(0.5)[1]
    moving = performer.true_world_poses(4.0)[1]
    assert np.abs(np.abs(np.sum(still * moving, axis=1)) - 1.0).max() > 1e-3


@pytest.mark.parametrize("rig", sorted(bench_latency.RIGS))
def test_rig_config(tmp_path: Path, rig: str) -> None:
    path = bench_latency._rig(tmp_path, "/dev/null", "tcp://127.0.0.1:1",
                              "tcp://127.0.0.1:2", rig=rig, actions="live")
    config = tomllib.loads(path.read_text())
    params = config["agents"][0]["actions"][0]["params"]
    Calibration.load(tmp_path / params["calibration"])
    assert params["tracker_axes"] == list(TRANSMITTER_AXES)
    settings = config["devices"][0]["settings"]
    if rig == "performer":
        assert params["tracker_origin"] == list(TRANSMITTER_ORIGIN)
        assert settings["ert"] is True
    else:
        assert "tracker_origin" not in params and "ert" not in settings


@pytest.mark.parametrize("actions", sorted(bench_latency.ACTIONS))
def test_the_daemons_config_reader_takes_each_set_of_actions(
        tmp_path: Path, actions: str) -> None:
    """The daemon's own config reader takes the rig, and its agent is configured with
    live mocap alone or with breathing and the nod added to it (all started)."""
    path = bench_latency._rig(tmp_path, "/dev/null", "tcp://127.0.0.1:1",
                              "tcp://127.0.0.1:2", rig="performer", actions=actions)
    config = load_config(path)
    (agent,) = config.agents
    kinds = {a.kind: a for a in agent.actions}
    assert all(a.start for a in agent.actions)
    if actions == "live":
        assert set(kinds) == {"live-mocap"}
        return
    assert set(kinds) == {"live-mocap", "breathing", "nod"}
    assert kinds["nod"].mode == "added" and kinds["nod"].params["count"] == 0


def test_thread_figures_are_per_second_and_per_core() -> None:
    before = {"mocapd-loop": (100, 20, 1000, 5), "ZMQbg/IO/0": (0, 10, 300, 1)}
    after = {"mocapd-loop": (140, 30, 1800, 7), "ZMQbg/IO/0": (0, 14, 428, 1),
             "dev:flock": (5, 5, 5, 5)}  # (new: no figures)
    figures = bench_latency._thread_figures(before, after, 2.0, 100)
    assert figures == {
        "mocapd-loop": {"user_percent": 20.0, "system_percent": 5.0,
                        "voluntary_switches_per_s": 400.0, "involuntary_switches_per_s": 1.0},
        "ZMQbg/IO/0": {"user_percent": 0.0, "system_percent": 2.0,
                       "voluntary_switches_per_s": 64.0, "involuntary_switches_per_s": 0.0}}


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="Linux's /proc")
def test_threads_are_read_by_their_system_names() -> None:
    import os
    import threading

    from mocapd.os_thread_name import name_os_thread

    named, done = threading.Event(), threading.Event()

    def run() -> None:
        name_os_thread("bench-probe")
        named.set()
        done.wait(30.0)

    thread = threading.Thread(target=run)
    thread.start()
    try:
        assert named.wait(30.0)
        threads = bench_latency._threads(os.getpid())
        assert "bench-probe" in threads
        user, system, voluntary, involuntary = threads["bench-probe"]
        assert min(user, system, voluntary, involuntary) >= 0
    finally:
        done.set()
        thread.join(30.0)
