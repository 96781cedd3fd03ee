"""The repository is self-contained: no tracked file cites material outside it, and every
citation of a device page, ``docs/devices/<page>.md#<anchor>``, names an anchor that exists.

Anchors are explicit ``<a id="...">`` tags or GitHub-style heading slugs. Inside the
device pages, relative links (``other.md#anchor``, ``#anchor``) are checked as well.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEVICES = ROOT / "docs" / "devices"

# Built from pieces so that this file does not match itself.
OUTSIDE = re.compile("|".join([
    re.escape("protocols" + ".md"),
    re.escape("paper" + "-notes"),
    re.escape(".." + "/shared"),
    re.escape("shared" + "/reference"),
]))
CITED = re.compile(r"docs/devices/([A-Za-z0-9_.-]+\.md)#([A-Za-z0-9_-]+)")
LOCAL_LINK = re.compile(r"\]\(([A-Za-z0-9_.-]+\.md)?#([A-Za-z0-9_-]+)\)")
EXPLICIT = re.compile(r"""<a\s+(?:id|name)\s*=\s*["']([^"']+)["']""")
HEADING = re.compile(r"^ {0,3}#{1,6}\s+(.*?)\s*#*\s*$")
MD_LINK = re.compile(r"\[([^\]]*)\]\([^)]*\)")


def tracked_text_files() -> dict[str, str]:
    """Tracked files (``git ls-files``) that exist and are text, by repository path."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, check=True,
                         capture_output=True).stdout.decode()
    files = {}
    for rel in filter(None, out.split("\0")):
        path = ROOT / rel
        if not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data:
            continue  # binary
        try:
            files[rel] = data.decode("utf-8")
        except UnicodeDecodeError:
            continue  # binary
    return files


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: link text kept, lower case, punctuation dropped,
    spaces to hyphens."""
    text = MD_LINK.sub(r"\1", heading).strip().lower()
    text = re.sub(r"<[^>]+>", "", text)
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


@cache
def anchors(page: Path) -> frozenset[str]:
    """Every anchor a Markdown page defines (explicit tags and heading slugs)."""
    if not page.is_file():
        return frozenset()
    text = page.read_text(encoding="utf-8")
    found = set(EXPLICIT.findall(text))
    seen: dict[str, int] = {}
    in_code = False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            in_code = not in_code
            continue
        m = None if in_code else HEADING.match(line)
        if m:
            s = slug(m.group(1))
            n = seen.get(s, 0)
            seen[s] = n + 1
            found.add(s if n == 0 else f"{s}-{n}")
    return frozenset(found)


def test_slug_rules() -> None:
    assert slug("Handshake (`FlockDriver.initialise`)") == "handshake-flockdriverinitialise"
    assert slug("UNCONFIRMED points and what mocapd does") == (
        "unconfirmed-points-and-what-mocapd-does")
    assert slug("See [the table](x.md#y) here") == "see-the-table-here"


def test_device_pages_exist() -> None:
    pages = {p.name for p in DEVICES.glob("*.md")}
    assert {"flock.md", "fastrak.md", "liberty.md", "xsens-can.md", "hydra.md"} <= pages


def test_no_tracked_file_cites_outside_material() -> None:
    hits = [f"{rel}:{n}: {line.strip()[:100]}"
            for rel, text in tracked_text_files().items()
            for n, line in enumerate(text.splitlines(), 1)
            if OUTSIDE.search(line)]
    assert not hits, ("files cite material outside the repository (cite docs/devices/*.md "
                      "anchors or the paper itself instead):\n" + "\n".join(hits))


def test_cited_device_anchors_exist() -> None:
    missing = []
    for rel, text in tracked_text_files().items():
        here = (ROOT / rel).parent
        for n, line in enumerate(text.splitlines(), 1):
            for page, anchor in CITED.findall(line):
                if anchor not in anchors(DEVICES / page):
                    missing.append(f"{rel}:{n}: docs/devices/{page}#{anchor}")
            if here == DEVICES:
                for page, anchor in LOCAL_LINK.findall(line):
                    target = DEVICES / page if page else ROOT / rel
                    if anchor not in anchors(target):
                        missing.append(f"{rel}:{n}: {page or rel}#{anchor}")
    assert not missing, "cited anchors that do not exist:\n" + "\n".join(missing)
