"""Scenarios: agents, their actions and a timeline of commands, checked and rendered.

``script`` reads and checks scenario files (``docs/scenario.md``); ``animate`` plays one
through the real agent frame by frame (what ``mocapd animate`` does).
"""
