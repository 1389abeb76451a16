"""rise-export: turn an official RISE checkpoint into a verified serving bundle."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..protocol.arguments import add_options, build_config
from ..protocol.command_line import EXIT_USAGE, configure_logging, onnxruntime_telemetry_off
from .bundle import BundleError
from .settings import ExportSettings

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
    p.add_argument(
        "--out",
        required=True,
        type=Path,
        help="bundle directory to write, e.g. model.rise: a new or empty folder, or an earlier bundle (replaced once "
        "the new one is complete)",
    )
    add_options(p, ExportSettings)
    p.add_argument("--quiet", action="store_true", help="no progress display")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging("WARNING" if args.quiet else "INFO")  # progress lines when stderr is not a terminal
    onnxruntime_telemetry_off()
    start = time.perf_counter()
    try:
        settings = build_config(ExportSettings, args)
    except ValueError as exc:
        return _fail(exc)
    # torch and the exporter only once the arguments are valid
    from ..model.checkpoint import CheckpointError
    from .exporter import ExportError, export_bundle
    from .parity import PARITY_TOLERANCE

    try:
        bundle = export_bundle(args.ckpt, args.out, settings, progress=not args.quiet)
    except (CheckpointError, BundleError, ExportError, ValueError, OSError) as exc:  # OSError: files, disk
        return _fail(exc)
    parity = bundle.manifest["parity"]["max_abs_diff_normalized"]
    print(
        f"wrote {bundle.root} in {time.perf_counter() - start:.1f} s: model_id {bundle.model_id[:16]}, "
        f"parity max |diff| {parity:.2e} (tolerance {PARITY_TOLERANCE:.0e})"
    )
    return 0


def _fail(exc: Exception) -> int:
    print(f"rise-export: error: {exc}", file=sys.stderr)
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
