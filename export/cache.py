"""Raw checkpoint -> cached bundle, so only the first start from a checkpoint pays for the export."""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import asdict
from pathlib import Path

from ..model.checkpoint import sidecar_path
from .bundle import BUNDLE_FORMAT_VERSION, Bundle, BundleError, is_bundle, load_bundle, sha256_file
from .exporter import ExportSettings, export_bundle

log = logging.getLogger(__name__)


def cache_root() -> Path:
    """$RISE_SERVE_CACHE, else $XDG_CACHE_HOME/rise-serve, else ~/.cache/rise-serve."""
    if os.environ.get("RISE_SERVE_CACHE"):
        return Path(os.environ["RISE_SERVE_CACHE"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "rise-serve"


def cache_key(checkpoint_sha256: str, settings: ExportSettings, sidecar_sha256: str | None = None) -> str:
    """The checkpoint's content hash plus everything that changes the export (its rise-config.json too)."""
    described = json.dumps(
        {
            "format": BUNDLE_FORMAT_VERSION,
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
    log.info("exporting %s to %s (first start from this checkpoint)", path.name, target)
    return export_bundle(path, target, settings, progress=progress)
