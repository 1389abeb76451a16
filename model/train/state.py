"""What rise-train leaves in its checkpoint folder, and how a run resumes from it.

policy_epoch_<E>_seed_<S>.ckpt  official format (bare state_dict), every save_epochs
policy_last.ckpt                official format, at the end
policy_interrupted.ckpt         official format, written on Ctrl-C
rise-config.json                architecture, normalisation, what it was trained on
train_state.pt                  optimiser, schedule, position and history (weights_only loadable)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from ..checkpoint import UNREADABLE, CheckpointError, save_atomically
from ..checkpoint_file import describe_unreadable

STATE_FILE = "train_state.pt"
# Settings a resumed run may change without changing what is computed.
_FREE_TO_CHANGE = {"resume", "progress", "threads", "device", "ckpt_dir", "data", "cache_frames", "max_steps"}


def epoch_checkpoint_name(epoch: int, seed: int) -> str:
    return f"policy_epoch_{epoch}_seed_{seed}.ckpt"


def comparable(config) -> dict[str, Any]:
    """The settings that define a run, as plain values."""
    values = asdict(config)
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in values.items() if k not in _FREE_TO_CHANGE}


@dataclass(frozen=True)
class Position:
    """Where training stands: optimiser steps taken, and the epoch and batch to do next."""

    step: int = 0
    epoch: int = 0
    batch: int = 0


@dataclass(frozen=True)
class Progress:
    """What a run has learnt about itself so far, kept across a resume."""

    history: list[dict[str, float]]  # per finished epoch: epoch, mean loss, step
    epoch_losses: list[float]  # the losses of the epoch under way
    token_histogram: list[int]  # samples per token count, over every step of the run


def refuse_existing_run(folder: Path) -> None:
    """A new run does not write over another's checkpoints and state (a forgotten --resume)."""
    held = [name for name in (STATE_FILE, "policy_last.ckpt") if (folder / name).exists()]
    if held:
        raise CheckpointError(
            f"{folder} holds another run ({', '.join(held)}): continue it with --resume, "
            "or train into another --ckpt-dir"
        )


def save_state(
    folder: Path,
    checkpoint: str,
    position: Position,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    progress: Progress,
    config,
    data: dict[str, Any],
) -> None:
    state = {
        "checkpoint": checkpoint,
        "step": position.step,
        "epoch": position.epoch,
        "batch": position.batch,
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "history": progress.history,
        "epoch_losses": progress.epoch_losses,
        "token_histogram": progress.token_histogram,
        "config": comparable(config),
        "data": data,
    }
    save_atomically(state, folder / STATE_FILE)


def load_state(folder: Path, config, data: dict[str, Any]) -> dict[str, Any]:
    """The saved state, refused if it belongs to a run with other settings or other data
    (`data`: what the dataset is, without where: a moved folder resumes)."""
    path = folder / STATE_FILE
    if not path.is_file():
        raise CheckpointError(f"nothing to resume: {path} not found (start without --resume)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except UNREADABLE as exc:  # a damaged file (a disk that filled, a copy cut short)
        raise CheckpointError(describe_unreadable(path, exc)) from None
    saved, now = state["config"], comparable(config)
    if changed := _changed(saved, now):
        details = ", ".join(f"{k}: {saved.get(k)!r} -> {now.get(k)!r}" for k in changed)
        raise CheckpointError(f"{path} was written with other settings ({details}); resume with the same ones")
    if "data" in state and state["data"] != data:  # states before 2026-12-25 did not record it
        was = state["data"]
        details = ", ".join(f"{k}: {was.get(k)!r} -> {data.get(k)!r}" for k in _changed(was, data))
        raise CheckpointError(
            f"{path} was trained on other data ({details}); resume with the same --data, or train "
            "on this data from the start in another --ckpt-dir"
        )
    return state


def _changed(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    return sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
