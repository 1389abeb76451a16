/* Sparse convolution kernels in C: kernel maps from a lookup grid, and a convolution with few
 * input channels straight from its neighbour table.
 *
 * Kernel maps. A coordinate set with a dense grid (model/sparse/coords.py) finds the row at
 * cell q as grid[q] (num_in where none): the rows of a kernel map are grid[at[i] + delta[j]]
 * for base row i and offset j. torch builds a map from a dozen whole-array operations (the
 * [K, M] query, the lookup, nonzero, searchsorted, repeat_interleave, the symmetric halves
 * concatenated), ~0.2 ms even for a 33-row map; here it is one pass that writes the pairs
 * where they belong, in the same order (blocks by offset, outputs ascending in each).
 *
 * Gather convolution. The stem of the encoder (6 -> 64 channels over ~13 k voxels, a 3x3x3 kernel) is a dense
 * gather of 27 neighbours per row followed by one matrix product: the gather writes a matrix
 * 27 times the size of the input (zeros for the 62 % of neighbours that are absent) and the
 * product multiplies those zeros too. Here each output row keeps its C_out sums in registers
 * and adds only the neighbours that are present: no gathered matrix, no multiply by zero.
 *
 * The sums run in the order of the dense product's reduction (offsets in table order, then
 * input channels), each term one multiply-add, so they match a GEMM that reduces in that order
 * (MKL's here: bit for bit on the EPYC, tests/test_sparse_kernel.py allows rounding).
 *
 * Called through ctypes (model/sparse/sparse_kernel.py); the Python module stub below only
 * makes the shared object importable, so that the package knows where it was built.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>
#include <string.h>

#if defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 12 && defined(__x86_64__)
/* one copy per x86-64 level, picked when the library loads */
#define VECTOR_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define VECTOR_CLONES
#endif

enum { ERROR_ARGUMENTS = -1, ERROR_OUTSIDE_GRID = -2 };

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

/* ---- gather convolution ---- */

/* 16 floats: one AVX-512 register, two AVX2 ones; GCC lowers it to what the clone has */
typedef float lanes __attribute__((vector_size(64)));
enum { LANES = 16, BLOCK = 4 * LANES };

static inline lanes load(const float *p) {
    lanes v;
    memcpy(&v, p, sizeof v);
    return v;
}

static inline void store(float *p, lanes v) { memcpy(p, &v, sizeof v); }

/* Columns [column, column + 4 * LANES) of one output row: four independent accumulators. */
static inline void row_block(const float *feats, int64_t c_in, const int64_t *neighbours, int64_t k, int64_t absent,
                             const float *weights, int64_t c_out, int64_t column, float *y) {
    lanes a0 = {0}, a1 = {0}, a2 = {0}, a3 = {0};
    for (int64_t j = 0; j < k; j++) {
        const int64_t v = neighbours[j];
        if (v == absent) continue;
        const float *f = feats + v * c_in;
        const float *w = weights + j * c_in * c_out + column;
        for (int64_t c = 0; c < c_in; c++, w += c_out) {
            const float s = f[c];
            a0 += s * load(w);
            a1 += s * load(w + LANES);
            a2 += s * load(w + 2 * LANES);
            a3 += s * load(w + 3 * LANES);
        }
    }
    store(y + column, a0);
    store(y + column + LANES, a1);
    store(y + column + 2 * LANES, a2);
    store(y + column + 3 * LANES, a3);
}

/* Columns [column, column + LANES): the tail of a C_out that is not a multiple of 4 * LANES. */
static inline void row_lanes(const float *feats, int64_t c_in, const int64_t *neighbours, int64_t k, int64_t absent,
                             const float *weights, int64_t c_out, int64_t column, float *y) {
    lanes a = {0};
    for (int64_t j = 0; j < k; j++) {
        const int64_t v = neighbours[j];
        if (v == absent) continue;
        const float *f = feats + v * c_in;
        const float *w = weights + j * c_in * c_out + column;
        for (int64_t c = 0; c < c_in; c++, w += c_out) a += f[c] * load(w);
    }
    store(y + column, a);
}

/* out[u, :] = sum_j sum_c feats[table[u, j], c] * weights[j, c, :] for rows u in [start, stop),
 * where table[u, j] == absent (num_in) marks a missing neighbour. c_out: a multiple of LANES.
 * Returns 0, or ERROR_ARGUMENTS for arguments it does not take. */
VECTOR_CLONES int64_t rise_gather_conv(const float *feats, int64_t num_in, int64_t c_in, const int64_t *table,
                                       int64_t k, const float *weights, int64_t c_out, float *out, int64_t start,
                                       int64_t stop) {
    if (c_out % LANES || c_in < 1 || k < 0 || start < 0 || stop < start) return ERROR_ARGUMENTS;
    const int64_t blocks = c_out - c_out % BLOCK;
    for (int64_t u = start; u < stop; u++) {
        const int64_t *neighbours = table + u * k;
        float *y = out + u * c_out;
        for (int64_t column = 0; column < blocks; column += BLOCK)
            row_block(feats, c_in, neighbours, k, num_in, weights, c_out, column, y);
        for (int64_t column = blocks; column < c_out; column += LANES)
            row_lanes(feats, c_in, neighbours, k, num_in, weights, c_out, column, y);
    }
    return 0;
}

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_sparse_kernel", "C sparse convolution kernels, called through ctypes.", -1, NULL,
};

PyMODINIT_FUNC PyInit__sparse_kernel(void) { return PyModule_Create(&module); }
