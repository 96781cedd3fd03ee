"""Checks an installed mocapd (a wheel in a fresh venv): every module imports, every
plugin entry point loads, the package data is there and the CLI answers.

Run as ``python tools/wheel_smoke.py`` with the interpreter of the venv under test; it
refuses a copy of mocapd that is not installed (the source tree must not be on the path).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import pkgutil
import subprocess
import sys

import mocapd


def main() -> int:
    if "site-packages" not in mocapd.__file__:
        print(f"not an installed copy: {mocapd.__file__}", file=sys.stderr)
        return 1
    imported = 0
    for root in ("mocapd", "mocapd.drivers", "mocapd.protocol", "mocapd.simulators"):
        package = importlib.import_module(root)
        for info in pkgutil.walk_packages(package.__path__, prefix=root + "."):
            if info.name.endswith(".__main__"):
                continue  # running it is the CLI itself
            importlib.import_module(info.name)
            imported += 1
    loaded = 0
    for group in ("mocapd.actions", "mocapd.drivers", "mocapd.links", "mocapd.simulators",
                  "mocapd.outputs"):
        for entry in importlib.metadata.entry_points(group=group):
            entry.load()
            loaded += 1
    for command in (["--help"], ["skeleton", "--json"], ["animate", "demo", "--check"]):
        subprocess.run([sys.executable, "-m", "mocapd", *command], check=True,
                       stdout=subprocess.DEVNULL)
    from importlib import resources

    data = resources.files("mocapd.data")
    shipped = {folder: sorted(p.name for p in (data / folder).iterdir())
               for folder in ("placements", "objects", "joint_maps", "rigs", "clips",
                              "scenarios", "captures")}
    missing = [folder for folder, names in shipped.items() if not names]
    viewer = resources.files("mocapd.viewer") / "static"
    page = ["index.html", "viewer.js", "vendor/VENDORED.md", "vendor/three/three.module.js",
            "vendor/three/three.core.js", "vendor/three/addons/controls/OrbitControls.js",
            "vendor/msgpack/index.mjs"]
    missing += [f"viewer/static/{name}" for name in page if not (viewer / name).is_file()]
    if missing:
        print(f"package data missing from the wheel: {', '.join(missing)}", file=sys.stderr)
        return 1
    print(f"wheel smoke: {imported} modules imported, {loaded} plugins loaded, CLI answers, "
          f"data: {sum(map(len, shipped.values()))} files")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
