"""Choosing the preprocessing: registry, config field, CLI flags, and serving without open3d."""

from __future__ import annotations

import subprocess
import sys

import pytest

from rise_serve.export import infer_cli
from rise_serve.export.runtime import RuntimeOptions
from rise_serve.model.preprocess import DEFAULT_PREPROCESS, PREPROCESSORS, make_preprocessor
from rise_serve.server import cli as serve_cli


def test_registry_names_and_default():
    assert DEFAULT_PREPROCESS == "exact"
    assert {"exact", "open3d", "fast"} <= set(PREPROCESSORS)
    assert make_preprocessor("exact").name == "exact"
    with pytest.raises(ValueError, match=r"choose one of \['exact', 'fast', 'open3d', 'workspace'\]"):
        make_preprocessor("sorted")


def test_runtime_options_validate_the_name():
    assert RuntimeOptions().preprocess == "exact"
    with pytest.raises(ValueError, match="unknown preprocess 'gpu'"):
        RuntimeOptions(preprocess="gpu")


def test_flags_reach_the_runtime_options():
    args = serve_cli.build_parser().parse_args(["--preprocess", "fast"])
    assert serve_cli.config_from_args(args).runtime.preprocess == "fast"
    assert serve_cli.build_parser().parse_args([]).preprocess == "exact"
    infer = infer_cli.build_parser()
    assert (
        infer.parse_args(["--ckpt", "m", "--frames", "f", "--out", "o", "--preprocess", "open3d"]).preprocess
        == "open3d"
    )
    with pytest.raises(SystemExit):
        infer.parse_args(["--ckpt", "m", "--frames", "f", "--out", "o", "--preprocess", "sorted"])


SERVE_WITHOUT_OPEN3D = """
import sys
sys.modules["open3d"] = None  # any `import open3d` now raises ImportError
import numpy as np
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.preprocess import make_preprocessor
import rise_serve.server.app, rise_serve.export.runtime  # the serving stack imports without it
frame = RecordedFrames(sys.argv[1]).frame(0)
for name in ("exact", "fast"):
    assert len(make_preprocessor(name).frame(frame, ProcessingConfig())) > 5000
try:
    make_preprocessor("open3d")
except RuntimeError as exc:
    print("open3d:", exc)
"""


def test_serving_needs_no_open3d(frames_dir):
    out = subprocess.run(
        [sys.executable, "-c", SERVE_WITHOUT_OPEN3D, str(frames_dir)], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert "open3d: --preprocess open3d needs open3d" in out.stdout and "--preprocess exact" in out.stdout
