"""What a reply's chunk must be before its actions may drive the arm.

The wire decoder checks types, shapes and finiteness, and PolicyClient that the chunk answers the
request it was sent for; this checks that it is in the layout and frame the client executes
(columns 0-2 as a position, 3-8 as rot6d, 9 as the gripper width): a chunk of another layout would
be sliced blindly.
"""

from __future__ import annotations

from ..protocol.messages import ACTION_FRAME, ACTION_LAYOUT, ActionChunk


def unusable_chunk(chunk: ActionChunk) -> str | None:
    """Why the chunk must not move the arm, or None when it may."""
    if chunk.layout != ACTION_LAYOUT:
        return f"its action columns {list(chunk.layout)} are not RISE's {list(ACTION_LAYOUT)}"
    if chunk.frame != ACTION_FRAME:
        return f"its actions are in the {chunk.frame!r} frame; this client executes {ACTION_FRAME}-frame chunks"
    return None
