"""Iteration order of open3d's voxel hash map, replayed in numpy.

open3d's `voxel_down_sample` emits its voxels in the iteration order of a
`std::unordered_map<Eigen::Vector3i, ..., hash_eigen>`. On Linux that is libstdc++'s
`_Hashtable`, whose order is deterministic (see shared/tools/open3d-order/README.md):

* every node sits in one singly linked list; a bucket's nodes are contiguous in it;
* a key whose bucket already has nodes goes first in that bucket's run;
* a key whose bucket is empty goes to the front of the whole list;
* before the insertion that would exceed the bucket count, the table grows to the next
  bucket count of libstdc++'s prime rehash policy, and the rehash walks the old list in
  order applying the same two rules to the new, empty bucket array.

So after a rehash the list equals "insert the old list, in order, into an empty table",
and until the next rehash new keys follow the same rules. Inserting a sequence into an
empty table has a closed form: runs (buckets) ordered by their first insertion, latest
first, and within a run the keys latest first. Each growth segment is therefore one sort.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LIBSTDCXX_BUCKET_COUNTS", "MAX_KEYS", "check_key_count", "hash_eigen3", "unordered_map_order"]

# Bucket counts a default-constructed libstdc++ unordered_map passes through (max load
# factor 1), measured with shared/tools/open3d-order/schedule.cpp on libstdc++ 6.0.30. The
# rehash policy lives in libstdc++.so (open3d's wheel links the system one) and has been the
# same prime list since GCC 5. The table holds `count` keys before it grows to the next one.
LIBSTDCXX_BUCKET_COUNTS: tuple[int, ...] = (
    1,
    13,
    29,
    59,
    127,
    257,
    541,
    1109,
    2357,
    5087,
    10273,
    20753,
    42043,
    85229,
    172933,
    351061,
    712697,
    1447153,
    2938679,
    5967347,
    12117689,
    24607243,
    49969847,
    101473717,
)
MAX_KEYS = LIBSTDCXX_BUCKET_COUNTS[-1]  # beyond this the growth schedule was not measured

_GOLDEN = np.uint64(0x9E3779B9)


def hash_eigen3(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
    """open3d's `hash_eigen` of int32 voxel indices (boost-style hash_combine, uint64 [N]).

    `std::hash<int>` is the value converted to size_t, which sign-extends a negative index;
    int64 -> uint64 views do the same. numpy uint64 arithmetic wraps like size_t.
    """
    seed = np.zeros(len(ix), dtype=np.uint64)
    for e in (ix, iy, iz):
        value = np.asarray(e, dtype=np.int64).view(np.uint64)
        seed ^= value + _GOLDEN + (seed << np.uint64(6)) + (seed >> np.uint64(2))
    return seed


def unordered_map_order(hashes: np.ndarray) -> np.ndarray:
    """Iteration order of a map into which keys with these hashes were inserted in order.

    hashes: uint64 [n], the i-th distinct key's hash (keys in first-insertion order).
    Returns int64 [n]: insertion ranks in the order the map iterates them.
    """
    n = len(hashes)
    check_key_count(n)
    order = np.zeros(0, dtype=np.int64)
    # Segment k holds the keys inserted while the table has counts[k] buckets: ranks
    # counts[k-1] .. counts[k]-1 (the first key is inserted after growing from 1 to 13).
    for k in range(1, len(LIBSTDCXX_BUCKET_COUNTS)):
        start = LIBSTDCXX_BUCKET_COUNTS[k - 1] if k > 1 else 0
        if start >= n:
            break
        stop = min(LIBSTDCXX_BUCKET_COUNTS[k], n)
        sequence = np.concatenate([order, np.arange(start, stop, dtype=np.int64)])
        order = _insert_into_empty_table(sequence, hashes, LIBSTDCXX_BUCKET_COUNTS[k])
    return order


def check_key_count(n: int) -> None:
    """Refuse more keys than the growth schedule was measured for."""
    if n > MAX_KEYS:
        raise ValueError(
            f"{n} distinct voxels exceed the measured libstdc++ growth schedule ({MAX_KEYS}); "
            "use --preprocess open3d for a cloud this large"
        )


def _insert_into_empty_table(sequence: np.ndarray, hashes: np.ndarray, buckets: int) -> np.ndarray:
    """List order after inserting `sequence` (ranks) one by one into an empty table."""
    m = len(sequence)
    bucket = (hashes[sequence] % np.uint64(buckets)).astype(np.int64)
    position = np.arange(m, dtype=np.int64)
    first = np.full(buckets, m, dtype=np.int64)
    np.minimum.at(first, bucket, position)  # when each bucket got its first node
    # Latest-created bucket first, then latest-inserted key first; keys are unique, so
    # the (unstable, fast) default sort is exact.
    return sequence[np.argsort(first[bucket] * m + position)[::-1]]
