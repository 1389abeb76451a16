"""rise-export: turn an official RISE checkpoint into a verified serving bundle."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..model.checkpoint import CheckpointError
from .bundle import BundleError
from .exporter import DESIGNS, ExportError, ExportSettings, export_bundle

DESCRIPTION = """\
Export a RISE checkpoint to a model bundle: the sparse encoder's weights for PyTorch, the
transformer and the diffusion head as ONNX, and a manifest with the configuration, hashes and
a parity report. The export runs the bundle against the eager model on synthetic scenes with
the same noise and fails if the normalised actions differ by more than 1e-4.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rise-export", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--ckpt", required=True, type=Path, help="official RISE checkpoint (a bare state_dict)")
    p.add_argument("--out", required=True, type=Path, help="bundle directory to write, e.g. model.rise")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    p.add_argument(
        "--legacy-ranges",
        action="store_true",
        help="normalisation ranges of checkpoints trained before Feb 2025 (+-0.35 m, z 0-0.7 m)",
    )
    p.add_argument("--steps", type=int, default=20, help="DDIM inference steps (official: 20)")
    p.add_argument(
        "--diffusion",
        choices=DESIGNS,
        default="unrolled",
        help="'unrolled': all DDIM steps in one graph (default, faster); 'step': U-Net per step",
    )
    p.add_argument("--nheads", type=int, help="attention heads, if not the default 8")
    p.add_argument("--num-action", type=int, help="action horizon, if not the default 20")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    start = time.perf_counter()
    try:
        settings = ExportSettings(
            opset=args.opset,
            preset="legacy-2024" if args.legacy_ranges else "official",
            steps=args.steps,
            design=args.diffusion,
            nheads=args.nheads,
            num_action=args.num_action,
        )
        bundle = export_bundle(args.ckpt, args.out, settings, progress=not args.quiet)
    except (CheckpointError, BundleError, ExportError, ValueError, FileNotFoundError) as exc:
        print(f"rise-export: error: {exc}", file=sys.stderr)
        return 2
    parity = bundle.manifest["parity"]["max_abs_diff_normalized"]
    print(
        f"wrote {bundle.root} in {time.perf_counter() - start:.1f} s: model_id {bundle.model_id[:16]}, "
        f"parity max |diff| {parity:.2e} (tolerance 1e-4)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
