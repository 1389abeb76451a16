"""The compiled sparse kernels (model/sparse/sparse_kernel.c): kernel maps equal torch's, pair
for pair and in order, and the direct convolution against MinkowskiEngine's vectors, float64 and
the dense gather."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from rise_serve.model.batching import collate
from rise_serve.model.preprocess import Cloud
from rise_serve.model.sparse import SparseConv3d, SparseTensor, conv, quantize, sparse_kernel
from rise_serve.model.sparse.coords import CoordinateManager, CoordinateSet
from rise_serve.model.sparse.kernel_map import NeighbourTable

MAPS = [(1, 1, 3), (1, 2, 3), (1, 2, 1), (2, 2, 3), (2, 4, 3), (2, 4, 2), (4, 4, 3), (4, 8, 3), (8, 8, 3)]


def test_the_compiled_sparse_kernels_are_built():
    # an install without a C compiler falls back to torch; CI must not pass on the fallback alone
    assert sparse_kernel.available(), sparse_kernel.NOT_BUILT


def random_set(seed: int, n: int, span: int, batches: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    coords = np.concatenate([rng.integers(0, batches, (n, 1)), rng.integers(-span, span, (n, 3))], axis=1)
    coords = torch.from_numpy(coords).long()
    return coords[quantize(coords).unique_rows]


def every_map(coords: torch.Tensor) -> tuple[dict, dict]:
    manager = CoordinateManager(coords)
    maps = {key: manager.kernel_map(*key) for key in MAPS}
    tables = {key: manager.neighbour_table(*key) for key in MAPS}
    return maps, tables


def assert_same_maps(compiled: tuple[dict, dict], reference: tuple[dict, dict]) -> None:
    for key, kmap in compiled[0].items():
        expected = reference[0][key]
        for field in dataclasses.fields(kmap):
            a, b = getattr(kmap, field.name), getattr(expected, field.name)
            same = torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b
            assert same, f"map {key}: {field.name} differs"
    for key, table in compiled[1].items():
        expected = reference[1][key]
        assert table.offsets == expected.offsets and table.num_in == expected.num_in, f"table {key}"
        assert torch.equal(table.neighbours, expected.neighbours), f"table {key}"


@pytest.mark.parametrize(("seed", "n", "span", "batches"), [(0, 400, 12, 2), (1, 3000, 20, 3), (2, 5, 2, 1)])
def test_compiled_maps_are_torchs_pair_for_pair_and_in_order(monkeypatch, seed, n, span, batches):
    # the pair order decides the order of each output's sums, so equal sets of pairs are not enough
    coords = random_set(seed, n, span, batches)
    compiled = every_map(coords)
    monkeypatch.setattr(sparse_kernel, "available", lambda: False)
    assert_same_maps(compiled, every_map(coords))


def test_compiled_maps_on_the_golden_cloud(monkeypatch, golden):
    cloud = Cloud(feats=golden["cloud"], coords=golden["coords"])
    coords = collate([cloud]).coords
    compiled = every_map(coords)
    monkeypatch.setattr(sparse_kernel, "available", lambda: False)
    assert_same_maps(compiled, every_map(coords))


def set_structures(coords: torch.Tensor) -> list[torch.Tensor]:
    """Everything duplicate removal and three coarsenings build: rows, grids, inverses."""
    found = CoordinateSet.first_occurrences(coords)
    assert found is not None
    unique, first = found
    out = [unique.coords, unique._grid, unique.linear(), first]
    manager = CoordinateManager(unique.coords, base=unique)
    for stride in (2, 4, 8):
        coarse, inverse = manager.strided(stride // 2, stride)
        out += [coarse.coords, coarse._grid, inverse]
    return out


@pytest.mark.parametrize(("seed", "n", "span", "batches"), [(0, 400, 12, 2), (3, 5000, 30, 2), (4, 1, 1, 1)])
def test_compiled_duplicate_removal_and_coarsening_are_torchs(monkeypatch, seed, n, span, batches):
    rng = np.random.default_rng(seed)
    coords = np.concatenate([rng.integers(0, batches, (n, 1)), rng.integers(-span, span, (n, 3))], axis=1)
    coords = torch.from_numpy(coords).long()  # with duplicates: the first of each must survive
    calls: list[str] = []
    for name in ("first_occurrences", "coarse_cells"):  # both paths agree, so show which one ran
        original = getattr(sparse_kernel, name)
        monkeypatch.setattr(sparse_kernel, name, lambda *a, _f=original, _n=name: calls.append(_n) or _f(*a))
    compiled = set_structures(coords)
    assert calls == ["first_occurrences", "coarse_cells", "coarse_cells", "coarse_cells"]
    monkeypatch.setattr(sparse_kernel, "available", lambda: False)
    for a, b in zip(compiled, set_structures(coords), strict=True):
        assert torch.equal(a, b)


def test_compiled_sum_pooling_is_index_add(golden):
    cloud = Cloud(feats=golden["cloud"], coords=golden["coords"])
    x = collate([cloud])
    coarse, inverse = x.manager.strided(1, 2)
    feats = torch.randn(len(x.feats), 64)
    expected = feats.new_zeros(len(coarse), 64).index_add_(0, inverse, feats)
    before = torch.get_num_threads()
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            assert torch.equal(sparse_kernel.sum_pool(feats, inverse, len(coarse)), expected)
    finally:
        torch.set_num_threads(before)


def test_a_query_outside_the_grid_is_refused():
    grid = torch.tensor([0, 1, 2, 3], dtype=torch.int64)
    with pytest.raises(IndexError, match="outside"):
        sparse_kernel.grid_pairs(grid, torch.tensor([1, 3]), torch.tensor([0, 1]), 4)
    with pytest.raises(IndexError, match="outside"):
        sparse_kernel.grid_table(grid, torch.tensor([0]), torch.tensor([-1]))
    with pytest.raises(IndexError, match="outside"):
        sparse_kernel.first_occurrences(torch.tensor([0, 4]), 4)
    with pytest.raises(IndexError, match="outside"):
        sparse_kernel.sum_pool(torch.zeros(2, 16), torch.tensor([0, 2]), 2)


def padded(kernel: torch.Tensor, width: int) -> torch.Tensor:
    """The kernel with zero output columns up to `width` (the compiled kernel takes multiples of 16)."""
    return torch.cat((kernel, kernel.new_zeros(*kernel.shape[:-1], width - kernel.shape[-1])), dim=-1)


@pytest.fixture
def dense_refused(monkeypatch):
    """Fail if a `direct` convolution fell back to the dense gather instead of running the C kernel."""

    def refuse(*_):
        raise AssertionError("the direct convolution fell back to the dense gather")

    monkeypatch.setattr(conv, "dense_conv", refuse)


@pytest.mark.parametrize("variant", ["single", "batch"])
@pytest.mark.parametrize("name", ["conv_k3_s1", "conv_k3_s2", "conv_k2_s2"])
def test_direct_convolution_matches_minkowski_engine(shared, name, variant, dense_refused):
    d = np.load(shared / "data" / "minkowski" / f"{name}_{variant}.npz")
    k, s = int(d["kernel_size"]), int(d["stride"])
    layer = SparseConv3d(4, sparse_kernel.LANES, kernel_size=k, stride=s)
    layer.strategy = "direct"
    with torch.no_grad():
        official = torch.from_numpy(d["kernel"]).reshape(-1, 4, 8)
        layer.kernel.copy_(padded(official, sparse_kernel.LANES))
        x = SparseTensor.from_unique(torch.from_numpy(d["in_C"]).long(), torch.from_numpy(d["in_F"]))
        out = layer(x)
    index = {tuple(r): i for i, r in enumerate(out.coords.tolist())}
    rows = [index[tuple(r)] for r in d["out_C"].tolist()]
    np.testing.assert_allclose(out.feats.numpy()[rows, :8], d["out_F"], atol=2e-6, rtol=0)
    assert not out.feats[:, 8:].any()  # the zero columns stay zero


@pytest.mark.parametrize(("c_in", "c_out"), [(1, 16), (3, 48), (6, 64), (7, 80), (6, 128)])
def test_direct_convolution_against_float64(c_in, c_out):
    # 64-wide blocks and the 16-wide tail; absent neighbours (the padding row) contribute nothing
    generator = torch.Generator().manual_seed(c_in * 1000 + c_out)
    num_in, num_out, volume = 50, 37, 27
    feats = torch.randn(num_in, c_in, generator=generator)
    neighbours = torch.randint(0, num_in + 1, (num_out, volume), generator=generator)
    neighbours[:, 5] = num_in  # one offset absent everywhere, one row with no neighbour at all
    neighbours[3] = num_in
    kernel = torch.randn(volume, c_in, c_out, generator=generator)
    out = sparse_kernel.gather_conv(feats, neighbours, kernel)
    padded_feats = torch.cat((feats, feats.new_zeros(1, c_in))).double()
    expected = torch.einsum("ujc,jco->uo", padded_feats[neighbours], kernel.double())
    torch.testing.assert_close(out.double(), expected, atol=1e-5, rtol=1e-5)
    assert not out[3].any()
    table = NeighbourTable(neighbours, tuple(range(volume)), num_in)
    torch.testing.assert_close(out, conv.dense_conv(feats, table, kernel), atol=1e-5, rtol=1e-5)


def test_direct_falls_back_to_the_dense_gather_where_the_kernel_does_not_apply(monkeypatch):
    # gradients, float64, widths that are not multiples of 16, an install without the kernel; the
    # two agree bit for bit where both run, so only a refusing kernel shows which one ran
    def refuse(*_):
        raise AssertionError("the compiled kernel ran where it does not apply")

    monkeypatch.setattr(sparse_kernel, "gather_conv", refuse)
    generator = torch.Generator().manual_seed(7)
    feats = torch.randn(30, 6, generator=generator)
    table = NeighbourTable(torch.randint(0, 31, (20, 27), generator=generator), tuple(range(27)), 30)
    kernel = torch.randn(27, 6, 64, generator=generator)
    cases = [
        (feats.requires_grad_(True), kernel),
        (feats.detach().double(), kernel.double()),
        (feats.detach(), kernel[..., :40]),
    ]
    for x, w in cases:
        assert not sparse_kernel.takes(x, w)
        assert torch.equal(conv.direct_conv(x, table, w), conv.dense_conv(x, table, w))
    monkeypatch.setattr(sparse_kernel, "available", lambda: False)
    assert not sparse_kernel.takes(feats.detach(), kernel)
    out = conv.direct_conv(feats.detach(), table, kernel)
    assert torch.equal(out, conv.dense_conv(feats.detach(), table, kernel))


def test_auto_runs_the_stem_through_the_compiled_kernel(golden_policy, golden, monkeypatch):
    cloud = Cloud(feats=golden["cloud"], coords=golden["coords"])
    calls = []
    compiled = sparse_kernel.gather_conv
    monkeypatch.setattr(sparse_kernel, "gather_conv", lambda *a: calls.append(a[0].shape) or compiled(*a))
    x = collate([cloud])
    with torch.inference_mode():
        golden_policy.sparse_encoder(x, 1, [cloud.coords])
    assert calls == [torch.Size([len(x.feats), 6])]  # the 6-channel stem only


def torch_pair_conv(monkeypatch, feats, kmap, kernel) -> torch.Tensor:
    with monkeypatch.context() as patch:
        patch.setattr(sparse_kernel, "available", lambda: False)
        return conv.pair_conv(feats, kmap, kernel)


@pytest.mark.parametrize("c_out", [64, 128])  # one column block: the team splits rows; two: columns
@pytest.mark.parametrize("key", [(1, 1, 3), (1, 2, 3), (2, 2, 3), (1, 2, 1)])
def test_compiled_pair_convolution_is_torchs_at_any_thread_count(monkeypatch, golden, key, c_out):
    # the stride-1 map's mirrored half has output rows out of order: a split by rows must not
    # assume they ascend (it did, and lost sums at 2 threads only)
    cloud = Cloud(feats=golden["cloud"], coords=golden["coords"])
    x = collate([cloud])
    x.manager.strided(1, 2)
    source = 2 if key[0] == 2 else 1
    generator = torch.Generator().manual_seed(c_out)
    feats = torch.randn(len(x.manager.coordinates(source)), 32, generator=generator)
    kmap = x.manager.kernel_map(*key)
    kernel = torch.randn(kmap.kernel_volume, 32, c_out, generator=generator) / 16
    expected = torch_pair_conv(monkeypatch, feats, kmap, kernel)
    exact = torch.zeros(kmap.num_out, c_out, dtype=torch.float64)
    for offset, rows in kmap.blocks():
        products = feats.double()[kmap.in_rows[rows]] @ kernel.double()[offset]
        exact.index_add_(0, kmap.out_rows[rows], products)
    before = torch.get_num_threads()
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            with torch.inference_mode():
                out = conv.pair_conv(feats, kmap, kernel)
            torch.testing.assert_close(out, expected, atol=2e-5, rtol=1e-5)
            torch.testing.assert_close(out.double(), exact, atol=2e-5, rtol=1e-5)
            if threads == 1:
                single = out
            assert torch.equal(out, single), f"{threads} threads changed the sums"
    finally:
        torch.set_num_threads(before)


def test_the_compiled_pair_convolution_runs_where_it_applies(monkeypatch, golden):
    cloud = Cloud(feats=golden["cloud"], coords=golden["coords"])
    x = collate([cloud])
    kmap = x.manager.kernel_map(1, 1, 3)
    feats = torch.randn(len(x.feats), 32)
    calls = []
    compiled = sparse_kernel.pair_conv
    monkeypatch.setattr(sparse_kernel, "pair_conv", lambda *a: calls.append(1) or compiled(*a))
    with torch.inference_mode():
        conv.pair_conv(feats, kmap, torch.randn(27, 32, 64))  # runs it
        conv.pair_conv(feats, kmap, torch.randn(27, 32, 48))  # 48 columns: torch
        conv.pair_conv(feats.double(), kmap, torch.randn(27, 32, 64, dtype=torch.float64))  # float64: torch
    weights = torch.randn(27, 32, 64, requires_grad=True)
    conv.pair_conv(feats, kmap, weights).sum().backward()  # training: torch, with gradients
    assert calls == [1] and weights.grad is not None and weights.grad.abs().sum() > 0


def test_rows_outside_the_features_are_refused_before_any_is_read():
    # the maps come from our own coordinate sets; a wrong one must raise, not read past an array
    feats, kernel = torch.randn(4, 8), torch.randn(27, 8, 64)
    blocks = [(0, slice(0, 2))]
    with pytest.raises(IndexError, match="outside"):
        sparse_kernel.pair_conv(feats, torch.tensor([0, 4]), torch.tensor([0, 1]), blocks, [0], kernel, 2)
    with pytest.raises(IndexError, match="outside"):
        sparse_kernel.pair_conv(feats, torch.tensor([0, 1]), torch.tensor([0, 2]), blocks, [0], kernel, 2)
    with pytest.raises(ValueError, match="refused"):
        sparse_kernel.pair_conv(feats, torch.tensor([0, 1]), torch.tensor([0, 1]), [(27, slice(0, 2))], [0], kernel, 2)
    with pytest.raises(IndexError, match="outside"):
        sparse_kernel.gather_conv(feats, torch.tensor([[0, 5]]), torch.randn(2, 8, 16))
    weights = torch.randn(2, 8, 16)
    out = sparse_kernel.gather_conv(feats, torch.tensor([[0, 4]]), weights)  # 4 = len(feats): absent
    torch.testing.assert_close(out, feats[:1] @ weights[0])
