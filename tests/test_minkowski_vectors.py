"""The pure-torch sparse ops against vectors made by the real MinkowskiEngine 0.5.4."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rise_serve.model.sparse import (
    SparseBatchNorm,
    SparseConv3d,
    SparsePool3d,
    SparseReLU,
    SparseTensor,
    average_duplicates,
    global_avg_pool,
    kernel_offsets,
    quantize,
)

VARIANTS = ["single", "batch"]


def load(shared, name):
    return np.load(shared / "data" / "minkowski" / f"{name}.npz")


def rows_by_coordinate(ours: torch.Tensor, reference: np.ndarray) -> list[int]:
    """Row permutation of `ours` that lines it up with `reference` (strided outputs come in hash order in ME)."""
    index = {tuple(r): i for i, r in enumerate(ours.tolist())}
    assert len(index) == len(reference), "coordinate sets differ in size"
    return [index[tuple(r)] for r in reference.tolist()]


def sparse(coords, feats) -> SparseTensor:
    return SparseTensor.from_unique(torch.from_numpy(coords).long(), torch.from_numpy(feats))


@pytest.mark.parametrize("kernel_size", [1, 2, 3])
def test_offset_tables(shared, kernel_size):
    if kernel_size == 1:
        expected = np.zeros((1, 3), dtype=np.int64)
    else:
        expected = np.load(shared / "data" / "minkowski" / f"offsets_k{kernel_size}.npy")
    assert np.array_equal(kernel_offsets(kernel_size).numpy(), expected)


STRATEGIES = ["dense", "pairs"]


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("name", ["conv_k3_s1", "conv_k3_s2", "conv_k2_s2", "conv_k1_s1"])
def test_convolution(shared, name, variant, strategy):
    d = load(shared, f"{name}_{variant}")
    k, s = int(d["kernel_size"]), int(d["stride"])
    for suffix, dtype, atol in (("_f64", torch.float64, 1e-12), ("", torch.float32, 2e-6)):
        conv = SparseConv3d(4, 8, kernel_size=k, stride=s).to(dtype)
        conv.strategy = strategy
        assert tuple(conv.kernel.shape) == tuple(d["kernel_me_native_shape"])
        with torch.no_grad():
            conv.kernel.copy_(torch.from_numpy(d["kernel" + suffix]).reshape(conv.kernel.shape))
        out = conv(sparse(d["in_C"], d["in_F" + suffix]))
        assert out.stride == int(d["out_tensor_stride"][0])
        if s == 1:
            # stride 1 keeps the input coordinate map, rows in the same order
            assert np.array_equal(out.coords.numpy(), d["out_C"])
            perm = list(range(len(d["out_C"])))
        else:
            perm = rows_by_coordinate(out.coords, d["out_C"])
        np.testing.assert_allclose(out.feats.detach().numpy()[perm], d["out_F" + suffix], atol=atol, rtol=0)


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize("variant", VARIANTS)
def test_chain_scales_offsets_by_tensor_stride(shared, variant, strategy):
    d = load(shared, f"conv_chain_k2s2_k3s1_{variant}")
    conv1 = SparseConv3d(4, 8, kernel_size=2, stride=2).double()
    conv2 = SparseConv3d(8, 8, kernel_size=3, stride=1).double()
    conv1.strategy = conv2.strategy = strategy
    with torch.no_grad():
        conv1.kernel.copy_(torch.from_numpy(d["kernel1_f64"]))
        conv2.kernel.copy_(torch.from_numpy(d["kernel2_f64"]))
    mid = conv1(sparse(d["in_C"], d["in_F_f64"]))
    out = conv2(mid)
    assert out.stride == int(d["out_tensor_stride"][0]) == 2
    perm = rows_by_coordinate(mid.coords, d["mid_C"])
    np.testing.assert_allclose(mid.feats.detach().numpy()[perm], d["mid_F_f64"], atol=1e-12, rtol=0)
    perm = rows_by_coordinate(out.coords, d["out_C"])
    np.testing.assert_allclose(out.feats.detach().numpy()[perm], d["out_F_f64"], atol=1e-12, rtol=0)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("mode", ["sum", "avg", "max"])
def test_pooling(shared, mode, variant):
    d = load(shared, f"pool_{mode}_k2_s2_{variant}")
    pool = SparsePool3d(kernel_size=2, stride=2, mode=mode)
    for suffix, atol in (("_f64", 1e-12), ("", 1e-6)):
        out = pool(sparse(d["in_C"], d["in_F" + suffix]))
        perm = rows_by_coordinate(out.coords, d["out_C"])
        np.testing.assert_allclose(out.feats.numpy()[perm], d["out_F" + suffix], atol=atol, rtol=0)


@pytest.mark.parametrize("variant", VARIANTS)
def test_batch_norm_eval(shared, variant):
    d = load(shared, f"batchnorm_eval_{variant}")
    bn = SparseBatchNorm(4, eps=float(d["eps"]), momentum=float(d["momentum"])).eval()
    with torch.no_grad():
        for name in ("weight", "bias", "running_mean", "running_var"):
            getattr(bn.bn, name).copy_(torch.from_numpy(d[name]))
        out = bn(sparse(d["in_C"], d["in_F"]))
    assert np.array_equal(out.coords.numpy(), d["out_C"])
    np.testing.assert_allclose(out.feats.numpy(), d["out_F"], atol=1e-6, rtol=0)


@pytest.mark.parametrize("variant", VARIANTS)
def test_relu_exact(shared, variant):
    d = load(shared, f"relu_{variant}")
    out = SparseReLU()(sparse(d["in_C"], d["in_F"]))
    assert np.array_equal(out.feats.numpy(), d["out_F"])


@pytest.mark.parametrize("variant", VARIANTS)
def test_global_average_pooling(shared, variant):
    d = load(shared, f"global_avg_pool_{variant}")
    x = sparse(d["in_C"], d["in_F_f64"])
    np.testing.assert_allclose(global_avg_pool(x, len(d["out_C"])).numpy(), d["out_F_f64"], atol=1e-12, rtol=0)


@pytest.mark.parametrize("name", ["sparse_quantize", "sparse_quantize_voxel0.02"])
def test_duplicate_removal_keeps_first_occurrence(shared, name):
    d = load(shared, name)
    # ME's sparse_quantize floors in the points' dtype (float32); RISE itself truncates, upstream of this step.
    discrete = np.floor(d["points"] / d["voxel_size"]).astype(np.int32)
    assert np.array_equal(discrete, d["discrete_coords"])
    coords = torch.from_numpy(np.concatenate([np.zeros((len(discrete), 1), np.int32), discrete], 1)).long()
    q = quantize(coords)
    assert np.array_equal(q.unique_rows.numpy(), d["unique_map"])
    assert np.array_equal(q.inverse.numpy(), d["inverse_map"])
    assert np.array_equal(discrete[q.unique_rows.numpy()], d["q_coords"])
    assert np.array_equal(d["features"][q.unique_rows.numpy()], d["q_feats"])
    if "st_default_F" in d:
        assert np.array_equal(coords[q.unique_rows].numpy(), d["st_default_C"])
        assert np.array_equal(d["features"][q.unique_rows.numpy()], d["st_default_F"])
    averaged = average_duplicates(torch.from_numpy(d["features"]), q)
    assert np.array_equal(coords[q.unique_rows].numpy(), d["st_unweighted_average_C"])
    np.testing.assert_allclose(averaged.numpy(), d["st_unweighted_average_F"], atol=1e-6, rtol=0)


@pytest.mark.parametrize("variant", VARIANTS)
def test_per_sample_decomposition(shared, variant):
    """Each sample's rows (ME returns them in hash order; compare as sets) at stride 1 and 2."""
    d = load(shared, f"decomposition_{variant}")
    x = sparse(d["C"], d["F"])
    pooled = SparsePool3d(2, 2, "max")(x)
    for b in range(int(d["C"][:, 0].max()) + 1):
        mine = x.coords.numpy()[x.coords.numpy()[:, 0] == b][:, 1:]
        assert sorted(map(tuple, mine.tolist())) == sorted(map(tuple, d[f"dec_C_{b}"].tolist()))
        ref_pool = d["pool_out_C"][d[f"pool_out_perm_{b}"]]
        mine_pool = pooled.coords.numpy()[pooled.coords.numpy()[:, 0] == b]
        assert sorted(map(tuple, mine_pool.tolist())) == sorted(map(tuple, ref_pool.tolist()))
