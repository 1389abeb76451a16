"""Where the read-only reference data lives: the official model's outputs, MinkowskiEngine op
vectors, real RGB-D frames. Tests and benchmarks read it; it is never copied into the repository.

It is the first of: $RISE_SHARED_DIR, a `shared/` folder in the checkout, or a `shared/` folder
beside the checkout or beside one of its parent folders; a candidate counts when it holds `data/`.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "RISE_SHARED_DIR"
CHECKOUT = Path(__file__).resolve().parents[1]


def shared_dir(checkout: Path = CHECKOUT) -> Path | None:
    """The reference data folder, or None when there is none."""
    candidates = [os.environ.get(ENV), checkout / "shared", *(parent / "shared" for parent in checkout.parents)]
    for candidate in candidates:
        if candidate and (Path(candidate) / "data").is_dir():
            return Path(candidate)
    return None


def describe(checkout: Path = CHECKOUT) -> str:
    """One line for a log or a test report: where the data was found, or what to do."""
    found = shared_dir(checkout)
    if found is None:
        return f"reference data: not found (set ${ENV} to the shared/ folder); reference tests will skip"
    source = f"${ENV}" if os.environ.get(ENV) and Path(os.environ[ENV]) == found else "found beside the checkout"
    return f"reference data: {found} ({source})"
