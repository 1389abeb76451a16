"""rise-export bundles and the ONNX pipeline: parity, verification, caching, real batching."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import reseal_manifest

from rise_serve.export import cache
from rise_serve.export import exporter as exporter_module
from rise_serve.export import publish as publish_module
from rise_serve.export.bundle import BUNDLE_FORMAT_VERSION, GRAPH_REVISION, BundleError, load_bundle, sha256_file
from rise_serve.export.cache import cache_key, resolve_bundle
from rise_serve.export.exporter import ExportSettings, export_bundle
from rise_serve.export.publish import OutputInUse
from rise_serve.export.runtime import OnnxPipeline
from rise_serve.export.runtime_options import RuntimeOptions
from rise_serve.model.checkpoint import CheckpointError
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.inference import EagerPipeline, noise_from_seed
from rise_serve.protocol.recordings.reader import RecordedFrames


@pytest.fixture(scope="module")
def onnx_pipeline(golden_bundle):
    return OnnxPipeline(golden_bundle)


def test_manifest_describes_the_model(golden_bundle, golden_ckpt):
    m = golden_bundle.manifest
    assert m["format_version"] == BUNDLE_FORMAT_VERSION
    assert m["model"]["config"]["num_action"] == 20 and m["model"]["horizon"] == 20
    assert m["model"]["action_layout"][:3] == ["x", "y", "z"] and m["model"]["action_layout"][-1] == "width"
    assert m["model"]["processing"]["workspace_min"] == [-0.5, -0.5, 0.0]
    assert m["model"]["processing"]["trans_max"] == [0.5, 0.5, 1.0]
    assert m["diffusion"]["timesteps"] == list(range(95, -1, -5))
    assert m["source"]["checkpoint_sha256"] == sha256_file(golden_ckpt)
    for name, entry in m["files"].items():
        assert entry["sha256"] == sha256_file(golden_bundle.root / name)
    assert {"torch", "onnx", "onnxruntime"} <= set(m["export"]["versions"])
    assert m["export"]["opset"] == 17
    assert m["export"]["graph_revision"] == golden_bundle.graph_revision == GRAPH_REVISION
    assert m["parity"]["max_abs_diff_normalized"] <= m["parity"]["tolerance"] == 1e-4
    assert len(m["parity"]["cases"]) >= 3


def _spins(session) -> bool:
    return session.get_session_options().get_session_config_entry("session.intra_op.allow_spinning") == "1"


def test_by_default_only_the_diffusion_heads_twin_spins(golden_bundle):
    # a spinning pool keeps a core busy while the next frame's preprocessing needs it, so the
    # sessions shared batches run on sleep between operators; an exclusive batch's diffusion spins
    pipeline = OnnxPipeline(golden_bundle, RuntimeOptions(threads=2))
    for session in (pipeline.transformer, pipeline.diffusion):
        assert not _spins(session)
    assert pipeline.spinning_diffusion is not None and _spins(pipeline.spinning_diffusion)
    assert pipeline.exclusive_differs


def test_spin_alone_runs_an_exclusive_batch_on_a_spinning_twin(golden_bundle, frames_dir):
    # A batch that others wait behind runs the sleeping sessions, an exclusive one the diffusion
    # head's spinning twin: the same graph, so the same actions.
    pipeline = OnnxPipeline(golden_bundle, RuntimeOptions(threads=2, spin="alone"))
    assert pipeline.spinning_diffusion is not None and _spins(pipeline.spinning_diffusion)
    assert not _spins(pipeline.transformer) and not _spins(pipeline.diffusion)
    pipeline.diffusion = CountingSession(pipeline.diffusion)
    pipeline.spinning_diffusion = CountingSession(pipeline.spinning_diffusion)
    cloud = pipeline.prepare(RecordedFrames(frames_dir).frame(0))
    noise = noise_from_seed(0, 20, 10)[None]
    shared = pipeline.run([cloud], noise).chunks[0].actions_normalized
    assert (pipeline.diffusion.calls, pipeline.spinning_diffusion.calls) == (1, 0)
    alone = pipeline.run([cloud], noise, exclusive=True).chunks[0].actions_normalized
    assert (pipeline.diffusion.calls, pipeline.spinning_diffusion.calls) == (1, 1)
    np.testing.assert_array_equal(alone, shared)


@pytest.mark.parametrize("options", [RuntimeOptions(threads=2, spin="off"), RuntimeOptions(threads=1)])
def test_no_spinning_twin_where_nothing_would_spin(golden_bundle, options):
    # --spin off, or one thread (no workers to wake): an exclusive batch runs the one session
    pipeline = OnnxPipeline(golden_bundle, options)
    assert pipeline.spinning_diffusion is None and pipeline.diffusion_session(True) is pipeline.diffusion
    assert not _spins(pipeline.diffusion)


def test_spin_always_spins_both_models(golden_bundle):
    pipeline = OnnxPipeline(golden_bundle, RuntimeOptions(threads=2, spin="always"))
    assert _spins(pipeline.transformer) and _spins(pipeline.diffusion) and pipeline.spinning_diffusion is None


def test_an_unknown_spin_policy_is_refused():
    with pytest.raises(ValueError, match="spin must be one of"):
        RuntimeOptions(spin="sometimes")


def test_unrolled_graph_shares_weights(golden_bundle):
    # 20 U-Net evaluations in one graph must not store 20 copies of its 19.6 M parameters.
    size = (golden_bundle.root / "diffusion.onnx").stat().st_size
    assert size < 2 * 19_575_818 * 4


def test_golden_frame_through_the_bundle(onnx_pipeline, frames_dir, golden):
    frame = RecordedFrames(frames_dir).frame(0)
    chunk = onnx_pipeline.run([onnx_pipeline.prepare(frame)], golden["noise"]).chunks[0]
    np.testing.assert_allclose(chunk.actions_normalized, golden["actions_normalized"][0], atol=1e-4, rtol=0)


def test_parity_with_eager_on_every_real_frame(onnx_pipeline, golden_policy, frames_dir):
    eager = EagerPipeline(golden_policy, ProcessingConfig())
    frames = RecordedFrames(frames_dir)
    clouds = [eager.prepare(frames.frame(i)) for i in frames.indices]
    noise = np.stack([noise_from_seed(i, 20, 10) for i in frames.indices])
    worst = 0.0
    for start in range(0, len(clouds), 6):
        rows = slice(start, start + 6)
        a = eager.run(clouds[rows], noise[rows]).chunks
        b = onnx_pipeline.run(clouds[rows], noise[rows]).chunks
        for x, y in zip(a, b, strict=True):
            assert x.num_tokens == y.num_tokens
            worst = max(worst, float(np.abs(x.actions_normalized - y.actions_normalized).max()))
    assert worst <= 1e-4


def test_step_design_matches_unrolled(golden_ckpt, golden_bundle, tmp_path, frames_dir):
    # exported over an unrolled bundle: that one is replaced whole, nothing of it is left
    target = shutil.copytree(golden_bundle.root, tmp_path / "step.rise")
    step = export_bundle(golden_ckpt, target, ExportSettings(design="step"))
    assert step.diffusion_design == "step" and (step.root / "unet.onnx").exists()
    assert not (step.root / "diffusion.onnx").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["step.rise"], "no work folder is left beside it"
    frame = RecordedFrames(frames_dir).frame(5)
    a, b = OnnxPipeline(step), OnnxPipeline(golden_bundle)
    noise = noise_from_seed(5, 20, 10)[None]
    x = a.run([a.prepare(frame)], noise).chunks[0]
    y = b.run([b.prepare(frame)], noise).chunks[0]
    np.testing.assert_allclose(x.actions_normalized, y.actions_normalized, atol=1e-4, rtol=0)


class CountingSession:
    """Wraps a real ONNX Runtime session and counts its calls."""

    def __init__(self, session):
        self.session, self.calls = session, 0

    def run(self, *args, **kwargs):
        self.calls += 1
        return self.session.run(*args, **kwargs)


def test_a_batch_is_one_call_per_model(golden_bundle, frames_dir):
    pipeline = OnnxPipeline(golden_bundle)
    pipeline.transformer = CountingSession(pipeline.transformer)
    pipeline.diffusion = CountingSession(pipeline.diffusion)
    encoder_calls = []
    pipeline.encoder.register_forward_hook(lambda *_: encoder_calls.append(1))
    frames = RecordedFrames(frames_dir)
    clouds = [pipeline.prepare(frames.frame(i)) for i in (0, 10, 20, 29)]
    out = pipeline.run(clouds, np.stack([noise_from_seed(i, 20, 10) for i in range(4)]))
    assert len(out.chunks) == 4
    assert (len(encoder_calls), pipeline.transformer.calls, pipeline.diffusion.calls) == (1, 1, 1)


def copy_bundle(bundle, tmp_path):
    target = tmp_path / "copy.rise"
    shutil.copytree(bundle.root, target)
    return target


def test_corrupt_file_is_refused(golden_bundle, tmp_path):
    target = copy_bundle(golden_bundle, tmp_path)
    data = bytearray((target / "transformer.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (target / "transformer.onnx").write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"transformer\.onnx is corrupt"):
        load_bundle(target)


def test_missing_file_is_refused(golden_bundle, tmp_path):
    target = copy_bundle(golden_bundle, tmp_path)
    (target / "encoder.pt").unlink()
    with pytest.raises(BundleError, match="missing"):
        load_bundle(target)


def test_other_format_version_is_refused(golden_bundle, tmp_path):
    target = copy_bundle(golden_bundle, tmp_path)
    manifest = json.loads((target / "manifest.json").read_text())
    manifest["format_version"] = BUNDLE_FORMAT_VERSION + 1
    (target / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="format version"):
        load_bundle(target)


def test_every_graph_declares_the_lowest_ir_version_its_opset_needs(golden_bundle):
    # ONNX's docs/Versioning.md pairs opset 17 with IR version 8. The onnx library's default is
    # its own newest (14 from onnx 1.23), which onnxruntime 1.30, on a common GPU image, refuses.
    import onnx

    for name in ("transformer.onnx", "diffusion.onnx"):
        model = onnx.load(golden_bundle.path(name), load_external_data=False)
        assert [(o.domain, o.version) for o in model.opset_import] == [("", 17)], name
        assert model.ir_version == 8, name


def test_a_graph_this_onnxruntime_cannot_read_says_to_export_again(golden_bundle, tmp_path):
    import onnx

    target = copy_bundle(golden_bundle, tmp_path)
    graph = onnx.load(target / "transformer.onnx")
    graph.ir_version = 99  # newer than any onnxruntime reads, as a bundle of a future onnx would be
    onnx.save(graph, target / "transformer.onnx")
    reseal_manifest(target)
    bundle = load_bundle(target)  # intact: only the runtime cannot read it
    with pytest.raises(BundleError, match=r"transformer\.onnx declares ONNX IR version 99, onnxruntime .* reads up to"):
        OnnxPipeline(bundle)


def test_bundle_from_another_checkpoint_is_refused(golden_bundle):
    with pytest.raises(BundleError, match="exported from checkpoint"):
        load_bundle(golden_bundle.root, expect_checkpoint_sha256="0" * 64)


def test_second_start_uses_the_cache(golden_ckpt, golden_bundle, isolated_export_cache):
    # golden_bundle came from resolve_bundle on this cache: asking again must not export again
    created = golden_bundle.manifest["export"]["created"]
    mtime = (golden_bundle.root / "diffusion.onnx").stat().st_mtime_ns
    os.utime(golden_bundle.root / "manifest.json", (1e9, 1e9))
    second = resolve_bundle(golden_ckpt, cache=isolated_export_cache)
    assert (second.root / "manifest.json").stat().st_mtime > 1e9 + 3600, "a cache hit marks the bundle used"
    assert second.root == golden_bundle.root
    assert second.root.parent == isolated_export_cache
    assert second.manifest["export"]["created"] == created
    assert (second.root / "diffusion.onnx").stat().st_mtime_ns == mtime


def test_cache_key_covers_checkpoint_and_settings():
    base = cache_key("a" * 64, ExportSettings())
    assert cache_key("a" * 64, ExportSettings()) == base
    assert cache_key("b" * 64, ExportSettings()) != base
    for changed in (
        ExportSettings(preset="legacy-2024"),
        ExportSettings(steps=10),
        ExportSettings(opset=18),
        ExportSettings(design="step"),
    ):
        assert cache_key("a" * 64, changed) != base


def test_cache_key_covers_the_graph_revision(monkeypatch):
    # cached bundles from an older exporter are exported again rather than reused
    base = cache_key("a" * 64, ExportSettings())
    monkeypatch.setattr(cache, "GRAPH_REVISION", GRAPH_REVISION + 1)
    assert cache_key("a" * 64, ExportSettings()) != base


def test_a_bundle_of_an_older_graph_revision_loads_with_a_warning(golden_bundle, tmp_path, caplog):
    target = copy_bundle(golden_bundle, tmp_path)
    manifest = json.loads((target / "manifest.json").read_text())
    del manifest["export"]["graph_revision"]  # as written before the field existed
    (target / "manifest.json").write_text(json.dumps(manifest))
    old = load_bundle(target)
    assert old.graph_revision == 1
    with caplog.at_level("WARNING", logger="rise_serve.export.runtime"):
        OnnxPipeline(old)
    assert "export the checkpoint again" in caplog.text


def test_a_large_export_cache_is_reported_and_nothing_is_deleted(tmp_path, caplog):
    for i in range(3):
        entry = tmp_path / f"bundle-{i}"
        entry.mkdir()
        (entry / "manifest.json").write_text("{}")
        (entry / "diffusion.onnx").write_bytes(b"x" * 1000)
        os.utime(entry / "manifest.json", (1e9 + i, 1e9 + i))  # bundle-0 unused the longest
    (tmp_path / "ort-optimised").mkdir()  # not a bundle
    new = tmp_path / "bundle-2"
    with caplog.at_level("WARNING", logger="rise_serve.export.cache"):
        cache.report_cache_size(tmp_path, new, warn_bytes=10_000)
        assert caplog.text == ""
        cache.report_cache_size(tmp_path, new, warn_bytes=1500)  # the two others hold ~2 kB
    assert "holds 2 other bundles" in caplog.text and "(the longest unused: bundle-0, bundle-1)" in caplog.text
    assert all((tmp_path / f"bundle-{i}" / "diffusion.onnx").exists() for i in range(3))


def test_a_damaged_cache_entry_is_exported_again(golden_ckpt, golden_bundle, tmp_path):
    cache = tmp_path / "cache"
    entry = cache / golden_bundle.root.name
    shutil.copytree(golden_bundle.root, entry)
    (entry / "encoder.pt").write_bytes(b"damaged")
    again = resolve_bundle(golden_ckpt, cache=cache)
    assert again.root == entry
    assert sha256_file(entry / "encoder.pt") == golden_bundle.manifest["files"]["encoder.pt"]["sha256"]


def test_the_first_start_after_an_export_loads_the_graphs_the_export_optimised(tmp_path, monkeypatch):
    # The parity check ran the graphs in the export's work folder: the server's first start, on
    # the bundle moved into place, loads those optimised graphs instead of writing its own.
    from rise_serve.server.demo import trained_demo_checkpoint

    monkeypatch.setenv("RISE_SERVE_CACHE", str(tmp_path / "cache"))
    bundle = export_bundle(trained_demo_checkpoint(), tmp_path / "demo.rise")
    optimised = tmp_path / "cache" / "ort-optimised"
    written = {entry.name: entry.stat().st_ino for entry in optimised.glob("*.onnx")}
    assert sorted(name.split("-")[0] for name in written) == ["diffusion", "transformer"]
    OnnxPipeline(bundle, RuntimeOptions(threads=2))
    assert {entry.name: entry.stat().st_ino for entry in optimised.glob("*.onnx")} == written


def test_export_cli(golden_ckpt, tmp_path):
    out = tmp_path / "cli.rise"
    result = subprocess.run(
        [sys.executable, "-m", "rise_serve.export.cli", "--ckpt", str(golden_ckpt), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    assert "parity" in result.stdout
    # stderr is a pipe here, as in a log file: one line per stage, no bar redrawn with carriage returns
    assert "\r" not in result.stderr
    stages = [line.split("export ", 1)[1] for line in result.stderr.splitlines() if " export " in line]
    assert [s.split(":")[0] for s in stages[:5]] == ["1/5", "2/5", "3/5", "4/5", "5/5"], stages
    assert len(stages) == 6 and stages[5].startswith("finished in"), stages
    assert load_bundle(out).manifest["parity"]["max_abs_diff_normalized"] <= 1e-4
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "rise_serve.export.cli",
            "--ckpt",
            str(tmp_path / "none.ckpt"),
            "--out",
            str(tmp_path / "x.rise"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "does not exist" in bad.stderr


# ---------------------------------------------------------------- --out: never delete what is not ours


def junk_checkpoint(tmp_path):
    """A checkpoint that cannot load: a refusal naming the output proves the output was checked first."""
    path = tmp_path / "junk.ckpt"
    path.write_text("not a checkpoint\n")
    return path


def test_a_folder_that_is_not_a_bundle_is_refused_untouched(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    result = subprocess.run(
        [sys.executable, "-m", "rise_serve.export.cli", "--ckpt", str(junk_checkpoint(tmp_path)), "--out", str(mine)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1] == (
        f"rise-export: error: {mine} is not empty and is not a model bundle (no rise-bundle manifest.json): "
        "rise-export replaces only bundles it wrote; choose a new or empty folder (nothing was changed)"
    )
    assert [p.name for p in mine.iterdir()] == ["notes.txt"] and (mine / "notes.txt").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.ckpt", "mine"], "no work folder was made"


def test_an_out_that_cannot_be_made_is_refused_before_the_export(tmp_path):
    (tmp_path / "notes.txt").write_text("a file where a folder would have to be")
    out = tmp_path / "notes.txt" / "model.rise"
    result = subprocess.run(
        [sys.executable, "-m", "rise_serve.export.cli", "--ckpt", str(junk_checkpoint(tmp_path)), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1] == (
        f"rise-export: error: {tmp_path / 'notes.txt'} is a file, so {out} cannot be made: choose another --out "
        "(nothing was changed)"
    ), "said before the checkpoint is even read (a junk one here)"


def test_a_bundle_with_someone_elses_files_is_refused(golden_bundle, tmp_path):
    target = copy_bundle(golden_bundle, tmp_path)
    (target / "calibration.yaml").write_text("matrix: []")
    with pytest.raises(OutputInUse, match=r"also holds files that are not part of it \(calibration\.yaml\)"):
        export_bundle(junk_checkpoint(tmp_path), target)
    assert (target / "calibration.yaml").exists() and load_bundle(target).model_id == golden_bundle.model_id
    with pytest.raises(OutputInUse, match="is a file"):
        export_bundle(junk_checkpoint(tmp_path), target / "calibration.yaml")


def test_a_crash_mid_export_leaves_the_old_bundle_intact(golden_ckpt, golden_bundle, tmp_path):
    target = copy_bundle(golden_bundle, tmp_path)
    before = {p.name: sha256_file(p) for p in target.iterdir()}
    process = subprocess.Popen(
        [sys.executable, "-m", "rise_serve.export.cli", "--ckpt", str(golden_ckpt), "--out", str(target), "--quiet"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 300
        # the new bundle is being written beside the old one: kill the export there
        while not list(tmp_path.glob(".copy.rise.partial-*/encoder.pt")):
            assert process.poll() is None and time.monotonic() < deadline, "the export never got under way"
            time.sleep(0.05)
    finally:
        process.kill()
        process.wait()
    assert {p.name: sha256_file(p) for p in target.iterdir()} == before
    assert load_bundle(target).model_id == golden_bundle.model_id


def fake_bundle(root, content: bytes):
    """The smallest folder publish() treats as a bundle: a manifest and the one file it lists."""
    root.mkdir()
    (root / "weights.bin").write_bytes(content)
    (root / "manifest.json").write_text(json.dumps({"format": "rise-bundle", "files": {"weights.bin": {}}}))
    return root


@pytest.mark.parametrize("atomic_swap", [True, False], ids=["renameat2", "two-renames"])
def test_publish_replaces_a_bundle_and_leaves_nothing_behind(tmp_path, monkeypatch, atomic_swap):
    if not atomic_swap:  # a system without renameat2(RENAME_EXCHANGE)
        monkeypatch.setattr(publish_module, "_exchange", lambda a, b: False)
    out = fake_bundle(tmp_path / "model.rise", b"old")
    work = publish_module.work_folder(out)
    (work / "weights.bin").write_bytes(b"new")
    (work / "manifest.json").write_text((out / "manifest.json").read_text())
    publish_module.publish(work, out)
    assert (out / "weights.bin").read_bytes() == b"new"
    assert [p.name for p in tmp_path.iterdir()] == ["model.rise"]
    assert oct(out.stat().st_mode & 0o777) == "0o755"


@pytest.mark.parametrize(("asked", "runs"), [("alone", "always"), ("off", "off")])
def test_rise_infer_spins_both_models_under_the_default(golden_bundle, tmp_path, asked, runs):
    # every frame rise-infer runs is alone: the default spins both models in their one session
    # each (no twin to build), while an explicit --spin off is kept
    from rise_serve.export.infer_cli import InferConfig, build_pipeline

    config = InferConfig(
        ckpt=golden_bundle.root,
        out=tmp_path / "out.npz",
        frames=tmp_path,
        runtime=RuntimeOptions(threads=2, spin=asked),
    )
    pipeline = build_pipeline(config)
    assert pipeline.options.spin == runs and pipeline.spinning_diffusion is None
    assert _spins(pipeline.transformer) == _spins(pipeline.diffusion) == (runs == "always")


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_an_export_that_fails_ends_its_progress_bar_as_failed(tmp_path, monkeypatch):
    checkpoint = tmp_path / "policy.ckpt"
    checkpoint.write_bytes(b"not a checkpoint")
    terminal = _Terminal()
    original = exporter_module.Progress

    def on_terminal(stages: int, enabled: bool, stream=None):
        return original(stages, enabled, terminal)

    monkeypatch.setattr(exporter_module, "Progress", on_terminal)
    with pytest.raises(CheckpointError):
        export_bundle(checkpoint, tmp_path / "bundle", progress=True)
    last = terminal.getvalue().rsplit("\r", 1)[-1]
    assert "failed" in last and "done" not in last  # not left open, and not called done
    assert terminal.getvalue().endswith("\n"), "the error printed next starts on a line of its own"
    assert not (tmp_path / "bundle").exists()


def test_work_folders_of_exports_whose_process_is_gone_are_removed(tmp_path):
    out = tmp_path / "model.rise"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    abandoned = tmp_path / f".model.rise.partial-{int(dead.stdout)}-abc123"  # a process that has exited
    running = tmp_path / f".model.rise.partial-{os.getppid()}-def456"  # a live process: still exporting
    unnamed = tmp_path / ".model.rise.partial-xyz789"  # an older rise-serve's: whose, unknown
    other = tmp_path / f".other.rise.partial-{int(dead.stdout)}-abc123"  # another destination's
    for folder in (abandoned, running, unnamed, other):
        folder.mkdir()
        (folder / "encoder.pt").write_bytes(b"half")
    work = publish_module.work_folder(out)
    assert not abandoned.exists() and running.exists() and unnamed.exists() and other.exists()
    assert work.name.startswith(f".model.rise.partial-{os.getpid()}-")


def test_an_export_cut_short_with_its_process_leaves_no_work_folder(tmp_path):
    # a server stopped during its first start's export: the export's thread dies with the process
    script = (
        "import sys, threading, time\n"
        "from pathlib import Path\n"
        "from rise_serve.export import publish\n"
        "work = publish.work_folder(Path(sys.argv[1]) / 'model.rise')\n"
        "(work / 'encoder.pt').write_bytes(b'half')\n"
        "threading.Thread(target=time.sleep, args=(60,), daemon=True).start()\n"
    )
    subprocess.run([sys.executable, "-c", script, str(tmp_path)], check=True, timeout=60)
    assert list(tmp_path.iterdir()) == []
