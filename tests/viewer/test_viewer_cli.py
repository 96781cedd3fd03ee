"""``mocapd view`` on the command line, and the page's files: served with JavaScript
types, every module import resolving to a file shipped in the package (no CDN)."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
from support import REPO, free_port, wait_until
from viewer_harness import DemoProcess, OutputProcess

from mocapd.viewer.server import STATIC

IMPORT = re.compile(r"""(?:^|[\s;}])(?:import|export)\s[^'"]*?from\s*["']([^"']+)["']"""
                    r"""|(?:^|[\s;])import\s*["']([^"']+)["']""", re.MULTILINE)


def _import_map() -> dict[str, str]:
    html = (STATIC / "index.html").read_text(encoding="utf-8")
    block = re.search(r'<script type="importmap">(.*?)</script>', html, re.DOTALL)
    assert block, "the page has no import map"
    return json.loads(block.group(1))["imports"]


def _resolve(specifier: str, importer: Path, imports: dict[str, str]) -> Path:
    if specifier.startswith(("./", "../")):
        return (importer.parent / specifier).resolve()
    for key in sorted(imports, key=len, reverse=True):
        if specifier == key or (key.endswith("/") and specifier.startswith(key)):
            target = imports[key] + specifier[len(key):]
            return (STATIC.parent / target).resolve()
    raise AssertionError(f"{importer.name}: bare import {specifier!r} not in the import map")


def test_every_module_the_page_loads_is_a_shipped_file():
    imports = _import_map()
    assert all(not v.startswith(("http:", "https:", "//")) for v in imports.values())
    html = (STATIC / "index.html").read_text(encoding="utf-8")
    assert not re.search(r"""(src|href)=["'](https?:)?//""", html), "the page loads remote files"
    todo = [STATIC / "viewer.js"]
    seen: set[Path] = set()
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        assert module.is_file(), module
        text = module.read_text(encoding="utf-8")
        for match in IMPORT.finditer(text):
            specifier = match.group(1) or match.group(2)
            assert not specifier.startswith(("http:", "https:", "//")), (module, specifier)
            todo.append(_resolve(specifier, module, imports))
    names = {p.relative_to(STATIC).as_posix() for p in seen}
    assert {"viewer.js", "vendor/three/three.module.js", "vendor/three/three.core.js",
            "vendor/three/addons/controls/OrbitControls.js", "vendor/msgpack/index.mjs"} <= names
    vendored = (STATIC / "vendor" / "VENDORED.md").read_text(encoding="utf-8")
    assert "| `three` | 0.187.0 |" in vendored and "| `@msgpack/msgpack` | 3.1.3 |" in vendored
    assert (STATIC / "vendor" / "three" / "LICENSE").is_file()
    assert (STATIC / "vendor" / "msgpack" / "LICENSE").is_file()


class ViewProcess(OutputProcess):
    """``mocapd view ARGS`` in a subprocess."""

    def __init__(self, *args: str) -> None:
        super().__init__("view", *args)


def test_view_serves_the_page_until_sigterm():
    view = ViewProcess("--http", "127.0.0.1:0", "--endpoint", f"tcp://127.0.0.1:{free_port()}")
    try:
        assert wait_until(lambda: any("mocapd view: http://" in line for line in view.lines)
                          or view.process.poll() is not None, 60.0), view.lines
        line = next(line for line in view.lines if "mocapd view: http://" in line)
        url = line.split("mocapd view: ", 1)[1].split(" ", 1)[0]
        with urllib.request.urlopen(url, timeout=30) as reply:
            assert reply.status == 200 and b'type="importmap"' in reply.read()
        with urllib.request.urlopen(url + "static/vendor/three/three.module.js",
                                    timeout=30) as reply:
            assert reply.headers.get_content_type() in ("text/javascript",
                                                        "application/javascript")
        with urllib.request.urlopen(url + "static/vendor/msgpack/index.mjs", timeout=30) as reply:
            assert "javascript" in reply.headers.get_content_type()
    finally:
        view.process.send_signal(signal.SIGTERM)
    assert view.finish() == 0, view.lines
    assert "mocapd view: stopped" in view.lines


def test_usage_errors_are_one_line_with_a_hint():
    for args, hint in ((["--http", "localhost:http"], "HOST:PORT"),
                       (["--endpoint", "127.0.0.1:7701"], "did you mean tcp://127.0.0.1:7701"),
                       (["--endpoint", "tcp://127.0.0.1:port", "--http", "0"],
                        "cannot subscribe to tcp://127.0.0.1:port")):
        done = subprocess.run([sys.executable, "-m", "mocapd", "view", *args],
                              capture_output=True, text=True, timeout=60, cwd=REPO)
        assert done.returncode == 2, done
        assert done.stderr.count("\n") == 1 and hint in done.stderr, done.stderr


def test_a_taken_http_port_fails_clearly():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = subprocess.run([sys.executable, "-m", "mocapd", "view", "--http", str(port)],
                              capture_output=True, text=True, timeout=60, cwd=REPO)
    assert done.returncode == 1, done
    assert f"cannot serve on {port}" in done.stderr, done.stderr


@pytest.mark.timeout(300)
def test_make_demo_prints_the_viewer_url_before_the_status_lines():
    """The README's first command: make demo runs the demo with its viewer, whose URL
    comes before the first once-a-second status line (so it is not scrolled away)."""
    makefile = (REPO / "Makefile").read_text(encoding="utf-8")
    recipe = re.search(r"^demo:.*\n\t(.*)$", makefile, re.MULTILINE)
    assert recipe and recipe.group(1).split()[-2:] == ["demo", "--view"], recipe
    demo = DemoProcess("--seconds", "3")
    try:
        assert demo.finish(180.0) == 0, demo.lines
    finally:
        demo.stop()
    status = re.compile(r"^\[\s*\d+\.\d s\] ")
    url = next(i for i, line in enumerate(demo.lines) if "3D viewer on http://" in line)
    first_status = next(i for i, line in enumerate(demo.lines) if status.match(line))
    assert url < first_status, demo.lines
    # Normal behaviour logs no warning: the live mocap waiting for its calibration is
    # said at info level (faults a busy machine may cause are not asserted on).
    assert not [line for line in demo.lines if "once it is calibrated" in line], demo.lines
