"""The model bundle: a directory with a manifest, the encoder weights and the ONNX graphs.

    model.rise/
      manifest.json      format version, configuration, hashes, versions, parity report
      encoder.pt         sparse encoder state_dict (plain tensors; torch.load(weights_only=True))
      torch.pt           every other weight of the policy, for the PyTorch (CUDA) pipeline; bundles
                         from before it existed lack it and serve through ONNX Runtime only
      transformer.onnx   tokens, pos, padding_mask -> readout
      diffusion.onnx     readout, noise -> normalised actions (all DDIM steps)   [design "unrolled"]
      unet.onnx          sample, timestep, readout -> eps (DDIM loop in the runtime) [design "step"]

Loading verifies the format version and every file's SHA-256 before anything is used.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..model.config import ProcessingConfig, RiseConfig

BUNDLE_FORMAT = "rise-bundle"
BUNDLE_FORMAT_VERSION = 1
# What rise-export writes inside a format: bump it when the graphs change but their inputs and
# outputs do not. The export cache keys on it, so cached bundles are exported again; a bundle
# directory of an older revision still loads (with a warning) and gives the same actions.
#   1: transformer and diffusion traced from torch
#   2: transformer and unrolled diffusion written directly (transformer_graph, sampler_graph)
#   3: the written graphs declare the lowest ONNX IR version their opset needs (8 for opset 17);
#      revision 2 declared the onnx library's newest (14 from onnx 1.23), which onnxruntime
#      older than the onnx library cannot read: cached bundles of it are exported again
GRAPH_REVISION = 3
MANIFEST = "manifest.json"
ENCODER_FILE = "encoder.pt"
TORCH_FILE = "torch.pt"
ENCODER_PREFIX = "sparse_encoder."  # the policy's keys that encoder.pt holds, without this prefix
TRANSFORMER_FILE = "transformer.onnx"
DIFFUSION_FILES = {"unrolled": "diffusion.onnx", "step": "unet.onnx"}


class BundleError(ValueError):
    """The bundle is missing, corrupt, from another format version, or not the expected model."""


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class Bundle:
    """A verified bundle on disk and what its manifest says."""

    root: Path
    manifest: dict[str, Any]

    @property
    def model_id(self) -> str:
        """Identifies the exact model: a hash over every file's hash."""
        return str(self.manifest["model_id"])

    @property
    def config(self) -> RiseConfig:
        return RiseConfig.from_dict(self.manifest["model"]["config"])

    @property
    def processing(self) -> ProcessingConfig:
        return ProcessingConfig.from_dict(self.manifest["model"]["processing"])

    @property
    def training(self) -> dict[str, Any]:
        """What the model was trained on (rise-config.json's info; empty for official checkpoints)."""
        return dict(self.manifest["model"].get("training") or {})

    @property
    def diffusion_design(self) -> str:
        return str(self.manifest["diffusion"]["design"])

    @property
    def graph_revision(self) -> int:
        """Which exporter graphs the bundle holds (bundles from before the field are revision 1)."""
        return int(self.manifest.get("export", {}).get("graph_revision", 1))

    @property
    def source_checkpoint_sha256(self) -> str:
        return str(self.manifest["source"]["checkpoint_sha256"])

    def path(self, name: str) -> Path:
        return self.root / name

    def file_sha256(self, name: str) -> str:
        """The manifest's hash of one of the bundle's files (checked when the bundle was loaded)."""
        return str(self.manifest["files"][name]["sha256"])


def model_id_for(file_hashes: dict[str, str]) -> str:
    joined = "".join(f"{name}:{digest}\n" for name, digest in sorted(file_hashes.items()))
    return hashlib.sha256(joined.encode()).hexdigest()


def write_manifest(root: Path, manifest: dict[str, Any]) -> None:
    (root / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def is_bundle(path: Path) -> bool:
    return path.is_dir() and (path / MANIFEST).is_file()


def load_bundle(root: str | Path, expect_checkpoint_sha256: str | None = None) -> Bundle:
    """Open and verify a bundle; raise BundleError saying what is wrong and what to do."""
    root = Path(root)
    manifest_path = root / MANIFEST
    if not manifest_path.is_file():
        raise BundleError(f"{root} is not a model bundle (no {MANIFEST}); create one with rise-export")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{manifest_path} is not valid JSON ({exc}); re-export the bundle") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{manifest_path} is not a {BUNDLE_FORMAT} manifest")
    version = manifest.get("format_version")
    if version != BUNDLE_FORMAT_VERSION:
        raise BundleError(
            f"{root} has bundle format version {version}, this rise-serve reads version {BUNDLE_FORMAT_VERSION}: "
            "re-export it from the checkpoint with this version's rise-export"
        )
    try:
        files: dict[str, dict[str, Any]] = manifest["files"]
        design = manifest["diffusion"]["design"]
        RiseConfig.from_dict(manifest["model"]["config"])
        ProcessingConfig.from_dict(manifest["model"]["processing"])
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"{manifest_path} is incomplete or invalid ({exc}); re-export the bundle") from exc
    required = {ENCODER_FILE, TRANSFORMER_FILE, DIFFUSION_FILES.get(design, f"<unknown design {design!r}>")}
    missing_entries = sorted(required - set(files))
    if missing_entries:
        raise BundleError(f"{manifest_path} lists no hash for {missing_entries}; re-export the bundle")
    for name, entry in sorted(files.items()):
        path = root / name
        if not path.is_file():
            raise BundleError(f"bundle file {path} is missing; the bundle is incomplete, re-export it")
        digest = sha256_file(path)
        if digest != entry.get("sha256"):
            raise BundleError(
                f"bundle file {path} is corrupt or was modified (sha256 {digest[:12]}..., manifest says "
                f"{str(entry.get('sha256'))[:12]}...); re-export the bundle"
            )
    hashes = {name: entry["sha256"] for name, entry in files.items()}
    if manifest.get("model_id") != model_id_for(hashes):
        raise BundleError(f"{manifest_path}: model_id does not match the file hashes; re-export the bundle")
    bundle = Bundle(root=root, manifest=manifest)
    if expect_checkpoint_sha256 is not None and bundle.source_checkpoint_sha256 != expect_checkpoint_sha256:
        raise BundleError(
            f"{root} was exported from checkpoint sha256 {bundle.source_checkpoint_sha256[:12]}..., not from the "
            f"given checkpoint ({expect_checkpoint_sha256[:12]}...); export this checkpoint instead"
        )
    return bundle
