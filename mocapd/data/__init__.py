"""Data shipped with mocapd, read through ``importlib.resources``: placements, object
agents, joint maps (inbound), rig maps (outbound retargeting), clips, scenarios and the
bundled captures the demo replays."""
