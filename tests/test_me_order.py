"""ME 0.5.4 CPU coordinate-map row order (me_order) against the real MinkowskiEngine outputs.

The reference arrays come from the CPU build of MinkowskiEngine 0.5.4 run with one thread
(shared/data/minkowski and shared/data/official-golden); every check here is exact equality.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rise_serve.model.sparse import me_order

STRIDED_FILES = [
    f"{op}_{kind}"
    for op in ("conv_k3_s2", "conv_k2_s2", "pool_max_k2_s2", "pool_avg_k2_s2", "pool_sum_k2_s2")
    for kind in ("single", "batch")
]


def _load(shared: Path, name: str) -> dict[str, np.ndarray]:
    return dict(np.load(shared / "data" / "minkowski" / f"{name}.npz"))


def _with_batch_zero(coords: np.ndarray) -> np.ndarray:
    return np.concatenate([np.zeros((len(coords), 1), dtype=np.int32), coords.astype(np.int32)], axis=1)


# --- independent scalar reference for the hash ---------------------------------------------


def _scalar_hash(row: np.ndarray) -> int:
    """MurmurHash3 x86_32 (seed 0) of the 16 bytes, then robin_hood's 128-bit multiply mix."""
    m32, m64 = (1 << 32) - 1, (1 << 64) - 1

    def rotl(x: int, r: int) -> int:
        return ((x << r) | (x >> (32 - r))) & m32

    h = 0
    for value in row:
        k = (int(value) & m32) * 0xCC9E2D51 & m32
        k = rotl(k, 15) * 0x1B873593 & m32
        h = (rotl(h ^ k, 13) * 5 + 0xE6546B64) & m32
    h ^= 16
    h = (h ^ (h >> 16)) * 0x85EBCA6B & m32
    h = (h ^ (h >> 13)) * 0xC2B2AE35 & m32
    h ^= h >> 16
    product = h * 0xDE5FB9D2630458E9
    return ((product >> 64) + (product & m64)) & m64


def test_vectorised_hash_matches_scalar_reference():
    rng = np.random.default_rng(7)
    rows = rng.integers(-(2**31), 2**31, size=(200, 4), dtype=np.int64).astype(np.int32)
    rows[:50] = rng.integers(-40, 40, size=(50, 4))  # small and negative values, as in real clouds
    got = me_order.coordinate_hash(rows)
    assert got.dtype == np.uint64
    assert [int(v) for v in got] == [_scalar_hash(r) for r in rows]


# --- strided maps of the ME reference vectors -----------------------------------------------


@pytest.mark.parametrize("name", STRIDED_FILES)
def test_stride2_output_rows_match_me(shared: Path, name: str):
    data = _load(shared, name)
    state = me_order.input_map_order(data["in_C"])
    # Unique input rows keep their order as the input map's row order.
    np.testing.assert_array_equal(me_order.row_order(state), data["in_C"])
    out = me_order.strided_order(state, 2)
    np.testing.assert_array_equal(me_order.row_order(out), data["out_C"])
    assert out.tensor_stride == 2


def test_pool_and_conv_outputs_share_one_order(shared: Path):
    for kind in ("single", "batch"):
        reference = _load(shared, f"conv_k3_s2_{kind}")["out_C"]
        for op in ("conv_k2_s2", "pool_max_k2_s2", "pool_avg_k2_s2", "pool_sum_k2_s2"):
            np.testing.assert_array_equal(_load(shared, f"{op}_{kind}")["out_C"], reference)


# --- decomposition permutations: table iteration order seen through ME's origin map ---------


def _gcc_std_sort(keys: list[int], payload: list[int]) -> list[int]:
    """``payload`` reordered the way GCC's libstdc++ ``std::sort`` orders it by ``keys``.

    ME's CPU origin map sorts (row, origin_row) pairs by origin_row with ``std::sort``, which is
    not stable, so the decomposition permutations follow libstdc++'s introsort exactly: median of
    three moved to the front, unguarded Hoare partition, recursion on the right part, chunks of at
    most 16 left to one final insertion sort.
    """
    a = list(zip(keys, payload, strict=True))
    threshold = 16

    def less(i: int, j: int) -> bool:
        return a[i][0] < a[j][0]

    def swap(i: int, j: int) -> None:
        a[i], a[j] = a[j], a[i]

    def median_to_front(front: int, x: int, y: int, z: int) -> None:
        if less(x, y):
            if less(y, z):
                swap(front, y)
            elif less(x, z):
                swap(front, z)
            else:
                swap(front, x)
        elif less(x, z):
            swap(front, x)
        elif less(y, z):
            swap(front, z)
        else:
            swap(front, y)

    def partition(lo: int, hi: int, pivot: int) -> int:
        while True:
            while less(lo, pivot):
                lo += 1
            hi -= 1
            while less(pivot, hi):
                hi -= 1
            if lo >= hi:
                return lo
            swap(lo, hi)
            lo += 1

    def introsort(first: int, last: int, depth: int) -> None:
        while last - first > threshold:
            if depth == 0:
                pytest.fail("introsort fell back to heapsort, which this helper does not model")
            depth -= 1
            median_to_front(first, first + 1, first + (last - first) // 2, last - 1)
            cut = partition(first + 1, last, first)
            introsort(cut, last, depth)
            last = cut

    def linear_insert(i: int) -> None:
        value, j = a[i], i - 1
        while value[0] < a[j][0]:
            a[j + 1] = a[j]
            j -= 1
        a[j + 1] = value

    def insertion_sort(first: int, last: int) -> None:
        for i in range(first + 1, last):
            if a[i][0] < a[first][0]:
                a[first + 1 : i + 1], a[first] = a[first:i], a[i]
            else:
                linear_insert(i)

    n = len(a)
    if n > 1:
        introsort(0, n, 2 * (n.bit_length() - 1))
        if n > threshold:
            insertion_sort(0, threshold)
            for i in range(threshold, n):
                linear_insert(i)
        else:
            insertion_sort(0, n)
    return [p for _, p in a]


def _decomposition(state: me_order.HashOrderState, origin_rows: dict[int, int]) -> dict[int, np.ndarray]:
    """``decomposition_permutations`` of a map: walk it in table order, group rows by batch."""
    slot_rows = state.slot_rows.tolist()
    batches = state.coords[state.slot_rows, 0].tolist()
    ordered = _gcc_std_sort([origin_rows[b] for b in batches], slot_rows)
    batch_of_row = state.coords[:, 0]
    return {b: np.array([r for r in ordered if batch_of_row[r] == b], dtype=np.int64) for b in origin_rows}


@pytest.mark.parametrize("kind", ["single", "batch"])
def test_decomposition_permutations_match_me(shared: Path, kind: str):
    data = _load(shared, f"decomposition_{kind}")
    state = me_order.input_map_order(data["C"])
    pooled = me_order.strided_order(state, 2)
    np.testing.assert_array_equal(me_order.row_order(pooled), data["pool_out_C"])
    # ME's origin map numbers batches in the table order of the map it walks; in both files (and for
    # both maps) batch 0 is met first, so origin row == batch index.
    first_seen = dict.fromkeys(me_order.table_order(state)[:, 0].tolist())
    origin_rows = {b: i for i, b in enumerate(first_seen)}
    for b, perm in _decomposition(state, origin_rows).items():
        np.testing.assert_array_equal(perm, data[f"perm_{b}"])
    for b, perm in _decomposition(pooled, origin_rows).items():
        np.testing.assert_array_equal(perm, data[f"pool_out_perm_{b}"])


# --- the official RISE encoder on a real frame ----------------------------------------------


def test_golden_sparse_tensor_rows(golden):
    state = me_order.input_map_order(_with_batch_zero(golden["coords"]))
    np.testing.assert_array_equal(me_order.row_order(state), golden["sparse_C"])
    assert state.num_buckets == 32768  # reserve(19415 input rows)


def test_golden_encoder_cells_in_me_order(golden):
    coords = _with_batch_zero(golden["coords"])
    np.testing.assert_array_equal(me_order.me_token_order(coords), golden["encoder_C"])
    # Reserving for the unique count instead gives the same table size on this frame (both 32768
    # buckets), so this frame cannot tell the two apart; ME's source reserves for all input rows.
    state = me_order.input_map_order(coords, num_input_rows=len(golden["sparse_C"]))
    for s in (2, 4, 8, 16, 32):
        state = me_order.strided_order(state, s)
    np.testing.assert_array_equal(me_order.row_order(state), golden["encoder_C"])


def test_golden_chain_with_step_by_step_model(golden):
    state = me_order.input_map_order(_with_batch_zero(golden["coords"]), exact_model=True)
    for s in (2, 4, 8, 16, 32):
        state = me_order.strided_order(state, s, exact_model=True)
    np.testing.assert_array_equal(me_order.row_order(state), golden["encoder_C"])


# --- the vectorised layout against the step-by-step robin_hood model ------------------------


def _random_cloud(rng: np.random.Generator, n: int, half_side: int, batches: int) -> np.ndarray:
    xyz = rng.integers(-half_side, half_side, size=(n, 3))
    b = rng.integers(0, batches, size=(n, 1))
    rows = np.concatenate([b, xyz], axis=1).astype(np.int32)
    extra = rows[rng.integers(0, n, size=n // 4)]  # duplicates, as in real voxelised clouds
    return np.concatenate([rows, extra])[rng.permutation(n + n // 4)]


@pytest.mark.parametrize(
    ("seed", "n", "half_side", "batches", "reserve"),
    [
        (0, 6000, 25, 1, None),  # dense: strided maps shrink, as for real clouds
        (1, 3276, 200, 2, 3276),  # sparse, reserve at the 80 % limit: long runs, info halvings
        (2, 6553, 300, 1, 6553),
        (3, 12000, 40, 3, None),
    ],
)
def test_fast_layout_matches_step_by_step_model(seed, n, half_side, batches, reserve):
    rng = np.random.default_rng(seed)
    coords = _random_cloud(rng, n, half_side, batches)
    if reserve is not None:
        coords = coords[np.sort(np.unique(coords, axis=0, return_index=True)[1])][:reserve]
    fast = me_order.input_map_order(coords)
    exact = me_order.input_map_order(coords, exact_model=True)
    info_incs = []
    for s in (1, 2, 4, 8):
        if s > 1:
            fast, exact = me_order.strided_order(exact, s), me_order.strided_order(exact, s, exact_model=True)
        np.testing.assert_array_equal(fast.coords, exact.coords)
        np.testing.assert_array_equal(fast.slot_rows, exact.slot_rows)
        assert (fast.num_buckets, fast.info_inc) == (exact.num_buckets, exact.info_inc)
        info_incs.append(fast.info_inc)
    if reserve is not None:
        assert min(info_incs) < 16  # the info byte overflowed at least twice: phases were exercised


def test_fast_layout_defers_rehash_to_step_by_step_model():
    # 150 keys with one home bucket in 256 buckets: the info step halves down to 2 and robin_hood
    # must rehash. Half of the keys move to another bucket once the table has 512 buckets.
    top = [(i * 0x9E3779B97F4A7C15) & ~((1 << 9) - 1) & ((1 << 64) - 1) for i in range(150)]
    mixed = [t | ((i % 2) << 8) for i, t in enumerate(top)]
    assert me_order._fast_slot_order(np.array(mixed, dtype=np.uint64), 256) is None
    table = me_order._RobinHoodTable(mixed, 150)
    for key in range(150):
        assert table.insert(key)
    assert not table.insert(3)
    assert table.buckets == 512
    assert sorted(table.slot_keys()) == list(range(150))


# --- API details -----------------------------------------------------------------------------


def test_duplicates_keep_first_occurrence_and_reserve_counts_them():
    coords = np.array([[0, 5, 5, 5], [0, 1, 2, 3], [0, 5, 5, 5], [1, 1, 2, 3]] * 3, dtype=np.int32)
    state = me_order.input_map_order(coords)
    np.testing.assert_array_equal(me_order.row_order(state), coords[[0, 1, 3]])
    assert state.num_buckets == 16  # 12 rows reserved: 8 buckets hold only 6
    assert sorted(state.slot_rows.tolist()) == [0, 1, 2]


def test_negative_coordinates_floor_toward_minus_infinity():
    coords = np.array([[0, -1, -2, -3], [0, 1, 2, 3], [0, -4, 0, 7]], dtype=np.int32)
    out = me_order.strided_order(me_order.input_map_order(coords), 4)
    expected = {(0, -4, -4, -4), (0, 0, 0, 0), (0, -4, 0, 4)}
    assert {tuple(r) for r in me_order.row_order(out).tolist()} == expected
    assert me_order.table_order(out).shape == (3, 4)


def test_bad_arguments():
    with pytest.raises(ValueError):
        me_order.input_map_order(np.zeros((3, 3), dtype=np.int32))
    state = me_order.strided_order(me_order.input_map_order(np.zeros((1, 4), dtype=np.int32)), 4)
    with pytest.raises(ValueError):
        me_order.strided_order(state, 6)
