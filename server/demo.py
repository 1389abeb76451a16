"""The built-in demo model: the official architecture with deterministic, untrained weights.

It lets `rise-serve` start without a checkpoint (README quickstart, smoke tests). Its actions
are meaningless; metadata and logs say so.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

from ..model.checkpoint import save_checkpoint
from ..model.policy import RISE
from ..protocol.defaults import DEMO_MODEL_NAME

DEMO_SEED = 20261213


def demo_checkpoint(folder: Path) -> Path:
    """Write the demo weights once (the same bytes on every machine with this torch version)."""
    path = folder / f"{DEMO_MODEL_NAME}.ckpt"
    if not path.exists():
        folder.mkdir(parents=True, exist_ok=True)
        generator_state = torch.random.get_rng_state()
        try:
            torch.manual_seed(DEMO_SEED)
            model = RISE()
        finally:
            torch.random.set_rng_state(generator_state)
        # a private temporary name: two servers starting at once must not write into one file
        handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=folder)
        os.close(handle)
        save_checkpoint(model, tmp)
        Path(tmp).rename(path)
    return path
