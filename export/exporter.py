"""Checkpoint -> verified bundle: encoder weights for torch, transformer and diffusion head as ONNX."""

from __future__ import annotations

import datetime
import shutil
import tempfile
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..client.options import option
from ..model.checkpoint import CheckpointError, build_policy, checkpoint_processing, read_sidecar, read_state_dict
from ..model.config import ProcessingConfig, processing_preset
from ..model.postprocess import ACTION_LAYOUT
from .bundle import (
    BUNDLE_FORMAT,
    BUNDLE_FORMAT_VERSION,
    DIFFUSION_FILES,
    ENCODER_FILE,
    TRANSFORMER_FILE,
    Bundle,
    load_bundle,
    model_id_for,
    sha256_file,
    write_manifest,
)
from .graphs import SamplerGraph, TransformerGraph, UnetStepGraph
from .parity import PARITY_TOLERANCE, parity_report

DESIGNS = tuple(DIFFUSION_FILES)


@dataclass(frozen=True)
class ExportSettings:
    """Everything that changes what rise-export writes (and so keys the export cache)."""

    opset: int = option("ONNX opset for the TorchScript exporter", 17)
    preset: str = option("normalisation preset: 'official' or 'legacy-2024' (pre-Feb-2025 checkpoints)", "official")
    steps: int = option("DDIM inference steps baked into the graph (the official setting is 20)", 20)
    design: str = option("'unrolled': all DDIM steps in one graph; 'step': one U-Net call per step", "unrolled")
    nheads: int | None = option("attention heads, when the checkpoint was not trained with the default 8", None)
    num_action: int | None = option("action horizon, when the checkpoint was not trained with the default 20", None)

    def __post_init__(self) -> None:
        if not 13 <= self.opset <= 20:
            raise ValueError(f"opset must be between 13 and 20, got {self.opset}")
        processing_preset(self.preset)
        if self.steps < 1:
            raise ValueError(f"steps must be positive, got {self.steps}")
        if self.design not in DESIGNS:
            raise ValueError(f"design must be one of {DESIGNS}, got {self.design!r}")

    @property
    def processing(self) -> ProcessingConfig:
        return processing_preset(self.preset)

    def model_overrides(self) -> dict[str, int]:
        overrides = {"num_inference_steps": self.steps}
        if self.nheads is not None:
            overrides["nheads"] = self.nheads
        if self.num_action is not None:
            overrides["num_action"] = self.num_action
        return overrides


class ExportError(RuntimeError):
    """The export did not produce a bundle that reproduces the eager model."""


class Progress:
    """A one-line-per-stage progress display (tqdm bar when interactive)."""

    def __init__(self, stages: int, enabled: bool):
        from tqdm import tqdm

        self.bar = tqdm(
            total=stages, disable=not enabled, unit="stage", bar_format="{desc:<34}{bar:20} {n}/{total} {elapsed}"
        )

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        self.bar.set_description_str(name)
        yield
        self.bar.update(1)

    def close(self) -> None:
        self.bar.set_description_str("done")
        self.bar.close()


def _export_onnx(
    module: torch.nn.Module,
    args: tuple,
    path: Path,
    inputs: list[str],
    outputs: list[str],
    dynamic: dict[str, dict[int, str]],
    opset: int,
) -> None:
    with warnings.catch_warnings():
        # The TorchScript exporter's deprecation notice and tracer warnings about Python-constant
        # loop bounds are expected here: the DDIM loop is meant to be unrolled.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module.eval(),
            args,
            str(path),
            dynamo=False,
            opset_version=opset,
            input_names=inputs,
            output_names=outputs,
            dynamic_axes=dynamic,
        )


def export_bundle(
    checkpoint: str | Path, out: str | Path, settings: ExportSettings | None = None, progress: bool = False
) -> Bundle:
    """Export `checkpoint` to the bundle directory `out` (replaced atomically) and verify it."""
    settings = settings or ExportSettings()
    checkpoint, out = Path(checkpoint), Path(out)
    if not checkpoint.is_file():
        raise CheckpointError(f"checkpoint {checkpoint} does not exist")
    bar = Progress(stages=5, enabled=progress)
    with bar.stage("loading checkpoint"):
        checkpoint_sha256 = sha256_file(checkpoint)
        sidecar = read_sidecar(checkpoint)
        trained = sidecar.model if sidecar is not None else {}
        processing = checkpoint_processing(checkpoint, settings.processing)
        policy = build_policy(read_state_dict(checkpoint), **{**trained, **settings.model_overrides()})
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        with torch.no_grad():
            with bar.stage("writing encoder weights"):
                encoder_state = {k: v.detach().clone() for k, v in policy.sparse_encoder.state_dict().items()}
                torch.save(encoder_state, work / ENCODER_FILE)
            config = policy.config
            batch, tokens, width = 2, 40, config.hidden_dim  # batch > 1 so nothing specialises on size 1
            with bar.stage("exporting transformer"):
                mask = torch.zeros(batch, tokens, dtype=torch.bool)
                mask[1, tokens // 2 :] = True
                _export_onnx(
                    TransformerGraph(policy),
                    (torch.randn(batch, tokens, width), torch.randn(batch, tokens, width), mask),
                    work / TRANSFORMER_FILE,
                    ["tokens", "pos", "padding_mask"],
                    ["readout"],
                    {
                        "tokens": {0: "batch", 1: "tokens"},
                        "pos": {0: "batch", 1: "tokens"},
                        "padding_mask": {0: "batch", 1: "tokens"},
                        "readout": {0: "batch"},
                    },
                    settings.opset,
                )
            with bar.stage(f"exporting diffusion ({settings.design})"):
                readout = torch.randn(batch, width)
                sample = torch.randn(batch, config.num_action, config.action_dim)
                diffusion_file = DIFFUSION_FILES[settings.design]
                if settings.design == "unrolled":
                    _export_onnx(
                        SamplerGraph(policy),
                        (readout, sample),
                        work / diffusion_file,
                        ["readout", "noise"],
                        ["actions"],
                        {"readout": {0: "batch"}, "noise": {0: "batch"}, "actions": {0: "batch"}},
                        settings.opset,
                    )
                else:
                    _export_onnx(
                        UnetStepGraph(policy),
                        (sample, torch.tensor([0]), readout),
                        work / diffusion_file,
                        ["sample", "timestep", "readout"],
                        ["eps"],
                        {"sample": {0: "batch"}, "readout": {0: "batch"}, "eps": {0: "batch"}},
                        settings.opset,
                    )
        with bar.stage("verifying parity"):
            files = {
                name: {"sha256": sha256_file(work / name), "bytes": (work / name).stat().st_size}
                for name in (ENCODER_FILE, TRANSFORMER_FILE, diffusion_file)
            }
            training = sidecar.info if sidecar is not None else {}
            manifest = _manifest(policy, settings, processing, training, checkpoint, checkpoint_sha256, files)
            write_manifest(work, manifest)
            report = parity_report(policy, load_bundle(work), processing)
            manifest["parity"] = report
            write_manifest(work, manifest)
            if report["max_abs_diff_normalized"] > PARITY_TOLERANCE:
                raise ExportError(
                    f"exported bundle departs from the eager model by {report['max_abs_diff_normalized']:.2e} "
                    f"(tolerance {PARITY_TOLERANCE:.0e}) in normalised actions; try another --opset or --diffusion"
                )
        if out.exists():
            shutil.rmtree(out)
        work.chmod(0o755)  # mkdtemp makes it private; a served model is often read by another user
        work.rename(out)
    finally:
        if work.exists():
            shutil.rmtree(work)
        bar.close()
    return load_bundle(out)


def _versions() -> dict[str, str]:
    import onnx
    import onnxruntime

    try:
        ours = metadata.version("rise-serve")
    except metadata.PackageNotFoundError:  # running from a source tree that was never installed
        ours = "unknown"
    return {
        "rise_serve": ours,
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "onnxruntime": onnxruntime.__version__,
        "numpy": np.__version__,
    }


def _manifest(
    policy,
    settings: ExportSettings,
    processing: ProcessingConfig,
    training: dict[str, Any],
    checkpoint: Path,
    checkpoint_sha256: str,
    files: dict[str, dict[str, Any]],
) -> dict[str, Any]:
    config = policy.config
    schedule = policy.action_decoder.schedule
    return {
        "format": BUNDLE_FORMAT,
        "format_version": BUNDLE_FORMAT_VERSION,
        "model_id": model_id_for({name: entry["sha256"] for name, entry in files.items()}),
        "model": {
            "config": config.to_dict(),
            "processing": processing.to_dict(),
            "preset": settings.preset if processing == settings.processing else "rise-config.json",
            "training": training,
            "horizon": config.num_action,
            "action_dim": config.action_dim,
            "action_layout": list(ACTION_LAYOUT),
            "action_frame": "camera",
        },
        "diffusion": {
            "design": settings.design,
            "scheduler": "DDIM",
            "beta_schedule": "squaredcos_cap_v2",
            "prediction_type": "epsilon",
            "num_train_timesteps": config.num_train_timesteps,
            "num_inference_steps": len(schedule),
            "timesteps": list(schedule.timesteps),
            "clip_sample": True,
            "set_alpha_to_one": True,
            "eta": 0.0,
        },
        "source": {"checkpoint": checkpoint.name, "checkpoint_sha256": checkpoint_sha256},
        "files": files,
        "export": {
            "exporter": "torchscript",
            "opset": settings.opset,
            "settings": asdict(settings),
            "versions": _versions(),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        },
    }
