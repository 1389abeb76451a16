"""The documented demo-model training recipe (README: sim record -> train -> serve -> demo).

The architecture is the `demo` size; the crop box is the part of the camera's view that the
task happens in (the official README: set WORKSPACE to your scene); everything else is the
official recipe except the schedule, shortened to fit a 2-core CPU shared with other work
(560 steps; the shipped model is exactly this run on 100 demonstrations).
"""

from __future__ import annotations

DEMO_TRAIN_ARGS: tuple[str, ...] = (
    "--size", "demo",
    "--workspace-min", "-0.35", "-0.15", "0.3",
    "--workspace-max", "0.35", "0.155", "1.0",
    "--batch-size", "32",
    "--epochs", "4",
    "--lr", "1e-3",
    "--warmup-steps", "50",
    "--save-epochs", "1",
    "--no-augment-spatial",
    "--seed", "0",
)  # fmt: skip
