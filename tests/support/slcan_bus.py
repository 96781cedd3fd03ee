"""A scripted CAN bus model for the simulated SLCAN adapter (``SlcanAdapter(bus)``)."""

from __future__ import annotations


class ScriptedBus:
    """A bus model that sends a fixed list of frames, one every ``period`` seconds."""

    def __init__(self, frames, period=0.002, bitrate=1_000_000):
        self.frames = list(frames)
        self.period = period
        self.bitrate = bitrate
        self.start = float("inf")  # set by the test once the host has opened the channel
        self.sent = 0
        self.received = []

    def next_deadline(self, now):
        if self.sent >= len(self.frames):
            return None
        return self.start + self.sent * self.period

    def due_frames(self, now, pending):
        out = []
        while self.sent < len(self.frames) and self.start + self.sent * self.period <= now:
            out.append(self.frames[self.sent])
            self.sent += 1
        return out

    def receive(self, frame, now):
        self.received.append(frame)
