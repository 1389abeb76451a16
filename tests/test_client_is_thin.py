"""The robot-side client imports without torch, onnxruntime or open3d; the model without the client."""

from __future__ import annotations

import subprocess
import sys

CHECK = """
import importlib, pkgutil, sys
import rise_serve.client as client
for info in pkgutil.walk_packages(client.__path__, "rise_serve.client."):
    importlib.import_module(info.name)
heavy = sorted(m for m in ("torch", "onnxruntime", "open3d", "onnx") if m in sys.modules)
print("loaded:", len([m for m in sys.modules if m.startswith("rise_serve.client")]))
print("heavy:", heavy)
"""


def test_client_imports_without_heavy_dependencies():
    result = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "heavy: []" in result.stdout, result.stdout
    assert int(result.stdout.split("loaded:")[1].split()[0]) >= 3


def test_model_imports_without_the_client():
    check = "import sys, rise_serve.model.policy; print(sorted(m for m in sys.modules if 'rise_serve.client' in m))"
    result = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]", result.stdout


def test_kernel_transports_load_their_network_library_only_when_made():
    # rise-view and other tools import the kernel's transports; a tool that never opens one pays nothing
    check = (
        "import sys, rise_serve.protocol.transport as t; "
        "print(sorted(m for m in ('httpx', 'zenoh') if m in sys.modules)); "
        "t.HttpTransport('http://127.0.0.1:9').close(); "
        "print(sorted(m for m in ('httpx', 'zenoh') if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["[]", "['httpx']"], result.stdout
