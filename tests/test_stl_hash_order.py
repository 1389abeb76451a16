"""The vectorised libstdc++ unordered_map order against a literal transcription of its rules."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from rise_serve.model import voxel_kernel
from rise_serve.model.stl_hash_order import LIBSTDCXX_BUCKET_COUNTS, MAX_KEYS, hash_eigen3, unordered_map_order

MASK = (1 << 64) - 1


def literal_order(hashes: list[int]) -> list[int]:
    """libstdc++ `_Hashtable` (unique keys) step by step: one singly linked list, `buckets[b]`
    = the node before bucket b's first node (BEFORE = the list head's anchor), rehashes that
    walk the old list. Returns the insertion ranks in iteration order."""
    BEFORE = -1
    nxt = [None] * len(hashes)
    head = None  # _M_before_begin._M_nxt
    buckets: list = [None]
    counts = iter(LIBSTDCXX_BUCKET_COUNTS[1:])
    capacity = 0  # a default-constructed table grows before its first insertion

    def link_after(prev, node):
        nonlocal head
        if prev == BEFORE:
            nxt[node], head = head, node
        else:
            nxt[node], nxt[prev] = nxt[prev], node

    for node, h in enumerate(hashes):
        if node + 1 > capacity:  # rehash: walk the old list into an empty bucket array
            capacity = next(counts)
            buckets, p, head, front_bucket = [None] * capacity, head, None, 0
            while p is not None:
                following, b = nxt[p], hashes[p] % capacity
                if buckets[b] is None:
                    link_after(BEFORE, p)
                    buckets[b] = BEFORE
                    if nxt[p] is not None:
                        buckets[front_bucket] = p
                    front_bucket = b
                else:
                    link_after(buckets[b], p)
                p = following
        b = h % capacity
        if buckets[b] is not None:
            link_after(buckets[b], node)
        else:
            link_after(BEFORE, node)
            if nxt[node] is not None:
                buckets[hashes[nxt[node]] % capacity] = node
            buckets[b] = BEFORE
    order, p = [], head
    while p is not None:
        order.append(p)
        p = nxt[p]
    return order


@pytest.mark.parametrize(
    ("n", "distinct_hashes"),
    [(1, None), (14, None), (6_000, None), (3_000, 40)],  # 40 hash values: long bucket runs
)
def test_closed_form_matches_the_step_by_step_table(n, distinct_hashes):
    rng = np.random.default_rng(n)
    if distinct_hashes is None:
        hashes = rng.integers(0, 2**63, size=n, dtype=np.uint64) * np.uint64(2) + np.uint64(1)
    else:
        hashes = rng.integers(0, distinct_hashes, size=n).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
    expected = literal_order([int(h) for h in hashes])
    assert sorted(expected) == list(range(n))
    assert unordered_map_order(hashes).tolist() == expected


def test_bucket_counts_are_the_measured_schedule(shared):
    # shared/tools/open3d-order/rehash_schedule.txt: "elements_after_insert bucket_count",
    # written by schedule.cpp against libstdc++; each growth happens one key past the count.
    lines = (shared / "tools" / "open3d-order" / "rehash_schedule.txt").read_text().split("\n")[1:]
    measured = [tuple(int(v) for v in line.split()) for line in lines if line.strip()]
    assert [b for _, b in measured] == list(LIBSTDCXX_BUCKET_COUNTS[: len(measured)])
    assert all(e == previous + 1 for (e, _), previous in zip(measured[2:], LIBSTDCXX_BUCKET_COUNTS[1:], strict=False))


def python_hash(values: tuple[int, int, int]) -> int:
    seed = 0
    for e in values:
        seed ^= ((e & MASK) + 0x9E3779B9 + ((seed << 6) & MASK) + (seed >> 2)) & MASK
    return seed


def test_hash_eigen_matches_arbitrary_precision_arithmetic():
    rng = np.random.default_rng(0)
    index = rng.integers(-(2**31), 2**31, size=(3, 500))
    index[:, :4] = [[0, -1, 2**31 - 1, -(2**31)]] * 3  # sign extension of negative indices
    expected = [python_hash(tuple(int(v) for v in column)) for column in index.T]
    assert hash_eigen3(*index).tolist() == expected


@pytest.mark.parametrize("n", [1, 12, 13, 14, 29, 30, 3_000, 60_000])  # around growths; 60 k: 13 rehashes
def test_the_compiled_replay_walks_the_table_the_same_way(n):
    # model/voxel_kernel.c replays the table node by node (its own linked list, as literal_order
    # does); the closed form sorts per growth segment: two independent routes to open3d's order
    rng = np.random.default_rng(n)
    grid = SimpleNamespace(ny=301, nz=257)  # open3d_row_order reads only the packing of the keys
    keys = rng.choice(400 * grid.ny * grid.nz, size=n, replace=False).astype(np.int64)
    rest, iz = np.divmod(keys, grid.nz)
    ix, iy = np.divmod(rest, grid.ny)
    hashes = hash_eigen3(ix, iy, iz)
    compiled = voxel_kernel.open3d_row_order(keys, grid).tolist()
    assert compiled == unordered_map_order(hashes).tolist()
    if n <= 3_000:
        assert compiled == literal_order([int(h) for h in hashes])


def test_the_compiled_replay_refuses_more_keys_than_the_schedule():
    with pytest.raises(ValueError, match="--preprocess open3d"):
        voxel_kernel.open3d_row_order(np.broadcast_to(np.int64(0), (MAX_KEYS + 1,)), SimpleNamespace(ny=1, nz=1))
