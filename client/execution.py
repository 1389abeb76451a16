"""Latency-aware chunk execution: timed chunks in, the predictions due at an instant out."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from ..protocol.calibration import Calibration
from ..protocol.rotation import matrix_to_quaternion
from ..protocol.wire import ActionChunk
from .actions import Prediction, TimedChunk
from .timing import chunk_age_limit


def timed_chunk(
    chunk: ActionChunk,
    capture_time: float,
    arrival_time: float,
    dt: float,
    calibration: Calibration,
    offset_steps: int = 0,
    max_age_s: float | None = None,
) -> TimedChunk:
    """Camera-frame actions -> base frame, element i due at capture_time + (i + offset_steps) * dt.

    max_age_s: how long after capture_time the chunk may be used (None: its own length).
    """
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
        expires_at=capture_time + chunk_age_limit(len(chunk.actions), dt, offset_steps, max_age_s),
    )


@dataclass(frozen=True)
class Admission:
    """What happened to a chunk on arrival: how many of its actions were already late (or past its age limit)."""

    dropped: int
    kept: int


class ChunkBuffer:
    """The chunks whose actions are still ahead; thread-safe (the request thread adds)."""

    def __init__(self, max_chunks: int = 8):
        self.max_chunks = max_chunks
        self._chunks: list[TimedChunk] = []
        self._lock = threading.Lock()

    def add(self, chunk: TimedChunk, now: float) -> Admission:
        """Keep only what is ahead of `now`: actions due before it can no longer be executed."""
        kept = chunk.after(now) if now <= chunk.usable_until else None
        usable = chunk.due_from(now) if kept is not None else 0
        with self._lock:
            if kept is not None:
                self._chunks.append(kept)
                self._chunks = self._chunks[-self.max_chunks :]
        return Admission(dropped=len(chunk) - usable, kept=usable)

    def predictions(self, t: float) -> list[Prediction]:
        """Every usable chunk's proposal for t, oldest chunk first."""
        with self._lock:
            self._chunks = [c for c in self._chunks if c.usable_until >= t]
            chunks = list(self._chunks)
        found = [c.sample(t) for c in chunks]
        return [p for p in found if p is not None]

    def covered_until(self, now: float) -> float:
        """The latest instant some buffered chunk still proposes a target for (now if none does)."""
        with self._lock:
            return max((c.usable_until for c in self._chunks), default=now)

    def horizon(self, now: float) -> float:
        """Seconds of usable actions buffered beyond now (0 if none)."""
        return max(0.0, self.covered_until(now) - now)

    def clear(self) -> None:
        with self._lock:
            self._chunks = []
