"""Shared fixtures: the read-only reference data (model/reference_data.py) and the golden weights."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

from rise_serve.model.reference_data import ENV, describe, shared_dir


def pytest_sessionstart(session: pytest.Session) -> None:
    """Say where the reference data is before anything runs (also under -q)."""
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write_line(describe())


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
    found = shared_dir()
    if found is None:
        pytest.skip(f"reference data not found: set {ENV} to the shared/ folder")
    return found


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
def golden_server(golden_ckpt, golden_bundle, tmp_path_factory):
    """One rise-serve on the golden weights for every test file that needs a plain server
    (helpers.GOLDEN_SERVER_FLAGS); golden_bundle is in the session's export cache, so it
    starts without exporting."""
    from helpers import GOLDEN_SERVER_FLAGS, ServerProcess

    with ServerProcess(golden_ckpt, tmp_path_factory.mktemp("golden-server"), *GOLDEN_SERVER_FLAGS) as process:
        yield process


@pytest.fixture(scope="session")
def golden_policy(golden_state_dict):
    from rise_serve.model.checkpoint import build_policy

    return build_policy(dict(golden_state_dict))
