"""The sparse encoder trains: gradients through gather/scatter are right and batch norm runs in train mode."""

from __future__ import annotations

import numpy as np
import torch

from rise_serve.model.sparse import SparseBatchNorm, SparseConv3d, SparsePool3d, SparseTensor


def _random_sparse(seed: int, n: int = 60, channels: int = 3, dtype=torch.float64) -> SparseTensor:
    rng = np.random.default_rng(seed)
    coords = np.unique(rng.integers(-4, 5, (n, 3)), axis=0)
    batch = rng.integers(0, 2, len(coords))
    rows = np.unique(np.column_stack([batch, coords]), axis=0)
    feats = torch.tensor(rng.standard_normal((len(rows), channels)), dtype=dtype, requires_grad=True)
    return SparseTensor.from_unique(torch.from_numpy(rows), feats)


def test_conv_and_pool_gradients_match_finite_differences():
    """gradcheck compares autograd with numerical derivatives: an independent check of every backward."""
    x = _random_sparse(0)
    for layer in (
        SparseConv3d(3, 4, kernel_size=3, stride=1).double(),
        SparseConv3d(3, 4, kernel_size=3, stride=2).double(),
        SparseConv3d(3, 4, kernel_size=1, stride=2).double(),
        SparseConv3d(3, 4, kernel_size=1, stride=1, bias=True).double(),
        SparsePool3d(kernel_size=2, stride=2, mode="sum"),
    ):
        names = [name for name, _ in layer.named_parameters()]

        def run(feats, *weights, layer=layer, names=names):
            return torch.func.functional_call(
                layer, dict(zip(names, weights, strict=True)), (x.with_feats(feats),)
            ).feats

        inputs = (x.feats, *[p.detach().clone().requires_grad_(True) for p in layer.parameters()])
        assert torch.autograd.gradcheck(run, inputs, eps=1e-6, atol=1e-6), layer


def test_batch_norm_uses_batch_statistics_and_updates_running_ones():
    x = _random_sparse(1, n=200, channels=5, dtype=torch.float32)
    bn = SparseBatchNorm(5, momentum=0.02).train()
    out = bn(x).feats
    np.testing.assert_allclose(out.mean(0).detach(), 0, atol=1e-5)
    np.testing.assert_allclose(out.var(0, unbiased=False).detach(), 1, atol=1e-3)
    feats = x.feats.detach()
    # running = (1 - m) * running + m * batch statistic (unbiased variance), from 0 and 1
    np.testing.assert_allclose(bn.bn.running_mean, 0.02 * feats.mean(0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(bn.bn.running_var, 0.98 + 0.02 * feats.var(0, unbiased=True), rtol=1e-5)
    assert int(bn.bn.num_batches_tracked) == 1
    bn.eval()
    assert not torch.allclose(bn(x).feats, out), "eval mode normalises with the running statistics"
