"""The cache of ONNX Runtime's optimised graphs: written once, then loaded, with identical outputs."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

from rise_serve.export import ort_cache
from rise_serve.export.bundle import TRANSFORMER_FILE

CPU = ["CPUExecutionProvider"]


def options() -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return so


def feed(session: ort.InferenceSession) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    out = {}
    for spec in session.get_inputs():
        shape = [d if isinstance(d, int) else (1 if i == 0 else 7) for i, d in enumerate(spec.shape)]
        if spec.type == "tensor(bool)":
            out[spec.name] = np.zeros(shape, bool)
        else:
            out[spec.name] = rng.standard_normal(shape).astype(np.float32)
    return out


@pytest.fixture
def graph(golden_bundle):
    return golden_bundle.path(TRANSFORMER_FILE)


def test_the_optimised_graph_is_written_once_and_gives_the_same_outputs(graph, tmp_path):
    plain = ort.InferenceSession(str(graph), options(), providers=CPU)
    inputs = feed(plain)
    expected = plain.run(None, inputs)[0]
    first = ort_cache.session(graph, options(), CPU, tmp_path)
    (written,) = tmp_path.glob("*.onnx")
    stamp = written.stat().st_mtime_ns
    second = ort_cache.session(graph, options(), CPU, tmp_path)
    assert list(tmp_path.glob("*.onnx")) == [written] and written.stat().st_mtime_ns == stamp, "loaded, not rewritten"
    for session in (first, second):
        np.testing.assert_array_equal(session.run(None, inputs)[0], expected)


def test_a_damaged_entry_is_replaced(graph, tmp_path):
    ort_cache.session(graph, options(), CPU, tmp_path)
    (written,) = tmp_path.glob("*.onnx")
    written.write_bytes(b"not onnx")
    session = ort_cache.session(graph, options(), CPU, tmp_path)
    assert session.run(None, feed(session))[0].size > 0
    assert written.stat().st_size > 1000


def test_the_cache_can_be_bypassed(graph, tmp_path, monkeypatch):
    monkeypatch.setenv(ort_cache.ENV, "off")
    ort_cache.session(graph, options(), CPU, tmp_path)
    assert list(tmp_path.iterdir()) == []
