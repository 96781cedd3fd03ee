"""TOML files with located errors: every value knows the file line it came from.

``tomllib`` parses but forgets where things were. Configuration, scenario and object
files must report "file, line, key" for a bad value before anything starts, so this
module re-scans the text to map each dotted key path (``device[1].transport.port``)
to its line, and offers typed getters that raise :class:`TomlError` with that place.

It also holds the small vocabulary every range check uses, so that no check forgets
that NaN compares false with everything: :func:`number_problem` /
:func:`finite_number` (a finite number within bounds) and :func:`port_problem` (a TCP
port, 1..65535).
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

_TABLE = re.compile(r"^\s*\[\s*([^\[\]]+?)\s*\]\s*(#.*)?$")
_ARRAY_TABLE = re.compile(r"^\s*\[\[\s*([^\[\]]+?)\s*\]\]\s*(#.*)?$")
_BARE_OR_QUOTED = r"""(?:[A-Za-z0-9_-]+|"[^"]*"|'[^']*')"""
_KEY = re.compile(rf"^\s*({_BARE_OR_QUOTED}(?:\s*\.\s*{_BARE_OR_QUOTED})*)\s*=")

Path_ = tuple[str | int, ...]

#: nesting of arrays and inline tables beyond which a file is refused (tomllib would
#: otherwise fail with a RecursionError a few hundred levels down)
MAX_NESTING = 64


# --------------------------------------------------------------------------- values


def number_problem(value: Any, minimum: float | None = None,
                   maximum: float | None = None) -> str:
    """Why ``value`` is not a finite number within ``[minimum, maximum]`` ('' if it is).

    NaN and infinities are refused whatever the bounds (``nan < minimum`` is false, so a
    plain comparison would let NaN through)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return f"must be a number, not {type(value).__name__} {value!r}"
    if not math.isfinite(value):
        return f"must be finite; got {value!r}"
    if minimum is not None and value < minimum:
        return f"must be >= {_bound(minimum)}; got {value!r}"
    if maximum is not None and value > maximum:
        return f"must be <= {_bound(maximum)}; got {value!r}"
    return ""


def _bound(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def finite_number(value: Any, minimum: float | None = None,
                  maximum: float | None = None) -> float:
    """``value`` as a float if it is a finite number within bounds; else ValueError."""
    problem = number_problem(value, minimum, maximum)
    if problem:
        raise ValueError(problem)
    return float(value)


def port_problem(port: Any) -> str:
    """Why ``port`` (an int or its decimal text) is not a TCP port 1..65535 ('' if it is)."""
    if isinstance(port, str):
        if not port.isascii() or not port.isdigit():
            return f"port {port!r} is not a number (1..65535, or * for a free one)"
        port = int(port)
    if isinstance(port, bool) or not isinstance(port, int):
        return f"port {port!r} is not a number (1..65535)"
    if not 1 <= port <= 65535:
        return f"port {port} is out of range (1..65535, or * for a free one)"
    return ""


def nonfinite_paths(data: Any, path: Path_ = ()) -> Iterator[Path_]:
    """Key paths of every NaN or infinite float in parsed TOML ``data``."""
    stack: list[tuple[Path_, Any]] = [(path, data)]
    while stack:
        where, value = stack.pop()
        if isinstance(value, float) and not math.isfinite(value):
            yield where
        elif isinstance(value, Mapping):
            stack.extend(((*where, str(k)), v) for k, v in reversed(list(value.items())))
        elif isinstance(value, list):
            stack.extend(((*where, i), v) for i, v in reversed(list(enumerate(value))))


def _too_deep(text: str, limit: int) -> int | None:
    """The 1-based line where arrays / inline tables nest deeper than ``limit`` (or None).

    A rough scan (strings and comments skipped) that only has to find the place of a
    nesting tomllib could not parse."""
    depth = 0
    quote = ""
    for number, line in enumerate(text.splitlines(), 1):
        i = 0
        while i < len(line):
            ch = line[i]
            if quote:
                if ch == "\\" and quote == '"':
                    i += 1
                elif ch == quote:
                    quote = ""
            elif ch in "\"'":
                quote = ch
            elif ch == "#":
                break
            elif ch in "[{":
                depth += 1
                if depth > limit:
                    return number
            elif ch in "]}":
                depth = max(0, depth - 1)
            i += 1
        if quote == "'":
            quote = ""  # a literal string ends with its line
    return None


class TomlError(ValueError):
    """A bad TOML file or value, with the place it was found."""

    def __init__(self, file: str, line: int | None, key: str, message: str) -> None:
        self.file = file
        self.line = line
        self.key = key
        self.message = message
        where = f"{file}:{line}" if line else file
        super().__init__(f"{where}: {key}: {message}" if key else f"{where}: {message}")


def _split_key(text: str) -> list[str]:
    parts = re.findall(r'"[^"]*"|\'[^\']*\'|[A-Za-z0-9_-]+', text)
    return [p[1:-1] if p[:1] in "\"'" else p for p in parts]


def _locate(text: str) -> dict[Path_, int]:
    """Map every key path (tables, array-of-tables entries, keys) to its 1-based line."""
    lines: dict[Path_, int] = {}
    counters: dict[Path_, int] = {}
    current: Path_ = ()
    in_multiline: str | None = None
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw
        if in_multiline:
            if in_multiline in line:
                in_multiline = None
            continue
        if m := _ARRAY_TABLE.match(line):
            parts = _split_key(m.group(1))
            base = (*_resolve(tuple(parts[:-1]), counters), parts[-1])
            index = counters.get(base, -1) + 1
            counters[base] = index
            current = (*base, index)
            lines.setdefault(base, number)
            lines[current] = number
            continue
        if m := _TABLE.match(line):
            current = _resolve(tuple(_split_key(m.group(1))), counters)
            lines.setdefault(current, number)
            continue
        if m := _KEY.match(line):
            key_path = (*current, *_split_key(m.group(1)))
            lines.setdefault(key_path, number)
            rest = line[m.end():]
            for quote in ('"""', "'''"):
                if rest.count(quote) == 1:
                    in_multiline = quote
    return lines


def _resolve(path: tuple[str, ...], counters: dict[Path_, int]) -> Path_:
    """Insert the current index of every array of tables met along ``path``."""
    out: list[str | int] = []
    for part in path:
        out.append(part)
        key = tuple(out)
        if key in counters:
            out.append(counters[key])
    return tuple(out)


def format_path(path: Path_) -> str:
    """``("device", 1, "port")`` -> ``device[1].port``."""
    text = ""
    for part in path:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += ("." if text else "") + part
    return text


class TomlDocument:
    """A parsed TOML file that can say where each value came from."""

    def __init__(self, text: str, file: str = "<string>") -> None:
        self.file = file
        deep = _too_deep(text, MAX_NESTING)
        if deep is not None:
            raise TomlError(file, deep, "", f"arrays or inline tables nested more than "
                                            f"{MAX_NESTING} deep")
        try:
            self.data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            m = re.search(r"line (\d+)", str(exc))
            raise TomlError(file, int(m.group(1)) if m else None, "", str(exc)) from None
        except RecursionError:  # nesting the rough scan did not see (e.g. in a string trick)
            raise TomlError(file, _too_deep(text, 0), "",
                            "arrays or inline tables nested too deep") from None
        self._lines = _locate(text)

    @classmethod
    def load(cls, path: str | Path) -> TomlDocument:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise TomlError(str(path), None, "", exc.strerror or str(exc)) from None
        except UnicodeDecodeError as exc:
            raise TomlError(str(path), None, "", f"not UTF-8 text: {exc}") from None
        return cls(text, str(path))

    def line_of(self, path: Path_) -> int | None:
        """The line of ``path`` or, failing that, of its nearest located ancestor."""
        path = tuple(path)
        while path:
            if path in self._lines:
                return self._lines[path]
            path = path[:-1]
        return None

    def error(self, path: Path_, message: str) -> TomlError:
        """A :class:`TomlError` located at ``path``."""
        return TomlError(self.file, self.line_of(path), format_path(path), message)

    def root(self) -> Section:
        return Section(self, (), self.data)

    def refuse_nonfinite(self) -> None:
        """Raise for the first NaN or infinite number anywhere in the file (a file that
        never needs one refuses them all in one place, whoever reads the value later)."""
        for path in nonfinite_paths(self.data):
            value = self._value_at(path)
            raise self.error(path, f"must be finite; got {value!r}")

    def _value_at(self, path: Path_) -> Any:
        value: Any = self.data
        for part in path:
            value = value[part]
        return value


_TYPE_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false",
               list: "an array", dict: "a table"}


class Section:
    """A table of a :class:`TomlDocument`, with typed, located getters.

    Keys read through the getters are remembered, so :meth:`reject_unknown` can refuse
    misspelt keys instead of silently ignoring them.
    """

    def __init__(self, doc: TomlDocument, path: Path_, data: Mapping[str, Any]) -> None:
        self.doc = doc
        self.path = path
        self.data = data
        self._seen: set[str] = set()

    def error(self, key: str | None, message: str) -> TomlError:
        return self.doc.error((*self.path, key) if key is not None else self.path, message)

    def has(self, key: str) -> bool:
        return key in self.data

    def get(self, key: str, kind: type, default: Any = ..., *, choices: Any = None,
            minimum: float | None = None, maximum: float | None = None) -> Any:
        """The value of ``key`` checked against ``kind`` (int accepted for float)."""
        self._seen.add(key)
        if key not in self.data:
            if default is ...:
                raise self.error(key, "missing (required)")
            return default
        value = self.data[key]
        ok = isinstance(value, kind) and not (kind is int and isinstance(value, bool))
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value, ok = float(value), True
        if not ok:
            raise self.error(key, f"must be {_TYPE_NAMES.get(kind, kind.__name__)}, "
                                  f"not {type(value).__name__} {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {', '.join(map(str, choices))}; got {value!r}")
        if kind in (int, float):
            problem = number_problem(value, minimum, maximum)
            if problem:
                raise self.error(key, problem)
        return value

    def number(self, key: str, default: Any = ..., *, minimum: float | None = None,
               maximum: float | None = None) -> float:
        """A finite number (int accepted) within ``[minimum, maximum]``."""
        return self.get(key, float, default, minimum=minimum, maximum=maximum)

    def section(self, key: str, *, required: bool = False) -> Section:
        self._seen.add(key)
        value = self.data.get(key)
        if value is None:
            if required:
                raise self.error(key, "missing table (required)")
            return Section(self.doc, (*self.path, key), {})
        if not isinstance(value, dict):
            raise self.error(key, f"must be a table, not {type(value).__name__}")
        return Section(self.doc, (*self.path, key), value)

    def sections(self, key: str) -> Iterator[Section]:
        """The entries of an array of tables (``[[key]]``)."""
        self._seen.add(key)
        value = self.data.get(key, [])
        if isinstance(value, dict):
            where = ".".join(p for p in (*self.path, key) if isinstance(p, str))
            raise self.error(key, f"must be an array of tables: write [[{where}]] for each "
                                  f"entry, not [{where}]")
        if not isinstance(value, list):
            raise self.error(key, "must be an array of tables")
        for i, item in enumerate(value):
            if not isinstance(item, dict):
                raise self.doc.error((*self.path, key, i), "must be a table")
            yield Section(self.doc, (*self.path, key, i), item)

    def reject_unknown(self, allowed: set[str] | None = None) -> None:
        """Raise for the first key that was neither read nor in ``allowed``."""
        known = self._seen | (allowed or set())
        for key in self.data:
            if key not in known:
                hint = ", ".join(sorted(known)) or "none"
                raise self.error(key, f"unknown key (known here: {hint})")
