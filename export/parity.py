"""Export-time check: the bundle and the eager model agree on synthetic scenes with the same noise."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ..model.config import ProcessingConfig
from ..model.inference import EagerPipeline, noise_from_seed, prepare_checked
from ..model.policy import RISE

if TYPE_CHECKING:
    from .bundle import Bundle

PARITY_TOLERANCE = 1e-4  # normalised action units; 10x the official code's own 1-vs-2-thread noise


def synthetic_scene(seed: int) -> np.ndarray:
    """A tabletop-like [N, 6] point array (camera frame): a tilted plane plus a few boxes."""
    rng = np.random.default_rng(seed)
    n_plane, n_obj = 12000, 3000
    xy = rng.uniform(-0.45, 0.45, (n_plane, 2))
    z = 0.55 + 0.25 * xy[:, 1] + 0.003 * rng.standard_normal(n_plane)
    plane = np.column_stack([xy, z])
    boxes = []
    for _ in range(int(rng.integers(1, 4))):
        centre = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 0.45])
        boxes.append(centre + rng.uniform(-0.06, 0.06, (n_obj, 3)))
    xyz = np.concatenate([plane, *boxes])
    rgb = rng.uniform(0, 1, (len(xyz), 3))
    return np.concatenate([xyz, rgb], axis=1).astype(np.float32)


def parity_report(
    policy: RISE, bundle: Bundle, processing: ProcessingConfig, seeds: tuple[int, ...] = (0, 1, 2)
) -> dict[str, Any]:
    """Max |bundle - eager| over single and batched runs of several scenes."""
    from .runtime import OnnxPipeline

    eager = EagerPipeline(policy, processing)
    exported = OnnxPipeline(bundle)
    config = policy.config
    clouds = [prepare_checked(synthetic_scene(s), processing) for s in seeds]
    noise = np.stack([noise_from_seed(100 + s, config.num_action, config.action_dim) for s in seeds])
    worst, cases = 0.0, []
    runs = [("batch", list(range(len(seeds))))] + [(f"single-{s}", [i]) for i, s in enumerate(seeds)]
    for name, rows in runs:
        a = eager.run([clouds[i] for i in rows], noise[rows]).chunks
        b = exported.run([clouds[i] for i in rows], noise[rows]).chunks
        diff = max(float(np.abs(x.actions_normalized - y.actions_normalized).max()) for x, y in zip(a, b, strict=True))
        worst = max(worst, diff)
        cases.append({"case": name, "tokens": [x.num_tokens for x in a], "max_abs_diff": diff})
    return {"max_abs_diff_normalized": worst, "tolerance": PARITY_TOLERANCE, "cases": cases}
