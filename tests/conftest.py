"""Shared fixtures: the read-only reference data in ../shared and the golden weights."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    """RISE_SHARED_DIR, else a `shared/` folder beside the checkout or one of its parents, else /work/shared
    (where the development and CI machines keep it, wherever the clone itself lives)."""
    candidates = [
        os.environ.get("RISE_SHARED_DIR"),
        REPO / "shared",
        *(parent / "shared" for parent in REPO.parents),
        "/work/shared",
    ]
    for candidate in candidates:
        if candidate and (Path(candidate) / "data").is_dir():
            return Path(candidate)
    pytest.skip("reference data not found: set RISE_SHARED_DIR to the shared/ folder")


@pytest.fixture(scope="session", autouse=True)
def isolated_export_cache(tmp_path_factory) -> Path:
    """Every test (and every process a test starts) exports into a private cache."""
    path = tmp_path_factory.mktemp("export-cache")
    os.environ["RISE_SERVE_CACHE"] = str(path)
    return path


@pytest.fixture(scope="session")
def golden_bundle(golden_ckpt, isolated_export_cache):
    """The golden checkpoint exported once with default settings, into the session's cache.

    Processes started by tests (rise-infer, rise-serve) find it there instead of exporting again.
    """
    from rise_serve.export.cache import resolve_bundle

    return resolve_bundle(golden_ckpt, cache=isolated_export_cache)


@pytest.fixture(scope="session")
def shared() -> Path:
    return shared_dir()


@pytest.fixture(scope="session")
def frames_dir(shared: Path) -> Path:
    return shared / "data" / "rgbd" / "anygrasp_tracking_1280x720"


@pytest.fixture(scope="session")
def golden(shared: Path):
    import numpy as np

    return dict(np.load(shared / "data" / "official-golden" / "anygrasp_tracking_1280x720_0.npz"))


@pytest.fixture(scope="session")
def golden_state_dict(shared: Path):
    """The deterministic official-layout weights that produced the golden outputs."""
    import json

    folder = shared / "data" / "official-golden"
    spec = importlib.util.spec_from_file_location("make_weights", folder / "make_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    entries = json.loads((folder / "keys_default.json").read_text())
    state_dict, _ = module.make_state_dict(entries)
    return state_dict


@pytest.fixture(scope="session")
def golden_ckpt(golden_state_dict, tmp_path_factory) -> Path:
    import torch

    path = tmp_path_factory.mktemp("ckpt") / "golden.ckpt"
    torch.save(golden_state_dict, path)
    return path


@pytest.fixture(scope="session")
def golden_policy(golden_state_dict):
    from rise_serve.model.checkpoint import build_policy

    return build_policy(dict(golden_state_dict))
