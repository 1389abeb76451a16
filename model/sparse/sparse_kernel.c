/* Sparse convolution kernels in C: kernel maps from a lookup grid, the convolution over a
 * kernel map's pairs, and a convolution with few input channels straight from its neighbour table.
 *
 * Kernel maps. A coordinate set with a dense grid (model/sparse/coords.py) finds the row at
 * cell q as grid[q] (num_in where none): the rows of a kernel map are grid[at[i] + delta[j]]
 * for base row i and offset j. torch builds a map from a dozen whole-array operations (the
 * [K, M] query, the lookup, nonzero, searchsorted, repeat_interleave, the symmetric halves
 * concatenated), ~0.2 ms even for a 33-row map; here it is one pass that writes the pairs
 * where they belong, in the same order (blocks by offset, base rows ascending in each but the
 * mirrored half's).
 *
 * Gather convolution. The stem of the encoder (6 -> 64 channels over ~13 k voxels, a 3x3x3 kernel) is a dense
 * gather of 27 neighbours per row followed by one matrix product: the gather writes a matrix
 * 27 times the size of the input (zeros for the 62 % of neighbours that are absent) and the
 * product multiplies those zeros too. Here each output row keeps its C_out sums in registers
 * and adds only the neighbours that are present: no gathered matrix, no multiply by zero.
 *
 * Pair convolution. torch runs a convolution over pair lists as a gather of the input rows,
 * one small matrix product per kernel offset (~220 calls for the encoder, each an OpenMP fork
 * and join and a skinny product: a few rows by 64-512 columns, which MKL runs far below the
 * machine's rate) and a scatter-add. Here a tile of six pairs by 64 output columns stays in 24
 * vector registers while the offset's weights stream through once per tile, read straight from
 * the input rows (no gathered copy) and added into the output rows (no products in between).
 *
 * The gather convolution's sums run in the order of the dense product's reduction (offsets in table order, then
 * input channels), each term one multiply-add, so they match a GEMM that reduces in that order
 * (MKL's here: bit for bit on the EPYC, tests/test_sparse_kernel.py allows rounding).
 *
 * Called through ctypes (model/sparse/sparse_kernel.py); the Python module stub below only
 * makes the shared object importable, so that the package knows where it was built.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#if defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 12 && defined(__x86_64__)
/* one copy per x86-64 level, picked when the library loads */
#define VECTOR_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define VECTOR_CLONES
#endif

enum { ERROR_ARGUMENTS = -1, ERROR_OUTSIDE_GRID = -2, ERROR_MEMORY = -3, ERROR_ROWS = -4 };

/* This thread's share [team_part(n), part_end(n)) of n items: contiguous, the same split for
 * the same team size. Without OpenMP, all of them. */
static int64_t team_bound(int64_t n, int64_t which) {
#ifdef _OPENMP
    return n * which / omp_get_num_threads();
#else
    return which ? n : 0;
#endif
}

static int64_t team_index(void) {
#ifdef _OPENMP
    return omp_get_thread_num();
#else
    return 0;
#endif
}

static int64_t team_part(int64_t n) { return team_bound(n, team_index()); }
static int64_t part_end(int64_t n) { return team_bound(n, team_index() + 1); }

/* ---- kernel maps ---- */

/* Pairs (grid row, base row) of offsets [0, k): block j holds base rows i ascending whose
 * cell at[i] + deltas[j] has a row (< num_in). Writes counts[j]; returns the number of pairs. */
static int64_t grid_pairs(const int64_t *grid, int64_t cells, const int64_t *at, int64_t m, const int64_t *deltas,
                          int64_t k, int64_t num_in, int64_t *in_rows, int64_t *out_rows, int64_t *counts) {
    int64_t total = 0;
    for (int64_t j = 0; j < k; j++) {
        const int64_t start = total;
        for (int64_t i = 0; i < m; i++) {
            const int64_t q = at[i] + deltas[j];
            if (q < 0 || q >= cells) return ERROR_OUTSIDE_GRID;
            const int64_t v = grid[q];
            if (v < num_in) {
                in_rows[total] = v;
                out_rows[total] = i;
                total++;
            }
        }
        counts[j] = total - start;
    }
    return total;
}

/* A kernel map between two sets (capacity k * m pairs): `grid_pairs`. */
int64_t rise_grid_pairs(const int64_t *grid, int64_t cells, const int64_t *at, int64_t m, const int64_t *deltas,
                        int64_t k, int64_t num_in, int64_t *in_rows, int64_t *out_rows, int64_t *counts) {
    if (m < 0 || k < 0) return ERROR_ARGUMENTS;
    return grid_pairs(grid, cells, at, m, deltas, k, num_in, in_rows, out_rows, counts);
}

/* The stride-1 map of an odd kernel from its k offsets above the centre (capacity 2 * k * n + n).
 * Row u reads v through offset o exactly when v reads u through -o, so the layout is: the
 * negative half (the positive blocks in reverse order, each pair swapped), the positive half,
 * then the centre, which pairs every row with itself. counts: the k positive blocks. */
int64_t rise_symmetric_pairs(const int64_t *grid, int64_t cells, const int64_t *at, int64_t n, const int64_t *deltas,
                             int64_t k, int64_t *in_rows, int64_t *out_rows, int64_t *counts) {
    if (n < 0 || k < 0) return ERROR_ARGUMENTS;
    const int64_t half = grid_pairs(grid, cells, at, n, deltas, k, n, in_rows, out_rows, counts);
    if (half < 0) return half;
    memmove(in_rows + half, in_rows, half * sizeof *in_rows);
    memmove(out_rows + half, out_rows, half * sizeof *out_rows);
    const int64_t *positive_in = in_rows + half, *positive_out = out_rows + half;
    int64_t at_pair = 0, end = half;
    for (int64_t j = k - 1; j >= 0; j--) {
        const int64_t start = end - counts[j];
        for (int64_t p = start; p < end; p++, at_pair++) {
            in_rows[at_pair] = positive_out[p];
            out_rows[at_pair] = positive_in[p];
        }
        end = start;
    }
    for (int64_t r = 0; r < n; r++) in_rows[2 * half + r] = out_rows[2 * half + r] = r;
    return 2 * half + n;
}

/* rows[i * k + j] = grid[at[i] + deltas[j]]: each output's neighbours together, for a gather. */
int64_t rise_grid_table(const int64_t *grid, int64_t cells, const int64_t *at, int64_t m, const int64_t *deltas,
                        int64_t k, int64_t *rows) {
    if (m < 0 || k < 0) return ERROR_ARGUMENTS;
    for (int64_t i = 0; i < m; i++) {
        for (int64_t j = 0; j < k; j++) {
            const int64_t q = at[i] + deltas[j];
            if (q < 0 || q >= cells) return ERROR_OUTSIDE_GRID;
            rows[i * k + j] = grid[q];
        }
    }
    return 0;
}

/* ---- coordinate sets ---- */

/* Keep-first duplicate removal on a grid of `cells` cells: row i lies in cell at[i]. Fills the
 * grid with the number of each cell's distinct coordinate, in order of first appearance (the
 * count of them where empty), writes the row where each first appears to first[], and returns
 * the count. A bitmap (cells / 8 bytes, cache-resident) counts the distinct cells first, so the
 * grid is written in one pass and then only at the rows' cells. */
VECTOR_CLONES int64_t rise_first_occurrences(const int64_t *at, int64_t n, int64_t *grid, int64_t cells,
                                             int64_t *first) {
    if (n < 0 || cells < 0) return ERROR_ARGUMENTS;
    const int64_t words = (cells + 63) / 64;
    uint64_t *seen = calloc((size_t)(words ? words : 1), sizeof *seen);
    if (!seen) return ERROR_MEMORY;
    int64_t count = 0;
    for (int64_t i = 0; i < n; i++) {
        const int64_t cell = at[i];
        if (cell < 0 || cell >= cells) {
            free(seen);
            return ERROR_OUTSIDE_GRID;
        }
        const uint64_t bit = 1ull << (cell & 63);
        count += !(seen[cell >> 6] & bit);
        seen[cell >> 6] |= bit;
    }
    for (int64_t c = 0; c < cells; c++) grid[c] = count;
    int64_t number = 0;
    for (int64_t i = 0; i < n; i++) {
        const int64_t cell = at[i];
        const uint64_t bit = 1ull << (cell & 63);
        if (seen[cell >> 6] & bit) {  /* first time: clear it, so that later duplicates skip */
            seen[cell >> 6] &= ~bit;
            grid[cell] = number;
            first[number++] = i;
        }
    }
    free(seen);
    return count;
}

/* The occupied cells of a coarser grid: row i lies in cell at[i]. Numbers the occupied cells in
 * ascending cell order (lexicographic coordinates) in the grid (the count where empty), writes
 * their cell indices to occupied[] and returns the count. */
VECTOR_CLONES int64_t rise_coarse_cells(const int64_t *at, int64_t n, int64_t *grid, int64_t cells, int64_t *occupied) {
    if (n < 0 || cells < 0) return ERROR_ARGUMENTS;
    memset(grid, 0, (size_t)cells * sizeof *grid);
    int64_t count = 0;
    for (int64_t i = 0; i < n; i++) {
        const int64_t cell = at[i];
        if (cell < 0 || cell >= cells) return ERROR_OUTSIDE_GRID;
        if (!grid[cell]) {
            grid[cell] = 1;
            count++;
        }
    }
    int64_t rank = 0;
    for (int64_t c = 0; c < cells; c++) {
        if (grid[c]) {
            occupied[rank] = c;
            grid[c] = rank++;
        } else {
            grid[c] = count;
        }
    }
    return count;
}

/* ---- gather convolution ---- */

/* Helpers are always inlined: a call from a per-level clone into an out-of-line helper would
 * run the helper's baseline (SSE2) code. */
#define INLINE static inline __attribute__((always_inline))

/* 16 floats: one AVX-512 register, two AVX2 ones; GCC lowers it to what the clone has */
typedef float lanes __attribute__((vector_size(64)));
enum { LANES = 16, BLOCK = 4 * LANES };

INLINE lanes load(const float *p) {
    lanes v;
    memcpy(&v, p, sizeof v);
    return v;
}

INLINE void store(float *p, lanes v) { memcpy(p, &v, sizeof v); }

/* Columns [column, column + n * LANES) of one output row, n <= 4 independent accumulators (4 for
 * the 64-wide blocks, 1 for a tail of 16; inlined with a constant n, so they stay in registers). */
INLINE void row_columns(const float *feats, int64_t c_in, const int64_t *neighbours, int64_t k, int64_t absent,
                        const float *weights, int64_t c_out, int64_t column, int n, float *y) {
    lanes a[4] = {{0}};
    for (int64_t j = 0; j < k; j++) {
        const int64_t v = neighbours[j];
        if (v == absent) continue;
        const float *f = feats + v * c_in;
        const float *w = weights + j * c_in * c_out + column;
        for (int64_t c = 0; c < c_in; c++, w += c_out) {
            const float s = f[c];
            _Pragma("GCC unroll 4") for (int q = 0; q < n; q++) a[q] += s * load(w + q * LANES);
        }
    }
    _Pragma("GCC unroll 4") for (int q = 0; q < n; q++) store(y + column + q * LANES, a[q]);
}

/* Rows [start, stop) of the gather convolution below. */
VECTOR_CLONES static void gather_rows(const float *feats, int64_t num_in, int64_t c_in, const int64_t *table,
                                      int64_t k, const float *weights, int64_t c_out, float *out, int64_t start,
                                      int64_t stop) {
    const int64_t blocks = c_out - c_out % BLOCK;
    for (int64_t u = start; u < stop; u++) {
        const int64_t *neighbours = table + u * k;
        float *y = out + u * c_out;
        for (int64_t column = 0; column < blocks; column += BLOCK)
            row_columns(feats, c_in, neighbours, k, num_in, weights, c_out, column, 4, y);
        for (int64_t column = blocks; column < c_out; column += LANES)
            row_columns(feats, c_in, neighbours, k, num_in, weights, c_out, column, 1, y);
    }
}

/* out[u, :] = sum_j sum_c feats[table[u, j], c] * weights[j, c, :] for the num_out rows u, where
 * table[u, j] == absent (num_in) marks a missing neighbour. c_out: a multiple of LANES. Rows are
 * split among an OpenMP team of `threads` (torch's pool and thread count, see the docstring of
 * sparse_kernel.py), each row computed whole by one thread: the same sums at any thread count.
 * Returns 0, or ERROR_ARGUMENTS for arguments it does not take, ERROR_ROWS for a table entry
 * outside [0, num_in]. */
int64_t rise_gather_conv(const float *feats, int64_t num_in, int64_t c_in, const int64_t *table, int64_t k,
                         const float *weights, int64_t c_out, float *out, int64_t num_out, int64_t threads) {
    if (c_out % LANES || c_in < 1 || k < 0 || num_out < 0 || threads < 1) return ERROR_ARGUMENTS;
    for (int64_t e = 0; e < num_out * k; e++)  /* a row outside feats would read outside it */
        if (table[e] < 0 || table[e] > num_in) return ERROR_ROWS;
#pragma omp parallel num_threads(threads)
    {
        const int64_t part = team_part(num_out);
        gather_rows(feats, num_in, c_in, table, k, weights, c_out, out, part, part_end(num_out));
    }
    return 0;
}

/* ---- sum pooling ---- */

/* out[target[i]] += feats[i] for i in order (index_add_'s order), out zeroed here; the OpenMP
 * team splits the output rows, each thread scanning every input for its own. c: a multiple of LANES. */
VECTOR_CLONES static void pool_rows(const float *feats, const int64_t *target, int64_t n, int64_t c, float *out,
                                    int64_t row_lo, int64_t row_hi) {
    for (int64_t i = 0; i < n; i++) {
        const int64_t u = target[i];
        if (u < row_lo || u >= row_hi) continue;
        const float *x = feats + i * c;
        float *y = out + u * c;
        for (int64_t q = 0; q < c; q += LANES) store(y + q, load(y + q) + load(x + q));
    }
}

int64_t rise_sum_pool(const float *feats, const int64_t *target, int64_t n, int64_t c, float *out, int64_t num_out,
                      int64_t threads) {
    if (c % LANES || n < 0 || num_out < 0 || threads < 1) return ERROR_ARGUMENTS;
    for (int64_t i = 0; i < n; i++)
        if (target[i] < 0 || target[i] >= num_out) return ERROR_OUTSIDE_GRID;
    memset(out, 0, (size_t)(num_out * c) * sizeof *out);
#pragma omp parallel num_threads(threads)
    pool_rows(feats, target, n, c, out, team_part(num_out), part_end(num_out));
    return 0;
}

/* ---- pair convolution ---- */

/* Up to PAIR_ROWS pairs of one block times the block's weights, columns [column, column + BLOCK):
 * acc[r] = feats[in_rows[r]] @ weights[:, column:column + BLOCK], then out[out_rows[r]] += acc[r].
 * The weights' four vectors per input channel are loaded once for all the rows. */
enum { PAIR_ROWS = 6 };

#define PAIR_TILE(R)                                                                                           \
    INLINE void pair_tile_##R(const float *feats, int64_t c_in, const int64_t *in_rows,                       \
                              const int64_t *out_rows, const float *weights, int64_t c_out, float *out) {     \
        lanes acc[R][4];                                                                                       \
        const float *x[R];                                                                                     \
        for (int r = 0; r < R; r++) {                                                                          \
            x[r] = feats + in_rows[r] * c_in;                                                                  \
            acc[r][0] = acc[r][1] = acc[r][2] = acc[r][3] = (lanes){0};                                        \
        }                                                                                                      \
        for (int64_t c = 0; c < c_in; c++, weights += c_out) {                                                 \
            const lanes w0 = load(weights), w1 = load(weights + LANES);                                       \
            const lanes w2 = load(weights + 2 * LANES), w3 = load(weights + 3 * LANES);                       \
            _Pragma("GCC unroll 6") for (int r = 0; r < R; r++) {                                              \
                const float v = x[r][c];                                                                       \
                acc[r][0] += v * w0;                                                                           \
                acc[r][1] += v * w1;                                                                           \
                acc[r][2] += v * w2;                                                                           \
                acc[r][3] += v * w3;                                                                           \
            }                                                                                                  \
        }                                                                                                      \
        for (int r = 0; r < R; r++) {                                                                          \
            float *y = out + out_rows[r] * c_out;                                                              \
            for (int q = 0; q < 4; q++) store(y + q * LANES, load(y + q * LANES) + acc[r][q]);                 \
        }                                                                                                      \
    }

PAIR_TILE(1)
PAIR_TILE(2)
PAIR_TILE(3)
PAIR_TILE(4)
PAIR_TILE(5)
PAIR_TILE(6)

/* Pairs [first, last) of one block, columns [column, column + BLOCK). */
VECTOR_CLONES static void pair_span(const float *feats, int64_t c_in, const int64_t *in_rows, const int64_t *out_rows,
                                    int64_t first, int64_t last, const float *weights, int64_t c_out, float *out) {
    int64_t p = first;
    for (; p + PAIR_ROWS <= last; p += PAIR_ROWS)
        pair_tile_6(feats, c_in, in_rows + p, out_rows + p, weights, c_out, out);
    switch (last - p) {
        case 5: pair_tile_5(feats, c_in, in_rows + p, out_rows + p, weights, c_out, out); break;
        case 4: pair_tile_4(feats, c_in, in_rows + p, out_rows + p, weights, c_out, out); break;
        case 3: pair_tile_3(feats, c_in, in_rows + p, out_rows + p, weights, c_out, out); break;
        case 2: pair_tile_2(feats, c_in, in_rows + p, out_rows + p, weights, c_out, out); break;
        case 1: pair_tile_1(feats, c_in, in_rows + p, out_rows + p, weights, c_out, out); break;
        default: break;
    }
}

/* out[u] = sum over the pairs (v, u) of block b, blocks in `order`: feats[v] @ kernel[offsets[b]].
 * Block b holds pairs [starts[b], starts[b + 1]); an output row appears at most once in a block.
 * out: [num_out, c_out], zeroed here. Each output's sums run block by block in `order` (each
 * product a dot product over the input channels in order, one multiply-add per term). The
 * OpenMP team splits the columns (64 at a time) when it has as many column blocks as threads,
 * otherwise the output rows (each thread copies out the pairs of its rows: the rows of a block
 * need not ascend, e.g. the mirrored half of a stride-1 map). Either way every output value is
 * computed whole by one thread, the same at any thread count. c_out: a multiple of 64. The team
 * has `threads` threads, as torch's own operators do (torch.get_num_threads()). Every row,
 * offset and block index is checked first (a pass over the pairs, ~1 % of the work). Returns 0,
 * ERROR_ARGUMENTS, ERROR_ROWS (a row outside feats or out) or ERROR_MEMORY. */
int64_t rise_pair_conv(const float *feats, int64_t c_in, const int64_t *in_rows, const int64_t *out_rows,
                       const int64_t *starts, const int64_t *offsets, const int64_t *order, int64_t blocks,
                       const float *kernel, int64_t volume, int64_t c_out, float *out, int64_t num_in,
                       int64_t num_out, int64_t threads) {
    if (c_out % BLOCK || c_in < 1 || blocks < 0 || num_out < 0 || threads < 1) return ERROR_ARGUMENTS;
    for (int64_t b = 0; b < blocks; b++) {  /* rows, offsets and the block order, before any is used */
        if (order[b] < 0 || order[b] >= blocks || offsets[b] < 0 || offsets[b] >= volume) return ERROR_ARGUMENTS;
        if (starts[b] < 0 || starts[b + 1] < starts[b]) return ERROR_ARGUMENTS;
        for (int64_t p = starts[b]; p < starts[b + 1]; p++)
            if (in_rows[p] < 0 || in_rows[p] >= num_in || out_rows[p] < 0 || out_rows[p] >= num_out) return ERROR_ROWS;
    }
    memset(out, 0, (size_t)(num_out * c_out) * sizeof *out);
    const int64_t columns = c_out / BLOCK;
    int64_t largest = 0;
    for (int64_t b = 0; b < blocks; b++)
        if (starts[b + 1] - starts[b] > largest) largest = starts[b + 1] - starts[b];
    int failed = 0;
#pragma omp parallel num_threads(threads)
    {
#ifdef _OPENMP
        const int64_t team = omp_get_num_threads();
#else
        const int64_t team = 1;
#endif
        const int by_columns = columns >= team;
        const int64_t column_lo = by_columns ? team_part(columns) : 0;
        const int64_t column_hi = by_columns ? part_end(columns) : columns;
        const int64_t row_lo = team_part(num_out), row_hi = part_end(num_out);
        int64_t *mine = by_columns ? NULL : malloc((size_t)(2 * largest + 1) * sizeof *mine);
        const int64_t runs = by_columns || mine ? blocks : 0;
        if (!runs && blocks) {
#pragma omp atomic write
            failed = 1;
        }
        for (int64_t i = 0; i < runs; i++) {
            const int64_t b = order[i];
            const float *w = kernel + offsets[b] * c_in * c_out;
            const int64_t *ins = in_rows + starts[b], *outs = out_rows + starts[b];
            int64_t count = starts[b + 1] - starts[b];
            if (!by_columns) {  /* this thread's rows only, in block order */
                int64_t kept = 0;
                for (int64_t p = 0; p < count; p++) {
                    if (outs[p] >= row_lo && outs[p] < row_hi) {
                        mine[kept] = ins[p];
                        mine[largest + kept] = outs[p];
                        kept++;
                    }
                }
                ins = mine, outs = mine + largest, count = kept;
            }
            for (int64_t column = column_lo; column < column_hi; column++)
                pair_span(feats, c_in, ins, outs, 0, count, w + column * BLOCK, c_out, out + column * BLOCK);
        }
        free(mine);
    }
    return failed ? ERROR_MEMORY : 0;
}

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_sparse_kernel", "C sparse convolution kernels, called through ctypes.", -1, NULL,
};

PyMODINIT_FUNC PyInit__sparse_kernel(void) { return PyModule_Create(&module); }
