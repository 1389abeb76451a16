"""Where a server listens and a client connects when nobody says otherwise: one constant each."""

from __future__ import annotations

from .keys import default_prefix

LOCAL_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"
LOCAL_HTTP_ADDRESS = "127.0.0.1:8000"
LOCAL_HTTP_URL = f"http://{LOCAL_HTTP_ADDRESS}"

# The name rise-serve gives its built-in demo model (started without --ckpt), and so the key
# prefix a client reaches it on by default.
DEMO_MODEL_NAME = "rise-demo-untrained"
DEMO_PREFIX = default_prefix(DEMO_MODEL_NAME)
