"""``mocapd animate SCENARIO --png``: the strip of stick figures and the weight curves,
drawn from a real render and checked against what the agent did (its JSON lines)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mocapd.animation.kinematics import forward_kinematics
from mocapd.cli.main import main
from mocapd.models.humanoid import build_humanoid
from mocapd.plots import strip

pytest.importorskip("matplotlib", reason="the figures need matplotlib "
                    "(pip install 'mocapd[plot]')")


@pytest.fixture(scope="module")
def drawn(tmp_path_factory):
    """The demo at 30 Hz rendered with --png and --jsonl; what the strip was given."""
    folder = tmp_path_factory.mktemp("strip")
    fed = {}
    real = strip.action_strip_figure

    def spy(path, **data):
        fed.update(data)
        return real(path, **data)

    patch = pytest.MonkeyPatch()
    patch.setattr(strip, "action_strip_figure", spy)
    try:
        code = main(["animate", "demo", "--rate", "30", "--png", str(folder / "strip.png"),
                     "--jsonl", str(folder / "demo.jsonl"), "--quiet"])
    finally:
        patch.undo()
    assert code == 0
    lines = [json.loads(line) for line in (folder / "demo.jsonl").read_text().splitlines()]
    return folder, fed, lines[0], lines[1:]


def test_the_strip_is_a_picture_of_the_expected_size(drawn, check_picture):
    folder, fed, _, _ = drawn
    assert len(fed["frame_times"]) == 8                     # the default --png-frames
    check_picture(folder / "strip.png", strip.size_px(8))


def test_weight_curves_are_the_agents_weights_at_every_frame(drawn):
    _, fed, header, frames = drawn
    assert list(fed["weights"]) == list(header["actions"])  # every action, in order
    np.testing.assert_array_equal(fed["times"], [f["t"] for f in frames])
    for name, curve in fed["weights"].items():
        np.testing.assert_array_equal(curve, [f["weights"][name]["weight"] for f in frames])
    assert fed["kinds"] == header["actions"]
    # the demo's story is in the curves: the wave comes and goes, the idle clip stays
    wave = fed["weights"]["wave"]
    assert wave.max() == pytest.approx(1.0) and wave[0] == 0.0 and wave[-1] == 0.0


def test_stick_figures_are_the_rendered_postures(drawn):
    _, fed, _, frames = drawn
    by_time = {f["t"]: f for f in frames}
    skeleton = build_humanoid()
    assert fed["frame_times"][0] == 0.0 and fed["frame_times"][-1] == frames[-1]["t"]
    np.testing.assert_array_equal(fed["parents"], skeleton.parents)
    for t, points in zip(fed["frame_times"], fed["points"], strict=True):
        frame = by_time[t]
        world = forward_kinematics(skeleton, np.array(frame["dof"]), np.array(frame["gm"]))
        np.testing.assert_allclose(points, world[:, :3, 3], atol=1e-9)


def test_png_frames_sets_the_number_of_figures(tmp_path, check_picture):
    out = tmp_path / "three.png"
    assert main(["animate", "demo", "--rate", "20", "--duration", "2", "--png", str(out),
                 "--png-frames", "3", "--quiet"]) == 0
    check_picture(out, strip.size_px(3))


def test_a_figure_needs_a_picture_suffix(tmp_path, capsys):
    assert main(["animate", "demo", "--png", str(tmp_path / "strip.txt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ".png, .svg, .pdf" in err[0]
    assert not (tmp_path / "strip.txt").exists()


def test_svg_too(tmp_path):
    out = tmp_path / "strip.svg"
    assert main(["animate", "demo", "--rate", "20", "--duration", "1", "--png", str(out),
                 "--quiet"]) == 0
    assert out.read_text().lstrip().startswith("<?xml") and "<svg" in out.read_text()
