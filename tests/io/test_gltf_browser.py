"""The glTF export in a real engine: three.js's own GLTFLoader (the copy vendored beside
the viewer) loads an ``animate --gltf`` file in headless Chromium; the skeleton has the
69 bones and a joint's world position at given times, played by three's AnimationMixer,
is the humanoid's own forward kinematics."""

from __future__ import annotations

import contextlib
import functools
import http.server
import json
import threading
from pathlib import Path

import numpy as np
import pytest
from support import REPO, wait_until
from viewer.chromium_cdp import Chromium

from mocapd.animation.kinematics import forward_kinematics
from mocapd.cli.main import main
from mocapd.io.retarget_bones import bone_layout

VENDOR = REPO / "mocapd" / "viewer" / "static" / "vendor"
LOADER = VENDOR / "three" / "addons" / "loaders" / "GLTFLoader.js"

pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    Chromium.find() is None or not LOADER.is_file(),
    reason="needs chromium (Debian: apt-get install chromium) and the viewer's vendored "
           "three.js GLTFLoader")]

RATE, DURATION = 30.0, 3.0
#: (joint, frame): the right wrist while the demo's wave plays, the head's base early on
PROBES = (("r_wrist", 75), ("skullbase", 10), ("l_toes", 60))

PAGE = """<!doctype html><html><head><meta charset="utf-8">
<script type="importmap">
{"imports": {"three": "./vendor/three/three.module.js",
             "three/addons/": "./vendor/three/addons/"}}
</script>
<script type="module">
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
window.loaded = new GLTFLoader().loadAsync('clip.glb').then((gltf) => {
  let skinned = null;
  gltf.scene.traverse((o) => { if (o.isSkinnedMesh) skinned = o; });
  const clip = gltf.animations[0];
  const mixer = new THREE.AnimationMixer(gltf.scene);
  mixer.clipAction(clip).play();
  const at = (name, t) => {
    mixer.setTime(t);
    gltf.scene.updateMatrixWorld(true);
    const bone = skinned.skeleton.getBoneByName(name);
    return new THREE.Vector3().setFromMatrixPosition(bone.matrixWorld).toArray();
  };
  return {bones: skinned ? skinned.skeleton.bones.map((b) => b.name) : null,
          duration: clip.duration, tracks: clip.tracks.length,
          probes: PROBES.map(([name, t]) => at(name, t))};
});
</script></head><body></body></html>
"""


@contextlib.contextmanager
def serve(folder: Path):
    """A static HTTP server of ``folder`` on loopback (ES modules need http, not file)."""
    handler = functools.partial(_Quiet, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(10)


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


def test_three_gltfloader_plays_the_skeleton_as_mocapd_moves_it(tmp_path):
    from mocapd.scenario.animate import render
    from mocapd.scenario.script import load_scenario

    site = tmp_path / "site"
    site.mkdir()
    (site / "vendor").symlink_to(VENDOR, target_is_directory=True)
    assert main(["animate", "demo", "--rate", f"{RATE:g}", "--duration", f"{DURATION:g}",
                 "--gltf", str(site / "clip.glb"), "--quiet"]) == 0
    result = render(load_scenario("demo"), RATE, DURATION, None, keep_frames=True)
    probes = [(name, float(result.times[f])) for name, f in PROBES]
    (site / "index.html").write_text(PAGE.replace("PROBES", json.dumps(probes)))

    layout = bone_layout(result.skeleton)
    world = forward_kinematics(result.skeleton, result.dof, result.gm)
    with serve(site) as url, Chromium(f"{url}/index.html") as page:
        assert wait_until(lambda: page.evaluate("typeof window.loaded") == "object"
                          or page.exceptions, 60.0), "the page did not run its module"
        assert not page.exceptions, page.exceptions
        got = page.evaluate("window.loaded", timeout=60.0)
    assert got["bones"] == list(layout.names)  # 69, with mocapd's names, in order
    assert got["tracks"] == layout.n_bones + 1
    assert got["duration"] == pytest.approx(result.times[-1], abs=1e-5)
    for (name, frame), position in zip(PROBES, got["probes"], strict=True):
        expected = world[frame, layout.nodes[layout.index(name)], :3, 3]
        assert np.abs(np.array(position) - expected).max() < 1e-4, name
    moved = world[PROBES[0][1], layout.nodes[layout.index("r_wrist")], :3, 3] - \
        world[0, layout.nodes[layout.index("r_wrist")], :3, 3]
    assert np.linalg.norm(moved) > 0.05  # the probed wrist does move in the clip
