"""Raw checkpoint -> cached bundle, so only the first start from a checkpoint pays for the export.

Entries are written like any bundle (export/publish.py): beside their place, then moved in, so
a start that dies mid-export leaves no half-written entry for the next start to trust.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict
from pathlib import Path

from ..model.checkpoint import sidecar_path
from ..protocol.defaults import cache_root
from .bundle import BUNDLE_FORMAT_VERSION, GRAPH_REVISION, Bundle, BundleError, is_bundle, load_bundle, sha256_file
from .settings import ExportSettings

log = logging.getLogger(__name__)


def cache_key(checkpoint_sha256: str, settings: ExportSettings, sidecar_sha256: str | None = None) -> str:
    """The checkpoint's content hash plus everything that changes the export (its rise-config.json too)."""
    described = json.dumps(
        {
            "format": BUNDLE_FORMAT_VERSION,
            "graphs": GRAPH_REVISION,
            **asdict(settings),
            **({"sidecar": sidecar_sha256} if sidecar_sha256 else {}),
        },
        sort_keys=True,
    )
    return f"{checkpoint_sha256[:16]}-{hashlib.sha256(described.encode()).hexdigest()[:12]}"


def resolve_bundle(
    path: str | Path, settings: ExportSettings | None = None, progress: bool = False, cache: Path | None = None
) -> Bundle:
    """A bundle directory is verified and used as is; a checkpoint is exported once and cached."""
    path = Path(path)
    if is_bundle(path):
        return load_bundle(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is neither a checkpoint file nor a bundle directory")
    settings = settings or ExportSettings()
    checkpoint_sha256 = sha256_file(path)
    sidecar = sidecar_path(path)
    sidecar_sha256 = sha256_file(sidecar) if sidecar.is_file() else None
    target = (cache or cache_root()) / cache_key(checkpoint_sha256, settings, sidecar_sha256)
    if is_bundle(target):
        try:
            bundle = load_bundle(target, expect_checkpoint_sha256=checkpoint_sha256)
            log.info("using cached bundle %s for %s", target, path.name)
            return bundle
        except BundleError as exc:
            log.warning("cached bundle unusable (%s); exporting again", exc)
    log.info(
        "exporting %s to %s: the first start from this checkpoint exports it to ONNX and checks parity "
        "(about a minute on a CPU); later starts load the cached bundle",
        path.name,
        target,
    )
    from .exporter import export_bundle  # torch and the exporter only when there is something to export

    return export_bundle(path, target, settings, progress=progress)
