"""A daemon configuration whose performer moves all over, for tests that check what a
client rebuilds from the stream against the joints the daemon publishes (the VMC output,
the bones field): arms, legs, spine, neck and fingers swing while the body spins."""

from __future__ import annotations

#: the DOFs the clip swings (an arm, a leg, the spine, the neck, a finger of each hand)
SWUNG_DOFS = ("r_shoulder_flexion", "r_elbow_flexion", "l_knee_flexion", "l_hip_flexion",
              "thoracic_lower_lateral_bend", "neck_lower_rotation", "l_index_pip_flexion",
              "r_index_mcp_flexion")


def moving_clip_config(*, daemon: str = "", agent: str = "", after: str = "") -> str:
    """The TOML text: a daemon at 60 Hz on free loopback TCP ports whose agent ``alice``
    plays the clip (``swing``: an oscillation of ``SWUNG_DOFS``, ``turn``: a spin).
    ``daemon`` adds lines to the ``[daemon]`` table, ``agent`` to alice's, ``after``
    appends tables (outputs, more agents)."""
    dofs = ", ".join(f'"{d}"' for d in SWUNG_DOFS)
    return f"""
[daemon]
control = "tcp://127.0.0.1:*"
publish = "tcp://127.0.0.1:*"
rate = 60.0
{daemon}

[[agents]]
name = "alice"
{agent}
[[agents.actions]]
kind = "oscillate"
name = "swing"
start = true
duration = 0.0
[agents.actions.params]
dofs = [{dofs}]
amplitude = 0.6
offset = 0.3
frequency = 1.5
[[agents.actions]]
kind = "spin"
name = "turn"
start = true
duration = 0.0

{after}
"""
