/* Matching pursuit on precomputed correlations, one fused pass per pick (motionparallax, MIT licence).
 *
 * For each signal row m (its correlations c = x·Φᵀ already computed by a GEMM):
 *   j = argmax_n |c_n|   (the first of equal maxima)
 *   k times: a = c_j;  coef[j] += a;  r -= a·Φ[j, :]  (the residual, starting from x);
 *            c -= a·G[j, :]  (G = ΦΦᵀ), and in the same pass the next j.
 * A row's N correlations stay in L1 for all k picks, where the same loop written with whole-tensor
 * torch ops streams the (M, N) correlations through memory about six times per pick.  The argmax is
 * vectorised by hand: with AVX-512 a max pass and a search for its first position (intrinsics), else GCC/Clang
 * vector extensions, 8 lanes, each keeping its best value and index;
 * compiled with -march=native.  Rows are split over threads (POSIX threads, or the native step's pool:
 * mp_set_runner).  float32, row-major, contiguous.
 *
 * The outputs are sparse, so no dense (M, N) coefficient array is written or re-read: each row's support
 * (its distinct picked atoms) and their summed coefficients, ‖x‖² and ‖r‖², and the pooled activity
 * Σ_p a_pn² of every group of P rows (one image's patches).  mp_gradient forms the dictionary's gradient
 * Σ_m a_mᵀ r_m / ‖x_m‖² from the supports alone: k·D multiply-adds a row instead of the GEMM's N·D.
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <string.h>

#define W 8 /* lanes of one vector (a ymm register); update_argmax uses zmm vectors where the CPU has them */
typedef float vf __attribute__((vector_size(4 * W)));
typedef int32_t vi __attribute__((vector_size(4 * W)));

static inline vf loadf(const float *p) { vf v; memcpy(&v, p, sizeof v); return v; }
static inline void storef(float *p, vf v) { memcpy(p, &v, sizeof v); }

#define LANES 4 /* independent accumulators, so the max's dependency chain is a quarter as long */

static inline void lane_step(float *c, const float *g, float v, int i0, vf *bv, vi *bi, vi idx, vi *nan) {
    const vi absmask = (vi){} + 0x7fffffff;
    vf x = loadf(c + i0);
    if (g) {
        x = x - v * loadf(g + i0);
        storef(c + i0, x);
    }
    *nan |= x != x;
    vf a = (vf)((vi)x & absmask);
    vi better = a > *bv; /* strictly greater: each lane keeps its first maximum */
    *bv = (vf)(((vi)a & better) | ((vi)*bv & ~better));
    *bi = (idx & better) | (*bi & ~better);
}

#if defined(__AVX512F__)
#include <immintrin.h>

/* update_argmax with AVX-512 (compiled with -march=native on a CPU that has it): one pass updates c and keeps
 * the largest |c| (vmaxps in two accumulators, no index to carry), a second finds its first position, which
 * is usually early, 16 entries a compare.  The same c to the bit (the update is the same fused multiply-add)
 * and the same picks; measured in a C harness of 20,736 rows × 10 picks over 288 atoms, one thread: 44–48 ns a
 * pick against 68–70 for the lanes below (8-lane vectors, the index carried by blends). */
static inline int update_argmax(float *c, const float *g, float v, int n) {
    const __m512i absmask = _mm512_set1_epi32(0x7fffffff);
    const __m512 vv = _mm512_set1_ps(v);
    __m512 b0 = _mm512_set1_ps(-1.0f), b1 = b0;
    __mmask16 nan = 0;
    int i = 0;
    for (; i + 32 <= n; i += 32) {
        __m512 x0 = _mm512_loadu_ps(c + i), x1 = _mm512_loadu_ps(c + i + 16);
        if (g) {
            x0 = _mm512_fnmadd_ps(vv, _mm512_loadu_ps(g + i), x0);
            x1 = _mm512_fnmadd_ps(vv, _mm512_loadu_ps(g + i + 16), x1);
            _mm512_storeu_ps(c + i, x0);
            _mm512_storeu_ps(c + i + 16, x1);
        }
        nan |= _mm512_cmp_ps_mask(x0, x1, _CMP_UNORD_Q); /* either is NaN */
        b0 = _mm512_max_ps(b0, _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(x0), absmask)));
        b1 = _mm512_max_ps(b1, _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(x1), absmask)));
    }
    for (; i + 16 <= n; i += 16) {
        __m512 x0 = _mm512_loadu_ps(c + i);
        if (g) {
            x0 = _mm512_fnmadd_ps(vv, _mm512_loadu_ps(g + i), x0);
            _mm512_storeu_ps(c + i, x0);
        }
        nan |= _mm512_cmp_ps_mask(x0, x0, _CMP_UNORD_Q);
        b0 = _mm512_max_ps(b0, _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(x0), absmask)));
    }
    float best = _mm512_reduce_max_ps(_mm512_max_ps(b0, b1));
    int any_nan = nan != 0;
    for (int t = i; t < n; ++t) {
        if (g) c[t] -= v * g[t];
        float a = fabsf(c[t]);
        any_nan |= a != a;
        if (a > best) best = a;
    }
    if (any_nan) return -1;
    const __m512 mv = _mm512_set1_ps(best);
    int t = 0;
    for (; t + 16 <= n; t += 16) {
        __m512 a = _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(_mm512_loadu_ps(c + t)), absmask));
        __mmask16 eq = _mm512_cmp_ps_mask(a, mv, _CMP_EQ_OQ);
        if (eq) return t + __builtin_ctz((unsigned)eq);
    }
    for (; t < n; ++t)
        if (fabsf(c[t]) == best) return t;
    return -1;
}
#else
/* c -= v·g (g may be NULL: no update), then the first index of max |c|; −1 when any entry is NaN. */
static inline int update_argmax(float *c, const float *g, float v, int n) {
    vi base, nan = (vi){};
    for (int e = 0; e < W; ++e) base[e] = e;
    vf bv[LANES];
    vi bi[LANES];
    for (int l = 0; l < LANES; ++l) {
        bv[l] = (vf){} - 1.0f;
        bi[l] = (vi){};
    }
    int i0 = 0;
    for (; i0 + LANES * W <= n; i0 += LANES * W)
        for (int l = 0; l < LANES; ++l) lane_step(c, g, v, i0 + l * W, &bv[l], &bi[l], base + (i0 + l * W), &nan);
    for (; i0 + W <= n; i0 += W) lane_step(c, g, v, i0, &bv[0], &bi[0], base + i0, &nan);
    for (int l = 1; l < LANES; ++l) { /* merge the accumulators lane-wise: larger value, then lower index */
        vi take = (bv[l] > bv[0]) | ((bv[l] == bv[0]) & (bi[l] < bi[0]));
        bv[0] = (vf)(((vi)bv[l] & take) | ((vi)bv[0] & ~take));
        bi[0] = (bi[l] & take) | (bi[0] & ~take);
    }
    /* across the W lanes without branches (data-dependent branches here mispredict at every pick) */
    float best = bv[0][0];
    for (int e = 1; e < W; ++e) best = bv[0][e] > best ? bv[0][e] : best;
    int j = 0x7fffffff;
    for (int e = 0; e < W; ++e) {
        int cand = bv[0][e] == best ? bi[0][e] : 0x7fffffff;
        j = cand < j ? cand : j;
    }
    int any_nan = 0;
    for (int e = 0; e < W; ++e) any_nan |= nan[e];
    for (int i = i0; i < n; ++i) {
        if (g) c[i] -= v * g[i];
        float a = fabsf(c[i]);
        any_nan |= a != a;
        if (a > best) { best = a; j = i; }
    }
    return any_nan ? -1 : j;
}
#endif

typedef struct {
    float *corr;
    const float *gram, *dict, *x;
    int32_t *support;
    float *value, *xsq, *rsq, *pooled;
    long row0, row1, group;
    int n, d, k;
} job_t;

/* Σ a_i·b_i over 2·W partial sums, added in a fixed order at the end (a serial float sum waits ~4 cycles an
 * element: over a patch's 128 entries that is more than a pick costs), so the result does not depend on
 * where or on which thread the call is made. */
static inline float dot(const float *a, const float *b, int n) {
    vf s0 = {}, s1 = {};
    int i = 0;
    for (; i + 2 * W <= n; i += 2 * W) {
        s0 += loadf(a + i) * loadf(b + i);
        s1 += loadf(a + i + W) * loadf(b + i + W);
    }
    for (; i + W <= n; i += W) s0 += loadf(a + i) * loadf(b + i);
    s0 += s1;
    float s = 0.0f;
    for (int e = 0; e < W; ++e) s += s0[e];
    for (; i < n; ++i) s += a[i] * b[i];
    return s;
}

/* Σ v_i, the same way. */
static inline float sum(const float *v, int n) {
    vf s0 = {}, s1 = {};
    int i = 0;
    for (; i + 2 * W <= n; i += 2 * W) {
        s0 += loadf(v + i);
        s1 += loadf(v + i + W);
    }
    for (; i + W <= n; i += W) s0 += loadf(v + i);
    s0 += s1;
    float s = 0.0f;
    for (int e = 0; e < W; ++e) s += s0[e];
    for (; i < n; ++i) s += v[i];
    return s;
}

static inline float sumsq(const float *v, int n) { return dot(v, v, n); }

#define MAX_D 4096

static void *run_rows(void *arg) {
    const job_t *J = (const job_t *)arg;
    const int N = J->n, D = J->d, K = J->k;
    float r[MAX_D]; /* this row's residual, in L1 */
    for (long m = J->row0; m < J->row1; ++m) {
        float *c = J->corr + m * N;
        int32_t *sup = J->support + m * K;
        float *val = J->value + m * K;
        int n_sup = 0, bad = 0;
        memcpy(r, J->x + m * D, sizeof(float) * (size_t)D);
        int j = update_argmax(c, 0, 0.0f, N);
        for (int t = 0; t < K; ++t) {
            if (j < 0) { bad = 1; break; } /* NaN correlations: the row's error becomes NaN, as in torch */
            const float v = c[j];
            if (v == 0.0f) break; /* nothing left to explain (e.g. a flat patch): later picks add nothing */
            int q = 0;
            while (q < n_sup && sup[q] != j) ++q;
            if (q == n_sup) { sup[n_sup] = j; val[n_sup++] = 0.0f; } /* an atom picked again accumulates */
            val[q] += v;
            const float *phi = J->dict + (long)j * D;
            for (int i = 0; i < D; ++i) r[i] -= v * phi[i];
            if (t + 1 < K) j = update_argmax(c, J->gram + (long)j * N, v, N); /* no update after the last pick */
        }
        float *pool = J->pooled + (m / J->group) * N;
        if (m % J->group == 0) memset(pool, 0, sizeof(float) * (size_t)N);
        for (int q = 0; q < n_sup; ++q) pool[sup[q]] += val[q] * val[q];
        for (int q = n_sup; q < K; ++q) { sup[q] = -1; val[q] = 0.0f; }
        J->xsq[m] = sumsq(J->x + m * D, D);
        J->rsq[m] = bad ? NAN : sumsq(r, D);
    }
    return 0;
}

#define MAX_THREADS 64

/* Who runs a call's jobs when it has more than one: by default POSIX threads started for the call (the kernel
 * loaded alone, through ctypes).  The native step (step.cpp) hands them to torch's intra-op pool instead: its
 * workers spin for a while after every GEMM (OpenMP's wait policy), and on two cores a thread started beside
 * them ran the picks no faster than one thread did (a sweep map's picks: 6.7 s on two threads, 6.4 on one). */
typedef void (*mp_runner_t)(void *(*fn)(void *), void *jobs, size_t size, int threads);
static mp_runner_t runner = 0;

void mp_set_runner(mp_runner_t r) { runner = r; }

/* Runs fn on jobs[0..threads-1], jobs 1.. on their own threads (the caller runs any that failed to start). */
static void run_jobs(void *(*fn)(void *), void *jobs, size_t size, int threads) {
    if (runner && threads > 1) {
        runner(fn, jobs, size, threads);
        return;
    }
    pthread_t tid[MAX_THREADS];
    int started = 0;
    while (started + 1 < threads &&
           pthread_create(&tid[started + 1], 0, fn, (char *)jobs + (size_t)(started + 1) * size) == 0)
        ++started;
    fn(jobs);
    for (int t = started + 1; t < threads; ++t) fn((char *)jobs + (size_t)t * size);
    for (int t = 1; t <= started; ++t) pthread_join(tid[t], 0);
}

static int clamp_threads(int threads, long units, long min_units) {
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    if (threads > units / min_units) threads = (int)(units / min_units);
    return threads < 1 ? 1 : threads;
}

/* corr: (M, N) scratch, overwritten; gram (N, N); dict (N, D); x (M, D).  Out: support (M, K) int32 (each
 * row's distinct picked atoms, −1 padded) with value (M, K) (their summed coefficients, 0 padded), xsq and
 * rsq (M) (‖x‖², ‖r‖²; ‖r‖² is NaN for a row with NaN correlations), pooled (M/P, N) for groups of P
 * rows (M a multiple of P).  D ≤ 4096.  Threads split on group boundaries.  Returns the threads used, or
 * −1 when D is too large or the sizes are impossible. */
int mp_encode(float *corr, const float *gram, const float *dict, const float *x, int32_t *support, float *value,
              float *xsq, float *rsq, float *pooled, long M, long P, int N, int D, int K, int threads) {
    if (D > MAX_D || D < 1 || N < 1 || K < 1 || P < 1 || M % P) return -1;
    const long groups = M / P;
    threads = clamp_threads(threads, M, 160); /* a thread per at least 160 rows: below, starting one costs more */
    if (threads > groups) threads = (int)groups;
    if (threads < 1) threads = 1;
    job_t jobs[MAX_THREADS];
    const long per = (groups + threads - 1) / threads * P;
    for (int t = 0; t < threads; ++t) {
        long r0 = t * per < M ? t * per : M, r1 = r0 + per < M ? r0 + per : M;
        jobs[t] = (job_t){corr, gram, dict, x, support, value, xsq, rsq, pooled, r0, r1, P, N, D, K};
    }
    run_jobs(run_rows, jobs, sizeof(job_t), threads);
    return threads;
}

typedef struct {
    const float *dict, *x, *value, *xsq;
    const int32_t *support;
    float *grad; /* (N, D), this job's own partial sum */
    long row0, row1;
    int n, d, k;
    float eps;
} grad_job_t;

/* Adds rows [row0, row1)'s terms a_mᵀ r_m / (‖x_m‖² + eps) to the gradient rows of their supports. */
static void accumulate_gradient(const grad_job_t *J) {
    const int D = J->d, K = J->k;
    float r[MAX_D];
    for (long m = J->row0; m < J->row1; ++m) {
        const int32_t *sup = J->support + m * K;
        const float *val = J->value + m * K;
        memcpy(r, J->x + m * D, sizeof(float) * (size_t)D); /* the residual again, from the support */
        for (int q = 0; q < K && sup[q] >= 0; ++q) {
            const float *phi = J->dict + (long)sup[q] * D;
            for (int i = 0; i < D; ++i) r[i] -= val[q] * phi[i];
        }
        const float s = 1.0f / (J->xsq[m] + J->eps);
        for (int q = 0; q < K && sup[q] >= 0; ++q) {
            const float w = val[q] * s;
            float *g = J->grad + (long)sup[q] * D;
            for (int i = 0; i < D; ++i) g[i] += w * r[i];
        }
    }
}

static void *grad_rows(void *arg) {
    const grad_job_t *J = (const grad_job_t *)arg;
    memset(J->grad, 0, sizeof(float) * (size_t)J->n * (size_t)J->d);
    accumulate_gradient(J);
    return 0;
}

/* grad (N, D) = Σ_m Σ_q value[m, q] · r_m / (xsq[m] + eps) over each row's support, r_m = x_m − Σ_q value·Φ;
 * scratch holds (threads − 1)·N·D floats for the other threads' partial sums.  Returns the threads used. */
int mp_gradient(const float *dict, const float *x, const int32_t *support, const float *value, const float *xsq,
                float *grad, float *scratch, long M, int N, int D, int K, float eps, int threads) {
    if (D > MAX_D) return -1;
    threads = clamp_threads(threads, M, 256);
    grad_job_t jobs[MAX_THREADS];
    const long per = (M + threads - 1) / threads;
    for (int t = 0; t < threads; ++t) {
        long r0 = t * per < M ? t * per : M, r1 = r0 + per < M ? r0 + per : M;
        float *g = t == 0 ? grad : scratch + (size_t)(t - 1) * (size_t)N * (size_t)D;
        jobs[t] = (grad_job_t){dict, x, value, xsq, support, g, r0, r1, N, D, K, eps};
    }
    run_jobs(grad_rows, jobs, sizeof(grad_job_t), threads);
    for (int t = 1; t < threads; ++t) {
        const float *g = jobs[t].grad;
        for (long i = 0; i < (long)N * D; ++i) grad[i] += g[i];
    }
    return threads;
}

int mp_step_atoms(float *dict, const float *grad, int N, int D, float scale, float eps, int32_t *changed);

/* mp_gradient then mp_step_atoms on one thread, visiting only the atoms the codes picked: the gradient rows
 * of those atoms are zeroed and accumulated (the same sums, in the same order, as mp_gradient) and those
 * atoms stepped and renormalised as mp_step_atoms does; the other rows of grad are neither written nor read.
 * mark holds N bytes of scratch.  Writes the moved atoms (ascending) to changed; returns their count. */
int mp_learn_picked(float *dict, const float *x, const int32_t *support, const float *value, const float *xsq,
                    float *grad, uint8_t *mark, long M, int N, int D, int K, float eps, float scale, int32_t *changed) {
    if (D > MAX_D) return -1;
    memset(mark, 0, (size_t)N);
    for (long i = 0; i < M * K; ++i)
        if (support[i] >= 0) mark[support[i]] = 1;
    for (int n = 0; n < N; ++n)
        if (mark[n]) memset(grad + (long)n * D, 0, sizeof(float) * (size_t)D);
    const grad_job_t job = {dict, x, value, xsq, support, grad, 0, M, N, D, K, eps};
    accumulate_gradient(&job); /* as grad_rows, without its memset of all N rows */
    int moved = 0;
    for (int n = 0; n < N; ++n) {
        if (!mark[n]) continue;
        int32_t one;
        if (mp_step_atoms(dict + (long)n * D, grad + (long)n * D, 1, D, scale, eps, &one)) {
            if (changed) changed[moved] = n;
            ++moved;
        }
    }
    return moved;
}

/* The dictionary's gradient step and renormalisation in one pass: each row of dict (N, D) whose gradient
 * row is not all zero += scale · grad, then divided by max(its norm, eps); rows with a zero gradient (atoms
 * no code picked) are left exactly as they are.  The indices of the rows that moved go to changed (N int32,
 * may be NULL); returns their count, so that the Gram matrix can be refreshed for those rows only. */
int mp_step_atoms(float *dict, const float *grad, int N, int D, float scale, float eps, int32_t *changed) {
    int n_changed = 0;
    for (long n = 0; n < N; ++n) {
        float *row = dict + n * D;
        const float *g = grad + n * D;
        int any = 0;
        for (int i = 0; i < D; ++i) any |= g[i] != 0.0f;
        if (!any) continue;
        for (int i = 0; i < D; ++i) row[i] += scale * g[i];
        float norm = sqrtf(sumsq(row, D));
        const float inv = 1.0f / (norm > eps ? norm : eps);
        for (int i = 0; i < D; ++i) row[i] *= inv;
        if (changed) changed[n_changed] = (int32_t)n;
        ++n_changed;
    }
    return n_changed;
}

/* Refresh the Gram matrix gram (N, N) for the C rows listed in idx: rows (C, N) holds Φ[idx]·Φᵀ; it is
 * written into the rows idx and, transposed, into the columns idx (entries between two unchanged atoms
 * keep their values, which are still exact). */
void mp_gram_rows(float *gram, const float *rows, const int32_t *idx, int C, int N) {
    for (int q = 0; q < C; ++q) memcpy(gram + (long)idx[q] * N, rows + (long)q * N, sizeof(float) * (size_t)N);
    for (int i = 0; i < N; ++i) {
        float *g = gram + (long)i * N;
        for (int q = 0; q < C; ++q) g[idx[q]] = rows[(long)q * N + i];
    }
}

/* ---- retina: patches of the reduced views, zero mean and unit norm, left|right side by side ---- */

typedef struct {
    const float *img; /* (2B, R, R): B left views, then B right views */
    float *out;       /* (B, P, 2·p²) */
    long b0, b1, nb;
    int r, p, stride, per_side;
    float eps;
} patch_job_t;

static void normalise_into(float *dst, const float *img, int r, int p, float eps) {
    const int n = p * p;
    for (int y = 0; y < p; ++y) memcpy(dst + y * p, img + (long)y * r, sizeof(float) * (size_t)p);
    const float mean = sum(dst, n) / (float)n;
    for (int i = 0; i < n; ++i) dst[i] -= mean;
    const float inv = 1.0f / (sqrtf(sumsq(dst, n)) + eps);
    for (int i = 0; i < n; ++i) dst[i] *= inv;
}

static void *patch_views(void *arg) {
    const patch_job_t *J = (const patch_job_t *)arg;
    const int n = J->p * J->p, P = J->per_side * J->per_side;
    const long view = (long)J->r * J->r;
    for (long b = J->b0; b < J->b1; ++b) {
        const float *left = J->img + b * view, *right = J->img + (b + J->nb) * view;
        for (int py = 0; py < J->per_side; ++py)
            for (int px = 0; px < J->per_side; ++px) {
                float *dst = J->out + (b * P + py * J->per_side + px) * 2L * n;
                const long off = (long)py * J->stride * J->r + (long)px * J->stride;
                normalise_into(dst, left + off, J->r, J->p, J->eps);
                normalise_into(dst + n, right + off, J->r, J->p, J->eps);
            }
    }
    return 0;
}

/* img (2B, R, R) → out (B, P, 2·p²), P = per_side², per_side = (R − p)/stride + 1. */
int mp_patches(const float *img, float *out, long B, int R, int p, int stride, float eps, int threads) {
    if (R < p || p < 1 || stride < 1) return -1;
    threads = clamp_threads(threads, B, 4);
    patch_job_t jobs[MAX_THREADS];
    const long per = (B + threads - 1) / threads;
    const int per_side = (R - p) / stride + 1;
    for (int t = 0; t < threads; ++t) {
        long b0 = t * per < B ? t * per : B, b1 = b0 + per < B ? b0 + per : B;
        jobs[t] = (patch_job_t){img, out, b0, b1, B, R, p, stride, per_side, eps};
    }
    run_jobs(patch_views, jobs, sizeof(patch_job_t), threads);
    return threads;
}

/* ---- views: (size × size) windows of an image bank, linearly interpolated in x ---- */

typedef struct {
    const float *bank; /* (n, H, W) */
    const int64_t *index, *col, *row; /* (V,) image, whole-pixel left column, top row of each view */
    const float *frac;                /* (V,) fractional part of the left edge */
    float *out;                       /* (V, size, size) */
    long v0, v1, h, w;
    int size;
} crop_job_t;

static void *crop_rows(void *arg) {
    const crop_job_t *J = (const crop_job_t *)arg;
    const int S = J->size;
    for (long v = J->v0; v < J->v1; ++v) {
        const float f = J->frac[v];
        const float *src = J->bank + (J->index[v] * J->h + J->row[v]) * J->w + J->col[v];
        float *dst = J->out + v * (long)S * S;
        for (int y = 0; y < S; ++y, src += J->w, dst += S)
            for (int x = 0; x < S; ++x) dst[x] = src[x] + f * (src[x + 1] - src[x]);
    }
    return 0;
}

/* The caller checks the bounds: 0 ≤ col, col + size + 1 ≤ W, 0 ≤ row, row + size ≤ H, 0 ≤ index < n. */
int mp_crop(const float *bank, const int64_t *index, const int64_t *col, const int64_t *row, const float *frac,
            float *out, long V, long n, long H, long Wd, int size, int threads) {
    for (long v = 0; v < V; ++v) /* every window inside the bank (one column more for the interpolation) */
        if (index[v] < 0 || index[v] >= n || col[v] < 0 || col[v] + size + 1 > Wd || row[v] < 0 || row[v] + size > H)
            return -1;
    threads = clamp_threads(threads, V, 8);
    crop_job_t jobs[MAX_THREADS];
    const long per = (V + threads - 1) / threads;
    for (int t = 0; t < threads; ++t) {
        long v0 = t * per < V ? t * per : V, v1 = v0 + per < V ? v0 + per : V;
        jobs[t] = (crop_job_t){bank, index, col, row, frac, out, v0, v1, H, Wd, size};
    }
    run_jobs(crop_rows, jobs, sizeof(crop_job_t), threads);
    return threads;
}

/* ---- views scaled about a point (forward motion): image_bank.crop_scaled_views, bilinear ---- */

#define MAX_VIEW 1024

typedef struct {
    const float *bank;                 /* (n, H, W) */
    const int64_t *index;              /* (V,) image of each view */
    const float *cx, *cy, *scale;      /* (V,) the window's centre and its scale about (ax, ay) */
    const uint8_t *flip;               /* (V,) or NULL: bit 0 mirrors the view left-right, bit 1 upside down */
    float ax, ay;
    float *out;                        /* (V, size, size) */
    long v0, v1, h, w;
    int size;
} crop_scaled_job_t;

/* Sample j (0 … size−1) of one axis of a window centred at c, scaled by s about a: at a + s·(c − size/2 + j − a),
 * clamped to [0, extent − 1]; its whole pixel (at most extent − 2) and the fraction towards the next.  Each operation
 * rounded on its own, in torch's order (no fused multiply-add), so the samples lie where torch's crop puts them. */
#if defined(__GNUC__) && !defined(__clang__)
__attribute__((optimize("fp-contract=off")))
#endif
static void scaled_axis(float c, float s, float a, int size, long extent, long *pix, float *frac) {
#ifdef __clang__
#pragma STDC FP_CONTRACT OFF
#endif
    const float half = (float)size / 2.0f;
    for (int j = 0; j < size; ++j) {
        const float d = (float)j - half;
        const float u = c + d;
        const float v = u - a;
        const float m = s * v;
        float x = a + m;
        x = x >= 0.0f ? (x > (float)(extent - 1) ? (float)(extent - 1) : x) : 0.0f; /* NaN: 0, never out of bounds */
        float f = floorf(x);
        if (f > (float)(extent - 2)) f = (float)(extent - 2);
        pix[j] = (long)f;
        frac[j] = x - f;
    }
}

static void *crop_scaled_rows(void *arg) {
    const crop_scaled_job_t *J = (const crop_scaled_job_t *)arg;
    const int S = J->size;
    long xi[MAX_VIEW], yi[MAX_VIEW];
    float fx[MAX_VIEW], fy[MAX_VIEW];
    for (long v = J->v0; v < J->v1; ++v) {
        scaled_axis(J->cx[v], J->scale[v], J->ax, S, J->w, xi, fx);
        scaled_axis(J->cy[v], J->scale[v], J->ay, S, J->h, yi, fy);
        const float *img = J->bank + J->index[v] * J->h * J->w;
        const int flip = J->flip ? J->flip[v] : 0;
        float *dst = J->out + v * (long)S * S;
        for (int y = 0; y < S; ++y) {
            const float *r0 = img + yi[y] * J->w, *r1 = r0 + J->w;
            const float g = fy[y];
            float *row = dst + (long)((flip & 2) ? S - 1 - y : y) * S;
            for (int x = 0; x < S; ++x) {
                const long c = xi[x];
                const float f = fx[x];
                const float top = r0[c] + f * (r0[c + 1] - r0[c]);
                const float bottom = r1[c] + f * (r1[c + 1] - r1[c]);
                row[(flip & 1) ? S - 1 - x : x] = top + g * (bottom - top);
            }
        }
    }
    return 0;
}

/* (V, size, size) views of the bank as image_bank.crop_scaled_views makes them (samples outside the image read its
 * border), each mirrored as flip[v] says (NULL: none).  Returns the threads used, or −1 where an index leaves the
 * bank, the bank is smaller than 2 × 2 or size exceeds MAX_VIEW. */
int mp_crop_scaled(const float *bank, const int64_t *index, const float *cx, const float *cy, const float *scale,
                   const uint8_t *flip, float ax, float ay, float *out, long V, long n, long H, long Wd, int size,
                   int threads) {
    if (size < 1 || size > MAX_VIEW || H < 2 || Wd < 2) return -1;
    for (long v = 0; v < V; ++v)
        if (index[v] < 0 || index[v] >= n) return -1;
    threads = clamp_threads(threads, V, 8);
    crop_scaled_job_t jobs[MAX_THREADS];
    const long per = (V + threads - 1) / threads;
    for (int t = 0; t < threads; ++t) {
        long v0 = t * per < V ? t * per : V, v1 = v0 + per < V ? v0 + per : V;
        jobs[t] = (crop_scaled_job_t){bank, index, cx, cy, scale, flip, ax, ay, out, v0, v1, H, Wd, size};
    }
    run_jobs(crop_scaled_rows, jobs, sizeof(crop_scaled_job_t), threads);
    return threads;
}
