"""ONNX Runtime's own usage telemetry is off in the commands that run it, unless the user says otherwise.

ONNX Runtime's Linux wheels (1.32 here) send 1DS telemetry (process, session, model and error
events) and keep a device id in ~/.cache/Microsoft; ORT_DISABLE_TELEMETRY=1, set before it
starts, turns that off. The device id file is what can be seen without a network.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

DEVICE_ID = (".cache", "Microsoft", "DeveloperTools", ".onnxruntime", "deviceid")


def rise_infer(home, golden_bundle, frames_dir, out, **env) -> subprocess.CompletedProcess:
    environment = {k: v for k, v in os.environ.items() if k not in ("XDG_CACHE_HOME", "ORT_DISABLE_TELEMETRY")}
    environment.update(HOME=str(home), **env)
    args = ["--ckpt", str(golden_bundle.root), "--frames", str(frames_dir), "--index", "0", "--seed", "0"]
    return subprocess.run(
        [sys.executable, "-m", "rise_serve.export.infer_cli", *args, "--out", str(out)],
        env=environment,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.parametrize("choice, device_id_written", [(None, False), ("0", True)])
def test_rise_infer_keeps_onnx_runtime_quiet_unless_told(
    choice, device_id_written, golden_bundle, frames_dir, tmp_path
):
    home = tmp_path / "home"
    home.mkdir()
    extra = {} if choice is None else {"ORT_DISABLE_TELEMETRY": choice}
    result = rise_infer(home, golden_bundle, frames_dir, tmp_path / "chunk.npz", **extra)
    assert result.returncode == 0, result.stderr
    assert home.joinpath(*DEVICE_ID).exists() is device_id_written
