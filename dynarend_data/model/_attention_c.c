/*
 * C kernel of the Transformer's self-attention on the CPU (dynarend_data/model/transformer.py, attention()):
 * softmax(q k^T * scale + key mask) v and its gradient, for small head widths (the tiny preset's 12).
 *
 * Why: torch's CPU flash-attention kernel runs its products through GEMM calls whose inner dimension is the head
 * width; at 12 channels they run at a third of the machine's peak, and attention was 45 % of a tiny training step
 * (BENCHMARKS.md, Trainer speed). Here each (batch, head) pair keeps K and V transposed (channel-major, keys padded to
 * a multiple of 16) so that every product is a 16-key vector FMA over the channels, with the scores of a block of 8
 * queries in registers; the whole score row (T floats) stays in L1, so there is no online rescaling: the row max,
 * exp and sum run over the finished row, as the textbook softmax does.
 *
 *   forward   s = (q . k) * scale, -inf at masked keys; m = max s; p = exp(s - m); l = sum p; o = (p v) / l;
 *             lse = m + log l (saved for the backward)
 *   backward  p = exp(s - lse); dv = p^T do; dp = do v^T; D = rowsum(do * o); ds = p * (dp - D);
 *             dq = ds k * scale; dk = ds^T q * scale
 *
 * The values differ from torch's in the last bits (another summation order and exp); the tests bound the difference
 * (tests/model/test_attention_c.py). exp is a Cephes-style polynomial on 16-lane GCC vectors (no libm call per lane,
 * < 2 ulp on the softmax's range); lanes below -87 (masked keys) are exactly 0. The per-pair routines are built for
 * x86-64-v4 (AVX-512), v3 (AVX2 + FMA) and the baseline, chosen at load time (GCC target_clones), so the wheel stays
 * portable while the machine's vectors are used. One call handles pairs [p0, p1) with the GIL released,
 * split over OpenMP threads: built with -fopenmp but not linked to a runtime, its GOMP symbols bind at import to the
 * one torch has loaded, so the work runs on torch's own pool (Python threads lost their core to torch's spinning
 * workers). Buffers come through the buffer protocol.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__GNUC__) || defined(__clang__)
#define INLINE static inline __attribute__((always_inline))
#pragma GCC diagnostic ignored "-Wpsabi" /* the 64-byte vectors never cross a call: every helper is inlined */
#else
#error "_attention_c needs GCC or clang vector extensions"
#endif

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && defined(__linux__)
#define CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define CLONES
#endif

#define VL 16 /* lanes of a vector */
#define QB 8  /* queries per block */
#define DB 8  /* channels per accumulator block */

typedef float vf __attribute__((vector_size(4 * VL)));
typedef int32_t vi __attribute__((vector_size(4 * VL)));

INLINE vf vload(const float *p) {
    vf v;
    memcpy(&v, p, sizeof v);
    return v;
}
INLINE void vstore(float *p, vf v) { memcpy(p, &v, sizeof v); }
INLINE vf vzero(void) { return (vf){0}; }
INLINE vf vset(float x) { return vzero() + x; }
INLINE vf vmax(vf a, vf b) {
    vi m = a > b;
    return (vf)(((vi)a & m) | ((vi)b & ~m));
}
INLINE float hsum(vf v) { /* a tree: four dependent adds, not sixteen */
    float a[VL / 2], b[VL / 4];
    for (int i = 0; i < VL / 2; i++) a[i] = v[i] + v[i + VL / 2];
    for (int i = 0; i < VL / 4; i++) b[i] = a[i] + a[i + VL / 4];
    return (b[0] + b[2]) + (b[1] + b[3]);
}
INLINE float hmax(vf v) {
    float s = v[0];
    for (int i = 1; i < VL; i++) s = v[i] > s ? v[i] : s;
    return s;
}

/* exp(x) for x <= 0 (scores minus their row max or lse); lanes below -87 (masked keys: -inf) give exactly 0, NaN
 * lanes stay NaN (a NaN in q or k makes the output NaN, as in torch). */
INLINE vf vexp(vf x) {
    const vi keep = ~(x < vset(-87.0f));
    x = (vf)(((vi)x & keep) | ((vi)vset(-87.0f) & ~keep));
    const vf n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f; /* round(x / ln 2) */
    vf r = x - n * 0.693359375f;
    r = r - n * -2.12194440e-4f;
    vf p = vset(1.9875691500e-4f);
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    const vf y = p * (r * r) + r + 1.0f;
    const vi e = (__builtin_convertvector(n, vi) + 127) << 23;
    return (vf)((vi)(y * (vf)e) & keep);
}

typedef struct {
    int T, D, Tp;
    float scale;
} Shape;

/* K and V of one pair transposed into (D, Tp), zero-padded; the key bias row: 0 or -inf (masked or padding). */
INLINE void transpose_in(const Shape *s, const float *k, const float *v, const uint8_t *km, float *Kt, float *Vt,
                         float *bias) {
    const int T = s->T, D = s->D, Tp = s->Tp;
    for (int j = 0; j < Tp; j++) {
        for (int d = 0; d < D; d++) {
            Kt[d * Tp + j] = j < T ? k[j * D + d] : 0.0f;
            Vt[d * Tp + j] = j < T ? v[j * D + d] : 0.0f;
        }
        bias[j] = j < T && km[j] ? 0.0f : -INFINITY;
    }
}

/* Rows i0 .. i0 + QB of x (T, D) transposed into xT (D, QB) (rows past T repeat the last: their results are not
 * used), so that the block's scalars sit at constant offsets of one pointer. */
INLINE void block_T(const Shape *s, const float *x, int i0, float *xT) {
    const int T = s->T, D = s->D;
    for (int a = 0; a < QB; a++) {
        const float *r = x + (size_t)(i0 + a < T ? i0 + a : T - 1) * D;
        for (int d = 0; d < D; d++) xT[d * QB + a] = r[d];
    }
}

/* Scores of the query block qT (block_T): S rows of Tp; with
 * rowmax, each row's max too (eight independent chains here, not one long one after the row is done). */
INLINE void scores(const Shape *s, const float *qT, const float *Kt, const float *bias, float *S, float *rowmax) {
    const int D = s->D, Tp = s->Tp;
    vf mx[QB];
    for (int a = 0; a < QB; a++) mx[a] = vset(-INFINITY);
    for (int jc = 0; jc < Tp; jc += VL) {
        vf acc[QB];
        for (int a = 0; a < QB; a++) acc[a] = vzero();
        for (int d = 0; d < D; d++) {
            const vf kv = vload(Kt + d * Tp + jc);
            for (int a = 0; a < QB; a++) acc[a] += kv * qT[d * QB + a];
        }
        const vf b = vload(bias + jc);
        for (int a = 0; a < QB; a++) {
            const vf sc = acc[a] * s->scale + b;
            vstore(S + a * Tp + jc, sc);
            if (rowmax != NULL) mx[a] = vmax(mx[a], sc);
        }
    }
    if (rowmax != NULL)
        for (int a = 0; a < QB; a++) rowmax[a] = hmax(mx[a]);
}

/* out[d] = sum_j row[j] * Xt[d, j] for d < D (a row of P or dS times V or K). */
INLINE void row_times_n(int Tp, const float *row, const float *Xt, float *out, float mul, int nd) {
    vf acc[DB];
    for (int e = 0; e < DB; e++) acc[e] = vzero();
    for (int jc = 0; jc < Tp; jc += VL) {
        const vf p = vload(row + jc);
        for (int e = 0; e < nd; e++) acc[e] += p * vload(Xt + e * Tp + jc);
    }
    for (int e = 0; e < nd; e++) out[e] = hsum(acc[e]) * mul;
}

INLINE void row_times(const Shape *s, const float *row, const float *Xt, float *out, float mul) {
    const int D = s->D, Tp = s->Tp;
    int d0 = 0;
    for (; d0 + DB <= D; d0 += DB) row_times_n(Tp, row, Xt + d0 * Tp, out + d0, mul, DB); /* unrolled */
    if (D - d0 == 4) row_times_n(Tp, row, Xt + d0 * Tp, out + d0, mul, 4);           /* 12 = 8 + 4 */
    else if (D > d0) row_times_n(Tp, row, Xt + d0 * Tp, out + d0, mul, D - d0);
}

CLONES static void forward_pair(const Shape *s, const float *q, const float *k, const float *v, const uint8_t *km,
                                float *o, float *lse, float *work) {
    const int T = s->T, D = s->D, Tp = s->Tp;
    float *Kt = work, *Vt = Kt + (size_t)D * Tp, *bias = Vt + (size_t)D * Tp, *S = bias + Tp, *qT = S + QB * Tp;
    transpose_in(s, k, v, km, Kt, Vt, bias);
    for (int i0 = 0; i0 < T; i0 += QB) {
        float rowmax[QB];
        block_T(s, q, i0, qT);
        scores(s, qT, Kt, bias, S, rowmax);
        for (int a = 0; a < QB && i0 + a < T; a++) {
            float *row = S + a * Tp;
            const float m = rowmax[a];
            float *oi = o + (size_t)(i0 + a) * D;
            if (m == -INFINITY) { /* every key masked: 0, as torch's CPU flash kernel gives (no gradient) */
                for (int d = 0; d < D; d++) oi[d] = 0.0f;
                lse[i0 + a] = -INFINITY;
                continue;
            }
            vf ls = vzero();
            for (int jc = 0; jc < Tp; jc += VL) {
                const vf p = vexp(vload(row + jc) - m);
                vstore(row + jc, p);
                ls += p;
            }
            const float l = hsum(ls);
            row_times(s, row, Vt, oi, 1.0f / l);
            lse[i0 + a] = m + logf(l);
        }
    }
}

CLONES static void backward_pair(const Shape *s, const float *q, const float *k, const float *v, const uint8_t *km,
                                 const float *o, const float *lse, const float *dout, float *dq, float *dk, float *dv,
                                 float *work) {
    const int T = s->T, D = s->D, Tp = s->Tp;
    float *Kt = work, *Vt = Kt + (size_t)D * Tp, *dKt = Vt + (size_t)D * Tp, *dVt = dKt + (size_t)D * Tp;
    float *bias = dVt + (size_t)D * Tp, *P = bias + Tp, *dS = P + QB * Tp, *Dl = dS + QB * Tp, *qT = Dl + T;
    float *dT = qT + (size_t)D * QB;
    transpose_in(s, k, v, km, Kt, Vt, bias);
    memset(dKt, 0, sizeof(float) * 2 * (size_t)D * Tp); /* dKt and dVt */
    for (int i = 0; i < T; i++) {
        float acc = 0.0f;
        for (int d = 0; d < D; d++) acc += dout[(size_t)i * D + d] * o[(size_t)i * D + d];
        Dl[i] = acc;
    }
    for (int i0 = 0; i0 < T; i0 += QB) {
        block_T(s, q, i0, qT);
        block_T(s, dout, i0, dT);
        scores(s, qT, Kt, bias, P, NULL);
        for (int a = 0; a < QB; a++) {
            float *row = P + a * Tp;
            const int live = i0 + a < T && lse[i0 + a] != -INFINITY;
            const float l = live ? lse[i0 + a] : 0.0f;
            for (int jc = 0; jc < Tp; jc += VL) vstore(row + jc, live ? vexp(vload(row + jc) - l) : vzero());
        }
        /* dp = do v^T (the same product as the scores, with do for q), then ds = p * (dp - D) */
        for (int jc = 0; jc < Tp; jc += VL) {
            vf acc[QB];
            for (int a = 0; a < QB; a++) acc[a] = vzero();
            for (int d = 0; d < D; d++) {
                const vf vv = vload(Vt + d * Tp + jc);
                for (int a = 0; a < QB; a++) acc[a] += vv * dT[d * QB + a];
            }
            for (int a = 0; a < QB; a++) {
                const float Da = i0 + a < T ? Dl[i0 + a] : 0.0f;
                vstore(dS + a * Tp + jc, vload(P + a * Tp + jc) * (acc[a] - Da));
            }
        }
        /* dv += p^T do, dk += ds^T q: per 16 keys, the block's 8 rows stay in registers */
        for (int jc = 0; jc < Tp; jc += VL) {
            vf pa[QB], sa[QB];
            for (int a = 0; a < QB; a++) {
                pa[a] = vload(P + a * Tp + jc);
                sa[a] = vload(dS + a * Tp + jc);
            }
            for (int d = 0; d < D; d++) {
                vf x = vload(dVt + d * Tp + jc), y = vload(dKt + d * Tp + jc);
                for (int a = 0; a < QB; a++) {
                    x += pa[a] * dT[d * QB + a];
                    y += sa[a] * qT[d * QB + a];
                }
                vstore(dVt + d * Tp + jc, x);
                vstore(dKt + d * Tp + jc, y);
            }
        }
        /* dq = ds k * scale */
        for (int a = 0; a < QB && i0 + a < T; a++) row_times(s, dS + a * Tp, Kt, dq + (size_t)(i0 + a) * D, s->scale);
    }
    for (int j = 0; j < T; j++) {
        for (int d = 0; d < D; d++) {
            dk[(size_t)j * D + d] = dKt[d * Tp + j] * s->scale;
            dv[(size_t)j * D + d] = dVt[d * Tp + j];
        }
    }
}

static int check(Py_buffer *b, Py_ssize_t n, const char *fn, const char *name) {
    if (b->len != n) {
        PyErr_Format(PyExc_ValueError, "_attention_c.%s: %s: expected %zd bytes, found %zd", fn, name, n, b->len);
        return 0;
    }
    return 1;
}

static int check_shape(const char *fn, Py_ssize_t B, Py_ssize_t H, Py_ssize_t T, Py_ssize_t D, Py_ssize_t p0,
                       Py_ssize_t p1, int threads) {
    if (B <= 0 || H <= 0 || T <= 0 || D <= 0 || T > (1 << 24) || D > 4096 || D * (T + VL) > (1 << 30) || p0 < 0 ||
        p1 > B * H || p0 > p1 || threads < 1) { /* D * Tp indexes the transposed K and V in int */
        PyErr_Format(PyExc_ValueError, "_attention_c.%s: expected B, H, T, D > 0 (T < 2**24, D <= 4096, D T < 2**30), "
                     "0 <= p0 "
                     "<= p1 <= B * H and threads >= 1, found B %zd, H %zd, T %zd, D %zd, p0 %zd, p1 %zd, threads %d",
                     fn, B, H, T, D, p0, p1, threads);
        return 0;
    }
    return 1;
}

PyDoc_STRVAR(forward_doc,
             "forward(q, k, v, key_mask, out, lse, B, H, T, D, scale, p0, p1, threads)\n\n"
             "Attention of (batch, head) pairs [p0, p1) on threads OpenMP threads: q, k, v float32 (B, H, T, D); "
             "key_mask uint8 (B, T), 1 = attend; out float32 (B, H, T, D); lse float32 (B, H, T). GIL released.");

static PyObject *forward(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bq, bk, bv, bm, bo, bl;
    Py_ssize_t B, H, T, D, p0, p1;
    double scale;
    int threads;
    if (!PyArg_ParseTuple(args, "y*y*y*y*w*w*nnnndnni", &bq, &bk, &bv, &bm, &bo, &bl, &B, &H, &T, &D, &scale, &p0,
                          &p1, &threads))
        return NULL;
    PyObject *res = NULL;
    if (!check_shape("forward", B, H, T, D, p0, p1, threads)) goto done;
    const Py_ssize_t n = B * H * T * D * 4;
    if (!(check(&bq, n, "forward", "q") && check(&bk, n, "forward", "k") && check(&bv, n, "forward", "v") &&
          check(&bm, B * T, "forward", "key_mask") && check(&bo, n, "forward", "out") &&
          check(&bl, B * H * T * 4, "forward", "lse")))
        goto done;
    const Shape s = {(int)T, (int)D, (int)((T + VL - 1) / VL * VL), (float)scale};
    const size_t nwork = (size_t)2 * D * s.Tp + s.Tp + (size_t)QB * s.Tp + (size_t)D * QB;
    int failed = 0;
    Py_BEGIN_ALLOW_THREADS
#pragma omp parallel num_threads(threads) reduction(| : failed)
    {
        float *work = malloc(sizeof(float) * nwork);
        if (work == NULL) failed = 1;
#pragma omp for schedule(static)
        for (Py_ssize_t p = p0; p < p1; p++) {
            if (work == NULL) continue;
            const size_t off = (size_t)p * T * D;
            forward_pair(&s, (const float *)bq.buf + off, (const float *)bk.buf + off, (const float *)bv.buf + off,
                         (const uint8_t *)bm.buf + (p / H) * T, (float *)bo.buf + off, (float *)bl.buf + p * T, work);
        }
        free(work);
    }
    Py_END_ALLOW_THREADS
    if (failed) {
        PyErr_NoMemory();
        goto done;
    }
    res = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&bq); PyBuffer_Release(&bk); PyBuffer_Release(&bv); PyBuffer_Release(&bm);
    PyBuffer_Release(&bo); PyBuffer_Release(&bl);
    return res;
}

PyDoc_STRVAR(backward_doc,
             "backward(q, k, v, key_mask, out, lse, grad_out, grad_q, grad_k, grad_v, B, H, T, D, scale, p0, p1, "
             "threads)\n\n"
             "Gradient of forward() for pairs [p0, p1) into grad_q, grad_k, grad_v float32 (B, H, T, D). GIL "
             "released.");

static PyObject *backward(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bq, bk, bv, bm, bo, bl, bg, bdq, bdk, bdv;
    Py_ssize_t B, H, T, D, p0, p1;
    double scale;
    int threads;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*w*w*w*nnnndnni", &bq, &bk, &bv, &bm, &bo, &bl, &bg, &bdq, &bdk, &bdv,
                          &B, &H, &T, &D, &scale, &p0, &p1, &threads))
        return NULL;
    PyObject *res = NULL;
    if (!check_shape("backward", B, H, T, D, p0, p1, threads)) goto done;
    const Py_ssize_t n = B * H * T * D * 4;
    if (!(check(&bq, n, "backward", "q") && check(&bk, n, "backward", "k") && check(&bv, n, "backward", "v") &&
          check(&bm, B * T, "backward", "key_mask") && check(&bo, n, "backward", "out") &&
          check(&bl, B * H * T * 4, "backward", "lse") && check(&bg, n, "backward", "grad_out") &&
          check(&bdq, n, "backward", "grad_q") && check(&bdk, n, "backward", "grad_k") &&
          check(&bdv, n, "backward", "grad_v")))
        goto done;
    const Shape s = {(int)T, (int)D, (int)((T + VL - 1) / VL * VL), (float)scale};
    const size_t nwork = (size_t)4 * D * s.Tp + s.Tp + (size_t)2 * QB * s.Tp + (size_t)T + (size_t)2 * D * QB;
    int failed = 0;
    Py_BEGIN_ALLOW_THREADS
#pragma omp parallel num_threads(threads) reduction(| : failed)
    {
        float *work = malloc(sizeof(float) * nwork);
        if (work == NULL) failed = 1;
#pragma omp for schedule(static)
        for (Py_ssize_t p = p0; p < p1; p++) {
            if (work == NULL) continue;
            const size_t off = (size_t)p * T * D;
            backward_pair(&s, (const float *)bq.buf + off, (const float *)bk.buf + off, (const float *)bv.buf + off,
                          (const uint8_t *)bm.buf + (p / H) * T, (const float *)bo.buf + off,
                          (const float *)bl.buf + p * T, (const float *)bg.buf + off, (float *)bdq.buf + off,
                          (float *)bdk.buf + off, (float *)bdv.buf + off, work);
        }
        free(work);
    }
    Py_END_ALLOW_THREADS
    if (failed) {
        PyErr_NoMemory();
        goto done;
    }
    res = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&bq); PyBuffer_Release(&bk); PyBuffer_Release(&bv); PyBuffer_Release(&bm);
    PyBuffer_Release(&bo); PyBuffer_Release(&bl); PyBuffer_Release(&bg); PyBuffer_Release(&bdq);
    PyBuffer_Release(&bdk); PyBuffer_Release(&bdv);
    return res;
}

static PyMethodDef methods[] = {
    {"forward", forward, METH_VARARGS, forward_doc},
    {"backward", backward, METH_VARARGS, backward_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_attention_c", "C kernel of the Transformer's self-attention on the CPU.", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__attention_c(void) {
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddIntConstant(m, "VERSION", 1) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
