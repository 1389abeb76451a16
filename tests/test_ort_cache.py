"""The cache of ONNX Runtime's optimised graphs: written once, then loaded, with identical outputs."""

from __future__ import annotations

import os
import shutil
import time

import numpy as np
import onnxruntime as ort
import pytest

from rise_serve.export import ort_cache
from rise_serve.export.bundle import TRANSFORMER_FILE, sha256_file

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
    inode, size = written.stat().st_ino, written.stat().st_size  # a rewrite would move a new file in
    second = ort_cache.session(graph, options(), CPU, tmp_path)
    assert list(tmp_path.glob("*.onnx")) == [written], "loaded, not rewritten"
    assert (written.stat().st_ino, written.stat().st_size) == (inode, size)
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


def fake_entries(cache, stem: str, count: int, first_mtime: float) -> list:
    """`count` entries named like the cache's, each a minute newer than the one before."""
    entries = []
    for i in range(count):
        entry = cache / f"{stem}-{i:024x}.onnx"
        entry.write_bytes(b"x")
        os.utime(entry, (first_mtime + 60 * i, first_mtime + 60 * i))
        entries.append(entry)
    return entries


def test_each_graph_keeps_only_its_most_recently_used_entries(graph, tmp_path):
    now = time.time()
    old = fake_entries(tmp_path, graph.stem, ort_cache.KEEP_PER_GRAPH + 2, now - 86_400)
    others = fake_entries(tmp_path, "diffusion", 6, now - 86_400)  # another graph name: not this one's to drop
    dead = tmp_path / f"{graph.stem}-{0:024x}.123.partial"
    dead.write_bytes(b"x")
    os.utime(dead, (now - 7200, now - 7200))
    os.utime(old[0], (now - 60, now - 60))  # the oldest written, but used a minute ago
    ort_cache.session(graph, options(), CPU, tmp_path)  # writes a new entry, then prunes
    (new,) = set(tmp_path.glob(f"{graph.stem}-*.onnx")) - set(old)
    kept = set(tmp_path.glob(f"{graph.stem}-*.onnx"))
    assert kept == {new, old[0], *old[-(ort_cache.KEEP_PER_GRAPH - 2) :]}
    assert len(kept) == ort_cache.KEEP_PER_GRAPH
    assert all(e.exists() for e in others) and not dead.exists()


def test_using_an_entry_marks_it_used(graph, tmp_path):
    ort_cache.session(graph, options(), CPU, tmp_path)
    (written,) = tmp_path.glob("*.onnx")
    os.utime(written, (1_000_000, 1_000_000))
    ort_cache.session(graph, options(), CPU, tmp_path)
    assert written.stat().st_mtime > time.time() - 600


def test_a_graph_named_by_its_content_finds_its_entry_after_it_moves(graph, tmp_path):
    # rise-export checks parity in a work folder and then moves the bundle into place: keyed by
    # content, the entry written during the check is the one the server loads afterwards
    cache, digest = tmp_path / "cache", sha256_file(graph)
    work = tmp_path / "work"
    work.mkdir()
    shutil.copy(graph, work / graph.name)
    ort_cache.session(work / graph.name, options(), CPU, cache, digest)
    (written,) = cache.glob("*.onnx")
    inode = written.stat().st_ino
    placed = tmp_path / "placed"
    work.rename(placed)
    session = ort_cache.session(placed / graph.name, options(), CPU, cache, digest)
    assert list(cache.glob("*.onnx")) == [written] and written.stat().st_ino == inode, "loaded, not rewritten"
    assert session.run(None, feed(session))[0].size > 0
    ort_cache.session(placed / graph.name, options(), CPU, cache)  # by place: another entry
    assert len(list(cache.glob("*.onnx"))) == 2


def test_a_new_entry_is_written_without_onnx_runtimes_cpu_warning(graph, tmp_path, capfd):
    # the warning says the graph may be specific to this CPU; the cache key already holds the CPU
    ort_cache.session(graph, options(), CPU, tmp_path)
    assert list(tmp_path.glob("*.onnx")), "an entry was written"
    assert "hardware specific" not in capfd.readouterr().err


def test_a_cache_that_cannot_be_written_still_gives_a_session_and_says_why(graph, tmp_path, caplog):
    # A non-root user's read-only cache made ONNX Runtime fail with a bare "SystemError : 13"; as
    # root nothing is read-only, so here the cache's place is taken by a file, which no one can
    # make a folder of.
    plain = ort.InferenceSession(str(graph), options(), providers=CPU)
    inputs = feed(plain)
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("x")
    with caplog.at_level("WARNING", logger="rise_serve.export.ort_cache"):
        session = ort_cache.session(graph, options(), CPU, blocked / "cache")
    np.testing.assert_array_equal(session.run(None, inputs)[0], plain.run(None, inputs)[0])
    assert "cannot write ONNX Runtime's optimised-graph cache" in caplog.text and ort_cache.ENV in caplog.text


def test_a_written_entry_is_a_whole_graph_and_leaves_no_partial_file(graph, tmp_path):
    ort_cache.session(graph, options(), CPU, tmp_path)
    (written,) = tmp_path.glob("*.onnx")
    assert written.stat().st_size > 1000 and not list(tmp_path.glob("*.partial"))
