"""The triple-system hierarchy: System 2 (slow reasoning) -> System 1 (fast action chunks) ->
System 0 (the real-time controller), each reading the newest output of the one above and never
waiting for it."""

from physiflow.hierarchy.clock import Channel, Event, Timing
from physiflow.hierarchy.messages import Chunk, Plan

__all__ = ["Channel", "Chunk", "Event", "Plan", "Timing"]
