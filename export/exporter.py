"""Checkpoint -> verified bundle: encoder weights for torch, transformer and diffusion head as ONNX."""

from __future__ import annotations

import datetime
import logging
import shutil
import sys
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from importlib import metadata
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import onnx
import torch
from tqdm import tqdm

from ..model.checkpoint import CheckpointError, build_policy, checkpoint_processing, read_sidecar, read_state_dict
from ..model.config import ProcessingConfig
from ..protocol.messages import ACTION_LAYOUT
from .bundle import (
    BUNDLE_FORMAT,
    BUNDLE_FORMAT_VERSION,
    DIFFUSION_FILES,
    ENCODER_FILE,
    ENCODER_PREFIX,
    GRAPH_REVISION,
    TORCH_FILE,
    TRANSFORMER_FILE,
    Bundle,
    load_bundle,
    model_id_for,
    sha256_file,
    write_manifest,
)
from .graphs import TransformerGraph, UnetStepGraph
from .parity import PARITY_TOLERANCE, parity_report
from .publish import check_destination, finished, publish, work_folder
from .sampler_graph import sampler_graph
from .settings import ExportSettings
from .transformer_graph import is_writable, transformer_graph

log = logging.getLogger(__name__)


class ExportError(RuntimeError):
    """The export did not produce a bundle that reproduces the eager model."""


class Progress:
    """Export stages: a tqdm bar on a terminal; anywhere else (a log file, systemd, docker) one log line each.

    A bar redrawn with carriage returns turns a log into one long line of repeats.
    """

    def __init__(self, stages: int, enabled: bool, stream: TextIO | None = None):
        stream = stream or sys.stderr
        self.total, self.done = stages, 0
        self.logged = enabled and not stream.isatty()
        self.started = time.monotonic()
        self.bar = tqdm(
            total=stages,
            disable=not enabled or self.logged,
            file=stream,
            unit="stage",
            bar_format="{desc:<34}{bar:20} {n}/{total} {elapsed}",
        )

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        self.bar.set_description_str(name)
        if self.logged:
            log.info("export %d/%d: %s (%.0f s so far)", self.done + 1, self.total, name, self.elapsed())
        yield
        self.done += 1
        self.bar.update(1)

    def elapsed(self) -> float:
        return time.monotonic() - self.started

    def close(self) -> None:
        finished = self.done == self.total
        if self.logged and finished:
            log.info("export finished in %.0f s", self.elapsed())
        self.bar.set_description_str("done" if finished else "failed")
        self.bar.close()  # ends the bar's line, so that an error printed next starts on its own

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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


def _export_transformer(policy, path: Path, opset: int) -> None:
    """Trace the transformer (for configurations the graph writer does not cover)."""
    batch, tokens, width = 2, 40, policy.config.hidden_dim  # batch > 1 so nothing specialises on size 1
    mask = torch.zeros(batch, tokens, dtype=torch.bool)
    mask[1, tokens // 2 :] = True
    _export_onnx(
        TransformerGraph(policy),
        (torch.randn(batch, tokens, width), torch.randn(batch, tokens, width), mask),
        path,
        ["tokens", "pos", "padding_mask"],
        ["readout"],
        {
            "tokens": {0: "batch", 1: "tokens"},
            "pos": {0: "batch", 1: "tokens"},
            "padding_mask": {0: "batch", 1: "tokens"},
            "readout": {0: "batch"},
        },
        opset,
    )


def export_bundle(
    checkpoint: str | Path, out: str | Path, settings: ExportSettings | None = None, progress: bool = False
) -> Bundle:
    """Export `checkpoint` to the bundle directory `out` and verify it.

    `out` may be new, an empty folder or an earlier bundle, which stays intact until the new one
    is complete and then is swapped for it (export/publish.py); anything else is refused at once.
    """
    settings = settings or ExportSettings()
    checkpoint, out = Path(checkpoint), Path(out)
    if not checkpoint.is_file():
        raise CheckpointError(f"checkpoint {checkpoint} does not exist")
    check_destination(out)  # before the slow part: refuse a folder that is not ours to replace
    with Progress(stages=5, enabled=progress) as bar:
        with bar.stage("loading checkpoint"):
            checkpoint_sha256 = sha256_file(checkpoint)
            sidecar = read_sidecar(checkpoint)
            trained = sidecar.model if sidecar is not None else {}
            processing = checkpoint_processing(checkpoint, settings.processing)
            policy = build_policy(read_state_dict(checkpoint), **{**trained, **settings.model_overrides()})
        work = work_folder(out)
        try:
            with torch.no_grad():
                with bar.stage("writing encoder weights"):
                    encoder_state = {k: v.detach().clone() for k, v in policy.sparse_encoder.state_dict().items()}
                    torch.save(encoder_state, work / ENCODER_FILE)
                    state = policy.state_dict().items()
                    rest = {k: v.detach().clone() for k, v in state if not k.startswith(ENCODER_PREFIX)}
                    torch.save(rest, work / TORCH_FILE)
                config = policy.config
                with bar.stage("exporting transformer"):
                    if is_writable(policy.transformer):
                        graph = transformer_graph(policy.transformer, policy.readout_embed.weight, settings.opset)
                        onnx.save(graph, work / TRANSFORMER_FILE)
                    else:
                        _export_transformer(policy, work / TRANSFORMER_FILE, settings.opset)
                with bar.stage(f"exporting diffusion ({settings.design})"):
                    diffusion_file = DIFFUSION_FILES[settings.design]
                    if settings.design == "unrolled":
                        decoder = policy.action_decoder
                        graph = sampler_graph(decoder.model, decoder.schedule, config.num_action, settings.opset)
                        onnx.save(graph, work / diffusion_file)
                    else:
                        batch = 2  # > 1 so that the trace specialises nothing on size 1
                        sample = torch.randn(batch, config.num_action, config.action_dim)
                        _export_onnx(
                            UnetStepGraph(policy),
                            (sample, torch.tensor([0]), torch.randn(batch, config.hidden_dim)),
                            work / diffusion_file,
                            ["sample", "timestep", "readout"],
                            ["eps"],
                            {"sample": {0: "batch"}, "readout": {0: "batch"}, "eps": {0: "batch"}},
                            settings.opset,
                        )
            with bar.stage("verifying parity"):
                files = {
                    name: {"sha256": sha256_file(work / name), "bytes": (work / name).stat().st_size}
                    for name in (ENCODER_FILE, TORCH_FILE, TRANSFORMER_FILE, diffusion_file)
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
            publish(work, out)
        finally:
            if work.exists():
                shutil.rmtree(work)
            finished(work)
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
            "exporter": "rise-serve graph writer"
            + ("" if settings.design == "unrolled" else " + torchscript (U-Net step)"),
            "graph_revision": GRAPH_REVISION,
            "opset": settings.opset,
            "settings": asdict(settings),
            "versions": _versions(),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        },
    }
