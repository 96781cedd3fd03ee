"""The protocol room imports only numpy, msgpack and pyzmq (an application needs no more)."""

from __future__ import annotations

import json
import subprocess
import sys

CHECK = """
import json, sys
import mocapd.protocol
import mocapd.protocol.codec, mocapd.protocol.control, mocapd.protocol.control_client
import mocapd.protocol.schema, mocapd.protocol.security, mocapd.protocol.skeleton_message
import mocapd.protocol.subscriber, mocapd.protocol.topics
print(json.dumps(sorted(sys.modules)))
"""

FORBIDDEN_ROOTS = {"serial", "can", "cantools", "hid"}


def test_protocol_imports_no_driver_or_core_module():
    out = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    modules = json.loads(out)
    mocapd_modules = {m for m in modules if m.startswith("mocapd")}
    allowed = {"mocapd", "mocapd.rotations", "mocapd.loopback"}  # leaves only
    assert {m for m in mocapd_modules if not m.startswith("mocapd.protocol")} <= allowed
    assert not FORBIDDEN_ROOTS & {m.split(".")[0] for m in modules}
