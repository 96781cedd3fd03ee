"""The rooms of the design keep their import rules (docs/architecture.md).

Every package of the house has a list of what it may import, and imports only go down:
the animation core and the mocap solver know nothing of devices, the daemon or the
command line; a driver knows nothing of agents or skeletons; the protocol works for an
application that has only numpy, msgpack and pyzmq; a simulator never reaches into a
driver's codec (so that a misreading of a protocol cannot hide by being made twice). No
two modules import each other, directly or around a circle.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: folder of the repository -> import name of the package it holds
FOLDERS = {"mocapd": "mocapd", "drivers": "mocapd.drivers", "protocol": "mocapd.protocol",
           "simulators": "mocapd.simulators"}

#: the leaf modules every room may use; they import nothing of mocapd themselves
LEAVES = ("mocapd.rotations", "mocapd.faults", "mocapd.tomlsource", "mocapd.timecode",
          "mocapd.entry_groups", "mocapd.loopback", "mocapd.shipped_toml",
          "mocapd.numpy_direct", "mocapd.jit", "mocapd.partial_names", "mocapd.os_thread_name",
          "mocapd.__version__")
CORE = ("mocapd.animation", "mocapd.models")
LIVE = (*CORE, "mocapd.mocap")
FILES = (*LIVE, "mocapd.io", "mocapd.actions", "mocapd.scenario")
HARDWARE = ("mocapd.drivers", "mocapd.simulators", "mocapd.protocol")
ANY = None  #: any third-party package

#: package -> (third-party packages it may use, or ANY; mocapd packages it may use)
RULES: dict[str, tuple[frozenset[str] | None, tuple[str, ...]]] = {
    "mocapd.rotations": (frozenset({"numpy"}), ()),
    "mocapd.faults": (frozenset(), ()),
    "mocapd.tomlsource": (frozenset(), ()),
    "mocapd.timecode": (frozenset(), ()),
    "mocapd.entry_groups": (frozenset(), ()),
    "mocapd.loopback": (frozenset(), ()),
    "mocapd.partial_names": (frozenset(), ()),
    "mocapd.shipped_toml": (frozenset(), ()),
    "mocapd.numpy_direct": (frozenset({"numpy"}), ()),
    "mocapd.os_thread_name": (frozenset(), ()),
    # the one importer of numba (compiled per-frame kernels, imported on first use)
    "mocapd.jit": (frozenset({"numba"}), ()),
    "mocapd.protocol": (frozenset({"numpy", "msgpack", "zmq"}),
                        ("mocapd.rotations", "mocapd.loopback")),
    "mocapd.drivers": (frozenset({"numpy", "serial", "can", "cantools", "hid"}), LEAVES),
    "mocapd.simulators": (frozenset({"numpy", "serial", "can"}),
                          (*LEAVES, "mocapd.drivers.frame", "mocapd.drivers.capture")),
    "mocapd.animation": (frozenset({"numpy"}), LEAVES),
    "mocapd.models": (frozenset({"numpy"}), (*LEAVES, "mocapd.animation")),
    "mocapd.mocap": (frozenset({"numpy"}), (*LEAVES, *CORE)),
    "mocapd.io": (frozenset({"numpy"}), (*LEAVES, *CORE, "mocapd.protocol")),
    "mocapd.actions": (frozenset({"numpy"}),
                       (*LEAVES, *LIVE, "mocapd.io", "mocapd.drivers.frame")),
    "mocapd.scenario": (frozenset({"numpy"}), (*LEAVES, *CORE, "mocapd.io")),
    "mocapd.evaluation": (frozenset({"numpy"}), (*LEAVES, *FILES, *HARDWARE)),
    # outputs: postures sent on in other tools' protocols (VMC over OSC: python-osc)
    "mocapd.outputs": (frozenset({"numpy", "pythonosc"}), (*LEAVES, *FILES)),
    "mocapd.daemon": (frozenset({"numpy", "zmq", "msgpack"}), (*LEAVES, *FILES,
                                                               "mocapd.drivers",
                                                               "mocapd.protocol",
                                                               "mocapd.outputs")),
    # figures: pure functions of arrays and plain values (the commands hand them their
    # runs), so they know nothing of agents, evaluations or devices
    "mocapd.plots": (frozenset({"numpy", "matplotlib"}), LEAVES),
    "mocapd.apps": (ANY, (*LEAVES, *FILES, *HARDWARE, "mocapd.evaluation", "mocapd.daemon",
                          "mocapd.outputs")),
    # the web viewer: a client of the data socket like any application (aiohttp serves it)
    "mocapd.viewer": (frozenset({"aiohttp", "zmq"}), (*LEAVES, "mocapd.protocol")),
    "mocapd.cli": (ANY, ("mocapd",)),
    "mocapd.__main__": (frozenset(), ("mocapd.cli",)),
    "mocapd": (frozenset(), ()),  # the package's face: its version and its docstring
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT)
    parts = [FOLDERS[rel.parts[0]], *rel.with_suffix("").parts[1:]]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    out = {}
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            out[_module_name(path)] = path
    return out


MODULES = _modules()


def _imports(path: Path):
    """(line, imported name) for every import of the file, wherever it stands."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                origin = node.module or ""
            for alias in node.names:
                # "from mocapd.animation import plugins" imports a module, "from
                # mocapd.protocol import Subscriber" a name of a package's face: the graph
                # walks up to the nearest module.
                yield node.lineno, f"{origin}.{alias.name}"


def _room(module: str) -> str:
    return max((r for r in RULES if module == r or module.startswith(r + ".")), key=len)


def _allowed(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def test_every_module_has_a_room():
    assert all(_room(m) for m in MODULES)
    assert set(RULES) - {"mocapd.__main__"} <= set(MODULES), "a rule for a package not there"


@pytest.mark.parametrize("room", sorted(RULES))
def test_room_imports_only_what_it_may(room):
    third_party, internal = RULES[room]
    bad = []
    for module, path in MODULES.items():
        if _room(module) != room:
            continue
        for line, name in _imports(path):
            top = name.split(".")[0]
            if top == "mocapd":
                if not (_allowed(name, (room,)) or _allowed(name, internal)):
                    bad.append(f"{path.relative_to(ROOT)}:{line}: {name}")
            elif top in sys.stdlib_module_names or top == "__future__":
                continue
            elif third_party is not ANY and top not in third_party:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {name}")
    assert not bad, f"{room} imports outside its room:\n" + "\n".join(bad)


def test_simulators_never_import_a_decoder():
    for module, path in MODULES.items():
        if _room(module) != "mocapd.simulators":
            continue
        for line, name in _imports(path):
            assert not name.endswith((".codec", ".driver")), f"{path.name}:{line}: {name}"


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for module, path in MODULES.items():
        for _, name in _imports(path):
            # an import of a name from a package is an edge to the package's face
            while name and name not in MODULES:
                name = name.rpartition(".")[0]
            if name and name != module:
                graph[module].add(name)
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    # Every import counts, also one made inside a function or under TYPE_CHECKING.
    assert _circles(_graph()) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_every_package_says_what_lives_there():
    missing = [str(p.relative_to(ROOT)) for m, p in MODULES.items()
               if p.name == "__init__.py" and not ast.get_docstring(ast.parse(p.read_text()))]
    assert not missing, "packages without an opening docstring: " + ", ".join(missing)
