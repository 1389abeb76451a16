"""Where a server listens and a client connects when nobody says otherwise: one constant each."""

from __future__ import annotations

import os
from pathlib import Path

from .keys import default_prefix

LOCAL_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"
LOCAL_HTTP_ADDRESS = "127.0.0.1:8000"
LOCAL_HTTP_URL = f"http://{LOCAL_HTTP_ADDRESS}"

# The name rise-serve gives its built-in demo model (started without --ckpt: the model trained
# on rise-sim demonstrations), and so the key prefix a client reaches it on by default.
DEMO_MODEL_NAME = "rise-demo"
# The official-size model with untrained weights (--untrained-demo, for load tests).
UNTRAINED_DEMO_NAME = "rise-demo-untrained"
DEMO_PREFIX = default_prefix(DEMO_MODEL_NAME)


def cache_root() -> Path:
    """Where exported bundles and preprocessed training frames are kept: $RISE_SERVE_CACHE, else
    $XDG_CACHE_HOME/rise-serve, else ~/.cache/rise-serve."""
    if os.environ.get("RISE_SERVE_CACHE"):
        return Path(os.environ["RISE_SERVE_CACHE"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "rise-serve"
