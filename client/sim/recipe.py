"""The documented demo-model training recipe (README: sim record -> train -> serve -> demo).

The architecture is the `demo` size; the crop box is the part of the camera's view that the
task happens in and the action range the part of the camera frame its actions use (the
official README: set WORKSPACE and TRANS_MIN/MAX to your scene); everything else is the
official recipe except the schedule, shortened to fit about 20 minutes of a 2-core CPU, and
four diffusion noise draws per observation (the same loss with less variance; at eight the
U-Net's extra cost buys fewer steps in the same time, and steps were what the model lacked).
The shipped model is exactly this run on 200 demonstrations.
"""

from __future__ import annotations

DEMO_DEMONSTRATIONS = 200

DEMO_TRAIN_ARGS: tuple[str, ...] = (
    "--size", "demo",
    "--workspace-min", "-0.35", "-0.15", "0.3",
    "--workspace-max", "0.35", "0.155", "1.0",
    "--action-trans-min", "-0.25", "-0.10", "0.55",
    "--action-trans-max", "0.25", "0.20", "0.95",
    "--batch-size", "32",
    "--noise-samples", "4",
    "--epochs", "15",
    "--lr", "1e-3",
    "--warmup-steps", "50",
    "--save-epochs", "2",
    "--no-augment-spatial",
    "--seed", "0",
)  # fmt: skip
