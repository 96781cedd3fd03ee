"""The viewer in a real browser: headless Chromium, driven over the DevTools protocol,
opens the page of ``mocapd demo --view`` and of a bridge to a stand-in daemon.

It checks that the canvas is not blank, that a joint drawn by the page is where the
daemon's own forward kinematics puts it for the same posture (to 1e-3 m), that the panel
shows the agent's actions and devices, that the page says "no data" when the daemon goes
silent and comes back by itself after the daemon or the bridge restarted.

``MOCAPD_UPDATE_SCREENSHOT=1`` writes the screenshot to ``docs/figures/viewer.png``
(``docs/viewer.md`` shows it); a normal run writes no tracked file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from chromium_cdp import Chromium
from support import REPO, free_port, wait_until
from viewer_harness import DemoProcess, FakeDaemon, read_png

from mocapd.animation.kinematics import forward_kinematics
from mocapd.models.humanoid import build_humanoid
from mocapd.protocol import Subscriber
from mocapd.viewer.server import ViewerServer

pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    Chromium.find() is None,
    reason="chromium is not installed (Debian: apt-get install chromium; .ci/run installs "
           "it): the viewer's browser tests need a real browser")]

WIDTH, HEIGHT, PANEL = 1280, 760, 320
BACKGROUND = np.array([0x1D, 0x21, 0x27])
FIGURE = REPO / "docs" / "figures" / "viewer.png"
HOOK = "window.mocapdViewer"


@pytest.fixture(scope="module")
def demo():
    demo = DemoProcess()
    try:
        url = f"http://{demo.wait_viewer()}/"
        publish_line = demo.line("publishing on")
        assert publish_line and demo.publish in publish_line, demo.lines
        # The URL comes before the first status line (the README's first command).
        status = next((i for i, line in enumerate(demo.lines) if "frames/s" in line), None)
        assert status is None or demo.lines.index(demo.line("3D viewer on")) < status
        yield demo, url, demo.publish
    finally:
        code = demo.stop()
        print("\n".join(demo.lines[-5:]))
    # SIGTERM ends the demo and its viewer cleanly: the summary, no traceback (whether
    # its live mocap calibrated in time on a loaded machine is tests/apps' business).
    assert code in (0, 1), demo.lines[-10:]
    assert any(line.startswith("mocapd demo:") and "postures" in line
               for line in demo.lines[-5:]), demo.lines[-10:]
    assert not any("Traceback" in line for line in demo.lines), demo.lines


@pytest.fixture
def browser():
    started: list[Chromium] = []

    def open_page(url: str) -> Chromium:
        chromium = Chromium(url, WIDTH, HEIGHT).start()
        started.append(chromium)
        return chromium

    yield open_page
    for chromium in started:
        exceptions = list(chromium.exceptions)
        chromium.close()
        assert not exceptions, exceptions  # the page threw nothing


def _hook(page: Chromium, expression: str):
    return page.evaluate(f"{HOOK} ? ({expression}) : null")


def _blank_fraction(png: bytes) -> tuple[float, float]:
    """(share of the 3D view's pixels that are not background, their std)."""
    pixels = read_png(png)[..., :3].astype(np.int16)
    view = pixels[:, : pixels.shape[1] - PANEL]
    drawn = np.abs(view - BACKGROUND).max(axis=-1) > 24
    return float(drawn.mean()), float(view.std())


def test_the_page_draws_the_demo_performer_where_the_daemons_kinematics_put_it(demo, browser):
    _, url, publish = demo
    skeleton = build_humanoid()
    wrist = skeleton.joint("l_wrist").node
    postures: dict[int, object] = {}
    with Subscriber.recorder(publish, agents=["performer"], topics=("posture",)) as sub:
        def drain() -> None:
            while (message := sub.recv(timeout=0)) is not None:
                postures[message.seq] = message

        page = browser(url)
        assert wait_until(lambda: (_hook(page, f"{HOOK}.rendered") or 0) > 2
                          and _hook(page, f"{HOOK}.postureSeq('performer')") is not None,
                          120.0), (page.exceptions, page.console, page.stderr()[-2000:])
        # The drawn wrist follows the stream: three postures, each compared with the
        # daemon's FK of the very posture the page drew (by sequence number).
        seen: list[int] = []
        sample: dict = {}

        def drawn_new_posture() -> bool:
            drain()
            got = _hook(page, f"({{seq: {HOOK}.postureSeq('performer'), "
                              f"p: {HOOK}.jointWorldPosition('performer', 'l_wrist')}})")
            if not got or got["seq"] in seen or got["seq"] not in postures:
                return False
            sample.update(got)
            return True

        for _ in range(3):
            sample.clear()
            assert wait_until(drawn_new_posture, 60.0), (seen, len(postures))
            seen.append(sample["seq"])
            message = postures[sample["seq"]]
            assert message.dof.shape == (skeleton.n_dof,)
            expected = forward_kinematics(skeleton, message.dof, message.gm)[wrist, :3, 3]
            assert np.abs(np.asarray(sample["p"]) - expected).max() < 1e-3, (sample, expected)
            if message.joints is not None:  # and the joints the daemon published
                assert _hook(page, f"{HOOK}.jointDeviation('performer')") < 1e-3

        # The panel: the agent's actions as the daemon publishes them, and the device.
        def panel_shows_the_actions() -> bool:
            drain()
            latest = postures[max(postures)]
            shown = _hook(page, "[...document.querySelectorAll("
                                "'#agents [data-agent=\"performer\"] [data-action]')]"
                                ".map((e) => e.dataset.action)")
            return bool(latest.actions) and sorted(shown or []) == sorted(
                a.name for a in latest.actions)

        assert wait_until(panel_shows_the_actions, 30.0), _hook(page, f"{HOOK}.panelText()")
        panel = _hook(page, f"{HOOK}.panelText()")
        assert "live" in panel and "breath" in panel
        assert wait_until(lambda: "flock" in _hook(page, f"{HOOK}.panelText()")
                          and "streaming" in _hook(page, f"{HOOK}.panelText()"), 30.0)
        assert "receive → publish" in panel  # the per-stage latency
        if os.environ.get("MOCAPD_UPDATE_SCREENSHOT") == "1":
            # The picture of docs/viewer.md: the keyframe clip waving the arms, taken as
            # soon as it has fully taken over (a whole cycle of the demo at most).
            def arms(state: str) -> bool:
                return any(a["name"] == "arms" and a["state"] == state for a in
                           _hook(page, f"{HOOK}.actions('performer')") or [])

            wait_until(lambda: arms("starting"), 90.0)
            wait_until(lambda: arms("active"), 30.0, interval=0.001)
        png = page.screenshot()
    drawn, spread = _blank_fraction(png)
    assert drawn > 0.02 and spread > 5.0, (drawn, spread)
    if os.environ.get("MOCAPD_UPDATE_SCREENSHOT") == "1":
        FIGURE.parent.mkdir(parents=True, exist_ok=True)
        FIGURE.write_bytes(png)


def test_the_page_draws_each_sensor_reading_as_axes_where_the_reading_puts_them(demo, browser):
    """The demo publishes its device's readings (``publish_sensors``, on by default): the
    page draws one axes per sensor, each at the position and in the orientation of the
    very reading it drew (matched by the device's frame sequence number), hidden where
    the reading is invalid."""
    _, url, publish = demo
    readings: dict[tuple[str, int], object] = {}
    with Subscriber.recorder(publish, topics=("sensors",)) as sub:
        def drain() -> bool:
            while (message := sub.recv(timeout=0)) is not None:
                if message.kind == "sensors":
                    readings[(message.name, message.seq)] = message.body
            return bool(readings)

        assert wait_until(drain, 60.0), "the demo publishes no sensor readings"
        device = next(iter(readings))[0]
        page = browser(url)
        seen: list[int] = []
        sample: dict = {}

        def drawn_new_reading() -> bool:
            drain()
            got = _hook(page, f"{HOOK}.sensorAxes('{device}')")
            if not got or got["seq"] in seen or (device, got["seq"]) not in readings:
                return False
            sample.update(got)
            return True

        for _ in range(3):
            sample.clear()
            assert wait_until(drawn_new_reading, 60.0), (seen, len(readings), page.console)
            seen.append(sample["seq"])
            reading = readings[(device, sample["seq"])]
            axes = sample["axes"]
            assert len(axes) == len(reading.orientations)  # one axes per sensor
            assert [a["visible"] for a in axes] == [bool(v) for v in reading.valid]
            assert reading.valid.any()
            for i in np.flatnonzero(reading.valid):
                q, expected = np.asarray(axes[i]["quaternion"]), reading.orientations[i]
                assert min(np.abs(q - expected).max(), np.abs(q + expected).max()) < 1e-6, (
                    i, q, expected)
                assert reading.positions is not None  # the demo's Flock measures positions
                np.testing.assert_allclose(axes[i]["position"], reading.positions[i],
                                           atol=1e-6)
        assert wait_until(lambda: f"{device}: " in (_hook(page, f"{HOOK}.sensors()") or ""),
                          10.0)
        assert "sensors valid" in _hook(page, f"{HOOK}.panelText()")


def test_the_page_says_no_data_and_comes_back_after_daemon_and_bridge_restarts(browser):
    port = free_port()
    endpoint = f"tcp://127.0.0.1:{port}"
    daemon = FakeDaemon(period=0.02, bind=endpoint)
    server = ViewerServer(endpoint, port=0).start()
    try:
        page = browser(server.url)

        def live() -> bool:
            return _hook(page, f"{HOOK}.postureSeq('alice') !== null && !{HOOK}.noData") \
                is True

        assert wait_until(live, 120.0), (page.console, page.stderr()[-2000:])
        daemon.close()  # the daemon goes silent: the page says so instead of freezing
        assert wait_until(lambda: _hook(page, f"{HOOK}.bannerText()") == "no data", 30.0)
        daemon = FakeDaemon(period=0.02, bind=endpoint)  # it restarts: the page comes back
        assert wait_until(live, 60.0)
        http_port = server.port
        server.stop()  # the bridge goes away ...
        assert wait_until(lambda: _hook(page, f"{HOOK}.state") != "connected", 30.0)
        assert "reconnecting" in (_hook(page, f"{HOOK}.bannerText()") or "")
        server = ViewerServer(endpoint, port=http_port).start()  # ... and comes back
        assert wait_until(lambda: _hook(page, f"{HOOK}.connects") >= 2 and live(), 60.0)
        status = json.loads(json.dumps(_hook(page, f"{HOOK}.agents()")))
        assert status == ["alice"]
    finally:
        server.stop()
        daemon.close()


def test_the_figure_is_a_picture_of_the_viewer():
    """docs/viewer.md shows a screenshot this test module made (a PNG of the window's
    size with a drawn 3D view)."""
    data = Path(FIGURE).read_bytes()
    pixels = read_png(data)
    assert pixels.shape[:2] == (HEIGHT, WIDTH)
    drawn, _ = _blank_fraction(data)
    assert drawn > 0.02


TWO_AGENTS = """
[daemon]
control = "tcp://127.0.0.1:*"
publish = "tcp://127.0.0.1:*"
rate = 50.0
status_interval = 0.2

[[agents]]
name = "alice"
[[agents.actions]]
kind = "oscillate"
name = "wave"
start = true
[agents.actions.params]
parts = ["R_U_ARM"]
amplitude = 0.6
frequency = 0.5

[[agents]]
name = "crate"
[agents.skeleton]
type = "object"
object = "box"
[agents.carried_by]
agent = "alice"
node = "r_wrist"
offset = [0.0, -0.1, 0.0]
[[agents.actions]]
kind = "oscillate"
name = "lid"
start = true
[agents.actions.params]
dofs = ["lid_opening"]
amplitude = 0.8
offset = 0.8
frequency = 0.5
"""


def test_several_agents_an_object_among_them_drawn_as_the_daemon_computes_them(browser):
    from mocapd.daemon.config import parse_config
    from mocapd.daemon.service import Service
    from mocapd.models.objects import load_object

    skeletons = {"alice": build_humanoid(), "crate": load_object("box")}
    probes = {"alice": "r_wrist", "crate": "lid"}  # a joint; a segment of the object
    nodes = {"alice": skeletons["alice"].joint("r_wrist").node,
             "crate": skeletons["crate"].segments["lid"]}
    with Service(parse_config(TWO_AGENTS)) as service, Subscriber.recorder(
            service.endpoints["publish"], topics=("posture",)) as sub, \
            ViewerServer(service.endpoints["publish"], port=0) as server:
        postures: dict[tuple[str, int], object] = {}

        def drain() -> None:
            while (message := sub.recv(timeout=0)) is not None:
                postures[(message.name, message.seq)] = message

        page = browser(server.url)
        assert wait_until(lambda: sorted(_hook(page, f"{HOOK}.agents()") or []) ==
                          ["alice", "crate"], 120.0), page.console
        for agent in ("alice", "crate"):
            seen: list[int] = []
            for _ in range(2):
                sample: dict = {}

                def drawn(agent: str = agent, seen: list[int] = seen,
                          sample: dict = sample) -> bool:
                    drain()
                    got = _hook(page, f"({{seq: {HOOK}.postureSeq('{agent}'), p: {HOOK}"
                                      f".jointWorldPosition('{agent}', '{probes[agent]}')}})")
                    if not got or got["seq"] in seen or (agent, got["seq"]) not in postures:
                        return False
                    sample.update(got)
                    return True

                assert wait_until(drawn, 60.0), (agent, seen)
                seen.append(sample["seq"])
                message = postures[(agent, sample["seq"])]
                fk = forward_kinematics(skeletons[agent], message.dof, message.gm)
                expected = fk[nodes[agent], :3, 3]
                assert np.abs(np.asarray(sample["p"]) - expected).max() < 1e-3, (agent, sample)
        # The crate hangs from alice's wrist: drawn 0.1 m below it (in the wrist frame),
        # read when the page draws the two postures of one evaluation (one blend stamp:
        # the page takes them one message at a time, and alice's wrist moves about 2 cm
        # a frame).
        pair: dict = {}

        def one_evaluation_drawn() -> bool:
            drain()
            got = _hook(page, f"({{a: {HOOK}.postureSeq('alice'), c: {HOOK}.postureSeq"
                              f"('crate'), wrist: {HOOK}.jointWorldPosition('alice', "
                              f"'r_wrist'), crate: {HOOK}.jointWorldPosition('crate', "
                              f"'global_motion')}})")
            if not got:
                return False
            alice, crate = postures.get(("alice", got["a"])), postures.get(("crate", got["c"]))
            if alice is None or crate is None or \
                    alice.stamps.blend_ns != crate.stamps.blend_ns:
                return False
            pair.update(got)
            return True

        assert wait_until(one_evaluation_drawn, 60.0), pair
        assert np.linalg.norm(np.subtract(pair["wrist"], pair["crate"])) == pytest.approx(
            0.1, abs=0.02)
        png = page.screenshot()
    drawn_share, _ = _blank_fraction(png)
    assert drawn_share > 0.02
