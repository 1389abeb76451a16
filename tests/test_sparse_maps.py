"""Kernel maps, coordinate sets and duplicate removal against plain-Python oracles, and the two
convolution strategies against each other (values, gradients, thread counts)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from rise_serve.model.batching import collate
from rise_serve.model.preprocess import Cloud
from rise_serve.model.sparse import (
    SparseConv3d,
    SparseTensor,
    conv,
    kernel_map,
    kernel_offsets,
    quantize,
    sparse_kernel,
)
from rise_serve.model.sparse import coords as coords_module
from rise_serve.model.sparse.coords import CoordinateManager
from rise_serve.model.sparse.flops import conv_flops, conv_work


def random_coords(seed: int, n: int = 400, span: int = 12, batches: int = 2) -> torch.Tensor:
    """Duplicated, negative and multi-sample voxel coordinates (batch, x, y, z)."""
    rng = np.random.default_rng(seed)
    c = np.concatenate([rng.integers(0, batches, (n, 1)), rng.integers(-span, span, (n, 3))], axis=1)
    return torch.from_numpy(c).long()


def unique_first(coords: torch.Tensor) -> torch.Tensor:
    seen: dict[tuple, int] = {}
    for i, row in enumerate(map(tuple, coords.tolist())):
        seen.setdefault(row, i)
    return torch.tensor(sorted(seen.values()))


@pytest.fixture
def compiled_maps():
    if not sparse_kernel.available():
        pytest.fail(sparse_kernel.NOT_BUILT)


@pytest.fixture
def no_grid(monkeypatch):
    """Force the sorted-key fallbacks that very large or very sparse bounding boxes take."""
    monkeypatch.setattr(coords_module, "DENSE_GRID_MAX_CELLS", 0)


def oracle_pairs(source: torch.Tensor, target: torch.Tensor, in_stride: int, kernel_size: int) -> set:
    rows = {tuple(c): i for i, c in enumerate(source.tolist())}
    pairs = set()
    for k, (dx, dy, dz) in enumerate(kernel_offsets(kernel_size).tolist()):
        for u, (b, x, y, z) in enumerate(target.tolist()):
            v = rows.get((b, x + dx * in_stride, y + dy * in_stride, z + dz * in_stride))
            if v is not None:
                pairs.add((k, v, u))
    return pairs


@pytest.mark.parametrize("grid", [True, False])
def test_duplicate_removal_keeps_first_occurrence(grid, request):
    if not grid:
        request.getfixturevalue("no_grid")
    coords = random_coords(0)
    q = quantize(coords)
    assert torch.equal(q.unique_rows, unique_first(coords))
    assert torch.equal(coords[q.unique_rows][q.inverse], coords)


@pytest.mark.parametrize("grid", [True, False])
def test_sparse_tensor_from_points_keeps_each_coordinates_first_row(grid, request):
    if not grid:
        request.getfixturevalue("no_grid")
    coords = random_coords(4)
    feats = torch.randn(len(coords), 3)
    x = SparseTensor.from_points(coords, feats)
    first = unique_first(coords)
    assert torch.equal(x.coords, coords[first]) and torch.equal(x.feats, feats[first])
    rows = x.manager.coordinates(1).lookup(x.manager.coordinates(1), torch.zeros(1, 3, dtype=torch.int64))
    assert torch.equal(rows[0], torch.arange(len(first)))  # the set finds each of its rows


@pytest.mark.parametrize("grid", [True, False])
@pytest.mark.parametrize(("in_stride", "out_stride"), [(1, 2), (1, 4), (2, 4)])
def test_strided_set_is_lexicographic_floor_and_inverse_points_into_it(grid, in_stride, out_stride, request):
    if not grid:
        request.getfixturevalue("no_grid")
    coords = random_coords(1)
    coords = coords[quantize(coords).unique_rows]
    manager = CoordinateManager(coords)
    if in_stride > 1:
        manager.strided(1, in_stride)
    source = manager.coordinates(in_stride).coords
    coarse, inverse = manager.strided(in_stride, out_stride)
    floored = source.clone()
    floored[:, 1:] = torch.div(floored[:, 1:], out_stride, rounding_mode="floor") * out_stride
    expected = sorted(set(map(tuple, floored.tolist())))
    assert coarse.coords.tolist() == [list(r) for r in expected]
    assert torch.equal(coarse.coords[inverse], floored)


@pytest.fixture
def torch_maps(monkeypatch):
    """Build kernel maps with torch where the compiled ones would be used."""
    monkeypatch.setattr(sparse_kernel, "available", lambda: False)


@pytest.fixture
def cuda_like_maps(torch_maps, monkeypatch):
    """Build maps as on CUDA: in torch, and without reading tables back to drop their empty offsets."""
    monkeypatch.setattr(kernel_map, "reads_back_free", lambda device: False)


PATHS = {
    "compiled": "compiled_maps",
    "torch": "torch_maps",
    "torch as on CUDA": "cuda_like_maps",
    "sorted keys": "no_grid",
}


# (3, 4): the coarse set's padded box reaches past the fine set's grid, so lookups leave the grid for a search
@pytest.mark.parametrize("path", list(PATHS))
@pytest.mark.parametrize(("kernel_size", "ratio"), [(3, 1), (3, 2), (2, 2), (1, 2), (1, 1), (3, 3), (3, 4)])
def test_kernel_maps_hold_exactly_the_present_pairs(path, kernel_size, ratio, request):
    request.getfixturevalue(PATHS[path])
    coords = random_coords(2)
    manager = CoordinateManager(coords[quantize(coords).unique_rows])
    manager.strided(1, 2)
    in_stride = 2  # offsets scale with the tensor stride
    target = manager.strided(in_stride, in_stride * ratio)[0].coords if ratio > 1 else manager.coordinates(2).coords
    if kernel_size == 1 and ratio > 1:
        manager.kernel_map(in_stride, in_stride * ratio, 3)  # the 1x1 map is then cut from the 3x3x3 one
    expected = oracle_pairs(manager.coordinates(in_stride).coords, target, in_stride, kernel_size)
    kmap = manager.kernel_map(in_stride, in_stride * ratio, kernel_size)
    got = {
        (k, v, u)
        for k, rows in kmap.blocks()
        for v, u in zip(kmap.in_rows[rows].tolist(), kmap.out_rows[rows].tolist(), strict=True)
    }
    assert got == expected and kmap.num_pairs == len(expected)
    table = manager.neighbour_table(in_stride, in_stride * ratio, kernel_size)
    from_table = {
        (k, int(v), u)
        for j, k in enumerate(table.offsets)
        for u, v in enumerate(table.neighbours[:, j].tolist())
        if v < table.num_in
    }
    assert from_table == expected


def test_tables_drop_empty_offsets_on_the_cpu_and_keep_them_where_reading_back_waits(monkeypatch):
    lattice = torch.tensor(list(itertools.product(range(0, 12, 3), repeat=3)))  # every third cell
    coords = torch.cat((torch.zeros(len(lattice), 1, dtype=torch.int64), lattice), 1)
    feats = torch.randn(len(coords), 8, dtype=torch.float64)
    kernel = torch.randn(27, 8, 5, dtype=torch.float64)
    pruned = SparseTensor.from_unique(coords, feats).manager.neighbour_table(1, 1, 3)
    monkeypatch.setattr(kernel_map, "reads_back_free", lambda device: False)
    kept = SparseTensor.from_unique(coords, feats).manager.neighbour_table(1, 1, 3)
    assert pruned.offsets == (13,) and kept.offsets == tuple(range(27))  # only the centre has neighbours
    for table in (pruned, kept):
        torch.testing.assert_close(conv.dense_conv(feats, table, kernel), feats @ kernel[13], rtol=0, atol=0)


def test_strategies_agree_in_value_and_gradient():
    coords = random_coords(3, n=300, span=6)
    coords = coords[quantize(coords).unique_rows]
    feats = torch.randn(len(coords), 16, dtype=torch.float64)
    results = {}
    for strategy in ("dense", "pairs"):
        torch.manual_seed(0)
        conv1 = SparseConv3d(16, 24, kernel_size=3, stride=2).double()
        conv2 = SparseConv3d(24, 4, kernel_size=3, stride=1).double()
        conv1.strategy = conv2.strategy = strategy
        x = feats.clone().requires_grad_(True)
        out = conv2(conv1(SparseTensor.from_unique(coords, x)))
        (out.feats**2).sum().backward()
        results[strategy] = (out.feats.detach(), x.grad, conv1.kernel.grad, conv2.kernel.grad)
    for a, b in zip(*results.values(), strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)


@pytest.fixture(scope="module")
def golden_cloud(golden) -> Cloud:
    return Cloud(feats=golden["cloud"], coords=golden["coords"])


def encode(encoder, cloud: Cloud, strategy: str = "auto", threads: int | None = None):
    for module in encoder.modules():
        if isinstance(module, SparseConv3d):
            module.strategy = strategy
    before = torch.get_num_threads()
    torch.set_num_threads(threads or before)
    try:
        with torch.inference_mode():
            return encoder(collate([cloud]), 1, [cloud.coords])
    finally:
        torch.set_num_threads(before)
        for module in encoder.modules():
            if isinstance(module, SparseConv3d):
                module.strategy = "auto"


def test_encoder_strategies_and_thread_counts_give_the_same_tokens(golden_policy, golden_cloud):
    encoder = golden_policy.sparse_encoder
    reference = encode(encoder, golden_cloud, "dense", threads=1)
    for strategy, threads in itertools.product(("pairs", "auto"), (1, 2)):
        tokens = encode(encoder, golden_cloud, strategy, threads)
        assert torch.equal(tokens.pos, reference.pos) and torch.equal(tokens.padding_mask, reference.padding_mask)
        torch.testing.assert_close(tokens.tokens, reference.tokens, atol=1e-6, rtol=0)


def test_conv_work_counts_the_present_pairs(golden_policy, golden_cloud):
    work = conv_work(golden_policy.sparse_encoder.cloud_encoder, collate([golden_cloud]))
    stem = work[0]
    coords = collate([golden_cloud]).coords
    assert stem.num_pairs == len(oracle_pairs(coords, coords, 1, 3))
    assert stem.flops == conv_flops(stem.num_pairs, 6, 64) == 2 * stem.num_pairs * 6 * 64
    assert [w.name for w in work][:2] == ["conv1", "layer1.0.conv1"]
    assert len(work) == 14 and all(0 < w.fill <= 1 for w in work)
    assert sum(w.flops for w in work) < 0.45 * sum(w.dense_flops for w in work)  # maps are 26-49 % full


def test_the_encoder_as_cuda_runs_it_gives_the_same_tokens(golden_policy, golden_cloud, monkeypatch):
    reference = encode(golden_policy.sparse_encoder, golden_cloud, "dense")
    monkeypatch.setattr(sparse_kernel, "available", lambda: False)  # torch maps, every table kept whole
    monkeypatch.setattr(kernel_map, "reads_back_free", lambda device: False)
    tokens = encode(golden_policy.sparse_encoder, golden_cloud, "dense")
    assert torch.equal(tokens.pos, reference.pos) and torch.equal(tokens.padding_mask, reference.padding_mask)
    torch.testing.assert_close(tokens.tokens, reference.tokens, atol=1e-6, rtol=0)


def test_the_encoder_refuses_batch_indices_beyond_its_batch_size(golden_policy, golden_cloud):
    cloud = collate([golden_cloud, golden_cloud])
    with torch.inference_mode(), pytest.raises(ValueError, match="beyond batch_size=1"):
        golden_policy.sparse_encoder(cloud, 1)
