"""How far a trained policy's chunks are from the demonstrations', on recorded frames (no robot).

For every `--every`-th sample of a dataset in the official layout (usually demonstrations the
model did not train on, started as closed-loop episodes start: `rise-sim record --out sim-val
--seed 500000 --demos 10 --start-spread-m 0 --start-turn-deg 0`), the policy (eager, eval
mode, fixed noise) predicts a chunk; its translations and rotations are compared with the
recorded future TCP poses in the camera frame. The baseline is the dataset's mean action: a
model whose error is not well below it has not learnt to read the scene. A closed-loop grasp
needs the first actions within ~1.5 cm and the fingers within 15 degrees of the block's faces
(the simulated grasp tolerances); the last line is the turn each demonstration's first frame
asks for, which only the block's yaw can tell.

    python bench/offline_actions.py --ckpt runs/demo/policy_last.ckpt --data sim-val
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from rise_serve.model.batching import collate
from rise_serve.model.checkpoint import checkpoint_processing, load_policy
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.postprocess import unnormalize_actions
from rise_serve.model.train.augment import AugmentConfig
from rise_serve.model.train.dataset import DemoDataset
from rise_serve.model.train.samples import make_sample
from rise_serve.model.train.trainer import frames_cache_dir
from rise_serve.protocol.rotation import rot6d_to_matrix, rotation_angle

STEPS = (0, 4, 9, 19)  # chunk elements reported: the next action, 0.5 s, 1 s and 2 s ahead


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", type=Path, required=True, help="checkpoint (with its rise-config.json)")
    parser.add_argument("--data", type=Path, required=True, help="dataset root in the official layout")
    parser.add_argument("--every", type=int, default=3, help="use every N-th sample (default 3)")
    parser.add_argument("--batch", type=int, default=32, help="samples per forward pass")
    args = parser.parse_args()

    processing = checkpoint_processing(args.ckpt, ProcessingConfig())
    policy = load_policy(args.ckpt).eval()
    data = DemoDataset(args.data, processing, num_action=policy.config.num_action, cache_dir=frames_cache_dir())
    plain = AugmentConfig(spatial=False, jitter=False)

    def predict(indices: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Predicted and recorded chunks (metres, rot6d, width) for these samples, fixed noise."""
        predicted, recorded = [], []
        for start in range(0, len(indices), args.batch):
            chosen = indices[start : start + args.batch]
            samples = [make_sample(data, i, plain, np.random.default_rng(0)) for i in chosen]
            clouds = [cloud for cloud, _ in samples]
            noise = torch.randn(
                len(clouds),
                policy.config.num_action,
                policy.config.action_dim,
                generator=torch.Generator().manual_seed(0),
            )
            with torch.no_grad():
                out = policy(collate(clouds), len(clouds), noise, [c.coords for c in clouds]).numpy()
            predicted.append(unnormalize_actions(out, processing))
            recorded.append(unnormalize_actions(np.stack([actions for _, actions in samples]), processing))
        return np.concatenate(predicted), np.concatenate(recorded)

    pred, true = predict(list(range(0, len(data), args.every)))
    mean = true[:, :, :3].mean(axis=0)
    print(f"{args.ckpt} on {args.data}: {len(pred)} samples (every {args.every}th)")
    print("chunk step | error median | p90     | mean-action baseline median | rotation error median | p90")
    for t in STEPS:
        error = np.linalg.norm(pred[:, t, :3] - true[:, t, :3], axis=1) * 100
        baseline = np.linalg.norm(mean[t] - true[:, t, :3], axis=1) * 100
        p90 = np.percentile(error, 90)
        # The grasp needs the fingers within ~15 degrees of the block's faces (TaskConfig.grasp_yaw_deg).
        turn = np.degrees(rotation_angle(rot6d_to_matrix(pred[:, t, 3:9]), rot6d_to_matrix(true[:, t, 3:9])))
        print(
            f"{t:10d} | {np.median(error):9.2f} cm | {p90:5.2f} cm | {np.median(baseline):6.2f} cm"
            f" | {np.median(turn):6.1f} deg | {np.percentile(turn, 90):5.1f} deg"
        )
    width = np.abs(pred[:, :, 9] - true[:, :, 9]).mean() * 100
    print(f"gripper width error, mean over the chunk: {width:.2f} cm")
    # Each demonstration's first frame: the gripper has not turned yet, so the chunk's turn must
    # come from the block's yaw alone (a policy that copies the gripper's turn fails here).
    first_pred, first_true = predict([i for i, (_, frame) in enumerate(data.samples) if frame == 0])
    miss = np.degrees(rotation_angle(rot6d_to_matrix(first_pred[:, -1, 3:9]), rot6d_to_matrix(first_true[:, -1, 3:9])))
    print(
        f"first frames ({len(miss)}): rotation error at the chunk's end median {np.median(miss):.1f} deg, "
        f"max {miss.max():.1f} deg"
    )


if __name__ == "__main__":
    main()
