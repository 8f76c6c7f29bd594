/*
 * C kernel of render_points(method="pullpush") on the CPU: the whole render of a range of poses.
 *
 * A faithful port of the torch reference in dynarend_data/geometry/splat.py (_zbuffer(centred=True), _pullpush,
 * _outline) and dynarend_data/geometry/pullpush.py (pullpush_fill with radii, blend_samples): same keys, same
 * tolerances, same float32 arithmetic in the same order (the projection as torch's baddbmm: ((b + a0 x) + a1 y) +
 * a2 z; no FMA: built with -ffp-contract=off), so the z-buffers, masks and depths are identical; torch's bilinear and
 * vectorised exp kernels round a few colours differently by an ulp (one level after rounding, now and then). See
 * those modules for the method; the comments here only name the step each loop ports.
 *
 * One call renders poses [f0, f1) with the GIL released; Python runs one call per thread on a share of the poses
 * (no OpenMP: torch ships its own runtime). Arguments come through the buffer protocol (no numpy headers): points
 * as float32 SoA x[], y[], z[] (the projection's contiguous loads) and as (N, 8) float32 records x, y, z, radius,
 * RGB bytes + a pad byte, 3 pads (the per-pixel gather of the winners: one cache line per point, not five misses;
 * records() fills them); per pose a float32 3 x 4 matrix [A | b], the pixel-from-base projection with the principal
 * point + 1.5 as in _zbuffer (A p + b = ((u + 1.5) z, (v + 1.5) z, z)); outputs rgb uint8 (F, H, W, 3), depth
 * float32 (F, H, W) and mask bool (F, H, W), written for the poses rendered.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__GNUC__) || defined(__clang__)
#define INLINE static inline __attribute__((always_inline))
#else
#define INLINE static inline
#endif

#define NCH 6 /* pyramid channels: weight, depth, radius, r, g, b */
#define EMPTY_KEY UINT64_MAX
#define BLOCK 256
#define PREFETCH 128 /* pixels ahead */

typedef struct {
    Py_ssize_t N;
    int W, H, levels, trim, blend;
    float near, f, dt, max_r, c_r4, c_r2; /* dt < 0: no depth tolerance given */
    const float *x, *y, *z; /* SoA, for the projection */
    const float *rec;       /* (N, 8): x, y, z, radius, RGB bytes, padding: the per-pixel gather */
} Params;

typedef struct {
    uint64_t *keys;    /* H * W z-buffer */
    float *s[16];      /* pyramid sums per level, NCH floats per cell (level 0: the padded image) */
    float *front[16];  /* front depth per level */
    float *mean_a, *mean_b; /* push: mean values at the coarse and the fine level */
    uint8_t *valid_a, *valid_b;
    float *fr_a, *fr_b;     /* push: front at the coarse and the fine level */
    float *zlim, *zbehind, *cover; /* per coarse cell */
    uint8_t *okc;           /* per coarse cell: valid and its radius reaches that level */
    uint8_t *filled;        /* level 0 (padded) */
    float *du, *dv;         /* level 0 (H * W) */
    uint8_t *mask;          /* H * W */
    float *zo, *ro, *rgbo;  /* H * W, rgbo 3 per pixel */
    float *acc;             /* blend: a ring of 3 rows of 9 bordered planes */
    float *blended;         /* blend: 4 rows of sums */
    uint8_t *outl;          /* H * W */
    int32_t *bpix;          /* projection block */
    uint32_t *bhigh;
} Work;

static void work_free(Work *w, int levels) {
    free(w->keys);
    for (int l = 0; l <= levels; l++) {
        free(w->s[l]);
        free(w->front[l]);
    }
    free(w->mean_a); free(w->mean_b); free(w->valid_a); free(w->valid_b); free(w->fr_a); free(w->fr_b);
    free(w->zlim); free(w->zbehind); free(w->cover); free(w->okc); free(w->filled); free(w->du); free(w->dv);
    free(w->mask); free(w->zo); free(w->ro); free(w->rgbo); free(w->acc); free(w->blended); free(w->outl);
    free(w->bpix); free(w->bhigh);
}

static int work_alloc(Work *w, const Params *p) {
    memset(w, 0, sizeof(*w));
    size_t HW = (size_t)p->H * p->W;
    size_t s = (size_t)1 << p->levels;
    size_t Hp = (p->H + s - 1) / s * s, Wp = (p->W + s - 1) / s * s;
    size_t P0 = Hp * Wp;
    int ok = 1;
    w->keys = malloc((HW + 1) * sizeof(uint64_t));
    ok &= w->keys != NULL;
    for (int l = 0; l <= p->levels; l++) {
        size_t n = (Hp >> l) * (Wp >> l);
        w->s[l] = malloc(n * NCH * sizeof(float));
        w->front[l] = malloc(n * sizeof(float));
        ok &= w->s[l] != NULL && w->front[l] != NULL;
    }
    w->mean_a = malloc(P0 * NCH * sizeof(float));
    w->mean_b = malloc(P0 * NCH * sizeof(float));
    w->valid_a = malloc(P0);
    w->valid_b = malloc(P0);
    w->fr_a = malloc(P0 * sizeof(float));
    w->fr_b = malloc(P0 * sizeof(float));
    w->zlim = malloc(P0 * sizeof(float));
    w->zbehind = malloc(P0 * sizeof(float));
    w->cover = malloc(P0 * sizeof(float));
    w->okc = malloc(P0);
    w->filled = malloc(P0);
    w->du = malloc(HW * sizeof(float));
    w->dv = malloc(HW * sizeof(float));
    w->mask = malloc(HW);
    w->zo = malloc(HW * sizeof(float));
    w->ro = malloc(HW * sizeof(float));
    w->rgbo = malloc(HW * 3 * sizeof(float));
    w->acc = malloc((size_t)3 * 9 * (p->W + 2) * sizeof(float));
    w->blended = malloc((size_t)p->W * 4 * sizeof(float));
    w->outl = malloc(HW);
    w->bpix = malloc(BLOCK * sizeof(int32_t));
    w->bhigh = malloc(BLOCK * sizeof(uint32_t));
    ok &= w->mean_a && w->mean_b && w->valid_a && w->valid_b && w->fr_a && w->fr_b && w->zlim && w->zbehind &&
          w->cover && w->okc && w->filled && w->du && w->dv && w->mask && w->zo && w->ro && w->rgbo && w->acc &&
          w->blended && w->outl && w->bpix && w->bhigh;
    return ok;
}

static inline uint32_t f2u(float v) {
    uint32_t u;
    memcpy(&u, &v, sizeof(u));
    return u;
}

/* exp(x) for x in [-88, 0] to about 2 ulp, branch-free so that loops over it vectorise (SSE2 is enough): x = n ln2 + r,
   |r| <= ln2 / 2, exp(r) by its degree-6 Taylor polynomial, 2^n by the exponent bits. */
#if defined(__GNUC__)
__attribute__((always_inline))
#endif
static inline float exp_neg(float x) {
    const float t = x * 1.44269504088896341f;
    const float n = (t + 12582912.0f) - 12582912.0f; /* round to nearest */
    const float r = (x - n * 0.693359375f) - n * -2.12194440e-4f;
    float q = 1.0f / 720.0f;
    q = q * r + 1.0f / 120.0f;
    q = q * r + 1.0f / 24.0f;
    q = q * r + 1.0f / 6.0f;
    q = q * r + 0.5f;
    q = q * r + 1.0f;
    q = q * r + 1.0f;
    const int32_t e = ((int32_t)n + 127) << 23;
    float sc;
    memcpy(&sc, &e, sizeof(sc));
    return q * sc;
}

/* One row of the blend's planes: per sample its weights on the 3 columns and rows around it and its colour, 0 where
   nothing is rendered. Selections as products with 0 / 1 (exact on finite values): they vectorise, branches do not. */
INLINE void blend_row(int W, const uint8_t *restrict mk, const uint8_t *restrict fl, const float *restrict dur,
                      const float *restrict dvr, const float *restrict cr, float *restrict wx0, float *restrict wx1,
                      float *restrict wx2, float *restrict wy0, float *restrict wy1, float *restrict wy2,
                      float *restrict c0, float *restrict c1, float *restrict c2) {
    for (int u = 0; u < W; u++) {
        const float m = (float)mk[u], own = (float)(1 - fl[u]);
        const float du = dur[u] * own, dv = dvr[u] * own; /* a filled pixel's sample is at its centre */
        const float xa = du - 1.0f, xc = du + 1.0f, ya = dv - 1.0f, yc = dv + 1.0f;
        wx0[u] = m * exp_neg(xa * xa * -2.0f);
        wx1[u] = m * exp_neg(du * du * -2.0f);
        wx2[u] = m * exp_neg(xc * xc * -2.0f);
        wy0[u] = m * exp_neg(ya * ya * -2.0f);
        wy1[u] = m * exp_neg(dv * dv * -2.0f);
        wy2[u] = m * exp_neg(yc * yc * -2.0f);
    }
    for (int u = 0; u < W; u++) {
        const float m = (float)mk[u];
        c0[u] = m * cr[3 * u];
        c1[u] = m * cr[3 * u + 1];
        c2[u] = m * cr[3 * u + 2];
    }
}

/* The 2 coarse taps and weights of fine index i of a 2x bilinear upsampling of n cells (torch's interpolate with
   align_corners=False: source coordinate i / 2 - 0.25, clamped at 0; the last tap repeats at the far edge). */
static inline void bilinear_taps(int i, int n, int *i0, int *i1, float *w0, float *w1) {
    const int c = i >> 1;
    if (i & 1) {
        *i0 = c; *i1 = c < n - 1 ? c + 1 : c; *w0 = 0.75f; *w1 = 0.25f;
    } else if (c == 0) {
        *i0 = 0; *i1 = n > 1 ? 1 : 0; *w0 = 1.0f; *w1 = 0.0f;
    } else {
        *i0 = c - 1; *i1 = c; *w0 = 0.25f; *w1 = 0.75f;
    }
}

/* One output row of the blend: per pixel the weighted sums over its 3 x 3 neighbours' samples (rows r0, r1, r2 of the
   ring: 9 planes of Wa floats each, see render_pose), accumulated in the reference's order (rows of offsets, then
   columns); the sample of q = p + o lies at o + (du, dv) from p, so it weighs wx[1 + ox](q) * wy[1 + oy](q). */
INLINE void blend_accumulate(int W, int Wa, const float *restrict r0, const float *restrict r1,
                             const float *restrict r2, float *restrict sums) {
    const float *rows[3] = {r0, r1, r2};
    float *restrict s0 = sums, *restrict s1 = sums + W, *restrict s2 = sums + 2 * W, *restrict s3 = sums + 3 * W;
    for (int u = 0; u < W; u++) {
        float a0 = 0.0f, a1 = 0.0f, a2 = 0.0f, a3 = 0.0f;
        for (int oy = 0; oy < 3; oy++) {
            const float *restrict row = rows[oy] + u; /* plane k of the row: row[k * Wa + 1 + ox] */
            for (int ox = -1; ox <= 1; ox++) {
                const float wt = row[(size_t)(1 + ox) * Wa + 1 + ox] * row[(size_t)(3 + oy) * Wa + 1 + ox];
                a0 += wt;
                a1 += wt * row[(size_t)6 * Wa + 1 + ox];
                a2 += wt * row[(size_t)7 * Wa + 1 + ox];
                a3 += wt * row[(size_t)8 * Wa + 1 + ox];
            }
        }
        s0[u] = a0;
        s1[u] = a1;
        s2[u] = a2;
        s3[u] = a3;
    }
}

/* The blended colours of a row: the weighted sums over the weight sum (divisions, as the reference: vectorised over
   the planar sums, then interleaved). */
INLINE void blend_normalise(int W, float *restrict sums, float *restrict out) {
    float *restrict s0 = sums, *restrict s1 = sums + W, *restrict s2 = sums + 2 * W, *restrict s3 = sums + 3 * W;
    for (int u = 0; u < W; u++) {
        const float d = s0[u] > 1e-20f ? s0[u] : 1e-20f;
        s1[u] = s1[u] / d;
        s2[u] = s2[u] / d;
        s3[u] = s3[u] / d;
    }
    for (int u = 0; u < W; u++) {
        out[3 * u] = s1[u];
        out[3 * u + 1] = s2[u];
        out[3 * u + 2] = s3[u];
    }
}

/* Same-surface tolerance of the pyramid at a level (pullpush_fill's tol). */
static inline float tol(const Params *p, float zl, int level) {
    float base = p->dt < 0.0f ? 0.01f * zl : p->dt;
    return base * (float)(1 << level);
}

/* Pass 1 (_zbuffer, centred): per pixel the most central point of the front depth layer. */
INLINE void zbuffer_impl(const Params *p, const float *M, Work *w, const int fidx) {
    const int W = p->W, H = p->H;
    const float A00 = M[0], A01 = M[1], A02 = M[2], b0 = M[3];
    const float A10 = M[4], A11 = M[5], A12 = M[6], b1 = M[7];
    const float A20 = M[8], A21 = M[9], A22 = M[10], b2 = M[11];
    const float near = p->near, Wf = (float)W + 1.0f, Hf = (float)H + 1.0f, Wfl = (float)W;
    uint64_t *keys = w->keys; /* H * W + 1: the last slot takes the points that are not drawn */
    int32_t *bpix = w->bpix;
    uint32_t *bhigh = w->bhigh;
    const int32_t none = H * W;
    memset(keys, 0xff, ((size_t)H * W + 1) * sizeof(uint64_t));
    for (Py_ssize_t i0 = 0; i0 < p->N; i0 += BLOCK) {
        const int n = (int)(p->N - i0 < BLOCK ? p->N - i0 : BLOCK);
        const float *restrict x = p->x + i0, *restrict y = p->y + i0, *restrict z = p->z + i0;
        /* vectorisable: key high words and pixels of a block of points */
        for (int j = 0; j < n; j++) {
            const float X = x[j], Y = y[j], Z = z[j];
            const float hz = b2 + A20 * X + A21 * Y + A22 * Z; /* torch's baddbmm order */
            const float inv = 1.0f / (hz > near ? hz : near);
            const float uf = (b0 + A00 * X + A01 * Y + A02 * Z) * inv; /* u + 1.5: the bordered column is floor */
            const float vf = (b1 + A10 * X + A11 * Y + A12 * Z) * inv;
            const int in = (hz > near) & (uf >= 1.0f) & (uf < Wf) & (vf >= 1.0f) & (vf < Hf);
            const float uc = in ? uf : 1.0f, vc = in ? vf : 1.0f;
            const int32_t ui = (int32_t)uc, vi = (int32_t)vc;
            const float fu = uc - (float)ui - 0.5f, fv = vc - (float)vi - 0.5f;
            const float d2 = fu * fu + fv * fv;
            uint32_t zb;
            memcpy(&zb, &hz, sizeof(zb));
            bhigh[j] = (uint32_t)(int32_t)(d2 * 262144.0f) + (zb & ~(uint32_t)0x1ffff);
            /* SSE2 has no 32-bit integer multiply: the pixel index in float, exact below 2^24 pixels */
            const int32_t q = fidx ? (int32_t)(((float)vi - 1.0f) * Wfl + ((float)ui - 1.0f)) : (vi - 1) * W + (ui - 1);
            bpix[j] = in ? q : none;
        }
        /* branch-free scatter-min of the 64-bit keys */
        for (int j = 0; j < n; j++) {
            const uint64_t key = ((uint64_t)bhigh[j] << 32) | (uint64_t)(uint32_t)(i0 + j);
            const uint64_t old = keys[bpix[j]];
            keys[bpix[j]] = key < old ? key : old;
        }
    }
}

/* The outputs of a pose: mask, depth (0 off the mask), colour rounded half to even (as torch.round, by the 1.5 * 2^23
   trick on the clamped value: no libm call, so it vectorises) and clamped to 0..255. */
INLINE void pack(int n, const uint8_t *restrict mask, const float *restrict zo, const float *restrict rgbo,
                 uint8_t *restrict out_mask, float *restrict out_depth, uint8_t *restrict out_rgb) {
    memcpy(out_mask, mask, (size_t)n);
    for (int o = 0; o < n; o++) out_depth[o] = (float)mask[o] * zo[o]; /* one width per loop: it vectorises */
    for (int o = 0; o < 3 * n; o++) {
        float r = rgbo[o];
        r = r < 0.0f ? 0.0f : (r > 255.0f ? 255.0f : r);
        out_rgb[o] = (uint8_t)(int32_t)((r + 12582912.0f) - 12582912.0f);
    }
    for (int o = 0; o < n; o++) {
        if (!mask[o]) out_rgb[3 * o] = out_rgb[3 * o + 1] = out_rgb[3 * o + 2] = 0;
    }
}

static void zbuffer(const Params *p, const float *M, Work *w) {
    if ((size_t)p->H * p->W < ((size_t)1 << 24))
        zbuffer_impl(p, M, w, 1);
    else
        zbuffer_impl(p, M, w, 0);
}

/* Pull-push fill with radii (pullpush_fill), then trim (_outline) and blend (blend_samples), into the outputs. */
static void render_pose(const Params *p, const float *M, Work *w, uint8_t *out_rgb, float *out_depth,
                        uint8_t *out_mask) {
    const int W = p->W, H = p->H, L = p->levels;
    const int s = 1 << L;
    const int Hp = (H + s - 1) / s * s, Wp = (W + s - 1) / s * s;
    const float INF = INFINITY;
    zbuffer(p, M, w);

    /* Level 0: the pass-1 samples (weight 1), their offsets, front depth; the padding is empty. */
    float *S0 = w->s[0], *F0 = w->front[0];
    int any = 0;
    for (int v = 0; v < Hp; v++) {
        for (int u = 0; u < Wp; u++) {
            size_t q = (size_t)v * Wp + u;
            float *c = S0 + q * NCH;
            uint64_t key = (v < H && u < W) ? w->keys[(size_t)v * W + u] : EMPTY_KEY;
#if defined(__GNUC__)
            if (v < H && u < W && (size_t)v * W + u + PREFETCH < (size_t)H * W) { /* the gather misses the caches */
                const uint64_t ahead = w->keys[(size_t)v * W + u + PREFETCH];
                if (ahead != EMPTY_KEY) __builtin_prefetch(p->rec + 8 * (size_t)(uint32_t)(ahead & 0xffffffffu));
            }
#endif
            if (key == EMPTY_KEY) {
                c[0] = c[1] = c[2] = c[3] = c[4] = c[5] = 0.0f;
                F0[q] = INF;
                if (v < H && u < W) w->du[(size_t)v * W + u] = w->dv[(size_t)v * W + u] = 0.0f;
                continue;
            }
            const float *rec = p->rec + 8 * (size_t)(uint32_t)(key & 0xffffffffu); /* one cache line per point */
            const float X = rec[0], Y = rec[1], Z = rec[2];
            const float hz = M[11] + M[8] * X + M[9] * Y + M[10] * Z;
            const float inv = 1.0f / hz;
            const float uf = (M[3] + M[0] * X + M[1] * Y + M[2] * Z) * inv;
            const float vf = (M[7] + M[4] * X + M[5] * Y + M[6] * Z) * inv;
            w->du[(size_t)v * W + u] = uf - ((float)u + 1.5f);
            w->dv[(size_t)v * W + u] = vf - ((float)v + 1.5f);
            float r = rec[3] * p->f / hz;
            if (r > p->max_r) r = p->max_r;
            uint32_t rgb;
            memcpy(&rgb, rec + 4, sizeof(rgb));
            c[0] = 1.0f;
            c[1] = hz;
            c[2] = r;
            c[3] = (float)(rgb & 0xff);
            c[4] = (float)((rgb >> 8) & 0xff);
            c[5] = (float)(rgb >> 16);
            F0[q] = hz;
            any = 1;
        }
    }
    uint8_t *filled = w->filled;
    float *mean;     /* at level 0 after the push (Wp stride), or S0 */
    uint8_t *valid;  /* likewise */
    if (L <= 0 || !any) {
        memset(filled, 0, (size_t)Hp * Wp);
        mean = S0;
        valid = NULL; /* valid = weight > 0 */
    } else {
        /* Pull. */
        for (int l = 1; l <= L; l++) {
            const int hc = Hp >> l, wc = Wp >> l, wf = Wp >> (l - 1);
            const float *Sf = w->s[l - 1], *Ff = F0;
            float *Sc = w->s[l], *Fc = w->front[l];
            for (int y = 0; y < hc; y++) {
                for (int x = 0; x < wc; x++) {
                    size_t q[4] = {(size_t)(2 * y) * wf + 2 * x, (size_t)(2 * y + 1) * wf + 2 * x,
                                   (size_t)(2 * y) * wf + 2 * x + 1, (size_t)(2 * y + 1) * wf + 2 * x + 1};
                    float zm[4];
                    for (int k = 0; k < 4; k++) {
                        const float *c = Sf + q[k] * NCH;
                        zm[k] = l == 1 ? Ff[q[k]] : (c[0] > 0.0f ? c[1] / (c[0] > 1e-20f ? c[0] : 1e-20f) : INF);
                    }
                    float a = zm[0] < zm[1] ? zm[0] : zm[1], b = zm[2] < zm[3] ? zm[2] : zm[3];
                    float zmin = a < b ? a : b;
                    float thr = zmin + tol(p, zmin, l);
                    float *o = Sc + ((size_t)y * wc + x) * NCH;
                    for (int ch = 0; ch < NCH; ch++) {
                        float t0 = zm[0] <= thr ? Sf[q[0] * NCH + ch] : 0.0f;
                        float t1 = zm[1] <= thr ? Sf[q[1] * NCH + ch] : 0.0f;
                        float t2 = zm[2] <= thr ? Sf[q[2] * NCH + ch] : 0.0f;
                        float t3 = zm[3] <= thr ? Sf[q[3] * NCH + ch] : 0.0f;
                        o[ch] = ((t0 + t1) + t2) + t3;
                    }
                    Fc[(size_t)y * wc + x] = zmin;
                }
            }
        }
        /* Push, coarse to fine. */
        {
            const int hc = Hp >> L, wc = Wp >> L;
            const float *St = w->s[L], *Ft = w->front[L];
            for (size_t q = 0; q < (size_t)hc * wc; q++) {
                const float *c = St + q * NCH;
                float d = c[0] > 1e-20f ? c[0] : 1e-20f;
                for (int ch = 0; ch < NCH; ch++) w->mean_a[q * NCH + ch] = c[ch] / d;
                w->valid_a[q] = c[0] > 0.0f;
                w->fr_a[q] = w->valid_a[q] ? Ft[q] : INF;
            }
        }
        float *mc = w->mean_a, *mf = w->mean_b, *frc = w->fr_a, *frf = w->fr_b;
        uint8_t *vc = w->valid_a, *vf = w->valid_b;
        for (int l = L; l >= 1; l--) {
            const int hc = Hp >> l, wc = Wp >> l, hf = 2 * hc, wf = 2 * wc;
            const float lvl = (float)(1 << l);
            for (int y = 0; y < hc; y++) {
                for (int x = 0; x < wc; x++) {
                    size_t q = (size_t)y * wc + x;
                    float fr = frc[q];
                    float zv = vc[q] ? fr : 0.0f;
                    float zb = fr + tol(p, zv, l);
                    float zl = zb;
                    if (p->dt < 0.0f) {
                        float t = fr + mc[q * NCH + 2] * zv * p->c_r4;
                        zl = zl > t ? zl : t;
                    }
                    w->zbehind[q] = zb;
                    w->zlim[q] = zl;
                    int outside = ((y << l) >= H) || ((x << l) >= W);
                    w->cover[q] = outside ? -INF : fr;
                    w->okc[q] = vc[q] && (lvl <= 2.0f * mc[q * NCH + 2] + 1.0f);
                }
            }
            const float *Sf = w->s[l - 1], *Ff = w->front[l - 1];
            for (int Y = 0; Y < hf; Y++) {
                const int y = Y >> 1;
                /* the 2 nearest coarse rows (near4) and the bilinear rows and weights */
                const int ya = (Y & 1) ? y : y - 1, yb = (Y & 1) ? y + 1 : y;
                int y0, y1;
                float wy0, wy1;
                bilinear_taps(Y, hc, &y0, &y1, &wy0, &wy1);
                for (int X = 0; X < wf; X++) {
                    const int x = X >> 1;
                    size_t qc = (size_t)y * wc + x, qf = (size_t)Y * wf + X;
                    const float *fine = Sf + qf * NCH;
                    int has = fine[0] > 0.0f;
                    float ffr = Ff[qf];
                    float *o = mf + qf * NCH;
                    int take = 0;
                    if (w->okc[qc] && (!has || ffr > w->zbehind[qc])) {
                        const int xa = (X & 1) ? x : x - 1, xb = (X & 1) ? x + 1 : x;
                        float m = -INF;
                        if (ya >= 0) {
                            if (xa >= 0) m = fmaxf(m, w->cover[(size_t)ya * wc + xa]);
                            if (xb < wc) m = fmaxf(m, w->cover[(size_t)ya * wc + xb]);
                        }
                        if (yb < hc) {
                            if (xa >= 0) m = fmaxf(m, w->cover[(size_t)yb * wc + xa]);
                            if (xb < wc) m = fmaxf(m, w->cover[(size_t)yb * wc + xb]);
                        }
                        take = m <= w->zlim[qc];
                    }
                    if (take) {
                        int x0, x1;
                        float wx0, wx1;
                        bilinear_taps(X, wc, &x0, &x1, &wx0, &wx1);
                        const size_t c00 = (size_t)y0 * wc + x0, c01 = (size_t)y0 * wc + x1;
                        const size_t c10 = (size_t)y1 * wc + x0, c11 = (size_t)y1 * wc + x1;
                        const float w00 = wy0 * wx0, w01 = wy0 * wx1, w10 = wy1 * wx0, w11 = wy1 * wx1;
                        const float v00 = vc[c00], v01 = vc[c01], v10 = vc[c10], v11 = vc[c11];
                        float bw = w00 * v00 + w01 * v01 + w10 * v10 + w11 * v11;
                        bw = bw > 1e-20f ? bw : 1e-20f;
                        float bil[NCH];
                        for (int ch = 0; ch < NCH; ch++) {
                            float a00 = v00 != 0.0f ? mc[c00 * NCH + ch] : 0.0f;
                            float a01 = v01 != 0.0f ? mc[c01 * NCH + ch] : 0.0f;
                            float a10 = v10 != 0.0f ? mc[c10 * NCH + ch] : 0.0f;
                            float a11 = v11 != 0.0f ? mc[c11 * NCH + ch] : 0.0f;
                            bil[ch] = (w00 * a00 + w01 * a01 + w10 * a10 + w11 * a11) / bw;
                        }
                        const float *upm = mc + qc * NCH;
                        int close = fabsf(bil[1] - upm[1]) <= (w->zlim[qc] - upm[1]);
                        for (int ch = 0; ch < NCH; ch++) o[ch] = close ? bil[ch] : upm[ch];
                        frf[qf] = o[1];
                    } else {
                        if (l == 1) {
                            for (int ch = 0; ch < NCH; ch++) o[ch] = fine[ch];
                        } else {
                            float d = fine[0] > 1e-20f ? fine[0] : 1e-20f;
                            for (int ch = 0; ch < NCH; ch++) o[ch] = fine[ch] / d;
                        }
                        frf[qf] = ffr;
                    }
                    vf[qf] = take || has;
                    if (l == 1) filled[qf] = (uint8_t)take;
                }
            }
            float *t = mc; mc = mf; mf = t;
            t = frc; frc = frf; frf = t;
            uint8_t *tv = vc; vc = vf; vf = tv;
        }
        mean = mc;
        valid = vc;
    }

    /* The fill's outputs on the image (mean and valid have the padded stride Wp). */
    uint8_t *mask = w->mask;
    float *zo = w->zo, *ro = w->ro, *rgbo = w->rgbo;
    for (int v = 0; v < H; v++) {
        for (int u = 0; u < W; u++) {
            size_t q = (size_t)v * Wp + u, o = (size_t)v * W + u;
            const float *c = mean + q * NCH;
            int m = valid ? valid[q] : c[0] > 0.0f;
            mask[o] = (uint8_t)m;
            zo[o] = m ? c[1] : 0.0f;
            ro[o] = c[2];
            rgbo[3 * o] = c[3];
            rgbo[3 * o + 1] = c[4];
            rgbo[3 * o + 2] = c[5];
        }
    }
    /* Outline trim (_outline with the tolerance of _pullpush). */
    if (p->trim) {
        uint8_t *outl = w->outl;
        for (int v = 0; v < H; v++) {
            for (int u = 0; u < W; u++) {
                size_t o = (size_t)v * W + u;
                outl[o] = 0;
                if (!mask[o]) continue;
                float z = zo[o], t;
                if (p->dt >= 0.0f) {
                    t = p->dt;
                } else {
                    t = 0.015f * z;
                    float tr = ro[o] * z * p->c_r2;
                    t = t > tr ? t : tr;
                }
                float lo = z - t, hi = z + t;
                int out = 0;
                const int nv[4] = {v - 1, v + 1, v, v}, nu[4] = {u, u, u - 1, u + 1};
                for (int k = 0; k < 4; k++) {
                    if (nv[k] < 0 || nv[k] >= H || nu[k] < 0 || nu[k] >= W) continue;
                    size_t n = (size_t)nv[k] * W + nu[k];
                    float zn = zo[n];
                    out |= !mask[n] || (zn > hi) || ((zn < lo) && (zn > 0.0f));
                }
                outl[o] = (uint8_t)out;
            }
        }
        for (size_t o = 0; o < (size_t)H * W; o++) mask[o] &= (uint8_t)!outl[o];
    }
    /* Blend (blend_samples): each pixel's 3 x 3 neighbours' samples at their exact positions. */
    if (p->blend) {
        /* Per image row r, 9 planes of W + 2 floats with a zero border: per sample its weights on the 3 columns and
           the 3 rows around it (blend_samples' wx, wy; 0 where nothing is rendered) and its colour; a ring of the 3
           rows around the output row (zeros above and below the image), so that they stay in the L1 cache. */
        const int Wa = W + 2;
        float *ring = w->acc;
        memset(ring, 0, (size_t)3 * 9 * Wa * sizeof(float));
#define SLOT(r) (ring + (size_t)(((r) + 3) % 3) * 9 * Wa)
        for (int r = 0; r <= H; r++) {
            /* planes of row r (zeros for r == H), then the output row r - 1 */
            float *sl = SLOT(r);
            if (r < H) {
                const size_t o = (size_t)r * W;
                blend_row(W, mask + o, filled + (size_t)r * Wp, w->du + o, w->dv + o, rgbo + 3 * o, sl + 1,
                          sl + Wa + 1, sl + 2 * Wa + 1, sl + 3 * Wa + 1, sl + 4 * Wa + 1, sl + 5 * Wa + 1,
                          sl + 6 * Wa + 1, sl + 7 * Wa + 1, sl + 8 * Wa + 1);
            } else {
                memset(sl, 0, (size_t)9 * Wa * sizeof(float));
            }
            const int v = r - 1;
            if (v < 0) continue;
            /* Per pixel the weighted mean over its 3 x 3 neighbours' samples, accumulated in the reference's order
               (rows of offsets, then columns); the sample of q = p + o lies at o + (du, dv) from p. */
            blend_accumulate(W, Wa, SLOT(v - 1), SLOT(v), SLOT(v + 1), w->blended);
            blend_normalise(W, w->blended, rgbo + (size_t)v * W * 3); /* row v's samples are in the ring already */
        }
#undef SLOT
    }
    pack(H * W, mask, zo, rgbo, out_mask, out_depth, out_rgb);
}

static int check(Py_buffer *b, Py_ssize_t n, const char *name) {
    if (b->len != n) {
        PyErr_Format(PyExc_ValueError, "_pullpush_c.render: %s: expected %zd bytes, found %zd", name, n, b->len);
        return 0;
    }
    return 1;
}

PyDoc_STRVAR(render_doc,
             "render(x, y, z, records, mats, out_rgb, out_depth, out_mask, width, height, f, near, "
             "depth_tolerance, max_radius_px, levels, trim, blend, f0, f1)\n\n"
             "Render poses [f0, f1) with the pull-push method into the output buffers (GIL released).\n"
             "x, y, z: float32 (N); records: float32 (N, 8) x, y, z, radius, RGB bytes, pads; mats: float32 "
             "(F, 3, 4); out_rgb uint8 (F, H, W, 3), "
             "out_depth float32 (F, H, W), out_mask bool (F, H, W); depth_tolerance < 0: none.");

static PyObject *render(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bx, by, bz, bc, bm, orgb, odep, omask;
    int W, H, levels, trim, blend;
    double f, near, dt, max_r;
    Py_ssize_t f0, f1;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*w*w*w*iiddddiiinn", &bx, &by, &bz, &bc, &bm, &orgb, &odep, &omask,
                          &W, &H, &f, &near, &dt, &max_r, &levels, &trim, &blend, &f0, &f1))
        return NULL;
    PyObject *res = NULL;
    Py_ssize_t N = bx.len / 4, F = bm.len / 48, HW = (Py_ssize_t)W * H;
    if (W <= 0 || H <= 0 || levels < 0 || levels > 14) {
        PyErr_Format(PyExc_ValueError, "_pullpush_c.render: expected width, height > 0 and 0 <= levels <= 14, "
                     "found %d, %d, %d", W, H, levels);
        goto done;
    }
    if (!(check(&bx, N * 4, "x") && check(&by, N * 4, "y") && check(&bz, N * 4, "z") && check(&bc, N * 32, "records") &&
          check(&bm, F * 48, "mats") && check(&orgb, F * HW * 3, "out_rgb") &&
          check(&odep, F * HW * 4, "out_depth") && check(&omask, F * HW, "out_mask")))
        goto done;
    if (N >= ((Py_ssize_t)1 << 31) || f0 < 0 || f1 > F || f0 > f1) {
        PyErr_Format(PyExc_ValueError, "_pullpush_c.render: expected N < 2**31 and 0 <= f0 <= f1 <= %zd, found N %zd, "
                     "f0 %zd, f1 %zd", F, N, f0, f1);
        goto done;
    }
    Params p = {N, W, H, levels, trim, blend, (float)near, (float)f, dt < 0 ? -1.0f : (float)dt, (float)max_r,
                (float)(4.0 / f), (float)(2.0 / f), bx.buf, by.buf, bz.buf, bc.buf};
    Work w;
    int ok;
    Py_BEGIN_ALLOW_THREADS
    ok = work_alloc(&w, &p);
    if (ok) {
        for (Py_ssize_t fi = f0; fi < f1; fi++) {
            render_pose(&p, (const float *)bm.buf + 12 * fi, &w, (uint8_t *)orgb.buf + fi * HW * 3,
                        (float *)odep.buf + fi * HW, (uint8_t *)omask.buf + fi * HW);
        }
    }
    work_free(&w, levels);
    Py_END_ALLOW_THREADS
    if (!ok) {
        PyErr_NoMemory();
        goto done;
    }
    res = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&bx); PyBuffer_Release(&by); PyBuffer_Release(&bz); PyBuffer_Release(&bc);
    PyBuffer_Release(&bm); PyBuffer_Release(&orgb); PyBuffer_Release(&odep);
    PyBuffer_Release(&omask);
    return res;
}

PyDoc_STRVAR(records_doc,
             "records(x, y, z, radii, colors, out, i0, i1)\n\n"
             "Fill rows [i0, i1) of the (N, 8) float32 records of render(): x, y, z, radius, RGB bytes + a 0 byte, 3 "
             "zeros (GIL released). x, y, z, radii: float32 (N); colors: uint8 (N, 3).");

static PyObject *records(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer bx, by, bz, br, bc, bo;
    Py_ssize_t i0, i1;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*w*nn", &bx, &by, &bz, &br, &bc, &bo, &i0, &i1)) return NULL;
    PyObject *res = NULL;
    const Py_ssize_t N = bx.len / 4;
    if (!(check(&bx, N * 4, "x") && check(&by, N * 4, "y") && check(&bz, N * 4, "z") && check(&br, N * 4, "radii") &&
          check(&bc, N * 3, "colors") && check(&bo, N * 32, "out")))
        goto done;
    if (i0 < 0 || i1 > N || i0 > i1) {
        PyErr_Format(PyExc_ValueError, "_pullpush_c.records: expected 0 <= i0 <= i1 <= %zd, found %zd, %zd", N, i0, i1);
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    const float *x = bx.buf, *y = by.buf, *z = bz.buf, *r = br.buf;
    const uint8_t *c = bc.buf;
    float *o = bo.buf;
    for (Py_ssize_t i = i0; i < i1; i++) {
        float *rec = o + 8 * i;
        const uint32_t rgb = (uint32_t)c[3 * i] | ((uint32_t)c[3 * i + 1] << 8) | ((uint32_t)c[3 * i + 2] << 16);
        rec[0] = x[i];
        rec[1] = y[i];
        rec[2] = z[i];
        rec[3] = r[i];
        memcpy(rec + 4, &rgb, sizeof(rgb));
        rec[5] = rec[6] = rec[7] = 0.0f;
    }
    Py_END_ALLOW_THREADS
    res = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&bx); PyBuffer_Release(&by); PyBuffer_Release(&bz); PyBuffer_Release(&br);
    PyBuffer_Release(&bc); PyBuffer_Release(&bo);
    return res;
}

static PyMethodDef methods[] = {
    {"render", render, METH_VARARGS, render_doc},
    {"records", records, METH_VARARGS, records_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_pullpush_c", "C kernel of render_points(method='pullpush') on the CPU.", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__pullpush_c(void) {
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddIntConstant(m, "VERSION", 1) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
