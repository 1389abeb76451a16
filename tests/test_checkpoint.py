"""Checkpoint format: official keys and shapes, strict loading, clear errors."""

from __future__ import annotations

import random
import re
import string
import warnings
from collections import OrderedDict

import pytest
import torch

from rise_serve.model.checkpoint import CheckpointError, build_policy, infer_config, load_policy, save_checkpoint
from rise_serve.model.config import RiseConfig
from rise_serve.model.policy import RISE


def appendix_a_state_dict(shared) -> OrderedDict:
    """Zero tensors with every key and shape listed in the reference's Appendix A table."""
    text = (shared / "docs" / "rise-reference.md").read_text()
    rows = re.findall(r"^\| (\d+) \| `([^`]+)` \| \[([\d, ]*)\][^|]*\|", text, flags=re.M)
    state_dict = OrderedDict()
    for _, key, shape in rows:
        dims = [int(d) for d in shape.split(",") if d.strip()]
        dtype = torch.int64 if key.endswith("num_batches_tracked") else torch.float32
        state_dict[key] = torch.zeros(dims, dtype=dtype)
    return state_dict


def test_appendix_a_table_loads_strictly(shared):
    state_dict = appendix_a_state_dict(shared)
    assert len(state_dict) == 250
    model = build_policy(state_dict)
    assert list(model.state_dict()) == list(state_dict), "state_dict() order must match the official order"
    params = sum(p.numel() for p in model.parameters())
    assert params == 51_001_738  # the parameter total the official scripts print


def test_official_key_list_matches(shared):
    import json

    entries = json.loads((shared / "data" / "official-golden" / "keys_default.json").read_text())
    ours = RISE().state_dict()
    assert [e[0] for e in entries] == list(ours)
    for key, shape, dtype, *_ in entries:
        assert list(ours[key].shape) == list(shape), key
        assert str(ours[key].dtype).replace("torch.", "") == dtype.replace("torch.", ""), key


def test_a_save_that_dies_midway_leaves_the_earlier_checkpoint_whole(tmp_path, monkeypatch):
    small = RISE(RiseConfig(obs_feature_dim=96, hidden_dim=96, dim_feedforward=64, num_encoder_layers=1,
                            down_dims=(32, 64)))  # fmt: skip
    path = tmp_path / "policy_last.ckpt"
    save_checkpoint(small, path)
    before = path.read_bytes()

    def dies_midway(obj, out):
        out.write(b"PK\x03\x04 half a zip")  # what a kill leaves: the start of the file
        raise KeyboardInterrupt  # a second Ctrl-C during the save

    monkeypatch.setattr(torch, "save", dies_midway)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(small, path)
    assert path.read_bytes() == before, "the earlier weights are untouched"
    assert [p.name for p in tmp_path.iterdir()] == ["policy_last.ckpt"], "and nothing partial is left"


def test_save_and_reload_roundtrip(golden_policy, tmp_path):
    path = tmp_path / "ours.ckpt"
    save_checkpoint(golden_policy, path)
    raw = torch.load(path, weights_only=True)
    assert not any(k.startswith("module.") for k in raw)
    reloaded = load_policy(path)
    for key, value in golden_policy.state_dict().items():
        assert torch.equal(reloaded.state_dict()[key], value), key


def test_module_prefix_is_accepted(golden_state_dict, tmp_path):
    path = tmp_path / "ddp.ckpt"
    torch.save({"module." + k: v for k, v in golden_state_dict.items()}, path)
    model = load_policy(path)
    key = "readout_embed.weight"
    assert torch.equal(model.state_dict()[key], golden_state_dict[key])


def test_missing_and_unexpected_keys_are_named(golden_state_dict):
    broken = dict(golden_state_dict)
    del broken["transformer.decoder.norm.weight"]
    broken["transformer.decoder.norm.gamma"] = torch.zeros(512)
    with pytest.raises(CheckpointError) as err:
        build_policy(broken)
    message = str(err.value)
    assert "transformer.decoder.norm.weight" in message and "missing" in message
    assert "transformer.decoder.norm.gamma" in message and "unexpected" in message


def test_dropped_dummy_variable_is_an_error(golden_state_dict):
    broken = {k: v for k, v in golden_state_dict.items() if "_dummy_variable" not in k}
    with pytest.raises(CheckpointError, match="_dummy_variable"):
        build_policy(broken)


def test_shape_mismatch_is_named(golden_state_dict):
    broken = dict(golden_state_dict)
    broken["transformer.encoder.layers.0.norm1.bias"] = torch.zeros(256)
    with pytest.raises(CheckpointError, match=r"encoder\.layers\.0\.norm1\.bias"):
        build_policy(broken)


def truncated(tmp_path):
    path = tmp_path / "truncated.ckpt"
    torch.save({"w": torch.zeros(1000)}, path)
    path.write_bytes(path.read_bytes()[:2000])  # an interrupted copy: the zip's directory is at the end
    return path


BAD_FILES = {
    "truncated": (
        truncated,
        r"is a damaged or truncated torch checkpoint \(2000 bytes; its zip archive is incomplete\)",
    ),
    "empty": (lambda d: write(d / "empty.ckpt", b""), r"is empty \(0 bytes\)"),
    "text": (
        lambda d: write(d / "notes.ckpt", b"not a checkpoint\n"),
        r"it is a text file \(starting 'not a checkpoint'\)",
    ),
    "html": (
        lambda d: write(d / "page.ckpt", b"<!DOCTYPE html><html><body>Sign in</body></html>"),
        r"it is a web page \(HTML\)",
    ),
    "git-lfs": (
        lambda d: write(d / "lfs.ckpt", b"version https://git-lfs.github.com/spec/v1\noid sha256:00\nsize 204134795\n"),
        r"a Git LFS pointer, not the weights: fetch them with `git lfs pull`",
    ),
    "numpy": (lambda d: write(d / "cloud.ckpt", npy_bytes()), r"it is a NumPy \.npy array"),
    "pickled-object": (
        lambda d: save(d / "evil.ckpt", {"x": Payload()}),
        r"holds pickled Python objects \(such as test_checkpoint\.Payload\), not only tensors",
    ),
    "training-checkpoint": (
        lambda d: save(d / "train.ckpt", {"epoch": 3, "model": {"w": torch.zeros(2)}, "optimizer": {"lr": 0.1}}),
        r"is not a bare state_dict: besides tensors it holds 'epoch', 'model', 'optimizer'; .* weights under 'model'",
    ),
    "a-list": (lambda d: save(d / "list.ckpt", [torch.zeros(1)]), r"holds a list, not a state_dict"),
}


class Payload:
    """Any class: a weights-only load must refuse to construct it."""


def write(path, data: bytes):
    path.write_bytes(data)
    return path


def save(path, value):
    torch.save(value, path)
    return path


def npy_bytes() -> bytes:
    import io

    import numpy as np

    buffer = io.BytesIO()
    np.save(buffer, np.zeros(3, np.float32))
    return buffer.getvalue()


@pytest.mark.parametrize("kind", list(BAD_FILES))
def test_a_bad_file_is_described_not_passed_to_torch_advice(tmp_path, kind):
    make, says = BAD_FILES[kind]
    path = make(tmp_path)
    with pytest.raises(CheckpointError) as err:
        load_policy(path)
    message = str(err.value)
    assert re.search(says, message), message
    assert message.startswith(str(path)), "the message names the file"
    assert "weights_only=False" not in message and "weights_only` set to `False" not in message
    shown_context = err.value.__context__ is not None and not err.value.__suppress_context__
    assert err.value.__cause__ is None and not shown_context, "torch's own advice is not chained either"


@pytest.mark.parametrize("first", list(string.printable.strip() + " "))
def test_a_text_file_is_described_whatever_its_first_character(tmp_path, first):
    # the weights-only unpickler reads a stray opcode in 'h', 'r', '.', 'G', ... and fails in its own way
    path = write(tmp_path / "notes.ckpt", f"{first}ello, this is no checkpoint\n".encode())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nor does torch warn about its pickle protocol first
        with pytest.raises(CheckpointError, match="is not a torch checkpoint"):
            load_policy(path)


def test_random_bytes_are_described_not_a_traceback(tmp_path):
    rng = random.Random(7)
    for i in range(200):
        head = bytes([0x80, rng.randrange(1, 6)]) if i % 2 else b""  # half look like a pickle's start
        path = write(tmp_path / f"{i}.ckpt", head + rng.randbytes(rng.randrange(1, 300)))
        with pytest.raises(CheckpointError):
            load_policy(path)


def test_sizes_are_inferred_from_shapes():
    small = RiseConfig(
        obs_feature_dim=384, hidden_dim=384, dim_feedforward=512, num_encoder_layers=2, down_dims=(128, 256)
    )
    state_dict = RISE(small).state_dict()
    inferred = infer_config(state_dict)
    for name in ("obs_feature_dim", "hidden_dim", "dim_feedforward", "num_encoder_layers", "down_dims"):
        assert getattr(inferred, name) == getattr(small, name), name
    model = build_policy(state_dict, nheads=4)
    assert model.config.nheads == 4
    with pytest.raises(CheckpointError, match="contradict"):
        build_policy(state_dict, hidden_dim=512, obs_feature_dim=512)


def _small_checkpoint(folder, config: RiseConfig):
    from rise_serve.model.checkpoint import save_checkpoint

    torch.manual_seed(0)
    model = RISE(config)
    path = folder / "policy_last.ckpt"
    save_checkpoint(model, path)
    return model, path


def test_rise_config_beside_a_checkpoint_supplies_what_shapes_cannot(tmp_path):
    """nheads and num_action leave no trace in the tensors: rise-config.json carries them."""
    from rise_serve.model.checkpoint import checkpoint_processing, read_sidecar, write_sidecar
    from rise_serve.model.config import ProcessingConfig

    small = RiseConfig(obs_feature_dim=96, hidden_dim=96, nheads=2, dim_feedforward=128, num_action=12)
    model, path = _small_checkpoint(tmp_path, small)
    without = load_policy(path)
    assert (without.config.nheads, without.config.num_action) == (8, 20), "official defaults without the file"
    processing = ProcessingConfig(voxel_size=0.01)
    write_sidecar(tmp_path, small, processing, {"trained_by": "test"})
    loaded = load_policy(path)
    assert loaded.config == small
    assert checkpoint_processing(path, ProcessingConfig()) == processing
    assert read_sidecar(path).info == {"trained_by": "test"}
    noise = torch.randn(1, 12, 10)
    readout = torch.randn(1, 96)
    torch.testing.assert_close(
        loaded.action_decoder.predict_action(readout, noise), model.action_decoder.predict_action(readout, noise)
    )


def test_a_rise_config_that_contradicts_the_tensors_is_refused(tmp_path):
    from rise_serve.model.checkpoint import write_sidecar
    from rise_serve.model.config import ProcessingConfig

    _, path = _small_checkpoint(tmp_path, RiseConfig(obs_feature_dim=96, hidden_dim=96, nheads=2))
    write_sidecar(tmp_path, RiseConfig(obs_feature_dim=192, hidden_dim=192, nheads=2), ProcessingConfig(), {})
    with pytest.raises(CheckpointError, match="contradict"):
        load_policy(path)
    (tmp_path / "rise-config.json").write_text('{"format": "rise-config", "model": {"heads": 3}}')
    with pytest.raises(CheckpointError, match=r"rise-config\.json"):
        load_policy(path)


def test_legacy_ranges_cannot_override_a_recorded_normalisation(tmp_path):
    from rise_serve.model.checkpoint import checkpoint_processing, write_sidecar
    from rise_serve.model.config import ProcessingConfig, processing_preset

    _, path = _small_checkpoint(tmp_path, RiseConfig(obs_feature_dim=96, hidden_dim=96, nheads=2))
    assert checkpoint_processing(path, processing_preset("legacy-2024")) == processing_preset("legacy-2024")
    write_sidecar(tmp_path, RiseConfig(obs_feature_dim=96, hidden_dim=96, nheads=2), ProcessingConfig(), {})
    with pytest.raises(CheckpointError, match="legacy-ranges"):
        checkpoint_processing(path, processing_preset("legacy-2024"))


def test_the_export_cache_key_follows_rise_config():
    from rise_serve.export.cache import cache_key
    from rise_serve.export.exporter import ExportSettings

    assert cache_key("a" * 64, ExportSettings()) != cache_key("a" * 64, ExportSettings(), "b" * 64)
    assert cache_key("a" * 64, ExportSettings(), "b" * 64) != cache_key("a" * 64, ExportSettings(), "c" * 64)
