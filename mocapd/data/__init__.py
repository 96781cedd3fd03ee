"""Data shipped with mocapd, read through ``importlib.resources``: placements, object
agents, joint maps, clips, scenarios and the bundled captures the demo replays."""
