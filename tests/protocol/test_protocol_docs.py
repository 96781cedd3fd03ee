"""docs/protocol.md stays in step with the code: ops, error codes, limits, version."""

from __future__ import annotations

import re

from support import REPO

from mocapd.protocol import codec, control, schema, topics

DOC = (REPO / "docs" / "protocol.md").read_text()


def section(title: str) -> str:
    start = DOC.index(title)
    match = re.compile(r"\n##+ ").search(DOC, start + 1)
    return DOC[start:match.start() if match else None]


def table_first_column(text: str) -> list[str]:
    return re.findall(r"^\| `([a-z_]+)` \|", text, flags=re.M)


def test_every_op_is_documented_and_nothing_else():
    assert table_first_column(section("### 6.4 Operations")) == list(control.OPS)


def test_every_error_code_is_documented_and_nothing_else():
    documented = table_first_column(section("### 6.3 Error codes"))
    assert documented == [code.value for code in control.ErrorCode]


def test_documented_version_and_limits():
    assert f"(schema {schema.SCHEMA_MAJOR}.{schema.SCHEMA_MINOR})" in DOC.splitlines()[0]
    assert "**1 MiB** (1,048,576 bytes)" in DOC and control.MAX_REQUEST_SIZE == 1_048_576
    assert codec.MAX_FRAME_SIZE == 16 * 1024 * 1024 and "16 MiB" in DOC
    assert f"| topic length | {topics.TOPIC_MAX_LENGTH} bytes |" in DOC
    assert f"first {topics.TOPIC_MAX_LENGTH + 1} bytes" in DOC
    assert schema.MAX_COUNT == 65_536 and "at most 65,536" in DOC


def test_documented_stamps_are_the_stamps():
    rows = re.findall(r"^\| `([a-z_]+_ns)` \|", section("### 4.5 Stamps"), flags=re.M)
    assert tuple(rows) == schema.STAMP_FIELDS
