/*
 * C kernel of the triplane's scatter-max (dynarend_data/model/triplane.py, _scatter_max) on the CPU: forward and
 * backward of torch's out.scatter_reduce(0, index, src, reduce="amax", include_self=False) for a row index (N,)
 * broadcast over C channels, with the same values bit for bit:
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
 * 15 % of a training step. Here the forward is two passes and the backward one, with no temporaries.
 *
 * Arguments come through the buffer protocol (torch tensors via .numpy(), no numpy headers); the GIL is released.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static int check(Py_buffer *b, Py_ssize_t n, const char *fn, const char *name) {
    if (b->len != n) {
        PyErr_Format(PyExc_ValueError, "_scatter_c.%s: %s: expected %zd bytes, found %zd", fn, name, n, b->len);
        return 0;
    }
    return 1;
}

static int check_index(const int64_t *idx, Py_ssize_t N, Py_ssize_t M, const char *fn) {
    for (Py_ssize_t n = 0; n < N; n++) {
        if (idx[n] < 0 || idx[n] >= M) {
            PyErr_Format(PyExc_IndexError, "_scatter_c.%s: index[%zd]: expected 0 <= index < %zd, found %lld", fn, n,
                         M, (long long)idx[n]);
            return 0;
        }
    }
    return 1;
}

PyDoc_STRVAR(amax_forward_doc,
             "amax_forward(src, index, out, cnt, channels)\n\n"
             "Scatter-max of src float32 (N, C) rows into out float32 (M, C) by index int64 (N,); cnt float32 (M, C) "
             "gets the tie counts of the backward (see the module's header). GIL released.");

static PyObject *amax_forward(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bs, bi, bo, bc;
    Py_ssize_t C;
    if (!PyArg_ParseTuple(args, "y*y*w*w*n", &bs, &bi, &bo, &bc, &C)) return NULL;
    PyObject *res = NULL;
    uint8_t *hit = NULL;
    const Py_ssize_t N = bi.len / 8, M = C > 0 ? bo.len / (4 * C) : 0;
    if (C <= 0) {
        PyErr_Format(PyExc_ValueError, "_scatter_c.amax_forward: channels: expected > 0, found %zd", C);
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
    for (Py_ssize_t n = 0; n < N; n++) {
        const int64_t m = idx[n];
        float *o = out + m * C;
        const float *s = src + n * C;
        if (!hit[m]) {
            hit[m] = 1;
            memcpy(o, s, (size_t)C * sizeof(float));
            continue;
        }
        for (Py_ssize_t c = 0; c < C; c++) { /* torch: self = isnan(src) ? src : max(self, src), first kept */
            const float v = s[c], cur = o[c];
            o[c] = (v > cur || v != v) ? v : cur;
        }
    }
    for (Py_ssize_t m = 0; m < M; m++) {
        float *o = out + m * C, *k = cnt + m * C;
        if (!hit[m]) memset(o, 0, (size_t)C * sizeof(float));
        for (Py_ssize_t c = 0; c < C; c++) k[c] = o[c] == 0.0f ? 1.0f : 0.0f; /* the zero "self" entry */
    }
    for (Py_ssize_t n = 0; n < N; n++) {
        const int64_t m = idx[n];
        const float *o = out + m * C, *s = src + n * C;
        float *k = cnt + m * C;
        for (Py_ssize_t c = 0; c < C; c++) k[c] += s[c] == o[c] ? 1.0f : 0.0f;
    }
    Py_END_ALLOW_THREADS
    res = Py_NewRef(Py_None);
done:
    free(hit);
    PyBuffer_Release(&bs); PyBuffer_Release(&bi); PyBuffer_Release(&bo); PyBuffer_Release(&bc);
    return res;
}

PyDoc_STRVAR(amax_backward_doc,
             "amax_backward(src, index, out, cnt, grad, grad_src, channels)\n\n"
             "Gradient of amax_forward: grad_src float32 (N, C) from grad float32 (M, C). GIL released.");

static PyObject *amax_backward(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bs, bi, bo, bc, bg, bgs;
    Py_ssize_t C;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*w*n", &bs, &bi, &bo, &bc, &bg, &bgs, &C)) return NULL;
    PyObject *res = NULL;
    const Py_ssize_t N = bi.len / 8, M = C > 0 ? bo.len / (4 * C) : 0;
    if (C <= 0) {
        PyErr_Format(PyExc_ValueError, "_scatter_c.amax_backward: channels: expected > 0, found %zd", C);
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

static PyMethodDef methods[] = {
    {"amax_forward", amax_forward, METH_VARARGS, amax_forward_doc},
    {"amax_backward", amax_backward, METH_VARARGS, amax_backward_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_scatter_c", "C kernel of the triplane's scatter-max on the CPU.", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__scatter_c(void) {
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddIntConstant(m, "VERSION", 1) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
