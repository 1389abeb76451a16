/* The exact preprocessing's voxel sums in C: open3d 0.20's `create_from_rgbd_image` followed by
 * `voxel_down_sample`, the same float64 operations in the same order, one pass over the frame.
 *
 * Called through ctypes (model/voxel_kernel.py); the Python module stub below only makes the
 * shared object importable, so that the package knows where it was built.
 *
 * Bit-exactness rests on three things. Every operation is the one open3d (and the numpy replay
 * in model/backproject.py and model/voxel_grid.py) performs: x = (u - cx) * z / fx left to
 * right, index = floor((p - origin) / voxel_size), colour = c / 255.0, sum += value in point
 * order. The build flags forbid contraction into fused multiply-adds (-ffp-contract=off) and
 * nothing here reassociates (no -ffast-math); -fno-trapping-math only lets the compiler
 * vectorise the float32 rounding, it changes no value. Vector and scalar division, floor and
 * conversions round identically (IEEE 754), so the per-CPU clones give the same bits.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 12 && defined(__x86_64__)
/* one copy per x86-64 level, picked when the library loads: the default level has no vector floor */
#define VECTOR_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define VECTOR_CLONES
#endif

enum { PART_ALL = 0, PART_POINTS = 1, PART_COLOURS = 2 };
enum { ERROR_MEMORY = -1, ERROR_CAPACITY = -2, ERROR_PART = -3, ERROR_KEY = -4 };

/* ---- voxel numbering: an open-addressing table from voxel key to its first-occurrence number ---- */

typedef struct {
    int64_t *keys; /* -1 = empty (voxel keys are >= 0) */
    int64_t *numbers;
    uint64_t mask;
    int64_t used;
} VoxelTable;

static uint64_t slot_of(int64_t key, uint64_t mask) { return ((uint64_t)key * 0x9E3779B97F4A7C15ull >> 20) & mask; }

static int table_open(VoxelTable *t, uint64_t capacity) {
    t->keys = malloc(capacity * sizeof(int64_t));
    t->numbers = malloc(capacity * sizeof(int64_t));
    t->mask = capacity - 1;
    t->used = 0;
    if (!t->keys || !t->numbers) {
        free(t->keys);
        free(t->numbers);
        return ERROR_MEMORY;
    }
    memset(t->keys, 0xff, capacity * sizeof(int64_t));
    return 0;
}

static void table_close(VoxelTable *t) {
    free(t->keys);
    free(t->numbers);
}

static int table_grow(VoxelTable *t) {
    VoxelTable bigger;
    if (table_open(&bigger, (t->mask + 1) * 2)) return ERROR_MEMORY;
    for (uint64_t i = 0; i <= t->mask; i++) {
        if (t->keys[i] < 0) continue;
        uint64_t at = slot_of(t->keys[i], bigger.mask);
        while (bigger.keys[at] >= 0) at = (at + 1) & bigger.mask;
        bigger.keys[at] = t->keys[i];
        bigger.numbers[at] = t->numbers[i];
    }
    bigger.used = t->used;
    table_close(t);
    *t = bigger;
    return 0;
}

/* The voxel's number, a new one (stored in *fresh = 1) if the key was not seen before; < 0 on error. */
static int64_t table_number(VoxelTable *t, int64_t key, int64_t capacity, int *fresh) {
    if (key < 0) return ERROR_KEY; /* a point below the grid origin: the bounds were not this frame's */
    uint64_t at = slot_of(key, t->mask);
    while (t->keys[at] >= 0 && t->keys[at] != key) at = (at + 1) & t->mask;
    *fresh = t->keys[at] != key;
    if (!*fresh) return t->numbers[at];
    if (t->used >= capacity) return ERROR_CAPACITY;
    t->keys[at] = key;
    t->numbers[at] = t->used++;
    if ((uint64_t)t->used * 2 > t->mask && table_grow(t)) return ERROR_MEMORY;
    return t->used - 1;
}

/* ---- one row of pixels: coordinates and packed voxel keys, vectorised ---- */

typedef struct {
    double cx, cy, fx, fy, depth_scale;
    double origin[3], voxel_size, ny, nz;
} Geometry;

VECTOR_CLONES static void row_points(const uint16_t *restrict depth, int64_t width, double row, double cx, double fx,
                                     double fy, double depth_scale, double ox, double oy, double oz,
                                     double voxel_size, double ny, double nz, double *restrict xs,
                                     double *restrict ys, double *restrict zs, double *restrict keys) {
    for (int64_t u = 0; u < width; u++) {
        /* RGBD.depth_metres: the float64 product rounded to float32, widened again */
        const double z = (double)(float)((double)depth[u] * depth_scale);
        const double x = (((double)u - cx) * z) / fx;
        const double y = (row * z) / fy;
        /* (ix * ny + iy) * nz + iz in float64, as Grid.keys packs it (exact below 2^53) */
        double key = floor((x - ox) / voxel_size);
        key *= ny;
        key += floor((y - oy) / voxel_size);
        key *= nz;
        key += floor((z - oz) / voxel_size);
        xs[u] = x;
        ys[u] = y;
        zs[u] = z;
        keys[u] = key;
    }
}

/* ---- running sums, continued point after point: open3d's `sum += value` ---- */

typedef struct {
    double *sums;   /* [capacity, 3] of this part */
    double *counts; /* [capacity] or NULL */
    int64_t number; /* the voxel being added to, -1 before the first point */
    double a, b, c, n;
} Running;

static void running_store(Running *r) {
    if (r->number < 0) return;
    double *s = r->sums + 3 * r->number;
    s[0] = r->a;
    s[1] = r->b;
    s[2] = r->c;
    if (r->counts) r->counts[r->number] = r->n;
}

static void running_switch(Running *r, int64_t number, int fresh) {
    running_store(r);
    r->number = number;
    if (fresh) {
        r->a = r->b = r->c = r->n = 0.0;
    } else {
        const double *s = r->sums + 3 * number;
        r->a = s[0];
        r->b = s[1];
        r->c = s[2];
        r->n = r->counts ? r->counts[number] : 0.0;
    }
}

/* Valid pixels are 0 < metres < depth_trunc: the uint16 range [low, low + span], found by wrapping. */
static int is_valid(uint16_t d, uint16_t low, uint16_t span) { return (uint16_t)(d - low) <= span; }

static uint16_t least_of(const uint16_t *restrict values, int64_t n) {
    uint16_t least = UINT16_MAX;
    for (int64_t i = 0; i < n; i++) least = values[i] < least ? values[i] : least;
    return least;
}

static uint16_t greatest_of(const uint16_t *restrict values, int64_t n) {
    uint16_t greatest = 0;
    for (int64_t i = 0; i < n; i++) greatest = values[i] > greatest ? values[i] : greatest;
    return greatest;
}

/* Per-column and per-row least and greatest valid depth (65535 / 0 where none) and the valid count,
 * or ERROR_MEMORY. An invalid pixel counts as 65535 for the least and 0 for the greatest, so every
 * loop is branch-free and vectorises; the rows' extremes are reduced from a row of those values
 * (GCC does not vectorise a select feeding a reduction in the same loop). */
VECTOR_CLONES int64_t rise_depth_extremes(const uint16_t *restrict depth, int64_t height, int64_t width, int64_t low,
                                          int64_t span, uint16_t *restrict column_min, uint16_t *restrict column_max,
                                          uint16_t *restrict row_min, uint16_t *restrict row_max) {
    uint16_t *as_least = malloc(2 * width * sizeof(uint16_t));
    if (!as_least) return ERROR_MEMORY;
    uint16_t *as_greatest = as_least + width;
    int64_t count = 0;
    for (int64_t u = 0; u < width; u++) {
        column_min[u] = UINT16_MAX;
        column_max[u] = 0;
    }
    for (int64_t v = 0; v < height; v++) {
        const uint16_t *restrict line = depth + v * width;
        int64_t valid_in_row = 0;
        for (int64_t u = 0; u < width; u++) {
            const uint16_t d = line[u];
            const int valid = is_valid(d, (uint16_t)low, (uint16_t)span);
            as_least[u] = valid ? d : UINT16_MAX;
            as_greatest[u] = valid ? d : 0;
            valid_in_row += valid;
            column_min[u] = as_least[u] < column_min[u] ? as_least[u] : column_min[u];
            column_max[u] = as_greatest[u] > column_max[u] ? as_greatest[u] : column_max[u];
        }
        count += valid_in_row;
        row_min[v] = least_of(as_least, width);
        row_max[v] = greatest_of(as_greatest, width);
    }
    free(as_least);
    return count;
}

/* Voxel sums of a frame's valid pixels, voxels numbered by first occurrence in pixel order.
 *
 * part: PART_ALL, or PART_POINTS (coordinate sums and counts) / PART_COLOURS (colour sums), which
 * two threads can run at once: each numbers the voxels itself, the same way. keys: each voxel's
 * packed key (may be NULL). Returns the number of voxels, or an ERROR_* code.
 */
int64_t rise_frame_voxel_sums(const uint16_t *depth, const uint8_t *colour, int64_t height, int64_t width,
                              int64_t low, int64_t span, const Geometry *g, int part, int64_t capacity,
                              double *point_sums, double *colour_sums, double *counts, int64_t *keys) {
    if (part != PART_ALL && part != PART_POINTS && part != PART_COLOURS) return ERROR_PART;
    const int points = part != PART_COLOURS, colours = part != PART_POINTS;
    double unit[256]; /* c / 255.0, the same division open3d does per pixel */
    for (int c = 0; c < 256; c++) unit[c] = (double)c / 255.0;
    VoxelTable table;
    if (table_open(&table, 1 << 16)) return ERROR_MEMORY;
    double *buffer = malloc(4 * width * sizeof(double));
    if (!buffer) {
        table_close(&table);
        return ERROR_MEMORY;
    }
    double *xs = buffer, *ys = buffer + width, *zs = buffer + 2 * width, *row_keys = buffer + 3 * width;
    Running at_point = {point_sums, counts, -1, 0, 0, 0, 0}, at_colour = {colour_sums, NULL, -1, 0, 0, 0, 0};
    int64_t result = 0;
    double previous = -1.0;
    for (int64_t v = 0; v < height && result >= 0; v++) {
        const uint16_t *line = depth + v * width;
        const uint8_t *rgb = colour + 3 * v * width;
        row_points(line, width, (double)v - g->cy, g->cx, g->fx, g->fy, g->depth_scale, g->origin[0], g->origin[1],
                   g->origin[2], g->voxel_size, g->ny, g->nz, xs, ys, zs, row_keys);
        for (int64_t u = 0; u < width; u++) {
            if (!is_valid(line[u], (uint16_t)low, (uint16_t)span)) continue;
            if (row_keys[u] != previous) { /* neighbouring pixels mostly share a voxel */
                int fresh;
                const int64_t key = (int64_t)row_keys[u];
                const int64_t number = table_number(&table, key, capacity, &fresh);
                if (number < 0) {
                    result = number;
                    break;
                }
                if (fresh && keys) keys[number] = key;
                if (points) running_switch(&at_point, number, fresh);
                if (colours) running_switch(&at_colour, number, fresh);
                previous = row_keys[u];
            }
            if (points) {
                at_point.a += xs[u];
                at_point.b += ys[u];
                at_point.c += zs[u];
                at_point.n += 1.0;
            }
            if (colours) {
                at_colour.a += unit[rgb[3 * u]];
                at_colour.b += unit[rgb[3 * u + 1]];
                at_colour.c += unit[rgb[3 * u + 2]];
            }
        }
    }
    if (result >= 0) {
        if (points) running_store(&at_point);
        if (colours) running_store(&at_colour);
        result = table.used;
    }
    free(buffer);
    table_close(&table);
    return result;
}

/* ---- open3d's row order: the iteration order of libstdc++'s unordered_map, replayed ---- */

/* open3d's hash_eigen of the voxel's int32 indices: boost's hash_combine over std::hash<int>, which
 * converts (sign-extends) each index to size_t. */
static uint64_t hash_eigen3(int64_t ix, int64_t iy, int64_t iz) {
    const int64_t index[3] = {ix, iy, iz};
    uint64_t seed = 0;
    for (int axis = 0; axis < 3; axis++) seed ^= (uint64_t)index[axis] + 0x9E3779B9ull + (seed << 6) + (seed >> 2);
    return seed;
}

/* The order in which a std::unordered_map (libstdc++'s _Hashtable, unique keys) iterates keys
 * inserted in first-occurrence order: one singly linked list through every node, each bucket
 * remembering the node before its first one. A key whose bucket has nodes goes first in that
 * bucket's run; a key whose bucket is empty goes to the front of the list (libstdc++'s
 * _M_insert_bucket_begin), and before the insertion that would exceed the bucket count the
 * table grows to the next count of `schedule` and relinks the old list in order by the same
 * rules (_M_rehash_aux). keys: the voxels' packed keys (ix * ny + iy) * nz + iz, in insertion
 * order; schedule: the bucket counts the table passes through (1 first); order: the insertion
 * ranks in iteration order. Returns 0, ERROR_CAPACITY past the schedule, or ERROR_MEMORY. */
int64_t rise_open3d_order(const int64_t *keys, int64_t n, int64_t ny, int64_t nz, const int64_t *schedule,
                          int64_t steps, int64_t *order) {
    if (n == 0) return 0;
    if (n > schedule[steps - 1]) return ERROR_CAPACITY;
    const int64_t before_begin = n, none = -1; /* node n stands for the list head's predecessor */
    int64_t *next = malloc((n + 1) * sizeof(int64_t));
    uint64_t *hashes = malloc(n * sizeof(uint64_t));
    int64_t *buckets = NULL, bucket_count = 0, step = 1; /* the first key comes after growing from 1 bucket */
    int64_t result = 0;
    if (!next || !hashes) {
        result = ERROR_MEMORY;
        goto done;
    }
    for (int64_t i = 0; i < n; i++) {
        const int64_t key = keys[i], iz = key % nz, rest = key / nz;
        hashes[i] = hash_eigen3(rest / ny, rest % ny, iz);
    }
    next[before_begin] = none;
    for (int64_t rank = 0; rank < n; rank++) {
        if (rank >= bucket_count) { /* grow: the table holds bucket_count keys before the next one */
            while (step < steps && schedule[step] <= rank) step++;
            bucket_count = schedule[step];
            free(buckets);
            buckets = malloc(bucket_count * sizeof(int64_t));
            if (!buckets) {
                result = ERROR_MEMORY;
                goto done;
            }
            for (int64_t b = 0; b < bucket_count; b++) buckets[b] = none;
            int64_t node = next[before_begin], first_bucket = 0;
            next[before_begin] = none;
            while (node != none) {
                const int64_t following = next[node], bucket = (int64_t)(hashes[node] % (uint64_t)bucket_count);
                if (buckets[bucket] == none) {
                    next[node] = next[before_begin];
                    next[before_begin] = node;
                    buckets[bucket] = before_begin;
                    if (next[node] != none) buckets[first_bucket] = node;
                    first_bucket = bucket;
                } else {
                    next[node] = next[buckets[bucket]];
                    next[buckets[bucket]] = node;
                }
                node = following;
            }
        }
        const int64_t bucket = (int64_t)(hashes[rank] % (uint64_t)bucket_count);
        if (buckets[bucket] != none) {
            next[rank] = next[buckets[bucket]];
            next[buckets[bucket]] = rank;
        } else {
            next[rank] = next[before_begin];
            next[before_begin] = rank;
            if (next[rank] != none) buckets[(int64_t)(hashes[next[rank]] % (uint64_t)bucket_count)] = rank;
            buckets[bucket] = before_begin;
        }
    }
    int64_t at = 0;
    for (int64_t node = next[before_begin]; node != none; node = next[node]) order[at++] = node;
done:
    free(next);
    free(hashes);
    free(buckets);
    return result;
}

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_voxel_kernel", "C voxel sums for the exact preprocessing, called through ctypes.", -1, NULL,
};

PyMODINIT_FUNC PyInit__voxel_kernel(void) { return PyModule_Create(&module); }
