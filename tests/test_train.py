"""rise-sim record -> rise-train -> official checkpoints: the short version of the README sequence."""

from __future__ import annotations

import copy
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from rise_serve.client.sim.expert import ExpertConfig
from rise_serve.client.sim.record import RecordConfig, record
from rise_serve.export.parity import PARITY_TOLERANCE
from rise_serve.model.batching import collate
from rise_serve.model.checkpoint import CheckpointError, load_policy, read_sidecar
from rise_serve.model.train.augment import AugmentConfig
from rise_serve.model.train.config import TrainConfig
from rise_serve.model.train.dataset import DemoDataset
from rise_serve.model.train.trainer import Trainer

FAST_EXPERT = ExpertConfig(speed=0.3, descend_speed=0.2, lift_speed=0.25, turn_speed=2.0, hold_s=0.2)
CROP = {"workspace_min": (-0.35, -0.15, 0.3), "workspace_max": (0.35, 0.155, 1.0)}  # the demo recipe's


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sim-data")
    demos = record(RecordConfig(out=root, demos=2, expert=FAST_EXPERT))
    assert all(d.success for d in demos)
    return root


def _config(data: Path, out: Path, **changes) -> TrainConfig:
    base = TrainConfig(
        data=data,
        ckpt_dir=out,
        size="tiny",
        batch_size=4,
        epochs=8,
        lr=3e-3,
        warmup_steps=5,
        save_epochs=1,
        seed=3,
        progress=False,
        cache_frames=False,
        augment=AugmentConfig(spatial=True),
        **CROP,
    )
    return replace(base, **changes)


@pytest.fixture(scope="module")
def dataset(sim_data) -> DemoDataset:
    return DemoDataset(sim_data, _config(sim_data, Path("unused")).processing)


def test_recording_is_the_official_layout(sim_data):
    scenes = sorted((sim_data / "train").iterdir())
    assert [s.name for s in scenes] == ["scene_0000", "scene_0001"]
    for scene in scenes:
        meta = json.loads((scene / "metadata.json").read_text())
        calib = (scene / "timestamp.txt").read_text().splitlines()[0]
        assert (sim_data / "calib" / calib / "extrinsics.npy").is_file() and (
            sim_data / "calib" / calib / "tcp.npy"
        ).is_file()
        (camera,) = scene.glob("cam_*")
        stamps = sorted(int(p.stem) for p in (camera / "color").glob("*.png"))
        assert meta["finish_time"] == stamps[-1] and np.all(np.diff(stamps) == 100)  # ms timestamps, 10 Hz
        for sub, suffix in (("depth", ".png"), ("tcp", ".npy"), ("gripper_command", ".npy")):
            assert sorted(int(p.stem) for p in (camera / sub).glob(f"*{suffix}")) == stamps
        tcp = np.load(camera / "tcp" / f"{stamps[0]}.npy")
        assert tcp.shape == (7,) and np.isclose(np.linalg.norm(tcp[3:]), 1.0)
        assert 0 <= np.load(camera / "gripper_command" / f"{stamps[0]}.npy")[0] <= 1000


def test_samples_follow_the_official_indexing(dataset):
    # every frame but the last is an observation; actions are the next 20 frames, padded with the last
    frames = [len(d.timestamps) for d in dataset.demos]
    assert len(dataset) == sum(n - 1 for n in frames)
    poses, widths = dataset.targets(len(dataset) - 1)
    np.testing.assert_array_equal(poses, np.repeat(dataset.poses[-1][-1:], 20, axis=0))
    first_poses, _ = dataset.targets(0)
    np.testing.assert_array_equal(first_poses[:3], dataset.poses[0][1:4])
    # the open gripper command decodes to ~0.08 m, the closed one to 0
    assert (
        widths.max() <= 0.095 and dataset.widths[0][0] == pytest.approx(0.08, abs=1e-3) and dataset.widths[0][-1] == 0
    )


@pytest.fixture(autouse=True)
def one_thread():
    """Training here is tiny: one thread avoids OpenMP spinning on a busy machine (restored after)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _fixed_loss(trainer: Trainer, batches) -> float:
    """The loss on fixed batches, noise and dropout, on a copy (its batch norm statistics move)."""
    probe = copy.copy(trainer)
    probe.policy = copy.deepcopy(trainer.policy).train()
    torch.manual_seed(0)
    losses = []
    with torch.no_grad():
        for seed, (clouds, actions) in enumerate(batches * 4):
            losses.append(float(probe.loss(clouds, actions, torch.Generator().manual_seed(seed))))
    return float(np.mean(losses))


def test_training_lowers_the_loss_and_resumes_exactly(sim_data, dataset, tmp_path):
    straight = Trainer(_config(sim_data, tmp_path / "straight"), dataset)
    batches = [straight.batch(0, b) for b in range(straight.steps_per_epoch)]
    before = _fixed_loss(straight, batches)
    result = straight.train()
    after = _fixed_loss(straight, batches)
    # below 1.0 is better than predicting no noise at all: the network uses x_t, t and the readout
    assert after < min(0.9 * before, 1.0), (before, after)
    assert result.steps == 8 * straight.steps_per_epoch
    # an interrupted run, continued with --resume, ends with the same weights bit for bit
    first = Trainer(_config(sim_data, tmp_path / "resumed", max_steps=straight.steps_per_epoch + 2), dataset)
    first.train()
    resumed = Trainer(_config(sim_data, tmp_path / "resumed", resume=True), dataset)
    assert resumed.position.step == straight.steps_per_epoch + 2
    resumed.train()
    for (name, a), b in zip(straight.policy.state_dict().items(), resumed.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    # the written checkpoint loads strictly, with its architecture from rise-config.json
    loaded = load_policy(result.checkpoint)
    assert loaded.config == straight.policy.config
    sidecar = read_sidecar(result.checkpoint)
    assert sidecar.processing == straight.processing and sidecar.info["dataset"]["scenes"] == 2
    for key, value in straight.policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key


def test_the_sidecar_records_how_many_tokens_training_samples_gave(sim_data, dataset, tmp_path):
    from rise_serve.export.view_scene import token_cells

    config = _config(sim_data, tmp_path / "tokens", epochs=2, augment=AugmentConfig(spatial=False))
    trainer = Trainer(config, dataset)
    result = trainer.train()
    recorded = read_sidecar(result.checkpoint).info["tokens_per_sample"]
    # independently: every batch the run drew (batches are a function of epoch and index), each
    # sample's distinct voxel cells at the encoder's stride (what strided sparse convolutions
    # keep), capped at the token limit; colour jitter moves no point
    stride, cap = trainer.policy.config.encoder_stride, trainer.policy.config.max_num_token
    counts = sorted(
        min(cap, len(token_cells(cloud.coords, stride)))
        for epoch in range(config.epochs)
        for b in range(trainer.steps_per_epoch)
        for cloud in trainer.batch(epoch, b)[0]
    )
    assert recorded == {"min": counts[0], "median": counts[(len(counts) - 1) // 2], "max": counts[-1]}
    assert counts[0] >= 1 and counts[-1] > counts[0]


def test_noise_samples_estimate_the_same_loss_with_less_variance(sim_data, dataset, tmp_path):
    """--noise-samples K averages K (noise, timestep) draws per observation: the expectation is the
    official loss's (K = 1), and the spread over draws shrinks (about 1/K for independent draws)."""
    one = Trainer(_config(sim_data, tmp_path / "k1"), dataset)
    eight = Trainer(_config(sim_data, tmp_path / "k8", noise_samples=8), dataset)
    eight.policy.load_state_dict(one.policy.state_dict())
    clouds, actions = one.batch(0, 0)

    def losses(trainer: Trainer) -> np.ndarray:
        trainer.policy.eval()  # fixed batch norm and no dropout: only the diffusion draws vary
        with torch.no_grad():
            return np.array([float(trainer.loss(clouds, actions, torch.Generator().manual_seed(s))) for s in range(40)])

    k1, k8 = losses(one), losses(eight)
    assert k8.var() < k1.var() / 3, (k1.var(), k8.var())
    assert abs(k8.mean() - k1.mean()) < 3 * np.sqrt(k1.var() / 40 + k8.var() / 40), (k1.mean(), k8.mean())


def test_the_frame_cache_is_found_again_under_a_relative_path(sim_data, dataset, tmp_path, monkeypatch):
    """The preprocessed-frame cache is keyed by the data, not by how its folder was named."""
    cache = tmp_path / "cache"
    first = DemoDataset(sim_data, dataset.processing, cache_dir=cache)
    assert len(list(cache.iterdir())) == 1
    monkeypatch.chdir(sim_data.parent)
    again = DemoDataset(Path(sim_data.name), dataset.processing, cache_dir=cache)
    assert len(list(cache.iterdir())) == 1
    assert np.array_equal(again.observation(5).xyz, first.observation(5).xyz)


def test_a_frame_cache_that_cannot_be_written_costs_only_the_cache(sim_data, dataset, tmp_path, caplog):
    # minutes of preprocessing were lost to a traceback where the cache could not be written (a
    # user without a home folder); root can write anywhere, so a file stands in the folder's place
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("x")
    with caplog.at_level("WARNING", logger="rise_serve.model.train.dataset"):
        frames = DemoDataset(sim_data, dataset.processing, cache_dir=blocked / "cache")
    assert "could not keep the preprocessed frames" in caplog.text and "RISE_SERVE_CACHE" in caplog.text
    assert len(frames.samples) == len(dataset.samples)
    assert np.array_equal(frames.observation(5).xyz, dataset.observation(5).xyz)


def test_training_pads_tokens_only_to_the_longest_sample(sim_data, dataset, tmp_path):
    """Training trims the padding to the batch's longest sample (sim frames give a handful of the
    100 token slots). Padded keys are masked and padded queries are never read, so the readout
    must be the 100-slot readout, while the trimmed batch really is shorter."""
    trainer = Trainer(_config(sim_data, tmp_path / "trim"), dataset)
    trainer.policy.eval()
    clouds, _ = trainer.batch(0, 0)
    with torch.no_grad():
        tokens = trainer.policy.encode(collate(clouds), len(clouds), [c.coords for c in clouds])
        trimmed = tokens.trimmed()
        full, short = trainer.policy.readout(tokens), trainer.policy.readout(trimmed)
    assert tokens.tokens.shape[1] == trainer.config.model.max_num_token
    assert trimmed.tokens.shape[1] == int(tokens.num_tokens.max()) < tokens.tokens.shape[1]
    assert torch.equal((~trimmed.padding_mask).sum(1), tokens.num_tokens)  # every real token still unmasked
    np.testing.assert_allclose(short.numpy(), full.numpy(), atol=1e-5, rtol=0)


def test_a_task_action_range_is_the_normalisation_trained_and_recorded(sim_data, tmp_path):
    """--action-trans-min/max (the official TRANS_MIN/MAX, set to the task's range) map the
    camera-frame targets linearly onto [-1, 1], and rise-config.json records them for serving."""
    from rise_serve.model.train.samples import make_sample

    lo, hi = (-0.25, -0.10, 0.55), (0.25, 0.20, 0.95)
    config = _config(sim_data, tmp_path, action_trans_min=lo, action_trans_max=hi, max_steps=1)
    assert config.processing.trans_min == lo and config.processing.trans_max == hi
    data = DemoDataset(sim_data, config.processing)
    _, actions = make_sample(data, 3, AugmentConfig(spatial=False, jitter=False), np.random.default_rng(0))
    poses, _ = data.targets(3)
    expected = (poses[:, :3, 3] - np.array(lo)) / (np.array(hi) - np.array(lo)) * 2 - 1
    np.testing.assert_allclose(actions[:, :3], expected, atol=1e-6)
    assert np.all(np.abs(actions[:, :3]) < 1), "the sim task's actions lie inside the demo range"
    result = Trainer(config, data).train()
    recorded = read_sidecar(result.checkpoint).processing
    assert (recorded.trans_min, recorded.trans_max) == (lo, hi)
    with pytest.raises(ValueError, match="trans"):
        _config(sim_data, tmp_path, action_trans_min=hi, action_trans_max=lo).processing  # noqa: B018


def _eager_and_bundle_agree(checkpoint: Path, frame, steps: int = 20) -> float:
    from rise_serve.export.cache import resolve_bundle
    from rise_serve.export.exporter import ExportSettings
    from rise_serve.export.runtime import OnnxPipeline
    from rise_serve.model.checkpoint import checkpoint_processing
    from rise_serve.model.config import ProcessingConfig
    from rise_serve.model.inference import EagerPipeline, noise_from_seed

    processing = checkpoint_processing(checkpoint, ProcessingConfig())
    eager = EagerPipeline(load_policy(checkpoint, num_inference_steps=steps), processing)
    bundle = OnnxPipeline(resolve_bundle(checkpoint, ExportSettings(steps=steps)))
    assert bundle.processing == eager.processing, "the bundle uses the normalisation rise-config.json records"
    noise = noise_from_seed(5, eager.config.num_action, eager.config.action_dim)[None]
    a = eager.run([eager.prepare(frame)], noise).chunks[0]
    b = bundle.run([bundle.prepare(frame)], noise).chunks[0]
    return float(np.abs(a.actions_normalized - b.actions_normalized).max())


def test_default_configuration_writes_the_official_state_dict(sim_data, dataset, shared, tmp_path):
    """rise-train --size official: exactly the published keys, shapes and dtypes (keys_default.json was
    read off the real official model), loadable strictly, and the same actions eager and exported."""
    from rise_serve.client.sim.world import SimConfig, Tabletop

    trainer = Trainer(_config(sim_data, tmp_path / "official", size="official", batch_size=2, max_steps=1), dataset)
    checkpoint = trainer.train().checkpoint
    raw = torch.load(checkpoint, map_location="cpu", weights_only=True)
    entries = json.loads((shared / "data" / "official-golden" / "keys_default.json").read_text())
    assert len(raw) == 250
    assert [(k, list(v.shape), str(v.dtype)) for k, v in raw.items()] == [(k, s, d) for k, s, d, *_ in entries]
    assert int(raw["sparse_encoder.cloud_encoder.bn1.bn.num_batches_tracked"]) == 1, "batch norm ran in train mode"
    policy = load_policy(checkpoint)
    assert sum(p.numel() for p in policy.parameters()) == 51_001_738
    # 2 DDIM steps keep the export of a 51 M-parameter model short; the golden tests cover the 20-step graph
    frame = Tabletop(SimConfig(), 1_000_000).render()
    assert _eager_and_bundle_agree(checkpoint, frame, steps=2) <= PARITY_TOLERANCE


def test_a_ctrl_c_inside_a_step_resumes_exactly_with_the_same_history(sim_data, dataset, tmp_path):
    """A Ctrl-C that lands after the optimiser's update and before the step is counted took effect
    there, and the state saved then applied that update again on resume; it now waits for the step
    to end. The loss history and token counts carry across the resume too."""
    import os
    import signal

    straight = Trainer(_config(sim_data, tmp_path / "straight", epochs=2), dataset)
    straight_result = straight.train()
    interrupted = Trainer(_config(sim_data, tmp_path / "run", epochs=2), dataset)
    step_to_interrupt = interrupted.steps_per_epoch + 1  # inside the second epoch

    def ctrl_c_after_the_update(optimizer, args, kwargs):
        if interrupted.position.step == step_to_interrupt:
            os.kill(os.getpid(), signal.SIGINT)  # a real Ctrl-C, between the update and the step's end

    interrupted.optimizer.register_step_post_hook(ctrl_c_after_the_update)
    with pytest.raises(KeyboardInterrupt):
        interrupted.train()
    assert interrupted.position.step == step_to_interrupt + 1, "the step under way finished first"
    resumed = Trainer(_config(sim_data, tmp_path / "run", epochs=2, resume=True), dataset)
    result = resumed.train()
    for (name, a), b in zip(straight.policy.state_dict().items(), resumed.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    assert result.history == straight_result.history, "one entry per epoch, each over all its steps"
    assert np.array_equal(resumed.token_histogram, straight.token_histogram), "every step's tokens counted once"
    straight_info, info = read_sidecar(straight_result.checkpoint).info, read_sidecar(result.checkpoint).info
    assert info["loss_history"] == straight_info["loss_history"]


def test_a_new_run_does_not_write_over_another_in_its_folder(sim_data, dataset, tmp_path):
    Trainer(_config(sim_data, tmp_path / "run", epochs=1), dataset).train()
    before = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()}
    with pytest.raises(CheckpointError, match=r"holds another run .*--resume"):
        Trainer(_config(sim_data, tmp_path / "run", epochs=1, seed=4), dataset)
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()} == before


def test_a_resume_on_other_data_is_refused(sim_data, dataset, tmp_path):
    import shutil

    Trainer(_config(sim_data, tmp_path / "run", max_steps=2), dataset).train()
    fewer = tmp_path / "fewer-scenes"
    shutil.copytree(sim_data, fewer)
    shutil.rmtree(sorted(fewer.glob("train/scene_*"))[-1])
    other = DemoDataset(fewer, dataset.processing)
    with pytest.raises(CheckpointError, match="other data") as refused:
        Trainer(_config(fewer, tmp_path / "run", resume=True), other)
    # only what differs is named, with both values
    scenes = len({d.folder for d in dataset.demos})
    assert f"scenes: {scenes} -> {scenes - 1}" in str(refused.value) and "cameras" not in str(refused.value)
    moved = tmp_path / "moved"
    shutil.copytree(sim_data, moved)  # the same data elsewhere resumes
    assert (
        Trainer(_config(moved, tmp_path / "run", resume=True), DemoDataset(moved, dataset.processing)).position.step
        == 2
    )


def test_an_interrupted_recording_trains_and_continues_where_it_stopped(tmp_path):
    from rise_serve.client.sim.camera import CAMERA_MODELS
    from rise_serve.client.sim.official_layout import SceneWriter
    from rise_serve.client.sim.record import CALIB_TIMESTAMP
    from rise_serve.client.sim.world import SimConfig, Tabletop
    from rise_serve.model.train.dataset import scan

    root = tmp_path / "data"
    first = record(RecordConfig(out=root, demos=1, expert=FAST_EXPERT))
    kept = (first[0].folder / "metadata.json").stat().st_mtime_ns
    # the recording is killed while it writes its second scene: frames on disk, no metadata yet
    world = Tabletop(SimConfig(), 1)
    cut = SceneWriter(root, "train", "scene_0001", CAMERA_MODELS[SimConfig().camera].serial, CALIB_TIMESTAMP, 0)
    cut.add(world.render(capture_time=0.0), *world.tcp(), world.arm.width)
    assert [d.folder.name for d in scan(root)] == ["scene_0000"], "the unfinished scene is not trained on"
    again = record(RecordConfig(out=root, demos=2, expert=FAST_EXPERT))
    assert [d.folder.name for d in again] == ["scene_0000", "scene_0001"] and all(d.success for d in again)
    assert (first[0].folder / "metadata.json").stat().st_mtime_ns == kept, "a finished scene is kept as it was"
    assert not list((root / "train").glob(".*")), "no unfinished scene is left"
    assert len({d.folder for d in scan(root)}) == 2
    with pytest.raises(FileExistsError, match=r"other settings \(seed\)"):
        record(RecordConfig(out=root, demos=3, seed=5, expert=FAST_EXPERT))
    # another split of the same dataset, with seeds of its own, is a recording of its own
    record(RecordConfig(out=root, demos=1, split="val", seed=500, expert=FAST_EXPERT))
    assert [d.folder.name for d in scan(root, "val")] == ["scene_0000"] and len(scan(root)) == 2


def test_a_damaged_frame_cache_is_made_again(sim_data, dataset, tmp_path, caplog):
    cache = tmp_path / "cache"
    DemoDataset(sim_data, dataset.processing, cache_dir=cache)
    (written,) = cache.iterdir()
    written.write_bytes(written.read_bytes()[:1000])  # a copy or a disk cut short
    with caplog.at_level("WARNING", logger="rise_serve.model.train.dataset"):
        again = DemoDataset(sim_data, dataset.processing, cache_dir=cache)
    assert "is damaged" in caplog.text
    assert np.array_equal(again.observation(5).xyz, dataset.observation(5).xyz)
    with np.load(written) as rewritten:  # and kept whole again for the next run
        assert len(rewritten["counts"]) == sum(len(d.timestamps) for d in dataset.demos)


def test_a_run_that_ignores_ctrl_c_keeps_ignoring_it():
    """`rise-train &` from a script runs with SIGINT ignored: a Ctrl-C meant for the shell must not
    stop it; elsewhere the deferral is installed and the handler before it comes back."""
    import signal

    from rise_serve.model.train.interrupts import DeferredInterrupt

    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with DeferredInterrupt():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        signal.signal(signal.SIGINT, signal.default_int_handler)
        with DeferredInterrupt() as interrupts:
            assert signal.getsignal(signal.SIGINT) == interrupts._noted
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)


def test_rise_train_run_for_rise_demo_saves_when_rise_demo_is_stopped(sim_data, tmp_path):
    """rise-demo --train runs rise-train as a child: stopped by SIGTERM (or Ctrl-C), it lets the
    child finish its step and save, where the child was killed at once and lost its run."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    args = ["--data", str(sim_data), "--ckpt-dir", str(out), "--size", "tiny", "--batch-size", "4", "--epochs",
            "1000", "--no-progress", "--no-cache-frames", "--workspace-min", "-0.35", "-0.15", "0.3",
            "--workspace-max", "0.35", "0.155", "1.0"]  # fmt: skip
    parent = (
        "import signal, sys\n"
        "from rise_serve.client.sim.server_process import run_training\n"
        "def stop(signum, frame):\n    raise SystemExit(143)\n"
        "signal.signal(signal.SIGTERM, stop)\n"  # as rise-demo does
        f"run_training({args!r})\n"
    )
    demo = subprocess.Popen([sys.executable, "-c", parent], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180
    sidecar = out / "rise-config.json"
    while not (sidecar.is_file() and '"training"' in sidecar.read_text()) and time.monotonic() < deadline:
        assert demo.poll() is None, demo.stderr.read() if demo.stderr else ""
        time.sleep(0.2)
    time.sleep(1.0)  # some steps into the run
    demo.send_signal(signal.SIGTERM)
    assert demo.wait(150) == 143
    assert (out / "policy_interrupted.ckpt").is_file() and (out / "train_state.pt").is_file()
    assert json.loads(sidecar.read_text())["info"]["status"] == "interrupted"
