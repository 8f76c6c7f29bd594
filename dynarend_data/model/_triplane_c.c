/*
 * C kernels of the triplane (dynarend_data/model/triplane.py, render.py) on the CPU, through
 * dynarend_data/model/kernels.py: the scatter-max of point features onto the planes and the bilinear sampling of the
 * planes at ray samples, each with its gradient.
 *
 * Scatter-max: forward and backward of torch's out.scatter_reduce(0, index, src, reduce="amax", include_self=False)
 * for a row index (N,) broadcast over C channels, with the same values bit for bit:
 *
 *   forward   out[m, c] = max over {n : idx[n] = m} of src[n, c] (first of equal values kept, NaN propagates, as
 *             torch's CPU kernel); rows that no point reaches keep 0 (the zeros the call scatters into);
 *   ties      cnt[m, c] = #{n : idx[n] = m, src[n, c] == out[m, c]}, plus 1 where out[m, c] == 0 (torch's backward
 *             counts the zero "self" entry among the maxima even with include_self=False);
 *   backward  g_src[n, c] = (src[n, c] == out[m, c]) * (grad[m, c] / cnt[m, c]), m = idx[n] (0 * x keeps torch's
 *             signed zeros).
 *
 * torch's own backward of that call runs eight full (N, C) passes with temporaries (gathers of the expanded index,
 * masks cast to float, a scatter_add of the tie counts): 3.5x the forward on the tiny preset's 32768 x 48 points, and
 * 15 % of a training step. Here the forward is two passes and the backward one, with no temporaries; threads split
 * the channels (forward) or the points (backward), which leaves every value's order of operations as it is.
 *
 * Bilinear sampling: sum over the planes xy, xz, yz of F.grid_sample(plane, (col, row), mode="bilinear",
 * padding_mode="border", align_corners=False) (render.py, sample_triplane), on channel-last planes (B, n, n, C): the
 * tokens' own layout, so that each corner is C contiguous floats. The gradient goes to the planes only (the sample
 * positions carry none in the model). Not bit for bit torch's (its CPU kernel vectorises over points, this one over
 * channels; tests/model/test_triplane_c.py bounds the difference); threads split the batch, so a plane's gradient
 * is summed in one fixed order.
 *
 * Built with -fopenmp at compile time only: the GOMP symbols bind at import to the OpenMP runtime torch has loaded,
 * so the threads are torch's own. Arguments come through the buffer protocol (torch tensors via .numpy(), no numpy
 * headers); the GIL is released.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static int check(Py_buffer *b, Py_ssize_t n, const char *fn, const char *name) {
    if (b->len != n) {
        PyErr_Format(PyExc_ValueError, "_triplane_c.%s: %s: expected %zd bytes, found %zd", fn, name, n, b->len);
        return 0;
    }
    return 1;
}

static int check_index(const int64_t *idx, Py_ssize_t N, Py_ssize_t M, const char *fn) {
    for (Py_ssize_t n = 0; n < N; n++) {
        if (idx[n] < 0 || idx[n] >= M) {
            PyErr_Format(PyExc_IndexError, "_triplane_c.%s: index[%zd]: expected 0 <= index < %zd, found %lld", fn, n,
                         M, (long long)idx[n]);
            return 0;
        }
    }
    return 1;
}

PyDoc_STRVAR(amax_forward_doc,
             "amax_forward(src, index, out, cnt, channels, threads)\n\n"
             "Scatter-max of src float32 (N, C) rows into out float32 (M, C) by index int64 (N,); cnt float32 (M, C) "
             "gets the tie counts of the backward (see the module's header). GIL released.");

static PyObject *amax_forward(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bs, bi, bo, bc;
    Py_ssize_t C;
    int threads;
    if (!PyArg_ParseTuple(args, "y*y*w*w*ni", &bs, &bi, &bo, &bc, &C, &threads)) return NULL;
    PyObject *res = NULL;
    uint8_t *hit = NULL;
    const Py_ssize_t N = bi.len / 8, M = C > 0 ? bo.len / (4 * C) : 0;
    if (C <= 0 || threads < 1) {
        PyErr_Format(PyExc_ValueError, "_triplane_c.amax_forward: expected channels > 0 and threads >= 1, found %zd "
                     "and %d", C, threads);
        goto done;
    }
    if (!(check(&bs, N * C * 4, "amax_forward", "src") && check(&bi, N * 8, "amax_forward", "index") &&
          check(&bo, M * C * 4, "amax_forward", "out") && check(&bc, M * C * 4, "amax_forward", "cnt") &&
          check_index(bi.buf, N, M, "amax_forward")))
        goto done;
    hit = calloc((size_t)(M > 0 ? M : 1), 1);
    if (hit == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    const float *src = bs.buf;
    const int64_t *idx = bi.buf;
    float *out = bo.buf, *cnt = bc.buf;
    for (Py_ssize_t n = 0; n < N; n++) hit[idx[n]] = 1;
    const Py_ssize_t nt = threads < C ? threads : C;
#pragma omp parallel for num_threads(nt) schedule(static)
    for (Py_ssize_t t = 0; t < nt; t++) {
        const Py_ssize_t c0 = C * t / nt, c1 = C * (t + 1) / nt;
        for (Py_ssize_t m = 0; m < M; m++)
            for (Py_ssize_t c = c0; c < c1; c++) out[m * C + c] = -INFINITY;
        for (Py_ssize_t n = 0; n < N; n++) {
            float *o = out + idx[n] * C;
            const float *s = src + n * C;
            for (Py_ssize_t c = c0; c < c1; c++) { /* torch: self = isnan(src) ? src : max(self, src), first kept */
                const float v = s[c], cur = o[c];
                o[c] = (v > cur || v != v) ? v : cur;
            }
        }
        for (Py_ssize_t m = 0; m < M; m++) {
            float *o = out + m * C, *k = cnt + m * C;
            for (Py_ssize_t c = c0; c < c1; c++) {
                if (!hit[m]) o[c] = 0.0f;
                k[c] = o[c] == 0.0f ? 1.0f : 0.0f; /* the zero "self" entry */
            }
        }
        for (Py_ssize_t n = 0; n < N; n++) {
            const int64_t m = idx[n];
            const float *o = out + m * C, *s = src + n * C;
            float *k = cnt + m * C;
            for (Py_ssize_t c = c0; c < c1; c++) k[c] += s[c] == o[c] ? 1.0f : 0.0f;
        }
    }
    Py_END_ALLOW_THREADS
    res = Py_NewRef(Py_None);
done:
    free(hit);
    PyBuffer_Release(&bs); PyBuffer_Release(&bi); PyBuffer_Release(&bo); PyBuffer_Release(&bc);
    return res;
}

PyDoc_STRVAR(amax_backward_doc,
             "amax_backward(src, index, out, cnt, grad, grad_src, channels, threads)\n\n"
             "Gradient of amax_forward: grad_src float32 (N, C) from grad float32 (M, C). GIL released.");

static PyObject *amax_backward(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bs, bi, bo, bc, bg, bgs;
    Py_ssize_t C;
    int threads;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*w*ni", &bs, &bi, &bo, &bc, &bg, &bgs, &C, &threads)) return NULL;
    PyObject *res = NULL;
    const Py_ssize_t N = bi.len / 8, M = C > 0 ? bo.len / (4 * C) : 0;
    if (C <= 0 || threads < 1) {
        PyErr_Format(PyExc_ValueError, "_triplane_c.amax_backward: expected channels > 0 and threads >= 1, found %zd "
                     "and %d", C, threads);
        goto done;
    }
    if (!(check(&bs, N * C * 4, "amax_backward", "src") && check(&bi, N * 8, "amax_backward", "index") &&
          check(&bo, M * C * 4, "amax_backward", "out") && check(&bc, M * C * 4, "amax_backward", "cnt") &&
          check(&bg, M * C * 4, "amax_backward", "grad") && check(&bgs, N * C * 4, "amax_backward", "grad_src") &&
          check_index(bi.buf, N, M, "amax_backward")))
        goto done;
    Py_BEGIN_ALLOW_THREADS
    const float *src = bs.buf, *out = bo.buf, *cnt = bc.buf, *grad = bg.buf;
    const int64_t *idx = bi.buf;
    float *gs = bgs.buf;
#pragma omp parallel for num_threads(threads) schedule(static)
    for (Py_ssize_t n = 0; n < N; n++) {
        const int64_t m = idx[n];
        const float *o = out + m * C, *k = cnt + m * C, *g = grad + m * C, *s = src + n * C;
        float *d = gs + n * C;
        for (Py_ssize_t c = 0; c < C; c++) d[c] = (s[c] == o[c] ? 1.0f : 0.0f) * (g[c] / k[c]);
    }
    Py_END_ALLOW_THREADS
    res = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&bs); PyBuffer_Release(&bi); PyBuffer_Release(&bo); PyBuffer_Release(&bc);
    PyBuffer_Release(&bg); PyBuffer_Release(&bgs);
    return res;
}

/* ------------------------------------------------------------------------------------------ bilinear sampling */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && defined(__linux__)
#define CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define CLONES
#endif

typedef struct {
    int64_t off[4]; /* corner offsets in floats: nw, ne, sw, se (row-major n x n cells of C) */
    float w[4];     /* weights; 0 for a corner outside the plane */
    int ok[4];      /* the corner lies on the plane (torch reads and writes only those) */
} Taps;

/* grid_sample's bilinear taps, align_corners=False, padding_mode="border": the unnormalised, clipped index of the
 * row coordinate r (grid y) and the column coordinate c (grid x), both in [-1, 1]. */
static inline void taps(float r, float c, int n, Py_ssize_t C, Taps *t) {
    float iy = ((r + 1.0f) * (float)n - 1.0f) * 0.5f, ix = ((c + 1.0f) * (float)n - 1.0f) * 0.5f;
    const float hi = (float)(n - 1);
    /* border: clip to [0, n - 1]; a NaN becomes 0, as torch's vectorised CPU kernel gives */
    iy = iy > 0.0f ? iy : 0.0f;
    iy = iy < hi ? iy : hi;
    ix = ix > 0.0f ? ix : 0.0f;
    ix = ix < hi ? ix : hi;
    const float fy0 = floorf(iy), fx0 = floorf(ix);
    const int y0 = (int)fy0, x0 = (int)fx0;
    const float dy = iy - fy0, dx = ix - fx0;
    const float w[4] = {(1.0f - dx) * (1.0f - dy), dx * (1.0f - dy), (1.0f - dx) * dy, dx * dy};
    const int ys[4] = {y0, y0, y0 + 1, y0 + 1}, xs[4] = {x0, x0 + 1, x0, x0 + 1};
    for (int k = 0; k < 4; k++) {
        const int ok = ys[k] >= 0 && ys[k] < n && xs[k] >= 0 && xs[k] < n;
        t->off[k] = ok ? ((int64_t)ys[k] * n + xs[k]) * C : 0;
        t->w[k] = ok ? w[k] : 0.0f;
        t->ok[k] = ok;
    }
}

/* The three planes' (row, col) coordinates of a point x, y, z: xy (x, y), xz (x, z), yz (y, z). */
#define PLANE_RC(p, k, r, c)                                                                                       \
    do {                                                                                                           \
        r = (k) == 2 ? (p)[1] : (p)[0];                                                                            \
        c = (k) == 0 ? (p)[1] : (p)[2];                                                                            \
    } while (0)

CLONES static void sample_batch(const float *const planes[3], const float *pts, float *out, int n, Py_ssize_t C,
                                Py_ssize_t P) {
    for (Py_ssize_t i = 0; i < P; i++) {
        float *o = out + i * C;
        for (Py_ssize_t c = 0; c < C; c++) o[c] = 0.0f;
        for (int k = 0; k < 3; k++) {
            float r, cc;
            PLANE_RC(pts + 3 * i, k, r, cc);
            Taps t;
            taps(r, cc, n, C, &t);
            const float *a = planes[k] + t.off[0], *b = planes[k] + t.off[1], *d = planes[k] + t.off[2],
                        *e = planes[k] + t.off[3];
            for (Py_ssize_t c = 0; c < C; c++) o[c] += t.w[0] * a[c] + t.w[1] * b[c] + t.w[2] * d[c] + t.w[3] * e[c];
        }
    }
}

CLONES static void sample_batch_backward(float *const gplanes[3], const float *pts, const float *grad, int n,
                                         Py_ssize_t C, Py_ssize_t P) {
    for (int k = 0; k < 3; k++) memset(gplanes[k], 0, sizeof(float) * (size_t)n * n * C);
    for (Py_ssize_t i = 0; i < P; i++) {
        const float *g = grad + i * C;
        for (int k = 0; k < 3; k++) {
            float r, cc;
            PLANE_RC(pts + 3 * i, k, r, cc);
            Taps t;
            taps(r, cc, n, C, &t);
            for (int q = 0; q < 4; q++) {
                if (!t.ok[q]) continue;
                float *gp = gplanes[k] + t.off[q];
                const float w = t.w[q];
                for (Py_ssize_t c = 0; c < C; c++) gp[c] += w * g[c];
            }
        }
    }
}

PyDoc_STRVAR(sample_doc,
             "sample(f_xy, f_xz, f_yz, points, out, batch, n, channels, threads)\n\n"
             "Bilinear features of points float32 (B, P, 3) in [-1, 1] summed over the channel-last planes float32 "
             "(B, n, n, C) into out float32 (B, P, C) (see the module's header). GIL released.");

static PyObject *sample(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer b0, b1, b2, bp, bo;
    Py_ssize_t B, n, C;
    int threads;
    if (!PyArg_ParseTuple(args, "y*y*y*y*w*nnni", &b0, &b1, &b2, &bp, &bo, &B, &n, &C, &threads)) return NULL;
    PyObject *res = NULL;
    if (B <= 0 || n <= 0 || n > 65536 || C <= 0 || threads < 1) {
        PyErr_Format(PyExc_ValueError, "_triplane_c.sample: expected batch, channels > 0, 0 < n <= 65536 and threads "
                     ">= 1, found %zd, %zd, %zd and %d", B, C, n, threads);
        goto done;
    }
    const Py_ssize_t plane = n * n * C, P = bp.len / (12 * B);
    if (!(check(&b0, B * plane * 4, "sample", "f_xy") && check(&b1, B * plane * 4, "sample", "f_xz") &&
          check(&b2, B * plane * 4, "sample", "f_yz") && check(&bp, B * P * 12, "sample", "points") &&
          check(&bo, B * P * C * 4, "sample", "out")))
        goto done;
    Py_BEGIN_ALLOW_THREADS
#pragma omp parallel for num_threads(threads) schedule(static)
    for (Py_ssize_t b = 0; b < B; b++) {
        const float *pl[3] = {(const float *)b0.buf + b * plane, (const float *)b1.buf + b * plane,
                              (const float *)b2.buf + b * plane};
        sample_batch(pl, (const float *)bp.buf + b * P * 3, (float *)bo.buf + b * P * C, (int)n, C, P);
    }
    Py_END_ALLOW_THREADS
    res = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&b0); PyBuffer_Release(&b1); PyBuffer_Release(&b2); PyBuffer_Release(&bp);
    PyBuffer_Release(&bo);
    return res;
}

PyDoc_STRVAR(sample_backward_doc,
             "sample_backward(points, grad, g_xy, g_xz, g_yz, batch, n, channels, threads)\n\n"
             "Gradient of sample() for the planes: grad float32 (B, P, C) into g_* float32 (B, n, n, C) (written "
             "whole). GIL released.");

static PyObject *sample_backward(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bp, bg, b0, b1, b2;
    Py_ssize_t B, n, C;
    int threads;
    if (!PyArg_ParseTuple(args, "y*y*w*w*w*nnni", &bp, &bg, &b0, &b1, &b2, &B, &n, &C, &threads)) return NULL;
    PyObject *res = NULL;
    if (B <= 0 || n <= 0 || n > 65536 || C <= 0 || threads < 1) {
        PyErr_Format(PyExc_ValueError, "_triplane_c.sample_backward: expected batch, channels > 0, 0 < n <= 65536 "
                     "and threads >= 1, found %zd, %zd, %zd and %d", B, C, n, threads);
        goto done;
    }
    const Py_ssize_t plane = n * n * C, P = bp.len / (12 * B);
    if (!(check(&bp, B * P * 12, "sample_backward", "points") && check(&bg, B * P * C * 4, "sample_backward", "grad") &&
          check(&b0, B * plane * 4, "sample_backward", "g_xy") && check(&b1, B * plane * 4, "sample_backward", "g_xz") &&
          check(&b2, B * plane * 4, "sample_backward", "g_yz")))
        goto done;
    Py_BEGIN_ALLOW_THREADS
#pragma omp parallel for num_threads(threads) schedule(static)
    for (Py_ssize_t b = 0; b < B; b++) {
        float *gp[3] = {(float *)b0.buf + b * plane, (float *)b1.buf + b * plane, (float *)b2.buf + b * plane};
        sample_batch_backward(gp, (const float *)bp.buf + b * P * 3, (const float *)bg.buf + b * P * C, (int)n, C, P);
    }
    Py_END_ALLOW_THREADS
    res = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&bp); PyBuffer_Release(&bg); PyBuffer_Release(&b0); PyBuffer_Release(&b1);
    PyBuffer_Release(&b2);
    return res;
}

static PyMethodDef methods[] = {
    {"amax_forward", amax_forward, METH_VARARGS, amax_forward_doc},
    {"amax_backward", amax_backward, METH_VARARGS, amax_backward_doc},
    {"sample", sample, METH_VARARGS, sample_doc},
    {"sample_backward", sample_backward, METH_VARARGS, sample_backward_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_triplane_c", "C kernels of the triplane on the CPU: scatter-max, bilinear sampling.", -1,
    methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__triplane_c(void) {
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddIntConstant(m, "VERSION", 1) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
