"""Latency-aware chunk execution: timed chunks in, the predictions due at an instant out."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from ..protocol.wire import ActionChunk
from .actions import Prediction, TimedChunk
from .calibration import Calibration
from .rotation import matrix_to_quaternion


def timed_chunk(
    chunk: ActionChunk,
    capture_time: float,
    arrival_time: float,
    dt: float,
    calibration: Calibration,
    offset_steps: int = 0,
) -> TimedChunk:
    """Camera-frame actions -> base frame, element i due at capture_time + (i + offset_steps) * dt."""
    positions, rotations = calibration.poses_to_base(chunk.actions[:, :3], chunk.actions[:, 3:9])
    times = capture_time + (np.arange(len(chunk.actions)) + offset_steps) * dt
    return TimedChunk(
        request_id=chunk.request_id,
        capture_time=capture_time,
        arrival_time=arrival_time,
        dt=dt,
        times=times,
        positions=positions,
        rotations=rotations,
        widths=chunk.actions[:, 9].astype(np.float64),
        quaternions=matrix_to_quaternion(rotations),
    )


@dataclass(frozen=True)
class Admission:
    """What happened to a chunk on arrival: how many of its actions were already late."""

    dropped: int
    kept: int


class ChunkBuffer:
    """The chunks whose actions are still ahead; thread-safe (the request thread adds)."""

    def __init__(self, max_chunks: int = 8):
        self.max_chunks = max_chunks
        self._chunks: list[TimedChunk] = []
        self._lock = threading.Lock()

    def add(self, chunk: TimedChunk, now: float) -> Admission:
        """Keep only the actions due at or after `now`: those before it can no longer be executed."""
        kept = chunk.after(now)
        with self._lock:
            if kept is not None:
                self._chunks.append(kept)
                self._chunks = self._chunks[-self.max_chunks :]
        return Admission(dropped=len(chunk) - (len(kept) if kept else 0), kept=len(kept) if kept else 0)

    def predictions(self, t: float, oldest_capture: float) -> list[Prediction]:
        """Every chunk's proposal for t (oldest chunk first), from frames captured at or after `oldest_capture`."""
        with self._lock:
            self._chunks = [c for c in self._chunks if c.end_time >= t]
            chunks = list(self._chunks)
        found = [c.sample(t) for c in chunks if c.capture_time >= oldest_capture]
        return [p for p in found if p is not None]

    def horizon(self, now: float) -> float:
        """Seconds of actions buffered beyond now (0 if none)."""
        with self._lock:
            end = max((c.end_time for c in self._chunks), default=now)
        return max(0.0, end - now)

    def clear(self) -> None:
        with self._lock:
            self._chunks = []
