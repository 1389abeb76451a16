"""ONNX Runtime's own usage telemetry is off in the commands that run it, unless the user says otherwise.

ONNX Runtime's Linux wheels (1.32 here) send 1DS telemetry (process, session, model and error
events) and keep a device id in ~/.cache/Microsoft; ORT_DISABLE_TELEMETRY=1, set before it
starts, turns that off. What is checked everywhere: the variable's value at the moment ONNX Runtime
is first imported. The device id file is the effect that can be seen without a network, but ONNX
Runtime keeps it in memory when it recognises a CI machine (its library lists TF_BUILD,
GITHUB_ACTIONS, JENKINS_URL and more), so that check runs only where ONNX Runtime writes one.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

DEVICE_ID = (".cache", "Microsoft", "DeveloperTools", ".onnxruntime", "deviceid")

# Runs rise-infer as its console script would, after a finder that writes down the telemetry
# variable when `onnxruntime` is first imported (before its library can read it).
RUN_WITH_IMPORT_WATCH = """
import importlib.abc, os, runpy, sys
record = sys.argv.pop(1)
class Watch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "onnxruntime":
            with open(record, "w") as out:
                out.write(os.environ.get("ORT_DISABLE_TELEMETRY", "<unset>"))
            sys.meta_path.remove(self)
        return None
sys.meta_path.insert(0, Watch())
sys.argv[0] = "rise-infer"
runpy.run_module("rise_serve.export.infer_cli", run_name="__main__", alter_sys=True)
"""


def rise_infer(home: Path, golden_bundle, frames_dir, out: Path, record: Path | None = None, **env):
    environment = {k: v for k, v in os.environ.items() if k not in ("XDG_CACHE_HOME", "ORT_DISABLE_TELEMETRY")}
    environment.update(HOME=str(home), **env)
    args = ["--ckpt", str(golden_bundle.root), "--frames", str(frames_dir), "--index", "0", "--seed", "0"]
    args += ["--out", str(out)]
    if record is None:
        command = [sys.executable, "-m", "rise_serve.export.infer_cli", *args]
    else:
        command = [sys.executable, "-c", RUN_WITH_IMPORT_WATCH, str(record), *args]
    return subprocess.run(command, env=environment, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("choice, seen_by_onnxruntime", [(None, "1"), ("0", "0")])
def test_rise_infer_turns_telemetry_off_before_onnxruntime_starts(
    choice, seen_by_onnxruntime, golden_bundle, frames_dir, tmp_path
):
    home = tmp_path / "home"
    home.mkdir()
    record = tmp_path / "seen"
    extra = {} if choice is None else {"ORT_DISABLE_TELEMETRY": choice}
    result = rise_infer(home, golden_bundle, frames_dir, tmp_path / "chunk.npz", record=record, **extra)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "chunk.npz").exists(), "rise-infer ran to its end"
    assert record.read_text() == seen_by_onnxruntime


def test_no_device_id_is_written_by_default(golden_bundle, frames_dir, tmp_path):
    allowed_home, default_home = tmp_path / "allowed", tmp_path / "default"
    allowed_home.mkdir()
    default_home.mkdir()
    allowed = rise_infer(allowed_home, golden_bundle, frames_dir, tmp_path / "a.npz", ORT_DISABLE_TELEMETRY="0")
    assert allowed.returncode == 0, allowed.stderr
    if not allowed_home.joinpath(*DEVICE_ID).exists():
        pytest.skip("ONNX Runtime keeps no device id here even with telemetry allowed (a CI machine)")
    default = rise_infer(default_home, golden_bundle, frames_dir, tmp_path / "b.npz")
    assert default.returncode == 0, default.stderr
    assert not default_home.joinpath(*DEVICE_ID).exists()
