"""MinkowskiEngine 0.5.4 (CPU build) coordinate-map row order, simulated in numpy.

Why this exists: the official RISE encoder keeps the first 100 stride-32 cells of a sample as
transformer tokens *in ME's row order*, and that order comes from ME's CPU hash table, not from
any sort. To pick the same tokens when a sample has more than 100 cells we replay that table.

What the order depends on (read off the ME 0.5.4 C++ sources):

* **Hash.** ME hashes the 4 int32 values (batch, x, y, z) as 16 little-endian bytes with
  MurmurHash3 x86_32, seed 0. The vendored robin_hood (3.6.0) treats that as a foreign hash and
  mixes it once more: the 32-bit value times ``0xde5fb9d2630458e9`` as a 128-bit product, high
  and low 64-bit halves added. The bucket is the low bits of that 64-bit value; the top 5 bits
  (fewer after an "info" overflow) are kept in the per-slot info byte.
* **Table size.** Every map calls ``reserve(n)`` once, up front: the smallest power of two
  ``>= 8`` whose 80 % load limit holds ``n``. The input map reserves the number of *input rows*
  passed to the SparseTensor (duplicates included); a strided map reserves the size of the map it
  is made from. So a map does not grow while it is filled (only pathological clustering could force
  a rehash; that case is left to the step-by-step model below).
* **Insertion.** Robin-hood probing without wrap-around (an overflow area follows the last
  bucket). A new key goes in front of the first slot whose entry has a later home bucket, or the
  same home bucket and smaller top hash bits; later slots shift up by one. In effect the slots hold
  the keys sorted by (home bucket, top hash bits descending, insertion order), packed as early as
  possible. When a displacement no longer fits the info byte, robin_hood halves the info increment
  and drops one hash bit from every slot before the next new key ("phases" below).

Two different orders come out of a map, and they must not be confused:

* **row order**: the row index ME assigns when a key is first inserted (0, 1, 2, ...). Coordinates
  and features of a SparseTensor are stored in this order, so this is the order of the tokens.
* **table iteration order**: the order of the occupied slots. ``stride()`` walks the *input*
  map in this order and inserts ``floor(c / s) * s`` for each key, so the row order of a strided
  map is the first-appearance order of the strided coordinates along the parent's table order.

The input map's row order is the first occurrence order of the input rows (duplicates dropped).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "HashOrderState",
    "coordinate_hash",
    "input_map_order",
    "me_token_order",
    "row_order",
    "strided_order",
    "table_order",
]

_MAX_LOAD_PERCENT = 80  # robin_hood's default MaxLoadFactor100
_MIN_BUCKETS = 8  # robin_hood never allocates fewer slots than this
_INFO_BITS = 5  # hash bits kept per slot in a fresh table
_INFO_INC = 1 << _INFO_BITS  # info byte step for one slot of displacement
_INFO_SHIFT = 64 - _INFO_BITS  # the kept bits are the top bits of the 64-bit mixed hash
_MAX_PHASE = 4  # the info step may halve 32 -> 2; one more overflow forces a rehash
_MIX_MULTIPLIER = 0xDE5FB9D2630458E9  # robin_hood::hash_int constant for 64-bit builds


@dataclass(frozen=True)
class HashOrderState:
    """One simulated ME coordinate map.

    Attributes:
        coords: ``[M, 4]`` int32 (batch, x, y, z), in **row order** (row i = i-th new key).
        slot_rows: ``[M]`` int64 row indices in **table iteration order** (slot order).
        tensor_stride: the map's tensor stride (same on every axis).
        num_buckets: the power-of-two bucket count chosen by ``reserve``.
        info_inc: robin_hood's final info increment; 32 unless displacements overflowed the info
            byte while the map was filled (then 16, 8, 4 or 2).
    """

    coords: np.ndarray
    slot_rows: np.ndarray
    tensor_stride: int
    num_buckets: int
    info_inc: int


def _max_elements(buckets: int) -> int:
    return buckets * _MAX_LOAD_PERCENT // 100


def _bucket_count(reserve: int) -> int:
    """Bucket count that robin_hood's ``reserve(reserve)`` allocates (power of two)."""
    buckets = _MIN_BUCKETS
    while _max_elements(buckets) < reserve:
        buckets *= 2
    return buckets


def _rotl32(x: np.ndarray, r: int) -> np.ndarray:
    return (x << np.uint32(r)) | (x >> np.uint32(32 - r))


def coordinate_hash(coords: np.ndarray) -> np.ndarray:
    """64-bit value robin_hood uses for each ``(batch, x, y, z)`` row (uint64 ``[N]``).

    The low bits pick the home bucket; the top bits go into the info byte.
    """
    words = np.ascontiguousarray(coords, dtype=np.int32).view(np.uint32).reshape(-1, 4)
    # uint32 arrays wrap modulo 2**32, which is exactly the C++ arithmetic.
    h = np.zeros(words.shape[0], dtype=np.uint32)
    for col in range(4):
        k = words[:, col] * np.uint32(0xCC9E2D51)
        k = _rotl32(k, 15) * np.uint32(0x1B873593)
        h = _rotl32(h ^ k, 13) * np.uint32(5) + np.uint32(0xE6546B64)
    h ^= np.uint32(16)  # key length in bytes
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(16)

    # 32x64 -> 128-bit product from two 32x32 products, then high + low (mod 2**64).
    h64 = h.astype(np.uint64)
    lo_part = h64 * np.uint64(_MIX_MULTIPLIER & 0xFFFFFFFF)
    hi_part = h64 * np.uint64(_MIX_MULTIPLIER >> 32)
    low = lo_part + (hi_part << np.uint64(32))
    carry = (low < lo_part).astype(np.uint64)
    high = (hi_part >> np.uint64(32)) + carry
    return high + low


def _first_occurrences(coords: np.ndarray) -> np.ndarray:
    """Indices of the first occurrence of each distinct row, in increasing order."""
    c = np.asarray(coords, dtype=np.int64)
    if len(c) == 0:
        return np.zeros(0, dtype=np.int64)
    lo = c.min(axis=0)
    span = c.max(axis=0) - lo
    bits = [max(int(s).bit_length(), 1) for s in span]
    if sum(bits) <= 63:
        # Pack each row into one int64: far faster to sort than whole rows.
        key: np.ndarray = np.zeros(len(c), dtype=np.int64)
        for col, b in enumerate(bits):
            key = (key << b) | (c[:, col] - lo[col])
    else:
        key = np.ascontiguousarray(c).view(np.dtype((np.void, c.dtype.itemsize * c.shape[1]))).ravel()
    # np.unique's return_index gives the first occurrence of each value.
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def _slot_sequence(mixed: np.ndarray, home: np.ndarray, phase: np.ndarray, final_phase: int) -> np.ndarray:
    """Keys (as insertion indices) in slot order, assuming no rehash happened.

    A key inserted in phase q is placed after every earlier key with the same home bucket and the
    same top ``5 - q`` hash bits, because the comparison that placed it used only those bits; an
    older key keeps the place it got from its own (finer) comparisons. Hence the nested sort key:
    home bucket, then for each phase r from the last to the first, the top ``5 - r`` hash bits
    (descending) and "inserted in phase r"; insertion order breaks the remaining ties.
    """
    key = home.astype(np.int64)
    for r in range(final_phase, -1, -1):
        width = _INFO_BITS - r
        top_bits = (mixed >> np.uint64(_INFO_SHIFT + r)).astype(np.int64)
        # Keys from a later phase never meet an older key at this level, so any constant will do.
        field = np.where(phase <= r, (1 << width) - 1 - top_bits, 0)
        key = (key << width) | field
        if r > 0:
            key = (key << 1) | (phase == r)
    # A stable sort keeps insertion order among equal keys.
    return np.argsort(key, kind="stable")


def _packed_positions(sorted_home: np.ndarray) -> np.ndarray:
    """Slot of each key when keys sorted by home bucket are packed as early as possible."""
    ramp = np.arange(len(sorted_home), dtype=np.int64)
    return np.maximum.accumulate(sorted_home - ramp) + ramp


def _overflows_after(order: np.ndarray, home: np.ndarray, top_bits: np.ndarray, inc: int, count: int) -> bool:
    """Would robin_hood have flagged an info-byte overflow once the first ``count`` keys are in?

    robin_hood checks ``info + inc > 0xFF`` for the inserted key and for every key it shifts, with
    ``info = inc * (displacement + 1) + top hash bits``. Displacements only grow while a map is
    filled, so the first key that reaches the limit is caught at the insertion that moved it, and
    this predicate is monotone in ``count``. ``order`` is the slot order of all keys; the slot order
    of a prefix is the same sequence with the later keys left out.
    """
    present = order[order < count]
    sorted_home = home[present]
    displacement = _packed_positions(sorted_home) - sorted_home
    return bool(np.any(inc * (displacement + 2) + top_bits[present] > 0xFF))


def _fast_slot_order(mixed: np.ndarray, buckets: int) -> tuple[np.ndarray, int] | None:
    """Slot order of keys inserted in the given order into a table of ``buckets`` buckets.

    Returns (insertion indices in slot order, final info increment), or None if the table would
    have had to rehash (the info increment cannot shrink below 2) or anything else the sorted-layout
    argument does not cover; the caller then runs the step-by-step model.
    """
    n = len(mixed)
    if buckets.bit_length() > 40:
        return None  # the packed sort key of _slot_sequence would not fit in int64
    home = (mixed & np.uint64(buckets - 1)).astype(np.int64)
    phase = np.zeros(n, dtype=np.int64)  # phase in which each key was inserted
    current, start = 0, 0
    while True:
        order = _slot_sequence(mixed, home, phase, current)
        inc = _INFO_INC >> current
        top_bits = (mixed >> np.uint64(_INFO_SHIFT + current)).astype(np.int64)
        if start > 0 and _overflows_after(order, home, top_bits, inc, start):
            # Cannot happen: a key moves at most one slot per insertion, so right after halving every
            # info byte is far below the limit. Defer to the exact model rather than guess.
            return None
        if not _overflows_after(order, home, top_bits, inc, n):
            break
        # Binary search for the insertion that first overflows: prefix `lo` is clean, `hi` is not.
        lo, hi = start, n
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if _overflows_after(order, home, top_bits, inc, mid):
                hi = mid
            else:
                lo = mid
        if hi == n:
            break  # the flag is only acted on at the next new key, and there is none
        if current == _MAX_PHASE:
            return None
        # robin_hood halves the info step and drops a hash bit just before the next new key.
        current, start = current + 1, hi
        phase[start:] = current
    last_slot = _packed_positions(home[order])[-1] if n else 0
    if last_slot >= buckets + min(_max_elements(buckets), 0xFF):
        return None  # would run past the overflow area; let the exact model decide
    return order, _INFO_INC >> current


class _RobinHoodTable:
    """Step-by-step model of robin_hood 3.6.0's flat map (used when the fast path gives up).

    Keys are small ints (row indices); ``mixed[key]`` is the key's 64-bit hash. It follows the
    C++ insert, shift-up, info-halving and rehash logic line by line, so it is slow (pure Python)
    but does not depend on the sorted-layout argument of the fast path.
    """

    def __init__(self, mixed: list[int], reserve: int) -> None:
        self.mixed = mixed
        self.buckets = 0
        self.count = 0
        self.info: list[int] = []
        self.keys: list[int] = []
        self.inc = _INFO_INC
        self.shift = _INFO_SHIFT
        self.max_allowed = 0
        self._rehash(_bucket_count(max(reserve, 0)))

    def _slots_with_buffer(self) -> int:
        return self.buckets + min(_max_elements(self.buckets), 0xFF)

    def _rehash(self, buckets: int) -> None:
        old = self.slot_keys() if self.buckets else []  # robin_hood reinserts in old slot order
        self.buckets = buckets
        self.count = 0
        self.max_allowed = _max_elements(buckets)
        size = self._slots_with_buffer()
        self.info = [0] * (size + 8)
        self.info[size] = 1  # sentinel that stops iteration in C++
        self.keys = [-1] * (size + 8)
        self.inc, self.shift = _INFO_INC, _INFO_SHIFT
        for key in old:
            self._insert_known_new(key)

    def _halve_info(self) -> bool:
        if self.inc <= 2:
            return False
        self.inc >>= 1
        self.shift += 1
        self.info = [v >> 1 for v in self.info]
        self.info[self._slots_with_buffer()] = 1
        self.max_allowed = _max_elements(self.buckets)
        return True

    def _grow(self) -> None:
        if self.count < _max_elements(self.buckets) and self._halve_info():
            return
        if self.count * 2 < _max_elements(self.buckets):
            raise OverflowError("robin_hood would throw: hash too poor")
        self._rehash(self.buckets * 2)

    def _place(self, key: int, slot: int, info: int) -> None:
        if info + self.inc > 0xFF:
            self.max_allowed = 0
        free = slot
        while self.info[free] != 0:
            free += 1
        while free != slot:  # shift the run up by one slot, each entry one step further from home
            self.keys[free] = self.keys[free - 1]
            self.info[free] = (self.info[free - 1] + self.inc) & 0xFF
            if self.info[free] + self.inc > 0xFF:
                self.max_allowed = 0
            free -= 1
        self.keys[slot] = key
        self.info[slot] = info & 0xFF
        self.count += 1

    def _insert_known_new(self, key: int) -> None:
        if self.max_allowed == 0 and not self._halve_info():
            raise OverflowError("robin_hood would throw: info overflow during rehash")
        h = self.mixed[key]
        slot, info = h & (self.buckets - 1), self.inc + (h >> self.shift)
        while info <= self.info[slot]:
            slot, info = slot + 1, info + self.inc
        self._place(key, slot, info)

    def insert(self, key: int) -> bool:
        """Insert ``key`` unless it is already there; True if inserted (keys equal iff ints equal)."""
        while True:
            h = self.mixed[key]
            slot, info = h & (self.buckets - 1), self.inc + (h >> self.shift)
            while info < self.info[slot]:
                slot, info = slot + 1, info + self.inc
            while info == self.info[slot]:
                if self.keys[slot] == key:
                    return False
                slot, info = slot + 1, info + self.inc
            if self.count >= self.max_allowed:
                self._grow()
                continue
            self._place(key, slot, info)
            return True

    def slot_keys(self) -> list[int]:
        size = self._slots_with_buffer()
        return [k for i, k in zip(self.info[:size], self.keys[:size], strict=True) if i]


def _build_state(
    unique_coords: np.ndarray, reserve: int, tensor_stride: int, *, exact_model: bool = False
) -> HashOrderState:
    """Insert distinct keys (given in insertion = row order) into a table reserved for ``reserve``."""
    coords = np.ascontiguousarray(unique_coords, dtype=np.int32)
    buckets = _bucket_count(reserve)
    mixed = coordinate_hash(coords)
    fast = None if exact_model else _fast_slot_order(mixed, buckets)
    if fast is not None:
        slot_rows, info_inc = fast
    else:
        table = _RobinHoodTable([int(v) for v in mixed], reserve)
        for row in range(len(coords)):
            table.insert(row)
        slot_rows = np.asarray(table.slot_keys(), dtype=np.int64)
        buckets, info_inc = table.buckets, table.inc
    return HashOrderState(coords, slot_rows.astype(np.int64), tensor_stride, buckets, info_inc)


def input_map_order(
    coords: np.ndarray, num_input_rows: int | None = None, *, exact_model: bool = False
) -> HashOrderState:
    """The stride-1 map that ``ME.SparseTensor(feats, coords)`` builds on the CPU.

    Args:
        coords: int ``[N, 4]`` (batch, x, y, z) rows in the order given to ME, duplicates allowed
            (the first occurrence of a coordinate wins, as in ME's RANDOM_SUBSAMPLE on CPU).
        num_input_rows: the ``reserve`` size. ME reserves for every row it is given, duplicates
            included, so the default is ``len(coords)``.
        exact_model: use the step-by-step table model instead of the vectorised one (for tests).
    """
    coords = np.asarray(coords)
    if coords.ndim != 2 or coords.shape[1] != 4:
        raise ValueError(f"coords must be [N, 4] (batch, x, y, z), got {coords.shape}")
    reserve = len(coords) if num_input_rows is None else int(num_input_rows)
    unique = coords[_first_occurrences(coords)]
    return _build_state(unique, reserve, 1, exact_model=exact_model)


def strided_order(state: HashOrderState, out_stride: int, *, exact_model: bool = False) -> HashOrderState:
    """ME's ``CoordinateMapCPU::stride``: the map of tensor stride ``out_stride`` made from ``state``.

    It walks ``state`` in table iteration order and inserts ``floor(c / out_stride) * out_stride``
    (batch kept) with increasing row index; the new table reserves ``len(state.coords)`` slots.
    ``out_stride`` is the resulting tensor stride (e.g. 4 when going from stride 2 to 4).
    """
    if out_stride <= 0 or out_stride % state.tensor_stride:
        raise ValueError(f"out_stride {out_stride} is not a multiple of tensor stride {state.tensor_stride}")
    walked = state.coords[state.slot_rows]
    strided = walked.copy()
    # ME computes floor((float)c / s) * s in float32; do the same so huge coordinates round alike.
    s = np.float32(out_stride)
    strided[:, 1:] = (np.floor(walked[:, 1:].astype(np.float32) / s) * s).astype(np.int32)
    unique = strided[_first_occurrences(strided)]
    return _build_state(unique, len(state.coords), out_stride, exact_model=exact_model)


def row_order(state: HashOrderState) -> np.ndarray:
    """``[M, 4]`` coordinates in ME's row order: the order of ``SparseTensor.C`` and ``.F`` rows."""
    return state.coords


def table_order(state: HashOrderState) -> np.ndarray:
    """``[M, 4]`` coordinates in table iteration order: what the next ``stride()`` walks."""
    return state.coords[state.slot_rows]


def me_token_order(coords: np.ndarray, strides: tuple[int, ...] = (2, 4, 8, 16, 32)) -> np.ndarray:
    """Coordinates of the last map in ME row order, for the RISE encoder chain.

    Args:
        coords: int ``[N, 4]`` input rows (batch, x, y, z) as fed to ``ME.SparseTensor``.
        strides: the tensor stride of each successive strided map (RISE ResNet14: 2 from the stem
            pool, then 4, 8, 16, 32 from stride-2 convolutions; stride-1 layers reuse maps).
    """
    state = input_map_order(coords)
    for s in strides:
        state = strided_order(state, s)
    return row_order(state)
