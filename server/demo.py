"""The built-in models `rise-serve` serves without --ckpt.

- The trained demo (the default): a small RISE trained by `rise-train` on `rise-sim`
  demonstrations of the simulated pick task; it ships next to this file with its
  rise-config.json (architecture, normalisation, what it was trained on).
- The untrained official-size model (`--untrained-demo`): the published architecture with
  deterministic random weights, for load tests at full size. Its actions are meaningless;
  metadata and logs say so.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

from ..export.cache import require_writable
from ..model.checkpoint import save_checkpoint
from ..model.policy import RISE
from ..protocol.defaults import DEMO_MODEL_NAME, UNTRAINED_DEMO_NAME

DEMO_SEED = 20261213
TRAINED_DEMO_CHECKPOINT = Path(__file__).with_name("demo_model") / f"{DEMO_MODEL_NAME}.ckpt"


def trained_demo_checkpoint() -> Path:
    if not TRAINED_DEMO_CHECKPOINT.is_file():
        raise FileNotFoundError(
            f"the built-in trained demo model is missing ({TRAINED_DEMO_CHECKPOINT}); reinstall rise-serve, "
            "pass --ckpt, or --untrained-demo for the untrained model"
        )
    return TRAINED_DEMO_CHECKPOINT


def demo_checkpoint(folder: Path) -> Path:
    """Write the demo weights once (the same bytes on every machine with this torch version)."""
    path = folder / f"{UNTRAINED_DEMO_NAME}.ckpt"
    if not path.exists():
        require_writable(folder, "the untrained demo model's weights")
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
