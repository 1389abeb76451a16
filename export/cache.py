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
from .bundle import (
    BUNDLE_FORMAT_VERSION,
    GRAPH_REVISION,
    MANIFEST,
    Bundle,
    BundleError,
    is_bundle,
    load_bundle,
    sha256_file,
)
from .ort_cache import check_writable, mark_used
from .settings import ExportSettings

log = logging.getLogger(__name__)
CACHE_WARN_BYTES = 5 << 30  # about 15 bundles of the official size


class CacheNotWritable(ValueError):
    """The cache folder a first start must write into cannot be written (a user can fix it)."""


def require_writable(folder: Path, what: str) -> None:
    """CacheNotWritable, saying what to do, unless `folder` can be made and written (a container
    user without a home folder, a read-only volume: found before the slow part, in one line)."""
    try:
        check_writable(folder)
    except OSError as exc:
        raise CacheNotWritable(
            f"cannot write the cache folder {folder} for {what} ({exc.strerror or exc}): set RISE_SERVE_CACHE to a "
            "folder this user can write, or export once where you can (rise-export --ckpt CKPT --out DIR) and "
            "pass the bundle DIR as --ckpt"
        ) from exc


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
            mark_used(target / MANIFEST)  # for report_cache_size's "longest unused"
            return bundle
        except BundleError as exc:
            log.warning("cached bundle unusable (%s); exporting again", exc)
    require_writable(target.parent, f"the export of {path.name}")
    log.info(
        "exporting %s to %s: the first start from this checkpoint exports it to ONNX and checks parity "
        "(about a minute on a CPU); later starts load the cached bundle",
        path.name,
        target,
    )
    from .exporter import export_bundle  # torch and the exporter only when there is something to export

    bundle = export_bundle(path, target, settings, progress=progress)
    report_cache_size(target.parent, bundle.root)
    return bundle


def report_cache_size(root: Path, new: Path, warn_bytes: int = CACHE_WARN_BYTES) -> None:
    """Warn when the other cached bundles add up to more than `warn_bytes`. Nothing is deleted:
    a bundle in the cache may be what a server is pointed at."""
    others = [p for p in root.iterdir() if p != new and is_bundle(p)]
    total = sum(f.stat().st_size for p in others for f in p.iterdir() if f.is_file())
    if total <= warn_bytes:
        return
    oldest = sorted(others, key=lambda p: (p / MANIFEST).stat().st_mtime)[:3]
    log.warning(
        "the export cache %s holds %d other bundles (%.1f GB), one per checkpoint exported; nothing is deleted "
        "by itself: remove the folders of checkpoints you no longer serve (the longest unused: %s)",
        root,
        len(others),
        total / 1e9,
        ", ".join(p.name for p in oldest),
    )
