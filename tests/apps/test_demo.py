"""``mocapd demo --seconds 8`` as a subprocess: it exits 0, prints its rate lines, and a
subscriber on its endpoint sees live mocap calibrated and running, breathing on top, and
the keyframe clip taking over the arms midway with a transition."""

from __future__ import annotations

import itertools
import os
import queue
import re
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from mocapd.apps.demo import port_free
from mocapd.protocol import Subscriber

SECONDS = 8.0


def _clip_arm_frames() -> tuple[np.ndarray, np.ndarray]:
    """The DOF the demo's clip drives on the arms: (indices, clip frames of them)."""
    from mocapd.actions.keyframe import resolve_clip
    from mocapd.apps.demo import ARM_PARTS
    from mocapd.io.bvh import clip_to_posture_frames, read_bvh
    from mocapd.models.humanoid import build_humanoid

    skeleton = build_humanoid()
    clip = read_bvh(resolve_clip("wave"))
    frames, _ = clip_to_posture_frames(clip, skeleton)
    driven = np.unique(np.concatenate([skeleton.joint(j).dofs for j in clip.joint_names
                                       if skeleton.has_joint(j)]))
    arms = driven[skeleton.body_part_mask(list(ARM_PARTS))[driven]]
    return arms, frames[:, arms]


_ARM_DOF, _CLIP_ARMS = _clip_arm_frames()
_CLIP_STEP = float(np.abs(np.diff(_CLIP_ARMS, axis=0)).max())


def _distance_to_clip(postures: list) -> np.ndarray:
    """Per posture, the largest arm-DOF difference to the nearest clip frame (rad)."""
    if not postures:
        return np.zeros(0)
    arms = np.stack(postures)[:, _ARM_DOF]
    return np.abs(arms[:, None, :] - _CLIP_ARMS[None]).max(axis=2).min(axis=1)
RATE_LINE = re.compile(
    r"^\[\s*[\d.]+ s\] flock (\d+) frames/s streaming \| postures (\d+)/s \| "
    r"age median/p99 [\d.]+/[\d.]+ ms \| gaps \d+ \| faults \d+ \| (.*)$")


def _reader(stream, lines: queue.Queue) -> None:
    for line in stream:
        lines.put(line.rstrip("\n"))
    lines.put(None)


@pytest.mark.slow
def test_demo_runs_end_to_end_with_a_keyframe_takeover():
    # The publish endpoint asked for is taken: the demo must move to free ports and say
    # so (and the test does not depend on who else uses the default ports).
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen()
    taken = f"tcp://127.0.0.1:{blocker.getsockname()[1]}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mocapd", "demo", "--seconds", str(SECONDS), "--publish", taken],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_reader, args=(proc.stdout, lines), daemon=True).start()
    out: list[str] = []
    samples: list[tuple[float, dict[str, tuple[str, float]]]] = []
    dofs: list = []
    try:
        endpoint = None
        deadline = time.monotonic() + 60.0
        while endpoint is None and time.monotonic() < deadline:
            line = lines.get(timeout=60.0)
            assert line is not None, "demo ended early: " + proc.stderr.read()
            out.append(line)
            match = re.search(r"publishing on (tcp://\S+), control on (tcp://\S+)", line)
            if match:
                endpoint = match.group(1)
                assert endpoint != taken and "free ports" in line
        assert endpoint is not None
        with Subscriber(endpoint, agents=["performer"]) as sub:
            t0 = time.monotonic()
            while proc.poll() is None and time.monotonic() - t0 < SECONDS + 30.0:
                message = sub.recv(timeout=0.2)
                if message is None or message.kind != "posture":
                    continue
                samples.append((time.monotonic() - t0,
                                {a.name: (a.state, a.weight) for a in message.actions}))
                dofs.append(message.dof)
        _, err = proc.communicate(timeout=30.0)
    finally:
        blocker.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    while True:
        try:
            line = lines.get(timeout=2.0)
        except queue.Empty:
            break
        if line is None:
            break
        out.append(line)
    text = "\n".join(out)
    assert proc.returncode == 0, text + err

    # The live line: device and posture rates, ages, weights.
    rate_lines = [m for m in map(RATE_LINE.match, out) if m]
    assert len(rate_lines) >= SECONDS - 2
    assert max(int(m.group(1)) for m in rate_lines) >= 20  # device frames/s
    assert max(int(m.group(2)) for m in rate_lines) >= 20  # postures/s
    assert "calibrated: live mocap running" in text
    assert "keyframe takes over the arms" in text
    summary = [line for line in out if re.search(r"\d+ postures \([\d.]+/s\)", line)]
    assert summary and "age median" in summary[-1]

    # What a subscriber sees.
    assert len(samples) > 100
    live = [w for _, w in samples if "live" in w]
    assert live and live[-1]["live"] == ("active", pytest.approx(1.0))
    assert all(w["breath"][0] in ("starting", "active") for _, w in samples if "breath" in w)
    arms = [w.get("arms", ("created", 0.0)) for _, w in samples]
    # Created (not running) at first; then it took over with a transition.
    assert all(state == "created" and weight == 0.0 for state, weight in arms[:10])
    running = [weight for state, weight in arms if state != "created"]
    assert running, "the keyframe never started"
    assert arms[-1][0] == "active" and running[-1] == pytest.approx(1.0)
    assert any(0.05 < w < 0.95 for w in running), "no transition seen"
    assert all(b >= a - 1e-6 for a, b in itertools.pairwise(running))
    # Under the full takeover the arms play the clip: each posture's arm DOF lie on the
    # clip's path (within half a clip frame's step: the action interpolates), which the
    # live arms before it did not.
    on_clip = _distance_to_clip(
        [d for d, (state, weight) in zip(dofs, arms, strict=True)
         if state == "active" and weight > 0.999])
    live_arms = _distance_to_clip(
        [d for d, (state, _) in zip(dofs, arms, strict=True) if state == "created"])
    bound = 0.5 * _CLIP_STEP + 2e-3
    assert on_clip.size > 50 and on_clip.max() <= bound
    assert np.median(live_arms) > 2 * bound
    # Live mocap keeps the rest of the body at full weight during the takeover (it fades
    # only where its frames come late, as they may now and then on a loaded machine).
    during = [w["live"][1] for _, w in samples if w.get("arms", ("created",))[0] != "created"]
    assert all(w["live"][0] == "active" for _, w in samples
               if w.get("arms", ("created",))[0] != "created")
    assert np.median(during) == pytest.approx(1.0)


def test_port_free():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        assert not port_free(f"tcp://127.0.0.1:{taken}")
    assert port_free("tcp://127.0.0.1:0") and port_free("ipc:///tmp/x")


def test_placement_binds_each_sensor_to_the_rig_device_that_carries_it():
    from types import SimpleNamespace

    from mocapd.apps.demo import Demo
    from mocapd.mocap.placement import load_profile

    demo = Demo()
    units = [SimpleNamespace(name=f"fastrak-{u}", sensors=list(range(4 * u, 4 * u + 4)))
             for u in range(3)]
    demo.rig = SimpleNamespace(family="fastrak", devices=units)
    try:
        profile = load_profile(demo._placement())
        shipped = load_profile("default-12")
        assert profile.segments == shipped.segments
        assert [(s.device, s.sensor) for s in profile.sensors] == [
            (f"fastrak-{i // 4}", i % 4) for i in range(12)]
        demo.rig = SimpleNamespace(family="flock", devices=units[:1])
        assert demo._placement() == "default-12"
    finally:
        demo.rig = None
        demo.stop()


class _FakeControl:
    """Records the demo's control requests; ``live_state`` is what status reports."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, float]] = []
        self.live_state = "created"
        self.fail_start = False
        self.now = 0.0

    def calibrate(self, agent):
        self.calls.append(("calibrate", self.now))
        return {"window_s": 1.0}

    def status(self):
        from types import SimpleNamespace

        action = SimpleNamespace(name="live", state=self.live_state)
        return SimpleNamespace(agents=[SimpleNamespace(name="performer", actions=[action])])

    def start_action(self, agent, action, **kwargs):
        from mocapd.protocol import ControlError

        self.calls.append(("start", self.now))
        if self.fail_start:
            raise ControlError("conflict", "held")
        assert kwargs["priority"] == 1 and agent == "performer" and action == "arms"
        return {}

    def stop_action(self, agent, action, **kwargs):
        self.calls.append(("stop", self.now))
        return {}

    def close(self):
        pass


def test_schedule_calibrates_once_retries_at_the_next_still_start_and_cycles_the_clip():
    from mocapd.apps.demo import Demo, DemoOptions

    demo = Demo(DemoOptions(still_seconds=3.0, motion_seconds=20.0, keyframe_at=10.0,
                            keyframe_for=8.0, keyframe_every=20.0))
    control = demo.control = _FakeControl()
    demo.released_at = 100.0
    demo._calibrate_at = 100.2

    def run_until(t_end: float) -> None:
        t = control.now
        while t < t_end:
            t = round(t + 0.1, 3)
            control.now = t
            demo.step(100.0 + t)

    run_until(5.0)
    assert [c for c, _ in control.calls] == ["calibrate"]  # asked once, not again
    run_until(23.0)  # never calibrated: asked again at the next still start (0.2 + 23)
    assert [c for c, _ in control.calls] == ["calibrate"]
    run_until(23.5)
    assert [c for c, _ in control.calls] == ["calibrate", "calibrate"]
    control.live_state = "starting"
    control.fail_start = True  # the takeover is refused: retried once a second, no spam
    run_until(24.0)
    assert demo.calibrated_at is not None
    run_until(26.05)
    starts = [t for c, t in control.calls if c == "start"]
    assert len(starts) == 3 and starts[0] == pytest.approx(23.6, abs=0.11)
    control.fail_start = False
    run_until(60.0)
    calls = [(c, round(t)) for c, t in control.calls if c != "calibrate"]
    assert calls[3:] == [("start", 27), ("stop", 35), ("start", 47), ("stop", 55)]
    demo.control = None
    demo.stop()


@pytest.mark.slow
def test_demo_saves_a_capture_and_replays_it(tmp_path, capsys):
    from mocapd.cli.main import main
    from mocapd.drivers.capture.format import open_capture

    capture = tmp_path / "flock-demo.mcr.gz"
    ports = ["--publish", "tcp://127.0.0.1:0", "--control", "tcp://127.0.0.1:0"]
    assert main(["demo", "--seconds", "4", "--no-keyframe", "--save-capture", str(capture),
                 *ports]) == 0
    recorded = capsys.readouterr().out
    header = open_capture(capture).header
    assert (header.device_model, header.transport, header.sensor_count) == ("flock", "serial",
                                                                            12)
    assert main(["demo", "--capture", str(capture), "--seconds", "30", *ports]) == 0
    replayed = capsys.readouterr().out
    assert "replaying flock-demo.mcr.gz" in replayed
    assert "calibrated: live mocap running" in replayed
    assert "keyframe takes over the arms" in replayed
    assert "the capture has been replayed to its end" in replayed

    def device_frames(text: str) -> int:
        return int(re.search(r"(\d+) device frames", text.splitlines()[-1]).group(1))

    # Every recorded frame is served and decoded once (a few more than the first run
    # counted may have been recorded while it stopped).
    assert 0 <= device_frames(replayed) - device_frames(recorded) <= 10
    assert main(["demo", "--save-capture", str(capture), *ports]) == 2  # exists
    assert main(["demo", "--capture", str(tmp_path / "none.mcr"), *ports]) == 2
    assert main(["demo", "--clip", "no-such-clip", *ports]) == 2


@pytest.mark.slow
def test_ctrl_c_ends_the_demo_with_a_summary():
    import signal

    proc = subprocess.Popen(
        [sys.executable, "-m", "mocapd", "demo", "--publish", "tcp://127.0.0.1:0",
         "--control", "tcp://127.0.0.1:0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_reader, args=(proc.stdout, lines), daemon=True).start()
    out: list[str] = []
    try:
        deadline = time.monotonic() + 60.0
        while sum(bool(RATE_LINE.match(line)) for line in out) < 2:
            assert time.monotonic() < deadline, "\n".join(out)
            line = lines.get(timeout=60.0)
            assert line is not None, "demo ended early: " + proc.stderr.read()
            out.append(line)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120.0)  # it stops the daemon and the simulated flock first
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    while (line := lines.get(timeout=5.0)) is not None:
        out.append(line)
    assert proc.returncode == 0, "\n".join(out)
    assert re.search(r"\d+ postures \([\d.]+/s\), \d+ device frames, age median", out[-1])


def test_the_summary_counts_faults_as_words_not_a_python_dict():
    from mocapd.cli.demo import fault_text

    assert fault_text({}) == "none"
    assert fault_text({"lost_sync": 1, "implausible": 12}) == "implausible=12, lost_sync=1"
